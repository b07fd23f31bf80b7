"""Cost of one update of each model-free baseline (pytest-benchmark), next to DreamerV3's.

The SAC agents: one jitted scan of ``UPDATES`` updates (sample windows from a filled replay of
random records, critic, actor, temperature, targets) as ``experiments.train`` builds them;
D-TRPO: one update on a random rollout of ``NUM_ENVS`` environments (GAE, TRPO step, value and
belief fitting), per policy step of that rollout in ``extra_info``. Environment variables:

- ``DELAYJAX_BENCH_OBS`` (``proprio`` (default, walker's 24 numbers) or ``pixels``),
- ``DELAYJAX_BENCH_PRESET`` (``default`` or ``debug``),
- ``DELAYJAX_BENCH_DELAYS`` ``dmax_o,dmax_a`` (default ``8,4``).

Run: ``pytest benchmarks/test_baselines_update.py --benchmark-only``.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import pytest

from delayjax import methods
from delayjax import replay as rb
from delayjax.delays import DelayConfig

OBS_KIND = os.environ.get("DELAYJAX_BENCH_OBS", "proprio")
PRESET = os.environ.get("DELAYJAX_BENCH_PRESET", "default")
DMAX_O, DMAX_A = (int(v) for v in os.environ.get("DELAYJAX_BENCH_DELAYS", "8,4").split(","))
OBS = (64, 64, 3) if OBS_KIND == "pixels" else (24,)
ACTIONS, NUM_ENVS, UPDATES = 6, 16, 4


def _agent(method: str):
    options = methods.AgentOptions(obs=OBS_KIND, preset="debug" if PRESET == "debug" else None)
    delay = DelayConfig(obs_delay=[1 / (DMAX_O + 1)] * (DMAX_O + 1), action_delay=DMAX_A)
    return methods.make_agent(method, OBS, ACTIONS, delay, options)


def _random(spec: dict, shape: tuple[int, ...], key: jax.Array) -> dict:
    def leaf(k, s):
        full = (*shape, *s.shape)
        if s.dtype == jnp.uint8:
            return jax.random.randint(k, full, 0, 256).astype(jnp.uint8)
        if s.dtype == jnp.bool_:
            return jax.random.bernoulli(k, 0.01, full)
        if jnp.issubdtype(s.dtype, jnp.integer):
            return jax.random.randint(k, full, 0, min(DMAX_O, DMAX_A) + 1).astype(s.dtype)
        return jax.random.uniform(k, full, s.dtype, -0.9, 0.9)

    keys = jax.random.split(key, len(spec))
    return {n: leaf(k, s) for k, (n, s) in zip(keys, spec.items(), strict=True)}


def _timed(benchmark, step, carry, info: dict) -> None:
    start = time.perf_counter()
    carry, _ = jax.block_until_ready(step(carry, jax.random.key(1)))
    state = {"carry": carry}

    def go():
        state["carry"], out = step(state["carry"], jax.random.key(2))
        jax.block_until_ready(out)

    benchmark.extra_info.update(
        info, obs=OBS_KIND, preset=PRESET, delays=f"{DMAX_O},{DMAX_A}",
        compile_s=time.perf_counter() - start,
    )  # fmt: skip
    benchmark.pedantic(go, rounds=3, warmup_rounds=1)


@pytest.mark.parametrize("method", ["memoryless", "dcac"])
def test_sac_update(benchmark, method):
    agent = _agent(method)
    c = agent.config
    cfg = rb.ReplayConfig(4 * c.window, NUM_ENVS, c.window)

    def init(key):
        k_agent, k_data = jax.random.split(key)
        data = _random(agent.example_record(), (NUM_ENVS, cfg.capacity), k_data)
        full = jnp.int32(cfg.capacity)
        return agent.init(k_agent), rb.ReplayState(data=data, write=full, filled=full)

    def run(carry, key):
        def one(c_, k):
            state, replay = c_
            k_sample, k_train = jax.random.split(k)
            batch, _ = rb.sample(replay, k_sample, c.batch_size, cfg)
            state, metrics = agent.train(state, batch, k_train)
            return (state, replay), metrics["loss"]

        return jax.lax.scan(one, carry, jax.random.split(key, UPDATES))

    info = dict(method=method, batch=f"{c.batch_size}x{c.window}", updates=UPDATES)
    _timed(benchmark, jax.jit(run, donate_argnums=0), jax.jit(init)(jax.random.key(0)), info)


def test_dtrpo_update(benchmark):
    agent = _agent("dtrpo")
    steps = agent.config.rollout

    def init(key):
        k_agent, k_data, k_last = jax.random.split(key, 3)
        rollout = _random(agent.example_record(), (NUM_ENVS, steps), k_data)
        last = _random(agent.example_record(), (NUM_ENVS,), k_last)
        return agent.init(k_agent), rollout, last

    def run(carry, key):
        state, rollout, last = carry
        obs = argparse.Namespace(
            latest=last["obs"], age=last["age"], executed_age=last["executed_age"],
            action_buffer=last["action_buffer"],
        )  # fmt: skip
        truncated = last["last"] & ~last["terminal"]
        after = argparse.Namespace(
            obs=obs, reward=last["reward"], done=last["last"], truncated=truncated
        )
        state, metrics = agent.train(state, rollout, after, key)
        return (state, rollout, last), metrics["loss"]

    info = dict(
        method="dtrpo", batch=f"{NUM_ENVS}x{steps}", updates=1, policy_steps=NUM_ENVS * steps
    )
    _timed(benchmark, jax.jit(run, donate_argnums=0), jax.jit(init)(jax.random.key(0)), info)
