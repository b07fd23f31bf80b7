"""The fidelity benchmark's cost column, measured in one run: seconds per world-model update of
every variant (pytest-benchmark).

``experiments.fidelity`` times each variant while it trains, so its "update time / dreamer"
column compares runs made at different times, some beside other work. Here every variant's
update is timed in one process, one after the other, on the same recorded data and sizes as
the ``cpu`` size (debug model, 3 vmapped seeds, batches of 16 x 32): a jitted scan of
``CHUNK`` updates (sample windows, world-model loss, gradient, optimiser), compiled before the
rounds. ``extra_info`` carries the variant, the action delay, the updates per call and the
tree's transitions per training step (``experiments.fidelity.run.cost``). Environment:

- ``DELAYJAX_BENCH_FIDELITY_DELAYS``: action delays ``D`` of U[0, D] (default ``4``),
- ``DELAYJAX_BENCH_FIDELITY_VARIANTS``: variant names (default: all 19),
- ``DELAYJAX_BENCH_FIDELITY_CHUNK``: updates per timed call (default 5).

Run: ``MUJOCO_GL=osmesa pytest benchmarks/test_fidelity_cost.py --benchmark-only``, then
``python benchmarks/report_fidelity_cost.py <json or jsonl>``.
"""

from __future__ import annotations

import dataclasses
import os

import jax
import pytest

from delayjax.delays import DelayConfig, uniform
from delayjax.dreamer import preset
from experiments.fidelity import bench, run, variants

SIZE = run.SIZES["cpu"]
DELAYS = [int(d) for d in os.environ.get("DELAYJAX_BENCH_FIDELITY_DELAYS", "4").split(",") if d]
_NAMES = os.environ.get("DELAYJAX_BENCH_FIDELITY_VARIANTS")
VARIANTS = variants.by_name(_NAMES.split(",") if _NAMES else None)
CHUNK = int(os.environ.get("DELAYJAX_BENCH_FIDELITY_CHUNK", "5"))
BUDGET = dataclasses.replace(SIZE.budget, chunk=CHUNK)
OBS_DELAY = 8
TASK = SIZE.tasks[0]
#: Recorded episodes: enough steps for windows of the budget's length; the values do not change
#: the cost, only the shapes do.
TRAIN_ENVS, STEPS = 4, 2 * SIZE.budget.length + OBS_DELAY


@pytest.fixture(scope="module", params=DELAYS, ids=lambda d: f"act{d}")
def recorded(request):
    d = request.param
    delay = DelayConfig(obs_delay=uniform(OBS_DELAY), action_delay=uniform(d))
    base, rec = run.recorder(TASK, SIZE.obs, delay)
    return d, delay, base, jax.block_until_ready(rec(jax.random.key(0), TRAIN_ENVS, STEPS))


@pytest.mark.parametrize("variant", VARIANTS, ids=lambda v: v.name)
def test_fidelity_update(benchmark, recorded, variant):
    d, delay, base, train = recorded
    agent = variant.agent(preset(SIZE.preset), base.observation_shape, base.action_size, delay)
    states, chunk = bench.trainer(agent, train, BUDGET, jax.random.key(1))
    key = jax.random.key(2)
    states = jax.block_until_ready(chunk(states, key)[0])  # compiled (and warm) before timing

    def call():
        return jax.block_until_ready(chunk(states, key))

    benchmark.extra_info.update(
        variant=variant.name,
        action_delay=d,
        obs_delay=OBS_DELAY,
        updates_per_call=CHUNK,
        seeds=BUDGET.seeds,
        batch=f"{BUDGET.batch}x{BUDGET.length}",
        transitions=run.cost(variant, d, BUDGET.length),
    )
    benchmark.pedantic(call, rounds=3, iterations=1)
