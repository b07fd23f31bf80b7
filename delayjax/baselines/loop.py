"""The collect-and-train loop of the off-policy model-free baselines on delayed environments.

:class:`delayjax.dreamer.Loop`'s blocks, train ratio, seeds (``vmap``), host driving on a CPU,
evaluation and rollouts, with two differences: the replay stores the agent's own view of every
step (``agent.record`` of the ``AgentObservation`` it acted on, the reward that arrived with it
and its flags), not the wrapper's relabelled stream; and an update samples windows of
``agent.config.window`` steps and trains on them, with nothing written back. The train ratio
counts one transition per window (``batch_length = 1``), so ``train_ratio = batch_size``
is one update per policy step, as in SAC.
"""

from __future__ import annotations

import dataclasses

import jax

from delayjax import replay as rb
from delayjax.delays.wrapper import DelayedEnv
from delayjax.dreamer.loop import Loop, LoopConfig, LoopState
from delayjax.envs.protocol import terminated
from delayjax.envs.vector import VectorEnv

__all__ = ["ModelFreeLoop", "OnPolicyLoop"]


class ModelFreeLoop(Loop):
    """:class:`Loop` for an SAC-style agent (``delayjax.baselines``) on
    ``dreamer.delayed_envs(DelayedEnv(...), num_envs)``."""

    def __init__(
        self,
        agent,
        env: VectorEnv,
        config: LoopConfig,
        seeds: int = 1,
        fused: bool | None = None,
    ) -> None:
        if not isinstance(env, VectorEnv) or not isinstance(env.env, DelayedEnv) or env.auto_reset:
            raise TypeError("env must be delayed_envs(DelayedEnv(...), num_envs)")
        cfg = env.env.config
        dmax = (getattr(agent, "dmax_obs", None), getattr(agent, "dmax_action", None))
        if dmax[0] is not None and dmax != (cfg.dmax_obs, cfg.dmax_action):
            raise ValueError(
                f"the agent was built for dmax_obs={dmax[0]}, dmax_action={dmax[1]} but the "
                f"environment has {cfg.dmax_obs}, {cfg.dmax_action}"
            )
        super().__init__(agent, env, config, seeds, fused)

    def _act(self, state: LoopState, key: jax.Array):
        env_state = state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        action, act = self.agent.act(state.train.params, state.act, env_state.obs, first, key)
        record = self.agent.record(env_state.obs, action, env_state.reward, first, last, terminal)
        return action, act, record

    def _train_step(self, state: LoopState, key: jax.Array):
        k_sample, k_train = jax.random.split(key)
        batch, _ = rb.sample(
            state.replay, k_sample, self.agent.config.batch_size, self.replay_config
        )
        train, metrics = self.agent.train(state.train, batch, k_train)
        return state.replace(train=train), metrics

    def _diagnose_one(self, state: LoopState, key: jax.Array) -> dict:
        """No world model, so none of DreamerV3's prediction diagnostics."""
        return {}


class OnPolicyLoop(ModelFreeLoop):
    """:class:`ModelFreeLoop` for :class:`delayjax.baselines.DTRPO`: a block is a rollout of
    ``agent.config.rollout`` steps of every environment, stored in order in a replay of exactly
    that many steps, then one update on all of it (``train_ratio`` and ``capacity`` of the
    config are ignored)."""

    def __init__(self, agent, env: VectorEnv, config: LoopConfig, seeds: int = 1, fused=None):
        steps = agent.config.rollout
        config = dataclasses.replace(
            config,
            train_ratio=1.0 / (steps * config.num_envs),  # block_shape: (steps, 1)
            capacity=steps,
            train_start=0,
            max_denominator=max(steps, config.max_denominator),
        )
        super().__init__(agent, env, config, seeds, fused)
        if (self.env_steps, self.updates) != (steps, 1):
            raise ValueError(f"a rollout of {steps} steps does not fit one block")

    def _act(self, state: LoopState, key: jax.Array):
        env_state = state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        action, log_prob = self.agent.sample(state.train.params, env_state.obs, key)
        record = self.agent.record(
            env_state.obs, action, log_prob, env_state.reward, first, last, terminal,
            env_state.info.true_obs,
        )  # fmt: skip
        return action, state.act, record

    def _train_step(self, state: LoopState, key: jax.Array):
        # ``capacity`` adds per block: the ring's slots are the rollout in time order.
        train, metrics = self.agent.train(state.train, state.replay.data, state.env, key)
        return state.replace(train=train), metrics
