"""Turns pytest-benchmark JSON of ``test_expected_latent.py`` into the markdown of
``benchmarks/results/expected_latent.md``: ``python benchmarks/report_expected.py BENCH.json [...]``
(pytest-benchmark JSON or the ``DELAYJAX_BENCH_JSONL`` stream)."""

from __future__ import annotations

import sys

import numpy as np
from results_io import header_line, load


def main(paths: list[str]) -> None:
    benches, header = load(paths)
    rows = {}
    for bench in benches:
        if not bench["name"].startswith("test_expected_latent_cost"):
            continue
        info = bench["extra_info"]
        rows[(info["model"], info["dmax"], info["K"])] = (info, bench["stats"]["median"])
    print(header_line(header, benches))
    print()
    print(
        "| model | dmax_a | K | nodes / element | predicted T/K·(d+1)^K | widest "
        "| median ms / call | µs / node / element |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for (model, dmax, K), (info, t) in sorted(rows.items()):
        per_node = t / info["nodes"] / info["batch"] * 1e6
        print(
            f"| {model} | {dmax} | {K} | {info['nodes']} | {info['predicted']:.0f} | "
            f"{info['widest']} | {t * 1e3:.2f} | {per_node:.4f} |"
        )
    pairs = sorted(
        (dmax, K, info, t)
        for (model, dmax, K), (info, t) in rows.items()
        if model == "exact" and ("paper", dmax, K) in rows
    )
    if pairs:  # only where both models ran at the same dmax_a and K
        print()
        print("Ratio exact / paper (time per call) at equal K:")
        print()
        print("| dmax_a | K | exact / paper time | exact / paper nodes |")
        print("|---|---|---|---|")
        for dmax, K, info, t in pairs:
            pinfo, pt = rows[("paper", dmax, K)]
            print(f"| {dmax} | {K} | {t / pt:.2f} | {info['nodes'] / pinfo['nodes']:.2f} |")
    tree = [(info["nodes"], t) for (m, _, _), (info, t) in rows.items() if m != "collapsed"]
    if len(tree) > 2:
        nodes, times = np.array(tree, dtype=float).T
        slope, _ = np.polyfit(np.log(nodes), np.log(times), 1)
        print()
        print(f"Fit over the tree cases: time ∝ nodes^{slope:.2f} (log-log least squares).")


if __name__ == "__main__":
    main(sys.argv[1:])
