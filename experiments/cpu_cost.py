"""What a run of ``experiments.train`` would cost on a CPU, said before anything is allocated.

On the CPU backend, a run of any preset but ``debug`` (the accelerator's defaults, the paper's
protocol, are ``size12m`` from pixels) gets a note under its plan: the measured seconds of one
update of its preset and observation, the planned updates times that, what the estimate leaves
out, and the quick start to run instead. The run still goes ahead: the note informs, it does not
refuse (docs/decisions/training-and-cli.md).
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType

from experiments import quickstart

#: Where :data:`UPDATE_SECONDS` come from (``python benchmarks/cpu_update_cost.py --out``);
#: tests/test_cpu_cost.py keeps the two equal.
RESULTS = "benchmarks/results/cpu-update-cost.md"

#: (DreamerV3 preset, obs) -> seconds of one jitted update (median), float32, at the preset's
#: own batch, on a 2-core CPU: the table of :data:`RESULTS`.
UPDATE_SECONDS: Mapping[tuple[str, str], float] = MappingProxyType(
    {
        ("debug", "proprio"): 0.009051,
        ("debug", "pixels"): 0.2992,
        ("size1m", "proprio"): 0.8782,
        ("size1m", "pixels"): 8.504,
        ("size12m", "proprio"): 6.196,
        ("size12m", "pixels"): 36.49,
    }
)

#: Methods whose update is DreamerV3's (the table's); the others' do more per update.
DREAMER_UPDATE = ("oracle", "dreamer")


def table_text() -> str:
    """:data:`UPDATE_SECONDS` in one line: ``"debug 0.0134 / 0.367 s, size1m ..."``."""
    presets = dict.fromkeys(preset for preset, _ in UPDATE_SECONDS)
    cells = [
        f"{p} {UPDATE_SECONDS[(p, 'proprio')]:.3g} / {UPDATE_SECONDS[(p, 'pixels')]:.3g} s"
        for p in presets
    ]
    return ", ".join(cells)


def describe_duration(seconds: float) -> str:
    """``"45 seconds"``, ``"12 minutes"``, ``"5.3 hours"`` or ``"1,234 days"``."""
    if seconds < 90:
        return f"{seconds:.0f} seconds"
    if seconds < 90 * 60:
        return f"{seconds / 60:.0f} minutes"
    if seconds < 48 * 3600:
        return f"{seconds / 3600:.1f} hours"
    return f"{seconds / 86400:,.0f} days"


def note(
    backend: str,
    preset: str,
    obs: str,
    method: str,
    compute_dtype: str,
    batch: str,
    updates: int,
    seeds: int,
    frames: int,
    dry_run: bool,
) -> list[str]:
    """The CPU note's lines for a run of ``updates`` planned updates per seed (none on an
    accelerator or for the ``debug`` preset)."""
    if backend != "cpu" or preset == "debug":
        return []
    lines = [
        f"note (CPU): preset {preset} is sized for an accelerator (the defaults outside --preset "
        "debug are the paper's protocol, meant for a GPU), not for this CPU."
    ]
    seconds = UPDATE_SECONDS.get((preset, obs))
    source = {"proprio": "proprioception"}.get(obs, obs)
    if seconds is None:
        lines.append(
            f"  cost: not measured for preset {preset} of method {method} ({RESULTS} holds "
            "DreamerV3's presets)."
        )
    else:
        per_seed = f" x {seeds} seeds" if seeds > 1 else ""
        dtype = "" if compute_dtype == "float32" else f"; this run computes in {compute_dtype}"
        total = updates * seeds * seconds
        lines.append(
            f"  cost: one DreamerV3 update of {preset} from {source} (batch {batch}, float32"
            f"{dtype}) takes {seconds:.3g} s on a 2-core CPU ({RESULTS}); {updates:,} planned "
            f"updates{per_seed} x {seconds:.3g} s = about {describe_duration(total)}."
        )
        lower = ""
        if method not in DREAMER_UPDATE:
            lower = f"; method {method} does more per update than DreamerV3, so it is a lower bound"
        lines.append(
            f"  the estimate leaves out the environment steps ({frames:,} frames from {source}) "
            f"and compilation{lower}."
        )
    lines.append("  one update on a 2-core CPU by preset (proprio / pixels): " + table_text() + ".")
    lines.append(f"  to train on this CPU, run the quick start instead: {quickstart.command()}")
    if not dry_run:
        lines.append("  this run goes ahead as asked (Ctrl-C stops it after the current chunk).")
    return lines
