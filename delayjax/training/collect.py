"""Collect strategies: what the loop records of an env step and how it updates from the replay.

The loop (:mod:`.loop`) is the same for every agent; a strategy is the part that differs by
agent family, a frozen object with no state of its own, whose methods are pure functions of
the loop state:

* ``check(agent, env)``: refuse an environment the agent cannot be trained on.
* ``configure(config, agent)``: the loop settings it runs under (an on-policy rollout fixes
  the block to one rollout and one update).
* ``shape(agent)``: the :class:`Windows` an update samples.
* ``interact(agent, env, state, key)``: act on the current observation, store the replay
  record, step the environments (``episode_*`` and ``env_steps`` are the loop's).
* ``update(agent, state, replay_config, key)``: one update; ``(state, metrics)``.
* ``diagnose(agent, state, replay_config, key, steps, micro)``: diagnostics on a replay batch
  (``{}`` where the family has none).

The families' strategies live with them: ``dreamer.collect`` (the world-model stream, the
delayed stream) and ``baselines.collect`` (the agent's view, the on-policy rollout); every
agent names its own as ``agent.collect``.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Protocol

import jax

from delayjax import replay as rb
from delayjax.delays.wrapper import DelayedEnv
from delayjax.envs.vector import VectorEnv
from delayjax.training.state import LoopConfig, LoopState


class Windows(NamedTuple):
    """What one update samples: ``batch_size`` windows of ``length`` replay steps, of which
    ``trained`` count towards the train ratio (the rest is context)."""

    batch_size: int
    trained: int
    length: int


class Collect(Protocol):
    """A collect strategy (module docstring)."""

    def check(self, agent: Any, env: Any) -> None: ...

    def configure(self, config: LoopConfig, agent: Any) -> LoopConfig: ...

    def shape(self, agent: Any) -> Windows: ...

    def interact(self, agent: Any, env: Any, state: LoopState, key: jax.Array) -> LoopState: ...

    def update(
        self, agent: Any, state: LoopState, replay_config: rb.ReplayConfig, key: jax.Array
    ) -> tuple[LoopState, dict]: ...

    def diagnose(
        self,
        agent: Any,
        state: LoopState,
        replay_config: rb.ReplayConfig,
        key: jax.Array,
        steps: int,
        micro: int,
    ) -> dict: ...


def delayed_envs(env: DelayedEnv, num_envs: int) -> VectorEnv:
    """``num_envs`` copies of ``env`` with no outer auto-reset (the wrapper starts episodes
    itself: an outer reset would drop the records still pending at an episode's end)."""
    if not isinstance(env, DelayedEnv):
        raise TypeError(f"env must be a DelayedEnv, got {type(env).__name__}")
    return VectorEnv(env, num_envs, auto_reset=False)


def check_delayed_env(env: Any, dmax_obs: int | None, dmax_action: int | None) -> None:
    """Refuse anything but :func:`delayed_envs`, or delay bounds other than the agent's
    (``None``: the agent has none to compare)."""
    if not isinstance(env, VectorEnv) or not isinstance(env.env, DelayedEnv) or env.auto_reset:
        raise TypeError("env must be delayed_envs(DelayedEnv(...), num_envs)")
    cfg = env.env.config
    if dmax_obs is not None and (cfg.dmax_obs, cfg.dmax_action) != (dmax_obs, dmax_action):
        raise ValueError(
            f"the agent was built for dmax_obs={dmax_obs}, dmax_action={dmax_action} but the "
            f"environment has {cfg.dmax_obs}, {cfg.dmax_action}"
        )


__all__ = ["Collect", "Windows", "check_delayed_env", "delayed_envs"]
