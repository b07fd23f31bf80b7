"""The functional environment protocol every delayjax environment and wrapper follows.

An environment is an object with two pure functions and a static action size::

    state = env.reset(key)             # key: a jax.random key
    state = env.step(state, action)    # action: float32 [action_size]

``state`` is any pytree with at least ``obs`` (a pytree), ``reward`` (float32 ``[]``, the reward of
the step just taken) and ``done`` (bool ``[]``, the episode is over). An optional bool ``truncated``
says that ``done`` came from a time limit rather than a terminal state (DMC episodes always end
this way). Environments act on one instance; batch them with ``VectorEnv`` (or ``jax.vmap``).
Environments wrapped by ``DelayedEnv`` must not reset themselves: the wrapper owns episode
boundaries.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import jax


@runtime_checkable
class Env(Protocol):
    """A functional environment (see module docstring)."""

    @property
    def action_size(self) -> int: ...

    def reset(self, key: jax.Array) -> Any: ...

    def step(self, state: Any, action: jax.Array) -> Any: ...


def tree_where(cond: jax.Array, x: Any, y: Any) -> Any:
    """Leaf-wise ``where(cond, x, y)`` over two states of one environment (``cond`` bool
    ``[]``; ``jax.vmap`` it for a batch)."""
    return jax.tree.map(lambda a, b: jax.numpy.where(cond, a, b), x, y)


def check_batched_action(action: jax.Array, num_envs: int, action_size: int) -> None:
    """Trace-time check that ``action`` is ``[num_envs, action_size]``; ``ValueError`` if not."""
    if action.shape != (num_envs, action_size):
        raise ValueError(
            f"action must have shape ({num_envs}, {action_size}) [num_envs, action_size], "
            f"got {action.shape}"
        )


def truncated(state: Any) -> jax.Array:
    """The state's ``truncated`` flag, ``False`` for environments that do not report one."""
    flag = getattr(state, "truncated", None)
    return jax.numpy.asarray(False) if flag is None else flag


def terminated(state: Any) -> jax.Array:
    """``done & ~truncated``: the episode ended in a terminal state (no bootstrapping past it),
    not at a time limit."""
    return state.done & ~truncated(state)
