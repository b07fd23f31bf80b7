"""The collect-and-train loop on delayed environments (``DelayedDreamer`` over ``DelayedEnv``).

Same blocks, train ratio, seeds and host driving as :class:`delayjax.dreamer.Loop`; the env step
differs: the agent acts on the wrapper's ``AgentObservation`` (with its online delay estimate),
and the replay stores the wrapper's released record of the relabelled stream (every step, so
the drain after an episode and the first ``dmax_o`` steps are stored as ``valid = False`` and
masked out of the losses), while the executed ages it reports feed the delay statistics
(paper Eq. 9). Episode returns count the rewards the agent receives. The environments are
``envs.VectorEnv(DelayedEnv(...), num_envs, auto_reset=False)``: the wrapper starts episodes
itself. An agent that models the executed action's age chain is refused on environments
with one action delay per episode (``action_mode="per_episode"``), where that chain is wrong.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from delayjax import replay as rb
from delayjax.delays.wrapper import DelayedEnv
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.loop import Loop, LoopConfig, LoopState
from delayjax.envs.vector import VectorEnv


def delayed_envs(env: DelayedEnv, num_envs: int) -> VectorEnv:
    """``num_envs`` copies of ``env`` for :class:`DelayedLoop` (no outer auto-reset)."""
    if not isinstance(env, DelayedEnv):
        raise TypeError(f"env must be a DelayedEnv, got {type(env).__name__}")
    return VectorEnv(env, num_envs, auto_reset=False)


def uses_age_chain(agent: DelayedDreamer) -> bool:
    """Whether ``agent`` models the executed action's age chain (in training or acting):
    ``latent``, ``expected``, or a training belief other than ``issued``."""
    return agent.method in ("latent", "expected") or agent.belief != "issued"


class DelayedLoop(Loop):
    """:class:`Loop` for a :class:`DelayedDreamer` on :func:`delayed_envs`."""

    def __init__(
        self,
        agent: DelayedDreamer,
        env: VectorEnv,
        config: LoopConfig,
        seeds: int = 1,
        fused: bool | None = None,
    ) -> None:
        if not isinstance(agent, DelayedDreamer):
            raise TypeError(f"agent must be a DelayedDreamer, got {type(agent).__name__}")
        if not isinstance(env, VectorEnv) or not isinstance(env.env, DelayedEnv) or env.auto_reset:
            raise TypeError("env must be delayed_envs(DelayedEnv(...), num_envs)")
        cfg = env.env.config
        if (cfg.dmax_obs, cfg.dmax_action) != (agent.dmax_obs, agent.dmax_action):
            raise ValueError(
                f"the agent was built for dmax_obs={agent.dmax_obs}, dmax_action="
                f"{agent.dmax_action} but the environment has {cfg.dmax_obs}, {cfg.dmax_action}"
            )
        if cfg.action_mode == "per_episode" and uses_age_chain(agent):
            raise ValueError(
                f"the agent (method {agent.method!r}, training belief {agent.belief!r}) models "
                "the executed action's age chain, which assumes a fresh action delay per "
                "message, but the environment draws one action delay per episode (action_mode="
                "'per_episode'), so the chain, its Eq. 9 estimate and the most likely path "
                "would be wrong; use action_mode='per_message', or method 'dreamer' or "
                "'extended' with train_actions None or 'issued'"
            )
        super().__init__(agent, env, config, seeds, fused)

    def _interact(self, state: LoopState, key: jax.Array) -> LoopState:
        agent, env_state = self.agent, state.env
        pmf = agent.delay_input(state.train)
        action, act = agent.act(
            state.train.params, state.act, env_state.obs, env_state.first, key, delay=pmf
        )
        next_env = self.env.step(env_state, jnp.clip(action, -1.0, 1.0))
        released = next_env.record
        return state.replace(
            train=agent.count_delays(state.train, released),
            env=next_env,
            act=act,
            replay=rb.add(state.replay, agent.stream_record(released)),
        )


__all__ = ["DelayedLoop", "delayed_envs", "uses_age_chain"]
