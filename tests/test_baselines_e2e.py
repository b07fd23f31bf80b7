"""``experiments.train --method memoryless|dcac|dtrpo`` end to end: a debug run per method in a
subprocess (checkpoints; the SAC agents from proprio with 2 vmapped seeds, memoryless with an
evaluation, D-TRPO from pixels)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from delayjax.checkpoint import Checkpoints
from experiments import schema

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
    [
        ("memoryless", [*PROPRIO, "--no-random-baseline"], 2, 2),  # the score line: train_e2e
        ("dcac", [*PROPRIO, "--eval-every", "0"], 2, 2),  # evaluation: as memoryless's
        ("dtrpo", PIXELS, 1, 1),
    ],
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
