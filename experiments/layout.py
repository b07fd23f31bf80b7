"""The files of a run directory, by name, and its ``done`` marker: the one module that knows
them (standard library only, so that the command line reads a run's state before JAX loads).

    <run>/config.json        the flags that made the run (``experiments.flags.run_config``)
    <run>/metrics.jsonl      one row per report (``experiments.rows``)
    <run>/random_policy.json the random policy's returns, ``[seeds, episodes]``
    <run>/evaluation.json    the latest evaluation's returns, with its frame
    <run>/events.out.tfevents.*  TensorBoard
    <run>/checkpoints/       orbax checkpoints (``delayjax.checkpoint``)
    <run>/done               written when the run has trained its last frame
"""

from __future__ import annotations

import os
import pathlib

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
#: The random policy's returns of a run, next to its metrics.
RANDOM_FILE = "random_policy.json"
#: The latest evaluation's returns, ``[seeds, episodes]``, with its frame.
EVAL_FILE = "evaluation.json"
CHECKPOINTS = "checkpoints"
DONE_FILE = "done"
#: What a run's results are, without its checkpoints and TensorBoard events (what a results
#: folder keeps of it).
RESULT_FILES = (CONFIG_FILE, METRICS_FILE, DONE_FILE, RANDOM_FILE, EVAL_FILE)


def is_done(run: str | os.PathLike) -> bool:
    """Whether the run in ``run`` trained to its last frame (its ``done`` marker)."""
    return (pathlib.Path(run) / DONE_FILE).is_file()


def mark_done(run: str | os.PathLike) -> None:
    """Writes the ``done`` marker of the run in ``run``."""
    (pathlib.Path(run) / DONE_FILE).write_text("")


__all__ = [
    "CHECKPOINTS",
    "CONFIG_FILE",
    "DONE_FILE",
    "EVAL_FILE",
    "METRICS_FILE",
    "RANDOM_FILE",
    "RESULT_FILES",
    "is_done",
    "mark_done",
]
