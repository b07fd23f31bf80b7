"""The model-free baselines' collect strategies (:mod:`delayjax.training.collect`), both on
``delayed_envs(DelayedEnv(...), N)``.

* :class:`AgentView`: the SAC agents. The replay stores the agent's own view of every step
  (``agent.record`` of the ``AgentObservation`` it acted on, the reward that arrived with it and
  its flags), not the wrapper's relabelled stream; an update samples windows of
  ``agent.config.window`` steps and trains on them, with nothing written back. The train ratio
  counts one transition per window, so ``train_ratio = batch_size`` is one update per policy
  step, as in SAC.
* :class:`OnPolicyRollout`: ``DTRPO``. A block is a rollout of ``agent.config.rollout`` steps of
  every environment, stored in order in a replay of exactly that many steps, then one update
  on all of it (``train_ratio`` and ``capacity`` of the loop config are replaced).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from delayjax import replay as rb
from delayjax.envs.protocol import terminated
from delayjax.training.collect import Windows, check_delayed_env
from delayjax.training.state import LoopConfig, LoopState


@dataclass(frozen=True)
class AgentView:
    """Off-policy training on the agent's own view of each step (module docstring)."""

    def check(self, agent, env) -> None:
        check_delayed_env(env, agent.dmax_obs, agent.dmax_action)

    def configure(self, config: LoopConfig, agent) -> LoopConfig:
        return config

    def shape(self, agent) -> Windows:
        return Windows(agent.config.batch_size, 1, agent.config.window)

    def interact(self, agent, env, state: LoopState, key: jax.Array) -> LoopState:
        env_state = state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        action, act = agent.act(state.train.params, state.act, env_state.obs, first, key)
        record = agent.record(env_state.obs, action, env_state.reward, first, last, terminal)
        next_env = env.step(env_state, jnp.clip(action, -1.0, 1.0))
        return state.replace(env=next_env, act=act, replay=rb.add(state.replay, record))

    def update(self, agent, state: LoopState, replay_config: rb.ReplayConfig, key: jax.Array):
        k_sample, k_train = jax.random.split(key)
        batch, _ = rb.sample(state.replay, k_sample, agent.config.batch_size, replay_config)
        train, metrics = agent.train(state.train, batch, k_train)
        return state.replace(train=train), metrics

    def diagnose(self, agent, state, replay_config, key, steps: int, micro: int) -> dict:
        """No world model, so none of DreamerV3's prediction diagnostics."""
        return {}


@dataclass(frozen=True)
class OnPolicyRollout(AgentView):
    """One rollout, one update (module docstring)."""

    def configure(self, config: LoopConfig, agent) -> LoopConfig:
        steps = agent.config.rollout
        return dataclasses.replace(
            config,
            train_ratio=1.0 / (steps * config.num_envs),  # block_shape: (steps, 1)
            capacity=steps,
            train_start=0,
            max_denominator=max(steps, config.max_denominator),
        )

    def shape(self, agent) -> Windows:
        return Windows(1, 1, agent.config.rollout)

    def interact(self, agent, env, state: LoopState, key: jax.Array) -> LoopState:
        env_state = state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        action, log_prob = agent.sample(state.train.params, env_state.obs, key)
        record = agent.record(
            env_state.obs, action, log_prob, env_state.reward, first, last, terminal,
            env_state.info.true_obs,
        )  # fmt: skip
        next_env = env.step(env_state, jnp.clip(action, -1.0, 1.0))
        return state.replace(env=next_env, replay=rb.add(state.replay, record))

    def update(self, agent, state: LoopState, replay_config: rb.ReplayConfig, key: jax.Array):
        # ``capacity`` adds per block: the ring's slots are the rollout in time order.
        train, metrics = agent.train(state.train, state.replay.data, state.env, key)
        return state.replace(train=train), metrics


__all__ = ["AgentView", "OnPolicyRollout"]
