"""The host side of a training run: the chunk loop of ``experiments.train`` and its signals.

:class:`HostLoop` runs the jitted chunks one after another in a worker thread and does, after
each, the host's steps as separate methods: refuse a non-finite loss (:meth:`~HostLoop.check`),
add the chunk to the report's totals (:meth:`~HostLoop.account`), report when one is due
(diagnostics, evaluation, the metrics row and the checkpoint: :meth:`~HostLoop.report_step`),
stop on a signal (:meth:`~HostLoop.stop_step`, saving the chunk), and finish (the ``done``
marker and the score line: :meth:`~HostLoop.finish`).

The main thread, which only waits, answers Ctrl-C and SIGTERM at once even while XLA compiles
or runs a long chunk (a Python signal handler cannot run while its thread is inside XLA):
:class:`Stop`'s first signal says what will happen and stops after the current chunk, saving
it; a second one quits without saving. Where nothing would be saved (``--no-logdir``, or no
chunk finished since the start or the last checkpoint), the first signal quits at once.
"""

from __future__ import annotations

import dataclasses
import math
import signal
import sys
import threading
import time
from collections.abc import Callable

import jax
import numpy as np

from experiments import layout, scores
from experiments.build import Plan
from experiments.progress import Progress, format_duration, time_left
from experiments.rows import (
    SHOWN_LOSSES,
    Interval,
    latest_returns,
    legend,
    non_finite,
    report_row,
    return_fields,
    running_returns,
    shown_return,
    summary_line,
)
from experiments.runtime import CompileClock


@dataclasses.dataclass
class Status:
    """What the training thread tells the signal handler (host-side, one per run)."""

    saving: bool  # a run directory to save into
    since: str  # "the start" or "the checkpoint at frame N"
    fresh_chunks: int = 0  # chunks finished since then (0: nothing to save)
    chunk_start: float = math.nan  # perf_counter() when the current chunk began
    chunk_seconds: float = math.nan  # how long the last whole chunk took, less compilation
    last_good: Callable[[], str] = lambda: "nothing saved"


class Stop:
    """SIGINT / SIGTERM handlers for a run whose chunks run in another thread (module
    docstring). ``requested``: finish the chunk, save and stop; ``quit``: leave now."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, status: Status, clock=time.perf_counter) -> None:
        self.status = status
        self.requested = False
        self.quit = threading.Event()
        self._clock = clock
        self._previous: dict = {}

    def _say(self, text: str) -> None:
        print(f"\n{text}", file=sys.stderr, flush=True)

    def handle(self, signum=signal.SIGINT, frame=None) -> None:
        s = self.status
        if self.requested:
            self._say(f"interrupted again: quitting without saving; {s.last_good()}.")
            self.quit.set()
        elif not s.saving:
            self._say("interrupted: quitting now (--no-logdir: nothing is saved).")
            self.quit.set()
        elif s.fresh_chunks == 0:
            self._say(
                f"interrupted: nothing has been trained since {s.since}, so there is nothing to "
                "save; quitting now."
            )
            self.quit.set()
        else:
            self.requested = True
            left = s.chunk_seconds - (self._clock() - s.chunk_start)
            when = format_duration(max(left, 1.0)) if math.isfinite(left) else "?"
            self._say(
                f"interrupted: stopping after the current chunk (about {when} left) and saving it; "
                "press Ctrl-C again to quit without saving."
            )

    def __enter__(self) -> Stop:
        self._previous = {s: signal.signal(s, self.handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


@dataclasses.dataclass
class Tally:
    """What the host loop carries from chunk to chunk (host-side bookkeeping).

    Attributes:
      interval: the current report's partial totals.
      carried: each seed's latest finished episode return ``[seeds]`` (NaN: none yet).
      costs: each chunk's seconds with its report's, less compilation.
      latest: the latest return and losses the progress bar shows.
      legend_shown: whether the summary lines' legend has been printed.
    """

    interval: Interval
    carried: np.ndarray
    costs: list[float] = dataclasses.field(default_factory=list)
    latest: dict = dataclasses.field(default_factory=dict)
    legend_shown: bool = False


class HostLoop:
    """The training thread's side of ``experiments.job.run`` (module docstring)."""

    def __init__(
        self,
        loop,
        args,
        info,
        run_dir,
        status: Status,
        start: float,
        compile_clock: CompileClock,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.loop, self.args, self.info, self.run_dir = loop, args, info, run_dir
        self.status, self.start, self.compile, self.clock = status, start, compile_clock, clock
        self.plan: Plan = info.plan
        on = {"on": True, "off": False}.get(args.progress)
        # The bar's clock leaves compilation out, so its rates and ETA are the programs'.
        self.bar = Progress(
            self.plan.frames, enabled=on, clock=lambda: self.clock() - self.compile.total
        )
        self.random = None  # the random policy's returns [eval_episodes]
        self.last_eval = None  # the latest evaluation's returns [(seeds,) eval_episodes]

    def train(self, state, first: int, interval: Interval, stop: Stop, carried=None) -> int:
        """Trains from chunk ``first`` with the report's partial totals ``interval``;
        ``carried``: each seed's latest finished return when resuming (``None``: none). Returns
        the exit code: 0 done, 1 a non-finite loss, 130 stopped by a signal."""
        plan = self.plan
        carried = np.full(self.args.seeds, np.nan) if carried is None else carried
        tally = Tally(interval, np.asarray(carried, np.float64))
        self.begin(first)
        for i in range(first, plan.chunks):
            t0, c0 = self.clock(), self.compile.total
            self.status.chunk_start = t0
            new, m = self.loop.chunk(state)
            m = jax.device_get(m)
            if stop.quit.is_set():  # the main thread has left without saving
                return 130
            updates = int(np.max(jax.device_get(new.train.updates)))
            if not self.check(m, (i + 1) * plan.frames_per_chunk, updates):
                return 1
            state, done = new, i + 1
            self.account(tally, m, t0, c0)
            self.report_step(tally, state, i, updates, t0, c0)
            tally.costs.append(self._spent(t0, c0))
            if stop.requested and done < plan.chunks:
                return self.stop_step(done, state, tally.interval)
        return self.finish()

    def begin(self, first: int) -> None:
        """The random policy's returns (saved beside the metrics) and the first lines."""
        plan, run_dir = self.plan, self.run_dir
        if self.info.eval_env is not None and self.args.random_baseline:
            self.random = self._random_policy()
            if run_dir is not None:
                run_dir.write_random(self.random)
        self.bar.print(
            f"compiling and running the first chunk ({plan.frames_per_chunk:,} frames)..."
        )
        self.bar.update(first * plan.frames_per_chunk, 0, {})

    def check(self, metrics: dict, frames: int, updates: int) -> bool:
        """Whether a chunk's metrics are finite; if not, says which and where the last good
        checkpoint is, and the run stops (nothing of the chunk is kept)."""
        bad = non_finite(metrics)
        if not bad:
            return True
        where = self.run_dir.last_good() if self.run_dir is not None else "nothing saved"
        self.bar.close()
        print(
            f"error: non-finite {', '.join(bad)} in the chunk ending at frame "
            f"{frames:,} (update {updates:,}); stopping. {where}.",
            file=sys.stderr,
        )
        return False

    def account(self, tally: Tally, metrics: dict, t0: float, c0: float) -> None:
        """Adds a finished chunk to the report's totals and the signal handler's status."""
        compiled = self.compile.total - c0
        seconds = self.clock() - t0
        tally.interval.add(metrics, self.plan.frames_per_chunk, seconds, compiled)
        self.status.chunk_seconds = seconds - compiled
        self.status.fresh_chunks += 1
        if np.min(metrics["updates_done"]) > 0:
            tally.latest["loss"] = float(np.mean(metrics["loss"]))
            name = next(k for k in SHOWN_LOSSES if f"{k}_loss" in metrics)
            tally.latest[name] = float(np.mean(metrics[f"{name}_loss"]))

    def report_step(self, tally: Tally, state, i: int, updates: int, t0: float, c0: float):
        """After chunk ``i``: the report when one is due (its summary line, metrics row and
        checkpoint), and the progress bar."""
        plan, args, bar = self.plan, self.args, self.bar
        done, frames = i + 1, (i + 1) * plan.frames_per_chunk
        report = plan.is_report(i)
        if report or bar.enabled:  # the running totals leave the device only to be shown
            episodes = jax.device_get((state.episode_return, state.episode_length))
            running = running_returns(*episodes, self.info.episode_steps)
            recent = latest_returns(tally.carried, tally.interval)
            tally.latest["return"] = shown_return(return_fields(recent, running, args.seeds))
        if report:
            row = self._report(state, i, tally.interval, frames, updates, recent, running)
            tally.interval, tally.carried = Interval(), recent
            left = time_left([*tally.costs, self._spent(t0, c0)], plan.chunks - done)
            if not tally.legend_shown:
                bar.print(legend(self.info.episode_steps))
                tally.legend_shown = True
            bar.print(summary_line(row, self.loop.config.diag_steps, left))
            if self.run_dir is not None:
                self.run_dir.log(row)
                reports = math.ceil(done / plan.chunks_per_report)
                if reports % args.checkpoint_every == 0 or done == plan.chunks:
                    self.save(done, state, None)
        shown = {k: tally.latest[k] for k in ("return", "loss", *SHOWN_LOSSES) if k in tally.latest}
        bar.update(frames, updates, shown)

    def save(self, done: int, state, interval: Interval | None) -> None:
        """Checkpoints the state after ``done`` chunks (with the report's partial totals)."""
        self.run_dir.save(done, state, self.args, interval)
        self.status.fresh_chunks = 0
        self.status.since = f"the checkpoint at frame {self.run_dir.frame(done):,}"

    def stop_step(self, done: int, state, interval: Interval) -> int:
        """A signal asked to stop: saves the last chunk unless it is saved, says how to
        resume. Returns 130."""
        run_dir = self.run_dir
        self.bar.close()
        if run_dir.checkpoints.latest_step != done:
            self.save(done, state, interval)
        print(
            f"interrupted: saved frame {run_dir.frame(done):,} to "
            f"{run_dir.checkpoints.directory}; continue with --resume {run_dir.dir}.",
            file=sys.stderr,
        )
        run_dir.close()
        return 130

    def finish(self) -> int:
        """The last chunk is done: the ``done`` marker, where the run is saved, the score line.
        Returns 0."""
        plan, run_dir = self.plan, self.run_dir
        self.bar.close()
        elapsed = self.clock() - self.start
        text = f"done: {plan.frames:,} frames in {elapsed:.1f}s"
        text += f" (compilation {self.compile.total:.1f}s)"
        if run_dir is not None:
            layout.mark_done(run_dir.dir)
            run_dir.close()
            text += f"; saved in {run_dir.dir} (curves: python -m experiments.plot {run_dir.dir})"
        print(text + ".")
        if self.last_eval is None:
            print("score: not measured (--eval-every 0: no evaluation).")
        elif self.random is None:
            print(
                f"score after {plan.frames:,} frames: evaluation return "
                f"{self.last_eval.mean():.1f} (no random policy measured: --no-random-baseline)."
            )
        else:
            print(scores.score_line(self.args.task, self.last_eval, self.random, plan.frames))
        return 0

    def _spent(self, t0: float, c0: float) -> float:
        """Seconds since ``t0`` less the compilation since the compile clock read ``c0``."""
        return self.clock() - t0 - (self.compile.total - c0)

    def _random_policy(self) -> np.ndarray:
        """A uniformly random policy's returns on the evaluation env (``[eval_episodes]``)."""
        env, steps = self.info.eval_env, self.info.eval_steps
        self.bar.print(f"measuring a random policy's return ({env.num_envs} episodes)...")
        fun = jax.jit(lambda k: scores.random_returns(env, k, steps))
        ret = np.asarray(jax.device_get(fun(jax.random.key(self.args.seed + 2))), np.float64)
        spread = f" ± {ret.std(ddof=1):.1f}" if ret.size > 1 else ""
        self.bar.print(
            f"random policy: evaluation return {ret.mean():.1f}{spread} over {ret.size} "
            f"episodes of {self.args.task} (uniform actions; a perfect episode is "
            f"{scores.TASK_MAX:.0f})."
        )
        return ret

    def _report(
        self,
        state,
        i: int,
        interval: Interval,
        frames: int,
        updates: int,
        recent: np.ndarray,
        running: np.ndarray,
    ) -> dict:
        """Diagnostics (once training started), evaluation when due, and the metrics row."""
        args, plan = self.args, self.plan
        key = jax.random.fold_in(jax.random.key(args.seed + 1), i)
        diag = {}
        c0 = self.compile.total
        if updates > 0:
            diag = jax.device_get(self.loop.diagnose(state, key))
        evaluation = None
        report = math.ceil((i + 1) / plan.chunks_per_report)
        last = i + 1 == plan.chunks
        if self.info.eval_env is not None and (report % args.eval_every == 0 or last):
            env, steps = self.info.eval_env, self.info.eval_steps
            ret = self.loop.evaluate(state, env, jax.random.fold_in(key, 1), steps)
            evaluation = np.asarray(jax.device_get(ret), np.float64)
            self.last_eval = evaluation
            if self.run_dir is not None:
                self.run_dir.write_evaluation(frames, evaluation)
        interval.compile_s += self.compile.total - c0  # the report's programs compile once
        elapsed = self.clock() - self.start
        return report_row(
            interval, frames, updates, elapsed, args.seeds, diag, evaluation, recent, running
        )


__all__ = ["HostLoop", "Status", "Stop", "Tally"]
