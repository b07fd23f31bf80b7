"""The collect-and-train loop on delayed environments (``DelayedDreamer`` over ``DelayedEnv``).

Same blocks, train ratio, seeds and host driving as :class:`delayjax.dreamer.Loop`; the env step
differs: the agent acts on the wrapper's ``AgentObservation`` (with its online delay estimate),
and the replay stores the wrapper's released record of the relabelled stream (every step, so
the drain after an episode and the first ``dmax_o`` steps are stored as ``valid = False`` and
masked out of the losses), while the executed ages it reports feed the delay statistics
(paper Eq. 9). Episode returns count the rewards the agent receives.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from delayjax import replay as rb
from delayjax.delays.wrapper import DelayedEnv
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.loop import Loop, LoopConfig, LoopState


@struct.dataclass
class DelayedBatchState:
    """``num_envs`` delayed environments (leaves ``[E, ...]``); the wrapper starts episodes
    itself, so no outer auto-reset is needed (and none may be added: it would drop the records
    still pending at an episode's end)."""

    inner: Any

    @property
    def obs(self):
        return self.inner.obs

    @property
    def reward(self) -> jax.Array:
        return self.inner.reward

    @property
    def done(self) -> jax.Array:
        return self.inner.done

    @property
    def first(self) -> jax.Array:
        return self.inner.first

    @property
    def truncated(self) -> jax.Array:
        return self.inner.truncated

    @property
    def record(self):
        return self.inner.record


class DelayedBatch:
    """``num_envs`` copies of a ``DelayedEnv``, stepped with ``vmap``."""

    def __init__(self, env: DelayedEnv, num_envs: int) -> None:
        if not isinstance(env, DelayedEnv):
            raise TypeError(f"env must be a DelayedEnv, got {type(env).__name__}")
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        self.env, self.num_envs = env, num_envs

    @property
    def action_size(self) -> int:
        return self.env.action_size

    def reset(self, key: jax.Array) -> DelayedBatchState:
        return DelayedBatchState(jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs)))

    def step(self, state: DelayedBatchState, action: jax.Array) -> DelayedBatchState:
        return DelayedBatchState(jax.vmap(self.env.step)(state.inner, action))


class DelayedLoop(Loop):
    """:class:`Loop` for a :class:`DelayedDreamer` on a :class:`DelayedBatch`."""

    def __init__(
        self,
        agent: DelayedDreamer,
        env: DelayedBatch,
        config: LoopConfig,
        seeds: int = 1,
        fused: bool | None = None,
    ) -> None:
        if not isinstance(agent, DelayedDreamer):
            raise TypeError(f"agent must be a DelayedDreamer, got {type(agent).__name__}")
        if not isinstance(env, DelayedBatch):
            raise TypeError(f"env must be a DelayedBatch, got {type(env).__name__}")
        cfg = env.env.config
        if (cfg.dmax_obs, cfg.dmax_action) != (agent.dmax_obs, agent.dmax_action):
            raise ValueError(
                f"the agent was built for dmax_obs={agent.dmax_obs}, dmax_action="
                f"{agent.dmax_action} but the environment has {cfg.dmax_obs}, {cfg.dmax_action}"
            )
        super().__init__(agent, env, config, seeds, fused)

    def _env_step(self, state: LoopState, key: jax.Array):
        agent, env_state = self.agent, state.env
        first, last = env_state.first, env_state.done
        pmf = agent.delay_input(state.train)
        action, act = agent.act(state.train.params, state.act, env_state.obs, first, key, delay=pmf)
        next_env = self.env.step(env_state, jnp.clip(action, -1.0, 1.0))
        released = next_env.record
        replay = rb.add(state.replay, agent.stream_record(released))
        train = agent.count_delays(state.train, released)
        ret = jnp.where(first, 0.0, state.episode_return + env_state.reward)
        length = jnp.where(first, 0, state.episode_length + 1)
        stats = dict(
            episodes=last.sum(),
            return_sum=jnp.where(last, ret, 0.0).sum(),
            length_sum=jnp.where(last, length, 0).sum(),
        )
        state = state.replace(
            train=train,
            env=next_env,
            act=act,
            replay=replay,
            env_steps=state.env_steps + 1,
            episode_return=ret,
            episode_length=length,
        )
        return state, stats


__all__ = ["DelayedBatch", "DelayedBatchState", "DelayedLoop"]
