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
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from delayjax._checks import positive_int
from delayjax.delays.distributions import check_dmax, constant, quantile, validate_pmf
from delayjax.envs.protocol import Env, terminated, truncated
from delayjax.envs.protocol import tree_where as _where

Mode = Literal["per_message", "per_episode"]
MODES = ("per_message", "per_episode")

DelaySpec = int | Sequence[float] | np.ndarray | jax.Array


MAX_DELAY = 1000  # agent steps; a larger dmax is almost surely a units mistake


def _as_pmf(spec: DelaySpec, dmax: int | None, channel: str) -> tuple[float, ...]:
    """A constant delay (an integer, also a 0-d array) or a pmf, validated, as a hashable tuple."""
    if np.ndim(spec) == 0:
        value = np.asarray(spec).item()
        if isinstance(value, bool) or not float(value).is_integer():
            raise ValueError(f"{channel} delay must be a whole number of steps, got {spec!r}")
        value = int(value)
        if value < 0:
            raise ValueError(f"{channel} delay must be non-negative, got {value}")
        if dmax is not None and value > dmax:
            raise ValueError(f"{channel} delay: constant delay {value} exceeds dmax={dmax}")
        if value > MAX_DELAY:
            raise ValueError(f"{channel} delay: {value} exceeds {MAX_DELAY} agent steps")
        spec = constant(value, dmax)
    try:
        pmf = tuple(float(p) for p in validate_pmf(spec, dmax))
    except ValueError as err:
        raise ValueError(f"{channel} delay: {err}") from None
    if len(pmf) - 1 > MAX_DELAY:
        raise ValueError(f"{channel} delay: dmax={len(pmf) - 1} exceeds {MAX_DELAY} agent steps")
    return pmf


@dataclass(frozen=True)
class DelayConfig:
    """Delay laws of both channels, validated at construction.

    Attributes:
      obs_delay: observation delay ``D_o``: an int (constant) or a pmf over ``0..dmax_o``.
      action_delay: action delay ``D_a``: an int or a pmf over ``0..dmax_a``.
      obs_mode / action_mode: ``"per_message"`` (a fresh delay for every message) or
        ``"per_episode"`` (one delay per episode).
      dmax_obs / dmax_action: optional; if given they must match the pmfs' lengths.
    """

    obs_delay: DelaySpec = 0
    action_delay: DelaySpec = 0
    obs_mode: Mode = "per_message"
    action_mode: Mode = "per_message"
    dmax_obs: int | None = None
    dmax_action: int | None = None

    def __post_init__(self) -> None:
        for name in ("dmax_obs", "dmax_action"):
            if getattr(self, name) is not None:
                check_dmax(getattr(self, name), name)
        object.__setattr__(self, "obs_delay", _as_pmf(self.obs_delay, self.dmax_obs, "observation"))
        object.__setattr__(
            self, "action_delay", _as_pmf(self.action_delay, self.dmax_action, "action")
        )
        object.__setattr__(self, "dmax_obs", len(self.obs_delay) - 1)
        object.__setattr__(self, "dmax_action", len(self.action_delay) - 1)
        for name in ("obs_mode", "action_mode"):
            if getattr(self, name) not in MODES:
                raise ValueError(
                    f"{name}={getattr(self, name)!r} is not a delay mode; valid choices: "
                    f"{', '.join(MODES)}"
                )

    @property
    def buffer_size(self) -> int:
        """``N = dmax_o + dmax_a``: how many issued actions the agent's action buffer holds."""
        return self.dmax_obs + self.dmax_action


@struct.dataclass
class AgentObservation:
    """What a (non-oracle) agent sees at step ``t``.

    Attributes:
      latest: ``o_{t-age}``, the newest-emitted observation that has arrived (the env's obs pytree).
      age: int32 ``[]`` in ``0..dmax_o``.
      action_buffer: float32 ``[N, A]``: ``a_{t-N} .. a_{t-1}``, oldest first (zeros before the
        episode).
      executed_age: int32 ``[]``: the executor's report that came with ``latest``: the age of the
        action applied during step ``t-age-1`` (0 for the episode's first observation).
    """

    latest: Any
    age: jax.Array
    action_buffer: jax.Array
    executed_age: jax.Array


@struct.dataclass
class StepRecord:
    """Record ``k`` of the relabelled undelayed stream (DreamerV3's convention).

    Attributes:
      obs: ``o_k``.
      reward: ``r_{k-1}``, the reward that came with ``o_k`` (0 when ``first``).
      first / last / terminal: bool ``[]``: ``k = 0``; ``o_k`` ends the episode; it ends it in a
        terminal state (not by a time limit).
      action: ``[A]`` ``a_k``, the action issued after ``o_k``.
      executed_age: int32 ``[]`` ``e_k``, age of the action the executor applied during step ``k``
        (reported with ``o_{k+1}``; the executor's choice with no physics when ``last``).
      prev_executed_age: int32 ``[]`` ``e_{k-1}``, the report that came with ``o_k`` (0 when
        ``first``: before the episode the default action, of age 0, is held).
      obs_age: int32 ``[]`` age of the observation the agent held when it issued ``a_k``.
      action_buffer: ``[N, A]`` the ``N`` actions issued before ``a_k``, oldest first.
      step: int32 ``[]`` ``k``, steps since the episode began.
      valid: bool ``[]``: this is a real record (false while the stream fills and after ``last``).
    """

    obs: Any
    reward: jax.Array
    first: jax.Array
    last: jax.Array
    terminal: jax.Array
    action: jax.Array
    executed_age: jax.Array
    prev_executed_age: jax.Array
    obs_age: jax.Array
    action_buffer: jax.Array
    step: jax.Array
    valid: jax.Array


@struct.dataclass
class GroundTruth:
    """Ground truth of the ``step`` call just made; not for non-oracle agents.

    Attributes:
      executed_action: ``[A]`` the action applied (``ã_t``).
      executed_age: int32 ``[]`` ``e_t``.
      action_delay: int32 ``[]`` delay drawn for the action issued by this call (on a call that
        starts an episode the action is ignored and the draw unused).
      obs_delay: int32 ``[]`` delay drawn for the observation emitted by this call (unused when
        ``env_stepped`` is false: the drain, or a call that starts an episode).
      env_stepped: bool ``[]`` the environment stepped (false once its episode has ended).
      true_obs: the undelayed current observation ``o_{t+1}`` of the underlying environment.
    """

    executed_action: jax.Array
    executed_age: jax.Array
    action_delay: jax.Array
    obs_delay: jax.Array
    env_stepped: jax.Array
    true_obs: Any


@struct.dataclass
class Inbox:
    """Observation messages of the last ``dmax_o + 1`` agent steps, a ring indexed by emission time.

    Slot ``s`` holds the message sent at the latest time ``τ ≡ s (mod dmax_o + 1)``; ``valid`` is
    false for slots of steps that sent nothing or of an earlier episode. Fields: ``[dmax_o + 1]``.
    """

    obs: Any
    sent_at: jax.Array
    delay: jax.Array
    valid: jax.Array
    reward: jax.Array
    last: jax.Array
    terminal: jax.Array
    executed_age: jax.Array


@struct.dataclass
class DelayCore:
    """Internal state of ``DelayedEnv``.

    Attributes:
      env: the wrapped environment's state (frozen once its episode has ended).
      key: the wrapper's PRNG key.
      time: int32 ``[]`` agent steps since ``reset`` (across episodes): the clock of the rings.
      k: int32 ``[]`` steps since the episode began.
      action_buffer: ``[N, A]`` the last ``N`` issued actions, oldest first.
      action_delays: int32 ``[dmax_a]`` the delays of the last ``dmax_a`` issued actions.
      episode_obs_delay / episode_action_delay: int32 ``[]`` delays of ``per_episode`` mode.
      inbox: observation messages in flight or recently received.
      pending: ``StepRecord`` ring ``[dmax_o]``: slot ``τ mod dmax_o`` holds the record written at
        time ``τ``, released ``dmax_o`` steps later.
      last_age: int32 ``[]`` the executed age of the previous step of this episode (0 first).
      terminal_recorded: bool ``[]`` the record of the final observation has been written.
    """

    env: Any
    key: jax.Array
    time: jax.Array
    k: jax.Array
    action_buffer: jax.Array
    action_delays: jax.Array
    episode_obs_delay: jax.Array
    episode_action_delay: jax.Array
    inbox: Inbox
    pending: StepRecord
    last_age: jax.Array
    terminal_recorded: jax.Array


@struct.dataclass
class DelayedState:
    """State of ``DelayedEnv`` (follows the ``Env`` protocol: ``obs``, ``reward``, ``done``).

    Attributes:
      obs: ``AgentObservation``.
      reward: float32 ``[]`` rewards carried by the observations received this step.
      done: bool ``[]`` the held observation is the episode's last.
      terminal: bool ``[]`` ``done`` in a terminal state (bootstrapping stops).
      truncated: bool ``[]`` ``done`` by a time limit (``done & ~terminal``).
      first: bool ``[]`` this state begins an episode.
      record: ``StepRecord`` released by this step (check ``record.valid``).
      info: ``GroundTruth``.
      core: ``DelayCore``.
    """

    obs: AgentObservation
    reward: jax.Array
    done: jax.Array
    terminal: jax.Array
    truncated: jax.Array
    first: jax.Array
    record: StepRecord
    info: GroundTruth
    core: DelayCore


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
