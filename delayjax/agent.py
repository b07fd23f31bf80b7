"""What every agent offers the training loop (:mod:`delayjax.training`), and ``param_count``.

An agent is a frozen description (networks, hyperparameters) whose methods are pure functions
of explicit state. The loop needs only the :class:`Agent` members below; how an agent's steps
are recorded and how it is updated from the replay differs by family and is a *collect
strategy* of :mod:`delayjax.training.collect`, passed to the loop with the agent.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import numpy as np


class Agent(Protocol):
    """The loop-facing interface of DreamerV3, the delay-aware agent and the baselines.

    * ``action_size``: the action dimension ``A``.
    * ``init(key)``: the training state (a pytree with ``params``).
    * ``act_initial(num_envs)``: the acting carry for ``num_envs`` environments.
    * ``act(params, carry, obs, first, key, explore=True, delay=None)``: ``(action [N, A],
      carry)``; ``delay`` is what :meth:`delay_input` returns (the delay-aware agent's
      execution-delay estimate, ``None`` for every other agent).
    * ``delay_input(train)``: that estimate from the training state.
    * ``example_record()``: one replay record (``[]``-shaped leaves), which sizes the replay.
    """

    action_size: int

    def init(self, key: jax.Array) -> Any: ...

    def act_initial(self, num_envs: int) -> Any: ...

    def act(
        self,
        params: Any,
        carry: Any,
        obs: Any,
        first: jax.Array,
        key: jax.Array,
        explore: bool = True,
        delay: Any = None,
    ) -> tuple[jax.Array, Any]: ...

    def delay_input(self, train: Any) -> Any: ...

    def example_record(self) -> dict: ...


def param_count(params: Any) -> int:
    """Number of scalar parameters in a pytree."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


__all__ = ["Agent", "param_count"]
