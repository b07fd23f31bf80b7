"""Training curves of runs: ``python -m experiments.plot RUN_DIR... [--out DIR] [--keys KEY ...]``.

One PNG per key (default: eval_return, train_return, dyn_loss, grad_var; keys no run has are
skipped), one curve per run: the mean over seeds against environment frames with a ±std band
(std over seeds, ddof=0; no band for one seed). Needs matplotlib (``pip install -e ".[plot]"``);
figures are drawn with the Agg backend, without pyplot. ``--video`` adds an evaluation GIF per
run from its latest checkpoint (``experiments.video``).
"""

from __future__ import annotations

import argparse
import collections
import pathlib
import sys
import types
from collections.abc import Sequence

from experiments import video
from experiments.runs import Run, label, load_run, series

DEFAULT_KEYS = ("eval_return", "train_return", "dyn_loss", "grad_var")
#: y-axis label (with units) of known metric keys; others use the key itself.
AXIS_LABELS = types.MappingProxyType(
    {
        "eval_return": "evaluation return\n(sum of rewards per episode)",
        "train_return": "training return\n(sum of rewards per episode)",
        "dyn_loss": "dynamics loss, KL (nats)",
        "rep_loss": "representation loss, KL (nats)",
        "rec_loss": "reconstruction loss (nats)",
        "loss": "world-model loss (nats)",
        "grad_var": "world-model gradient variance,\ntrace of covariance (nats²)",
        "pred_kl_1": "1-step prediction KL (nats)",
        "pred_kl_d": "d-step prediction KL (nats)",
    }
)
FRAMES_LABEL = "environment frames"
MATPLOTLIB_HINT = 'matplotlib is needed for plots: pip install -e ".[plot]"'


def figure(figsize: tuple[float, float]):
    """A new matplotlib ``Figure`` on an Agg canvas; ``ImportError`` with the install hint."""
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as err:
        raise ImportError(MATPLOTLIB_HINT) from err
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def legend_labels(runs: Sequence[Run]) -> list[str]:
    """:func:`label` of each run; labels shared by several runs get the directory name (or the
    whole path, where directory names clash too)."""
    labels = [label(run) for run in runs]
    counts = collections.Counter(labels)
    names = collections.Counter(run.name for run in runs)
    return [
        text if counts[text] == 1 else f"{text} ({run.name if names[run.name] == 1 else run.path})"
        for text, run in zip(labels, runs, strict=True)
    ]


def has_key(runs: Sequence[Run], key: str) -> bool:
    """Whether any run has a non-null ``key`` on some row."""
    return any(row.get(key) is not None for run in runs for row in run.rows)


def plot_curves(
    runs: Sequence[Run], key: str, path: str | pathlib.Path, title: str | None = None
) -> pathlib.Path:
    """Writes the PNG of ``key`` against frames, one curve per run (mean over its ``[S]`` seeds,
    ±std band for ``S > 1``); runs without ``key`` keep their colour but draw nothing.

    Raises ``ValueError`` if no run has ``key``, ``ImportError`` without matplotlib.
    """
    if not has_key(runs, key):
        raise ValueError(f"no run has {key!r}")
    path = pathlib.Path(path)
    fig = figure((5.5, 3.6))
    ax = fig.add_subplot()
    for i, (run, text) in enumerate(zip(runs, legend_labels(runs), strict=True)):
        frames, values = series(run, key)
        if not len(frames):
            continue
        color = f"C{i % 10}"
        mean = values.mean(1)
        marker = "o" if len(frames) < 20 else None
        ax.plot(frames, mean, color=color, marker=marker, markersize=3, label=text)
        if values.shape[1] > 1:
            std = values.std(1)
            ax.fill_between(frames, mean - std, mean + std, color=color, alpha=0.2, lw=0)
    ax.set_xlabel(FRAMES_LABEL)
    ax.set_ylabel(AXIS_LABELS.get(key, key))
    if title:
        ax.set_title(title, fontsize=10)
    return save(fig, ax, path)


def save(fig, ax, path: pathlib.Path) -> pathlib.Path:
    """Grid and legend on ``ax``, then ``fig`` written to ``path`` (folders made) at 120 dpi."""
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m experiments.plot", description=__doc__)
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="run log directories.")
    parser.add_argument("--out", default=".", help="directory of the PNGs (default: here).")
    parser.add_argument(
        "--keys",
        nargs="+",
        default=None,
        help=f"metrics to plot (default: {' '.join(DEFAULT_KEYS)}).",
    )
    video.add_arguments(parser)
    args = parser.parse_args(argv)
    if args.video_steps is not None and args.video_steps < 1:
        print(f"error: --video-steps must be >= 1, got {args.video_steps}", file=sys.stderr)
        return 2
    try:
        runs = [load_run(path) for path in args.runs]
        for run in runs:
            label(run)
    except (FileNotFoundError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)

    # -- curves ----------------------------------------------------------------------------
    keys = args.keys or list(DEFAULT_KEYS)
    missing = [key for key in keys if not has_key(runs, key)]
    if missing:
        print(f"skipped (no run has them): {', '.join(missing)}", file=sys.stderr)
    try:
        for key in keys:
            if key not in missing:
                print(f"wrote {plot_curves(runs, key, out / f'{key}.png')}")
    except ImportError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if len(missing) == len(keys):
        print("error: nothing to plot", file=sys.stderr)
        return 2

    # -- video ---------------------------------------------------------------------------
    if args.video:
        for run in runs:
            try:
                path = video.make(run.path, out / f"video_{run.name}.gif", args.video_steps)
            except (ValueError, FileNotFoundError) as err:  # CheckpointError included
                print(f"error: no video of {run.path}: {err}", file=sys.stderr)
                return 2
            print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
