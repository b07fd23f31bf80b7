"""Table 1 of the paper from run logs: ``python -m experiments.report ROOT [--out FILE.md]``.

Every run directory under ROOT (one with ``config.json``, ``metrics.jsonl`` or ``done``) with a
``done`` marker is read; unfinished ones are listed as skipped. Table 1: rows are method labels
(oracle, memoryless, dcac, dtrpo, dreamer, extended, latent, expected K=1, 2, 4, ...), columns
(task, maximum action delay) pairs such as ``finger_spin a≤4``, cells the final evaluation return,
mean ± std over seeds (ddof=1; runs of one cell are pooled by concatenating their seeds), the best
mean of a column in bold (the oracle, undelayed, is shown in every column of its task but
never bold). A second table gives the dynamics loss and the gradient variance, each
seed's mean over the last fifth of its rows, lowest in bold. A third gives each cell's gradient
updates at the end and its train ratio (replayed steps per env step), since the model-free
baselines update at their own rates (one SAC update per policy step; D-TRPO one per rollout) and
the rows need not compare at equal replay. With ``--out``, the markdown goes to
FILE.md and, per (task, action delay) column, the curves of Fig. 5 (dynamics loss), Fig. 6
(gradient variance) and the returns go beside it as PNGs (needs matplotlib).
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import sys
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from experiments import layout, plot
from experiments.runs import (
    Run,
    dmax,
    final,
    is_finished,
    is_reference,
    is_reference_label,
    label,
    label_order,
    load_run,
    method_of,
    series,
)

#: A table column: (task, maximum action delay).
Group = tuple[str, int]
#: Table cells: (row label, column name) -> pooled per-seed values [S].
Cells = dict[tuple[str, str], np.ndarray]

LOSS_KEYS = ("dyn_loss", "grad_var")
CURVE_KEYS = ("dyn_loss", "grad_var", "eval_return", "train_return")
RUN_FILES = (layout.CONFIG_FILE, layout.METRICS_FILE, layout.DONE_FILE)


def find_runs(root: pathlib.Path) -> tuple[list[pathlib.Path], list[pathlib.Path]]:
    """(finished, unfinished) run directories under ``root`` (``root`` itself included), sorted;
    the inside of a run directory is not searched."""
    finished, unfinished = [], []
    stack = [root]
    while stack:
        path = stack.pop()
        if any((path / name).exists() for name in RUN_FILES):
            (finished if is_finished(path) else unfinished).append(path)
            continue
        stack.extend(p for p in path.iterdir() if p.is_dir())
    return sorted(finished), sorted(unfinished)


def group_of(run: Run) -> Group:
    """The column of a run: its task and the maximum of its action delay."""
    for key in ("task", "action_delay"):
        if key not in run.config:
            raise ValueError(f"{run.path / 'config.json'} has no {key!r}")
    return str(run.config["task"]), dmax(run.config["action_delay"])


def spread_oracle(runs: Sequence[Run]) -> list[Run]:
    """Oracle runs (undelayed, so no action-delay axis) copied into every action-delay column
    of their task that other runs have; the rest unchanged."""
    delayed = [run for run in runs if not is_reference(run)]
    out = list(delayed)
    for run in runs:
        if not is_reference(run):
            continue
        ds = sorted({group_of(r)[1] for r in delayed if r.config.get("task") == run.config["task"]})
        for d in ds or [group_of(run)[1]]:
            config = {**run.config, "action_delay": f"uniform:{d}"}
            out.append(dataclasses.replace(run, config=config))
    return out


def column_name(group: Group) -> str:
    """``"finger_spin a≤4"``."""
    return f"{group[0]} a≤{group[1]}"


def final_return(run: Run) -> np.ndarray | None:
    """``[S]`` final evaluation returns, or ``None`` if the run never evaluated."""
    try:
        return final(run, "eval_return")
    except KeyError:
        return None


def tail_mean(run: Run, key: str) -> np.ndarray | None:
    """``[S]`` means of ``key`` over the last fifth (at least one) of the ``[N]`` rows having it,
    or ``None`` if no row has it."""
    _, values = series(run, key)
    if not len(values):
        return None
    return values[-max(1, len(values) // 5) :].mean(0)


def pool(
    runs: Sequence[Run], stat: Callable[[Run], np.ndarray | None], column: Callable[[Run], str]
) -> Cells:
    """``stat`` of each run, concatenated over the runs of one (label, column) cell."""
    parts: dict[tuple[str, str], list[np.ndarray]] = {}
    for run in runs:
        value = stat(run)
        if value is not None:
            parts.setdefault((label(run), column(run)), []).append(value)
    return {cell: np.concatenate(values) for cell, values in parts.items()}


def mean_std(values: np.ndarray) -> tuple[float, float | None]:
    """Mean of ``[S]`` values and their std (ddof=1), ``None`` for one value."""
    return float(np.mean(values)), float(np.std(values, ddof=1)) if values.size > 1 else None


def format_cell(values: np.ndarray, kind: str) -> str:
    """``"850.3 ± 23.1"`` (kind ``return``) or ``"0.123 ± 0.045"`` (3 significant digits, kind
    ``loss``); just the mean for one seed."""
    mean, std = mean_std(values)
    spec = ".1f" if kind == "return" else ".3g"
    return f"{mean:{spec}}" if std is None else f"{mean:{spec}} ± {std:{spec}}"


def best_rows(cells: Mapping[tuple[str, str], np.ndarray], column: str, higher: bool) -> set[str]:
    """The row labels of the best (highest or lowest) mean in ``column`` (all of them on a tie);
    the undelayed oracle is a reference, not a contender."""
    means = {
        row: float(np.mean(v))
        for (row, col), v in cells.items()
        if col == column and not is_reference_label(row)
    }
    finite = [m for m in means.values() if np.isfinite(m)]
    if not finite:
        return set()
    best = max(finite) if higher else min(finite)
    return {row for row, m in means.items() if m == best}


def markdown_table(
    cells: Mapping[tuple[str, str], np.ndarray],
    rows: Sequence[str],
    columns: Sequence[str],
    *,
    higher: bool,
    kind: str,
) -> str:
    """A markdown table of ``format_cell`` strings, the best per column in bold, ``-`` where a
    cell is missing."""
    best = {col: best_rows(cells, col, higher) for col in columns}

    def text(row: str, col: str) -> str:
        cell = format_cell(cells[row, col], kind)
        return f"**{cell}**" if row in best[col] else cell

    return text_table(cells, rows, columns, text)


def text_table(
    cells: Mapping[tuple[str, str], object],
    rows: Sequence[str],
    columns: Sequence[str],
    text: Callable[[str, str], str],
) -> str:
    """A markdown table of ``text(row, column)`` for the (row, column) pairs in ``cells``, ``-``
    for the others."""
    lines = [
        "| method | " + " | ".join(columns) + " |",
        "| --- |" + " ---: |" * len(columns),
    ]
    for row in rows:
        out = [text(row, col) if (row, col) in cells else "-" for col in columns]
        lines.append(f"| {row} | " + " | ".join(out) + " |")
    return "\n".join(lines) + "\n"


def _layout(runs: Sequence[Run]) -> tuple[list[str], list[Group]]:
    rows = sorted({label(run) for run in runs}, key=label_order)
    return rows, sorted({group_of(run) for run in runs})


def return_table(
    runs: Sequence[Run], stat: Callable[[Run], np.ndarray | None] = final_return
) -> str:
    """Table 1: final ``eval_return`` (or ``stat``'s ``[S]`` per run) per method label (rows) and
    (task, action dmax) column."""
    rows, groups = _layout(runs)
    cells = pool(runs, stat, lambda run: column_name(group_of(run)))
    columns = [column_name(g) for g in groups]
    return markdown_table(cells, rows, columns, higher=True, kind="return")


def loss_table(runs: Sequence[Run], keys: Sequence[str] = LOSS_KEYS) -> str:
    """Last-fifth means of ``keys`` (columns ``"finger_spin a≤4 dyn_loss"``, ...), lowest bold."""
    rows, groups = _layout(runs)
    cells: Cells = {}
    for key in keys:
        cells.update(
            pool(
                runs,
                lambda run, key=key: tail_mean(run, key),
                lambda run, key=key: f"{column_name(group_of(run))} {key}",
            )
        )
    columns = [f"{column_name(g)} {key}" for g in groups for key in keys]
    return markdown_table(cells, rows, columns, higher=False, kind="loss")


def ratio_text(run: Run) -> str:
    """``"ratio 64"`` (the run's ``train_ratio`` flag), ``"on-policy"`` for dtrpo, ``"ratio ?"``
    if the flag is missing."""
    method = method_of(run)
    if method is not None and method.on_policy:
        return "on-policy"
    ratio = run.config.get("train_ratio")
    return "ratio ?" if ratio is None else f"ratio {float(ratio):g}"


def last_updates(run: Run) -> np.ndarray | None:
    """``[1]`` the ``updates`` of the run's last row (NaN if null or absent), ``None`` for a run
    without rows."""
    if not run.rows:
        return None
    updates = run.rows[-1].get("updates")
    return np.array([np.nan if updates is None else updates], np.float64)


def budget_table(runs: Sequence[Run]) -> str:
    """Per (label, column) cell: the ``updates`` of its runs' last rows (their mean; a cell's
    runs are seeds of one setting) and their ``ratio_text`` values, e.g.
    ``"3,125 updates, ratio 64"``; ``-`` where a cell has no run."""
    rows, groups = _layout(runs)

    def column(run: Run) -> str:
        return column_name(group_of(run))

    updates = pool(runs, last_updates, column)
    ratios = pool(runs, lambda run: None if not run.rows else np.array([ratio_text(run)]), column)

    def text(row: str, col: str) -> str:
        known = updates[row, col][np.isfinite(updates[row, col])]
        count = f"{round(float(known.mean())):,}" if known.size else "?"
        return f"{count} updates, {', '.join(sorted(set(ratios[row, col])))}"

    return text_table(updates, rows, [column_name(g) for g in groups], text)


def frames_budget(run: Run) -> int | None:
    """The run's ``frames`` flag, or else the frames of its last row."""
    frames = run.config.get("frames")
    if frames is None and run.rows:
        frames = run.rows[-1]["frames"]
    return None if frames is None else int(frames)


def _values(runs: Sequence[Run], key: str) -> str:
    return ", ".join(sorted({str(run.config.get(key, "?")) for run in runs}))


def render(
    root: pathlib.Path,
    runs: Sequence[Run],
    skipped: Sequence[pathlib.Path],
    figures: Mapping[str, Sequence[pathlib.Path]] | None = None,
) -> str:
    """The whole markdown report; ``figures`` (column name -> PNGs) are linked by file name, as
    they lie beside it."""
    budgets = sorted({b for b in map(frames_budget, runs) if b is not None})
    lines = [
        f"# Report of {root}",
        "",
        f"- runs: {len({run.path for run in runs})} finished",
        f"- frames budget: {', '.join(f'{b:,}' for b in budgets) or '?'}",
        f"- observations: {_values(runs, 'obs')}; observation delays: "
        f"{_values(runs, 'obs_delay')}; action delays: {_values(runs, 'action_delay')}",
    ]
    if skipped:
        lines.append(f"- skipped (unfinished): {', '.join(str(p) for p in skipped)}")
    lines += [
        "",
        "## Final evaluation return",
        "",
        "Mean ± std over seeds (ddof=1) of the last evaluation; a column is a task and the "
        "maximum action delay; best mean in bold.",
        "",
        return_table(runs),
        "## Dynamics loss and gradient variance",
        "",
        "Per seed, the mean over the last fifth of the rows having the metric; then mean ± std "
        "over seeds (ddof=1); lowest in bold.",
        "",
        loss_table(runs),
        "## Training budget",
        "",
        "Gradient updates at the end of each cell and its train ratio (replayed steps per env "
        "step). The model-free baselines update at their own rates, so rows of different ratios "
        "did not replay their data equally often.",
        "",
        budget_table(runs),
    ]
    if figures:
        lines += ["## Curves"]
        for column, paths in figures.items():
            lines += ["", f"### {column}", ""]
            lines += [f"![{path.stem}]({path.name})" for path in paths]
        lines.append("")
    return "\n".join(lines)


def write_figures(runs: Sequence[Run], out: pathlib.Path) -> dict[str, list[pathlib.Path]]:
    """Per (task, action dmax) column and key of ``CURVE_KEYS`` some run has, a PNG beside
    ``out`` (``OUT_finger_spin_a4_dyn_loss.png``); returns column name -> PNGs. ``ImportError``
    without matplotlib."""
    figures = {}
    for group in sorted({group_of(run) for run in runs}):
        paths = figures.setdefault(column_name(group), [])
        members = sorted(
            (r for r in runs if group_of(r) == group), key=lambda r: label_order(label(r))
        )
        for key in CURVE_KEYS:
            if plot.has_key(members, key):
                path = out.with_name(f"{out.stem}_{group[0]}_a{group[1]}_{key}.png")
                paths.append(plot.plot_curves(members, key, path, title=column_name(group)))
    return figures


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__)
    parser.add_argument("root", metavar="ROOT", help="folder of run directories.")
    parser.add_argument("--out", default=None, help="markdown file (PNGs go beside it).")
    args = parser.parse_args(argv)
    root = pathlib.Path(args.root)
    if not root.is_dir():
        print(f"error: {root} is not a directory", file=sys.stderr)
        return 2
    finished, skipped = find_runs(root)
    for path in skipped:
        print(f"skipped (unfinished, no done marker): {path}", file=sys.stderr)
    if not finished:
        print(
            f"error: no finished run (a directory with a done marker) under {root}", file=sys.stderr
        )
        return 2
    try:
        runs = spread_oracle([load_run(path) for path in finished])
        text = render(root, runs, skipped)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.out is None:
        print(text, end="")
        return 0
    out = pathlib.Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        figures = write_figures(runs, out)
    except ImportError as err:
        print(f"warning: {err}; no figures", file=sys.stderr)
        figures = {}
    text = render(root, runs, skipped, figures)
    out.write_text(text)
    print(text, end="")
    for path in [out, *(p for paths in figures.values() for p in paths)]:
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
