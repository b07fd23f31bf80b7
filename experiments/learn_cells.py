"""The cells of ``python -m experiments.learn_cpu``: what each part runs, with which flags, and
where the per-seed results of a finished cell are committed (see :mod:`experiments.learn_cpu`).
"""

from __future__ import annotations

import dataclasses
import datetime
import itertools
import json
import pathlib
from collections.abc import Sequence

from delayjax import methods as method_records
from experiments import layout
from experiments.grid import Cell, Grid, cells
from experiments.runtime import cpu_name

#: Flags of every cell: from proprioception, an evaluation of 8 episodes per seed every 5
#: reports (and after the last); then the machine's (:data:`MACHINES`).
COMMON = ("--obs", "proprio", "--eval-every", "5", "--eval-episodes", "8")
#: Agent size per machine: the debug model with 8 environments on the 2-core CPU, size1m (16
#: environments, its preset's) on a lent accelerator (``benchmarks/device_learn.sh``).
MACHINES = {"cpu": ("--preset", "debug", "--num-envs", "8"), "card": ("--preset", "size1m")}
AGENT = (*COMMON, *MACHINES["cpu"])
WHERE = {"cpu": "a 2-core CPU", "card": "the lent accelerator"}
#: Flags of the world-model cells only (the SAC baselines update once per policy step).
MODEL_BASED = ("--train-ratio", "64")
#: Final evaluation returns the undelayed agent is asked to reach.
TARGETS = {"cartpole_balance": 900.0, "cartpole_swingup": 700.0}
#: Environment frames per cell of each part.
ORACLE_FRAMES = 100_000
DELAYED_FRAMES = 40_000
ORACLE_TASKS = ("cartpole_balance", "cartpole_swingup")
DELAYED_TASK = "cartpole_swingup"
#: expected's merge periods and, per K, its execution model (flags after the cell's own).
EXPECTED = {2: (), 4: ("--execution-model", "collapsed")}
#: The pilot (issue 40, part 1): candidate tasks and (observation, action) delay maxima, each
#: run as oracle (once per task), dreamer and expected K = 1, PILOT_SEEDS seeds, PILOT_FRAMES.
PILOT_TASKS = ("cartpole_balance", "cartpole_swingup", "finger_spin", "walker_stand",
               "walker_walk", "finger_turn_easy")  # fmt: skip
PILOT_DELAYS = ((8, 4), (4, 2))
PILOT_FRAMES = {"cpu": 100_000, "card": 100_000}
PILOT_SEEDS = {"cpu": 2, "card": 3}
#: Seeds of a second run of each pilot cell on the CPU (base seed EXTRA_SEED, folder
#: ``pilot/x/``), pooled with the first: 3 seeds in all, the third added once a task's cells
#: have run. The base seed is far from 0's: the run's evaluation and random-policy keys are
#: ``seed + 1`` and ``seed + 2``.
PILOT_EXTRA = {"cpu": 1, "card": 0}
EXTRA_SEED = 100
#: Seeds of a third run of each task's oracle (base seed 2 EXTRA_SEED, ``pilot/x2/``): the
#: oracle is the reference of both delay cells of its task, and its spread over seeds sets most
#: of the standard error of oracle minus dreamer (cartpole_balance: 615 to 988 over 3 seeds).
ORACLE_EXTRA = {"cpu": 2, "card": 0}
#: The table (part 2): cells chosen from the pilot, ``(task, observation dmax, action dmax)``
#: (docs/decisions/benchmarks.md), TABLE_SEEDS seeds each, TABLE_FRAMES.
TABLE_CELLS: tuple[tuple[str, int, int], ...] = (
    ("cartpole_balance", 8, 4),
    ("cartpole_balance", 4, 2),
)
TABLE_FRAMES = {"cpu": 100_000, "card": 100_000}
TABLE_SEEDS = 5
#: Base seed of the table's first run of each row, away from the pilot's (0, 100, 200): the
#: cells were chosen on the pilot's seeds, so the table measures them on fresh ones. A row run
#: in several parts (:data:`TABLE_EXPECTED`) adds EXTRA_SEED per part, under ``table/xJ/``.
TABLE_SEED = 1000
#: The table's rows besides oracle: world-model methods, then expected per variant (folder
#: suffix, K, flags, seeds per run), then the model-free baselines (at their own update rates).
TABLE_MODEL_BASED = ("dreamer", "latent", "extended")
PAPER_FLAGS = ("--execution-model", "paper", "--prior", "open_loop")
COLLAPSED = ("--execution-model", "collapsed")
#: K = 4 runs the collapsed chain: the exact one costs 17x dreamer's update at the debug size
#: (docs/decisions/benchmarks.md), and the fidelity table found the two level. The expected
#: rows cost 4 to 7 times dreamer's update, so their 5 seeds run in parts of 2 (K = 4: 1) that
#: each finish within a working stretch of three hours on the 2-core CPU.
TABLE_EXPECTED = (
    ("", 1, (), 2),
    ("", 2, (), 2),
    ("", 4, COLLAPSED, 1),
    ("-paper", 2, PAPER_FLAGS, 2),
)
TABLE_MODEL_FREE = method_records.names(method_records.Family.MODEL_FREE)
PARTS = ("oracle", "delayed", "pilot", "table")
SEEDS = 3
#: The heading of a hand-written reading at the end of the report, which a rewrite keeps.
NOTES = "## Reading (written by hand)"
#: The file under the results folder that records how the cells were run.
INVOCATIONS = "learn_cpu_runs.jsonl"
#: The files of a finished cell that are committed (per-seed metrics, no checkpoints).
KEPT = layout.RESULT_FILES
#: The report of the first CPU benchmark (the ``oracle`` and ``delayed`` parts, 2026-12-18),
#: whose runs were not committed: kept as written.
EARLIER = "learning-cpu-2026-12-18.md"


def grids(parts: Sequence[str], machine: str = "cpu") -> list[tuple[str, Grid]]:
    """``(folder under the root, grid)`` of each set of cells of ``parts``, in run order; the
    delayed part has its own oracle cell, at its own budget. ``oracle`` and ``delayed`` (the
    first CPU benchmark) always run on the CPU's flags."""
    out = []
    if "oracle" in parts:
        out.append(("oracle", _grid(ORACLE_TASKS, ("oracle",), ORACLE_FRAMES, MODEL_BASED)))
    if "delayed" in parts:
        task, frames = (DELAYED_TASK,), DELAYED_FRAMES
        for k, flags in EXPECTED.items():  # the longest cells first: --jobs then ends together
            grid = _grid(task, ("expected",), frames, MODEL_BASED)
            out.append(("delayed", dataclasses.replace(grid, K=(k,), expected_flags=flags)))
        out.append(("delayed", _grid(task, ("oracle", "dreamer", "latent"), frames, MODEL_BASED)))
        out.append(("delayed", _grid(task, ("memoryless", "dcac"), frames, ())))
    agent = (*COMMON, *MACHINES[machine])
    if "pilot" in parts:
        frames, seeds, extra = PILOT_FRAMES[machine], PILOT_SEEDS[machine], PILOT_EXTRA[machine]
        more = ("--seed", str(EXTRA_SEED))
        phases = (("oracle", "dreamer"), ("expected",))  # the cells that choose, first
        for methods, task in itertools.product(phases, PILOT_TASKS):
            base = Grid(tasks=(task,), action_dmax=(0,), methods=("oracle",), seeds=seeds,
                        frames=frames, flags=(*agent, *MODEL_BASED))  # fmt: skip
            mine = [("pilot/oracle", base)] if "oracle" in methods else []
            for obs, act in PILOT_DELAYS:
                grid = dataclasses.replace(base, methods=methods[-1:], K=(1,),
                                           action_dmax=(act,), obs_dmax=obs)  # fmt: skip
                mine.append((f"pilot/o{obs}", grid))
            out += mine
            if extra:  # more seeds of the same cells, from their own base seed
                out += [(f"pilot/x/{folder.removeprefix('pilot/')}",
                         dataclasses.replace(g, seeds=extra, flags=(*g.flags, *more)))
                        for folder, g in mine]  # fmt: skip
            if ORACLE_EXTRA[machine] and "oracle" in methods:
                flags = (*base.flags, "--seed", str(2 * EXTRA_SEED))
                out.append(
                    (
                        "pilot/x2/oracle",
                        dataclasses.replace(base, seeds=ORACLE_EXTRA[machine], flags=flags),
                    )
                )
    if "table" in parts:
        if not TABLE_CELLS:
            raise ValueError("the table's cells are chosen by the pilot: run --parts pilot first "
                             "and set experiments.learn_cells.TABLE_CELLS")  # fmt: skip
        for task, obs, act in TABLE_CELLS:
            out += table_grids(task, obs, act, agent, TABLE_FRAMES[machine])
    return out


def table_grids(task: str, obs: int, act: int, agent: tuple[str, ...], frames: int
                ) -> list[tuple[str, Grid]]:  # fmt: skip
    """The table's runs of one cell in run order: the world-model rows of 5 seeds in one run
    (oracle, dreamer, latent, extended), expected per :data:`TABLE_EXPECTED` (in parts), the
    model-free baselines."""
    base = Grid(tasks=(task,), action_dmax=(act,), methods=("oracle",), seeds=TABLE_SEEDS,
                frames=frames, obs_dmax=obs, flags=(*agent, *MODEL_BASED))  # fmt: skip
    row = lambda method: dataclasses.replace(base, methods=(method,))  # noqa: E731
    out = in_parts("oracle", base)
    for method in TABLE_MODEL_BASED:
        out += in_parts(f"o{obs}", row(method))
    for suffix, k, flags, per_run in TABLE_EXPECTED:
        grid = dataclasses.replace(base, methods=("expected",), K=(k,), expected_flags=flags)
        out += in_parts(f"o{obs}{suffix}", grid, per_run)
    free = dataclasses.replace(base, methods=TABLE_MODEL_FREE, flags=agent)
    return out + in_parts(f"o{obs}", free)


def in_parts(folder: str, grid: Grid, per_run: int = TABLE_SEEDS) -> list[tuple[str, Grid]]:
    """``grid``'s seeds as runs of at most ``per_run`` seeds: ``("table/FOLDER", first)``, then
    ``("table/xJ/FOLDER", part J)``; part J has base seed ``TABLE_SEED + J * EXTRA_SEED``. The
    report pools the parts of a row."""
    out = []
    for j, start in enumerate(range(0, grid.seeds, per_run)):
        flags = (*grid.flags, "--seed", str(TABLE_SEED + j * EXTRA_SEED))
        part = dataclasses.replace(grid, seeds=min(per_run, grid.seeds - start), flags=flags)
        out.append((f"table/x{j}/{folder}" if j else f"table/{folder}", part))
    return out


def all_cells(parts: Sequence[str], machine: str = "cpu") -> list[Cell]:
    """Every cell of ``parts``, named ``FOLDER/CELL`` (``oracle/cartpole_balance-oracle``); a
    cell listed twice (the oracle of a task in two delay cells) once."""
    out = {}
    for folder, g in grids(parts, machine):
        for c in cells(g):
            out.setdefault(f"{folder}/{c.name}", Cell(f"{folder}/{c.name}", c.flags))
    return list(out.values())


def _grid(tasks, methods, frames: int, flags: tuple[str, ...]) -> Grid:
    return Grid(tasks=tasks, action_dmax=(4,), methods=methods, seeds=SEEDS, frames=frames,
                obs_dmax=8, flags=(*AGENT, *flags))  # fmt: skip


def publish(root: pathlib.Path, results: pathlib.Path, name: str) -> None:
    """Copies the :data:`KEPT` files of the finished cell ``root / name`` to ``results / name``
    (the committed per-seed results)."""
    dest = results / name
    dest.mkdir(parents=True, exist_ok=True)
    for file in KEPT:
        if (root / name / file).exists():
            (dest / file).write_bytes((root / name / file).read_bytes())


def restore(results: pathlib.Path, root: pathlib.Path, names: Sequence[str]) -> list[str]:
    """Copies each finished cell of ``names`` that ``results`` holds and ``root`` lacks into
    ``root``, so that the grid skips it (a fresh clone then runs only what is missing);
    returns the names copied."""
    copied = []
    for name in names:
        if layout.is_done(results / name) and not layout.is_done(root / name):
            publish(results, root, name)
            copied.append(name)
    return copied


def log_invocation(
    root: pathlib.Path, argv: Sequence[str], start: datetime.datetime, code: int = 0
) -> None:
    """Appends the command, its start and end (UTC), its exit code and the machine to
    ``root``'s :data:`INVOCATIONS`, so that the report says how its cells were run (``--jobs``
    changes their wall-clock) and for how many process-hours."""
    end = datetime.datetime.now(datetime.UTC)
    entry = dict(argv=list(argv), start=start.isoformat(timespec="seconds"),
                 end=end.isoformat(timespec="seconds"), exit=code, machine=cpu_name())  # fmt: skip
    root.mkdir(parents=True, exist_ok=True)
    with open(root / INVOCATIONS, "a") as f:
        f.write(json.dumps(entry) + "\n")


def invocations(root: pathlib.Path) -> list[str]:
    """Markdown items of the commands that ran the cells under ``root``."""
    path = root / INVOCATIONS
    if not path.exists():
        return []
    items = []
    for line in path.read_text().splitlines():
        entry = json.loads(line)
        command = " ".join(["python -m experiments.learn_cpu", *entry["argv"]])
        where = f" on {entry['machine']}" if "machine" in entry else ""
        stopped = " (stopped; resumed later)" if entry.get("exit", 0) else ""
        items.append(f"  - `{command}`: {entry['start']} to {entry['end']}{where}{stopped}")
    return items
