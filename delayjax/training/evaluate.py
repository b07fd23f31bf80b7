"""Evaluation and rollouts of a trained agent: pure functions of one agent's loop state.

Both run the policy's mean action (``explore=False``, clipped to ``[-1, 1]``) on a batched
environment of the training env's kind, from a fresh reset; :class:`delayjax.training.Loop`
compiles each once per environment and length.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from delayjax.training.state import LoopState


def policy(agent: Any, state: LoopState):
    """``act(env_state, carry, key) -> (clipped mean action [N, A], carry)`` of the agent
    trained in ``state``."""
    params, delay = state.train.params, agent.delay_input(state.train)

    def act(env_state, carry, key):
        action, carry = agent.act(
            params, carry, env_state.obs, env_state.first, key, explore=False, delay=delay
        )
        return jnp.clip(action, -1.0, 1.0), carry

    return act


def episode_returns(agent: Any, state: LoopState, env: Any, key: jax.Array, max_steps: int):
    """Return ``[N]`` of one episode per environment of ``env``, over at most ``max_steps``
    agent steps; steps stop counting once an episode is done."""
    act, n = policy(agent, state), env.num_envs
    k_env, k_run = jax.random.split(key)

    def step(carry, k):
        env_state, act_state, ret, done = carry
        action, act_state = act(env_state, act_state, k)
        ret = ret + jnp.where(done | env_state.first, 0.0, env_state.reward)
        done = done | env_state.done
        return (env.step(env_state, action), act_state, ret, done), None

    init = (env.reset(k_env), agent.act_initial(n), jnp.zeros(n), jnp.zeros(n, bool))
    (_, _, ret, _), _ = jax.lax.scan(step, init, jax.random.split(k_run, max_steps))
    return ret


def rollout(agent: Any, state: LoopState, env: Any, key: jax.Array, steps: int) -> dict:
    """``steps`` agent steps of ``env`` recorded for videos: ``obs`` ``[T, N, ...]`` what the
    agent received (the held observation on a delayed env), ``action`` ``[T, N, A]`` the issued
    (clipped) actions, ``reward`` / ``done`` ``[T, N]``, and, on a delayed env, ``executed``
    ``[T, N, A]`` the action applied during each step and ``true_obs`` ``[T, N, ...]`` the
    undelayed observation at its start."""
    act = policy(agent, state)
    k_env, k_run = jax.random.split(key)

    def step(carry, k):
        env_state, act_state = carry
        action, act_state = act(env_state, act_state, k)
        nxt = env.step(env_state, action)
        seen = getattr(env_state.obs, "latest", env_state.obs)  # DelayedEnv: the held obs
        out = dict(obs=seen, action=action, reward=nxt.reward, done=nxt.done)
        info = getattr(nxt, "info", None)
        if info is not None:
            out.update(executed=info.executed_action, true_obs=env_state.info.true_obs)
        return (nxt, act_state), out

    init = (env.reset(k_env), agent.act_initial(env.num_envs))
    _, out = jax.lax.scan(step, init, jax.random.split(k_run, steps))
    return out


__all__ = ["episode_returns", "policy", "rollout"]
