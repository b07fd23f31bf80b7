"""What a run of ``experiments.train`` is made of: the delay laws, the environments, the agent,
the loop and the :class:`Plan` that cuts ``--frames`` into jitted chunks and reports, all from
the checked flags (``experiments.flags``)."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax

from delayjax import delays, envs, methods
from delayjax.delays import DelayConfig
from delayjax.training import Loop, LoopConfig, loop_mesh, windows_and_block
from experiments.flags import RunSpec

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


def _envs(args: RunSpec, delay: DelayConfig, num_envs: int):
    """The batched task and the training (or evaluation) environment of the method."""
    env = envs.make(
        args.task,
        obs=args.obs,
        num_envs=num_envs,
        action_repeat=args.action_repeat,
        physics=args.physics,
    )
    return env, methods.training_env(args.method, env, delay)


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


def make_plan(args: RunSpec, env_steps_per_block: int) -> Plan:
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


def agent_options(args: RunSpec) -> methods.AgentOptions:
    """The agent settings among the checked flags."""
    return methods.AgentOptions(
        obs=args.obs,
        preset=args.preset,
        precision=args.precision,
        K=args.K,
        model=args.execution_model,
        prior=args.prior,
        expected_state=args.expected_state,
        train_actions=args.train_actions,
        true_pmf=args.true_pmf,
        remat=args.remat,
    )


def make_agent(args: RunSpec, delay: DelayConfig, env) -> tuple[object, str]:
    """The agent of ``args.method`` (``delayjax.methods.make_agent``) and its preset's name."""
    options = agent_options(args)
    agent = methods.make_agent(args.method, env.observation_shape, env.action_size, delay, options)
    if methods.get(args.method).model_free:
        return agent, "debug" if args.preset == "debug" else "default"
    return agent, options.preset_name


@dataclasses.dataclass(frozen=True)
class RunParts:
    """What a run needs besides its loop: the DreamerV3 or model-free ``preset``'s name, the
    batched undelayed task ``env``, the ``plan``, the evaluation environment (``None``: no
    evaluation), the agent steps an evaluation episode takes and those of a task's episode
    (``episode_steps``, which scale the summary line's running return estimate)."""

    preset: str
    env: Any
    plan: Plan
    eval_env: Any
    eval_steps: int
    episode_steps: int


def build(args: RunSpec, delay: DelayConfig) -> tuple[Loop, RunParts]:
    """The loop of the checked flags and the rest of the run (:class:`RunParts`)."""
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
        data_shards=args.data_parallel,
    )
    # each agent's data over the most local devices that divide --data-parallel, the seeds over
    # what is left (the most that divide them); one device: no mesh
    mesh = loop_mesh(args.seeds, args.data_parallel)
    loop = Loop(agent, train_env, config, seeds=args.seeds, mesh=mesh)
    eval_env = None
    if args.eval_every:
        eval_env = _envs(args, delay, args.eval_episodes)[1]
    episode_steps = env.env.agent_steps_per_episode
    eval_steps = episode_steps + delay.dmax_obs + 2
    return loop, RunParts(name, env, plan, eval_env, eval_steps, episode_steps)


def delay_config(args: RunSpec) -> DelayConfig:
    return DelayConfig(
        obs_delay=delays.parse(args.obs_delay),
        action_delay=delays.parse(args.action_delay),
        obs_mode=args.delay_mode,
        action_mode=args.delay_mode,
    )
