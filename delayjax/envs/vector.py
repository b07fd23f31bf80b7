"""``VectorEnv``: ``num_envs`` copies of a single-instance protocol environment, the one batched
wrapper (``envs.make`` returns one over ``DMCEnv``; ``delayed_envs`` one over ``DelayedEnv``).

``reset(key)`` and ``step(state, action [num_envs, action_size])`` are jitted pure functions (they
also trace inside a larger jit); the state exposes ``obs``, ``reward``, ``done``, ``truncated`` and
``first`` with a leading ``num_envs`` axis, and the inner states as ``inner``.

With ``auto_reset`` (the default) an environment whose episode ended (``done``) is reset by the
next ``step``, which ignores its action and returns the first state of a new episode
(``first = True``), so the final observation of every episode is seen once, as DreamerV3's driver
expects. Resets are only computed on steps where some episode ended (``lax.cond``; finger draws
its initial state by rejection sampling). Reset keys come from the wrapper's key, split every
step; with ``own_keys=True`` each inner state carries the key of its next episode (``state.key``,
as ``DMCState`` does), so an environment's episodes depend on its own key alone, and the wrapper
carries none (``VectorState.key`` is ``None``).

With ``auto_reset=False`` the environments run on as they are, for environments that start
episodes themselves (``DelayedEnv`` must: an outer reset would drop the records still pending at
an episode's end); ``first`` is then the inner state's.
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
    """``inner``: the environments' states (leaves ``[num_envs, ...]``); ``first`` bool
    ``[num_envs]``; ``key``: the key the next resets are drawn from (``None`` with
    ``own_keys``)."""

    inner: Any
    first: jax.Array
    key: jax.Array | None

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
    """See the module docstring.

    Attributes:
      env: the single-instance environment.
      num_envs: the batch size.
      auto_reset: whether ``step`` restarts finished episodes.
      own_keys: whether restarts draw from the inner states' ``key`` (needs ``auto_reset``).
    """

    def __init__(
        self, env: Env, num_envs: int, auto_reset: bool = True, own_keys: bool = False
    ) -> None:
        self.env = env
        self.num_envs = positive_int(num_envs, "num_envs", numpy=False)
        self.auto_reset = bool(auto_reset)
        self.own_keys = bool(own_keys)
        if self.own_keys and not self.auto_reset:
            raise ValueError("own_keys=True needs auto_reset=True (it is where resets draw from)")
        # Jitted per instance: eager callers get compiled steps; inside a jit they inline.
        self.reset = jax.jit(self.reset)
        self.step = jax.jit(self.step)

    @property
    def action_size(self) -> int:
        return self.env.action_size

    # Forwarded to the inner environment where it has them (the DMC tasks do).

    @property
    def physics(self) -> str:
        return self.env.physics

    @property
    def observation_spec(self) -> jax.ShapeDtypeStruct:
        """Shape and dtype of one environment's observation (``state.obs[i]``)."""
        return self.env.observation_spec

    @property
    def observation_shape(self) -> tuple[int, ...]:
        return self.env.observation_shape

    def observation_dict(self, state: VectorState) -> dict[str, jax.Array]:
        """The inner environment's ``observation_dict``, batched: values ``[num_envs, ...]``."""
        return jax.vmap(self.env.observation_dict)(state.inner)

    def reset(self, key: jax.Array) -> VectorState:
        """The first states of ``num_envs`` episodes drawn with ``key``."""
        ones = jnp.ones((self.num_envs,), bool)
        if self.own_keys:
            inner = jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))
            if not hasattr(inner, "key"):
                raise TypeError(f"own_keys=True: {type(inner).__name__} carries no key")
            return VectorState(inner, ones, None)
        k_env, k_next = jax.random.split(key)
        inner = jax.vmap(self.env.reset)(jax.random.split(k_env, self.num_envs))
        return VectorState(inner, ones if self.auto_reset else inner.first, k_next)

    def step(self, state: VectorState, action: jax.Array) -> VectorState:
        """Steps every environment with its row of ``action`` (float ``[num_envs, action_size]``);
        with ``auto_reset``, those whose episode had ended start a new one instead."""
        action = jnp.asarray(action)
        check_batched_action(action, self.num_envs, self.action_size)
        stepped = jax.vmap(self.env.step)(state.inner, action)
        if not self.auto_reset:
            return VectorState(stepped, stepped.first, jax.random.split(state.key)[1])
        if self.own_keys:
            reset_keys, key = state.inner.key, None
        else:
            k_reset, key = jax.random.split(state.key)
            reset_keys = jax.random.split(k_reset, self.num_envs)
        done = state.inner.done

        # New episodes are drawn only on steps where one ended. The stand-in on the others is
        # unused (no env is done); it is not `stepped`, whose rounding XLA may then change
        # under a vmap over seeds (seen at backend optimisation level 0).
        fresh = jax.lax.cond(
            jnp.any(done), lambda: jax.vmap(self.env.reset)(reset_keys), lambda: state.inner
        )
        inner = jax.vmap(tree_where)(done, fresh, stepped)
        return VectorState(inner, done, key)
