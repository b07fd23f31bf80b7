"""Environment steps per second: MJX tasks (proprio and on-device pixels) against dm_control.

Run: ``pytest benchmarks/test_env_throughput.py --benchmark-only --benchmark-json env.json``, then
``python benchmarks/report_env.py env.json``. Each MJX case times one jitted ``lax.scan`` of
``STEPS`` steps of ``make(task, num_envs=N, action_repeat=1)`` with uniform random actions, so a
step is one control step and (for pixels) one rendered 64x64 frame per environment, the unit in
which dm_control's ``env.step`` (+ ``physics.render(64, 64, camera_id=0)``) is timed in the same
run. ``DELAYJAX_BENCH_NUM_ENVS`` (comma separated, default ``1,64,1024,4096``),
``DELAYJAX_BENCH_TASKS`` (default ``finger_spin,walker_walk``) and ``DELAYJAX_BENCH_STEPS``
(default 50) shrink the grid on a CPU. With ``DELAYJAX_BENCH_COMPILE_ONLY=1`` the MJX cases only
compile (into JAX's persistent cache when ``JAX_COMPILATION_CACHE_DIR`` is set) and skip, so
``benchmarks/run_device.sh`` can compile every case in parallel before timing them one by one.
``delayed`` cases wrap the single-instance env in
``DelayedEnv`` (uniform 0..2 observation and action delays) to show the wrapper's cost on MJX.
"""

from __future__ import annotations

import os
import time

import jax
import numpy as np
import pytest

from delayjax import delays, envs
from delayjax.delays import DelayConfig, DelayedEnv


def _env_list(name: str, default: str) -> list[str]:
    return [v for v in os.environ.get(name, default).split(",") if v]


NUM_ENVS = [int(n) for n in _env_list("DELAYJAX_BENCH_NUM_ENVS", "1,64,1024,4096")]
TASKS = _env_list("DELAYJAX_BENCH_TASKS", "finger_spin,walker_walk")
STEPS = int(os.environ.get("DELAYJAX_BENCH_STEPS", "50"))
DM_STEPS = 100


def _rollout(reset, step, action_size: int, num_envs: int):
    """A jitted ``STEPS``-step rollout from ``reset(key)`` with uniform random actions."""

    @jax.jit
    def run(key):
        k_reset, k_act = jax.random.split(key)
        actions = jax.random.uniform(k_act, (STEPS, num_envs, action_size), minval=-1, maxval=1)

        def body(state, action):
            state = step(state, action)
            return state, state.reward

        state, rewards = jax.lax.scan(body, reset(k_reset), actions)
        return rewards.sum(), state.obs

    return run


def _bench(benchmark, run, num_envs: int, **info) -> None:
    key = jax.random.key(0)
    if os.environ.get("DELAYJAX_BENCH_COMPILE_ONLY"):
        run.lower(key).compile()
        pytest.skip("compile only (DELAYJAX_BENCH_COMPILE_ONLY)")
    start = time.perf_counter()
    jax.block_until_ready(run(key))
    compile_s = time.perf_counter() - start
    benchmark.extra_info.update(
        info, num_envs=num_envs, steps=STEPS, env_steps=num_envs * STEPS, compile_s=compile_s
    )
    benchmark.pedantic(lambda: jax.block_until_ready(run(key)), rounds=3, warmup_rounds=1)


@pytest.mark.parametrize("num_envs", NUM_ENVS)
@pytest.mark.parametrize("obs", ["proprio", "pixels"])
@pytest.mark.parametrize("task", TASKS)
def test_mjx_throughput(benchmark, task, obs, num_envs):
    benchmark.group = f"{task} {obs}"
    env = envs.make(task, obs=obs, num_envs=num_envs, action_repeat=1)
    run = _rollout(env.reset, env.step, env.action_size, num_envs)
    _bench(benchmark, run, num_envs, kind="mjx", task=task, obs=obs, physics=env.physics)


@pytest.mark.parametrize("task", TASKS)
def test_mjx_delayed_throughput(benchmark, task):
    """``DelayedEnv`` over the single-instance pixel env, vmapped over the largest batch."""
    num_envs = max(NUM_ENVS)
    benchmark.group = f"{task} pixels"
    inner = envs.DMCEnv(task, obs="pixels", action_repeat=1)
    delayed = DelayedEnv(
        inner, DelayConfig(obs_delay=delays.uniform(2), action_delay=delays.uniform(2))
    )

    def reset(key):
        return jax.vmap(delayed.reset)(jax.random.split(key, num_envs))

    run = _rollout(reset, jax.vmap(delayed.step), inner.action_size, num_envs)
    _bench(benchmark, run, num_envs, kind="mjx-delayed", task=task, obs="pixels", physics="")


@pytest.mark.parametrize("render", [False, True], ids=["physics", "render64"])
@pytest.mark.parametrize("task", TASKS)
def test_dm_control_throughput(benchmark, task, render):
    """One dm_control process: ``env.step`` per control step, optionally rendering 64x64."""
    if os.environ.get("DELAYJAX_BENCH_COMPILE_ONLY"):
        pytest.skip("nothing to compile")
    from dm_control import suite

    domain, name = task.split("_", 1)
    env = suite.load(domain, name, task_kwargs={"random": 0})
    spec = env.action_spec()
    rng = np.random.default_rng(0)
    actions = rng.uniform(spec.minimum, spec.maximum, (DM_STEPS, *spec.shape))

    def run():
        env.reset()
        for a in actions:
            env.step(a)
            if render:
                env.physics.render(64, 64, camera_id=0)

    benchmark.group = f"{task} {'pixels' if render else 'proprio'}"
    benchmark.extra_info.update(
        kind="dm_control",
        task=task,
        obs="pixels" if render else "proprio",
        num_envs=1,
        steps=DM_STEPS,
        env_steps=DM_STEPS,
        gl=os.environ.get("MUJOCO_GL", ""),
    )
    benchmark.pedantic(run, rounds=3, warmup_rounds=1)
