"""``experiments.train`` end to end: a debug run in a subprocess, and the same run resumed half
way (from a damaged last checkpoint) to a bit-identical state."""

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
#: Evaluation does not change training (run-only flags): the resumed run skips it. The random
#: policy's measurement and score line are checked by tests/test_learning.py.
EVAL = ["--eval-every", "1", "--eval-episodes", "1", "--no-random-baseline"]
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
    assert "random policy" not in out.split("score after")[0]  # --no-random-baseline
    assert out.splitlines()[-1].startswith("score after 320 frames: evaluation return ")
    assert "no random policy measured: --no-random-baseline" in out.splitlines()[-1]
    assert not (logdir / "random_policy.json").exists()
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


def _raw(state):
    def one(x):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x = jax.random.key_data(x)
        return np.asarray(x)

    return jax.tree.map(one, state)


# -- damaged checkpoints: the run falls back to the newest readable one ----------------------


def _damaged_copy(straight, tmp_path, step=20):
    logdir = tmp_path / "damaged"
    shutil.copytree(straight[0], logdir)
    (logdir / "done").unlink()
    manifest = logdir / "checkpoints" / str(step) / "state" / "manifest.ocdbt"
    manifest.write_bytes(manifest.read_bytes()[:20])  # a disk that filled up, say
    return logdir


def test_a_damaged_latest_checkpoint_falls_back_to_the_one_before(straight, tmp_path):
    """In its own process, as a user meets it: one clear warning naming the damaged checkpoint,
    which is moved aside (kept), and a resume from the one before it (what a kill after the
    first report leaves, too) that ends bit-identical to the straight run, in the parameters,
    optimiser, replay, environments and keys, and in the metrics of the row it writes again;
    no traceback."""
    logdir = _damaged_copy(straight, tmp_path)
    done = subprocess.run(
        [sys.executable, "-m", "experiments.train", "--resume", str(logdir), *NO_EVAL],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    ck = logdir / "checkpoints"
    assert f"warning: checkpoint {ck / '20'} is damaged: its arrays cannot be read" in done.stderr
    assert f"Moved it to {ck / 'damaged-20'}; resuming from checkpoint 10." in done.stderr
    assert "Traceback" not in done.stderr, done.stderr[-3000:]
    assert "resumed from frame 160 (checkpoint 10)." in done.stdout
    assert (ck / "damaged-20" / "state").is_dir()  # nothing is lost
    args = flags.parse_args(FLAGS)
    loop, _ = build.build(args, build.delay_config(args))
    like = jax.eval_shape(loop.init, jax.random.key(0))
    a = Checkpoints(straight[0] / "checkpoints", create=False).restore(like)
    b = Checkpoints(ck, create=False).restore(like)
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


def test_a_named_damaged_checkpoint_is_one_error_offering_the_previous(straight, tmp_path, capsys):
    logdir = _damaged_copy(straight, tmp_path)
    assert train.main(["--resume", str(logdir), "--from-step", "20", *NO_EVAL]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: cannot resume: checkpoint {logdir / 'checkpoints' / '20'} ")
    assert "is damaged: its arrays cannot be read (ValueError: DATA_LOSS" in err
    assert err.endswith(f"Continue from another: --resume {logdir} --from-step 10")
    assert "\n" not in err
    manifest = logdir / "checkpoints" / "10" / "state" / "manifest.ocdbt"
    manifest.unlink()
    assert train.main(["--resume", str(logdir), *NO_EVAL]) == 2
    err = capsys.readouterr().err
    assert "cannot resume: every checkpoint of the run is damaged: checkpoint" in err
    assert (logdir / "checkpoints" / "20").is_dir()  # nothing moved when nothing is readable


# -- signals: a word at once, a prompt exit ---------------------------------------------------


def _start(logdir, *extra):
    return subprocess.Popen(
        [sys.executable, "-m", "experiments.train", *FLAGS, *NO_EVAL, "--logdir", str(logdir),
         *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )  # fmt: skip


def _wait_for(proc, text, timeout=600):
    """Reads ``proc``'s stdout up to the first line containing ``text``."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stdout.readline()
        if text in line:
            return line
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"{text!r} never came; stderr: {proc.stderr.read()[-2000:]}")


def test_ctrl_c_while_compiling_quits_at_once_saying_nothing_is_saved(tmp_path):
    import signal
    import time

    # A plan not compiled before (another replay size) and no cache: the first chunk compiles.
    proc = _start(tmp_path / "run", "--frames", "4800", "--compilation-cache", "off")
    _wait_for(proc, "compiling and running the first chunk")
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err[-2000:]
    assert time.monotonic() - t0 < 15
    assert "nothing has been trained since the start, so there is nothing to save" in err
    assert not list((tmp_path / "run" / "checkpoints").glob("[0-9]*"))


def test_ctrl_c_after_a_report_saves_the_chunk_and_exits_promptly(straight, tmp_path):
    """The straight run's programs (cached by its fixture), so the first report comes soon;
    the signal lands in the ten chunks after it (seconds of work), long before the end."""
    import signal
    import time

    logdir = tmp_path / "run"
    proc = _start(logdir, "--checkpoint-every", "1000")
    _wait_for(proc, "frames       160")
    proc.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-2000:]
    assert time.monotonic() - t0 < 30
    assert "interrupted: stopping after the current chunk (about " in err
    assert "press Ctrl-C again to quit without saving" in err
    assert f"continue with --resume {logdir}." in err
    ck = Checkpoints(logdir / "checkpoints", create=False)
    # the chunk after the report (or the report's own, if the signal came before its end)
    assert 10 <= ck.latest_step < 20 and ck.meta()["frames"] == 16 * ck.latest_step
    assert not (logdir / "done").exists()
