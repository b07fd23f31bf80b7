"""Turns results of ``test_train_step.py`` into the table of ``benchmarks/results/dreamer.md``:
``python benchmarks/report_train.py TRAIN.jsonl [...]`` (pytest-benchmark JSON or the
``DELAYJAX_BENCH_JSONL`` stream). Rates are totals over the vmapped seeds; "vs 1 seed" is the
time of the ``seeds`` program over the time of the one-seed program of the same case."""

from __future__ import annotations

import sys

from results_io import header_line, load


def main(paths: list[str]) -> None:
    benches, header = load(paths)
    rows = {}
    for bench in benches:
        info = bench["extra_info"]
        if "updates" not in info:
            continue
        t = bench["stats"]["median"]
        key = (info["kind"], info["preset"], info["obs"], info["seeds"])
        rows[key] = (t, info)
    print(header_line(header, benches))
    print()
    print(
        "| case | preset | obs | seeds | dtype | batch | updates / s | policy steps / s "
        "| time vs 1 seed | compile s |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for (kind, name, obs, seeds), (t, info) in sorted(rows.items()):
        ups = info["updates"] / t
        pps = f"{info['policy_steps'] / t:,.1f}" if "policy_steps" in info else "-"
        base = rows.get((kind, name, obs, 1))
        rel = f"{t / base[0]:.2f}x" if base and seeds > 1 else "-"
        print(
            f"| {kind} | {name} | {obs} | {seeds} | {info['dtype']} | {info['batch']} "
            f"| {ups:,.1f} | {pps} | {rel} | {info['compile_s']:.0f} |"
        )


if __name__ == "__main__":
    main(sys.argv[1:])
