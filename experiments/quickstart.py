"""The README's quick start, named in one place: the flags of its training command, and the
command as a shell line (``command()``), which the CPU note of ``experiments.train`` offers."""

from __future__ import annotations

import shlex

#: The quick start's flags after ``python -m experiments.train`` (README.md, "Quick start").
FLAGS: tuple[str, ...] = (
    "--task", "cartpole_swingup", "--obs", "proprio", "--method", "oracle", "--preset", "debug",
    "--num-envs", "8", "--train-ratio", "64", "--frames", "16000", "--eval-episodes", "16",
    "--seeds", "2",
)  # fmt: skip


def command(flags: tuple[str, ...] = FLAGS) -> str:
    """The shell line ``python -m experiments.train FLAGS`` (quoted where a flag needs it)."""
    return shlex.join(["python", "-m", "experiments.train", *flags])
