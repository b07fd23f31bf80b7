"""Turns results of ``test_fidelity_cost.py`` into the cost table of
``benchmarks/results/fidelity-cost.md``: ``python benchmarks/report_fidelity_cost.py FILE [...]``.
Per action delay, every variant's seconds per update (all seeds) and its ratio to ``dreamer``'s
update in the same run, beside the ratio the tree's transition count predicts."""

from __future__ import annotations

import sys

from results_io import print_table


def rows(benches: list[dict]) -> list[str]:
    """The table's lines (header included) for the fidelity-cost entries of ``benches``; a
    ratio needs ``dreamer`` at the same action delay ("-" without it)."""
    cases: dict[int, dict[str, tuple[float, dict]]] = {}
    for bench in benches:
        info = bench["extra_info"]
        if "variant" in info and "action_delay" in info:
            per = bench["stats"]["median"] / info["updates_per_call"]
            cases.setdefault(info["action_delay"], {})[info["variant"]] = (per, info)
    out = [
        "| action delay | variant | s per update | / dreamer | transitions / dreamer |",
        "|---|---|---:|---:|---:|",
    ]
    for d, by_name in sorted(cases.items()):
        base = by_name.get("dreamer")
        for name, (per, info) in by_name.items():
            ratio = f"{per / base[0]:.2f}" if base else "-"
            out.append(f"| U[0, {d}] | {name} | {per:.3g} | {ratio} | {info['transitions']:.3g} |")
    return out


def main(paths: list[str]) -> None:
    print_table(paths, rows)


if __name__ == "__main__":
    main(sys.argv[1:])
