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
import numpy as np
import pytest
from bench_replay import filled_replay, update_scan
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
        return agent.init(k_agent), filled_replay(agent, config, k_replay)

    keys = jax.device_put(jax.random.split(jax.random.key(0), n), split)
    carry = jax.jit(jax.vmap(init), out_shardings=split)(keys)
    run = jax.vmap(update_scan(agent, config, BATCH, UPDATES))
    step = jax.jit(run, out_shardings=split, donate_argnums=0)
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
    replay = jax.jit(lambda k: filled_replay(agent, config, k))(k_replay)
    replay = jax.device_put(replay, replay.replace(data=by_env, write=every, filled=every))
    layout = (jax.tree.map(lambda x: x.sharding, train), jax.tree.map(lambda x: x.sharding, replay))
    step = jax.jit(update_scan(agent, config, BATCH * n, UPDATES), out_shardings=(layout, every),
                   donate_argnums=0)  # fmt: skip
    info = dict(kind="data", preset=name, obs=OBS.get(name, "proprio"), devices=n, seeds=1)
    _time(
        benchmark, step, (train, replay), jax.random.key(1), batch=f"{BATCH * n}x{LENGTH}", **info
    )
