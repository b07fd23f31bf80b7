"""A functional wrapper that puts random observation and action delays around any ``Env``.

Semantics (docs/design.md §2; time ``t`` counts agent steps, one ``step`` call each):

* ``step(state, a_t)`` issues ``a_t`` with delay ``δ_t ~ D_a``; it reaches the executor at
  ``t + δ_t``. The executor applies the newest-issued action that has arrived (``e_t`` = its
  age); before any arrives, the default action (zeros), which counts as issued before the
  episode with no delay.
* The environment steps with the executed action and emits ``o_{t+1}`` with ``r_t`` and
  ``done_t``; the message gets delay ``ω ~ D_o`` and also carries the executor's report ``e_t``.
  The first observation of an episode is delivered at once (``ω = 0``).
* Before choosing ``a_{t+1}`` the agent holds the newest-emitted observation that has arrived,
  ``o_{t+1-age}``, and knows ``age``. ``reward`` sums the rewards carried by every observation
  newer than the previous one held (skipped ones included), so the episode return is preserved.
  ``done`` is set when the held observation is the episode's last one; the next ``step`` call
  ignores its action and starts a new episode (``first`` is set on the state it returns).
  After the environment ends, the episode continues (no physics) until the final observation
  arrives, at most ``dmax_o`` steps.
* Delays are drawn per message (default) or once per episode, per channel, from the state's key.
* ``state.obs`` is what the agent may use: the held observation, its age, the last
  ``N = dmax_o + dmax_a`` issued actions and the executor report that came with the observation.
* ``state.record`` is the relabelled undelayed stream: every ``step`` releases the record of the
  step taken ``dmax_o`` calls earlier, which the agent can have received in full by then.
  Records follow DreamerV3's convention: record ``k`` holds ``o_k`` with the reward that came
  with it (``r_{k-1}``) and ``a_k`` issued after it; an episode of ``L`` environment steps gives
  ``L + 1`` valid records, the last one flagged ``last``.
* ``state.info`` is ground truth (executed action and age, drawn delays, the undelayed
  observation) for tests, diagnostics and the oracle only.

This module holds the step logic; the delay laws (``DelayConfig``) live in
``delayjax.delays.config`` and the state pytrees in ``delayjax.delays.states``, both
re-exported here.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp

from delayjax._checks import positive_int
from delayjax.delays.config import MAX_DELAY, MODES, DelayConfig, DelaySpec, Mode
from delayjax.delays.distributions import quantile
from delayjax.delays.states import (
    AgentObservation,
    DelayCore,
    DelayedState,
    GroundTruth,
    Inbox,
    StepRecord,
)
from delayjax.envs.protocol import Env, terminated, truncated
from delayjax.envs.protocol import tree_where as _where

__all__ = [
    "MAX_DELAY",
    "MODES",
    "AgentObservation",
    "DelayConfig",
    "DelayCore",
    "DelaySpec",
    "DelayedEnv",
    "DelayedState",
    "GroundTruth",
    "Inbox",
    "Mode",
    "StepRecord",
    "executed_age_of",
    "receive",
]


def executed_age_of(delays: jax.Array) -> jax.Array:
    """Age of the action the executor applies: ``e = min{i : δ_{t-i} <= i}``.

    Args:
      delays: int ``[dmax_a + 1]``, delays of the actions of ages ``dmax_a, ..., 0`` (oldest
        first); the oldest has surely arrived, so the minimum exists.
    Returns:
      int32 ``[]`` in ``0..dmax_a``.
    """
    dmax_a = delays.shape[0] - 1
    index = jnp.arange(dmax_a + 1)
    arrived = delays <= dmax_a - index
    return (dmax_a - jnp.max(jnp.where(arrived, index, -1))).astype(jnp.int32)


def receive(inbox: Inbox, now: jax.Array, prev_sent_at: jax.Array) -> tuple[jax.Array, jax.Array]:
    """The agent's pick: the newest-sent message that has arrived by ``now``.

    Returns ``(held, newly)``: the slot of that message (int ``[]``), and a ``[dmax_o + 1]`` mask
    of the messages sent after ``prev_sent_at`` (the previous pick) up to it, whose rewards the
    agent collects now.
    """
    got = inbox.valid & (inbox.sent_at + inbox.delay <= now)
    held = jnp.argmax(jnp.where(got, inbox.sent_at, -1))
    sent = inbox.sent_at
    return held, inbox.valid & (sent > prev_sent_at) & (sent <= sent[held])


def _get(tree: Any, i: jax.Array) -> Any:
    return jax.tree.map(lambda x: x[i], tree)


def _set(tree: Any, i: jax.Array, item: Any) -> Any:
    return jax.tree.map(lambda x, v: x.at[i].set(v), tree, item)


class DelayedEnv:
    """Random observation and action delays around ``env`` (see the module docstring).

    ``reset`` and ``step`` are pure and act on one environment; ``jax.vmap`` them over a batch.
    ``env`` follows ``delayjax.envs.protocol.Env`` and must not reset itself. Per step the
    wrapper writes one slot of each ring (observations, pending records) and reads one, so its
    cost does not grow with the observation size times ``dmax_o``.
    """

    def __init__(self, env: Env, config: DelayConfig) -> None:
        if not isinstance(config, DelayConfig):
            raise TypeError(f"config must be a DelayConfig, got {type(config).__name__}")
        for name in ("reset", "step", "action_size"):
            if not hasattr(env, name):
                raise TypeError(f"env must follow the Env protocol; it has no {name!r}")
        positive_int(env.action_size, "env.action_size")
        self.env = env
        self.config = config
        self._obs_pmf = jnp.asarray(config.obs_delay, jnp.float32)
        self._action_pmf = jnp.asarray(config.action_delay, jnp.float32)

    @property
    def action_size(self) -> int:
        return int(self.env.action_size)

    @property
    def dmax_obs(self) -> int:
        return self.config.dmax_obs

    @property
    def dmax_action(self) -> int:
        return self.config.dmax_action

    def _empty_record(self, obs: Any) -> StepRecord:
        zero_i, false = jnp.zeros((), jnp.int32), jnp.zeros((), bool)
        return StepRecord(
            obs=jax.tree.map(jnp.zeros_like, obs),
            reward=jnp.zeros((), jnp.float32),
            first=false,
            last=false,
            terminal=false,
            action=jnp.zeros(self.action_size, jnp.float32),
            executed_age=zero_i,
            prev_executed_age=zero_i,
            obs_age=zero_i,
            action_buffer=jnp.zeros((self.config.buffer_size, self.action_size), jnp.float32),
            step=zero_i,
            valid=false,
        )

    def _episode_delays(self, u: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Delays of ``per_episode`` mode (observation, action) from two uniforms."""
        return quantile(self._obs_pmf, u[0]), quantile(self._action_pmf, u[1])

    def reset(self, key: jax.Array) -> DelayedState:
        """Starts the first episode. The stream releases invalid records for ``dmax_o`` steps."""
        cfg = self.config
        k_env, k_draw, key = jax.random.split(key, 3)
        env_state = self.env.reset(k_env)
        obs_delay, action_delay = self._episode_delays(jax.random.uniform(k_draw, (2,)))
        empty = self._empty_record(env_state.obs)
        zero_i = jnp.zeros((), jnp.int32)
        n_inbox = cfg.dmax_obs + 1
        # The first observation counts as sent at time 0 with no delay (slot 0 of the ring).
        inbox = Inbox(
            obs=jax.tree.map(
                lambda o: jnp.zeros((n_inbox, *o.shape), o.dtype).at[0].set(o), env_state.obs
            ),
            sent_at=jnp.full(n_inbox, -1, jnp.int32).at[0].set(0),
            delay=jnp.zeros(n_inbox, jnp.int32),
            valid=jnp.zeros(n_inbox, bool).at[0].set(True),
            reward=jnp.zeros(n_inbox, jnp.float32),
            last=jnp.zeros(n_inbox, bool).at[0].set(env_state.done),
            terminal=jnp.zeros(n_inbox, bool),
            executed_age=jnp.zeros(n_inbox, jnp.int32),
        )
        buffer = jnp.zeros((cfg.buffer_size, self.action_size), jnp.float32)
        core = DelayCore(
            env=env_state,
            key=key,
            time=zero_i,
            k=zero_i,
            action_buffer=buffer,
            action_delays=jnp.zeros(cfg.dmax_action, jnp.int32),
            episode_obs_delay=obs_delay,
            episode_action_delay=action_delay,
            inbox=inbox,
            pending=jax.tree.map(lambda x: jnp.zeros((cfg.dmax_obs, *x.shape), x.dtype), empty),
            last_age=zero_i,
            terminal_recorded=jnp.zeros((), bool),
        )
        info = GroundTruth(
            executed_action=jnp.zeros(self.action_size, jnp.float32),
            executed_age=zero_i,
            action_delay=zero_i,
            obs_delay=zero_i,
            env_stepped=jnp.zeros((), bool),
            true_obs=env_state.obs,
        )
        return DelayedState(
            obs=AgentObservation(
                latest=env_state.obs, age=zero_i, action_buffer=buffer, executed_age=zero_i
            ),
            reward=jnp.zeros((), jnp.float32),
            done=jnp.zeros((), bool),
            terminal=jnp.zeros((), bool),
            truncated=jnp.zeros((), bool),
            first=jnp.ones((), bool),
            record=empty,
            info=info,
            core=core,
        )

    def step(self, state: DelayedState, action: jax.Array) -> DelayedState:
        """Issues ``action`` (float32 ``[A]``) and advances one agent step; see module docstring."""
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (self.action_size,):
            raise ValueError(
                f"action must have shape ({self.action_size},) for one environment, got "
                f"{action.shape}; vmap the step over a batch"
            )
        cfg, core = self.config, state.core
        dmax_o, n = cfg.dmax_obs, cfg.buffer_size
        key, k_draw, k_reset = jax.random.split(core.key, 3)
        u = jax.random.uniform(k_draw, (4,))
        now = core.time + 1  # the agent's clock after this step
        start = state.done  # the agent saw the episode's end: this call starts the next one

        # Issue a_t; the executor applies the newest-issued action that has arrived.
        if cfg.action_mode == "per_episode":
            delta = core.episode_action_delay
        else:
            delta = quantile(self._action_pmf, u[0])
        actions = jnp.concatenate([core.action_buffer, action[None]])  # [N + 1, A], ages N..0
        delays = jnp.concatenate([core.action_delays, delta[None]])  # [dmax_a + 1], ages dmax_a..0
        executed_age = executed_age_of(delays)
        executed = actions[n - executed_age]

        # Physics, unless the environment's episode is over (then it stays frozen).
        env_over = core.env.done
        env_state = _where(env_over, core.env, self.env.step(core.env, executed))

        # Record k of the undelayed stream; release the one written dmax_o steps ago.
        record = StepRecord(
            obs=core.env.obs,
            reward=jnp.where(core.k == 0, 0.0, core.env.reward).astype(jnp.float32),
            first=core.k == 0,
            last=env_over,
            terminal=env_over & ~truncated(core.env),
            action=action,
            executed_age=executed_age,
            prev_executed_age=core.last_age,
            obs_age=state.obs.age,
            action_buffer=core.action_buffer,
            step=core.k,
            valid=~core.terminal_recorded,
        )
        if dmax_o > 0:
            slot = core.time % dmax_o
            released = _get(core.pending, slot)
            pending = _set(core.pending, slot, record)
        else:
            released, pending = record, core.pending

        # A new episode replaces the environment and the agent's per-episode state.
        fresh_env = self.env.reset(k_reset)
        next_env = _where(start, fresh_env, env_state)
        obs_delay_ep, action_delay_ep = self._episode_delays(u[2:])

        # Send o_{t+1} (or, for a new episode, its first observation with no delay).
        if cfg.obs_mode == "per_episode":
            omega = core.episode_obs_delay
        else:
            omega = quantile(self._obs_pmf, u[1])
        message = Inbox(
            obs=next_env.obs,
            sent_at=now,
            delay=jnp.where(start, 0, omega),
            valid=start | ~env_over,
            reward=jnp.where(start, 0.0, env_state.reward).astype(jnp.float32),
            last=next_env.done,
            terminal=terminated(next_env),
            executed_age=jnp.where(start, 0, executed_age),
        )
        inbox = core.inbox.replace(valid=core.inbox.valid & ~start)
        inbox = _set(inbox, now % (dmax_o + 1), message)

        # Receive: the newest-sent observation that has arrived.
        held, newly = receive(inbox, now, prev_sent_at=core.time - state.obs.age)
        held_at = inbox.sent_at[held]
        buffer = jnp.where(start, 0.0, actions[1:])

        return DelayedState(
            obs=AgentObservation(
                latest=_get(inbox.obs, held),
                age=now - held_at,
                action_buffer=buffer,
                executed_age=inbox.executed_age[held],
            ),
            reward=jnp.where(start, 0.0, jnp.sum(jnp.where(newly, inbox.reward, 0.0))),
            done=inbox.last[held],
            terminal=inbox.terminal[held],
            truncated=inbox.last[held] & ~inbox.terminal[held],
            first=start,
            record=released,
            info=GroundTruth(
                executed_action=executed,
                executed_age=executed_age,
                action_delay=delta,
                obs_delay=omega,
                env_stepped=~env_over,
                true_obs=next_env.obs,
            ),
            core=DelayCore(
                env=next_env,
                key=key,
                time=now,
                k=jnp.where(start, 0, core.k + 1),
                action_buffer=buffer,
                action_delays=jnp.where(start, 0, delays[1:]),
                episode_obs_delay=jnp.where(start, obs_delay_ep, core.episode_obs_delay),
                episode_action_delay=jnp.where(start, action_delay_ep, core.episode_action_delay),
                inbox=inbox,
                pending=pending,
                last_age=jnp.where(start, 0, executed_age),
                terminal_recorded=~start & (core.terminal_recorded | env_over),
            ),
        )
