"""Tables of the quick start's seed measurements (``benchmarks/results/quickstart/seeds.json``).

``python benchmarks/report_quickstart.py [seeds.json]`` prints, as markdown, the final
evaluation of every run (per seed, the mean of the seeds, the margin above the learning
threshold) and, pooled over every run's seeds, how many seeds were still on the plateau near 75
at each evaluation frame. The JSON holds one entry per run: the machine, the instruction-set
path (``XLA_FLAGS``), the JAX version, seeds, frames, the random policy's mean, wall and
compilation seconds, and the evaluations ``[[frames, [return per seed]], ...]``.
"""

from __future__ import annotations

import json
import pathlib
import sys

import numpy as np

#: A seed whose evaluation return is below this is on the plateau (75 +- 5 in every run here).
PLATEAU = 100.0
#: Learning: the mean over seeds above the random policy's by at least this (experiments.scores).
GAIN = 50.0
#: Evaluation frames are pooled into these buckets for the plateau table.
BUCKETS = (2_000, 4_000, 6_000, 8_000, 10_000, 12_000, 14_000, 16_000, 18_000, 20_000, 24_000)


def final_table(runs: dict) -> list[str]:
    lines = [
        "| run | machine | path | JAX | seeds | frames | per seed | mean | above random + 50 by "
        "| wall s | compile s |",
        "| --- | --- | --- | --- | ---: | ---: | --- | ---: | ---: | ---: | ---: |",
    ]
    for name, r in runs.items():
        frames, per_seed = r["eval"][-1]
        mean = float(np.mean(per_seed))
        over = mean - (r["random_mean"] + GAIN)
        seeds = ", ".join(f"{x:.1f}" for x in per_seed)
        lines.append(
            f"| {name} | {r['machine']} | {r['isa_path']} | {r['jax']} | {r['seeds']} | "
            f"{frames:,} | {seeds} | {mean:.1f} | {over:+.1f} | {r['elapsed_s']:.0f} | "
            f"{r['compile_s']:.0f} |"
        )
    return lines


def plateau_table(runs: dict) -> list[str]:
    """Per frame bucket: seeds evaluated there (pooled over runs), how many below PLATEAU."""
    seen: dict[int, list[float]] = {b: [] for b in BUCKETS}
    for r in runs.values():
        for frames, per_seed in r["eval"]:
            bucket = min(BUCKETS, key=lambda b: abs(b - frames))
            if abs(bucket - frames) <= 1_000:
                seen[bucket].extend(per_seed)
    lines = [
        f"| frames (nearest) | seeds evaluated | below {PLATEAU:.0f} | median | min |",
        "| ---: | ---: | ---: | ---: | ---: |",
    ]
    for b, values in seen.items():
        if values:
            v = np.asarray(values)
            lines.append(
                f"| {b:,} | {v.size} | {int((v < PLATEAU).sum())} | {np.median(v):.0f} | "
                f"{v.min():.0f} |"
            )
    return lines


def main(argv: list[str]) -> None:
    path = pathlib.Path(argv[0] if argv else "benchmarks/results/quickstart/seeds.json")
    runs = json.loads(path.read_text())
    print("\n".join(final_table(runs)))
    print()
    print("\n".join(plateau_table(runs)))


if __name__ == "__main__":
    main(sys.argv[1:])
