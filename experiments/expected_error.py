"""``python -m experiments.expected_error``: how far the merged and collapsed expected latents are
from the exact expectation (the full tree of the exact model) for a random tanh-MLP transition.

The exact expectation averages the state over every reachable execution path with the true path
probabilities; merging every K steps (``exact``, ``paper``) or per age (``collapsed``) replaces
branches by their means, which is exact only for affine transitions. Prints markdown: the relative
error ``||s̄ - s̄_exact|| / ||s̄_exact - s_0||`` at the last step, averaged over random draws.
"""

from __future__ import annotations

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

import delayjax as dj
from delayjax import delays


def mlp_step(key: jax.Array, size: int, action_size: int, gain: float):
    k1, k2 = jax.random.split(key)
    w1 = gain * jax.random.normal(k1, (64, size + action_size)) / np.sqrt(size + action_size)
    w2 = gain * jax.random.normal(k2, (size, 64)) / np.sqrt(64)

    def step(s, a):
        return jnp.tanh(w2 @ jnp.tanh(w1 @ jnp.concatenate([s, a])))

    return step


def error_table(dmaxes, horizon, ks, draws, gain, seed) -> str:
    rows = [
        "| dmax_a | model | K | relative error (mean over draws) | max |",
        "|---|---|---|---|---|",
    ]
    with jax.enable_x64(True):
        for d in dmaxes:
            pmf = delays.uniform(d)
            errs: dict[tuple[str, int], list[float]] = {}
            for i in range(draws):
                key = jax.random.fold_in(jax.random.key(seed), 1000 * d + i)
                k_step, k_s, k_a = jax.random.split(key, 3)
                step = mlp_step(k_step, 16, 4, gain)
                s0 = jax.random.normal(k_s, (16,))
                issued = jax.random.normal(k_a, (d + horizon, 4))
                truth = dj.expected_latent(
                    step, s0, issued, pmf, horizon=horizon, K=horizon, model="exact"
                )[1]
                scale = float(jnp.linalg.norm(truth - s0))
                configs = [("exact", k) for k in ks] + [("paper", k) for k in ks]
                configs.append(("collapsed", 1))
                for model, k in configs:
                    if model == "paper" and (d + 1) ** k > 20_000:
                        continue
                    got = dj.expected_latent(
                        step, s0, issued, pmf, horizon=horizon, K=k, model=model
                    )[1]
                    errs.setdefault((model, k), []).append(
                        float(jnp.linalg.norm(got - truth)) / scale
                    )
            for (model, k), e in errs.items():
                kk = "-" if model == "collapsed" else str(k)
                rows.append(f"| {d} | {model} | {kk} | {np.mean(e):.2e} | {np.max(e):.2e} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.expected_error", description=__doc__
    )
    parser.add_argument("--dmax", type=int, nargs="+", default=[2, 4])
    parser.add_argument("--horizon", type=int, default=8)
    parser.add_argument("--K", type=int, nargs="+", default=[1, 2, 4, 8])
    parser.add_argument("--draws", type=int, default=10, help="random transitions and inputs")
    parser.add_argument("--gain", type=float, default=2.0, help="weight scale: nonlinearity")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    print(error_table(args.dmax, args.horizon, args.K, args.draws, args.gain, args.seed))
    return 0


if __name__ == "__main__":
    sys.exit(main())
