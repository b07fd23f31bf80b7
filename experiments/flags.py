"""The flags of ``experiments.train``: parser, checks and resume, without importing JAX.

Everything a bad command line can be refused for (an unknown choice, a number out of range, a
malformed delay law, a run directory that cannot be resumed) is checked here, in well under a
second, before JAX, MuJoCo and flax are imported (about 3 s on two CPU cores; the library's own
checks, such as whether a train ratio can be realised by whole blocks, still run after that).
The methods and the delay-aware agent's options come from the library's own records
(:mod:`delayjax.methods`, :mod:`delayjax.options`, which import no JAX); the other choices are
still copied as literals so that this module imports nothing heavy, and ``tests/test_cli.py``
keeps each equal to its source.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import os
import pathlib

from delayjax import methods
from delayjax.delay_specs import SPEC_FORMS, read_spec
from delayjax.options import (
    BELIEFS,
    EXPECTED_MODELS,
    EXPECTED_STATES,
    MAX_ACTION_REPEAT,
    OBS,
    PHYSICS,
    PRIORS,
    TASKS,
)
from delayjax.options import PRESET_NAMES as PRESETS
from experiments import layout
from experiments.spec import RunSpec

#: The methods in the order of Table 1's rows (``delayjax.methods``).
METHODS = methods.NAMES
#: Flags that do not change the training computation, so they may differ on --resume
#: (evaluation draws its own keys).
RUN_ONLY_FLAGS = (
    "eval_every", "eval_episodes", "random_baseline", "logdir", "no_logdir", "resume",
    "from_step", "dry_run", "checkpoint_every", "keep_checkpoints", "checkpoint_replay",
    "progress", "compilation_cache", "verbose",
)  # fmt: skip

#: Defaults of --frames, --num-envs, --train-ratio: the recipe's, and a few CPU minutes for debug.
RUN_DEFAULTS = {"recipe": (1_000_000, 16, 512.0), "debug": (2000, 4, 32.0)}

#: Where run directories go by default (``runs/<task>-<method>-<date>-<time>``).
RUNS_ROOT = "runs"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description="Train a world-model agent on a DeepMind Control task with random delays.",
    )
    parser.add_argument("--task", default="finger_spin", choices=TASKS, help="DMC task to solve.")
    parser.add_argument(
        "--obs-delay",
        default="uniform:8",
        help=f"observation delay law, in agent steps ({SPEC_FORMS}).",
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
    parser.add_argument("--obs", default="pixels", choices=OBS, help="64x64 RGB pixels or proprio.")
    parser.add_argument(
        "--physics",
        default=None,
        choices=PHYSICS,
        help="MJX solver settings (default: per domain, see docs/decisions).",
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
        help="execution model of expected (and of latent's most likely path): exact (default; "
        "this project's extension, not the paper's: the exact Markov chain of the executed "
        "action's age, the true law under per-message delays), paper (the paper's Eq. 7-8 as "
        "published) or collapsed (the exact chain, one merged state per age).",
    )
    parser.add_argument(
        "--prior",
        default="closed_loop",
        choices=PRIORS,
        help="KL prior of expected in training: closed_loop (default; this project's: every "
        "branch of the delay tree also observes each step), open_loop (the paper's Sec. 4.4 as "
        "written: from the block-start posterior the branches imagine with the prior for K "
        "steps and the level-wise expectation is the prior; z-bar the prior mixture) or "
        "open_loop_eq3 (the same with z-bar = p(z | h-bar), Eq. 3).",
    )
    parser.add_argument(
        "--expected-state",
        default="mean",
        choices=EXPECTED_STATES,
        help="z of the expected latent that the actor and GRU see at inference (expected): "
        "mean (default: the merged law, probability vectors) or sample (a one-hot sample of "
        "it, straight-through, like every training input).",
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
        "--remat",
        action="store_true",
        help="expected: recompute the delay tree's branches in the backward pass instead of "
        "keeping them (jax.checkpoint; same update, less memory, a second forward pass).",
    )
    parser.add_argument(
        "--eval-every",
        type=int,
        default=10,
        help="reports between evaluations (0: never, and no random-policy baseline; also after "
        "the last report).",
    )
    parser.add_argument(
        "--eval-episodes", type=int, default=4, help="evaluation episodes per seed."
    )
    parser.add_argument(
        "--random-baseline",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="measure a uniformly random policy's return at the start (--eval-episodes "
        "episodes, one more compiled program) for the closing score line.",
    )
    parser.add_argument(
        "--preset",
        default=None,
        choices=PRESETS,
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
        "--seeds", type=int, default=1, help="independent agents in one program, over the devices."
    )
    parser.add_argument(
        "--data-parallel",
        type=int,
        default=1,
        metavar="N",
        help="split each agent's envs, replay and batch over N devices; the replay samples in "
        "N env groups (N divides --num-envs and the batch), the same on fewer devices.",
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
        help="run directory: config.json, metrics.jsonl, TensorBoard events and checkpoints/ "
        f"(default: a new {RUNS_ROOT}/<task>-<method>-<date>-<time>).",
    )
    parser.add_argument(
        "--no-logdir",
        action="store_true",
        help="save nothing: no run directory, no checkpoints (nothing to plot or resume).",
    )
    parser.add_argument(
        "--resume",
        metavar="DIR",
        default=None,
        help="continue the run in DIR from its latest readable checkpoint, with its saved flags "
        "(flags given here must match them, except the run-only ones: evaluation, checkpoint, "
        "progress and cache settings).",
    )
    parser.add_argument(
        "--from-step",
        type=int,
        metavar="N",
        default=None,
        help="with --resume: continue from checkpoint N (a chunk number, the checkpoint's "
        "folder name) instead of the latest readable one.",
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
        "--compilation-cache",
        metavar="DIR|off",
        default=None,
        help="JAX's persistent compilation cache, so a rerun or resume loads its programs "
        "instead of compiling them (default: $JAX_COMPILATION_CACHE_DIR, else "
        "$XDG_CACHE_HOME/delayjax/xla or ~/.cache/delayjax/xla; off: no cache).",
    )
    parser.add_argument(
        "--verbose",
        action="store_true",
        help="keep XLA's, JAX's and orbax's own log messages (hidden by default).",
    )
    parser.add_argument(
        "--dry-run", action="store_true", help="build and describe everything, then exit."
    )
    return parser


def check_delay_spec(spec: str) -> int:
    """The largest delay of a ``--obs-delay`` / ``--action-delay`` spec (``SPEC_FORMS``), read by
    the library's own grammar (``delayjax.delay_specs``, no JAX). Raises ``ValueError`` naming
    the valid forms."""
    return read_spec(spec).dmax


def check_args(parsed: argparse.Namespace) -> RunSpec:
    """The :class:`RunSpec` of parsed flags: the preset-dependent defaults filled in and every
    flag that needs no library code checked. Raises ``ValueError`` naming the flag."""
    args = parsed
    frames, num_envs, ratio = RUN_DEFAULTS["debug" if args.preset == "debug" else "recipe"]
    method = methods.get(args.method)
    if method.model_free:
        if args.precision == "bfloat16":
            raise ValueError("the model-free baselines compute in float32; drop --precision")
        if method.on_policy and args.train_ratio is not None:
            raise ValueError(
                f"{method.name} is on-policy (one update per rollout); drop --train-ratio"
            )
        ratio = 1.0  # on-policy: unused
        if not method.on_policy:  # SAC: an update per policy step
            ratio = float(methods.sac_batch_size(method.name, args.preset))
    known = {f.name for f in dataclasses.fields(RunSpec)}  # a saved run's stale keys drop out
    args = RunSpec(
        **{
            **{k: v for k, v in vars(parsed).items() if k in known},
            "frames": frames if args.frames is None else args.frames,
            "num_envs": num_envs if args.num_envs is None else args.num_envs,
            "train_ratio": ratio if args.train_ratio is None else args.train_ratio,
        }
    )
    names = ("frames", "num_envs", "seeds", "data_parallel", "eval_episodes", "K")
    for name in (*names, "keep_checkpoints"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.report_every is not None and args.report_every < 1:
        raise ValueError(f"--report-every must be >= 1, got {args.report_every}")
    if args.eval_every < 0:
        raise ValueError(f"--eval-every must be >= 0, got {args.eval_every}")
    if args.checkpoint_every < 1:
        raise ValueError(f"--checkpoint-every must be >= 1, got {args.checkpoint_every}")
    if not 1 <= args.action_repeat <= MAX_ACTION_REPEAT:
        raise ValueError(
            f"--action-repeat: action_repeat must be in 1..{MAX_ACTION_REPEAT}, "
            f"got {args.action_repeat}"
        )
    if not args.train_ratio > 0:
        raise ValueError(f"--train-ratio must be > 0, got {args.train_ratio}")
    check_data_parallel(args)
    for flag in ("obs_delay", "action_delay"):
        check_delay_spec(getattr(args, flag))
    check_delay_mode(args)
    if args.no_logdir and (args.logdir is not None or args.resume is not None):
        given = "--logdir" if args.logdir is not None else "--resume"
        raise ValueError(f"--no-logdir saves nothing, so it cannot go with {given}")
    if args.from_step is not None and args.resume is None:
        raise ValueError("--from-step N needs --resume DIR (the run whose checkpoint N to use)")
    return args


def check_data_parallel(args: RunSpec) -> None:
    """Refuses a ``--data-parallel`` that does not split the envs, or dtrpo's (it trains on
    the whole rollout, not on sampled windows); the loop checks the batch's share."""
    n = args.data_parallel
    if n > 1 and methods.get(args.method).on_policy:
        raise ValueError(
            f"--data-parallel splits sampled windows; {args.method} trains on the whole "
            "rollout at once: use --seeds to spread it over devices"
        )
    if args.num_envs % n:
        raise ValueError(f"--data-parallel {n} must divide --num-envs ({args.num_envs})")


def check_delay_mode(args: RunSpec) -> None:
    """Refuses ``--delay-mode per_episode`` for an agent that models the executed action's age
    chain (``latent``, ``expected``, or a delayed method trained with a belief other than
    ``issued``): that chain, the Eq. 9 estimate and the most likely path assume a fresh action
    delay per message, and with one delay per episode they are wrong. Raises ``ValueError``
    naming the alternatives."""
    if args.delay_mode != "per_episode":
        return
    why = (
        "with --delay-mode per_episode the action delay is constant within an episode, so the "
        "stationary chain of the executed action's age, its Eq. 9 estimate and the most likely "
        "path are wrong"
    )
    method = methods.get(args.method)
    if method.models_chain:
        others = [m.name for m in methods.METHODS if not m.models_chain]
        raise ValueError(
            f"--method {args.method} models the execution chain, but {why}; use --delay-mode "
            f"per_message, or a method that does not model it: {', '.join(others)}"
        )
    belief = args.train_actions or "issued"
    if method.delay_aware and belief != "issued":
        raise ValueError(
            f"--train-actions {belief} models the execution chain, but {why}; use --delay-mode "
            "per_message, or --train-actions issued"
        )


def given_flags(argv: list[str] | None) -> set[str]:
    """Destinations of the flags that ``argv`` sets explicitly."""
    unset = object()  # not a string: argparse leaves it alone
    parser = build_parser()
    parser.set_defaults(**dict.fromkeys(vars(parser.parse_args([])), unset))
    return {k for k, v in vars(parser.parse_args(argv)).items() if v is not unset}


def run_config(args: RunSpec | argparse.Namespace) -> dict:
    """The flags that define the computation (saved with checkpoints, compared on resume)."""
    return {k: v for k, v in sorted(vars(args).items()) if k not in RUN_ONLY_FLAGS}


class ResumeError(ValueError):
    """``--resume DIR`` names no run directory, or one whose config cannot be read."""


def parse_args(argv: list[str] | None = None) -> RunSpec:
    """The checked flags. With ``--resume DIR``: the run's saved flags (``DIR/config.json``),
    run-only flags as given; a computational flag given with another value is an error naming
    it. Raises ``ValueError``; argparse exits on unknown flags or choices."""
    args = build_parser().parse_args(argv)
    if args.resume is None:
        return check_args(args)
    run = pathlib.Path(args.resume)
    if args.logdir is not None and pathlib.Path(args.logdir).resolve() != run.resolve():
        raise ValueError(
            f"--logdir {args.logdir} and --resume {args.resume} name different runs; "
            "give only --resume DIR"
        )
    path = run / layout.CONFIG_FILE
    if not path.is_file():
        raise ResumeError(f"cannot resume: {path} does not exist (is {run} a run directory?)")
    try:
        flags = json.loads(path.read_text())["flags"]
        saved_args = argparse.Namespace(**{**vars(build_parser().parse_args([])), **flags})
        saved = run_config(saved_args)
    except (ValueError, KeyError, TypeError) as err:
        raise ResumeError(f"cannot resume: {path} is not a run config ({err})") from err
    given = given_flags(argv)
    merged = {**vars(args), **saved}
    merged.update({k: getattr(args, k) for k in given if k not in RUN_ONLY_FLAGS})
    resumed = argparse.Namespace(**merged)
    resumed.logdir = args.resume
    resumed = check_args(resumed)
    now, absent = run_config(resumed), "<absent>"
    diff = [
        f"{k}: {saved.get(k, absent)!r} -> {now.get(k, absent)!r}"
        for k in sorted(set(saved) | set(now))
        if saved.get(k, absent) != now.get(k, absent)
    ]
    if diff:
        raise ValueError(
            f"--resume {args.resume}: flags differ from the run's (saved -> given): "
            + "; ".join(diff)
        )
    return resumed


def default_logdir(args: argparse.Namespace, now: datetime.datetime | None = None) -> str:
    """``runs/<task>-<method>-<YYYYmmdd>-<HHMMSS>`` (local time), with ``-2``, ``-3``... if
    that directory exists already."""
    now = now or datetime.datetime.now()
    base = pathlib.Path(RUNS_ROOT) / f"{args.task}-{args.method}-{now:%Y%m%d-%H%M%S}"
    path, n = base, 1
    while path.exists():
        n += 1
        path = base.with_name(f"{base.name}-{n}")
    return str(path)


def finished(run_dir: str | os.PathLike) -> bool:
    """Whether the run in ``run_dir`` trained to its last frame (its ``done`` marker)."""
    return layout.is_done(run_dir)
