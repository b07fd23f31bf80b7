"""Several devices: DreamerV3 updates with the seeds, or one agent's batch, split over a mesh.

Run on a host with several GPUs (``benchmarks/run_device.sh multi``), then
``python benchmarks/report_multi.py MULTI.jsonl`` for ``benchmarks/results/multi-gpu.md``.
Cases, each a jitted ``lax.scan`` of ``UPDATES`` updates (sample windows from a filled replay,
loss, gradient, optimiser, write-back; no environment), at every device count ``n`` of
``DELAYJAX_BENCH_DEVICES`` (``1,2,4,8``, those present):

- ``seeds``: ``n`` seeds, one a device (a ``seeds`` mesh over the vmapped seed axis). Perfect
  scaling keeps the time of one seed on one device: efficiency = t(1) / t(n).
- ``data``: one agent, batch ``16 n x 64`` (16 windows a device), its replay of ``16 n`` envs
  split over a ``data`` mesh and sampled in ``n`` env groups; the gradient is summed across the
  devices. Weak scaling: efficiency = t(1) / t(n).

``DELAYJAX_BENCH_PRESETS`` (``size12m``: pixels; ``size1m``: proprio) and
``DELAYJAX_BENCH_BATCH`` (``16x64``, per device) shrink it for a CPU, where
``XLA_FLAGS=--xla_force_host_platform_device_count=N`` makes the devices (the times then say
nothing of GPUs: the CPU's cores are shared by its devices).
"""

from __future__ import annotations

import os
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from delayjax import envs
from delayjax import replay as rb
from delayjax.dreamer import Dreamer, preset
from delayjax.training import DATA_AXIS, SEED_AXIS

PRESETS = [p for p in os.environ.get("DELAYJAX_BENCH_PRESETS", "size12m").split(",") if p]
DEVICES = [int(n) for n in os.environ.get("DELAYJAX_BENCH_DEVICES", "1,2,4,8").split(",")]
DTYPE = os.environ.get("DELAYJAX_BENCH_DTYPE", "bfloat16")
BATCH, LENGTH = (int(v) for v in os.environ.get("DELAYJAX_BENCH_BATCH", "16x64").split("x"))
UPDATES = 8
TASK = "walker_walk"
OBS = {"size12m": "pixels", "size1m": "proprio"}


def _agent(name: str, batch: int) -> Dreamer:
    env = envs.DMCEnv(TASK, obs=OBS.get(name, "proprio"))
    config = preset(name, compute_dtype=DTYPE, batch_size=batch, batch_length=LENGTH)
    return Dreamer(config, tuple(env.observation_shape), env.action_size)


def _filled(agent: Dreamer, config: rb.ReplayConfig, key: jax.Array) -> rb.ReplayState:
    """A replay of random records, full enough to sample from."""
    spec = agent.example_record()

    def leaf(k, s):
        shape = (config.num_envs, config.capacity, *s.shape)
        if s.dtype == jnp.uint8:
            high = agent.config.classes if s.shape == (agent.config.stoch,) else 256
            return jax.random.randint(k, shape, 0, high).astype(jnp.uint8)
        if s.dtype == jnp.bool_:
            return jax.random.bernoulli(k, 0.01, shape)
        return jax.random.normal(k, shape).astype(s.dtype)

    keys = dict(zip(spec, jax.random.split(key, len(spec)), strict=True))
    full = jnp.int32(config.capacity)
    return rb.ReplayState({n: leaf(keys[n], s) for n, s in spec.items()}, full, full)


def _updates(agent: Dreamer, config: rb.ReplayConfig, batch: int):
    def run(carry, key):
        def one(c, k):
            train, replay = c
            k_sample, k_train = jax.random.split(k)
            windows, (env_i, start) = rb.sample(replay, k_sample, batch, config)
            train, post, metrics = agent.train(train, windows, k_train)
            indices = (env_i, start + 1)
            replay = rb.update(replay, indices, agent.write_back(post), shards=config.shards)
            return (train, replay), metrics["loss"]

        return jax.lax.scan(one, carry, jax.random.split(key, UPDATES))

    return run


def _time(benchmark, step, carry, key, **info) -> None:
    start = time.perf_counter()
    carry, _ = jax.block_until_ready(step(carry, key))
    state = {"carry": carry, "compile_s": time.perf_counter() - start}

    def go():
        state["carry"], losses = step(state["carry"], key)
        jax.block_until_ready(losses)

    benchmark.extra_info.update(
        updates=UPDATES, dtype=DTYPE, task=TASK, compile_s=state["compile_s"], **info
    )
    benchmark.pedantic(go, rounds=5, warmup_rounds=1)


def _devices(n: int) -> list[jax.Device]:
    if n > jax.device_count():
        pytest.skip(f"{n} devices wanted, {jax.device_count()} present")
    return jax.devices()[:n]


@pytest.mark.parametrize("n", DEVICES)
@pytest.mark.parametrize("name", PRESETS)
def test_seeds_over_devices(benchmark, name, n):
    mesh = Mesh(np.asarray(_devices(n)), (SEED_AXIS,))
    agent = _agent(name, BATCH)
    config = rb.ReplayConfig(4 * LENGTH, 16, LENGTH + 1)
    split = NamedSharding(mesh, PartitionSpec(SEED_AXIS))

    def init(key):
        k_agent, k_replay = jax.random.split(key)
        return agent.init(k_agent), _filled(agent, config, k_replay)

    keys = jax.device_put(jax.random.split(jax.random.key(0), n), split)
    carry = jax.jit(jax.vmap(init), out_shardings=split)(keys)
    step = jax.jit(jax.vmap(_updates(agent, config, BATCH)), out_shardings=split, donate_argnums=0)
    _time(benchmark, step, carry, keys, kind="seeds", preset=name, obs=OBS.get(name, "proprio"),
          devices=n, seeds=n, batch=f"{BATCH}x{LENGTH}")  # fmt: skip


@pytest.mark.parametrize("n", DEVICES)
@pytest.mark.parametrize("name", PRESETS)
def test_data_parallel_update(benchmark, name, n):
    mesh = Mesh(np.asarray(_devices(n)), (DATA_AXIS,))
    agent = _agent(name, BATCH * n)
    config = rb.ReplayConfig(4 * LENGTH, 16 * n, LENGTH + 1, shards=n)
    every, by_env = (
        NamedSharding(mesh, PartitionSpec()),
        NamedSharding(mesh, PartitionSpec(DATA_AXIS)),
    )
    k_agent, k_replay = jax.random.split(jax.random.key(0))
    train = jax.jit(agent.init, out_shardings=every)(k_agent)
    replay = jax.jit(lambda k: _filled(agent, config, k))(k_replay)
    replay = replay.replace(data=jax.device_put(replay.data, by_env))
    replay = replay.replace(write=jax.device_put(replay.write, every))
    replay = replay.replace(filled=jax.device_put(replay.filled, every))
    layout = (jax.tree.map(lambda x: x.sharding, train), jax.tree.map(lambda x: x.sharding, replay))
    step = jax.jit(_updates(agent, config, BATCH * n), out_shardings=(layout, every),
                   donate_argnums=0)  # fmt: skip
    info = dict(kind="data", preset=name, obs=OBS.get(name, "proprio"), devices=n, seeds=1)
    _time(
        benchmark, step, (train, replay), jax.random.key(1), batch=f"{BATCH * n}x{LENGTH}", **info
    )
