"""The fidelity benchmark's markdown report and figures, from the result files of a root.

Every number is a mean over seeds with its 95% interval (Student's t, ``n - 1`` degrees of
freedom). An entry is bold when its interval lies entirely below the intervals of both
``dreamer`` and ``latent``: better than both baselines beyond the seed spread. Seed ``s`` of
every variant starts from the same key on the same windows, so differences are also given paired
by seed (the t interval of the per-seed differences), which removes what the seeds share.
"""

from __future__ import annotations

import datetime
import json
from pathlib import Path

import numpy as np

from experiments.fidelity.bounds import (
    BASELINES,
    CEILING,
    bounded,
    ceiling_lines,
    gate,
    load_ceilings,
    open_loop_answers,
    resolvable,
)
from experiments.fidelity.intervals import (
    below,
    fmt,
    interval,
    paired,
    paired_mark,
    paired_sign,
)
from experiments.plot import figure
from experiments.runtime import commit, machine

#: A hand-written section at the end of the report survives a rewrite.
NOTES = "## Reading (written by hand)"
#: Columns of the main table: (label, key of a reading, index into a list or None).
OPEN_AT = (1, 4, 8)


def load(root: Path) -> dict[str, dict[str, dict]]:
    """``{cell: {variant: result}}`` of every result file under ``root``."""
    cells: dict[str, dict[str, dict]] = {}
    for path in sorted(root.glob("*/*/*.json")):
        try:
            result = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if "error" in result or path.stem == CEILING:  # failed variants: ``failures``
            continue
        cells.setdefault(f"{path.parent.parent.name}/{path.parent.name}", {})[path.stem] = result
    from experiments.fidelity.variants import all_variants

    order = {v.name: i for i, v in enumerate(all_variants())}
    return {
        name: dict(sorted(cell.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))
        for name, cell in cells.items()
    }


def failures(root: Path) -> list[str]:
    """One line per variant that failed to run (its error)."""
    out = []
    for path in sorted(root.glob("*/*/*.failed.json")):
        try:
            err = json.loads(path.read_text())["error"]
        except (OSError, json.JSONDecodeError, KeyError):
            continue
        out.append(f"- not run: `{path.parent.parent.name}/{path.parent.name}` "
                   f"`{path.name.removesuffix('.failed.json')}`: {err}")  # fmt: skip
    return out


def missing(cell: dict[str, dict]) -> list[str]:
    """The variants of the full table (``K`` in 1, 2, 4) that this cell has no result for."""
    from experiments.fidelity.variants import all_variants

    absent = [v.name for v in all_variants() if v.name not in cell]
    return [f"- not in this table: {', '.join(f'`{n}`' for n in absent)}."] if absent else []


def rows(cell: dict[str, dict], readings=("mean", "sample")) -> list[tuple[str, dict, dict]]:
    """``(label, reading, result)`` per variant and inference reading, in the results' order."""
    out = []
    for name, result in cell.items():
        for how in readings:
            if how in result:
                label = name if how == "mean" else f"{name} (sample)"
                out.append((label, result[how], result))
    return out


def _metric(reading: dict, result: dict, key: str):
    if key.startswith("open_"):
        d = int(key.split("_")[1])
        per_seed = np.asarray(reading["open_loop"])
        return per_seed[:, d - 1] if per_seed.shape[1] >= d else None
    return reading.get(key, result.get(key))


def main_table(cell: dict[str, dict]) -> list[str]:
    keys = [("present-state error", "present"), ("reward error", "present_reward")]
    keys += [(f"open loop d={d}", f"open_{d}") for d in OPEN_AT]
    keys += [("dyn loss (free bits)", "dyn"), ("dyn loss (raw)", "dyn_raw"),
             ("grad variance", "grad_var")]  # fmt: skip
    base = {n: cell[n] for n in BASELINES if n in cell}
    dreamer_s = cell.get("dreamer", {}).get("update_s")
    head = "| variant | " + " | ".join(k for k, _ in keys) + " | update time / dreamer |"
    lines = [head, "|---" * (len(keys) + 2) + "|"]
    for label, reading, result in rows(cell, ("mean",)):
        cols = []
        for _, key in keys:
            v = _metric(reading, result, key)
            refs = [_metric(r["mean"], r, key) for r in base.values()]
            bold = (
                v is not None
                and len(refs) == len(BASELINES)
                and label not in BASELINES
                and all(r is not None and below(v, r) for r in refs)
            )
            cols.append(fmt(v, bold))
        ratio = f"{result['update_s'] / dreamer_s:.2f}" if dreamer_s else "-"
        lines.append(f"| {label} | " + " | ".join(cols) + f" | {ratio} |")
    return lines


def paired_table(cell: dict[str, dict]) -> list[str]:
    """Present-state error (``mean`` reading) of each variant minus that of ``executed``,
    ``dreamer`` and ``latent``, paired by seed."""
    refs = [n for n in ("executed", *BASELINES) if n in cell]
    if not refs:
        return []
    lines = ["| variant | " + " | ".join(f"minus `{r}`" for r in refs) + " |",
             "|---" * (len(refs) + 1) + "|"]  # fmt: skip
    for name, result in cell.items():
        cols = ["" if name == r else paired_mark(result["mean"]["present"],
                                                 cell[r]["mean"]["present"])
                for r in refs]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    return lines


def sample_table(cell: dict[str, dict]) -> list[str]:
    """Both readings side by side: present-state and 8-step open-loop error."""
    lines = ["| variant | present (mean) | present (sample) | open loop d=8 (mean) | "
             "open loop d=8 (sample) |", "|---|---|---|---|---|"]  # fmt: skip
    for name, result in cell.items():
        if "sample" not in result:
            continue
        m, smp = result["mean"], result["sample"]
        cols = [fmt(m["present"]), fmt(smp["present"]), fmt(_metric(m, result, "open_8")),
                fmt(_metric(smp, result, "open_8"))]  # fmt: skip
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    return lines


def age_table(cell: dict[str, dict], dmax_obs: int) -> list[str]:
    head = "| variant | " + " | ".join(f"ω={w}" for w in range(dmax_obs + 1)) + " |"
    lines = [head, "|---" * (dmax_obs + 2) + "|"]
    for label, reading, _ in rows(cell, ("mean",)):
        per_age = np.asarray(reading["present_by_age"], np.float64)  # [S, dmax_o + 1]
        cols = [fmt(per_age[:, w]) if np.isfinite(per_age[:, w]).all() else "-"
                for w in range(per_age.shape[1])]  # fmt: skip
        lines.append(f"| {label} | " + " | ".join(cols) + " |")
    return lines


def _best(cell: dict[str, dict], prefix: str) -> tuple[str, dict] | None:
    cands = [(label, r) for label, r, _ in rows(cell, ("mean",)) if label.startswith(prefix)]
    if not cands:
        return None
    return min(cands, key=lambda c: np.mean(c[1]["present"]))


def _gap(present: dict, mean: dict[str, float], label: str) -> str:
    """The share of the gap from ``dreamer`` to ``executed`` that ``label`` closes, given only
    where ``executed`` is below ``dreamer`` paired by seed (a share of an unresolved gap is noise:
    a gap of 0.004 once read as 577%)."""
    e, d = mean["executed"], mean["dreamer"]
    if paired_sign(present["executed"], present["dreamer"]) < 0:
        share = (d - mean[label]) / (d - e)
        return (f"Gap from `dreamer` ({d:.3g}) to `executed` ({e:.3g}) closed by `{label}`: "
                f"{100 * share:.0f}%.")  # fmt: skip
    diff = paired_mark(present["executed"], present["dreamer"])
    return (f"`executed` ({e:.3g}) is **not measurably better** than `dreamer` ({d:.3g}) "
            f"(paired by seed {diff}): knowing the true execution path does not help this world "
            "model, so there is no gap for the beliefs to close.")  # fmt: skip


def answers(cell: dict[str, dict], ceiling: dict | None = None) -> list[str]:
    """The issue's questions, answered from the present-state error; a comparison whose
    physics ceiling is below its paired resolution is reported as unresolvable."""
    present = {label: r["present"] for label, r, _ in rows(cell, ("mean",))}
    mean = {k: float(np.mean(v)) for k, v in present.items()}
    out = [g] if (g := gate(present)) else []
    best = _best(cell, "expected")
    if best and all(b in present for b in BASELINES):
        label, r = best
        verdict = []
        for b in BASELINES:
            if (why := resolvable(ceiling, b, r["present"], present[b])) is not None:
                verdict.append(f"`{b}`: {why}")
            elif below(r["present"], present[b]):
                verdict.append(f"better than `{b}` (intervals apart)")
            elif below(present[b], r["present"]):
                verdict.append(f"**worse** than `{b}` (intervals apart)")
            else:
                verdict.append(f"not distinguishable from `{b}` (intervals overlap)")
        out.append(f"- Best expected variant `{label}`: {mean[label]:.3g}; "
                   + "; ".join(verdict) + ".")  # fmt: skip
        out.append("- " + _paired_verdicts(present, label))
        if "executed" in mean:
            out.append("- " + _gap(present, mean, label))
    for model in ("paper", "exact", "collapsed"):
        by_k = [(k, mean.get(f"expected-{model}-K{k}")) for k in (1, 2, 4)]
        by_k = [(k, v) for k, v in by_k if v is not None]
        if len(by_k) > 1:
            out.append(f"- `{model}`, closed-loop prior, by K: "
                       + ", ".join(f"K={k}: {v:.3g}" for k, v in by_k) + ".")  # fmt: skip
            base = f"expected-{model}-K{by_k[0][0]}"
            deltas = []
            for k, _ in by_k[1:]:
                a = present[f"expected-{model}-K{k}"]
                deltas.append(f"K={k} " + bounded(ceiling, "K", a, present[base]))
            out.append(f"  Paired by seed, minus K={by_k[0][0]}: " + ", ".join(deltas) + ".")
    pairs = [(n, f"{n}-open") for n in mean if n.startswith("expected") and f"{n}-open" in mean]
    if pairs:
        wins = sum(below(present[o], present[c]) for c, o in pairs)
        losses = sum(below(present[c], present[o]) for c, o in pairs)
        out.append(f"- Open-loop against closed-loop prior, {len(pairs)} pairs: open-loop "
                   f"better in {wins}, worse in {losses}, indistinguishable in "
                   f"{len(pairs) - wins - losses}.")  # fmt: skip
        signs = [paired_sign(present[o], present[c]) for c, o in pairs]
        out.append(f"  Paired by seed (open minus closed): lower in {signs.count(-1)}, higher "
                   f"in {signs.count(1)} of {len(pairs)}.")  # fmt: skip
    for label in mean:
        if label.startswith("adaptive") and "(sample)" not in label:
            fixed = label.replace("adaptive", "expected")
            ratio = None
            if "dreamer" in cell:
                ratio = cell[label]["update_s"] / cell["dreamer"]["update_s"]
            out.append(f"- `{label}`: {mean[label]:.3g} against `{fixed}` "
                       f"{mean.get(fixed, float('nan')):.3g} and `expected-exact-K1` "
                       f"{mean.get('expected-exact-K1', float('nan')):.3g}; update time "
                       f"{ratio:.2f}x `dreamer`." if ratio else "")  # fmt: skip
    return out


def _paired_verdicts(present: dict, label: str) -> str:
    parts = []
    for b in ("executed", *BASELINES):
        if b in present:
            m, h = paired(present[label], present[b])
            word = {-1: "lower", 0: "not distinguishable", 1: "higher"}[
                paired_sign(present[label], present[b])
            ]
            parts.append(f"`{b}` {m:+.3g} ± {h:.2g} ({word})")
    return f"Paired by seed, `{label}` minus " + ", ".join(parts) + "."


def plot_cell(cell: dict[str, dict], title: str, path: Path) -> Path:
    """Present-state error by observation age and open-loop error by horizon."""
    fig = figure((10, 3.8))
    by_age, by_d = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    show = [n for n in ("executed", "dreamer", "latent") if n in cell]
    show += [n for n in ("expected-exact-K1", "expected-exact-K2", "expected-exact-K4",
                         "expected-collapsed-K4", "expected-paper-K4") if n in cell]  # fmt: skip
    show += [n for n in cell if n.startswith("adaptive")]
    for name in show:
        r = cell[name]["mean"]
        age = np.nanmean(np.asarray(r["present_by_age"], np.float64), 0)
        by_age.plot(np.arange(age.size), age, marker="o", ms=3, label=name)
        ol = np.asarray(r["open_loop"]).mean(0)
        by_d.plot(np.arange(1, ol.size + 1), ol, marker="o", ms=3, label=name)
    by_age.set(xlabel="observation age ω (steps)", ylabel="present-state error",
               title=f"{title}: belief about now")  # fmt: skip
    by_d.set(xlabel="steps d after the held observation", ylabel="open-loop error",
             title="open-loop prediction")  # fmt: skip
    by_d.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    return path


def cell_title(s: dict) -> str:
    """A cell's heading from its settings."""
    law = s.get("obs_delay_law", "uniform")
    obs = f"{s['obs_delay']} (constant)" if law == "constant" else f"U[0, {s['obs_delay']}]"
    b = s.get("behaviour")
    behaviour = f", behaviour rho {b['rho']:g}, sigma {b['sigma']:g}" if b else ""
    return (f"{s['task']} ({s['obs']}), observation delay {obs}, action delay "
            f"U[0, {s['action_delay']}]{behaviour}")  # fmt: skip


def write(root: Path, out: Path, command: str = "python -m experiments.fidelity") -> str:
    """Writes ``out`` and its figures (folder ``out`` without suffix); returns the markdown."""
    cells, ceilings = load(root), load_ceilings(root)
    for name in ceilings:
        cells.setdefault(name, {})
    figdir = out.with_suffix("")
    lines = [
        "# World-model fidelity under random delays",
        "",
        f"- command: `{command}`; commit `{commit()}`; date {datetime.date.today().isoformat()}",
        f"- report written on: {machine()} (each result names its own device)",
        "- metrics (held-out split, mean ± 95% interval over seeds): present-state error = "
        "normalised squared error of the decoded belief about the current step against the "
        "true observation; reward error = |predicted - true| of the reward that came with it; "
        "open loop d = the same error d steps after a held observation; dynamics loss "
        "KL(sg(post) || prior) in nats with and without free bits; gradient variance of the "
        "world-model loss across 4 micro-batches (Fig. 6's statistic); update time relative to "
        "`dreamer` in the same run.",
        "- **bold**: the interval lies entirely below those of both `dreamer` and `latent`. "
        "Seed `s` of every variant starts from the same initial key on the same windows, so "
        "differences paired by seed are also given: they remove what the seeds share.",
        "",
    ]
    if not cells:
        lines.append("No results yet.")
    for name, cell in sorted(cells.items()):
        ceiling = ceilings.get(name)
        first = next(iter(cell.values()), ceiling)
        s = first["settings"]
        lines += [f"## {cell_title(s)}", ""]
        if ceiling is not None:
            lines += [*ceiling_lines(ceiling), ""]
        else:
            lines += ["No physics ceiling for this cell yet (`--ceiling`): its comparisons "
                      "cannot be told from noise.", ""]  # fmt: skip
        if not cell:
            lines += ["No variant results yet.", ""]
            continue
        lines += [
            f"{len(cell)} variants; {s['budget']['seeds']} seeds; {s['budget']['updates']} "
            f"updates of {s['budget']['batch']} x {s['budget']['length']} windows; preset "
            f"`{s['preset']}`; data {s['train_envs']} (train) + {s['test_envs']} (held-out) "
            f"episodes x {s['steps']} steps; device {first.get('device', '?')}.",
            "",
            *main_table(cell),
            "",
            *open_loop_answers(cell, ceiling),
            "- Present-state error (beside it):",
            *answers(cell, ceiling),
            *missing(cell),
            "",
            "Present-state error minus that of a reference, paired by seed (mean ± 95% "
            "interval of the per-seed differences; ▼ the whole interval below zero, ▲ above):",
            "",
            *paired_table(cell),
            "",
            "Both inference readings (`mean`: z carried as its law along imagined steps; "
            "`sample`: one-hot samples, as the actor sees them):",
            "",
            *sample_table(cell),
            "",
            "Present-state error by observation age ω (`mean` reading):",
            "",
            *age_table(cell, s["obs_delay"]),
            "",
        ]
        title = f"{s['task']} d={s['action_delay']}"
        try:
            png = plot_cell(cell, title, figdir / f"{name.replace('/', '-')}.png")
            lines += [f"![{name}]({figdir.name}/{png.name})", ""]
        except ImportError as err:  # matplotlib missing: the tables still stand
            lines += [f"(no figure: {err})", ""]
    lines += failures(root)
    text = "\n".join(lines)
    written = out.read_text() if out.exists() else ""
    if NOTES in written:
        text = text.rstrip("\n") + "\n\n" + written[written.index(NOTES) :]
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    return text


__all__ = [
    "NOTES",
    "answers",
    "below",
    "interval",
    "load",
    "load_ceilings",
    "main_table",
    "open_loop_answers",
    "paired",
    "paired_mark",
    "paired_sign",
    "paired_table",
    "write",
]
