"""What a run of ``experiments.train`` is made of: the delay laws, the environments, the agent,
the loop and the :class:`Plan` that cuts ``--frames`` into jitted chunks and reports, all from
the checked flags (``experiments.flags``)."""

from __future__ import annotations

import argparse
import dataclasses
import math

import jax

from delayjax import delays, envs
from delayjax.baselines import DCAC, DTRPO, MemorylessSAC, SACConfig, TRPOConfig
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.dreamer import DelayedDreamer, Dreamer, preset
from delayjax.training import Loop, LoopConfig, delayed_envs, windows_and_block
from experiments.flags import MODEL_FREE, sac_batch_size

#: Jitted chunks (progress-bar updates) per report, at most.
TICKS_PER_REPORT = 10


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
    steps, see ``delayjax.training.loop``)."""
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
    batch = sac_batch_size(args)
    if args.preset == "debug":
        return SACConfig(batch_size=batch, window=window, hidden=(32, 32), features=16, depth=8)
    hidden = (1024, 1024) if args.obs == "pixels" else (256, 256)
    return SACConfig(batch_size=batch, window=window, hidden=hidden)


def trpo_config(args: argparse.Namespace) -> TRPOConfig:
    """D-TRPO's settings (the paper code's), tiny ones for ``--preset debug``."""
    if args.preset == "debug":
        small = dict(hidden=(32, 32), features=16, depth=8, belief_width=16, flow_blocks=2)
        return TRPOConfig(rollout=32, value_steps=5, belief_steps=5, **small)
    return TRPOConfig()


def make_agent(args: argparse.Namespace, delay: DelayConfig, env) -> tuple[object, str]:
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
            prior=args.prior,
            expected_state=args.expected_state,
            train_actions=args.train_actions,
            true_pmf=delay.action_delay if args.true_pmf else None,
            pred_steps=max(1, min(delay.dmax_obs, config.batch_length)),
        )
    return agent, name


def build(args: argparse.Namespace, delay: DelayConfig) -> tuple[Loop, dict]:
    """The loop for the parsed arguments and a dict describing the run."""
    env, train_env = _envs(args, delay, args.num_envs)
    agent, name = make_agent(args, delay, env)
    probe = LoopConfig(num_envs=args.num_envs, train_ratio=args.train_ratio)
    windows, (env_steps, _) = windows_and_block(agent, probe)
    plan = make_plan(args, env_steps)
    config = LoopConfig(
        num_envs=args.num_envs,
        train_ratio=args.train_ratio,
        capacity=max(plan.chunks * plan.blocks_per_chunk * env_steps, windows.length),
        blocks_per_chunk=plan.blocks_per_chunk,
        max_replay_bytes=_replay_budget(),
        diag_steps=max(1, min(delay.dmax_obs or 8, windows.trained)),
        diag_micro=max(2, min(4, windows.batch_size)),
    )
    loop = Loop(agent, train_env, config, seeds=args.seeds)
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
