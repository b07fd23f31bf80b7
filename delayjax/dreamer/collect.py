"""DreamerV3's collect strategies (:mod:`delayjax.training.collect`).

* :class:`WorldModelStream`: ``Dreamer`` on an undelayed env (or the oracle): the replay stores
  what the agent saw and did each step with its posterior latent; an update samples windows,
  trains, and writes the new posteriors back.
* :class:`DelayedStream`: ``DelayedDreamer`` on ``delayed_envs(DelayedEnv(...), N)``: the agent
  acts on the wrapper's ``AgentObservation`` with its online delay estimate, and the replay
  stores the wrapper's released record of the relabelled stream (every step, so the drain after
  an episode and the first ``dmax_o`` steps are stored as ``valid = False`` and masked out of
  the losses), while the executed ages it reports feed the delay statistics (paper Eq. 9).
  Episode returns count the rewards the agent receives. An agent that models the executed
  action's age chain is refused on environments with one action delay per episode
  (``action_mode="per_episode"``), where that chain is wrong.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from delayjax import replay as rb
from delayjax.envs.protocol import terminated
from delayjax.training.collect import Windows, check_delayed_env
from delayjax.training.state import LoopConfig, LoopState


@dataclass(frozen=True)
class WorldModelStream:
    """The world-model stream of an undelayed environment (module docstring)."""

    def check(self, agent, env) -> None:
        pass

    def configure(self, config: LoopConfig, agent) -> LoopConfig:
        return config

    def shape(self, agent) -> Windows:
        c = agent.config
        return Windows(c.batch_size, c.batch_length, c.batch_length + c.replay_context)

    def interact(self, agent, env, state: LoopState, key: jax.Array) -> LoopState:
        env_state = state.env
        first, last, terminal = env_state.first, env_state.done, terminated(env_state)
        with jax.named_scope("act"):
            action, act = agent.act(state.train.params, state.act, env_state.obs, first, key)
        record = agent.record(act, env_state.obs, action, env_state.reward, first, last, terminal)
        with jax.named_scope("env_step"):
            next_env = env.step(env_state, jnp.clip(action, -1.0, 1.0))
        return state.replace(env=next_env, act=act, replay=rb.add(state.replay, record))

    def update(self, agent, state: LoopState, replay_config: rb.ReplayConfig, key: jax.Array):
        """Sample, train, write the posteriors back."""
        k_sample, k_train = jax.random.split(key)
        batch, (env, start) = rb.sample(
            state.replay, k_sample, agent.config.batch_size, replay_config
        )
        new_train, post, metrics = agent.train(state.train, batch, k_train)
        indices, shards = (env, start + 1), replay_config.shards
        replay = rb.update(state.replay, indices, agent.write_back(post), shards=shards)
        return state.replace(train=new_train, replay=replay), metrics

    def diagnose(self, agent, state, replay_config, key, steps: int, micro: int) -> dict:
        """Prediction errors and world-model gradient variance (``agent.diagnose``)."""
        k_sample, k_diag = jax.random.split(key)
        batch, _ = rb.sample(state.replay, k_sample, agent.config.batch_size, replay_config)
        return agent.diagnose(state.train, batch, k_diag, steps, micro)


@dataclass(frozen=True)
class DelayedStream(WorldModelStream):
    """The relabelled stream of a delayed environment (module docstring)."""

    def check(self, agent, env) -> None:
        check_delayed_env(env, agent.dmax_obs, agent.dmax_action)
        if env.env.config.action_mode == "per_episode" and agent.uses_age_chain:
            raise ValueError(
                f"the agent (training belief {agent.train_belief!r}, inference belief "
                f"{agent.infer_belief!r}) models the executed action's age chain, which assumes "
                "a fresh action delay per message, but the environment draws one action delay "
                "per episode (action_mode='per_episode'), so the chain, its Eq. 9 estimate and "
                "the most likely path would be wrong; use action_mode='per_message', or method "
                "'dreamer' or 'extended' with train_actions None or 'issued'"
            )

    def interact(self, agent, env, state: LoopState, key: jax.Array) -> LoopState:
        env_state = state.env
        pmf = agent.delay_input(state.train)
        with jax.named_scope("act"):
            action, act = agent.act(
                state.train.params, state.act, env_state.obs, env_state.first, key, delay=pmf
            )
        with jax.named_scope("env_step"):
            next_env = env.step(env_state, jnp.clip(action, -1.0, 1.0))
        released = next_env.record
        return state.replace(
            train=agent.count_delays(state.train, released),
            env=next_env,
            act=act,
            replay=rb.add(state.replay, agent.stream_record(released)),
        )


__all__ = ["DelayedStream", "WorldModelStream"]
