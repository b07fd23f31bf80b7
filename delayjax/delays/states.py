"""The pytrees of ``DelayedEnv``: what the agent sees, the undelayed records, ground truth, and the
wrapper's internal state (the observation inbox ring and the pending-record ring).

Shapes are per environment (unbatched): ``A`` is the action size, ``N = dmax_o + dmax_a`` the
action buffer's length; times and ages count agent steps.
"""

from __future__ import annotations

from typing import Any

import jax
from flax import struct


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
