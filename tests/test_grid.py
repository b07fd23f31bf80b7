"""``experiments.grid``: the cells of the presets, their ``experiments.train`` flags, the grid's
validation, resuming and failures of ``run_grid`` (with a fake runner: nothing is trained) and
the command line."""

from __future__ import annotations

import dataclasses
import pathlib
import re
import subprocess
import sys

import pytest

from experiments import flags, grid, hosts

_REAL_POPEN = subprocess.Popen

#: The paper's six tasks (Table 1), written out rather than taken from ``delayjax.envs``.
PAPER_TASKS = (
    "finger_spin",
    "finger_turn_easy",
    "finger_turn_hard",
    "walker_stand",
    "walker_walk",
    "walker_run",
)
CELL_NAME = re.compile(r"(?P<task>\w+)-(?:oracle|a(?P<d>\d+)-(?P<method>[a-z]+)(?:-K(?P<K>\d+))?)")


@pytest.fixture(autouse=True)
def _never_train(monkeypatch):
    """A safety net: a test that reached the real runner would start a training process."""

    def refuse(cmd, *args, **kwargs):
        raise AssertionError(f"a test tried to start a process: {cmd}")

    monkeypatch.setattr(grid.subprocess, "Popen", refuse)


def expected_count(g: grid.Grid) -> int:
    delayed = [m for m in g.methods if m not in ("oracle", "expected")]
    per_delay = len(delayed) + (len(g.K) if "expected" in g.methods else 0)
    oracle = len(g.tasks) if "oracle" in g.methods else 0
    return len(g.tasks) * len(g.action_dmax) * per_delay + oracle


def all_cells() -> list[tuple[str, grid.Cell]]:
    return [(name, cell) for name, g in grid.PRESETS.items() for cell in grid.cells(g)]


# -- cells ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("preset", "count"),
    # paper: 6 tasks x 3 delays x (3 model-free, dreamer, extended, latent + 4 K) + 6 oracles
    [
        ("paper", 6 * 3 * (3 + 3 + 4) + 6),
        ("improved", 6 * 3 * (3 + 3 + 4) + 6),
        ("reduced", 2 * 2 * 3),
        ("lease", 2 * 2 * 3),
        ("baselines", 2 * 2 * 3),
        ("delays", 1 * 1 * (2 + 3)),
    ],
)
def test_cell_count_is_the_product_of_the_axes(preset, count):
    g = grid.PRESETS[preset]
    out = grid.cells(g)
    assert len(out) == expected_count(g) == count
    names = [c.name for c in out]
    assert len(set(names)) == len(names)


def test_presets_are_the_documented_grids():
    paper = grid.PRESETS["paper"]
    assert paper.tasks == PAPER_TASKS
    assert paper.action_dmax == (2, 4, 8) and paper.K == (1, 2, 4, 6)
    model_free = {"memoryless", "dcac", "dtrpo"}
    assert (
        set(paper.methods) == {"oracle", "dreamer", "extended", "latent", "expected"} | model_free
    )
    assert set(grid.PRESETS["baselines"].methods) == model_free
    assert (paper.seeds, paper.frames, paper.obs_dmax) == (5, 1_000_000, 8)
    improved = grid.PRESETS["improved"]
    assert dataclasses.replace(improved, expected_flags=paper.expected_flags) == paper
    delays = grid.PRESETS["delays"]
    assert delays.tasks == ("finger_turn_easy",) and delays.action_dmax == (4,)
    assert delays.K == (1, 2, 4) and (delays.seeds, delays.frames) == (3, 100_000)


def test_reduced_preset_is_exactly_twelve_cells_in_run_order():
    names = [c.name for c in grid.cells(grid.PRESETS["reduced"])]
    assert names == [
        f"{task}-a{d}-{method}"
        for task in ("finger_turn_easy", "walker_walk")
        for d in (2, 4)
        for method in ("dreamer", "latent", "expected-K2")
    ]
    assert "finger_turn_easy-a2-expected-K2" in names and "walker_walk-a4-latent" in names


def test_paper_preset_runs_the_oracle_once_per_task_first():
    out = grid.cells(grid.PRESETS["paper"])
    oracles = [c.name for c in out if c.name.endswith("-oracle")]
    assert oracles == [f"{t}-oracle" for t in PAPER_TASKS]
    per_task = [c.name for c in out if c.name.startswith("walker_run-")]
    assert per_task[0] == "walker_run-oracle" and len(per_task) == 3 * 10 + 1
    assert sum(c.name.startswith("finger_spin-a8-expected-K") for c in out) == 4


@pytest.mark.parametrize(("preset", "cell"), all_cells(), ids=lambda x: getattr(x, "name", x))
def test_every_cell_parses_with_the_intended_flags(preset, cell):
    g = grid.PRESETS[preset]
    m = CELL_NAME.fullmatch(cell.name)
    assert m is not None, cell.name
    args = flags.parse_args([*cell.flags, "--dry-run"])
    assert args.dry_run and args.task == m["task"]
    assert (args.seeds, args.frames) == (g.seeds, g.frames)
    if m["d"] is None:
        assert args.method == "oracle"
        assert "--action-delay" not in cell.flags and "--K" not in cell.flags
        return
    assert args.method == m["method"]
    assert args.action_delay == f"uniform:{m['d']}" and args.obs_delay == "uniform:8"
    if m["method"] == "expected":
        assert m["K"] is not None and int(m["K"]) == args.K
    else:
        assert m["K"] is None and "--K" not in cell.flags


@pytest.mark.parametrize(
    ("preset", "model", "prior"),
    [("paper", "paper", "open_loop"), ("improved", "exact", "closed_loop")],
)
def test_paper_runs_the_papers_expected_and_improved_the_projects(preset, model, prior):
    """The variant's flags reach the expected cells only; the two presets share their cells."""
    out = grid.cells(grid.PRESETS[preset])
    assert [c.name for c in out] == [c.name for c in grid.cells(grid.PRESETS["paper"])]
    variant = ("--execution-model", model, "--prior", prior)
    for cell in out:
        args = flags.parse_args(list(cell.flags))
        if args.method == "expected":
            assert (args.execution_model, args.prior, args.expected_state) == (model, prior, "mean")
            assert " ".join(variant) in " ".join(cell.flags)
        else:
            assert "--execution-model" not in cell.flags and "--prior" not in cell.flags
    assert sum(c.name.endswith("-K4") for c in out) == 6 * 3


def test_presets_without_expected_flags_run_the_projects_expected():
    for name in ("reduced", "lease", "delays"):
        assert grid.PRESETS[name].expected_flags == ()
        for cell in grid.cells(grid.PRESETS[name]):
            args = flags.parse_args(list(cell.flags))
            assert (args.execution_model, args.prior) == ("exact", "closed_loop")


def test_the_command_line_parses_with_its_logdir(tmp_path):
    cell = grid.cells(grid.PRESETS["delays"])[-1]
    cmd = grid.command(cell, tmp_path, ["--preset", "debug"])
    assert cmd[:3] == [sys.executable, "-m", "experiments.train"]
    args = flags.parse_args([*cmd[3:], "--dry-run"])
    assert args.logdir == str(tmp_path / "finger_turn_easy-a4-expected-K4")
    assert (args.method, args.K, args.preset) == ("expected", 4, "debug")


# -- validation ----------------------------------------------------------------------------------

BASE = {"tasks": ("finger_spin",), "action_dmax": (2,), "methods": ("dreamer",)}


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"tasks": ("finger_spin", "cheetah_run")}, ["cheetah_run", "finger_spin", "walker_run"]),
        ({"methods": ("dreamer", "ppo")}, ["ppo", "oracle", "extended", "latent", "dcac"]),
        ({"methods": ()}, ["at least one", "method"]),
        ({"tasks": ()}, ["at least one", "task"]),
        ({"action_dmax": ()}, ["at least one", "action_dmax"]),
        ({"action_dmax": (2, -1)}, [">= 0", "-1"]),
        ({"obs_dmax": -3}, [">= 0", "-3"]),
        ({"K": (2, 0)}, ["K", ">= 1", "(2, 0)"]),
        ({"K": ()}, ["at least one of K"]),
        ({"K": (2, 2)}, ["K has duplicates"]),
        ({"seeds": 0}, ["seeds", ">= 1"]),
        ({"frames": 0}, ["frames", ">= 1"]),
    ],
)
def test_invalid_grids_name_the_problem(change, named):
    with pytest.raises(ValueError) as err:
        grid.Grid(**{**BASE, **change})
    for text in named:
        assert text in str(err.value)


def test_unknown_names_list_every_valid_choice():
    with pytest.raises(ValueError, match="unknown tasks") as err:
        grid.Grid(**{**BASE, "tasks": ("cheetah_run",)})
    assert all(t in str(err.value) for t in (*PAPER_TASKS, "cartpole_swingup"))
    with pytest.raises(ValueError, match="unknown methods") as err:
        grid.Grid(**{**BASE, "methods": ("ppo",)})
    assert all(m in str(err.value) for m in flags.METHODS)


# -- run_grid ------------------------------------------------------------------------------------


class FakeRunner:
    """Records the commands; a cell's code comes from ``codes`` (default 0) and code 0 writes
    the ``done`` marker unless the cell is in ``no_marker``."""

    def __init__(self, codes: dict[str, int] | None = None, no_marker: tuple[str, ...] = ()):
        self.codes, self.no_marker, self.commands = codes or {}, no_marker, []

    def __call__(self, cmd: list[str]) -> int:
        self.commands.append(cmd)
        flag = "--resume" if "--resume" in cmd else "--logdir"
        path = pathlib.Path(cmd[cmd.index(flag) + 1])
        code = self.codes.get(path.name, 0)
        if code == 0 and path.name not in self.no_marker:
            path.mkdir(parents=True, exist_ok=True)
            (path / "done").write_text("")
        return code

    @property
    def cells(self) -> list[str]:
        return [pathlib.Path(c[-1]).name for c in self.commands]


REDUCED = grid.PRESETS["reduced"]
NAMES = [c.name for c in grid.cells(REDUCED)]


def finish(root: pathlib.Path, *names: str) -> None:
    for name in names:
        (root / name).mkdir(parents=True)
        (root / name / "done").write_text("")


def test_a_fresh_grid_runs_every_cell_in_order(tmp_path, capsys):
    runner = FakeRunner()
    assert grid.run_grid(REDUCED, tmp_path / "g", runner=runner) == 0
    assert runner.cells == NAMES
    for cmd, name in zip(runner.commands, NAMES, strict=True):
        assert cmd[:3] == [sys.executable, "-m", "experiments.train"]
        assert cmd[-2:] == ["--logdir", str(tmp_path / "g" / name)] and "--resume" not in cmd
    out = capsys.readouterr().out
    assert "== cell 1/12 finger_turn_easy-a2-dreamer: new" in out and "grid finished" in out
    # the same command again: everything is done, nothing runs
    again = FakeRunner()
    assert grid.run_grid(REDUCED, tmp_path / "g", runner=again) == 0
    assert again.commands == []
    assert "== cell 12/12 walker_walk-a4-expected-K2: done" in capsys.readouterr().out


def test_finished_cells_are_skipped_and_interrupted_ones_resumed(tmp_path):
    finish(tmp_path, NAMES[0], NAMES[5])
    (tmp_path / NAMES[1] / "checkpoints" / "100").mkdir(parents=True)  # interrupted
    (tmp_path / NAMES[2] / "checkpoints").mkdir(parents=True)  # started, nothing saved
    (tmp_path / NAMES[3] / "checkpoints" / "7").mkdir(parents=True)
    (tmp_path / NAMES[3] / "done").write_text("")  # finished wins over checkpoints
    runner = FakeRunner()
    assert grid.run_grid(REDUCED, tmp_path, runner=runner) == 0
    assert runner.cells == [n for i, n in enumerate(NAMES) if i not in (0, 3, 5)]
    resumed = runner.commands[0]
    assert resumed[-2:] == ["--resume", str(tmp_path / NAMES[1])] and "--logdir" not in resumed
    assert runner.commands[1][-2:] == ["--logdir", str(tmp_path / NAMES[2])]
    assert [grid.status(tmp_path / n) for n in NAMES[:4]] == ["done"] * 4


def test_a_failing_cell_is_reported_and_the_others_still_run(tmp_path, capsys):
    runner = FakeRunner(codes={NAMES[1]: 1}, no_marker=(NAMES[4],))
    assert grid.run_grid(REDUCED, tmp_path, runner=runner) == 1
    assert runner.cells == NAMES
    err = capsys.readouterr().err
    assert f"{NAMES[1]} (exit 1)" in err and f"{NAMES[4]} (exit 0)" in err
    assert NAMES[0] not in err and NAMES[2] not in err
    # the next invocation retries only the failed cells
    retry = FakeRunner()
    assert grid.run_grid(REDUCED, tmp_path, runner=retry) == 0
    assert retry.cells == [NAMES[1], NAMES[4]]


def test_ctrl_c_stops_the_grid_at_once(tmp_path, capsys):
    runner = FakeRunner(codes={NAMES[2]: 130, NAMES[1]: 1})
    assert grid.run_grid(REDUCED, tmp_path, runner=runner) == 130
    assert runner.cells == NAMES[:3]
    out = capsys.readouterr().out
    assert f"interrupted in {NAMES[2]}" in out and "grid finished" not in out


def test_dry_run_runs_nothing_and_prints_the_unfinished_commands(tmp_path, capsys):
    root = tmp_path / "g"
    finish(root, NAMES[0])
    (root / NAMES[1] / "checkpoints" / "3").mkdir(parents=True)
    runner = FakeRunner()
    assert grid.run_grid(REDUCED, root, ["--preset", "debug"], runner=runner, dry_run=True) == 0
    assert runner.commands == []
    assert sorted(p.name for p in root.iterdir()) == sorted(NAMES[:2])  # nothing created
    lines = capsys.readouterr().out.splitlines()
    headers = [line for line in lines if line.startswith("== cell")]
    commands = [line.strip() for line in lines if line.startswith("   ")]
    assert len(headers) == 12 and headers[0].endswith(f"{NAMES[0]}: done")
    assert headers[1].endswith(f"{NAMES[1]}: resume") and headers[2].endswith(": new")
    assert len(commands) == 11
    assert all(c.startswith("-m experiments.train --task ") for c in commands)
    assert commands[0].endswith(f"--preset debug --resume {root / NAMES[1]}")
    assert commands[1].endswith(f"--preset debug --logdir {root / NAMES[2]}")
    assert not any(str(root / NAMES[0]) in c for c in commands)


def test_extra_flags_reach_every_command(tmp_path):
    (tmp_path / NAMES[3] / "checkpoints" / "1").mkdir(parents=True)
    runner = FakeRunner()
    extra = ["--preset", "debug", "--train-ratio", "64"]
    assert grid.run_grid(REDUCED, tmp_path, extra, runner=runner) == 0
    assert len(runner.commands) == 12
    for cmd in runner.commands:
        i = cmd.index("--preset")
        assert cmd[i : i + 4] == extra


def test_the_lease_preset_is_reduced_from_proprio_at_train_ratio_64():
    lease, reduced = grid.cells(grid.PRESETS["lease"]), grid.cells(REDUCED)
    assert [c.name for c in lease] == NAMES
    for a, b in zip(lease, reduced, strict=True):
        args = flags.parse_args(list(a.flags))
        assert (args.obs, args.train_ratio) == ("proprio", 64)  # proprio means size1m
        assert set(a.flags) - set(b.flags) == {"--obs", "proprio", "--train-ratio", "64"}


def test_preset_flags_may_not_set_what_the_grid_sets_per_cell():
    with pytest.raises(ValueError, match=r"Grid.flags may not set per-cell flags.*seeds"):
        grid.Grid(**{**BASE, "flags": ("--seeds", "2")})
    with pytest.raises(ValueError, match=r"Grid.expected_flags may not set per-cell flags.*'K'"):
        grid.Grid(**{**BASE, "expected_flags": ("--prior", "open_loop", "--K", "2")})


class FakeProcess:
    """A background cell: finishes (writing ``done`` if ``code == 0``) after ``polls`` polls."""

    def __init__(self, cmd, log, pool, polls=2, code=0):
        self.cmd, self.log, self.pool, self.left, self.code = cmd, log, pool, polls, code
        self.signals, self.waited = [], False

    def poll(self):
        self.pool.peak = max(self.pool.peak, sum(p.left > 0 for p in self.pool.started))
        self.left -= 1
        if self.left > 0:
            return None
        if self.code == 0:
            path = pathlib.Path(self.cmd[self.cmd.index("--logdir") + 1])
            path.mkdir(parents=True, exist_ok=True)
            (path / "done").write_text("")
        return self.code

    def send_signal(self, signum):
        self.signals.append(signum)

    def wait(self):
        self.waited = True
        return 0


class FakeLauncher:
    def __init__(self, codes=None, polls=None):
        self.codes, self.polls, self.started, self.peak = codes or {}, polls or {}, [], 0

    def __call__(self, cmd, log, *slot):
        name = pathlib.Path(cmd[-1]).name
        process = FakeProcess(cmd, log, self, self.polls.get(name, 2), self.codes.get(name, 0))
        process.slot = slot[0] if slot else None
        self.started.append(process)
        return process


def test_jobs_run_cells_side_by_side_at_most_jobs_at_once(tmp_path):
    launcher = FakeLauncher(codes={NAMES[5]: 1}, polls={NAMES[0]: 6})
    finish(tmp_path, NAMES[2])
    code = grid.run_grid(REDUCED, tmp_path, jobs=3, launcher=launcher, poll_s=0.0)
    assert code == 1  # one cell failed, every other one ran
    launched = [pathlib.Path(p.cmd[-1]).name for p in launcher.started]
    assert launched == [n for n in NAMES if n != NAMES[2]]
    assert launcher.peak == 3
    for p in launcher.started:
        assert p.log == tmp_path / f"{pathlib.Path(p.cmd[-1]).name}.log"
        assert p.cmd[p.cmd.index("--progress") + 1] == "off"


def test_on_done_hears_of_each_finished_cell_once_and_of_no_failed_one(tmp_path):
    heard = []
    runner = FakeRunner(codes={NAMES[1]: 1}, no_marker=(NAMES[4],))
    grid.run_grid(REDUCED, tmp_path / "a", runner=runner, on_done=heard.append)
    assert heard == [n for i, n in enumerate(NAMES) if i not in (1, 4)]
    heard.clear()
    launcher = FakeLauncher(codes={NAMES[5]: 1}, polls={NAMES[0]: 6})
    grid.run_grid(REDUCED, tmp_path / "b", jobs=3, launcher=launcher, poll_s=0.0,
                  on_done=heard.append)  # fmt: skip
    assert sorted(heard) == sorted(n for n in NAMES if n != NAMES[5])
    assert heard.index(NAMES[0]) > 0  # heard as it finishes, after faster cells


def test_jobs_keep_a_progress_flag_given_after_the_dashes(tmp_path):
    launcher = FakeLauncher()
    extra = ["--progress", "on"]
    assert grid.run_grid(REDUCED, tmp_path, extra, jobs=2, launcher=launcher, poll_s=0.0) == 0
    assert all(p.cmd.count("--progress") == 1 for p in launcher.started)


def test_sigterm_reaches_every_running_cell_and_stops_the_grid(tmp_path):
    import os
    import signal

    class Terminating(FakeLauncher):
        def __call__(self, cmd, log, *slot):
            process = super().__call__(cmd, log, *slot)
            if len(self.started) == 2:  # the signal arrives while two cells run
                process.poll = lambda: os.kill(os.getpid(), signal.SIGTERM)
            return process

    launcher = Terminating(polls={n: 100 for n in NAMES})
    assert grid.run_grid(REDUCED, tmp_path, jobs=2, launcher=launcher, poll_s=0.0) == 130
    assert len(launcher.started) == 2
    for p in launcher.started:
        assert p.signals == [signal.SIGTERM] and p.waited
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_the_default_launcher_logs_and_lets_jax_share_the_accelerator(monkeypatch, tmp_path):
    monkeypatch.setattr(grid.subprocess, "Popen", _REAL_POPEN)
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    log = tmp_path / "cell.log"
    code = "import os; print(os.environ['XLA_PYTHON_CLIENT_PREALLOCATE'])"
    assert grid._launch([sys.executable, "-c", code], log).wait() == 0
    assert log.read_text() == "false\n"


def test_jobs_must_be_positive(tmp_path, capsys):
    with pytest.raises(ValueError, match="jobs"):
        grid.run_grid(REDUCED, tmp_path, jobs=0)
    assert grid.main(["--jobs", "0", "--root", str(tmp_path)]) == 2
    assert "--jobs must be >= 1" in capsys.readouterr().err


def test_the_default_runner_waits_for_the_cell_on_ctrl_c(monkeypatch):
    class Process:
        waits = 0

        def __init__(self, cmd):
            self.cmd = cmd

        def wait(self):
            Process.waits += 1
            if Process.waits == 1:
                raise KeyboardInterrupt  # the Ctrl-C reached the grid while it waited
            return -2

    monkeypatch.setattr(grid.subprocess, "Popen", Process)
    assert grid._subprocess(["train"]) == 130
    assert Process.waits == 2  # the cell was waited for, not killed


def test_the_default_runner_returns_the_exit_code(monkeypatch):
    monkeypatch.setattr(grid.subprocess, "Popen", _REAL_POPEN)
    assert grid._subprocess([sys.executable, "-c", "raise SystemExit(3)"]) == 3


# -- main ----------------------------------------------------------------------------------------


def test_flags_override_the_preset(tmp_path, capsys):
    argv = "--tasks finger_spin --action-dmax 3 --methods dreamer expected -K 1 2"
    argv += f" --seeds 2 --frames 500 --root {tmp_path} --dry-run"
    assert grid.main(argv.split()) == 0
    out = capsys.readouterr().out
    names = re.findall(r"== cell \d/3 (\S+): new", out)
    assert names == [
        "finger_spin-a3-dreamer",
        "finger_spin-a3-expected-K1",
        "finger_spin-a3-expected-K2",
    ]
    commands = [line.split() for line in out.splitlines() if line.startswith("   ")]
    assert len(commands) == 3
    for cmd, name in zip(commands, names, strict=True):
        args = flags.parse_args([*cmd[2:], "--dry-run"])
        assert (args.task, args.seeds, args.frames) == ("finger_spin", 2, 500)
        assert args.action_delay == "uniform:3" and args.logdir == str(tmp_path / name)
    assert list(tmp_path.iterdir()) == []


def test_a_preset_keeps_the_fields_no_flag_overrides(tmp_path, capsys):
    assert (
        grid.main(["--preset", "delays", "--seeds", "2", "--root", str(tmp_path), "--dry-run"]) == 0
    )
    out = capsys.readouterr().out
    assert out.count("== cell ") == 5 and "finger_turn_easy-a4-expected-K4" in out
    assert out.count("--seeds 2 --frames 100000") == 5


def test_the_default_root_is_runs_preset(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert grid.main(["--dry-run", "--", "--preset", "debug"]) == 0
    out = capsys.readouterr().out
    assert out.count("== cell ") == 12 and out.count("--preset debug --logdir runs/reduced/") == 12
    assert not (tmp_path / "runs").exists()


@pytest.mark.parametrize(
    "extra",
    [
        ["--seeds", "4"],
        ["--seeds=4"],
        ["--action-delay", "uniform:2"],
        ["--obs-delay=uniform:0"],
        ["--preset", "debug", "-K", "2"],
        ["--K=2"],
        ["--task", "walker_walk"],
        ["--method", "latent"],
        ["--frames", "10"],
        ["--logdir", "elsewhere"],
        ["--resume", "elsewhere"],
    ],
)
def test_per_cell_flags_after_the_separator_are_an_error(tmp_path, capsys, extra):
    assert grid.main(["--root", str(tmp_path), "--dry-run", "--", *extra]) == 2
    captured = capsys.readouterr()
    flag = next(a for a in extra if a.startswith("-") and a != "--preset").split("=")[0]
    flag = {"-K": "--K"}.get(flag, flag)
    assert f"error: {flag} are set per cell" in captured.err
    assert "== cell" not in captured.out


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["--action-dmax", "2", "-1"], ">= 0"),
        (["-K", "0"], "K, seeds and frames must be >= 1"),
        (["--seeds", "0"], "K, seeds and frames must be >= 1"),
        (["--obs-dmax", "-2"], ">= 0"),
    ],
)
def test_an_invalid_grid_is_an_error(tmp_path, capsys, argv, named):
    assert grid.main([*argv, "--root", str(tmp_path), "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and named in captured.err
    assert "== cell" not in captured.out


def test_unknown_choices_are_argparse_errors(capsys):
    with pytest.raises(SystemExit) as exit_:
        grid.main(["--methods", "ppo", "--dry-run"])
    assert exit_.value.code == 2 and "invalid choice: 'ppo'" in capsys.readouterr().err


# -- devices and hosts ---------------------------------------------------------------------------


def test_device_slots_split_the_devices_in_order():
    assert hosts.device_slots("4") == ["0", "1", "2", "3"]
    assert hosts.device_slots("4", 2) == ["0,1", "2,3"]
    assert hosts.device_slots("0,2,5,7", 2) == ["0,2", "5,7"]
    assert hosts.device_slots(" 3 ") == ["0", "1", "2"]
    for bad, match in [
        ("four", "a count .* or a comma list of device ids"),
        ("0,1,1", "distinct device ids"),
        ("0", "distinct device ids"),
        ("-1,2", "distinct device ids"),
    ]:
        with pytest.raises(ValueError, match=match):
            hosts.device_slots(bad)
    with pytest.raises(ValueError, match="--devices-per-cell 2 must be >= 1 and divide the 3"):
        hosts.device_slots("3", 2)


class TrackingLauncher(FakeLauncher):
    """Records the slots of the cells running at each launch."""

    def __call__(self, cmd, log, *slot):
        busy = [p.slot for p in self.started if p.left > 0]
        assert slot and slot[0] not in busy, (slot, busy)  # never two cells on one slot
        return super().__call__(cmd, log, *slot)


def test_devices_run_one_cell_per_slot_until_all_ran(tmp_path):
    launcher = TrackingLauncher(polls={NAMES[0]: 9, NAMES[3]: 5})
    slots = hosts.device_slots("6", 2)
    code = grid.run_grid(REDUCED, tmp_path, launcher=launcher, poll_s=0.0, slots=slots)
    assert code == 0
    assert sorted(pathlib.Path(p.cmd[-1]).name for p in launcher.started) == sorted(NAMES)
    assert launcher.peak == 3 and {p.slot for p in launcher.started} == set(slots)
    assert launcher.started[0].slot == "0,1" and all(
        "--progress" in p.cmd for p in launcher.started
    )
    # One slot: still one cell at a time on it, in the background with its devices.
    launcher = TrackingLauncher()
    assert grid.run_grid(REDUCED, tmp_path / "one", launcher=launcher, poll_s=0.0, slots=["3"]) == 0
    assert launcher.peak == 1 and {p.slot for p in launcher.started} == {"3"}


def test_the_default_launcher_gives_a_cell_only_its_slots_devices(monkeypatch, tmp_path):
    monkeypatch.setattr(grid.subprocess, "Popen", _REAL_POPEN)
    monkeypatch.setenv("CUDA_VISIBLE_DEVICES", "0,1,2,3")
    monkeypatch.delenv("XLA_PYTHON_CLIENT_PREALLOCATE", raising=False)
    log = tmp_path / "cell.log"
    env = "os.environ"
    code = (
        f"import os; print({env}['CUDA_VISIBLE_DEVICES'], 'XLA_PYTHON_CLIENT_PREALLOCATE' in {env})"
    )
    assert grid._launch([sys.executable, "-c", code], log, "2,3").wait() == 0
    assert log.read_text() == "2,3 False\n"  # its own card: preallocating is JAX's to decide


def test_devices_flags_are_checked(tmp_path, capsys):
    assert grid.main(["--devices", "4", "--jobs", "2", "--root", str(tmp_path)]) == 2
    assert "--devices runs one cell per device slot; drop --jobs" in capsys.readouterr().err
    assert grid.main(["--devices", "x", "--root", str(tmp_path)]) == 2
    assert "--devices must be a count" in capsys.readouterr().err
    assert grid.main(["--devices", "3", "--devices-per-cell", "2", "--dry-run"]) == 2


def test_each_host_runs_every_nth_cell():
    cells = list(range(7))
    shares = [hosts.host_share(cells, i, 3) for i in range(3)]
    assert shares == [[0, 3, 6], [1, 4], [2, 5]]
    with pytest.raises(ValueError, match=r"host index 3 is not in 0\.\.2"):
        hosts.host_share(cells, 3, 3)


def test_two_hosts_share_the_grid_through_jax_distributed(monkeypatch, tmp_path):
    """Two grid processes meet at a coordinator (``jax.distributed``, on the CPU) and list
    disjoint halves of the grid, which together are all of it."""
    import socket

    monkeypatch.setattr(grid.subprocess, "Popen", _REAL_POPEN)
    with socket.socket() as s:  # a free port for the coordinator
        s.bind(("localhost", 0))
        port = s.getsockname()[1]
    args = ["--preset", "reduced", "--root", str(tmp_path), "--dry-run", "--num-hosts", "2"]
    args += ["--coordinator", f"localhost:{port}"]
    run = [sys.executable, "-m", "experiments.grid", *args, "--host-id"]
    procs = [
        subprocess.Popen([*run, str(i)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    outs = [p.communicate(timeout=240) for p in procs]
    listed = []
    for i, ((out, err), p) in enumerate(zip(outs, procs, strict=True)):
        assert p.returncode == 0, err[-2000:]
        assert f"== host {i} of 2: 6 of the grid's cells" in out
        listed.append(
            {line.split()[3].rstrip(":") for line in out.splitlines() if "== cell" in line}
        )
    assert not listed[0] & listed[1] and listed[0] | listed[1] == set(NAMES)


def test_distributed_without_a_cluster_or_coordinator_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(grid.subprocess, "Popen", _REAL_POPEN)
    import os

    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM", "OMPI"))}
    argv = ["--distributed", "--dry-run", "--root", str(tmp_path)]
    done = subprocess.run(
        [sys.executable, "-m", "experiments.grid", *argv],
        capture_output=True, text=True, timeout=120, env=env,
    )  # fmt: skip
    assert done.returncode == 2, done.stderr[-2000:]
    assert "error: --distributed: jax.distributed could not start" in done.stderr
    assert "--coordinator HOST:PORT --num-hosts N --host-id I" in done.stderr
    assert "Traceback" not in done.stderr
