"""``python -m experiments.execution_gap``: how far each execution model's per-step law is from
the delayed wrapper's Monte Carlo frequencies, for ``U[0, d]`` action delays. Prints markdown."""

from __future__ import annotations

import argparse
import sys

import jax
import numpy as np

from delayjax import delays
from delayjax.delays.montecarlo import simulate_executed_ages


def gap_table(dmaxes: list[int], num_envs: int, seed: int) -> str:
    per_age = [
        "| delay law | law | " + " | ".join(f"e={i}" for i in range(max(dmaxes) + 1)) + " |",
        "|---|---|" + "---|" * (max(dmaxes) + 1),
    ]
    rows = [
        "| delay law | paper mass (Eq. 7-8 unnormalised) | TV(paper, MC) | max abs(paper - MC) "
        "| TV(paper as printed, MC) | TV(exact, MC) | max abs(exact - MC) "
        "| MC standard error (max) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for i, d in enumerate(dmaxes):
        pmf = delays.uniform(d)
        ages = simulate_executed_ages(
            jax.random.fold_in(jax.random.key(seed), i), pmf, num_envs=num_envs, num_steps=d + 1
        )[:, -1]
        freq = np.bincount(ages, minlength=d + 1) / ages.size
        se = np.sqrt(freq * (1 - freq) / ages.size).max()
        paper = np.asarray(delays.executed_age_marginal(pmf, "paper"), np.float64)
        exact = np.asarray(delays.executed_age_marginal(pmf, "exact"), np.float64)
        mass = float(delays.paper_execution(pmf).mass)
        printed = np.asarray(delays.paper_execution(pmf, "older").probs, np.float64)
        rows.append(
            f"| U[0, {d}] | {mass:.4f} | {0.5 * np.abs(paper - freq).sum():.4f} "
            f"| {np.abs(paper - freq).max():.4f} | {0.5 * np.abs(printed - freq).sum():.4f} "
            f"| {0.5 * np.abs(exact - freq).sum():.4f} "
            f"| {np.abs(exact - freq).max():.4f} | {se:.4f} |"
        )
        for name, law in (("paper", paper), ("exact", exact), ("Monte Carlo", freq)):
            per_age.append(f"| U[0, {d}] | {name} | " + " | ".join(f"{x:.4f}" for x in law) + " |")
    return "\n".join(rows) + "\n\nPer-age laws:\n\n" + "\n".join(per_age)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.execution_gap", description=__doc__
    )
    parser.add_argument("--dmax", type=int, nargs="+", default=[2, 4, 8])
    parser.add_argument(
        "--num-envs",
        type=int,
        default=1_000_000,
        help="independent environments, one stationary sample each",
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(gap_table(args.dmax, args.num_envs, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
