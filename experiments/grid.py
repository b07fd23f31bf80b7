"""The paper's experiment grid: ``python -m experiments.grid --preset reduced --root runs/reduced``.

A grid is tasks x maximum action delays x methods (``expected`` once per merge period K), each
cell one ``experiments.train`` process with its seeds vmapped, logging to ``ROOT/<cell>``. Cells
run one after the other, or ``--jobs N`` at once (sharing the accelerator; each cell's output
then goes to ``ROOT/<cell>.log``), or one per device with ``--devices`` (each cell sees only its
own: ``--devices-per-cell`` of them), and the hosts of a cluster share the cells with
``--distributed`` (``jax.distributed``; :mod:`experiments.hosts`). A finished cell (its
``done`` marker) is skipped and an interrupted one (checkpoints, no marker) resumed, so the
same command continues a grid. Flags after ``--`` go to every cell. Every cell gets the grid's
``--frames``, which overrides an agent preset's, so a quick CPU check names both:
``--frames 2000 -- --preset debug``.
``python -m experiments.report ROOT`` then writes the tables and figures.

The ``expected`` method comes in two variants: the paper's as written (``--execution-model
paper --prior open_loop``: Eq. 7-8 and the open-loop K-step prior of Sec. 4.4) and this
project's (``--execution-model exact --prior closed_loop``, ``experiments.train``'s defaults:
the exact chain of the executed age, an extension that is not in the paper, and a prior whose
branches also observe each step). A preset names its variant in ``Grid.expected_flags``, which
go to the ``expected`` cells only; a preset that names none runs the project's.

Presets (``--preset``; the other flags override them):

* ``paper``: Table 1 as published — the six tasks, action delays U[0, d] for d in {2, 4, 8},
  observation delay U[0, 8], the model-free memoryless, dcac and dtrpo, dreamer, extended,
  latent and expected with K in {1, 2, 4, 6} (the paper's variant), plus the undelayed oracle
  once per task, five seeds, 1M frames.
* ``improved``: ``paper``'s cells with this project's variant of expected.
* ``reduced``: one accelerator session's worth — finger_turn_easy and walker_walk, d in {2, 4},
  dreamer, latent and expected K=2, three seeds, 100k frames.
* ``lease``: ``reduced`` from proprioception (``size1m``) at train ratio 64, which fits one
  30-minute accelerator lease with ``--jobs 4`` (``benchmarks/results/reduced.md``).
* ``baselines``: the model-free baselines (memoryless, dcac, dtrpo) on ``lease``'s cells at
  their own update rates; ``--root`` the same directory as ``lease`` for one report.
* ``delays``: the model-based comparison of Sec. 5.1 (Fig. 5-6) — finger_turn_easy, d = 4,
  dreamer, latent and expected with K in {1, 2, 4}, three seeds, 100k frames.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import pathlib
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from delayjax import methods
from delayjax.envs import TASKS
from experiments import hosts, layout
from experiments.flags import METHODS, given_flags

#: train flags (destinations) that the grid sets per cell.
PER_CELL = ("task", "method", "K", "seeds", "frames", "obs_delay", "action_delay", "logdir",
            "resume", "dry_run")  # fmt: skip


@dataclasses.dataclass(frozen=True)
class Grid:
    """What a grid runs; ``methods`` are ``experiments.train`` methods, ``K`` applies to
    ``expected`` only and ``oracle`` (undelayed) runs once per task. ``flags`` go to every
    cell, ``expected_flags`` to the ``expected`` cells only (after ``flags``)."""

    tasks: tuple[str, ...]
    action_dmax: tuple[int, ...]
    methods: tuple[str, ...]
    K: tuple[int, ...] = (4,)
    seeds: int = 3
    frames: int = 100_000
    obs_dmax: int = 8
    flags: tuple[str, ...] = ()
    expected_flags: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        bad = [t for t in self.tasks if t not in TASKS]
        if bad:
            raise ValueError(f"unknown tasks {bad}; valid: {', '.join(TASKS)}")
        bad = [m for m in self.methods if m not in METHODS]
        if bad:
            raise ValueError(f"unknown methods {bad}; valid: {', '.join(METHODS)}")
        for name in ("tasks", "action_dmax", "methods", "K"):
            values = getattr(self, name)
            if not values:
                raise ValueError(f"a grid needs at least one of {name}, got none")
            if len(set(values)) != len(values):
                raise ValueError(f"{name} has duplicates: {values}")
        if min(self.action_dmax) < 0 or self.obs_dmax < 0:
            raise ValueError(f"delay maxima must be >= 0, got {self.action_dmax}, {self.obs_dmax}")
        if min(self.K) < 1 or self.seeds < 1 or self.frames < 1:
            got = f"{self.K}, {self.seeds}, {self.frames}"
            raise ValueError(f"K, seeds and frames must be >= 1, got {got}")
        for name in ("flags", "expected_flags"):
            clash = sorted(given_flags(list(getattr(self, name))) & set(PER_CELL))
            if clash:
                raise ValueError(f"Grid.{name} may not set per-cell flags {clash}")


#: ``expected`` as the paper writes it: Eq. 7-8 and the open-loop K-step prior (Sec. 4.4).
PAPER_EXPECTED = ("--execution-model", "paper", "--prior", "open_loop")
#: This project's ``expected`` (``experiments.train``'s defaults): the exact age chain, an
#: extension that is not in the paper, and the closed-loop prior.
IMPROVED_EXPECTED = ("--execution-model", "exact", "--prior", "closed_loop")
#: Table 1's cells.
TABLE1 = dict(
    tasks=TASKS[:6], action_dmax=(2, 4, 8), methods=METHODS, K=(1, 2, 4, 6), seeds=5,
    frames=1_000_000,
)  # fmt: skip

PRESETS = {
    "paper": Grid(**TABLE1, expected_flags=PAPER_EXPECTED),
    "improved": Grid(**TABLE1, expected_flags=IMPROVED_EXPECTED),
    "reduced": Grid(
        tasks=("finger_turn_easy", "walker_walk"),
        action_dmax=(2, 4),
        methods=("dreamer", "latent", "expected"),
        K=(2,),
    ),
    # reduced, sized to one 30-minute accelerator lease from the H100 measurements of
    # benchmarks/results/reduced.md: proprio (size1m), train ratio 64.
    "lease": Grid(
        tasks=("finger_turn_easy", "walker_walk"),
        action_dmax=(2, 4),
        methods=("dreamer", "latent", "expected"),
        K=(2,),
        flags=("--obs", "proprio", "--train-ratio", "64"),
    ),
    # the model-free baselines on lease's cells (same root: one report for both)
    "baselines": Grid(
        tasks=("finger_turn_easy", "walker_walk"),
        action_dmax=(2, 4),
        methods=("memoryless", "dcac", "dtrpo"),
        flags=("--obs", "proprio"),
    ),
    "delays": Grid(
        tasks=("finger_turn_easy",),
        action_dmax=(4,),
        methods=("dreamer", "latent", "expected"),
        K=(1, 2, 4),
    ),
}


@dataclasses.dataclass(frozen=True)
class Cell:
    """One training run of a grid: its directory name and ``experiments.train`` flags."""

    name: str
    flags: tuple[str, ...]


def cells(grid: Grid) -> list[Cell]:
    """The grid's cells in run order (task, action delay, method, K)."""
    out = []
    for task in grid.tasks:
        common = ("--task", task, "--seeds", str(grid.seeds), "--frames", str(grid.frames))
        common += grid.flags
        delay = ("--obs-delay", f"uniform:{grid.obs_dmax}")
        for method in (m for m in grid.methods if not methods.get(m).delayed):
            out.append(Cell(f"{task}-{method}", (*common, "--method", method)))
        delayed = [m for m in grid.methods if methods.get(m).delayed]
        for d, method in itertools.product(grid.action_dmax, delayed):
            flags = (*common, *delay, "--action-delay", f"uniform:{d}", "--method", method)
            if methods.get(method).merges:
                flags += grid.expected_flags
                out += [Cell(f"{task}-a{d}-{method}-K{k}", (*flags, "--K", str(k))) for k in grid.K]
            else:
                out.append(Cell(f"{task}-a{d}-{method}", flags))
    return out


def status(path: pathlib.Path) -> str:
    """``done``, ``resume`` (checkpoints, no marker) or ``new``."""
    if layout.is_done(path):
        return "done"
    ckpt = path / layout.CHECKPOINTS
    if ckpt.is_dir() and any(p.name.isdigit() and p.is_dir() for p in ckpt.iterdir()):
        return "resume"  # a committed checkpoint (orbax renames its tmp dir to the step)
    return "new"


def command(cell: Cell, root: pathlib.Path, extra: Sequence[str]) -> list[str]:
    """The ``experiments.train`` command line of a cell (``--resume`` if it has checkpoints)."""
    path = root / cell.name
    flags = [*cell.flags, *extra]
    if status(path) == "resume":
        return [sys.executable, "-m", "experiments.train", *flags, "--resume", str(path)]
    return [sys.executable, "-m", "experiments.train", *flags, "--logdir", str(path)]


def _subprocess(cmd: list[str]) -> int:
    """Runs a cell; Ctrl-C (which the cell gets too) or SIGTERM (passed on to it) lets the cell
    save its checkpoint, then stops the grid with 130."""
    process = subprocess.Popen(cmd)

    def forward(signum, frame):
        process.send_signal(signal.SIGTERM)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        return process.wait()
    except KeyboardInterrupt:
        process.wait()
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)


def _launch(cmd: list[str], log: pathlib.Path, slot: str | None = None) -> subprocess.Popen:
    """Starts a cell in the background, its output appended to ``log``, on the devices of
    ``slot`` alone (``CUDA_VISIBLE_DEVICES``). Cells that share an accelerator (no slot) must
    not each preallocate most of its memory (JAX's default)."""
    env = dict(os.environ)
    if slot is None:
        env.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    else:
        env["CUDA_VISIBLE_DEVICES"] = slot
    with open(log, "ab") as out:
        return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)


def _finished(
    root: pathlib.Path,
    name: str,
    code: int,
    failed: list[str],
    on_done: Callable[[str], None] | None = None,
) -> None:
    if code != 0 or not layout.is_done(root / name):
        failed.append(f"{name} (exit {code})")
    elif on_done is not None:
        on_done(name)


def _run_parallel(
    todo: list[tuple[str, Callable[[], list[str]]]],
    root: pathlib.Path,
    jobs: int,
    launcher: Callable[..., subprocess.Popen],
    poll_s: float,
    failed: list[str],
    slots: Sequence[str] = (),
    on_done: Callable[[str], None] | None = None,
) -> bool:
    """Keeps up to ``jobs`` cells running until all ran, each on a free one of ``slots`` if
    any are given (then ``jobs`` is their number); False if Ctrl-C or SIGTERM stopped it (the
    running cells then save their checkpoints: Ctrl-C reaches them itself, SIGTERM is passed
    on)."""
    pending, running, free, held = list(todo), {}, list(slots), {}

    def forward(signum, frame):
        for process in running.values():
            process.send_signal(signal.SIGTERM)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, forward)
    try:
        while pending or running:
            while pending and len(running) < jobs:
                name, cmd = pending.pop(0)
                held[name] = free.pop(0) if slots else None
                running[name] = launcher(cmd(), root / f"{name}.log", held[name])
                where = f" on devices {held[name]}" if slots else ""
                print(f"== {name}: started{where} (log {root / name}.log)", flush=True)
            for name, process in list(running.items()):
                code = process.poll()
                if code is not None:
                    del running[name]
                    if slots:
                        free.append(held.pop(name))
                    _finished(root, name, code, failed, on_done)
                    print(f"== {name}: exit {code}", flush=True)
            time.sleep(poll_s)
    except KeyboardInterrupt:
        for process in running.values():
            process.wait()
        return False
    finally:
        signal.signal(signal.SIGTERM, previous)
    return True


def run_grid(grid: Grid, root: pathlib.Path, extra: Sequence[str] = (), **options) -> int:
    """Runs the unfinished cells of ``grid`` (:func:`run_cells`)."""
    return run_cells(cells(grid), root, extra, **options)


def run_cells(
    all_cells: Sequence[Cell],
    root: pathlib.Path,
    extra: Sequence[str] = (),
    runner: Callable[[list[str]], int] = _subprocess,
    dry_run: bool = False,
    jobs: int = 1,
    launcher: Callable[..., subprocess.Popen] = _launch,
    poll_s: float = 5.0,
    slots: Sequence[str] = (),
    on_done: Callable[[str], None] | None = None,
) -> int:
    """Runs the unfinished cells (``root / cell.name``; a name may hold a folder), ``jobs`` at a
    time (``runner`` runs one cell in the foreground, ``launcher`` starts one in the
    background), or one a device slot at a time (``slots``, :func:`hosts.device_slots`; they
    replace ``jobs``); returns 0, 130 on Ctrl-C, or 1 if any cell failed (the others still
    run); ``on_done(name)`` is called as each cell finishes."""
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    jobs = len(slots) or jobs
    background = jobs > 1 or bool(slots)
    if background and "progress" not in given_flags(list(extra)):
        extra = [*extra, "--progress", "off"]  # bars of several cells in one log clash
    failed: list[str] = []
    todo = []
    for i, cell in enumerate(all_cells, 1):
        state = status(root / cell.name)
        print(f"== cell {i}/{len(all_cells)} {cell.name}: {state}", flush=True)
        if dry_run:
            if state != "done":
                print("   " + " ".join(command(cell, root, extra)[1:]))
            continue
        if state == "done":
            continue
        (root / cell.name).parent.mkdir(parents=True, exist_ok=True)
        if background:  # the command is made at launch: a cell's state may change until then
            todo.append((cell.name, lambda cell=cell: command(cell, root, extra)))
            continue
        code = runner(command(cell, root, extra))
        if code == 130:
            print(f"interrupted in {cell.name}; the same command resumes the grid.")
            return 130
        _finished(root, cell.name, code, failed, on_done)
    if todo and not _run_parallel(todo, root, jobs, launcher, poll_s, failed, slots, on_done):
        print("interrupted; the same command resumes the grid.")
        return 130
    if failed:
        print(f"failed cells: {', '.join(failed)}", file=sys.stderr)
        return 1
    if not dry_run:
        print(f"grid finished; report: python -m experiments.report {root}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.grid",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="presets: " + "; ".join(f"{k}: {v}" for k, v in PRESETS.items()),
    )
    parser.add_argument("--preset", default="reduced", choices=sorted(PRESETS))
    parser.add_argument("--root", default=None, help="grid directory (default runs/PRESET).")
    parser.add_argument("--tasks", nargs="+", default=None, choices=TASKS)
    parser.add_argument("--action-dmax", nargs="+", type=int, default=None)
    parser.add_argument("--methods", nargs="+", default=None, choices=METHODS)
    parser.add_argument("-K", "--K", nargs="+", type=int, default=None)
    parser.add_argument("--seeds", type=int, default=None, help="vmapped seeds per cell.")
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="environment frames per cell (default the preset's); given to every cell, so it "
        "overrides the frames of an agent preset after --, e.g. --preset debug.",
    )
    parser.add_argument("--obs-dmax", type=int, default=None)
    parser.add_argument(
        "--jobs",
        type=int,
        default=1,
        help="cells run at once (sharing the accelerator; output to ROOT/<cell>.log).",
    )
    parser.add_argument(
        "--devices",
        default=None,
        help="run cells side by side, one per device slot: a count (4: devices 0-3) or ids "
        "(0,2,5); each cell sees only its slot's devices (CUDA_VISIBLE_DEVICES). Replaces --jobs.",
    )
    parser.add_argument(
        "--devices-per-cell",
        type=int,
        default=1,
        help="devices a slot holds (its cell spreads its seeds, or --data-parallel, over them).",
    )
    parser.add_argument(
        "--distributed",
        action="store_true",
        help="several hosts share the cells (host i of n runs cells i, i+n, ...) through "
        "jax.distributed.initialize; the options below, or a cluster's environment (SLURM, "
        "Open MPI) that JAX reads itself. The root must be on a filesystem every host sees.",
    )
    parser.add_argument("--coordinator", default=None, help="HOST:PORT of host 0.")
    parser.add_argument("--num-hosts", type=int, default=None)
    parser.add_argument("--host-id", type=int, default=None)
    parser.add_argument(
        "--dry-run", action="store_true", help="list the cells, their state and commands."
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    extra: list[str] = []
    if "--" in argv:
        cut = argv.index("--")
        argv, extra = argv[:cut], argv[cut + 1 :]
    args = build_parser().parse_args(argv)
    fields = ("tasks", "action_dmax", "methods", "K", "seeds", "frames", "obs_dmax")
    given = {f: getattr(args, f) for f in fields if getattr(args, f) is not None}
    given = {f: tuple(v) if isinstance(v, list) else v for f, v in given.items()}
    try:
        grid = dataclasses.replace(PRESETS[args.preset], **given)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    try:  # train's own parser: abbreviations and --flag=value forms count too
        given = given_flags(extra)
    except SystemExit:
        print(
            f"error: the flags after -- are not experiments.train flags: {extra}", file=sys.stderr
        )
        return 2
    clash = sorted(given & set(PER_CELL))
    if clash:
        names = ", ".join(f"--{k.replace('_', '-')}" for k in clash)
        print(f"error: {names} are set per cell by the grid, not after --", file=sys.stderr)
        return 2
    if args.jobs < 1:
        print(f"error: --jobs must be >= 1, got {args.jobs}", file=sys.stderr)
        return 2
    try:
        slots = hosts.device_slots(args.devices, args.devices_per_cell) if args.devices else []
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if slots and args.jobs != 1:
        print("error: --devices runs one cell per device slot; drop --jobs", file=sys.stderr)
        return 2
    root = pathlib.Path(args.root or f"runs/{args.preset}")
    todo = cells(grid)
    if args.distributed or args.coordinator or args.num_hosts or args.host_id is not None:
        try:
            index, count = hosts.distributed_host(args.coordinator, args.num_hosts, args.host_id)
        except (ValueError, RuntimeError) as err:
            print(
                f"error: --distributed: jax.distributed could not start ({err}); give "
                "--coordinator HOST:PORT --num-hosts N --host-id I, or run under a cluster "
                "manager JAX knows (SLURM, Open MPI)",
                file=sys.stderr,
            )
            return 2
        todo = hosts.host_share(todo, index, count)
        print(f"== host {index} of {count}: {len(todo)} of the grid's cells", flush=True)
    return run_cells(todo, root, extra, dry_run=args.dry_run, jobs=args.jobs, slots=slots)


if __name__ == "__main__":
    sys.exit(main())
