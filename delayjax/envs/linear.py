"""A tiny pure-JAX linear system whose observation reveals which action was applied.

Used to test delay machinery without MuJoCo. State ``x`` (``[action_size]``) follows
``x_{t+1} = decay · x_t + u_t`` for the applied action ``u_t``. The observation is
``concat(x_t, u_{t-1}, [t])`` (``[2 · action_size + 1]``, float32), so the applied action and the
step index can be read back from it exactly. Reward ``r_t = x_{t+1}[0] - 0.1 · mean(x_{t+1}^2)``.
Episodes end at ``episode_length`` steps (``truncated``) or, if ``terminal_bound`` is set, when
``|x[0]|`` exceeds it (a true terminal).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class LinearState:
    """State of ``LinearEnv``: ``x`` [A], ``obs`` [2A + 1], ``reward`` [], ``done`` [],
    ``truncated`` [], ``t`` [] int32 (steps taken)."""

    x: jax.Array
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    truncated: jax.Array
    t: jax.Array


@dataclass(frozen=True)
class LinearEnv:
    """Linear test system (see module docstring). Follows the ``Env`` protocol."""

    action_size: int = 2
    episode_length: int = 50
    decay: float = 0.9
    init_scale: float = 1.0
    terminal_bound: float | None = None

    def __post_init__(self) -> None:
        if self.action_size < 1:
            raise ValueError(f"action_size must be >= 1, got {self.action_size}")
        if self.episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {self.episode_length}")

    def _obs(self, x: jax.Array, u: jax.Array, t: jax.Array) -> jax.Array:
        return jnp.concatenate([x, u, t[None].astype(jnp.float32)])

    def reset(self, key: jax.Array) -> LinearState:
        x = self.init_scale * jax.random.normal(key, (self.action_size,), jnp.float32)
        t = jnp.zeros((), jnp.int32)
        return LinearState(
            x=x,
            obs=self._obs(x, jnp.zeros_like(x), t),
            reward=jnp.zeros((), jnp.float32),
            done=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            t=t,
        )

    def step(self, state: LinearState, action: jax.Array) -> LinearState:
        u = jnp.asarray(action, jnp.float32)
        x = self.decay * state.x + u
        t = state.t + 1
        terminal = (
            jnp.abs(x[0]) > self.terminal_bound
            if self.terminal_bound is not None
            else jnp.zeros((), bool)
        )
        time_up = t >= self.episode_length
        return LinearState(
            x=x,
            obs=self._obs(x, u, t),
            reward=x[0] - 0.1 * jnp.mean(x**2),
            done=terminal | time_up,
            truncated=time_up & ~terminal,
            t=t,
        )
