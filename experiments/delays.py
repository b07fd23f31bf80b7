"""The model-based comparison of the paper (Sec. 5.1, Fig. 5-6) in one command.

``python -m experiments.delays run --root runs/delays`` trains, one after the other, DreamerV3
on the delayed task (``dreamer``), ``latent`` and ``expected`` with K in {1, 2, 4} (defaults:
finger_turn_easy from pixels, observation delay U[0, 8], action delay U[0, 4], 100k frames,
3 vmapped seeds), each with ``experiments.train --logdir ROOT/NAME``; a finished run (its
``done`` marker) is skipped, an interrupted one resumed. ``python -m experiments.delays report
--root runs/delays --out benchmarks/results/delays.md`` writes the table (final evaluation
return, dynamics loss, gradient variance and d-step prediction error over the last fifth of
training, mean ± std over seeds) and, with matplotlib installed (``pip install -e ".[plot]"``),
PNG curves beside it.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import numpy as np

from experiments import train

#: name -> extra train flags of the comparison.
RUNS = {
    "dreamer": ["--method", "dreamer"],
    "latent": ["--method", "latent"],
    "expected-K1": ["--method", "expected", "--K", "1"],
    "expected-K2": ["--method", "expected", "--K", "2"],
    "expected-K4": ["--method", "expected", "--K", "4"],
}
CURVES = (("dyn_loss", "dynamics loss (KL)"), ("grad_var", "world-model gradient variance"))


def _common(args: argparse.Namespace) -> list[str]:
    flags = [
        "--task", args.task,
        "--obs", args.obs,
        "--obs-delay", args.obs_delay,
        "--action-delay", args.action_delay,
        "--frames", str(args.frames),
        "--seeds", str(args.seeds),
        "--eval-every", str(args.eval_every),
    ]  # fmt: skip
    for name in ("preset", "train_ratio", "num_envs"):
        value = getattr(args, name)
        if value is not None:
            flags += [f"--{name.replace('_', '-')}", str(value)]
    return flags


def run(args: argparse.Namespace) -> int:
    root = pathlib.Path(args.root)
    names = args.only or list(RUNS)
    unknown = sorted(set(names) - set(RUNS))
    if unknown:
        print(f"error: unknown runs {unknown}; valid: {', '.join(RUNS)}", file=sys.stderr)
        return 2
    for name in names:
        logdir = root / name
        if (logdir / "done").exists():
            print(f"== {name}: finished, skipped")
            continue
        resume = (logdir / "checkpoints").exists()
        print(f"== {name}{' (resuming)' if resume else ''}", flush=True)
        argv = [*_common(args), *RUNS[name], "--logdir", str(logdir)]
        code = train.main([*argv, "--resume"] if resume else argv)
        if code:
            return code
        (logdir / "done").write_text("")
    return 0


def load(logdir: pathlib.Path) -> list[dict]:
    """The rows of a run's ``metrics.jsonl``."""
    path = logdir / "metrics.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: no finished report in {logdir}")
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def summarise(rows: list[dict]) -> dict:
    """Per-seed numbers of a run: the last evaluation return and means over the last fifth."""
    tail = rows[-max(1, len(rows) // 5) :]

    def seeds(key: str, rows_: list[dict]) -> np.ndarray:
        vals = [np.atleast_1d(np.asarray(r[key], np.float64)) for r in rows_ if key in r]
        return np.mean(vals, 0) if vals else np.full(1, np.nan)

    evals = [r for r in rows if "eval_return" in r]
    return dict(
        frames=rows[-1]["frames"],
        hours=rows[-1]["elapsed_s"] / 3600,
        eval_return=seeds("eval_return", evals[-1:]),
        dyn_loss=seeds("dyn_loss", tail),
        grad_var=seeds("grad_var", tail),
        pred_kl_d=seeds("pred_kl_d", tail),
    )


def _fmt(x: np.ndarray, digits: int = 3) -> str:
    if np.isnan(x).all():
        return "-"
    if x.size == 1:
        return f"{x[0]:.{digits}g}"
    return f"{x.mean():.{digits}g} ± {x.std(ddof=1):.{digits - 1}g}"


def table(root: pathlib.Path, names: list[str]) -> str:
    lines = [
        "| run | frames | eval return | dynamics loss | gradient variance | d-step KL | hours |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name in names:
        s = summarise(load(root / name))
        lines.append(
            f"| {name} | {s['frames']:,} | {_fmt(s['eval_return'])} | {_fmt(s['dyn_loss'])} | "
            f"{_fmt(s['grad_var'])} | {_fmt(s['pred_kl_d'])} | {s['hours']:.2f} |"
        )
    return "\n".join(lines) + "\n"


def plot(root: pathlib.Path, names: list[str], out: pathlib.Path) -> list[pathlib.Path]:
    """One PNG per curve (mean ± std over seeds against frames); needs matplotlib."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install -e '.[plot]'): no plots", file=sys.stderr)
        return []
    paths = []
    for key, label in (*CURVES, ("eval_return", "evaluation return")):
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for name in names:
            rows = [r for r in load(root / name) if key in r]
            if not rows:
                continue
            x = np.array([r["frames"] for r in rows])
            y = np.array([np.atleast_1d(r[key]) for r in rows], np.float64)
            ax.plot(x, y.mean(1), label=name)
            ax.fill_between(x, y.mean(1) - y.std(1), y.mean(1) + y.std(1), alpha=0.2)
        ax.set_xlabel("frames")
        ax.set_ylabel(label)
        ax.legend(fontsize=7)
        fig.tight_layout()
        path = out.with_name(f"{out.stem}_{key}.png")
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def report(args: argparse.Namespace) -> int:
    root = pathlib.Path(args.root)
    names = [n for n in (args.only or list(RUNS)) if (root / n / "metrics.jsonl").exists()]
    if not names:
        print(f"error: no run with metrics.jsonl under {root}", file=sys.stderr)
        return 2
    text = table(root, names)
    print(text, end="")
    if args.out:
        out = pathlib.Path(args.out)
        out.write_text(text)
        for path in plot(root, names, out):
            print(f"wrote {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.delays", description=__doc__)
    parser.add_argument("command", choices=("run", "report"))
    parser.add_argument("--root", default="runs/delays", help="one log directory per run.")
    parser.add_argument("--only", nargs="*", default=None, help=f"a subset of {list(RUNS)}.")
    parser.add_argument("--out", default=None, help="report: markdown table path (and PNGs).")
    parser.add_argument("--task", default="finger_turn_easy")
    parser.add_argument("--obs", default="pixels")
    parser.add_argument("--obs-delay", default="uniform:8")
    parser.add_argument("--action-delay", default="uniform:4")
    parser.add_argument("--frames", type=int, default=100_000)
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--eval-every", type=int, default=5)
    parser.add_argument("--preset", default=None)
    parser.add_argument("--train-ratio", type=float, default=None)
    parser.add_argument("--num-envs", type=int, default=None)
    args = parser.parse_args(argv)
    return run(args) if args.command == "run" else report(args)


if __name__ == "__main__":
    sys.exit(main())
