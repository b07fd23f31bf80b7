"""``python -m experiments.train --task finger_spin``: train an agent on a randomly delayed task.

Today this validates the task and the delay configuration, builds the MJX environment and states
what is built; the world model and the training loop arrive with later issues (see the README).
"""

from __future__ import annotations

import argparse
import sys

from delayjax import __version__, delays, envs
from delayjax.delays import DelayConfig
from delayjax.envs import TASKS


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
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        config = DelayConfig(
            obs_delay=delays.parse(args.obs_delay),
            action_delay=delays.parse(args.action_delay),
            obs_mode=args.delay_mode,
            action_mode=args.delay_mode,
        )
        env = envs.DMCEnv(
            args.task, obs=args.obs, action_repeat=args.action_repeat, physics=args.physics
        )
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    exact = delays.executed_age_marginal(delays.parse(args.action_delay), "exact")
    print(
        f"delayjax {__version__}: task {args.task}, observation delay 0..{config.dmax_obs}, "
        f"action delay 0..{config.dmax_action} ({args.delay_mode})."
    )
    print("executed-action age law (exact model): " + " ".join(f"{p:.3f}" for p in exact.tolist()))
    print(
        f"environment: MJX {args.task}, {env.physics} physics, obs {args.obs} "
        f"{env.observation_shape}, {env.action_size} actions, repeat {env.action_repeat}, "
        f"{env.agent_steps_per_episode} agent steps per episode."
    )
    print(
        "Built: the delay core, delayjax.expected_latent and the MJX DMC tasks with on-device "
        "pixels. Not built yet: DreamerV3 and its training loop (issues 5-7). Nothing to train; "
        "exiting cleanly."
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
