"""The run directory of ``experiments.train``: ``config.json``, ``metrics.jsonl``, TensorBoard
events, ``checkpoints/`` and, once finished, ``done``.

A fresh run refuses a directory that has checkpoints and clears the logs of one that has none;
a resumed run continues from the newest checkpoint that reads back intact (a damaged one is
moved aside to ``checkpoints/damaged-<step>``, announced, never deleted), drops the rows after
it and rewrites the TensorBoard events from the rows kept.
"""

from __future__ import annotations

import json
import os
import pathlib
from collections.abc import Callable
from typing import Any

import jax
import numpy as np

from delayjax.checkpoint import CheckpointError, Checkpoints, DamagedCheckpointError
from experiments.flags import RunSpec, run_config
from experiments.layout import CHECKPOINTS, DONE_FILE, EVAL_FILE, METRICS_FILE, RANDOM_FILE
from experiments.rows import Interval, tensorboard_scalars
from experiments.tensorboard import EventWriter


class RunDir:
    """The files of one run (see the module docstring); ``frames_per_chunk`` converts the
    checkpoints' steps (chunks) to frames."""

    def __init__(self, args: RunSpec, frames_per_chunk: int) -> None:
        self.dir = pathlib.Path(args.logdir)
        self.frames_per_chunk = frames_per_chunk
        fresh = args.resume is None
        self.checkpoints = Checkpoints(
            self.dir / CHECKPOINTS, keep=args.keep_checkpoints, create=fresh
        )
        step = self.checkpoints.latest_step
        if fresh and step is not None:
            self.checkpoints.close()
            raise CheckpointError(
                f"{self.dir} already holds a run (checkpoint at frame "
                f"{step * frames_per_chunk:,}): continue it with --resume {self.dir}, "
                "or give another --logdir"
            )
        self.metrics = self.dir / METRICS_FILE
        self.tb = None
        if fresh:
            stale = [
                self.metrics,
                self.dir / DONE_FILE,
                self.dir / RANDOM_FILE,
                self.dir / EVAL_FILE,
            ]
            for old in [*stale, *self.dir.glob("events.out.tfevents.*")]:
                old.unlink(missing_ok=True)

    def frame(self, step: int) -> int:
        return step * self.frames_per_chunk

    def last_good(self) -> str:
        step = self.checkpoints.latest_step
        if step is None:
            return f"no checkpoint saved yet in {self.checkpoints.directory}"
        return f"last good checkpoint: {self.checkpoints.path(step)} (frame {self.frame(step):,})"

    def rewind(self, frames: int) -> list[dict]:
        """Keeps the rows up to ``frames`` (a torn last line is dropped), atomically, writes
        the TensorBoard events again from them, and returns them."""
        rows = []
        if self.metrics.exists():
            for line in self.metrics.read_text().splitlines():
                try:
                    row = json.loads(line)
                except ValueError:
                    continue  # a line cut short by a kill
                if row["frames"] <= frames:
                    rows.append(row)
        tmp = self.metrics.with_suffix(".jsonl.tmp")
        tmp.write_text("".join(json.dumps(row) + "\n" for row in rows))
        os.replace(tmp, self.metrics)
        for old in self.dir.glob("events.out.tfevents.*"):
            old.unlink()
        self._events(rows)
        return rows

    def write_random(self, returns) -> None:
        """``random_policy.json``: the random policy's evaluation returns ``[episodes]``
        (``scores.random_returns``), so that a report can place the run against them."""
        text = json.dumps({"returns": [float(r) for r in returns]})
        (self.dir / RANDOM_FILE).write_text(text + "\n")

    def write_evaluation(self, frames: int, returns) -> None:
        """``evaluation.json``: the latest evaluation's returns, ``[seeds, episodes]`` (one
        seed's ``[episodes]`` as one row), and the frame it ran at; the score line's numbers."""
        rows = np.atleast_2d(np.asarray(returns, np.float64)).tolist()
        text = json.dumps({"frames": int(frames), "returns": rows})
        (self.dir / EVAL_FILE).write_text(text + "\n")

    def log(self, row: dict) -> None:
        with self.metrics.open("a") as f:
            f.write(json.dumps(row) + "\n")
        self._events([row])

    def _events(self, rows: list[dict]) -> None:
        """Writes ``rows`` to TensorBoard (opening the run's event file on first use)."""
        if self.tb is None:
            self.tb = EventWriter(self.dir)
        for row in rows:
            self.tb.scalars(tensorboard_scalars(row), step=row["frames"])
        self.tb.flush()

    def save(self, done: int, state: Any, args: RunSpec, interval: Interval | None):
        """Checkpoint ``done`` (chunks) of ``state``; ``interval``: the totals of a report cut
        in the middle (``None`` at a report)."""
        saved = state if args.checkpoint_replay else state.replace(replay=None)
        meta = dict(
            frames=self.frame(done),
            replay=bool(args.checkpoint_replay),
            interval=None if interval is None else interval.to_json(),
        )
        self.checkpoints.save(done, saved, run_config(args), meta=meta)

    def set_aside(self, step: int) -> pathlib.Path:
        """Moves damaged checkpoint ``step`` out of the checkpoints' way (kept, not deleted)."""
        target = self.checkpoints.directory / f"damaged-{step}"
        n = 1
        while target.exists():
            n += 1
            target = self.checkpoints.directory / f"damaged-{step}-{n}"
        self.checkpoints.path(step).rename(target)
        self.checkpoints.reload()
        return target

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        self.checkpoints.close()


def restore(checkpoints: Checkpoints, loop: Any, config: dict | None = None, step=None):
    """``(state, step, exact, meta)`` of checkpoint ``step`` (default: the latest), checked
    against ``config`` if given; with an empty replay (``exact`` false) if it was saved without
    one. Raises ``CheckpointError`` (``DamagedCheckpointError`` if it cannot be read)."""
    step = checkpoints.latest_step if step is None else step
    if step is None:
        raise CheckpointError(f"no checkpoint in {checkpoints.directory}")
    meta = checkpoints.meta(step)
    like = jax.eval_shape(loop.init, jax.random.key(0))
    if meta.get("replay", True):
        return loop.place(checkpoints.restore(like, config, step=step)), step, True, meta
    state = checkpoints.restore(like.replace(replay=None), config, step=step)
    return loop.place(state.replace(replay=loop.empty_replay())), step, False, meta


def resume(
    run: RunDir,
    loop: Any,
    config: dict,
    step: int | None,
    say: Callable[[str], None],
):
    """:func:`restore` of checkpoint ``step``, or, if ``None``, of the newest one that reads
    back intact: each damaged one newer than it is announced through ``say`` and moved aside
    (:meth:`RunDir.set_aside`). A named ``step`` that is damaged is an error, as is a run
    whose checkpoints are all damaged."""
    if step is not None:
        return restore(run.checkpoints, loop, config, step)
    damaged = []
    for candidate in reversed(run.checkpoints.steps):
        try:
            out = restore(run.checkpoints, loop, config, candidate)
        except DamagedCheckpointError as err:
            damaged.append(err)
            continue
        for err in damaged:
            where = run.set_aside(err.step)
            say(f"warning: {err}. Moved it to {where}; resuming from checkpoint {candidate}.")
        return out
    if not damaged:
        raise CheckpointError(f"no checkpoint in {run.checkpoints.directory}")
    raise CheckpointError(
        "every checkpoint of the run is damaged: " + "; ".join(str(e) for e in damaged)
    )
