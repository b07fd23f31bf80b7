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
import dataclasses
import json
import math
import os
import pathlib
import signal
import sys
import time

import jax
import numpy as np

from delayjax import __version__, delays, envs
from delayjax.baselines import (
    DCAC,
    DTRPO,
    MemorylessSAC,
    ModelFreeLoop,
    OnPolicyLoop,
    SACConfig,
    TRPOConfig,
)
from delayjax.checkpoint import CheckpointError, Checkpoints, config_diff
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.dreamer import PRESETS, Dreamer, Loop, LoopConfig, block_shape, param_count, preset
from delayjax.dreamer.beliefs import BELIEFS
from delayjax.dreamer.delayed import METHODS as DELAYED_METHODS
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.delayed_loop import DelayedLoop, delayed_envs
from delayjax.envs import TASKS
from delayjax.expected import EXPECTED_MODELS
from experiments import schema
from experiments.progress import Progress
from experiments.tensorboard import EventWriter

#: The paper's model-free baselines (``delayjax.baselines``).
MODEL_FREE = ("memoryless", "dcac", "dtrpo")
METHODS = ("oracle", *MODEL_FREE, *DELAYED_METHODS)  # the order of Table 1's rows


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
        default="expected",
        choices=METHODS,
        help="expected (default): the paper's expected latents; oracle: DreamerV3 without "
        "delays; dreamer: DreamerV3 on the delayed task; extended: plus the last dmax_o + dmax_a "
        "actions; latent: imagines the current state along the most likely execution path; "
        "model-free baselines: memoryless (SAC on the latest observation), dcac (delay-"
        "correcting actor-critic), dtrpo (TRPO on a learned belief, on-policy).",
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
        help="reports between evaluations (0: never; also after the last report).",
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
        "2000 with --preset debug.",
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
        help="frames per summary line, metrics row and diagnostics (default frames/100, >= 500; "
        "the progress bar moves about ten times per report).",
    )
    parser.add_argument(
        "--logdir",
        default=None,
        help="run directory: config.json, metrics.jsonl, TensorBoard events and checkpoints/; "
        "without it nothing is saved.",
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        default=None,
        help="continue the run in DIR from its latest checkpoint, with its saved flags (flags "
        "given here must match them, except the run-only ones: evaluation, checkpoint and "
        "progress settings).",
    )
    parser.add_argument(
        "--checkpoint-every",
        type=int,
        default=10,
        help="reports between checkpoints (also saved at the end and on Ctrl-C / SIGTERM).",
    )
    parser.add_argument(
        "--keep-checkpoints", type=int, default=3, help="checkpoints kept (the latest ones)."
    )
    parser.add_argument(
        "--checkpoint-replay",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="store the replay buffer in checkpoints (large; without it a resumed run refills "
        "an empty replay and is no longer bit-identical to a straight one).",
    )
    parser.add_argument(
        "--progress",
        default="auto",
        choices=("auto", "on", "off"),
        help="progress bar on stderr (auto: when stderr is a terminal).",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="build and describe everything, then exit."
    )
    return parser


#: Flags that do not change the training computation, so they may differ on --resume
#: (evaluation draws its own keys).
RUN_ONLY_FLAGS = (
    "eval_every",
    "eval_episodes",
    "logdir",
    "resume",
    "dry_run",
    "checkpoint_every",
    "keep_checkpoints",
    "checkpoint_replay",
    "progress",
)

#: Defaults of --frames, --num-envs, --train-ratio: the recipe's, and a few CPU minutes for debug.
RUN_DEFAULTS = {"recipe": (1_000_000, 16, 512.0), "debug": (2000, 4, 32.0)}

#: Jitted chunks (progress-bar updates) per report, at most.
TICKS_PER_REPORT = 10


def _check_args(args: argparse.Namespace) -> None:
    frames, num_envs, ratio = RUN_DEFAULTS["debug" if args.preset == "debug" else "recipe"]
    if args.method in MODEL_FREE:
        if args.precision == "bfloat16":
            raise ValueError("the model-free baselines compute in float32; drop --precision")
        if args.method == "dtrpo" and args.train_ratio is not None:
            raise ValueError("dtrpo is on-policy (one update per rollout); drop --train-ratio")
        ratio = 1.0  # dtrpo: unused
        if args.method != "dtrpo":  # SAC: an update per policy step
            ratio = float(_sac_batch_size(args))
    args.frames = frames if args.frames is None else args.frames
    args.num_envs = num_envs if args.num_envs is None else args.num_envs
    args.train_ratio = ratio if args.train_ratio is None else args.train_ratio
    for name in ("frames", "num_envs", "seeds", "eval_episodes", "K", "keep_checkpoints"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.report_every is not None and args.report_every < 1:
        raise ValueError(f"--report-every must be >= 1, got {args.report_every}")
    if args.eval_every < 0:
        raise ValueError(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {args.checkpoint_every}")


def _given_flags(argv: list[str] | None) -> set[str]:
    """Destinations of the flags that ``argv`` sets explicitly."""
    unset = object()  # not a string: argparse leaves it alone
    parser = build_parser()
    parser.set_defaults(**dict.fromkeys(vars(parser.parse_args([])), unset))
    return {k for k, v in vars(parser.parse_args(argv)).items() if v is not unset}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    """The checked flags. With ``--resume DIR``: the run's saved flags (``DIR/config.json``),
    run-only flags as given; a computational flag given with another value is an error naming
    it. Raises ``ValueError``; argparse exits on unknown flags or choices."""
    args = build_parser().parse_args(argv)
    if args.resume is None:
        _check_args(args)
        return args
    run = pathlib.Path(args.resume)
    if args.logdir is not None and pathlib.Path(args.logdir).resolve() != run.resolve():
        raise ValueError(
            f"--logdir {args.logdir} and --resume {args.resume} name different runs; "
            "give only --resume DIR"
        )
    path = run / "config.json"
    if not path.is_file():
        raise CheckpointError(f"cannot resume: {path} does not exist (is {run} a run directory?)")
    try:
        saved = run_config(argparse.Namespace(**json.loads(path.read_text())["flags"]))
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"cannot resume: {path} is not a run config ({err})") from err
    given = _given_flags(argv)
    merged = {**vars(args), **saved}
    merged.update({k: getattr(args, k) for k in given if k not in RUN_ONLY_FLAGS})
    resumed = argparse.Namespace(**merged)
    resumed.logdir = args.resume
    _check_args(resumed)
    diff = config_diff(saved, run_config(resumed))
    if diff:
        raise ValueError(
            f"--resume {args.resume}: flags differ from the run's (saved -> given): "
            + "; ".join(diff)
        )
    return resumed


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


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a run is cut: ``chunks`` jitted chunks of ``blocks_per_chunk`` blocks, a report
    (summary line, metrics row, diagnostics) every ``chunks_per_report`` chunks and after the
    last; the progress bar moves every chunk."""

    chunks: int
    chunks_per_report: int
    blocks_per_chunk: int
    frames_per_chunk: int

    @property
    def frames(self) -> int:
        return self.chunks * self.frames_per_chunk

    @property
    def reports(self) -> int:
        return math.ceil(self.chunks / self.chunks_per_report)

    def is_report(self, chunk: int) -> bool:
        """Whether a report follows chunk ``chunk`` (0-based)."""
        return (chunk + 1) % self.chunks_per_report == 0 or chunk + 1 == self.chunks


def make_plan(args: argparse.Namespace, env_steps_per_block: int) -> Plan:
    """The :class:`Plan` of ``--frames`` and ``--report-every`` (whole blocks of whole env
    steps, see ``delayjax.dreamer.loop``)."""
    frames_per_env_step = args.num_envs * args.action_repeat
    report = args.report_every or max(500, args.frames // 100)
    frames_per_block = frames_per_env_step * env_steps_per_block
    blocks_per_report = max(1, round(report / frames_per_block))
    blocks = math.ceil(blocks_per_report / min(TICKS_PER_REPORT, blocks_per_report))
    chunks = max(1, math.ceil(args.frames / (blocks * frames_per_block)))
    return Plan(
        chunks=chunks,
        chunks_per_report=math.ceil(blocks_per_report / blocks),
        blocks_per_chunk=blocks,
        frames_per_chunk=blocks * frames_per_block,
    )


def sac_config(args: argparse.Namespace, delay: DelayConfig) -> SACConfig:
    """The model-free baselines' settings: DrQ's networks (1024 hidden units) from pixels,
    rlrd's (256) from proprio, tiny ones for ``--preset debug``; DCAC's windows span the
    action buffer (``n = dmax_o + dmax_a``, beyond which ``n*`` cannot reach)."""
    window = delay.buffer_size + 1 if args.method == "dcac" else 2
    batch = _sac_batch_size(args)
    if args.preset == "debug":
        return SACConfig(batch_size=batch, window=window, hidden=(32, 32), features=16, depth=8)
    hidden = (1024, 1024) if args.obs == "pixels" else (256, 256)
    return SACConfig(batch_size=batch, window=window, hidden=hidden)


def _sac_batch_size(args: argparse.Namespace) -> int:
    if args.preset == "debug":
        return 16
    return 128 if args.method == "dcac" else 256  # rlrd's DCAC batch; SAC's


def trpo_config(args: argparse.Namespace) -> TRPOConfig:
    """D-TRPO's settings (the paper code's), tiny ones for ``--preset debug``."""
    if args.preset == "debug":
        small = dict(hidden=(32, 32), features=16, depth=8, belief_width=16, flow_blocks=2)
        return TRPOConfig(rollout=32, value_steps=5, belief_steps=5, **small)
    return TRPOConfig()


def _agent(args: argparse.Namespace, delay: DelayConfig, env) -> tuple[object, str]:
    """The agent of ``args.method`` and its preset's name."""
    if args.method in MODEL_FREE:
        name = "debug" if args.preset == "debug" else "default"
        shapes = (env.observation_shape, env.action_size)
        if args.method == "memoryless":
            return MemorylessSAC(sac_config(args, delay), *shapes), name
        dmax = (delay.dmax_obs, delay.dmax_action)
        if args.method == "dcac":
            return DCAC(sac_config(args, delay), *shapes, *dmax), name
        return DTRPO(trpo_config(args), *shapes, *dmax), name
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
    return agent, name


def build(args: argparse.Namespace, delay: DelayConfig) -> tuple[Loop, dict]:
    """The loop for the parsed arguments and a dict describing the run."""
    env, train_env = _envs(args, delay, args.num_envs)
    agent, name = _agent(args, delay, env)
    c = agent.config
    if args.method == "dtrpo":  # on-policy: a block is one rollout
        env_steps = c.rollout
    else:
        probe = LoopConfig(num_envs=args.num_envs, train_ratio=args.train_ratio)
        env_steps, _ = block_shape(probe, c.batch_size, c.batch_length)
    plan = make_plan(args, env_steps)
    capacity = max(
        plan.chunks * plan.blocks_per_chunk * env_steps, c.batch_length + c.replay_context
    )
    config = LoopConfig(
        num_envs=args.num_envs,
        train_ratio=args.train_ratio,
        capacity=capacity,
        blocks_per_chunk=plan.blocks_per_chunk,
        max_replay_bytes=_replay_budget(),
        diag_steps=max(1, min(delay.dmax_obs or 8, c.batch_length)),
        diag_micro=max(2, min(4, c.batch_size)),
    )
    if args.method == "oracle":
        loop = Loop(agent, train_env, config, seeds=args.seeds)
    elif args.method == "dtrpo":
        loop = OnPolicyLoop(agent, train_env, config, seeds=args.seeds)
    elif args.method in MODEL_FREE:
        loop = ModelFreeLoop(agent, train_env, config, seeds=args.seeds)
    else:
        loop = DelayedLoop(agent, train_env, config, seeds=args.seeds)
    eval_env = None
    if args.eval_every:
        eval_env = _envs(args, delay, args.eval_episodes)[1]
    eval_steps = env.env.agent_steps_per_episode + delay.dmax_obs + 2
    info = dict(preset=name, env=env, plan=plan, eval_env=eval_env, eval_steps=eval_steps)
    return loop, info


def delay_config(args: argparse.Namespace) -> DelayConfig:
    return DelayConfig(
        obs_delay=delays.parse(args.obs_delay),
        action_delay=delays.parse(args.action_delay),
        obs_mode=args.delay_mode,
        action_mode=args.delay_mode,
    )


def main(argv: list[str] | None = None) -> int:
    try:
        args = parse_args(argv)
        config = delay_config(args)
        loop, info = build(args, config)
    except ValueError as err:  # CheckpointError included
        print(f"error: {err}", file=sys.stderr)
        return 2
    env, agent, plan = info["env"], loop.agent, info["plan"]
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
    family = "model-free" if args.method in MODEL_FREE else "DreamerV3"
    print(
        f"agent: {family}, method {args.method}{_method_text(args)}, preset {info['preset']}, "
        f"{param_count(params):,} parameters, {getattr(c, 'compute_dtype', 'float32')} "
        f"compute, batch {_batch_text(c)}, {_ratio_text(args, loop)}, seeds {args.seeds}."
    )
    print(f"{loop.describe_replay()} per seed.")
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}).")
    print(
        f"plan: {plan.frames:,} frames in {plan.reports} reports of "
        f"{plan.chunks_per_report * plan.frames_per_chunk:,} frames and "
        f"{plan.chunks_per_report * loop.updates_per_chunk} updates "
        f"({plan.chunks} chunks of {plan.frames_per_chunk:,} frames)."
    )
    if args.dry_run:
        return 0
    try:
        return _run(loop, args, info, argv)
    except KeyboardInterrupt:  # before the run's own handlers were installed
        print("interrupted.", file=sys.stderr)
        return 130


def _ratio_text(args: argparse.Namespace, loop) -> str:
    per = f"{loop.updates} updates per {loop.env_steps} env steps"
    return per if args.method == "dtrpo" else f"train ratio {args.train_ratio:g} ({per})"


def _batch_text(c) -> str:
    if isinstance(c, TRPOConfig):
        return f"on-policy rollouts of {c.rollout} steps"
    if isinstance(c, SACConfig):
        return f"{c.batch_size} windows of {c.window} steps"
    return f"{c.batch_size}x{c.batch_length}"


def _method_text(args: argparse.Namespace) -> str:
    if args.method == "oracle":
        return " (no delays applied)"
    if args.method in MODEL_FREE:
        family = "TRPO on a belief" if args.method == "dtrpo" else "SAC"
        pixels = ", DrQ encoder from pixels" if args.obs == "pixels" else ""
        return f" ({family}{pixels})"
    pmf = "true" if args.true_pmf else "estimated online"
    extra = f"K={args.K}, {args.execution_model} model, " if args.method == "expected" else ""
    train = f", trained with {args.train_actions} actions" if args.train_actions else ""
    return f" ({extra}{pmf} delay pmf{train})"


def run_config(args: argparse.Namespace) -> dict:
    """The flags that define the computation (saved with checkpoints, compared on resume)."""
    return {k: v for k, v in sorted(vars(args).items()) if k not in RUN_ONLY_FLAGS}


def full_config(args: argparse.Namespace, loop: Loop, argv: list[str] | None) -> dict:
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


class _StopRequest:
    """SIGINT / SIGTERM handlers that ask the run to stop after the current chunk (whose
    input state XLA may already have consumed), so the state that chunk returns is saved; a
    second signal aborts at once (``KeyboardInterrupt``)."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> _StopRequest:
        self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


#: Chunk metrics that are sums over the chunk (the others are means over its updates).
_SUMS = ("episodes", "return_sum", "length_sum")


class Interval:
    """Host-side totals of the chunks of one report (per-seed arrays ``[S]``)."""

    def __init__(self) -> None:
        self.sums: dict[str, np.ndarray] = {}
        self.weighted: dict[str, np.ndarray] = {}
        self.updates = None
        self.frames = 0
        self.seconds = 0.0

    def add(self, metrics: dict, frames: int, seconds: float) -> None:
        m = {k: np.atleast_1d(np.asarray(v, np.float64)) for k, v in metrics.items()}
        count = m.pop("updates_done")
        self.updates = count if self.updates is None else self.updates + count
        for k, v in m.items():
            table, v = (self.sums, v) if k in _SUMS else (self.weighted, v * count)
            table[k] = v if k not in table else table[k] + v
        self.frames += frames
        self.seconds += seconds

    def means(self) -> dict[str, np.ndarray]:
        """Training metrics: means over the interval's updates (none before training)."""
        if self.updates is None or np.max(self.updates) == 0:
            return {}
        n = np.maximum(self.updates, 1.0)
        return {k: v / n for k, v in self.weighted.items()}

    def to_json(self) -> dict:
        """The totals as JSON (saved with a checkpoint taken in the middle of a report)."""
        listed = lambda d: {k: np.asarray(v).tolist() for k, v in d.items()}  # noqa: E731
        updates = None if self.updates is None else np.asarray(self.updates).tolist()
        return dict(sums=listed(self.sums), weighted=listed(self.weighted), updates=updates,
                    frames=self.frames, seconds=self.seconds)  # fmt: skip

    @classmethod
    def from_json(cls, data: dict | None) -> Interval:
        out = cls()
        if data:
            out.sums = {k: np.asarray(v, np.float64) for k, v in data["sums"].items()}
            out.weighted = {k: np.asarray(v, np.float64) for k, v in data["weighted"].items()}
            if data["updates"] is not None:
                out.updates = np.asarray(data["updates"], np.float64)
            out.frames, out.seconds = data["frames"], data["seconds"]
        return out


def report_row(
    interval: Interval,
    frames: int,
    updates: int,
    elapsed: float,
    seeds: int,
    diag: dict,
    evaluation: np.ndarray | None,
) -> dict:
    """The ``metrics.jsonl`` row of a report (``experiments.schema``)."""
    episodes = interval.sums["episodes"]
    per_seed = lambda x: [float(v) for v in np.broadcast_to(np.asarray(x), (seeds,))]  # noqa: E731
    row = dict(
        schema=schema.SCHEMA_VERSION,
        frames=int(frames),
        updates=int(updates),
        elapsed_s=float(elapsed),
        fps=interval.frames * seeds / max(interval.seconds, 1e-9),
        ups=float(np.mean(interval.updates)) / max(interval.seconds, 1e-9),
        train_return=(
            per_seed(interval.sums["return_sum"] / episodes) if episodes.min() > 0 else None
        ),
        episodes=per_seed(episodes),
        updates_done=per_seed(interval.updates),
    )
    row.update({k: per_seed(v) for k, v in sorted(interval.means().items())})
    row.update({k: per_seed(v) for k, v in sorted(diag.items())})
    if evaluation is not None:
        row["eval_return"] = per_seed(np.asarray(evaluation, np.float64).mean(-1))
    return row


#: TensorBoard tag groups of the per-seed fields (the rest go under ``train/``).
_TB_GROUPS = {
    "return": ("train_return", "eval_return", "episodes"),
    "dynamics": ("dyn_loss", "rep_loss", "kl", "pred_kl_1", "pred_kl_d", "pred_h_1", "pred_h_d"),
    "gradients": ("grad_var", "grad_norm"),
}


def tensorboard_scalars(row: dict) -> dict[str, float]:
    """``group/field`` -> mean over seeds, for the numeric fields of a metrics row."""
    group = {k: g for g, keys in _TB_GROUPS.items() for k in keys}
    out = {"speed/fps": row["fps"], "speed/ups": row["ups"]}
    for k, v in row.items():
        if isinstance(v, list):
            out[f"{group.get(k, 'train')}/{k}"] = float(np.mean(v))
    return out


def summary_line(row: dict, diag_steps: int) -> str:
    mean = lambda k: float(np.mean(row[k]))  # noqa: E731
    ret = "       -" if row["train_return"] is None else f"{mean('train_return'):8.1f}"
    losses = "loss         -  dyn      -  rec        -"
    if "dyn_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  dyn {mean('dyn_loss'):6.3f}  rec {mean('rec_loss'):8.3f}"
        )
    elif "critic_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  critic {mean('critic_loss'):8.3f}  "
            f"alpha {mean('alpha'):7.4f}"
        )
    elif "belief_loss" in row:
        losses = (
            f"loss {mean('loss'):9.3f}  value {mean('value_loss'):8.3f}  "
            f"belief {mean('belief_loss'):8.3f}"
        )
    text = (
        f"frames {row['frames']:>9,}  return {ret}  updates {row['updates']:>6}  "
        f"fps {row['fps']:7.1f}  upd/s {row['ups']:6.2f}  {losses}  "
        f"elapsed {row['elapsed_s']:7.1f}s"
    )
    if "grad_var" in row:
        text += (
            f"  kl1 {mean('pred_kl_1'):6.3f}  kl{diag_steps} {mean('pred_kl_d'):6.3f}  "
            f"gvar {mean('grad_var'):9.3g}"
        )
    if "eval_return" in row:
        text += f"  eval {mean('eval_return'):8.1f}"
    return text


#: The loss the progress bar shows beside the total: DreamerV3's dynamics loss, else the
#: critic's (SAC agents) or the belief's (D-TRPO).
_SHOWN_LOSSES = ("dyn", "critic", "belief")


def _non_finite(metrics: dict) -> list[str]:
    """``"name (seeds [..])"`` for every loss that is NaN or infinite."""
    bad = []
    for k, v in sorted(metrics.items()):
        v = np.atleast_1d(np.asarray(v))
        if k.endswith("loss") and not np.isfinite(v).all():
            bad.append(f"{k} (seeds {np.flatnonzero(~np.isfinite(v)).tolist()})")
    return bad


class _Run:
    """The files of a run directory: a fresh run refuses a directory that has checkpoints and
    clears the logs of one that has none; a resumed run drops the rows after its checkpoint and
    rewrites the TensorBoard events from the rows kept."""

    def __init__(self, args: argparse.Namespace, plan: Plan) -> None:
        self.dir = pathlib.Path(args.logdir)
        fresh = args.resume is None
        self.checkpoints = Checkpoints(
            self.dir / "checkpoints", keep=args.keep_checkpoints, create=fresh
        )
        step = self.checkpoints.latest_step
        if fresh and step is not None:
            self.checkpoints.close()
            raise CheckpointError(
                f"{self.dir} already holds a run (checkpoint at frame "
                f"{step * plan.frames_per_chunk:,}): continue it with --resume {self.dir}, "
                "or give another --logdir"
            )
        self.metrics = self.dir / "metrics.jsonl"
        self.plan = plan
        self.tb = None
        if fresh:
            for old in [self.metrics, self.dir / "done", *self.dir.glob("events.out.tfevents.*")]:
                old.unlink(missing_ok=True)

    def last_good(self) -> str:
        step = self.checkpoints.latest_step
        if step is None:
            return f"no checkpoint saved yet in {self.checkpoints.directory}"
        return (
            f"last good checkpoint: {self.checkpoints.directory / str(step)} "
            f"(frame {step * self.plan.frames_per_chunk:,})"
        )

    def rewind(self, frames: int) -> None:
        """Keeps the rows up to ``frames`` (a torn last line is dropped), atomically, and
        writes the TensorBoard events again from them."""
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

    def close(self) -> None:
        if self.tb is not None:
            self.tb.close()
        self.checkpoints.close()


def _save(run: _Run, done: int, state, args: argparse.Namespace, plan: Plan, interval) -> None:
    saved = state if args.checkpoint_replay else state.replace(replay=None)
    meta = dict(
        frames=done * plan.frames_per_chunk,
        replay=bool(args.checkpoint_replay),
        interval=None if plan.is_report(done - 1) else interval.to_json(),
    )
    run.checkpoints.save(done, saved, run_config(args), meta=meta)


def restore(checkpoints: Checkpoints, loop: Loop, config: dict | None = None):
    """``(state, chunk, exact, meta)`` of the latest checkpoint, checked against ``config`` if
    given; with an empty replay (``exact`` false) if it was saved without one."""
    step = checkpoints.latest_step
    if step is None:
        raise CheckpointError(f"no checkpoint in {checkpoints.directory}")
    meta = checkpoints.meta(step)
    like = jax.eval_shape(loop.init, jax.random.key(0))
    if meta.get("replay", True):
        return checkpoints.restore(like, config), step, True, meta
    state = checkpoints.restore(like.replace(replay=None), config)
    return state.replace(replay=loop.empty_replay()), step, False, meta


def _run(loop: Loop, args: argparse.Namespace, info: dict, argv: list[str] | None) -> int:
    start = time.perf_counter()
    plan: Plan = info["plan"]
    run = None
    if args.logdir is not None:
        try:
            run = _Run(args, plan)
        except CheckpointError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        what = "with" if args.checkpoint_replay else "without"
        print(
            f"run directory: {run.dir} (config.json, metrics.jsonl, TensorBoard events; "
            f"checkpoints/ every {args.checkpoint_every} reports, last {args.keep_checkpoints} "
            f"kept, {what} the replay)."
        )
    first, interval = 0, Interval()
    if args.resume is not None:
        try:
            state, first, exact, meta = restore(run.checkpoints, loop, run_config(args))
        except CheckpointError as err:
            print(f"error: cannot resume: {err}", file=sys.stderr)
            return 2
        run.rewind(first * plan.frames_per_chunk)
        interval = Interval.from_json(meta.get("interval"))
        note = "" if exact else " with an empty replay (saved without it; not bit-identical)"
        print(f"resumed from frame {first * plan.frames_per_chunk:,}{note}.")
    else:
        state = loop.init(jax.random.key(args.seed))
        if run is not None:
            config = full_config(args, loop, argv)
            (run.dir / "config.json").write_text(json.dumps(config, indent=1) + "\n")
    on = {"on": True, "off": False}.get(args.progress)
    bar = Progress(plan.frames, enabled=on)
    bar.print(f"compiling and running the first chunk ({plan.frames_per_chunk:,} frames)...")
    done, code = first, 0
    latest: dict[str, float] = {}
    try:
        with _StopRequest() as stop:
            for i in range(first, plan.chunks):
                t0 = time.perf_counter()
                new, m = loop.chunk(state)
                m = jax.device_get(m)
                frames = (i + 1) * plan.frames_per_chunk
                updates = int(np.max(jax.device_get(new.train.updates)))
                bad = _non_finite(m)
                if bad:
                    where = run.last_good() if run is not None else "no --logdir, nothing saved"
                    bar.close()
                    print(
                        f"error: non-finite {', '.join(bad)} in the chunk ending at frame "
                        f"{frames:,} (update {updates:,}); stopping. {where}.",
                        file=sys.stderr,
                    )
                    return 1
                state, done = new, i + 1
                interval.add(m, plan.frames_per_chunk, time.perf_counter() - t0)
                if np.min(m["updates_done"]) > 0:
                    latest["loss"] = float(np.mean(m["loss"]))
                    name = next(k for k in _SHOWN_LOSSES if f"{k}_loss" in m)
                    latest[name] = float(np.mean(m[f"{name}_loss"]))
                if plan.is_report(i):
                    row = _report(loop, state, args, info, i, interval, frames, updates, start)
                    interval = Interval()
                    if row["train_return"] is not None:
                        latest["return"] = float(np.mean(row["train_return"]))
                    bar.print(summary_line(row, loop.config.diag_steps))
                    if run is not None:
                        run.log(row)
                        reports = math.ceil(done / plan.chunks_per_report)
                        if reports % args.checkpoint_every == 0 or done == plan.chunks:
                            _save(run, done, state, args, plan, interval)
                shown = {k: latest[k] for k in ("return", "loss", *_SHOWN_LOSSES) if k in latest}
                bar.update(frames, updates, shown)
                if stop.requested and done < plan.chunks:
                    code = 130
                    break
        if code == 130:
            bar.close()
            if run is None:
                print("interrupted (no --logdir: nothing saved).", file=sys.stderr)
            else:
                if run.checkpoints.latest_step != done:
                    _save(run, done, state, args, plan, interval)
                print(
                    f"interrupted: saved frame {done * plan.frames_per_chunk:,} to "
                    f"{run.checkpoints.directory}; continue with --resume {run.dir}.",
                    file=sys.stderr,
                )
    except KeyboardInterrupt:  # a second signal: stop now, without saving
        bar.close()
        where = run.last_good() if run is not None else "nothing saved"
        print(f"interrupted twice: stopped without saving; {where}.", file=sys.stderr)
        code = 130
    finally:
        bar.close()
        if run is not None:
            run.close()
    if code == 0:
        if run is not None:
            (run.dir / "done").write_text("")
        print(f"done: {plan.frames:,} frames in {time.perf_counter() - start:.1f}s.")
    return code


def _report(loop, state, args, info, i, interval, frames, updates, start) -> dict:
    """Diagnostics (once training started), evaluation when due, and the metrics row."""
    plan: Plan = info["plan"]
    key = jax.random.fold_in(jax.random.key(args.seed + 1), i)
    diag = {}
    if updates > 0:
        diag = jax.device_get(loop.diagnose(state, key))
    evaluation = None
    report = math.ceil((i + 1) / plan.chunks_per_report)
    last = i + 1 == plan.chunks
    if info["eval_env"] is not None and (report % args.eval_every == 0 or last):
        ret = loop.evaluate(state, info["eval_env"], jax.random.fold_in(key, 1), info["eval_steps"])
        evaluation = np.asarray(jax.device_get(ret), np.float64)
    elapsed = time.perf_counter() - start
    return report_row(interval, frames, updates, elapsed, args.seeds, diag, evaluation)


if __name__ == "__main__":
    sys.exit(main())
