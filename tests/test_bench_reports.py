"""``benchmarks/report_expected.py``: the tables it prints from benchmark streams."""

from __future__ import annotations

import importlib
import json
import pathlib
import sys

import numpy as np
import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "benchmarks"


@pytest.fixture
def report(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module("report_expected")


def _stream(path, cases, rng):
    lines = []
    for model, dmax, K in cases:
        nodes = int(rng.integers(10, 500))
        info = dict(model=model, dmax=dmax, K=K, nodes=nodes, predicted=nodes * 1.1,
                    widest=int(rng.integers(2, 50)), batch=16)  # fmt: skip
        name = f"test_expected_latent_cost[{model}-{dmax}-{K}]"
        lines.append(dict(name=name, fullname=name,
                          extra_info=info, stats={"median": float(rng.uniform(1e-4, 1e-2))},
                          device="cpu", datetime="2026-12-18"))  # fmt: skip
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return str(path)


def test_the_ratio_table_appears_only_where_both_models_ran(report, tmp_path, capsys):
    rng = np.random.default_rng(8)
    report.main([_stream(tmp_path / "a.jsonl", [("exact", 4, 2), ("exact", 4, 4)], rng)])
    out = capsys.readouterr().out
    assert out.count("| exact | 4 |") == 2 and "Ratio exact / paper" not in out
    cases = [("exact", 4, 2), ("paper", 4, 2), ("exact", 2, 4), ("collapsed", 4, 4)]
    report.main([_stream(tmp_path / "b.jsonl", cases, rng)])
    out = capsys.readouterr().out
    ratio = out[out.index("Ratio exact / paper") :]
    assert ratio.count("\n| 4 | 2 |") == 1 and "\n| 2 | 4 |" not in ratio
    sys.modules.pop("report_expected", None)


def _table(report, path, entries, device):
    """``report.rows`` of a stream of ``(name, extra_info, median)`` entries written to ``path``."""
    lines = [dict(name=name, fullname=name, extra_info=info, stats={"median": t}, device=device,
                  datetime="2026-12-21") for name, info, t in entries]  # fmt: skip
    path.write_text("".join(json.dumps(x) + "\n" for x in lines))
    return report.rows(__import__("results_io").load([str(path)])[0])


def test_the_multi_device_table_scales_each_case_by_its_one_device_row(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(BENCH))
    report = importlib.import_module("report_multi")
    rng = np.random.default_rng(3)
    lines, times = [], {}
    for kind in ("seeds", "data"):
        for n in (1, 2, 4):
            t = times[(kind, n)] = float(rng.uniform(0.1, 1.0))
            batch = f"{16 * n if kind == 'data' else 16}x64"
            info = dict(kind=kind, preset="size12m", obs="pixels", devices=n, updates=8,
                        seeds=n if kind == "seeds" else 1, batch=batch)  # fmt: skip
            lines.append((f"test_{kind}[size12m-{n}]", info, t))
    table = _table(report, tmp_path / "multi.jsonl", lines, "gpu")
    assert len(table) == 2 + 6
    for kind in ("seeds", "data"):
        row = next(r for r in table if r.startswith(f"| {kind} |") and "| 4 |" in r)
        cells = [c.strip() for c in row.strip("|").split("|")]
        t = times[(kind, 4)]
        assert cells[5] == f"{t / 8 * 1e3:.1f}"
        seeds, batch = (4, 16) if kind == "seeds" else (1, 64)
        assert (
            cells[6] == f"{seeds / (t / 8):,.1f}" and cells[7] == f"{seeds / (t / 8) * batch:,.0f}"
        )
        assert cells[8] == f"{times[(kind, 1)] / t:.0%}"
    sys.modules.pop("report_multi", None)


def test_the_fidelity_cost_table_divides_by_dreamer_of_the_same_delay(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(BENCH))
    report = importlib.import_module("report_fidelity_cost")
    rng = np.random.default_rng(5)
    lines, times = [], {}
    for d, names in ((2, ("latent", "dreamer", "expected-exact-K4")), (4, ("latent",))):
        for name in names:
            t = times[(d, name)] = float(rng.uniform(0.1, 2.0))
            info = dict(variant=name, action_delay=d, updates_per_call=5,
                        transitions=float(rng.uniform(1, 50)))  # fmt: skip
            lines.append((f"test_fidelity_update[act{d}-{name}]", info, t))
    table = _table(report, tmp_path / "cost.jsonl", lines, "cpu")
    assert len(table) == 2 + 4
    cells = {tuple(c.strip() for c in r.strip("|").split("|")[:2]): r for r in table[2:]}
    row = [c.strip() for c in cells[("U[0, 2]", "expected-exact-K4")].strip("|").split("|")]
    assert row[2] == f"{times[(2, 'expected-exact-K4')] / 5:.3g}"
    assert row[3] == f"{times[(2, 'expected-exact-K4')] / times[(2, 'dreamer')]:.2f}"
    assert cells[("U[0, 4]", "latent")].split("|")[4].strip() == "-"  # no dreamer at U[0, 4]
    sys.modules.pop("report_fidelity_cost", None)


def test_the_quickstart_tables_count_plateau_seeds_and_the_learning_margin(monkeypatch, tmp_path):
    monkeypatch.syspath_prepend(str(BENCH))
    report = importlib.import_module("report_quickstart")
    rng = np.random.default_rng(38)
    runs, below, pooled = {}, {}, {}
    for i in range(3):
        seeds = int(rng.integers(1, 5))
        evals = []
        for frames in (2048, 10240, 16000):
            per_seed = rng.choice([75.0, 150.0], seeds) + rng.normal(0.0, 3.0, seeds)
            evals.append([frames, per_seed.round(1).tolist()])
            bucket = {2048: 2_000, 10240: 10_000, 16000: 16_000}[frames]
            below[bucket] = below.get(bucket, 0) + int((per_seed < 100).sum())
            pooled.setdefault(bucket, []).extend(per_seed.round(1).tolist())
        random_mean = float(rng.uniform(30, 50))
        runs[f"run{i}"] = dict(machine="m", isa_path="p", jax="0", seeds=seeds, frames=16000,
                               random_mean=random_mean, elapsed_s=1.0, compile_s=0.5,
                               eval=evals)  # fmt: skip
    final = report.final_table(runs)
    for i, line in enumerate(final[2:]):
        per_seed = runs[f"run{i}"]["eval"][-1][1]
        over = np.mean(per_seed) - runs[f"run{i}"]["random_mean"] - 50.0
        assert f"| {np.mean(per_seed):.1f} | {over:+.1f} |" in line, line
    rows = report.plateau_table(runs)[2:]
    assert len(rows) == 3
    for row, bucket in zip(rows, (2_000, 10_000, 16_000), strict=True):
        cells = [c.strip() for c in row.strip("|").split("|")]
        assert cells[:3] == [f"{bucket:,}", str(len(pooled[bucket])), str(below[bucket])], row
        assert cells[4] == f"{min(pooled[bucket]):.0f}"


@pytest.fixture
def profile(monkeypatch):
    monkeypatch.syspath_prepend(str(BENCH))
    return importlib.import_module("profile_loop")


def test_the_loop_profile_puts_each_kernel_under_its_instructions_scope(profile):
    hlo = "\n".join([
        'ENTRY %main {',
        '  %fusion.1 = f32[2] fusion(%p), kind=kLoop, metadata={op_name="jit(_chunk_one)/while/'
        'body/interact/act/dot_general" source_file="a.py"}',
        '  %fusion.2 = f32[2] fusion(%p), metadata={op_name="jit(_chunk_one)/while/body/'
        'interact/env_step/jit(step)/add"}',
        '  ROOT %fusion.3 = f32[2] fusion(%p), metadata={op_name="jit(_chunk_one)/cond/update/'
        'transpose(jvp(rssm))/mul"}',
        '  %copy.4 = f32[2] copy(%p)',
        '}',
    ])  # fmt: skip
    ops = profile.op_scopes(hlo)
    assert sorted(ops) == ["fusion.1", "fusion.2", "fusion.3"]  # copy.4 has no metadata
    assert [profile.scope_of(ops[f"fusion.{i}"]) for i in (1, 2, 3)] == [
        "interact/act", "interact/env_step", "update"]  # fmt: skip
    # a scope is whole path components: "dynamic_update_slice" is not "update"
    assert profile.scope_of("jit(f)/while/body/dynamic_update_slice") == "other"
    rng = np.random.default_rng(4)
    durations = rng.uniform(1, 10, 7)
    names = ["fusion.1", "fusion.2", "fusion.3", "fusion.3", "fusion.2", "while.9", "fusion.1"]
    events = [dict(name="k", dur=d, args={"hlo_op": n}, _process="/device:GPU:0",
                   _thread="Stream #14(Compute)")
              for n, d in zip(names, durations, strict=True)]  # fmt: skip
    events.append(dict(name="python", dur=99.0, _process="/host:CPU", _thread="python"))
    out = profile.summarise(events, ops, top=2)
    by = {n: durations[[i for i, m in enumerate(names) if m == n]].sum() for n in set(names)}
    assert out["scopes"]["interact/act"] == pytest.approx(by["fusion.1"])
    assert out["scopes"]["update"] == pytest.approx(by["fusion.3"])
    # the host's events and the control flow around kernels are not device time
    assert out["device_us"] == pytest.approx(sum(v for k, v in by.items() if k != "while.9"))
    assert [t["op"] for t in out["top"]] == sorted(
        (k for k in by if k != "while.9"), key=lambda k: -by[k])[:2]  # fmt: skip


def test_the_loop_profile_report_prints_rates_scopes_and_top_ops(profile, tmp_path, capsys):
    report = importlib.import_module("report_loop_profile")
    top = [dict(op="fusion.3", scope="update", us=2e6, calls=64, share=0.5)]
    result = dict(args=dict(method="expected", K=2, model="exact"), chunk_s=[4.8, 4.9, 5.0],
                  compile_s=179.0, device="NVIDIA H200", updates_per_s=13.2,
                  policy_steps_per_s=26.4, device_us=4e6, scopes={"update": 3e6, "other": 1e6},
                  top=top)  # fmt: skip
    path = tmp_path / "r.json"
    path.write_text(json.dumps(result))
    assert report.main([str(path)]) == 0
    out = capsys.readouterr().out
    assert "| expected K=2 (exact) | 13.2 | 26.4 | 4.90 | 179 | NVIDIA H200 |" in out
    assert "| expected K=2 (exact) | 1000 ms (25%) | 3000 ms (75%) | 4000 ms |" in out
    assert "| `fusion.3` | update | 2000.0 | 64 | 50.0% |" in out
