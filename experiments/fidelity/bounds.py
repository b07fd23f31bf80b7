"""The physics ceiling in the fidelity report: the block that heads a cell, the gate, the
resolution rule ("cannot resolve here") and the primary open-loop reading (issue 39)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from experiments.fidelity.intervals import fmt, paired, paired_mark, paired_sign

BASELINES = ("dreamer", "latent")
CEILING = "ceiling"  # the cell's physics ceiling file (experiments.fidelity.ceiling)
#: Belief comparisons of a cell and the physics gain that bounds each: ``(variant, reference,
#: ceiling gain key)``; ``dreamer``'s belief about the present is the held state (``still``).
BOUNDED_BY = {
    "dreamer": "all_paths-vs-still",
    "latent": "all_paths-vs-latent",
    "K": "all_paths-vs-mean_step",
    "gate": "executed-vs-still",
}


def cell_dir(root: Path, task: str, obs: str, dmax_obs: int, d: int, tag: str = "") -> Path:
    """``root/<task>-<obs>/obs<N>[c]-act<d>[-rho<r>-s<s>]``: the folder of a fidelity cell and
    of its ceiling file (``experiments.fidelity.run.cell_tag`` makes ``tag``)."""
    law, rest = (tag[:1], tag[1:]) if tag.startswith("c") else ("", tag)
    return root / f"{task}-{obs}" / f"obs{dmax_obs}{law}-act{d}{rest}"


def load_ceilings(root: Path) -> dict[str, dict]:
    """``{cell: ceiling result}`` of every ``ceiling.json`` under ``root``."""
    out = {}
    for path in sorted(root.glob(f"*/*/{CEILING}.json")):
        try:
            out[f"{path.parent.parent.name}/{path.parent.name}"] = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
    return out


def resolvable(ceiling: dict | None, key: str, a, b, metric: str = "present") -> str | None:
    """The sentence that replaces the finding of ``a - b`` (per-seed values) where it is not
    resolved paired by seed and the physics gain ``key`` of the ceiling (``metric``:
    ``present``, or ``d_step_H`` for the open loop) is below its resolution (the paired
    half-width); else ``None``."""
    if ceiling is None or paired_sign(a, b) != 0:
        return None
    gain = ceiling["gains"][BOUNDED_BY.get(key, key)][metric][0]
    half = paired(a, b)[1]
    if gain >= half:
        return None
    return f"cannot resolve here (ceiling {gain:.3g}, resolution {half:.2g})"


def bounded(ceiling: dict | None, key: str, a, b, metric: str = "present") -> str:
    """``a - b`` paired by seed, or :func:`resolvable`'s sentence; a difference resolved beyond
    what the ceiling allows the belief about the present is marked as such (it comes from what
    else differs: the training filter)."""
    if (why := resolvable(ceiling, key, a, b, metric)) is not None:
        return why
    text = paired_mark(a, b)
    if ceiling is not None and paired_sign(a, b) != 0:
        gain = ceiling["gains"][BOUNDED_BY.get(key, key)][metric][0]
        if abs(paired(a, b)[0]) - paired(a, b)[1] > max(gain, 0.0):
            text += f" (beyond its physics ceiling {gain:.2g}: not the belief about the present)"
    return text


def ceiling_command(s: dict) -> str:
    """The command that measures a ceiling with these settings."""
    cmd = (f"python -m experiments.fidelity --ceiling --tasks {s['task']} --action-delays "
           f"{s['action_delay']} --obs-delay {s['obs_delay']}")  # fmt: skip
    if s.get("obs_delay_law", "uniform") != "uniform":
        cmd += f" --obs-delay-law {s['obs_delay_law']}"
    if b := s.get("behaviour"):
        cmd += f" --behaviour-rho {b['rho']:g} --behaviour-sigma {b['sigma']:g}"
    for key, flag in (("test_envs", "--test-envs"), ("steps", "--steps"), ("obs", "--obs")):
        if key in s:
            cmd += f" {flag} {s[key]}"
    if samples := s.get("ceiling", {}).get("samples"):
        cmd += f" --ceiling-samples {samples}"
    return cmd


def ceiling_lines(ceiling: dict) -> list[str]:
    """The physics ceiling block at the top of a cell."""
    from experiments.fidelity.ceiling import GAINS, HYPOTHESES

    h = ceiling["hypotheses"]
    H = len(h["executed"]["d_step"])
    at = sorted({1, max(1, H // 2), H})
    pm = lambda v: f"{v[0]:.4f} ± {v[1]:.2g}"  # noqa: E731
    lines = [
        f"**Physics ceiling** (true dynamics restored at each held observation; proprioceptive "
        f"error in the units below; {ceiling['decisions']} decisions over {ceiling['envs']} "
        f"held-out environments, 95% intervals over environments; Monte Carlo standard error "
        f"of `all_paths` {ceiling['all_paths_mc_se']:.2g}; {ceiling.get('device', '?')}, "
        f"{ceiling.get('wall_s', float('nan')):.0f} s): `{ceiling_command(ceiling['settings'])}`",
        "",
        "| hypothesis | present-state error | " + " | ".join(f"d={d}" for d in at) + " |",
        "|---" * (len(at) + 2) + "|",
    ]
    for name in HYPOTHESES:
        cols = [pm(h[name]["present"])] + [pm(h[name]["d_step"][d - 1]) for d in at]
        lines.append(f"| {name} | " + " | ".join(cols) + " |")
    lines += ["", "| gain (paired) | present-state error | d=" + str(H) + " |", "|---|---|---|"]
    for a, b in GAINS:
        g = ceiling["gains"][f"{a}-vs-{b}"]
        lines.append(f"| `{b}` minus `{a}` | {pm(g['present'])} | {pm(g['d_step_H'])} |")
    return lines


def gate(present: dict) -> str | None:
    """The sentence that marks a cell's belief rows ungated (``executed`` not below
    ``dreamer``, paired by seed), or ``None`` where the gate passes."""
    if "executed" not in present or "dreamer" not in present:
        return None
    if paired_sign(present["executed"], present["dreamer"]) < 0:
        return None
    diff = paired_mark(present["executed"], present["dreamer"])
    return (f"**Ungated**: `executed` is not below `dreamer` paired by seed ({diff}); this "
            "world model cannot use the true execution path, so the belief rows below are not "
            "read as findings.")  # fmt: skip


def open_loop_answers(cell: dict[str, dict], ceiling: dict | None = None) -> list[str]:
    """The primary metric (issue 39): the open-loop error ``d = H`` steps after the held
    observation (aligned, no acting filter in it), paired by seed: the gate, the best expected
    variant against each baseline and ``K > 1`` against ``K = 1``, each checked against the
    ceiling's ``d = H`` gain."""
    per = {n: np.asarray(r["mean"]["open_loop"], np.float64) for n, r in cell.items()
           if "mean" in r and "open_loop" in r["mean"]}  # fmt: skip
    if not per:
        return []
    H = min(v.shape[1] for v in per.values())
    last = {n: v[:, H - 1] for n, v in per.items()}
    shown = ", ".join(f"`{n}` {fmt(v)}" for n, v in last.items() if "-open" not in n)
    out = [f"- **Open loop d={H}** (primary): {shown}."]
    if "executed" in last and "dreamer" in last:
        ok = paired_sign(last["executed"], last["dreamer"]) < 0
        out.append(f"  Gate (`executed` minus `dreamer`): "
                   f"{paired_mark(last['executed'], last['dreamer'])}"
                   + ("" if ok else " (**ungated** at this metric)") + ".")  # fmt: skip
    expected = [n for n in last if n.startswith("expected")]
    if expected and all(b in last for b in BASELINES):
        best = min(expected, key=lambda n: float(np.mean(last[n])))
        parts = []
        for b in BASELINES:
            parts.append(f"`{b}` " + bounded(ceiling, b, last[best], last[b], "d_step_H"))
        out.append(f"  Best expected `{best}` minus: " + ", ".join(parts) + ".")
    for model in ("paper", "exact", "collapsed"):
        base = f"expected-{model}-K1"
        ks = [k for k in (2, 4) if f"expected-{model}-K{k}" in last]
        if base in last and ks:
            parts = []
            for k in ks:
                a = last[f"expected-{model}-K{k}"]
                parts.append(f"K={k} " + bounded(ceiling, "K", a, last[base], "d_step_H"))
            out.append(f"  `{model}` minus K=1: " + ", ".join(parts) + ".")
    return out


__all__ = [
    "BOUNDED_BY",
    "CEILING",
    "bounded",
    "ceiling_command",
    "ceiling_lines",
    "gate",
    "load_ceilings",
    "open_loop_answers",
    "resolvable",
]
