"""Turns pytest-benchmark JSON of ``test_env_throughput.py`` into the markdown table of
``benchmarks/results/env_throughput.md``: ``python benchmarks/report_env.py ENV.json [...]``
(pytest-benchmark JSON or the ``DELAYJAX_BENCH_JSONL`` stream)."""

from __future__ import annotations

import sys

from results_io import header_line, load


def main(paths: list[str]) -> None:
    benches, header = load(paths)
    rows = []
    for bench in benches:
        info = bench["extra_info"]
        if "env_steps" not in info:
            continue
        rate = info["env_steps"] / bench["stats"]["median"]
        rows.append((info["task"], info["obs"], info["kind"], info["num_envs"], rate, info))
    reference = {(task, obs): rate for task, obs, kind, _, rate, _ in rows if kind == "dm_control"}
    print(header_line(header, benches))
    print()
    print("| task | obs | env | num_envs | env steps / s | x one dm_control process | compile s |")
    print("|---|---|---|---|---|---|---|")
    for task, obs, kind, num_envs, rate, info in sorted(rows, key=lambda r: r[:4]):
        ref = reference.get((task, obs))
        ratio = f"{rate / ref:,.3g}" if ref else "-"
        compile_s = f"{info['compile_s']:.1f}" if "compile_s" in info else "-"
        name = f"{kind} ({info['physics']})" if info.get("physics") else kind
        print(f"| {task} | {obs} | {name} | {num_envs} | {rate:,.0f} | {ratio} | {compile_s} |")


if __name__ == "__main__":
    main(sys.argv[1:])
