"""Returns under random delays, learned on a 2-core CPU: ``python -m experiments.learn_cpu``.

Parts (``--parts``, default ``pilot``), each a set of ``experiments.grid`` cells under ``--root``
(default ``runs/learn_cpu``; a finished cell is skipped and an interrupted one resumed, so the
same command continues):

* ``pilot`` (issue 40, part 1): on the candidate tasks of :data:`PILOT_TASKS` with the delays of
  :data:`PILOT_DELAYS`, the undelayed ``oracle``, ``dreamer`` and ``expected`` K = 1, a few
  seeds; :mod:`experiments.pilot` marks the cells where the oracle learns and the delays hurt
  dreamer by a margin the seeds resolve.
* ``table`` (part 2): on the chosen cells (:data:`TABLE_CELLS`), every row of the paper's
  Table 1 that the CPU affords, 5 seeds, with the paper's ordering tested pair by pair.
* ``oracle`` and ``delayed``: the first CPU benchmark (2026-12-18, cartpole at 100k frames
  undelayed and one delayed cell at 40k frames, 3 seeds).

As each cell finishes, its per-seed files are copied to ``--results`` (default
``benchmarks/results/learning-MACHINE/runs``, committed), and the report ``--out`` (default
``benchmarks/results/learning-MACHINE.md``, figures in the folder of the same name) is written
from them; ``--report-only`` rewrites it. ``--machine card`` gives the pilot and table cells the
accelerator's size (``benchmarks/device_learn.sh``). The sizes were picked from measurements
(docs/decisions/benchmarks.md).
"""

from __future__ import annotations

import argparse
import datetime
import pathlib
import sys

from experiments import layout
from experiments.grid import run_cells
from experiments.learn_cells import MACHINES, PARTS, all_cells, log_invocation, publish, restore
from experiments.learn_report import write_report


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m experiments.learn_cpu", description=__doc__)
    parser.add_argument("--parts", nargs="+", default=["pilot"], choices=PARTS)
    parser.add_argument("--root", default="runs/learn_cpu", help="folder of the cells.")
    parser.add_argument(
        "--machine",
        default="cpu",
        choices=sorted(MACHINES),
        help="agent size of the pilot and table cells (MACHINES).",
    )
    parser.add_argument(
        "--results",
        default=None,
        help="committed per-seed results of the finished cells, which the "
        "report reads (default benchmarks/results/learning-MACHINE/runs).",
    )
    parser.add_argument(
        "--out", default=None, help="the report (default benchmarks/results/learning-MACHINE.md)."
    )
    parser.add_argument("--jobs", type=int, default=1, help="cells at once (experiments.grid).")
    parser.add_argument("--report-only", action="store_true", help="only rewrite the report.")
    parser.add_argument("--no-report", action="store_true", help="run the cells only.")
    parser.add_argument("--dry-run", action="store_true", help="list the cells and commands.")
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    root = pathlib.Path(args.root)
    base = pathlib.Path("benchmarks/results") / f"learning-{args.machine}"
    results = pathlib.Path(args.results) if args.results else base / "runs"
    out = pathlib.Path(args.out) if args.out else base.with_suffix(".md")
    todo = all_cells(args.parts, args.machine)
    if not args.dry_run:  # cells that finished under an earlier version of this command
        for cell in todo:
            if layout.is_done(root / cell.name):
                publish(root, results, cell.name)
    if not args.report_only:
        if not args.dry_run:
            restore(results, root, [cell.name for cell in todo])
        start = datetime.datetime.now(datetime.UTC)
        code = run_cells(todo, root, dry_run=args.dry_run, jobs=args.jobs,
                         on_done=lambda name: publish(root, results, name))  # fmt: skip
        if not args.dry_run:
            log_invocation(results, argv, start, code)
        if code:
            return code
    if args.dry_run or args.no_report:
        return 0
    if not results.is_dir():
        print(f"error: {results} holds no runs; run without --report-only first", file=sys.stderr)
        return 2
    print(write_report(results, out, argv, args.machine))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
