"""The fidelity benchmark's fixed data: delayed episodes of a behaviour policy, recorded once.

``record`` runs ``E`` copies of a :class:`~delayjax.delays.DelayedEnv` for ``L`` agent steps in
one jitted scan and keeps, per step ``[E, L]``, the three views the benchmark needs:

* the relabelled undelayed stream (``stream``: the wrapper's released records, in the replay
  form of :meth:`DelayedDreamer.stream_record` without the latent) that every variant trains on;
* the agent's view at decision time ``t`` (``view``: held observation, its age, the action
  buffer and the executor's report; ``first``) and the behaviour's issued action ``a_t``;
* the ground truth: the true current observation ``o_t``, the reward ``r_{t-1}`` that came with
  it, the executed age ``e_t`` of step ``t`` and whether step ``t`` is a real step (``live``:
  false during the drain after an episode's end).

The behaviour policy is smoothed random noise, an AR(1) process per action dimension,
``u_t = rho u_{t-1} + sqrt(1 - rho²) s ε_t`` issued clipped to [-1, 1] (``u_0`` stationary):
white noise barely moves a cartpole or a walker, while a slowly varying action would make the
issued and the executed action nearly equal, hiding what the delay models are for. ``rho = 0.6``
keeps consecutive actions correlated (0.6) yet different: the std of ``u_t - u_{t-2}``, the
error of executing an action two steps old, is ``sqrt(2 (1 - rho²)) s ≈ 1.13 s``.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from delayjax.delays import DelayedEnv
from delayjax.delays.wrapper import AgentObservation
from delayjax.dreamer.delayed import stream_fields


@dataclass(frozen=True)
class Behaviour:
    """The AR(1) behaviour policy (module docstring): correlation ``rho`` in [0, 1), scale
    ``sigma`` > 0 of the unclipped process."""

    rho: float = 0.6
    sigma: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.rho < 1.0:
            raise ValueError(f"behaviour rho must be in [0, 1), got {self.rho}")
        if not self.sigma > 0:
            raise ValueError(f"behaviour sigma must be > 0, got {self.sigma}")

    def initial(self, key: jax.Array, shape: tuple[int, ...]) -> jax.Array:
        """A draw of the stationary law, ``N(0, s²)`` ``[*shape]``."""
        return self.sigma * jax.random.normal(key, shape)

    def next(self, u: jax.Array, key: jax.Array) -> jax.Array:
        """``u_{t+1}`` from ``u_t`` (unclipped)."""
        noise = jax.random.normal(key, u.shape)
        return self.rho * u + jnp.sqrt(1.0 - self.rho**2) * self.sigma * noise


@struct.dataclass
class Episodes:
    """Recorded steps of ``E`` delayed environments, every leaf ``[E, L, ...]`` (module doc).

    Attributes:
      stream: dict of replay fields (``obs``, ``action``, ``reward``, ``is_first``,
        ``is_last``, ``is_terminal``, ``valid``, ``executed_age``, ``prev_age``,
        ``action_buffer``) of the record released at each step.
      view: the ``AgentObservation`` before decision ``t``; first: bool, ``t`` starts an episode.
      action: ``[E, L, A]`` the issued action ``a_t`` (clipped).
      true_obs: ``o_t``; true_reward: float32 ``r_{t-1}`` (0 at an episode's start);
      true_age: int32 ``e_t``, the age of the action executed during step ``t``;
      live: bool, step ``t`` exists in the undelayed episode (not the drain after its end).
    """

    stream: dict
    view: AgentObservation
    first: jax.Array
    action: jax.Array
    true_obs: jax.Array
    true_reward: jax.Array
    true_age: jax.Array
    live: jax.Array

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.first.shape)


def record(
    env: DelayedEnv, behaviour: Behaviour, key: jax.Array, num_envs: int, steps: int
) -> Episodes:
    """``steps`` agent steps of ``num_envs`` copies of ``env`` under ``behaviour`` (jit it with
    the first, second, fourth and fifth arguments static). The wrapper starts a new episode
    after each one ends, so ``steps`` may span several."""
    A = env.action_size
    k_reset, k_u, k_run = jax.random.split(key, 3)
    state = jax.vmap(env.reset)(jax.random.split(k_reset, num_envs))
    u = behaviour.initial(k_u, (num_envs, A))

    def body(carry, k):
        state, u = carry
        action = jnp.clip(u, -1.0, 1.0)
        new = jax.vmap(env.step)(state, action)
        out = dict(
            stream=stream_fields(new.record),
            view=state.obs,
            first=state.first,
            action=action,
            true_obs=state.info.true_obs,
            true_reward=state.core.env.reward.astype(jnp.float32),
            true_age=new.info.executed_age.astype(jnp.int32),
            live=state.first | state.info.env_stepped,
        )
        return (new, behaviour.next(u, k)), out

    _, out = jax.lax.scan(body, (state, u), jax.random.split(k_run, steps))
    out = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), out)
    return Episodes(**out)


def recent_ages(true_age: jax.Array, count: int) -> jax.Array:
    """``[E, L, count]``: at decision ``t`` the true ages ``e_{t-count} .. e_{t-1}``, oldest first
    (0 before the recording began), as :meth:`DelayedDreamer.perceive` takes them."""
    E, L = true_age.shape
    padded = jnp.concatenate([jnp.zeros((E, count), true_age.dtype), true_age], 1)
    idx = jnp.arange(L)[:, None] + jnp.arange(count)[None]  # padded index of e_{t-count+i}
    return padded[:, idx]


def windows(stream: dict, key: jax.Array, batch: int, length: int, lo: int = 0) -> dict:
    """``batch`` replay windows ``[B, 1 + length]`` of the stream ``[E, L]``, each from a
    uniform environment and a uniform start in ``lo .. L - 1 - length`` (``lo``: skip the
    records the stream releases while it fills, ``dmax_o`` of them)."""
    E, L = stream["valid"].shape
    if not 0 <= lo <= L - 1 - length:
        raise ValueError(
            f"windows of {1 + length} records from index {lo} do not fit a stream of {L} steps"
        )
    k_env, k_start = jax.random.split(key)
    env = jax.random.randint(k_env, (batch,), 0, E)
    start = jax.random.randint(k_start, (batch,), lo, L - length)
    t = start[:, None] + jnp.arange(1 + length)[None]
    return jax.tree.map(lambda x: x[env[:, None], t], stream)


def with_latent(batch: dict, deter: int, stoch: int, dtype) -> dict:
    """The window with the zero start latent every variant starts from (no replay context)."""
    B, T1 = batch["valid"].shape
    return dict(
        batch,
        deter=jnp.zeros((B, T1, deter), dtype),
        stoch=jnp.zeros((B, T1, stoch), jnp.uint8),
    )


__all__ = ["Behaviour", "Episodes", "recent_ages", "record", "windows", "with_latent"]
