"""``VectorEnv``: ``num_envs`` copies of a single-instance protocol environment, auto-resetting.

It gives any ``Env`` (``LinearEnv``, ``DelayedEnv`` over ``DMCEnv``, ...) the batched interface
the training loop uses, the same as ``envs.make``'s ``BatchedDMCEnv``: ``reset(key)`` and
``step(state, action [num_envs, A])``; the state exposes ``obs``, ``reward``, ``done``,
``truncated`` and ``first`` with a leading ``num_envs`` axis. An environment whose episode ended
(``done``) is reset by the next ``step`` (its action is ignored), so the final observation of
every episode is seen once, as DreamerV3's driver expects. With ``auto_reset=False`` the
environments run on as they are, for environments that start episodes themselves (``DelayedEnv``
must: an outer reset would drop the records still pending at an episode's end); ``first`` is
then the inner state's.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from delayjax._checks import positive_int
from delayjax.envs.protocol import Env, check_batched_action, tree_where, truncated


@struct.dataclass
class VectorState:
    """``inner``: the environments' states (leaves ``[N, ...]``); ``first`` bool ``[N]``;
    ``key``: the key the next resets are drawn from."""

    inner: Any
    first: jax.Array
    key: jax.Array

    @property
    def obs(self) -> Any:
        return self.inner.obs

    @property
    def reward(self) -> jax.Array:
        return self.inner.reward

    @property
    def done(self) -> jax.Array:
        return self.inner.done

    @property
    def truncated(self) -> jax.Array:
        return jax.vmap(truncated)(self.inner)

    @property
    def record(self) -> Any:
        """The inner states' released records (``DelayedEnv``)."""
        return self.inner.record

    @property
    def info(self) -> Any:
        """The inner states' ground truth (``DelayedEnv``)."""
        return self.inner.info


class VectorEnv:
    """See the module docstring. ``reset`` and ``step`` are pure and jittable."""

    def __init__(self, env: Env, num_envs: int, auto_reset: bool = True) -> None:
        self.env = env
        self.num_envs = positive_int(num_envs, "num_envs", numpy=False)
        self.auto_reset = bool(auto_reset)

    @property
    def action_size(self) -> int:
        return self.env.action_size

    def reset(self, key: jax.Array) -> VectorState:
        k_env, k_next = jax.random.split(key)
        inner = jax.vmap(self.env.reset)(jax.random.split(k_env, self.num_envs))
        first = inner.first if not self.auto_reset else jnp.ones((self.num_envs,), bool)
        return VectorState(inner, first, k_next)

    def step(self, state: VectorState, action: jax.Array) -> VectorState:
        action = jnp.asarray(action)
        check_batched_action(action, self.num_envs, self.action_size)
        k_reset, k_next = jax.random.split(state.key)
        stepped = jax.vmap(self.env.step)(state.inner, action)
        if not self.auto_reset:
            return VectorState(stepped, stepped.first, k_next)
        fresh = jax.vmap(self.env.reset)(jax.random.split(k_reset, self.num_envs))
        done = state.inner.done
        inner = jax.vmap(tree_where)(done, fresh, stepped)
        return VectorState(inner, done, k_next)
