"""Monte Carlo ground truth for the execution models: executed ages from ``DelayedEnv`` itself."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays.wrapper import DelayConfig, DelayedEnv, Mode
from delayjax.envs.linear import LinearEnv


def simulate_executed_ages(
    key: jax.Array,
    action_pmf: jax.Array,
    *,
    num_envs: int,
    num_steps: int,
    action_mode: Mode = "per_message",
) -> np.ndarray:
    """Executed-action ages ``e_t`` from the wrapper's ground truth, ``[num_envs, num_steps]``.

    Each of ``num_envs`` independent delayed environments (a ``LinearEnv`` that never ends, no
    observation delay) takes ``num_steps`` steps from the start of an episode, so rows are
    independent and column ``t`` is the law of ``e_t`` (stationary once ``t >= dmax_a``).
    """
    env = DelayedEnv(
        LinearEnv(action_size=1, episode_length=num_steps + 1, init_scale=0.0),
        DelayConfig(action_delay=action_pmf, action_mode=action_mode),
    )

    def one(k: jax.Array) -> jax.Array:
        def body(state, _):
            state = env.step(state, jnp.ones(1))
            return state, state.info.executed_age.astype(jnp.int8)

        return jax.lax.scan(body, env.reset(k), None, length=num_steps)[1]

    return np.asarray(jax.jit(jax.vmap(one))(jax.random.split(key, num_envs)))
