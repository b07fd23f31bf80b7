"""The training job of ``experiments.train``, once its flags are checked: describe the run,
train chunk by chunk, report, checkpoint, and stop cleanly.

The chunks run in a worker thread, so that the main thread, which only waits, answers Ctrl-C
and SIGTERM at once even while XLA compiles or runs a long chunk (a Python signal handler
cannot run while its thread is inside XLA): the first signal says what will happen and stops
after the current chunk, saving it; a second one quits without saving. Where nothing would be
saved (``--no-logdir``, or no chunk finished since the start or the last checkpoint), the first
signal quits at once.
"""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable

import jax
import numpy as np

from delayjax import __version__, delays, methods
from delayjax.agent import param_count
from delayjax.baselines import SACConfig, TRPOConfig
from delayjax.checkpoint import CheckpointError, DamagedCheckpointError
from delayjax.training import DATA_AXIS, SEED_AXIS
from experiments import cpu_cost, layout, rundir, scores
from experiments.build import Plan, RunParts, build, delay_config
from experiments.flags import RunSpec, run_config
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


def main(args: RunSpec, argv: list[str] | None) -> int:
    """Builds, describes and (unless ``--dry-run``) runs the job of the checked ``args``."""
    try:
        config = delay_config(args)
        loop, info = build(args, config)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    describe(loop, args, info, config)
    if args.dry_run:
        return 0
    return run(loop, args, info, argv)


def describe(loop, args: RunSpec, info: RunParts, config) -> None:
    """The plan, printed before anything is allocated."""
    env, agent, plan = info.env, loop.agent, info.plan
    exact = delays.executed_age_marginal(config.action_delay, "exact")
    print(
        f"delayjax {__version__}: task {args.task}, observation delay 0..{config.dmax_obs}, "
        f"action delay 0..{config.dmax_action} ({args.delay_mode})."
    )
    print("executed-action age law (exact model): " + " ".join(f"{p:.3f}" for p in exact.tolist()))
    print(
        f"environment: MJX {args.task}, {env.physics} physics, obs {args.obs} "
        f"{env.observation_shape}, {env.action_size} actions, repeat {args.action_repeat}, "
        f"{env.env.agent_steps_per_episode} agent steps per episode, {args.num_envs} envs."
    )
    params = jax.eval_shape(agent.init_params, jax.random.key(0))
    c = agent.config
    family = "model-free" if methods.get(args.method).model_free else "DreamerV3"
    print(
        f"agent: {family}, method {args.method}{_method_text(args)}, preset {info.preset}, "
        f"{param_count(params):,} parameters, {getattr(c, 'compute_dtype', 'float32')} "
        f"compute, batch {_batch_text(c)}, {_ratio_text(args, loop)}, seeds {args.seeds}."
    )
    print(f"{loop.describe_replay()} per seed.")
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}){_spread(loop)}.")
    print(
        f"plan: {plan.frames:,} frames in {plan.reports} reports of "
        f"{plan.chunks_per_report * plan.frames_per_chunk:,} frames and "
        f"{plan.chunks_per_report * loop.updates_per_chunk} updates "
        f"({plan.chunks} chunks of {plan.frames_per_chunk:,} frames)."
    )
    print(evaluation_text(args, plan))
    lines = cpu_cost.note(
        jax.default_backend(),
        info.preset,
        args.obs,
        args.method,
        getattr(c, "compute_dtype", "float32"),
        _batch_text(c),
        plan.chunks * loop.updates_per_chunk,
        args.seeds,
        plan.frames,
        args.dry_run,
    )
    if lines:
        print("\n".join(lines))


def evaluation_text(args: RunSpec, plan: Plan) -> str:
    """The plan's line on evaluation: how many episodes, how often (``_Job._report`` runs one
    at every ``--eval-every``-th report and after the last) and the random policy's baseline."""
    if not args.eval_every:
        return "evaluation: none (--eval-every 0), and no random-policy baseline."
    every, reports = args.eval_every, plan.reports
    count = reports // every + (reports % every != 0)
    if every >= reports:
        when = "after the last report"
    elif every == 1:
        when = "after every report"
    else:
        frames = every * plan.chunks_per_report * plan.frames_per_chunk
        when = f"every {every} reports ({frames:,} frames) and after the last"
    random = (
        "a random policy's return is measured first"
        if args.random_baseline
        else "no random-policy baseline (--no-random-baseline)"
    )
    return (
        f"evaluation: {args.eval_episodes} episodes per seed (mean action) {when}, {count} in "
        f"all; {random}."
    )


def _spread(loop) -> str:
    """How the loop's mesh lays the run out, for the plan's device line ("" on one device)."""
    if loop.mesh is None:
        return ""
    shape = dict(loop.mesh.shape)
    seeds, data = shape.get(SEED_AXIS, 1), shape.get(DATA_AXIS, 1)
    if data == 1:
        return f", the seeds spread over {seeds} devices"
    text = f", each agent's data split over {data} devices ({loop.config.data_shards} env groups)"
    return text + (f", the seeds over {seeds} such sets" if seeds > 1 else "")


def _ratio_text(args: RunSpec, loop) -> str:
    per = f"{loop.updates} updates per {loop.env_steps} env steps"
    if methods.get(args.method).on_policy:
        return per
    return f"train ratio {args.train_ratio:g} ({per})"


def _batch_text(c) -> str:
    if isinstance(c, TRPOConfig):
        return f"on-policy rollouts of {c.rollout} steps"
    if isinstance(c, SACConfig):
        return f"{c.batch_size} windows of {c.window} steps"
    return f"{c.batch_size}x{c.batch_length}"


def _method_text(args: RunSpec) -> str:
    method = methods.get(args.method)
    if not method.delayed:
        return " (no delays applied)"
    if method.model_free:
        family = "TRPO on a belief" if method.on_policy else "SAC"
        pixels = ", DrQ encoder from pixels" if args.obs == "pixels" else ""
        return f" ({family}{pixels})"
    pmf = "true" if args.true_pmf else "estimated online"
    extra = ""
    if method.merges:
        extra = f"K={args.K}, {args.execution_model} model, {args.prior} prior, "
        extra += f"{args.expected_state} state, "
    train = f", trained with {args.train_actions} actions" if args.train_actions else ""
    return f" ({extra}{pmf} delay pmf{train})"


def full_config(args: RunSpec, loop, argv: list[str] | None) -> dict:
    """What ``config.json`` holds: every flag, the agent's and loop's configs, and where."""
    return dict(
        flags=dict(sorted(vars(args).items())),
        agent=_jsonable(dataclasses.asdict(loop.agent.config)),
        loop=_jsonable(dataclasses.asdict(loop.config)),
        delayjax=__version__,
        jax=jax.__version__,
        device=f"{jax.devices()[0].device_kind} ({jax.default_backend()})",
        argv=list(sys.argv[1:] if argv is None else argv),
    )


def _jsonable(tree: dict) -> dict:
    return json.loads(json.dumps(tree, default=str))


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


def run(
    loop,
    args: RunSpec,
    info: RunParts,
    argv: list[str] | None,
    clock: Callable[[], float] = time.perf_counter,
) -> int:
    """Trains ``loop`` as ``args`` say; the exit code (0 done, 1 non-finite loss, 2 a bad run
    directory or checkpoint, 130 interrupted). ``clock``: seconds, for every time measured."""
    start = clock()
    plan: Plan = info.plan
    run_dir = None
    if args.logdir is not None:
        try:
            run_dir = rundir.RunDir(args, plan.frames_per_chunk)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        what = "with" if args.checkpoint_replay else "without"
        print(
            f"run directory: {run_dir.dir} (config.json, metrics.jsonl, TensorBoard events; "
            f"checkpoints/ every {args.checkpoint_every} reports, last {args.keep_checkpoints} "
            f"kept, {what} the replay)."
        )
    else:
        print("run directory: none (--no-logdir): nothing is saved.")
    status = Status(saving=run_dir is not None, since="the start")
    if run_dir is not None:
        status.last_good = run_dir.last_good
    first, interval, carried = 0, Interval(), None
    if args.resume is not None:
        try:
            say = lambda text: print(text, file=sys.stderr)  # noqa: E731
            state, first, exact, meta = rundir.resume(
                run_dir, loop, run_config(args), args.from_step, say
            )
        except CheckpointError as err:
            run_dir.close()
            print(f"error: cannot resume: {err}{_other_steps(err, args)}", file=sys.stderr)
            return 2
        kept = run_dir.rewind(run_dir.frame(first))
        carried = kept[-1].get("latest_return") if kept else None
        interval = Interval.from_json(meta.get("interval"))
        note = "" if exact else " with an empty replay (saved without it; not bit-identical)"
        print(f"resumed from frame {run_dir.frame(first):,} (checkpoint {first}){note}.")
        status.since = f"the checkpoint at frame {run_dir.frame(first):,}"
    else:
        state = loop.init(jax.random.key(args.seed))
        if run_dir is not None:
            config = full_config(args, loop, argv)
            (run_dir.dir / layout.CONFIG_FILE).write_text(json.dumps(config, indent=1) + "\n")
    stop, compile_clock = Stop(status, clock), CompileClock().install()
    job = _Job(loop, args, info, run_dir, status, start, compile_clock, clock)
    outcome: dict = {}

    def work() -> None:
        try:
            outcome["code"] = job.train(state, first, interval, stop, carried)
        except BaseException as err:  # re-raised in the main thread
            outcome["error"] = err

    worker = threading.Thread(target=work, name="delayjax-train", daemon=True)
    try:
        with stop:
            worker.start()
            while worker.is_alive() and not stop.quit.is_set():
                worker.join(0.2)
    finally:
        compile_clock.remove()
    if stop.quit.is_set() and worker.is_alive():
        job.bar.close()
        return 130  # the worker is a daemon thread: the process leaves without waiting for it
    if "error" in outcome:
        raise outcome["error"]
    return outcome["code"]


def _other_steps(err: CheckpointError, args: RunSpec) -> str:
    if isinstance(err, DamagedCheckpointError) and err.others:
        return f". Continue from another: --resume {args.resume} --from-step {err.others[-1]}"
    return ""


class _Job:
    """The training thread's side of :func:`run`."""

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
        ``carried``: each seed's latest finished return when resuming (``None``: none)."""
        args, plan, run_dir, status, bar = self.args, self.plan, self.run_dir, self.status, self.bar
        seeds = args.seeds
        carried = np.full(seeds, np.nan) if carried is None else np.asarray(carried, np.float64)
        costs: list[float] = []  # each chunk's seconds with its report's, less compilation
        legend_shown = False
        if self.info.eval_env is not None and args.random_baseline:
            self.random = self._random_policy()
            if run_dir is not None:
                run_dir.write_random(self.random)
        bar.print(f"compiling and running the first chunk ({plan.frames_per_chunk:,} frames)...")
        bar.update(first * plan.frames_per_chunk, 0, {})
        done, latest = first, {}
        for i in range(first, plan.chunks):
            t0, c0 = self.clock(), self.compile.total
            status.chunk_start = t0
            new, m = self.loop.chunk(state)
            m = jax.device_get(m)
            if stop.quit.is_set():  # the main thread has left without saving
                return 130
            frames = (i + 1) * plan.frames_per_chunk
            updates = int(np.max(jax.device_get(new.train.updates)))
            bad = non_finite(m)
            if bad:
                where = run_dir.last_good() if run_dir is not None else "nothing saved"
                bar.close()
                print(
                    f"error: non-finite {', '.join(bad)} in the chunk ending at frame "
                    f"{frames:,} (update {updates:,}); stopping. {where}.",
                    file=sys.stderr,
                )
                return 1
            state, done = new, i + 1
            compiled = self.compile.total - c0
            seconds = self.clock() - t0
            interval.add(m, plan.frames_per_chunk, seconds, compiled)
            status.chunk_seconds = seconds - compiled
            status.fresh_chunks += 1
            if np.min(m["updates_done"]) > 0:
                latest["loss"] = float(np.mean(m["loss"]))
                name = next(k for k in SHOWN_LOSSES if f"{k}_loss" in m)
                latest[name] = float(np.mean(m[f"{name}_loss"]))
            report = plan.is_report(i)
            if report or bar.enabled:  # the running totals leave the device only to be shown
                episodes = jax.device_get((state.episode_return, state.episode_length))
                running = running_returns(*episodes, self.info.episode_steps)
                recent = latest_returns(carried, interval)
                latest["return"] = shown_return(return_fields(recent, running, seeds))
            if report:
                row = self._report(state, i, interval, frames, updates, recent, running)
                interval, carried = Interval(), recent
                left = time_left([*costs, self._spent(t0, c0)], plan.chunks - done)
                if not legend_shown:
                    bar.print(legend(self.info.episode_steps))
                    legend_shown = True
                bar.print(summary_line(row, self.loop.config.diag_steps, left))
                if run_dir is not None:
                    run_dir.log(row)
                    reports = math.ceil(done / plan.chunks_per_report)
                    if reports % args.checkpoint_every == 0 or done == plan.chunks:
                        self._save(done, state, None)
            shown = {k: latest[k] for k in ("return", "loss", *SHOWN_LOSSES) if k in latest}
            bar.update(frames, updates, shown)
            costs.append(self._spent(t0, c0))
            if stop.requested and done < plan.chunks:
                bar.close()
                if run_dir.checkpoints.latest_step != done:
                    self._save(done, state, interval)
                print(
                    f"interrupted: saved frame {run_dir.frame(done):,} to "
                    f"{run_dir.checkpoints.directory}; continue with --resume {run_dir.dir}.",
                    file=sys.stderr,
                )
                run_dir.close()
                return 130
        bar.close()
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

    def _save(self, done: int, state, interval: Interval | None) -> None:
        self.run_dir.save(done, state, self.args, interval)
        self.status.fresh_chunks = 0
        self.status.since = f"the checkpoint at frame {self.run_dir.frame(done):,}"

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
