"""``python -m experiments.train --task finger_spin``: train DreamerV3 on a DeepMind Control task.

Builds the MJX environment (batched, auto-resetting, pixels rendered on the device), the agent
and the jitted collect-and-train loop (``delayjax.dreamer.Loop``), then runs it chunk by chunk;
the host only prints a summary line per chunk (and appends it to ``metrics.jsonl`` in
``--logdir``). ``--method oracle`` is DreamerV3 on the undelayed task; ``dreamer``, ``extended``,
``latent`` and ``expected`` (the paper's) run on the task wrapped in ``delays.DelayedEnv`` with
the ``--obs-delay``/``--action-delay`` laws (``delayjax.dreamer.delayed``). Every report also
measures the dynamics diagnostics (prediction errors, world-model gradient variance); every
``--eval-every`` reports, evaluation episodes with the policy's mean action.
"""

from __future__ import annotations

import argparse
import json
import math
import pathlib
import signal
import sys
import time

import jax
import numpy as np

from delayjax import __version__, delays, envs
from delayjax.checkpoint import CheckpointError, Checkpoints
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.dreamer import PRESETS, Dreamer, Loop, LoopConfig, block_shape, param_count, preset
from delayjax.dreamer.beliefs import BELIEFS
from delayjax.dreamer.delayed import METHODS as DELAYED_METHODS
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.delayed_loop import DelayedLoop, delayed_envs
from delayjax.envs import TASKS
from delayjax.expected import EXPECTED_MODELS

METHODS = ("oracle", *DELAYED_METHODS)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description="Train a world-model agent on a DeepMind Control task with random delays.",
    )
    parser.add_argument("--task", default="finger_spin", choices=TASKS, help="DMC task to solve.")
    parser.add_argument(
        "--obs-delay",
        default="uniform:8",
        help=f"observation delay law, in agent steps ({delays.distributions.SPEC_FORMS}).",
    )
    parser.add_argument(
        "--action-delay",
        default="uniform:4",
        help="action (execution) delay law, same forms as --obs-delay.",
    )
    parser.add_argument(
        "--delay-mode",
        default="per_message",
        choices=("per_message", "per_episode"),
        help="draw a delay for every message (default) or once per episode.",
    )
    parser.add_argument(
        "--obs", default="pixels", choices=envs.dmc.OBS, help="64x64 RGB pixels or proprio."
    )
    parser.add_argument(
        "--physics",
        default=None,
        choices=envs.physics.PHYSICS,
        help="MJX solver settings (default: per domain, see the README's Decisions).",
    )
    parser.add_argument(
        "--action-repeat", type=int, default=2, help="control steps per agent step."
    )
    parser.add_argument(
        "--method",
        default="oracle",
        choices=METHODS,
        help="oracle: DreamerV3 without delays; dreamer: DreamerV3 on the delayed task; "
        "extended: plus the last dmax_o + dmax_a actions; latent: imagines the current state "
        "along the most likely execution path; expected: the paper's expected latents.",
    )
    parser.add_argument(
        "-K", "--K", type=int, default=4, help="merge period of the expected latent (expected)."
    )
    parser.add_argument(
        "--execution-model",
        default="exact",
        choices=EXPECTED_MODELS,
        help="execution model of expected: paper (Eq. 4, 7-8), exact (the age chain) or "
        "collapsed (one branch per age).",
    )
    parser.add_argument(
        "--train-actions",
        default=None,
        choices=BELIEFS,
        help="execution belief of the world model in training (default: the method's; "
        "executed: the reported ages, the ablation with expectation only at inference).",
    )
    parser.add_argument(
        "--true-pmf",
        action="store_true",
        help="give the agent the true action-delay pmf instead of its online estimate (Eq. 9).",
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=10,
        help="reports between evaluation episodes (0: never; also after the last chunk).",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=4, help="evaluation episodes per seed."
    )
    parser.add_argument(
        "--preset",
        default=None,
        choices=sorted(PRESETS),
        help="model size: size12m (default for pixels), size1m (default for proprio), debug "
        "(tiny, for a CPU).",
    )
    parser.add_argument(
        "--frames",
        type=int,
        default=None,
        help="environment frames to train for (policy steps x action repeat); default 1M, "
        "4000 with --preset debug.",
    )
    parser.add_argument(
        "--num-envs",
        type=int,
        default=None,
        help="environments stepped together; default 16, 4 with --preset debug.",
    )
    parser.add_argument(
        "--train-ratio",
        type=float,
        default=None,
        help="replayed steps per policy step; default 512 (DreamerV3's for DMC), 32 with "
        "--preset debug.",
    )
    parser.add_argument(
        "--seeds", type=int, default=1, help="independent agents trained in one program (vmap)."
    )
    parser.add_argument("--seed", type=int, default=0, help="PRNG seed of the whole run.")
    parser.add_argument(
        "--precision",
        default=None,
        choices=("float32", "bfloat16"),
        help="compute dtype (parameters stay float32; default: the preset's).",
    )
    parser.add_argument(
        "--report-every",
        type=int,
        default=None,
        help="frames per printed summary line (one jitted chunk; default frames/100, >= 500).",
    )
    parser.add_argument(
        "--logdir",
        default=None,
        help="directory for checkpoints (the last 3, atomic) and the run's config.json; "
        "without it nothing is saved.",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=10,
        help="chunks between checkpoints (also saved at the end and on Ctrl-C / SIGTERM).",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --logdir from its latest checkpoint (same flags required).",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="build and describe everything, then exit."
    )
    return parser


#: Flags that do not change what is computed, so they may differ on --resume.
RUN_ONLY_FLAGS = ("logdir", "resume", "dry_run", "checkpoint_every")


#: Defaults of --frames, --num-envs, --train-ratio: the recipe's, and a few CPU minutes for debug.
RUN_DEFAULTS = {"recipe": (1_000_000, 16, 512.0), "debug": (4000, 4, 32.0)}


def _check_args(args: argparse.Namespace) -> None:
    frames, num_envs, ratio = RUN_DEFAULTS["debug" if args.preset == "debug" else "recipe"]
    args.frames = frames if args.frames is None else args.frames
    args.num_envs = num_envs if args.num_envs is None else args.num_envs
    args.train_ratio = ratio if args.train_ratio is None else args.train_ratio
    for name in ("frames", "num_envs", "seeds", "eval_episodes", "K"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.report_every is not None and args.report_every < 1:
        raise ValueError(f"--report-every must be >= 1, got {args.report_every}")
    if args.eval_every < 0:
        raise ValueError(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {args.checkpoint_every}")
    if args.resume and args.logdir is None:
        raise ValueError("--resume needs --logdir, the directory of the run to continue")


def _replay_budget() -> int | None:
    """Half the accelerator's memory for the replay (None on a CPU or if unknown)."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return None
    stats = device.memory_stats() or {}
    limit = stats.get("bytes_limit")
    return None if limit is None else limit // 2


def _envs(args: argparse.Namespace, delay: DelayConfig, num_envs: int):
    """The batched training (or evaluation) environment of the method."""
    env = envs.make(
        args.task,
        obs=args.obs,
        num_envs=num_envs,
        action_repeat=args.action_repeat,
        physics=args.physics,
    )
    if args.method == "oracle":
        return env, env
    return env, delayed_envs(DelayedEnv(env.env, delay), num_envs)


def build(args: argparse.Namespace, delay: DelayConfig) -> tuple[Loop, dict]:
    """The loop for the parsed arguments and a dict describing the run."""
    env, train_env = _envs(args, delay, args.num_envs)
    name = args.preset or ("size12m" if args.obs == "pixels" else "size1m")
    overrides = {} if args.precision is None else {"compute_dtype": args.precision}
    config = preset(name, **overrides)
    if args.method == "oracle":
        agent = Dreamer(config, env.observation_shape, env.action_size)
    else:
        agent = DelayedDreamer(
            config,
            env.observation_shape,
            env.action_size,
            method=args.method,
            dmax_obs=delay.dmax_obs,
            dmax_action=delay.dmax_action,
            K=args.K,
            model=args.execution_model,
            train_actions=args.train_actions,
            true_pmf=delay.action_delay if args.true_pmf else None,
            pred_steps=max(1, min(delay.dmax_obs, config.batch_length)),
        )
    c = agent.config
    frames_per_env_step = args.num_envs * args.action_repeat
    report = args.report_every or max(500, args.frames // 100)
    # A chunk is whole blocks; blocks are whole env steps (see delayjax.dreamer.loop).
    probe = LoopConfig(num_envs=args.num_envs, train_ratio=args.train_ratio)
    env_steps, _ = block_shape(probe, c.batch_size, c.batch_length)
    blocks = max(1, round(report / (frames_per_env_step * env_steps)))
    total_env_steps = math.ceil(args.frames / frames_per_env_step)
    chunks = max(1, math.ceil(total_env_steps / (blocks * env_steps)))
    capacity = max(chunks * blocks * env_steps, c.batch_length + c.replay_context)
    config = LoopConfig(
        num_envs=args.num_envs,
        train_ratio=args.train_ratio,
        capacity=capacity,
        blocks_per_chunk=blocks,
        max_replay_bytes=_replay_budget(),
        diag_steps=max(1, min(delay.dmax_obs or 8, c.batch_length)),
        diag_micro=min(4, c.batch_size),
    )
    if args.method == "oracle":
        loop = Loop(agent, train_env, config, seeds=args.seeds)
    else:
        loop = DelayedLoop(agent, train_env, config, seeds=args.seeds)
    eval_env = None
    if args.eval_every:
        eval_env = _envs(args, delay, args.eval_episodes)[1]
    eval_steps = env.env.agent_steps_per_episode + delay.dmax_obs + 2
    info = dict(preset=name, env=env, chunks=chunks, eval_env=eval_env, eval_steps=eval_steps)
    return loop, info


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        _check_args(args)
        config = DelayConfig(
            obs_delay=delays.parse(args.obs_delay),
            action_delay=delays.parse(args.action_delay),
            obs_mode=args.delay_mode,
            action_mode=args.delay_mode,
        )
        loop, info = build(args, config)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    env, agent = info["env"], loop.agent
    exact = delays.executed_age_marginal(delays.parse(args.action_delay), "exact")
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
    print(
        f"agent: DreamerV3, method {args.method}{_method_text(args)}, preset {info['preset']}, "
        f"{param_count(params):,} parameters, {c.compute_dtype} compute, batch "
        f"{c.batch_size}x{c.batch_length}, train ratio {args.train_ratio:g} "
        f"({loop.updates} updates per {loop.env_steps} env steps), seeds {args.seeds}."
    )
    print(f"{loop.describe_replay()} per seed.")
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}).")
    frames_per_chunk = loop.policy_steps_per_chunk * args.action_repeat
    print(
        f"plan: {info['chunks']} chunks of {frames_per_chunk:,} frames and "
        f"{loop.updates_per_chunk} updates each."
    )
    if args.dry_run:
        return 0
    return _run(loop, args, info, frames_per_chunk)


def _method_text(args: argparse.Namespace) -> str:
    if args.method == "oracle":
        return " (no delays applied)"
    pmf = "true" if args.true_pmf else "estimated online"
    extra = f"K={args.K}, {args.execution_model} model, " if args.method == "expected" else ""
    train = f", trained with {args.train_actions} actions" if args.train_actions else ""
    return f" ({extra}{pmf} delay pmf{train})"


def run_config(args: argparse.Namespace) -> dict:
    """The flags that define the computation (saved with checkpoints, compared on resume)."""
    return {k: v for k, v in sorted(vars(args).items()) if k not in RUN_ONLY_FLAGS}


class _TerminatedError(Exception):
    """SIGTERM arrived."""


def _on_sigterm(signum, frame):
    raise _TerminatedError()


def _run(loop: Loop, args: argparse.Namespace, info: dict, frames_per_chunk: int) -> int:
    start = time.perf_counter()
    config = run_config(args)
    chunks = info["chunks"]
    checkpoints, first, log = None, 0, None
    if args.logdir is not None:
        logdir = pathlib.Path(args.logdir)
        try:
            checkpoints = Checkpoints(logdir / "checkpoints", create=not args.resume)
        except CheckpointError as err:
            print(f"error: cannot resume: {err}", file=sys.stderr)
            return 2
        print(f"checkpoints: {checkpoints.directory} (every {args.checkpoint_every} chunks).")
        log = logdir / "metrics.jsonl"
        print(f"metrics: {log} (one JSON line per report).")
    if args.resume:
        like = jax.eval_shape(loop.init, jax.random.key(args.seed))
        try:
            state = checkpoints.restore(like, config)
        except CheckpointError as err:
            print(f"error: cannot resume: {err}", file=sys.stderr)
            return 2
        first = checkpoints.latest_step
        print(f"resumed from chunk {first} of {chunks}.")
    else:
        state = loop.init(jax.random.key(args.seed))
        if checkpoints is not None:
            (logdir / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    done = first
    try:
        for i in range(first, chunks):
            new = _chunk(loop, state, args, i, frames_per_chunk, start, info, log)
            if new is None:
                last = checkpoints.latest_step if checkpoints is not None else None
                where = f"last good checkpoint: chunk {last}" if last else "no checkpoint saved"
                print(f"{where} ({args.logdir or 'no --logdir'}).", file=sys.stderr)
                return 1
            state, done = new, i + 1
            if checkpoints is not None and (done % args.checkpoint_every == 0 or done == chunks):
                checkpoints.save(done, state, config)
    except (KeyboardInterrupt, _TerminatedError):
        saved = checkpoints is not None and checkpoints.latest_step == done
        if checkpoints is not None and done > first and not saved and _alive(state):
            checkpoints.save(done, state, config)
            print(f"interrupted: saved chunk {done} to {checkpoints.directory}.", file=sys.stderr)
        else:
            print("interrupted.", file=sys.stderr)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    print(f"done: {chunks * frames_per_chunk:,} frames in {time.perf_counter() - start:.1f}s.")
    return 0


def _chunk(loop: Loop, state, args, i: int, frames_per_chunk: int, start: float, info, log):
    """One chunk, its diagnostics and summary line (and JSON line in ``log``); returns the new
    state, or ``None`` on a NaN loss."""
    t0 = time.perf_counter()
    new, m = loop.chunk(state)
    m = jax.device_get(m)
    dt = time.perf_counter() - t0
    key = jax.random.fold_in(jax.random.key(args.seed + 1), i)
    diag = {}
    if np.min(m["updates_done"]) > 0:
        diag = jax.device_get(loop.diagnose(new, key))
    last = i + 1 == info["chunks"]
    evaluation = None
    if info["eval_env"] is not None and ((i + 1) % args.eval_every == 0 or last):
        ret = loop.evaluate(new, info["eval_env"], jax.random.fold_in(key, 1), info["eval_steps"])
        evaluation = np.asarray(jax.device_get(ret), np.float64)
    episodes = np.asarray(m["episodes"], np.float64)
    ret = np.asarray(m["return_sum"], np.float64) / np.maximum(episodes, 1)
    ret_text = f"{ret.mean():8.1f}" if episodes.min() > 0 else "       -"
    bad = sorted(k for k, v in m.items() if k.endswith("loss") and not np.isfinite(v).all())
    if bad:
        print(f"error: non-finite {', '.join(bad)} in chunk {i + 1}; stopping.", file=sys.stderr)
        return None
    frames = (i + 1) * frames_per_chunk
    if log is not None:
        row = dict(
            frames=frames,
            elapsed_s=time.perf_counter() - start,
            train_return=ret.tolist() if episodes.min() > 0 else None,
            **{k: np.asarray(v).tolist() for k, v in {**m, **diag}.items()},
        )
        if evaluation is not None:
            row["eval_return"] = evaluation.mean(-1).tolist()
        with log.open("a") as f:
            f.write(json.dumps(row) + "\n")
    extra = ""
    if diag:
        extra += (
            f"  kl1 {np.mean(diag['pred_kl_1']):6.3f}  kl{loop.config.diag_steps} "
            f"{np.mean(diag['pred_kl_d']):6.3f}  gvar {np.mean(diag['grad_var']):9.3g}"
        )
    if evaluation is not None:
        extra += f"  eval {evaluation.mean():8.1f}"
    print(
        f"frames {frames:>9,}  return {ret_text}  "
        f"updates {int(np.asarray(m['updates_done']).mean()):>5}  "
        f"fps {frames_per_chunk * args.seeds / dt:8.1f}  "
        f"loss {np.asarray(m['loss']).mean():9.3f}  dyn {np.asarray(m['dyn_loss']).mean():6.3f}  "
        f"rec {np.asarray(m['rec_loss']).mean():8.3f}  "
        f"elapsed {time.perf_counter() - start:7.1f}s{extra}",
        flush=True,
    )
    return new


def _alive(state) -> bool:
    """False once ``loop.chunk`` has consumed (donated) the state's buffers."""
    return not any(getattr(x, "is_deleted", lambda: False)() for x in jax.tree.leaves(state))


if __name__ == "__main__":
    sys.exit(main())
