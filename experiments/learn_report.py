"""The report of ``python -m experiments.learn_cpu``: the pilot, the table per chosen cell and
the first CPU benchmark, from the committed per-seed results (see :mod:`experiments.learn_cpu`).
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import pathlib
import re
from collections.abc import Sequence

import numpy as np

from delayjax import methods
from experiments import dreamerv3_scores, layout, learn_cells, pilot, plot, report
from experiments.fidelity import bounds
from experiments.learn_cells import (
    COMMON,
    DELAYED_FRAMES,
    DELAYED_TASK,
    EARLIER,
    EXPECTED,
    MACHINES,
    MODEL_BASED,
    NOTES,
    ORACLE_TASKS,
    TARGETS,
    WHERE,
    all_cells,
    invocations,
)
from experiments.runs import Run, label, label_order, load_run, series
from experiments.runtime import commit, machine

# -- reading the runs ----------------------------------------------------------------------


def random_returns(runs: Sequence[Run]) -> np.ndarray:
    """The random policy's returns of all ``runs`` pooled (``[episodes]``; empty if none
    recorded them)."""
    return np.concatenate([pilot.random_returns(run) for run in runs] or [np.zeros(0)])


def wall_clock(run: Run, key: str) -> tuple[np.ndarray, np.ndarray]:
    """``elapsed_s`` ``[N]`` (seconds since the run's process started, compilation included,
    all seeds together) and the ``[N, S]`` values of the rows having ``key``."""
    rows = [row for row in run.rows if row.get(key) is not None]
    return np.asarray([row["elapsed_s"] for row in rows]), series(run, key)[1]


def _delayed(run: Run) -> bool:
    """Whether ``run`` trained on a delayed task (its random policy is the delayed task's)."""
    return methods.get(str(run.config.get("method"))).delayed


def _mean_std(values: np.ndarray) -> str:
    """``report.format_cell``'s mean ± std of returns, ``-`` for no values."""
    return "-" if values.size == 0 else report.format_cell(values, "return")


#: Welch's test of per-seed values (:func:`experiments.pilot.welch`).
compare = pilot.welch


def _expected_label(k: int) -> str:
    """The table's row label (``runs.label``) of the expected cell of merge period ``k``."""
    flags = EXPECTED[k]
    model = flags[flags.index("--execution-model") + 1] if "--execution-model" in flags else None
    config = dict(method="expected", K=k, execution_model=model)
    return label(Run(pathlib.Path(), config, []))


#: The paper's ordering, pair by pair: (better, worse) row labels of the delayed table.
#: The rows a table lacks are left out, so one list serves the first benchmark (expected K = 2
#: and K = 4 collapsed) and the table (K = 1, 2, 4 exact and K = 2 as the paper writes it).
ORDER = (
    ("expected K=1", "latent"),
    (_expected_label(2), "latent"),
    (_expected_label(4), "latent"),
    ("latent", "dreamer"),
    ("expected K=2", "expected K=1"),
    (_expected_label(4), _expected_label(2)),
    ("expected K=2", "expected K=2 (paper)"),
)
MODEL_FREE = methods.names(methods.Family.MODEL_FREE)
MODEL_BASED_ROWS = (
    "dreamer", "extended", "latent", *(_expected_label(k) for k in EXPECTED), "expected K=1",
    "expected K=2 (paper)",
)  # fmt: skip


def ordering(finals: dict[str, np.ndarray]) -> list[str]:
    """Markdown lines testing :data:`ORDER` and model-based above model-free (the best mean of
    each side) on the final returns per row label ``[S]``."""
    pairs = [(a, b) for a, b in ORDER if a in finals and b in finals]
    based = [r for r in MODEL_BASED_ROWS if r in finals]
    free = [r for r in MODEL_FREE if r in finals]
    if based and free:
        best = lambda rows: max(rows, key=lambda r: finals[r].mean())  # noqa: E731
        pairs.append((best(based), best(free)))
    lines = []
    if "oracle" in finals and "dreamer" in finals:  # the table's premise, on its own seeds
        diff, se, p, verdict = compare(finals["oracle"], finals["dreamer"])
        lines.append(f"- oracle above dreamer (the loss the delays cause, to recover): "
                     f"{diff:+.1f} ± {se:.1f} (s.e.), p = {p:.2g}: **{verdict}**")  # fmt: skip
    for a, b in pairs:
        diff, se, p, verdict = compare(finals[a], finals[b])
        lines.append(f"- {a} above {b}: {diff:+.1f} ± {se:.1f} (s.e.), p = {p:.2f}: **{verdict}**")
    return lines


# -- the report ----------------------------------------------------------------------------


def plot_learning(runs: Sequence[Run], task: str, path: pathlib.Path) -> pathlib.Path:
    """Two panels for ``task``: evaluation return against frames (with the official DreamerV3
    curve, the random policy and the target) and against wall-clock seconds; mean ± std over
    each run's seeds."""
    fig = plot.figure((10, 3.6))
    by_frames, by_time = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for i, run in enumerate(runs):
        color = f"C{i % 10}"
        for ax, (x, values) in (
            (by_frames, series(run, "eval_return")),
            (by_time, wall_clock(run, "eval_return")),
        ):
            mean, std = values.mean(1), values.std(1)
            ax.plot(x, mean, color=color, marker="o", markersize=3, label=f"ours: {label(run)}")
            ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    frames = max(int(run.rows[-1]["frames"]) for run in runs)
    curve = dreamerv3_scores.CURVES.get(task)
    if curve is not None:
        n = min(len(curve), frames // dreamerv3_scores.STEP)
        x = dreamerv3_scores.FIRST + dreamerv3_scores.STEP * np.arange(n)
        mean, std = np.asarray(curve[:n]).T
        by_frames.plot(x, mean, color="k", ls="--", lw=1, label="DreamerV3 official (train)")
        by_frames.fill_between(x, mean - std, mean + std, color="k", alpha=0.1, lw=0)
    rand = random_returns(runs)
    for ax in (by_frames, by_time):
        if rand.size:
            ax.axhline(rand.mean(), color="grey", ls=":", label="random policy")
        if task in TARGETS:
            ax.axhline(TARGETS[task], color="C3", ls="-.", lw=1, label="target")
        ax.set_ylabel(plot.AXIS_LABELS["eval_return"])
        ax.grid(alpha=0.3)
    by_frames.set_xlabel(plot.FRAMES_LABEL)
    by_time.set_xlabel("wall-clock seconds (3 seeds together, compilation included)")
    by_frames.legend(fontsize=7)
    by_frames.set_title(task, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def oracle_section(runs: dict[str, Run], figdir: pathlib.Path, link: str) -> list[str]:
    lines = [
        "## Undelayed DreamerV3 (oracle) from proprioception",
        "",
        "Final evaluation return (mean action, 8 episodes per seed), mean ± std over 3 vmapped "
        "seeds (ddof=1); the random policy's return over all its episodes in these runs; the "
        "official DreamerV3 score at the same frames (5 seeds, training episodes, size12m at "
        "train ratio 512 with 16 environments; `experiments/dreamerv3_scores.py`); wall-clock "
        "of the whole cell (3 seeds together, compilation included).",
        "",
        "| task | frames | ours | target | reached | random policy | DreamerV3 (official) "
        "| wall-clock |",
        "| --- | ---: | ---: | ---: | --- | ---: | ---: | ---: |",
    ]
    figures, short = [], []
    for task, run in runs.items():
        finals = report.final_return(run)
        frames = int(run.rows[-1]["frames"])
        official = dreamerv3_scores.at(task, frames)
        ref = (
            "-" if official is None else f"{official[1]:.1f} ± {official[2]:.1f} at {official[0]:,}"
        )
        target = TARGETS.get(task)
        reached = "-" if target is None or finals is None else (
            "yes" if finals.mean() >= target else "no")  # fmt: skip
        lines.append(
            f"| {task} | {frames:,} | {_mean_std(finals if finals is not None else np.zeros(0))} "
            f"| {target or '-'} | {reached} | {_mean_std(random_returns([run]))} | {ref} "
            f"| {wall_seconds(run):.0f} s |"
        )
        figures.append(plot_learning([run], task, figdir / f"oracle_{task}.png"))
        if reached == "no":
            short.append(_shortfall(task, run, finals.mean(), target, frames))
    lines += ["", *short, "", *(f"![{p.stem}]({link}/{p.name})" for p in figures)]
    return [*lines, ""]


def _shortfall(task: str, run: Run, reached: float, target: float, frames: int) -> str:
    """A markdown item: how far ``run`` is from ``target`` and, at the slope of its curve, how
    many more frames and hours it would need."""
    rate, seconds = slope(run)
    text = (f"- {task}: {reached:.1f} of {target:.0f} after {frames:,} frames; over the second "
            f"half of the run the mean evaluation return rose {rate * 1e4:+.1f} per 10k frames "
            "(least squares)")  # fmt: skip
    if rate > 0:
        more = (target - reached) / rate
        text += (f", so at that slope the target needs about {more:,.0f} more frames, "
                 f"{more * seconds / 3600:.1f} more hours of this cell")  # fmt: skip
    return text + "."


def slope(run: Run) -> tuple[float, float]:
    """The least-squares slope of the seeds' mean evaluation return against frames over the
    second half of the run's frames (return per frame), and the run's wall-clock seconds per
    frame over that half."""
    frames, values = series(run, "eval_return")
    half = frames >= frames[-1] / 2
    rate = float(np.polyfit(frames[half], values[half].mean(1), 1)[0]) if half.sum() > 1 else 0.0
    rows = [row for row in run.rows if row["frames"] >= frames[-1] / 2]
    seconds = (rows[-1]["elapsed_s"] - rows[0]["elapsed_s"]) / max(
        rows[-1]["frames"] - rows[0]["frames"], 1
    )
    return rate, seconds


def common_frames(runs: Sequence[Run]) -> int:
    """The latest evaluation frame that every run reached (its last evaluation at least)."""
    return min(int(series(run, "eval_return")[0][-1]) for run in runs)


def truncate(run: Run, frames: int) -> Run:
    """``run`` with only its rows up to ``frames``."""
    return dataclasses.replace(run, rows=[row for row in run.rows if row["frames"] <= frames])


def wall_seconds(run: Run) -> float:
    """The run's wall-clock over all its processes: ``elapsed_s`` restarts from 0 when a run is
    resumed, so each process's last value is summed."""
    total, last = 0.0, 0.0
    for row in run.rows:
        if row["elapsed_s"] < last:
            total += last
        last = row["elapsed_s"]
    return total + last


def cost_table(runs: Sequence[Run]) -> list[str]:
    """Markdown rows: per run (each part of a row), its seeds, its wall-clock
    (:func:`wall_seconds`), the compilation in it (``compile_s`` summed), the seconds per 10k
    frames without compilation, and that rate per seed over dreamer's per seed."""

    def compiling(run: Run) -> float:
        return sum(row.get("compile_s") or 0.0 for row in run.rows)

    def rate(run: Run) -> float:
        return (wall_seconds(run) - compiling(run)) / run.rows[-1]["frames"] * 1e4

    def per_seed(run: Run) -> float:
        return rate(run) / max(int(run.config.get("seeds") or 1), 1)

    ordered = sorted(runs, key=lambda r: label_order(label(r)))
    ref = next((per_seed(run) for run in ordered if label(run) == methods.NAIVE), None)
    head = "| method | seeds | wall-clock | compilation | s per 10k frames | per seed / dreamer |"
    lines = [head, "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for run in ordered:
        ratio = "-" if ref is None else f"{per_seed(run) / ref:.2f}"
        lines.append(f"| {label(run)} | {run.config.get('seeds', '?')} | {wall_seconds(run):.0f} s "
                     f"| {compiling(run):.0f} s | {rate(run):.0f} | {ratio} |")  # fmt: skip
    return lines


def process_hours(runs: Sequence[Run]) -> float:
    """The wall-clock hours of ``runs`` summed (:func:`wall_seconds`)."""
    return sum(wall_seconds(run) for run in runs if run.rows) / 3600


def _row_key(item: tuple[str, np.ndarray]) -> tuple:
    return label_order(item[0])


def table_section(runs: dict[str, Run], figdir: pathlib.Path, link: str, machine_name: str
                  ) -> list[str]:  # fmt: skip
    """Part 2: one :func:`delayed_section` per chosen cell of :data:`TABLE_CELLS` that has
    runs (``table/[xJ/]oO[-paper]/TASK-aA-*`` and the task's ``table/[xJ/]oracle``), the parts
    of a row pooled (:func:`merge_parts`) and each seed scored by the pilot's tail mean."""
    lines = []
    for task, obs, act in learn_cells.TABLE_CELLS:
        mine = re.compile(rf"table/(x\d+/)?(oracle/{task}-oracle|o{obs}(-paper)?/{task}-a{act}-.+)")
        chosen = [run for name, run in sorted(runs.items()) if mine.fullmatch(name)]
        chosen = [run for run in chosen if len(series(run, "eval_return")[0])]
        if len(chosen) > 1:
            title = f"Table: {task}, observation U[0, {obs}], action U[0, {act}]"
            planned = learn_cells.TABLE_FRAMES[machine_name]
            lines += delayed_section(chosen, figdir, link, title, planned, f"table_o{obs}",
                                     tail=True)  # fmt: skip
    return lines


def merge_parts(runs: Sequence[Run]) -> list[Run]:
    """The runs of one row (same label and column) as one run whose per-seed values are the
    parts' concatenated, at the frames every part reached; its path, config and scalars
    (``elapsed_s``, ...) are its first part's. A row of one run is returned as it is."""
    groups: dict[tuple, list[Run]] = {}
    for run in runs:
        groups.setdefault((label(run), report.group_of(run)), []).append(run)
    out = []
    for group in groups.values():
        if len(group) == 1:
            out.append(group[0])
            continue
        by_frames = [{row["frames"]: row for row in run.rows} for run in group]
        rows = []
        for frames in sorted(set.intersection(*(set(b) for b in by_frames))):
            parts = [b[frames] for b in by_frames]
            row = dict(parts[0])
            for key, value in row.items():
                if isinstance(value, list) and all(isinstance(p.get(key), list) for p in parts):
                    row[key] = [v for p in parts for v in p[key]]
            rows.append(row)
        seeds = sum(int(run.config.get("seeds") or 0) for run in group)
        out.append(dataclasses.replace(group[0], config={**group[0].config, "seeds": seeds},
                                       rows=rows))  # fmt: skip
    return out


def delayed_section(
    runs: list[Run],
    figdir: pathlib.Path,
    link: str,
    title: str = f"{DELAYED_TASK} with random delays: observation U[0, 8], action U[0, 4]",
    planned: int = DELAYED_FRAMES,
    prefix: str = "delayed",
    tail: bool = False,
) -> list[str]:
    """A delayed cell's table (every method a row), every run read at :func:`common_frames`
    (so that a cell stopped early for time is compared with the others at equal frames), the
    runs of a row pooled (:func:`merge_parts`). A seed's return is its last evaluation, or
    with ``tail`` the mean of its evaluations over the last fifth (:func:`pilot.tail_returns`)."""
    frames = common_frames(runs)
    short = sorted(f"`{run.path.name}` ({run.rows[-1]['frames']:,})" for run in runs
                   if not layout.is_done(run.path))  # fmt: skip
    parts = [truncate(run, frames) for run in runs]
    runs = report.spread_oracle(merge_parts(parts))

    def score(run: Run) -> np.ndarray | None:
        return pilot.tail_returns(run, frames) if tail else report.final_return(run)

    finals = report.pool(runs, score, lambda run: "final")
    finals = {row: v for (row, _), v in finals.items()}
    rand = random_returns([run for run in parts if _delayed(run)] or parts)
    when = f"at {frames:,} frames, the last evaluation every cell reached"
    if tail:
        when = (f"per seed, the mean of its evaluations over the last fifth of {frames:,} "
                "frames (the last evaluation every cell reached)")  # fmt: skip
    if short:
        when += f" (stopped before the {planned:,} planned, for time: {', '.join(short)})"
    lines = [
        f"## {title}, per message",
        "",
        f"Evaluation return {when}; mean ± std over seeds (ddof=1), best delayed mean in bold "
        f"(the undelayed oracle is a reference). Random policy: {_mean_std(rand)} "
        f"({rand.size} episodes). The other tables and the curves are cut at the same frames.",
        "",
        report.return_table(runs, score),
        "Per seed: "
        + "; ".join(
            f"{row} {', '.join(f'{v:.0f}' for v in values)}"
            for row, values in sorted(finals.items(), key=_row_key)
        )
        + ".",
        "",
        "### The paper's ordering, pair by pair",
        "",
        "Difference of the mean returns ± its standard error over the seeds, and the two-sided "
        "p-value of Welch's t-test; it *holds* where p < 0.05 and the difference is positive, is "
        "*reversed* where p < 0.05 and it is negative, and is *unresolved* otherwise (the seeds "
        "cannot tell). Model-based against model-free compares the best mean of each side.",
        "",
        *ordering(finals),
        "",
        "### Dynamics loss and gradient variance",
        "",
        "Per seed, the mean over the last fifth of the rows; mean ± std over seeds; lowest bold.",
        "",
        report.loss_table(runs),
        "### Training budget",
        "",
        report.budget_table(runs),
        "Wall-clock of each run, its seeds together (a row of several runs lists each), in the "
        "process that made it. Runs shared the cores with one other run, and the seeds of a run "
        "are vmapped, so the ratios per seed to dreamer are rough; the update cost measured in "
        "one run is the benchmark's (`delayed_update.md`):",
        "",
        *cost_table(parts),
        "",
    ]
    figures = report.write_figures(runs, figdir / f"{prefix}.md")
    for paths in figures.values():
        lines += [f"![{p.stem}]({link}/{p.name})" for p in paths]
    return [*lines, ""]


def pilot_section(runs: dict[str, Run], results: pathlib.Path, figdir: pathlib.Path,
                  link: str) -> list[str]:  # fmt: skip
    """The pilot's table (:mod:`experiments.pilot`) with each cell's physics ceiling where
    ``results``' sibling ``ceilings/`` holds one, and a figure per task."""
    by_cell = pilot.candidates(runs)
    verdicts = [pilot.judge(cell, cell_runs) for cell, cell_runs in by_cell.items()]
    ceilings = {}
    for cell in by_cell:
        path = bounds.cell_dir(results.parent / "ceilings", cell.task, "proprio", cell.obs,
                               cell.act) / f"{bounds.CEILING}.json"  # fmt: skip
        if path.exists():
            ceilings[cell] = json.loads(path.read_text())
    tasks = dict.fromkeys(cell.task for cell in by_cell)
    figures = [pilot.plot_task(t, by_cell, figdir / f"pilot_{t}.png") for t in tasks]
    return pilot.section(verdicts, ceilings, figures, link)


def write_report(
    root: pathlib.Path, out: pathlib.Path, argv: Sequence[str], machine_name: str = "cpu"
) -> str:
    """Writes ``out`` and its figures (in the folder ``out`` without its suffix) from the
    finished runs under ``root`` (the committed results); returns the markdown."""
    finished, skipped = report.find_runs(root)
    runs = {str(path.relative_to(root)): load_run(path) for path in finished}
    figdir, link = out.with_suffix(""), out.with_suffix("").name
    oracle = {t: runs[f"oracle/{t}-oracle"] for t in ORACLE_TASKS if f"oracle/{t}-oracle" in runs}
    names = {cell.name for cell in all_cells(["delayed"])}
    stopped = {str(p.relative_to(root)): p for p in skipped}
    delayed = [run for name, run in sorted(runs.items()) if name in names]
    delayed += [load_run(p) for name, p in sorted(stopped.items()) if name in names]
    delayed = [run for run in delayed if len(series(run, "eval_return")[0])]
    skipped = [p for name, p in stopped.items() if name not in names]
    pilot_runs = {name: run for name, run in runs.items() if name.startswith("pilot/")}
    agent = " ".join((*COMMON, *MACHINES[machine_name]))
    lines = [
        f"# Returns under random delays, learned on {WHERE[machine_name]}",
        "",
        "- the cells were run by (a cell finished earlier is skipped, `--jobs N` runs N at once on "
        "the same cores, which stretches their wall-clock):",
        *(invocations(root) or ["  - (not recorded)"]),
        f"- this report: `{' '.join(['python -m experiments.learn_cpu', *argv])}`",
        f"- commit: `{commit()}`; date: {datetime.date.today().isoformat()}",
        f"- report written on: {machine()}",
        f"- flags of every pilot and table cell: `{agent}`, and `{' '.join(MODEL_BASED)}` for "
        "the world-model methods; the seeds of a cell are vmapped in one process",
        f"- per-seed results (metrics, random policy, configs): `{root}`; "
        f"{process_hours(list(runs.values())):.1f} process-hours in {len(runs)} finished cells",
        f"- the first CPU benchmark (2026-12-18: oracle on cartpole, one delayed cell at 40k "
        f"frames): [{EARLIER}]({EARLIER})",
    ]
    if skipped:
        unfinished = ", ".join(str(p.relative_to(root)) for p in skipped)
        lines.append(f"- unfinished (not shown): {unfinished}")
    lines.append("")
    if pilot_runs:
        lines += pilot_section(pilot_runs, root, figdir, link)
    table_runs = {name: run for name, run in runs.items() if name.startswith("table/")}
    if table_runs:
        lines += table_section(table_runs, figdir, link, machine_name)
    if oracle:
        lines += oracle_section(oracle, figdir, link)
    if len(delayed) > 1:
        lines += delayed_section(delayed, figdir, link)
    text = "\n".join(lines)
    written = out.read_text() if out.exists() else ""
    if NOTES in written:  # kept as written
        text = text.rstrip("\n") + "\n\n" + written[written.index(NOTES) :]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return text
