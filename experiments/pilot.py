"""The pilot of ``python -m experiments.learn_cpu --parts pilot``: which delayed cells can show
the paper's ordering within the budget (issue 40, part 1).

A candidate cell is a task with observation delays U[0, o] and action delays U[0, a] per
message. Its pilot runs are the undelayed ``oracle`` (one per task), ``dreamer`` and
``expected`` K = 1 on the delayed task, a few vmapped seeds each. A cell is **chosen** when both
hold at the pilot's frames:

* *learns*: the oracle's mean return is at least :data:`LEARN_MARGIN` above the random
  policy's on the delayed task (the agent has learned something the delays can take away);
* *hurts*: ``oracle`` above ``dreamer`` by Welch's test over seeds at p < 0.05 (there is a loss
  for the delay-aware methods to recover).

A seed's return is the mean of its evaluations over the last fifth of the frames all runs of
the cell reached (:func:`tail_returns`).

Run directories are named ``pilot/oracle/TASK-oracle`` and ``pilot/oO/TASK-aA-METHOD[-K1]``
(``experiments.learn_cells.grids``); runs of more seeds of the same cell, under ``pilot/x/``
(and ``pilot/x2/`` for the oracle), are pooled with them.
"""

from __future__ import annotations

import json
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from experiments import plot, report
from experiments.layout import RANDOM_FILE
from experiments.runs import Run, series

#: Return points the oracle must be above the random policy for a cell to count as learned.
LEARN_MARGIN = 200.0
#: The pilot's return of a seed is the mean of its evaluations after this share of the frames
#: (5 evaluations of 8 episodes at the CPU's sizes, against 8 episodes for the last one alone).
TAIL = 0.8
#: The pilot's methods on the delayed task, by the name their run directory ends with.
DELAYED = {"dreamer": "dreamer", "expected-K1": "expected K=1"}
_NAME = re.compile(r"pilot/(x\d*/)?o(\d+)/(\w+)-a(\d+)-(dreamer|expected-K1)")
_EXTRA = ("", "x/", "x2/")


class Candidate(NamedTuple):
    """A delayed cell: task, observation and action delay maxima (agent steps)."""

    task: str
    obs: int
    act: int

    def title(self) -> str:
        return f"{self.task}, obs U[0, {self.obs}], act U[0, {self.act}]"


class Verdict(NamedTuple):
    """What the pilot says of one candidate; returns are ``[S]`` per seed
    (:func:`tail_returns`; empty if none)."""

    cell: Candidate
    frames: int
    oracle: np.ndarray
    methods: dict[str, np.ndarray]
    random: np.ndarray
    gap: tuple[float, float, float, str] | None  # oracle - dreamer: diff, s.e., p, verdict
    learns: bool
    hurts: bool

    @property
    def chosen(self) -> bool:
        return self.learns and self.hurts


def welch(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float, str]:
    """``(mean(a) - mean(b), its standard error, p, verdict)`` by Welch's t-test (two-sided);
    ``holds`` if p < 0.05 and ``a`` is higher, ``reversed`` if p < 0.05 and ``b`` is, else
    ``unresolved``."""
    from scipy.stats import t as student

    va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
    diff, se = float(a.mean() - b.mean()), float(np.sqrt(va + vb))
    if se == 0.0:  # identical seeds: no test
        return diff, se, float("nan"), "unresolved"
    df = (va + vb) ** 2 / (va**2 / (a.size - 1) + vb**2 / (b.size - 1))
    p = float(2 * student.sf(abs(diff) / se, df))
    verdict = "unresolved" if p >= 0.05 else "holds" if diff > 0 else "reversed"
    return diff, se, p, verdict


def random_returns(run: Run) -> np.ndarray:
    """The random policy's returns that ``run`` measured (``[episodes]``; empty if none)."""
    path = run.path / RANDOM_FILE
    if not path.exists():
        return np.zeros(0)
    return np.asarray(json.loads(path.read_text())["returns"], np.float64)


def tail_returns(run: Run, frames: int) -> np.ndarray:
    """``[S]`` per-seed means of ``run``'s evaluation returns over the last fifth of ``frames``
    (the evaluations at frames in ``(0.8 frames, frames]``; empty if none)."""
    x, values = series(run, "eval_return")
    keep = (x <= frames) & (x > TAIL * frames)
    return values[keep].mean(0) if keep.any() else np.zeros(0)


def candidates(runs: Mapping[str, Run]) -> dict[Candidate, dict[str, list[Run]]]:
    """The pilot's runs by candidate cell: ``{cell: {"oracle": [runs], "dreamer": [runs],
    ...}}`` (a method missing where it has not run; several runs where ``pilot/x/`` adds
    seeds), in the order the names first appear."""
    out: dict[Candidate, dict[str, list[Run]]] = {}
    for name, run in runs.items():
        match = _NAME.fullmatch(name)
        if match is None:
            continue
        _, obs, task, act, method = match.groups()
        cell = out.setdefault(Candidate(task, int(obs), int(act)), {})
        cell.setdefault(method, []).append(run)
        oracle = [runs[f"pilot/{x}oracle/{task}-oracle"] for x in _EXTRA
                  if f"pilot/{x}oracle/{task}-oracle" in runs]  # fmt: skip
        if oracle:
            cell["oracle"] = oracle
    return out


def judge(cell: Candidate, runs: Mapping[str, Sequence[Run]]) -> Verdict:
    """The verdict on ``cell`` from its runs per method, every run read at the last evaluation
    they all reached and the seeds of a method's runs pooled."""
    every = [r for group in runs.values() for r in group]
    evaluated = [r for r in every if len(series(r, "eval_return")[0])]
    frames = min((int(series(r, "eval_return")[0][-1]) for r in evaluated), default=0)
    empty = np.zeros(0)

    def returns(method: str) -> np.ndarray:
        parts = [tail_returns(r, frames) for r in runs.get(method, ())]
        return np.concatenate(parts) if parts else empty

    oracle = returns("oracle")
    methods = {m: returns(m) for m in DELAYED if m in runs}
    delayed = [r for m in DELAYED for r in runs.get(m, ())]
    rand = np.concatenate([random_returns(r) for r in delayed]) if delayed else empty
    dreamer = methods.get("dreamer", empty)
    gap = welch(oracle, dreamer) if oracle.size > 1 and dreamer.size > 1 else None
    learns = bool(oracle.size and rand.size and oracle.mean() - rand.mean() >= LEARN_MARGIN)
    return Verdict(cell, frames, oracle, methods, rand, gap, learns,
                   gap is not None and gap[3] == "holds")  # fmt: skip


def _returns(values: np.ndarray) -> str:
    if values.size == 0:
        return "-"
    seeds = ", ".join(f"{v:.0f}" for v in values)
    return f"{report.format_cell(values, 'return')} ({seeds})"


def ceiling_text(ceiling: dict | None) -> str:
    """Two physics gains of the cell's ceiling (``experiments.fidelity --ceiling``) in
    present-state error: knowing the executed action over the issued one, and all execution
    paths over the most likely one (what expected can gain over latent); ``-`` without one."""
    if ceiling is None:
        return "-"
    gains = ceiling["gains"]
    executed = gains["executed-vs-issued"]["present"]
    paths = gains["all_paths-vs-latent"]["present"]
    return f"{executed[0]:.3g} ± {executed[1]:.2g}; {paths[0]:.3g} ± {paths[1]:.2g}"


def section(
    verdicts: Sequence[Verdict],
    ceilings: Mapping[Candidate, dict],
    figures: Sequence[pathlib.Path],
    link: str,
    intro: Sequence[str] = (),
) -> list[str]:
    """The pilot's markdown: one row per candidate, the rule, the chosen cells, the figures."""
    lines = [
        "## Pilot: the cells that can show the ordering (issue 40, part 1)",
        "",
        *intro,
        "Evaluation return (mean action) of each seed averaged over its evaluations in the last "
        "fifth of the frames every run of the cell reached (5 evaluations of 8 episodes), mean "
        "± std over seeds (ddof=1), per-seed values in brackets; the random policy on the "
        "delayed task (its episodes pooled); oracle minus dreamer ± its standard error and "
        "Welch's two-sided p. *Learns*: the oracle is at least "
        f"{LEARN_MARGIN:.0f} above the random policy. *Hurts*: oracle above dreamer at p < 0.05. "
        "A cell is chosen where both hold. Ceiling (`python -m experiments.fidelity --ceiling`, "
        "true physics, present-state error): what knowing the executed action gains over the "
        "issued one; what all execution paths gain over the most likely one.",
        "",
        "| cell | frames | oracle | dreamer | expected K=1 | random policy | oracle - dreamer "
        "| learns | hurts | ceiling | chosen |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | ---: | --- |",
    ]
    for v in verdicts:
        gap = "-" if v.gap is None else f"{v.gap[0]:+.1f} ± {v.gap[1]:.1f}, p = {v.gap[2]:.2g}"
        rand = "-" if v.random.size == 0 else report.format_cell(v.random, "return")
        yes = lambda b: "yes" if b else "no"  # noqa: E731
        lines.append(
            f"| {v.cell.title()} | {v.frames:,} | {_returns(v.oracle)} "
            f"| {_returns(v.methods.get('dreamer', np.zeros(0)))} "
            f"| {_returns(v.methods.get('expected-K1', np.zeros(0)))} | {rand} | {gap} "
            f"| {yes(v.learns)} | {yes(v.hurts)} | {ceiling_text(ceilings.get(v.cell))} "
            f"| **{yes(v.chosen)}** |"
        )
    chosen = [v.cell.title() for v in verdicts if v.chosen]
    lines += ["", f"Chosen: {'; '.join(chosen) if chosen else 'none yet'}.", ""]
    lines += [f"![{p.stem}]({link}/{p.name})" for p in figures]
    return [*lines, ""]


def plot_task(task: str, cells: Mapping[Candidate, Mapping[str, Sequence[Run]]],
              path: pathlib.Path) -> pathlib.Path:  # fmt: skip
    """Evaluation return against frames of the task's oracle and of each candidate's delayed
    runs (mean ± std over seeds, the runs of a method pooled at the frames they share), with
    each cell's random policy dotted."""
    fig = plot.figure((6.4, 3.8))
    ax = fig.add_subplot(1, 1, 1)
    drawn, color = set(), 0
    for cell, runs in cells.items():
        if cell.task != task:
            continue
        for method, group in runs.items():
            undelayed = method not in DELAYED  # the task's oracle
            key = method if undelayed else f"{DELAYED[method]}, o{cell.obs} a{cell.act}"
            curves = [series(r, "eval_return") for r in group]
            curves = [(x, v) for x, v in curves if len(x)]
            if key in drawn or not curves:
                continue
            drawn.add(key)
            n = min(len(x) for x, _ in curves)
            x, values = curves[0][0][:n], np.concatenate([v[:n] for _, v in curves], axis=1)
            mean, std = values.mean(1), values.std(1)
            c = "k" if undelayed else f"C{color % 10}"
            color += not undelayed
            ax.plot(x, mean, color=c, marker="o", markersize=3, label=key)
            ax.fill_between(x, mean - std, mean + std, color=c, alpha=0.15, lw=0)
        rand = [random_returns(r) for m, g in runs.items() if m in DELAYED for r in g]
        rand = np.concatenate(rand) if rand else np.zeros(0)
        if rand.size:
            ax.axhline(rand.mean(), color="grey", ls=":", lw=1)
    ax.set_xlabel(plot.FRAMES_LABEL)
    ax.set_ylabel(plot.AXIS_LABELS["eval_return"])
    ax.set_title(f"pilot: {task} (dotted: random policy on the delayed task)", fontsize=9)
    return plot.save(fig, ax, path)


__all__ = ["LEARN_MARGIN", "Candidate", "Verdict", "candidates", "judge", "section", "welch"]
