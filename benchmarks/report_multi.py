"""Turns results of ``test_multi_device.py`` into the table of ``benchmarks/results/multi-gpu.md``:
``python benchmarks/report_multi.py MULTI.jsonl [...]``. Per case and preset, every device count
``n`` with its update time, updates/s summed over the devices' seeds (``seeds``) or windows/s of
the global batch (``data``), and the scaling efficiency ``t(1) / t(n)`` against the one-device
row of the same case (the goal: >= 90% at 8 devices)."""

from __future__ import annotations

import sys

from results_io import print_table


def rows(benches: list[dict]) -> list[str]:
    """The table's lines (header included) for the multi-device entries of ``benches``."""
    cases = {}
    for bench in benches:
        info = bench["extra_info"]
        if info.get("kind") in ("seeds", "data") and "devices" in info:
            cases[(info["kind"], info["preset"], info["devices"])] = (
                bench["stats"]["median"],
                info,
            )
    out = [
        "| case | preset | obs | devices | batch | ms per update | updates / s | windows / s "
        "| efficiency t(1)/t(n) |",
        "|---|---|---|---:|---|---:|---:|---:|---:|",
    ]
    for (kind, name, n), (t, info) in sorted(cases.items()):
        per = t / info["updates"]
        batch = int(info["batch"].split("x")[0])
        updates = info["seeds"] / per  # every seed updates once per step
        windows = updates * batch
        base = cases.get((kind, name, 1))
        eff = f"{base[0] / t:.0%}" if base else "-"
        out.append(
            f"| {kind} | {name} | {info['obs']} | {n} | {info['batch']} | {per * 1e3:.1f} "
            f"| {updates:,.1f} | {windows:,.0f} | {eff} |"
        )
    return out


def main(paths: list[str]) -> None:
    print_table(paths, rows)


if __name__ == "__main__":
    main(sys.argv[1:])
