"""The note that a GPU-sized run prints on a CPU before anything is allocated: its measured
update cost (one table, read from one mapping), the estimate from the plan, the quick start."""

from __future__ import annotations

import pathlib
import re
import shlex

import jax
import numpy as np
import pytest

from experiments import cpu_cost, quickstart, train

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _table(path: pathlib.Path) -> dict[tuple[str, str], float]:
    """(preset, obs) -> the median column of the results file's table."""
    lines = [x for x in path.read_text().splitlines() if x.startswith("|")]
    cells = [[c.strip() for c in x.strip("|").split("|")] for x in lines]
    head = cells[0]
    p, o, s = (head.index(k) for k in ("preset", "obs", "s per update (median)"))
    return {(r[p], r[o]): float(r[s]) for r in cells[2:]}


def test_the_cost_mapping_is_the_results_table():
    table = _table(ROOT / cpu_cost.RESULTS)
    assert dict(cpu_cost.UPDATE_SECONDS) == table
    presets = {"debug", "size1m", "size12m"}
    assert set(table) == {(p, o) for p in presets for o in ("proprio", "pixels")}
    assert all(v > 0 for v in table.values())
    with pytest.raises(TypeError):
        cpu_cost.UPDATE_SECONDS["debug", "proprio"] = 1.0  # frozen


def test_the_headline_command_on_a_cpu_says_what_it_would_cost(capsys):
    assert jax.default_backend() == "cpu"  # the suite runs on the CPU
    assert train.main(["--task", "finger_spin", "--dry-run"]) == 0  # --dry-run allocates nothing
    out = capsys.readouterr().out
    plan = re.search(
        r"plan: ([\d,]+) frames in (\d+) reports of ([\d,]+) frames and (\d+) updates "
        r"\((\d+) chunks of ([\d,]+) frames\)",
        out,
    )
    frames, _, per_report, updates_per_report, chunks, per_chunk = (
        int(x.replace(",", "")) for x in plan.groups()
    )
    updates = chunks * updates_per_report * per_chunk // per_report  # 977 x 256
    assert updates == 250_112
    seconds = cpu_cost.UPDATE_SECONDS["size12m", "pixels"]
    days = updates * seconds / 86400
    note = out[out.index("note (CPU): ") :]
    assert out.index("plan: ") < out.index("note (CPU): ")
    assert "preset size12m is sized for an accelerator" in note
    assert "the paper's protocol, meant for a GPU" in note
    assert f"takes {seconds:.3g} s on a 2-core CPU" in note
    assert f"{updates:,} planned updates x {seconds:.3g} s = about {days:,.0f} days." in note
    assert f"leaves out the environment steps ({frames:,} frames from pixels)" in note
    assert "method expected does more per update than DreamerV3, so it is a lower bound" in note
    assert "this run computes in bfloat16" in note
    assert f"run the quick start instead: {quickstart.command()}" in note
    assert "goes ahead as asked" not in note  # a dry run does not go ahead
    # the whole measured table, so that a user can pick a preset this CPU affords
    for (preset, obs), cost in cpu_cost.UPDATE_SECONDS.items():
        other = "pixels" if obs == "proprio" else "proprio"
        pair = (cost, cpu_cost.UPDATE_SECONDS[preset, other])[:: 1 if obs == "proprio" else -1]
        assert f"{preset} {pair[0]:.3g} / {pair[1]:.3g} s" in note, (preset, note)


def test_no_note_for_the_debug_preset_or_an_accelerator(capsys):
    assert train.main([*quickstart.FLAGS, "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "preset debug" in out and "note (CPU)" not in out
    args = ("size12m", "pixels", "oracle", "float32", "16x64", 1000, 1, 2000)
    assert cpu_cost.note("gpu", *args, False) == []
    assert cpu_cost.note("cpu", "debug", *args[1:], False) == []
    lines = cpu_cost.note("cpu", *args, False)
    assert lines[-1].startswith("  this run goes ahead as asked")  # informs, never refuses
    assert not any("lower bound" in x or "computes in" in x for x in lines)  # oracle, float32


def test_the_estimate_is_planned_updates_times_seeds_times_the_update():
    rng = np.random.default_rng(17)
    for _ in range(10):
        updates, seeds = int(rng.integers(1, 10**6)), int(rng.integers(1, 9))
        preset, obs = ("size1m", "size12m")[rng.integers(2)], ("proprio", "pixels")[rng.integers(2)]
        lines = cpu_cost.note("cpu", preset, obs, "dreamer", "float32", "16x64", updates, seeds,
                              10 * updates, True)  # fmt: skip
        seconds = cpu_cost.UPDATE_SECONDS[preset, obs]
        times = f" x {seeds} seeds" if seeds > 1 else ""
        total = cpu_cost.describe_duration(updates * seeds * seconds)
        assert f"{updates:,} planned updates{times} x {seconds:.3g} s = about {total}." in lines[1]
    assert [cpu_cost.describe_duration(s) for s in (44.6, 600, 3 * 3600, 200 * 86400)] == [
        "45 seconds",
        "10 minutes",
        "3.0 hours",
        "200 days",
    ]
    lines = cpu_cost.note("cpu", "default", "pixels", "dcac", "float32", "x", 10, 1, 10, True)
    assert "cost: not measured for preset default of method dcac" in lines[1]


def test_the_quick_start_command_is_its_flags():
    assert shlex.split(quickstart.command()) == ["python", "-m", "experiments.train",
                                                 *quickstart.FLAGS]  # fmt: skip
    assert quickstart.command(("--task", "a b")) == "python -m experiments.train --task 'a b'"
