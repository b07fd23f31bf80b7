"""Throughput of the delayed-environment wrapper relative to the bare environment.

Run: ``pytest benchmarks/test_bench_delays.py --benchmark-only``. Every case times one jitted
``lax.scan`` of ``STEPS`` agent steps over ``NUM_ENVS`` vmapped environments, so the ratio of the
delayed to the bare time is the wrapper's overhead per step. Observations are either the linear
system's 5 floats or a 64x64x3 uint8 image, the size the pixel tasks use.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import pytest

from delayjax import delays
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.envs import LinearEnv
from delayjax.envs.linear import LinearState

NUM_ENVS = 256
STEPS = 100


@dataclass(frozen=True)
class PixelLinearEnv:
    """``LinearEnv`` whose observation is a 64x64x3 uint8 image (a cheap stand-in for pixels)."""

    inner: LinearEnv = field(default_factory=lambda: LinearEnv(action_size=2, episode_length=1000))

    @property
    def action_size(self) -> int:
        return self.inner.action_size

    def _pixels(self, s: LinearState) -> LinearState:
        level = jnp.clip(128 + 40 * s.x[0], 0, 255).astype(jnp.uint8)
        return s.replace(obs=jnp.full((64, 64, 3), level, jnp.uint8))

    def reset(self, key):
        return self._pixels(self.inner.reset(key))

    def step(self, state, action):
        return self._pixels(self.inner.step(state, action))


def make_rollout(env):
    def rollout(key):
        keys = jax.random.split(key, NUM_ENVS)
        state = jax.vmap(env.reset)(keys)

        def body(state, _):
            return jax.vmap(env.step)(state, jnp.ones((NUM_ENVS, env.action_size))), None

        state, _ = jax.lax.scan(body, state, None, length=STEPS)
        return jax.tree.leaves(state.obs)[0].astype(jnp.float32).sum() + state.reward.sum()

    fn = jax.jit(rollout)
    fn(jax.random.key(0)).block_until_ready()
    return lambda: fn(jax.random.key(1)).block_until_ready()


ENVS = {"vector": LinearEnv(action_size=2, episode_length=1000), "pixels": PixelLinearEnv()}
CASES = {
    "bare": None,
    "delay_o8_a4": DelayConfig(obs_delay=delays.uniform(8), action_delay=delays.uniform(4)),
    "delay_o8_a8": DelayConfig(obs_delay=delays.uniform(8), action_delay=delays.uniform(8)),
}


@pytest.mark.parametrize("obs", list(ENVS))
@pytest.mark.parametrize("case", list(CASES))
def test_wrapper_step_throughput(benchmark, obs, case):
    env = ENVS[obs] if CASES[case] is None else DelayedEnv(ENVS[obs], CASES[case])
    benchmark.group = f"{obs} obs, {NUM_ENVS} envs x {STEPS} steps"
    benchmark.extra_info["env_steps"] = NUM_ENVS * STEPS
    benchmark(make_rollout(env))
