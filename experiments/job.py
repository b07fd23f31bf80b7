"""The training job of ``experiments.train``, once its flags are checked: describe the run,
open or resume its run directory, and train it through :class:`experiments.hostloop.HostLoop`
in a worker thread while the main thread answers signals (:class:`experiments.hostloop.Stop`).
"""

from __future__ import annotations

import dataclasses
import json
import sys
import threading
import time
from collections.abc import Callable

import jax

from delayjax import __version__, delays, methods
from delayjax.agent import param_count
from delayjax.baselines import SACConfig, TRPOConfig
from delayjax.checkpoint import CheckpointError, DamagedCheckpointError
from delayjax.training import DATA_AXIS, SEED_AXIS
from experiments import cpu_cost, layout, rundir
from experiments.build import Plan, RunParts, build, delay_config
from experiments.flags import RunSpec, run_config
from experiments.hostloop import HostLoop, Status, Stop
from experiments.rows import (
    Interval,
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
    """The plan's line on evaluation: how many episodes, how often (``HostLoop._report`` runs one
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
    job = HostLoop(loop, args, info, run_dir, status, start, compile_clock, clock)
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
