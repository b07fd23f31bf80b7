"""``experiments.train``: flags and their errors, the plan, the metrics rows, NaN stops."""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import io
import json
import os
import re
import signal
import subprocess
import sys
import time

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from delayjax import methods
from delayjax.checkpoint import CheckpointError
from experiments import build, flags, job, rows, rundir, schema, train
from experiments.progress import Progress, format_duration, render


def test_train_defaults_are_the_papers_protocol(capsys):
    assert train.main(["--task", "finger_spin", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "task finger_spin, observation delay 0..8, action delay 0..4 (per_message)" in out
    assert "environment: MJX finger_spin, fast physics, obs pixels (64, 64, 3), 2 actions" in out
    assert "500 agent steps per episode, 16 envs" in out
    want = "method expected (K=4, exact model, closed_loop prior, mean state, estimated online"
    assert want in out
    # 10,494,158 (the official count) + the actor's and critic's inputs of 12 actions x 2
    assert "preset size12m, 10,503,366 parameters, bfloat16 compute, batch 16x64" in out
    assert "train ratio 512 (8 updates per 1 env steps)" in out
    # 1M frames = 31,250 env steps of 16 envs x 2 frames; reports every 10k frames (312.5 env
    # steps -> 312 blocks of one env step), cut into 10 chunks of 32 blocks (1,024 frames).
    assert "plan: 1,000,448 frames in 98 reports of 10,240 frames and 2560 updates" in out
    assert "(977 chunks of 1,024 frames)" in out
    assert "obs: uint8[64,64,3]" in out and "deter: bfloat16[2048]" in out


def test_debug_preset_defaults_are_a_short_cpu_run(capsys):
    assert train.main(["--task", "walker_walk", "--preset", "debug", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "6 actions" in out and "4 envs" in out and "preset debug" in out
    assert "train ratio 32 (2 updates per 1 env steps)" in out
    # 2000 frames = 250 env steps of 4 envs x 2 frames; a report every ~500 frames (62 blocks
    # of one env step -> 9 chunks of 7 blocks = 504 frames)
    assert "plan: 2,016 frames in 4 reports of 504 frames and 126 updates" in out
    assert "(36 chunks of 56 frames)" in out
    assert "float32 compute" in out


@pytest.mark.parametrize(
    ("frames", "envs", "repeat", "block", "report", "want"),
    [
        (4000, 4, 2, 1, None, (72, 9, 7, 56)),
        (1_000_000, 16, 2, 1, None, (977, 10, 32, 1024)),
        (1000, 2, 1, 4, 100, (63, 6, 2, 16)),  # 12 blocks per report: 6 chunks of 2
        (1000, 2, 1, 4, 4, (125, 1, 1, 8)),  # reports shorter than a block: one per block
        (300, 4, 2, 1, 4000, (1, 10, 50, 400)),  # one report longer than the run
    ],
)
def test_plan_cuts_frames_into_whole_chunks_and_reports(frames, envs, repeat, block, report, want):
    args = argparse.Namespace(
        frames=frames, num_envs=envs, action_repeat=repeat, report_every=report
    )
    plan = build.make_plan(args, block)
    assert (
        plan.chunks,
        plan.chunks_per_report,
        plan.blocks_per_chunk,
        plan.frames_per_chunk,
    ) == want
    assert plan.frames >= frames and plan.frames - frames < plan.frames_per_chunk
    assert plan.frames_per_chunk == plan.blocks_per_chunk * block * envs * repeat
    reports = [i for i in range(plan.chunks) if plan.is_report(i)]
    assert reports[-1] == plan.chunks - 1 and len(reports) == plan.reports


def test_delayed_method_describes_its_agent_and_replay(capsys):
    argv = ["--task", "cartpole_balance", "--obs", "proprio", "--preset", "debug"]
    more = ["--prior", "open_loop", "--expected-state", "sample", "--execution-model", "paper"]
    assert train.main([*argv, "--method", "expected", "--K", "2", *more, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "method expected (K=2, paper model, open_loop prior, sample state, estimated" in out
    assert "action_buffer: float32[12,1]" in out and "valid: bool[]" in out
    assert flags.parse_args([*argv, "--method", "expected", "--remat"]).remat
    assert not flags.parse_args([*argv, "--method", "expected"]).remat
    assert train.main([*argv, "--method", "latent", "--true-pmf", "--dry-run"]) == 0
    assert "method latent (true delay pmf)" in capsys.readouterr().out
    assert train.main([*argv, "--method", "oracle", "--dry-run"]) == 0
    assert "method oracle (no delays applied)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--frames", "0"], "--frames must be >= 1, got 0"),
        (["--num-envs", "0"], "--num-envs must be >= 1, got 0"),
        (["--seeds", "0"], "--seeds must be >= 1, got 0"),
        (["--eval-episodes", "0"], "--eval-episodes must be >= 1, got 0"),
        (["--K", "0"], "--K must be >= 1, got 0"),
        (["--keep-checkpoints", "0"], "--keep-checkpoints must be >= 1, got 0"),
        (["--report-every", "0"], "--report-every must be >= 1, got 0"),
        (["--eval-every", "-1"], "--eval-every must be >= 0, got -1"),
        (["--checkpoint-every", "0"], "--checkpoint-every must be >= 1, got 0"),
        (["--action-delay", "uniform:-3"], "bad delay spec 'uniform:-3': dmax must be a non-neg"),
        (["--action-delay", "triangle:3"], "bad delay spec 'triangle:3'; valid forms: uniform"),
        (["--obs-delay", "pmf:0.5,0.2"], "pmf"),
        (["--action-repeat", "0"], "action_repeat must be in 1..1000, got 0"),
        (["--train-ratio", "0.001"], "no block of <= 64 env steps realises"),
        (["--logdir", "a", "--resume", "b"], "--logdir a and --resume b name different runs"),
    ],
)
def test_bad_flags_are_clear_errors(argv, message, capsys):
    assert train.main([*argv, "--preset", "debug", "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--method", "sac"], "invalid choice: 'sac'"),
        (["--task", "finger_spn"], "walker_run"),
        (["--execution-model", "mean"], "'paper', 'exact', 'collapsed'"),
        (["--prior", "open"], "'closed_loop', 'open_loop', 'open_loop_eq3'"),
        (["--expected-state", "mode"], "choose from 'mean', 'sample'"),
        (["--obs", "rgb"], "choose from 'pixels', 'proprio'"),
        (["--delay-mode", "sometimes"], "per_message"),
        (["--frames", "many"], "invalid int value: 'many'"),
    ],
)
def test_unknown_choices_list_the_valid_ones(argv, message, capsys):
    with pytest.raises(SystemExit) as err:
        train.main(argv)
    assert err.value.code == 2
    assert message in capsys.readouterr().err


def test_resume_of_a_missing_or_foreign_directory_is_a_clear_error(tmp_path, capsys):
    assert train.main(["--resume", str(tmp_path / "nope")]) == 2
    assert "cannot resume: " in capsys.readouterr().err
    (tmp_path / "config.json").write_text("[1, 2]")
    assert train.main(["--resume", str(tmp_path)]) == 2
    assert "is not a run config" in capsys.readouterr().err


def test_resume_takes_the_saved_flags_and_names_a_changed_one(tmp_path, capsys):
    saved = flags.parse_args(["--task", "cartpole_balance", "--obs", "proprio", "--K", "2"])
    (tmp_path / "config.json").write_text(json.dumps({"flags": vars(saved)}))
    args = flags.parse_args(["--resume", str(tmp_path), "--keep-checkpoints", "5"])
    assert (args.task, args.obs, args.K, args.frames) == ("cartpole_balance", "proprio", 2, 10**6)
    assert args.logdir == str(tmp_path) and args.keep_checkpoints == 5
    assert flags.parse_args(["--resume", str(tmp_path), "--K", "2"]).K == 2  # same value: fine
    with pytest.raises(ValueError, match=r"flags differ .*K: 2 -> 4; task: 'cartpole_balance'"):
        flags.parse_args(["--resume", str(tmp_path), "--K", "4", "--task", "walker_walk"])
    assert train.main(["--resume", str(tmp_path), "--method", "oracle"]) == 2
    assert "method: 'expected' -> 'oracle'" in capsys.readouterr().err


def _chunk_metrics(seeds, loss, updates=3.0):
    m = dict(
        loss=np.full(seeds, loss), dyn_loss=np.full(seeds, 1.5), rec_loss=np.full(seeds, 2.0),
        updates_done=np.full(seeds, updates), episodes=np.full(seeds, 1.0),
        return_sum=np.full(seeds, 10.0), length_sum=np.full(seeds, 500.0),
    )  # fmt: skip
    return m


def test_interval_weights_means_by_updates_and_sums_episodes():
    rng = np.random.default_rng(0)
    interval, parts = rows.Interval(), []
    for _ in range(4):
        m = dict(
            loss=rng.normal(size=2), updates_done=rng.integers(0, 5, 2).astype(float),
            episodes=rng.integers(0, 3, 2).astype(float), return_sum=rng.normal(size=2),
        )  # fmt: skip
        parts.append(m)
        interval.add(m, frames=40, seconds=0.5)
    w = np.array([p["updates_done"] for p in parts])
    want = (np.array([p["loss"] for p in parts]) * w).sum(0) / np.maximum(w.sum(0), 1)
    np.testing.assert_allclose(interval.means()["loss"], want)
    np.testing.assert_allclose(interval.sums["episodes"], sum(p["episodes"] for p in parts))
    assert interval.frames == 160 and interval.seconds == 2.0


@pytest.mark.parametrize("seeds", [1, 3])
def test_report_rows_follow_the_schema(seeds):
    rng = np.random.default_rng(seeds)
    interval = rows.Interval()
    m = {k: rng.random(seeds) for k in ("loss", "dyn_loss", "rec_loss", "kl", "grad_norm")}
    counts = dict(updates_done=np.full(seeds, 4.0), episodes=np.full(seeds, 2.0))
    sums = dict(return_sum=rng.random(seeds), length_sum=np.full(seeds, 9.0))
    interval.add({**m, **counts, **sums}, 80, 2.0)
    diag = {k: rng.random(seeds) for k in ("pred_kl_1", "pred_kl_d", "grad_var")}
    evaluation = rng.random((seeds, 3)) if seeds > 1 else rng.random(3)
    row = rows.report_row(interval, 800, 40, 12.5, seeds, diag, evaluation)
    schema.validate(json.loads(json.dumps(row)), seeds)
    np.testing.assert_allclose(row["eval_return"], np.atleast_2d(evaluation).mean(-1))
    assert row["fps"] == pytest.approx(80 * seeds / 2.0) and row["ups"] == pytest.approx(2.0)
    np.testing.assert_allclose(row["loss"], m["loss"])
    tb = rows.tensorboard_scalars(row)
    assert tb["dynamics/pred_kl_d"] == pytest.approx(np.mean(diag["pred_kl_d"]))
    assert tb["return/eval_return"] == pytest.approx(np.mean(row["eval_return"]))
    assert tb["train/loss"] == pytest.approx(np.mean(m["loss"])) and "speed/fps" in tb
    line = rows.summary_line(row, 8)
    assert "frames       800" in line and "kl8" in line and "eval" in line


def test_schema_rejects_rows_that_break_it():
    row = dict(schema=2, frames=10, updates=2, elapsed_s=1.0, fps=1.0, ups=1.0, compile_s=0.5,
               train_return=None, episodes=[0.0], updates_done=[2.0], loss=[1.0])  # fmt: skip
    schema.validate(row, 1)
    for bad, message in [
        (dict(row, loss=[1.0, 2.0]), "loss must be a list of 1 numbers"),
        (dict(row, dyn_loss=[float("nan")]), "dyn_loss is not finite"),
        (dict(row, mystery=[1.0]), "undocumented field 'mystery'"),
        (dict(row, frames=1.5), "frames must be a non-negative int"),
        (dict(row, schema=0), "schema 0"),
        ({k: v for k, v in row.items() if k != "updates"}, "lacks ['updates']"),
    ]:
        with pytest.raises(ValueError, match=message.replace("[", r"\[").replace("]", r"\]")):
            schema.validate(bad, 1)
    assert "| `grad_var` | seed |" in schema.markdown()


class _FakeLoop:
    """Stands in for ``Loop`` in ``job.run``: chunk metrics from a list, no JAX programs."""

    class _State:
        def __init__(self, n):
            self.train = argparse.Namespace(updates=jnp.asarray(n))
            self.episode_return, self.episode_length = np.full(2, 5.0), np.full(2, n)

    def __init__(self, losses):
        self.losses = list(losses)
        self.config = argparse.Namespace(diag_steps=8)
        self.calls = 0

    def init(self, key):
        return self._State(0)

    def chunk(self, state):
        self.calls += 1
        return self._State(3 * self.calls), _chunk_metrics(1, self.losses.pop(0))

    def diagnose(self, state, key):
        return dict(grad_var=np.ones(1), pred_kl_1=np.ones(1), pred_kl_d=np.ones(1))


def test_a_nan_loss_stops_the_run_naming_step_loss_and_checkpoint(tmp_path, capsys, monkeypatch):
    saved = []
    monkeypatch.setattr(rundir.RunDir, "save", lambda self, done, *a: saved.append(done))
    # the stand-in save "writes" chunk 2 (a fresh run checks the directory holds none first)
    monkeypatch.setattr(
        rundir.Checkpoints, "latest_step", property(lambda self: 2 if saved else None)
    )
    argv = ["--preset", "debug", "--logdir", str(tmp_path), "--eval-every", "0"]
    args = flags.parse_args([*argv, "--checkpoint-every", "1"])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    info = build.RunParts(
        preset="debug", env=None, plan=plan, eval_env=None, eval_steps=0, episode_steps=500
    )
    loop = _FakeLoop([1.0, 2.0, 3.0, float("nan"), 5.0, 6.0])
    monkeypatch.setattr(job, "full_config", lambda *a: {"flags": {}})
    assert job.run(loop, args, info, []) == 1
    err = capsys.readouterr().err
    assert "non-finite loss (seeds [0]) in the chunk ending at frame 224 (update 12)" in err
    assert f"last good checkpoint: {tmp_path / 'checkpoints' / '2'} (frame 112)" in err
    assert loop.calls == 4 and saved == [2]  # stopped at once; the NaN state was not saved
    logged = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert [r["frames"] for r in logged] == [112] and not (tmp_path / "done").exists()


class _InterruptedLoop(_FakeLoop):
    """Ctrl-C arrives while the third chunk runs (after XLA took its input state); the chunk
    takes long enough for the main thread's handler to run before it returns."""

    def chunk(self, state):
        if self.calls == 2:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.5)
        return super().chunk(state)


def test_ctrl_c_saves_the_last_finished_chunk_and_says_how_to_resume(tmp_path, capsys, monkeypatch):
    saved = []
    monkeypatch.setattr(rundir.RunDir, "save", lambda self, done, *a: saved.append((done, a[-1])))
    monkeypatch.setattr(job, "full_config", lambda *a: {"flags": {}})
    args = flags.parse_args(["--preset", "debug", "--logdir", str(tmp_path), "--eval-every", "0"])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    loop = _InterruptedLoop([1.0] * 6)
    assert job.run(loop, args, build.RunParts("debug", None, plan, None, 0, 500), []) == 130
    err = capsys.readouterr().err
    assert "stopping after the current chunk (" in err and "press Ctrl-C again" in err
    assert f"interrupted: saved frame 168 to {tmp_path / 'checkpoints'}" in err
    assert f"continue with --resume {tmp_path}" in err
    assert loop.calls == 3 and [d for d, _ in saved] == [3] and not (tmp_path / "done").exists()
    # the half-finished report's totals go with the checkpoint, so the resumed row is whole
    interval = rows.Interval.from_json(saved[0][1].to_json())
    assert interval.frames == 56 and interval.updates.tolist() == [3.0]
    np.testing.assert_allclose(interval.means()["loss"], [1.0])


def test_a_fresh_run_refuses_a_directory_that_holds_a_run(tmp_path):
    args = flags.parse_args(["--preset", "debug", "--logdir", str(tmp_path)])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    (tmp_path / "metrics.jsonl").write_text('{"frames": 1}\n')
    (tmp_path / "done").write_text("")
    run = rundir.RunDir(args, plan.frames_per_chunk)  # no checkpoint: the old logs are cleared
    assert not (tmp_path / "metrics.jsonl").exists() and not (tmp_path / "done").exists()
    run.checkpoints.save(4, {"x": np.ones(3)}, {})
    run.close()
    with pytest.raises(CheckpointError, match=r"already holds a run .* frame 224.*--resume"):
        rundir.RunDir(args, plan.frames_per_chunk)


def test_rewind_keeps_rows_up_to_the_checkpoint_and_drops_a_torn_line(tmp_path):
    args = flags.parse_args(["--preset", "debug", "--logdir", str(tmp_path)])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    run = rundir.RunDir(args, plan.frames_per_chunk)
    written = [dict(frames=f, fps=1.0, ups=1.0, loss=[float(f)]) for f in (112, 224, 336)]
    text = "".join(json.dumps(r) + "\n" for r in written) + '{"frames": 44'
    (tmp_path / "metrics.jsonl").write_text(text)
    run.rewind(224)
    kept = [json.loads(x) for x in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert kept == written[:2] and len(list(tmp_path.glob("events.out.tfevents.*"))) == 1
    run.close()


def test_progress_bar_text_rates_and_eta():
    now = [0.0]
    out = io.StringIO()
    bar = Progress(1000, stream=out, enabled=True, clock=lambda: now[0], window=2)
    assert "- fps" in bar.update(0, 0, {"loss": 3.0})
    now[0] = 10.0
    line = bar.update(100, 50, {"return": 12.5, "loss": float("nan")})
    assert "100/1,000 frames  10.0 fps  5.00 upd/s  ETA 1:30  return 12.5" in line
    assert "loss" not in line and out.getvalue().count("\r\x1b[K") == 2
    for t, f in ((20.0, 300), (30.0, 600)):
        now[0] = t
        line = bar.update(f, 0, {})
    assert "25.0 fps" in line  # window of the last two steps: (600 - 100) / 20 s
    assert format_duration(3725) == "1:02:05" and format_duration(float("nan")) == "?"
    assert render(5, 10, 1.0, 1.0, 5.0, {}, width=4).startswith("[##..] 5/10 frames")
    quiet = io.StringIO()
    Progress(10, stream=quiet).update(5, 1, {})
    assert quiet.getvalue() == ""  # not a terminal: no bar


def test_module_entry_point_runs():
    done = subprocess.run(
        [sys.executable, "-m", "experiments.train", "--task", "walker_walk", "--dry-run"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr
    assert "plan:" in done.stdout


# -- the front door: flags before JAX, the run directory by default, finished runs -----------


def test_flag_choices_are_the_librarys_own():
    """The flags, the environments and the delay laws use the very tuples of the JAX-free
    ``delayjax.options`` and ``delayjax.delay_specs``; the presets' names are kept equal to
    the preset table (which needs JAX: its optimiser settings)."""
    from delayjax import envs, options
    from delayjax.delays import distributions
    from delayjax.dreamer import PRESETS

    assert flags.TASKS is options.TASKS is envs.TASKS and flags.OBS is envs.dmc.OBS
    assert flags.PHYSICS is envs.physics.PHYSICS and tuple(sorted(PRESETS)) == flags.PRESETS
    assert flags.SPEC_FORMS is distributions.SPEC_FORMS
    assert flags.MAX_ACTION_REPEAT == envs.dmc.MAX_ACTION_REPEAT


def test_the_method_and_option_lists_have_one_source():
    """The flags, the agents and the execution models use the very tuples of the JAX-free
    ``delayjax.methods`` and ``delayjax.options``."""
    from delayjax import methods, options
    from delayjax.dreamer.beliefs import BELIEF, BELIEFS
    from delayjax.dreamer.delayed import EXPECTED_STATES, PRIORS
    from delayjax.expected import EXPECTED_MODELS

    assert flags.METHODS is methods.NAMES and flags.BELIEFS is options.BELIEFS is BELIEFS
    assert flags.EXPECTED_MODELS is options.EXPECTED_MODELS is EXPECTED_MODELS
    assert flags.PRIORS is options.PRIORS is PRIORS
    assert flags.EXPECTED_STATES is options.EXPECTED_STATES is EXPECTED_STATES
    assert tuple(BELIEF) == BELIEFS  # every belief name has its strategy object


_SPEC_PARTS = ["uniform", "constant", "geometric", "pmf", "poisson", "", "3", "-1", "0", "x"]


@settings(max_examples=300, deadline=None)
@example("geometric:-1:")  # a bad dmax and a bad p: the conversion error comes first
@given(
    st.one_of(
        st.builds(
            lambda kind, args: ":".join([kind, *args]),
            st.sampled_from(_SPEC_PARTS[:5]),
            st.lists(
                st.one_of(
                    st.integers(-3, 12).map(str),
                    st.floats(-0.5, 1.5).map(lambda x: f"{x:.3g}"),
                    st.sampled_from(["nan", "inf", "", "a", "0.5,0.5", "0.2,0.3,0.5", "1,0"]),
                ),
                max_size=3,
            ),
        ),
        st.text(max_size=12),
    )
)
def test_delay_specs_are_read_as_the_pmf_constructors_build_them(spec):
    """The plain-Python grammar (``delay_specs.read_spec``, which the flags check with) accepts
    exactly the specs whose law the numpy constructors build from the spec split by hand, with
    the same largest delay, and ``delays.parse`` gives that law."""
    from delayjax.delays import distributions as d

    kind, _, rest = str(spec).strip().partition(":")
    args = rest.split(":") if rest else []
    build = {
        ("uniform", 1): lambda a: d.uniform(int(a[0])),
        ("constant", 1): lambda a: d.constant(int(a[0])),
        ("geometric", 2): lambda a: d.geometric(int(a[0]), float(a[1])),
        ("pmf", 1): lambda a: d.from_pmf([float(x) for x in a[0].split(",")]),
    }.get((kind, len(args)))
    try:
        want = None if build is None else np.asarray(build(args))
    except ValueError:
        want = None
    if want is None:
        with pytest.raises(ValueError, match="bad delay spec") as mine:
            flags.check_delay_spec(spec)
        with pytest.raises(ValueError, match="bad delay spec") as library:
            d.parse(spec)
        assert str(mine.value) == str(library.value)
    else:
        assert flags.check_delay_spec(spec) == want.size - 1
        np.testing.assert_array_equal(np.asarray(d.parse(spec)), want)


def test_a_bad_flag_is_refused_before_jax_is_imported():
    code = (
        "import sys; from experiments import train; "
        "codes = [train.main(a) for a in (['--frames', '0'], ['--action-delay', 'uniform:x'], "
        "['--action-repeat', '0'], ['--no-logdir', '--logdir', 'x'], ['--from-step', '3'], "
        "['--delay-mode', 'per_episode'])]; "
        "assert codes == [2] * 6, codes; "
        "heavy = [m for m in ('jax', 'mujoco', 'flax', 'delayjax.dreamer') if m in sys.modules]; "
        "assert not heavy, heavy"
    )
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )
    assert done.returncode == 0, done.stderr
    err = done.stderr.splitlines()
    assert err[0] == "error: --frames must be >= 1, got 0"
    assert err[1].startswith("error: bad delay spec 'uniform:x'")
    assert err[2] == "error: --action-repeat: action_repeat must be in 1..1000, got 0"
    assert err[3] == "error: --no-logdir saves nothing, so it cannot go with --logdir"
    assert err[4].startswith("error: --from-step N needs --resume DIR")
    assert err[5].startswith("error: --method expected models the execution chain, but with")


def test_a_run_directory_is_made_by_default(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    seen = []
    monkeypatch.setattr(job, "main", lambda args, argv: seen.append(args.logdir) or 0)
    argv = ["--task", "walker_walk", "--method", "dreamer"]
    assert train.main(argv) == 0
    assert train.main([*argv, "--no-logdir"]) == 0
    assert train.main([*argv, "--dry-run"]) == 0
    assert train.main([*argv, "--logdir", "mine"]) == 0
    first, none, dry, mine = seen
    assert none is None and dry is None and mine == "mine"
    assert re.fullmatch(r"runs/walker_walk-dreamer-\d{8}-\d{6}", first), first
    when = datetime.datetime(2026, 12, 18, 7, 5, 9)
    args = flags.parse_args(argv)
    name = flags.default_logdir(args, when)
    assert name == "runs/walker_walk-dreamer-20261218-070509"
    (tmp_path / name).mkdir(parents=True)
    assert flags.default_logdir(args, when) == name + "-2"  # never an existing directory


def test_resume_of_a_finished_run_says_so_and_touches_nothing(tmp_path, capsys, monkeypatch):
    args = flags.parse_args(["--task", "cartpole_balance", "--obs", "proprio", "--frames", "900"])
    (tmp_path / "config.json").write_text(json.dumps({"flags": vars(args)}))
    (tmp_path / "metrics.jsonl").write_text('{"frames": 900}\n')
    (tmp_path / "done").write_text("")
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    monkeypatch.setattr(job, "main", lambda *a: pytest.fail("a finished run was resumed"))
    assert train.main(["--resume", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"{tmp_path} is a finished run (900 frames" in out and "nothing to do" in out
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in tmp_path.iterdir()}
    assert after == before


def test_compilation_cache_directory_follows_flag_environment_and_home(tmp_path):
    from experiments import runtime

    env = {"XDG_CACHE_HOME": str(tmp_path / "xdg")}
    assert runtime.cache_dir(None, env) == tmp_path / "xdg" / "delayjax" / "xla"
    env["JAX_COMPILATION_CACHE_DIR"] = str(tmp_path / "jax")
    assert runtime.cache_dir(None, env) == tmp_path / "jax"
    assert runtime.cache_dir(str(tmp_path / "flag"), env) == tmp_path / "flag"
    assert runtime.cache_dir("off", env) is None
    home = runtime.cache_dir(None, {})
    assert home.parts[-3:] == (".cache", "delayjax", "xla")


def test_compile_clock_counts_compilation_not_execution():
    import jax
    import jax.numpy as jnp

    from experiments.runtime import CompileClock

    clock = CompileClock().install()
    try:
        f = jax.jit(lambda x: jnp.sin(x) @ jnp.cos(x).T + x.sum())
        x = jnp.asarray(np.random.default_rng(0).normal(size=(64, 64)), jnp.float32)
        f(x).block_until_ready()
        compiled = clock.total
        for _ in range(20):
            f(x).block_until_ready()
        assert compiled > 0 and clock.total == compiled  # cached executable: nothing more
        jax.jit(lambda x: x * 3.0)(x).block_until_ready()
        assert clock.total > compiled
    finally:
        clock.remove()


def test_the_interval_leaves_compilation_out_of_its_rates():
    interval = rows.Interval()
    m = dict(loss=np.ones(1), updates_done=np.full(1, 10.0), episodes=np.zeros(1))
    interval.add(m, frames=100, seconds=60.0, compile_s=50.0)
    interval.add(m, frames=100, seconds=10.0)
    assert interval.seconds == pytest.approx(20.0) and interval.compile_s == pytest.approx(50.0)
    row = rows.report_row(interval, 200, 20, 70.0, 1, {}, None)
    assert row["fps"] == pytest.approx(10.0) and row["ups"] == pytest.approx(1.0)
    assert row["compile_s"] == pytest.approx(50.0)
    assert "(compile 50.0s)" in rows.summary_line(row, 8)
    again = rows.Interval.from_json(json.loads(json.dumps(interval.to_json())))
    assert again.compile_s == pytest.approx(50.0) and again.seconds == pytest.approx(20.0)


def test_the_bar_says_compiling_until_a_rate_is_known():
    now = [0.0]
    bar = Progress(1000, stream=io.StringIO(), enabled=True, clock=lambda: now[0])
    assert "ETA compiling" in bar.update(0, 0, {})
    now[0] = 4.0
    assert "ETA 0:36" in bar.update(100, 10, {})


class _StuckLoop(_FakeLoop):
    """The third chunk gets ``signals`` Ctrl-Cs and runs on until ``release`` is set."""

    def __init__(self, losses, signals=2):
        super().__init__(losses)
        self.signals = signals
        self.release = __import__("threading").Event()

    def chunk(self, state):
        if self.calls == 2:
            for _ in range(self.signals):
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.3)
            self.release.wait(30)
        return super().chunk(state)


def test_a_second_ctrl_c_quits_at_once_without_saving(tmp_path, capsys, monkeypatch):
    saved = []
    monkeypatch.setattr(rundir.RunDir, "save", lambda self, done, *a: saved.append(done))
    monkeypatch.setattr(job, "full_config", lambda *a: {"flags": {}})
    args = flags.parse_args(["--preset", "debug", "--logdir", str(tmp_path), "--eval-every", "0"])
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    loop = _StuckLoop([1.0] * 6)
    t0 = time.perf_counter()
    assert job.run(loop, args, build.RunParts("debug", None, plan, None, 0, 500), []) == 130
    assert time.perf_counter() - t0 < 10  # the stuck chunk was not waited for
    loop.release.set()
    err = capsys.readouterr().err
    assert "stopping after the current chunk (" in err
    assert "interrupted again: quitting without saving; no checkpoint saved yet" in err
    time.sleep(0.5)  # the worker wakes, sees that the main thread left, and saves nothing
    assert saved == [] and loop.calls == 3


def test_ctrl_c_with_nothing_to_save_quits_at_once(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(job, "full_config", lambda *a: {"flags": {}})
    plan = build.Plan(chunks=6, chunks_per_report=2, blocks_per_chunk=1, frames_per_chunk=56)
    for argv, message in [
        (["--no-logdir"], "quitting now (--no-logdir: nothing is saved)"),
        (["--logdir", str(tmp_path)], "nothing has been trained since the start, so there is"),
    ]:
        args = flags.parse_args(["--preset", "debug", "--eval-every", "0", *argv])
        loop = _StuckLoop([1.0] * 6, signals=1)
        loop.calls = 2  # the first chunk is the stuck one: Ctrl-C while it compiles
        assert job.run(loop, args, build.RunParts("debug", None, plan, None, 0, 500), []) == 130
        loop.release.set()
        assert message in capsys.readouterr().err


@pytest.mark.parametrize("verbose", [False, True])
def test_xla_logs_are_quiet_unless_verbose(verbose):
    """XLA's C++ log (here made to talk at verbosity 1) is silenced before JAX loads."""
    code = (
        f"from experiments import runtime; runtime.quiet_logs({verbose}); "
        "import jax.numpy as jnp; print(float((jnp.ones(3) + 1).sum()))"
    )
    env = {k: v for k, v in os.environ.items() if k != "TF_CPP_MIN_LOG_LEVEL"}
    env.update(TF_CPP_MAX_VLOG_LEVEL="1", TF_CPP_MIN_LOG_LEVEL="0" if verbose else "")
    if not verbose:
        env.pop("TF_CPP_MIN_LOG_LEVEL")
    done = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0 and done.stdout.strip() == "6.0", done.stderr[-2000:]
    lines = done.stderr.splitlines()
    assert (len(lines) > 100) if verbose else (lines == []), lines[:5]


# -- the expected agent's options and the delay mode ---------------------------------------------


def test_prior_and_expected_state_reach_the_agent_and_default_to_the_projects():
    from delayjax.dreamer.delayed import DelayedDreamer

    env = argparse.Namespace(observation_shape=(5,), action_size=2)
    base = ["--obs", "proprio", "--preset", "debug", "--obs-delay", "uniform:1"]
    args = flags.parse_args(base)
    assert (args.prior, args.expected_state) == ("closed_loop", "mean")
    for prior, state in (("open_loop", "sample"), ("open_loop_eq3", "mean")):
        args = flags.parse_args([*base, "--prior", prior, "--expected-state", state])
        agent, _ = build.make_agent(args, build.delay_config(args), env)
        assert isinstance(agent, DelayedDreamer)
        assert (agent.prior, agent.expected_state) == (prior, state)


def test_resume_compares_prior_and_expected_state_and_fills_them_in_for_older_runs(tmp_path):
    saved = vars(flags.parse_args(["--prior", "open_loop"]))
    (tmp_path / "config.json").write_text(json.dumps({"flags": saved}))
    assert flags.parse_args(["--resume", str(tmp_path)]).prior == "open_loop"
    with pytest.raises(ValueError, match=r"flags differ .*prior: 'open_loop' -> 'closed_loop'"):
        flags.parse_args(["--resume", str(tmp_path), "--prior", "closed_loop"])
    older = {k: v for k, v in saved.items() if k not in ("prior", "expected_state")}
    (tmp_path / "config.json").write_text(json.dumps({"flags": older}))
    args = flags.parse_args(["--resume", str(tmp_path)])  # a run saved before both flags
    assert (args.prior, args.expected_state) == ("closed_loop", "mean")
    with pytest.raises(ValueError, match=r"expected_state: 'mean' -> 'sample'"):
        flags.parse_args(["--resume", str(tmp_path), "--expected-state", "sample"])


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--method", "expected"], ["--method expected models the execution chain", "dtrpo"]),
        (["--method", "latent"], ["--method latent", "dreamer, extended", "memoryless, dcac"]),
        (["--method", "dreamer", "--train-actions", "mode"], ["--train-actions mode", "issued"]),
        (["--method", "extended", "--train-actions", "executed"], ["--train-actions executed"]),
    ],
)
def test_per_episode_delays_are_refused_for_the_execution_chain(argv, named):
    """The refusal says why and names the alternatives; per-message delays are fine."""
    with pytest.raises(ValueError) as err:
        flags.parse_args([*argv, "--delay-mode", "per_episode"])
    for text in ["constant within an episode", "--delay-mode per_message", *named]:
        assert text in str(err.value)
    assert flags.parse_args(argv).delay_mode == "per_message"


@pytest.mark.parametrize(
    "argv",
    [
        ["--method", "dreamer"],
        ["--method", "extended", "--train-actions", "issued"],
        ["--method", "oracle"],
        *(["--method", m] for m in methods.names("model_free")),
    ],
)
def test_per_episode_delays_are_kept_for_methods_without_the_chain(argv):
    assert flags.parse_args([*argv, "--delay-mode", "per_episode"]).delay_mode == "per_episode"


def test_the_run_spec_holds_every_flag_and_is_frozen():
    parsed = vars(flags.build_parser().parse_args([]))
    assert {f.name for f in dataclasses.fields(flags.RunSpec)} == set(parsed)
    spec = flags.parse_args(["--preset", "debug", "--method", "dcac"])
    assert (spec.frames, spec.num_envs, spec.train_ratio) == (2000, 4, 16.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        spec.frames = 1
    other = spec.replace(frames=10)
    assert (other.frames, spec.frames, other.method) == (10, 2000, "dcac")


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--data-parallel", "3", "--num-envs", "4"], r"--data-parallel 3 must divide --num-envs"),
        (["--data-parallel", "2", "--method", "dtrpo"], "dtrpo trains on the whole rollout"),
        (["--data-parallel", "0"], "--data-parallel must be >= 1, got 0"),
    ],
)
def test_a_data_parallel_that_cannot_split_the_run_is_refused(argv, message):
    with pytest.raises(ValueError, match=message):
        flags.parse_args(["--preset", "debug", *argv])
    assert flags.parse_args(["--preset", "debug", "--data-parallel", "2"]).data_parallel == 2
