"""``experiments.train`` end to end: a debug run in a subprocess, and the same run killed half
way that resumes to a bit-identical state."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import jax
import numpy as np
import pytest

from delayjax.checkpoint import Checkpoints
from experiments import build, flags, schema, train

#: Cheap but complete: a delayed method, 2 vmapped seeds, 2 reports, evaluation, diagnostics.
FLAGS = [
    "--task", "cartpole_balance", "--obs", "proprio", "--preset", "debug",
    "--method", "dreamer", "--frames", "320", "--report-every", "160", "--seeds", "2",
    "--seed", "3", "--checkpoint-every", "1",
]  # fmt: skip
#: Evaluation does not change training (run-only flags): the resumed run skips it.
EVAL = ["--eval-every", "1", "--eval-episodes", "1"]
NO_EVAL = ["--eval-every", "0"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """A whole run from the command line, in its own process (it shares the session's
    compilation cache, tests/conftest.py, with the resumed run below)."""
    logdir = tmp_path_factory.mktemp("straight")
    done = subprocess.run(
        [sys.executable, "-m", "experiments.train", *FLAGS, *EVAL, "--logdir", str(logdir)],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return logdir, done.stdout


def _rows(logdir):
    return [json.loads(line) for line in (logdir / "metrics.jsonl").read_text().splitlines()]


def test_a_debug_run_writes_everything_it_promises(straight):
    logdir, out = straight
    assert "method dreamer (estimated online delay pmf), preset debug" in out
    assert f"run directory: {logdir}" in out and "done: 320 frames" in out
    rows = _rows(logdir)
    assert [r["frames"] for r in rows] == [160, 320]
    for row in rows:
        schema.validate(row, seeds=2)
    assert "eval_return" in rows[-1] and "grad_var" in rows[-1]
    assert rows[-1]["updates"] == int(sum(sum(r["updates_done"]) for r in rows) / 2)
    config = json.loads((logdir / "config.json").read_text())
    assert config["flags"]["method"] == "dreamer" and config["agent"]["batch_length"] == 16
    assert config["loop"]["num_envs"] == 4 and config["argv"][-2:] == ["--logdir", str(logdir)]
    assert config["flags"]["eval_every"] == 1
    assert (logdir / "done").exists()
    ck = Checkpoints(logdir / "checkpoints", create=False)
    meta = ck.meta()
    assert ck.latest_step == 20 and meta["frames"] == 320 and meta["replay"]  # 16-frame chunks
    assert meta["interval"] is None  # saved at a report: no partial totals
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(logdir))
    events.Reload()
    loss = events.Scalars("train/loss")
    assert [e.step for e in loss] == [160, 320]
    np.testing.assert_allclose([e.value for e in loss], [np.mean(r["loss"]) for r in rows], 1e-6)
    assert "dynamics/dyn_loss" in events.Tags()["scalars"]


def test_resume_after_a_kill_is_bit_identical_to_the_straight_run(straight, tmp_path, capsys):
    """The run killed after its first report's checkpoint (chunk 10 of 20) resumes to the same
    parameters, optimiser, replay, environments and keys as the run that went straight on."""
    logdir = tmp_path / "killed"
    shutil.copytree(straight[0], logdir)
    shutil.rmtree(logdir / "checkpoints" / "20")  # what a kill -9 before the end leaves
    (logdir / "done").unlink()
    assert train.main(["--resume", str(logdir), *NO_EVAL]) == 0
    assert "resumed from frame 160 (checkpoint 10)." in capsys.readouterr().out

    args = flags.parse_args(FLAGS)
    loop, _ = build.build(args, build.delay_config(args))
    like = jax.eval_shape(loop.init, jax.random.key(0))
    a = Checkpoints(straight[0] / "checkpoints", create=False).restore(like)
    b = Checkpoints(logdir / "checkpoints", create=False).restore(like)
    leaves_a, leaves_b = jax.tree.leaves(_raw(a)), jax.tree.leaves(_raw(b))
    assert len(leaves_a) == len(leaves_b) > 50
    for x, y in zip(leaves_a, leaves_b, strict=True):
        np.testing.assert_array_equal(x, y)
    rows_a, rows_b = _rows(straight[0]), _rows(logdir)
    assert [r["frames"] for r in rows_b] == [160, 320]  # the row after the checkpoint replaced
    for ra, rb in zip(rows_a, rows_b, strict=True):
        for key in ("loss", "dyn_loss", "updates_done", "grad_var", "pred_kl_d"):
            assert ra[key] == rb[key], key
    assert "eval_return" in rows_a[1] and "eval_return" not in rows_b[1]


def _raw(state):
    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return jax.tree.map(one, state)
