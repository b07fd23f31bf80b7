"""``experiments.train --method memoryless|dcac|dtrpo`` end to end: a debug run per method in a
subprocess (evaluation, checkpoints; the SAC agents from proprio with 2 vmapped seeds, D-TRPO
from pixels), and the checkpoint of a model-free loop state round-tripping exactly."""

from __future__ import annotations

import json
import subprocess
import sys

import jax
import numpy as np
import pytest

from delayjax.checkpoint import Checkpoints
from experiments import schema, train

BASE = [
    "--task", "cartpole_balance", "--preset", "debug", "--seed", "5", "--eval-every", "1",
    "--eval-episodes", "1",
]  # fmt: skip
PROPRIO = ["--obs", "proprio", "--frames", "320", "--report-every", "160", "--seeds", "2"]
PIXELS = [
    "--obs",
    "pixels",
    "--frames",
    "256",
    "--seeds",
    "1",
    "--eval-every",
    "0",
]  # an evaluation episode from pixels takes minutes on a CPU


def _train(flags: list[str], logdir) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "experiments.train", *BASE, *flags, "--logdir", str(logdir)],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def _rows(logdir) -> list[dict]:
    return [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]


@pytest.mark.parametrize(
    ("method", "flags", "seeds", "reports"),
    [("memoryless", PROPRIO, 2, 2), ("dcac", PROPRIO, 2, 2), ("dtrpo", PIXELS, 1, 1)],
)
def test_a_debug_run_of_each_baseline_trains_logs_and_checkpoints(
    tmp_path, method, flags, seeds, reports
):
    out = _train(["--method", method, *flags], tmp_path)
    rows = _rows(tmp_path)
    assert f"agent: model-free, method {method}" in out
    assert f"done: {rows[-1]['frames']} frames" in out
    frames = [r["frames"] for r in rows]
    wanted = int(flags[flags.index("--frames") + 1])
    assert len(rows) == reports and frames == sorted(frames) and frames[-1] >= wanted
    for row in rows:
        schema.validate(row, seeds)
    last = rows[-1]
    assert last["updates"] > 0 and min(last["updates_done"]) > 0
    losses = ("belief_loss", "value_loss") if method == "dtrpo" else ("critic_loss", "alpha")
    evaluated = ("eval_return",) if "--eval-every" not in flags else ()
    for key in ("loss", *evaluated, *losses):
        assert np.all(np.isfinite(last[key])), key
    if method == "dcac":
        assert 0 <= np.mean(last["n_star"]) <= 11 and 0 < np.mean(last["valid_frac"]) <= 1
    config = json.loads((tmp_path / "config.json").read_text())
    assert config["flags"]["method"] == method
    assert ("rollout" if method == "dtrpo" else "window") in config["agent"]
    assert Checkpoints(tmp_path / "checkpoints", create=False).latest_step is not None
    assert (tmp_path / "done").exists()


def test_a_model_free_loop_state_round_trips_through_a_checkpoint(tmp_path):
    argv = [*BASE, "--method", "dcac", *PROPRIO]
    args = train.parse_args(argv)
    loop, _ = train.build(args, train.delay_config(args))
    state = loop.init(jax.random.key(0))
    state, _ = loop.chunk(state)
    expected = jax.device_get(state)
    checkpoints = Checkpoints(tmp_path / "ckpt")
    checkpoints.save(1, state, train.run_config(args))
    like = jax.eval_shape(loop.init, jax.random.key(0))
    restored = checkpoints.restore(like, train.run_config(args))
    leaves_a, tree_a = jax.tree.flatten(expected)
    leaves_b, tree_b = jax.tree.flatten(jax.device_get(restored))
    assert tree_a == tree_b
    for a, b in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(
            np.asarray(jax.random.key_data(a) if _is_key(a) else a),
            np.asarray(jax.random.key_data(b) if _is_key(b) else b),
        )


def _is_key(x) -> bool:
    return hasattr(x, "dtype") and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)
