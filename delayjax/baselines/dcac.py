"""Delay-Correcting Actor-Critic (Bouteiller et al., ICLR 2021) on delayjax's delay semantics.

Pure math over ONE replay window, rlax style; batch with ``jax.vmap``. Every function is jittable
(masks over the window, no dynamic slicing).

Window. ``L = n + 1`` consecutive agent steps ``x_0 .. x_n`` of the agent-side stream of
``DelayedEnv`` (``state.obs``, ``state.reward``, ``state.first``, ``state.done`` as ``last``,
``state.terminal`` after each ``step`` call; not the relabelled ``StepRecord`` stream). Index ``j``
holds ``x_j = (o_{j-ω_j}, ω_j, buffer_j, e_j)`` with ``ω_j = obs.age``, ``e_j =
obs.executed_age`` and ``buffer_j = a_{j-N} .. a_{j-1}`` (``[N, A]``, oldest first,
``N = dmax_o + dmax_a``), the reward ``r_j`` that arrived with ``x_j`` (so ``reward[0]`` belongs to
the step before the window), the flags of ``x_j`` and the action ``a_j`` issued after seeing it.
DCAC resamples ``a_0 .. a_{n-1}`` from the current policy and keeps everything else.

Which steps a resampled action can influence. ``step`` number ``t`` (from ``x_t``, issuing
``a_t``) applies ``a_{t-e}`` with ``e`` its executed age, emits ``o_{t+1}`` at time ``t + 1``
carrying ``e``. So ``x_j`` holds the observation emitted by step ``j - ω_j - 1``, which applied
action index ``i_j = j - ω_j - 1 - e_j``. The applied index never decreases over env steps
(newest-arrived rule for actions) and the held emission time never decreases (newest-arrived
rule for observations), so ``o_{j-ω_j}`` depends on no action issued after ``a_{i_j}``. Hence
``x_j`` is influenced by a resampled action iff ``i_j >= 0``; its reward (the rewards of the
observations received with it, all emitted no later) and its flags likewise. Within an episode
``i_j`` is non-decreasing in ``j``, so the influenced steps form a suffix of the window. The
episode's first observation counts as emitted at time 0 with report 0 (``i_j = -1``); a step
that starts a new episode inside the window gets ``i_j = j - 1`` and is excluded by ``n_star``.

Differences from ``rmst/rlrd`` (``rlrd/dcac.py``, ``rlrd/wrappers_rd.py``):

* rlrd's wrapper adds one step of action delay, so its ``x_1`` is never influenced and its
  horizon is ``>= 0``. Here ``ω_1 = e_1 = 0`` means ``x_1`` holds ``o_1 = f(o_0, a_0)``:
  ``n* = -1``, a window with no unbiased target, which the caller must mask.
* rlrd's backward loop adds ``gamma^{n*+1}(c r_{n*+1} - alpha log π_{n*+1})`` to windows whose
  ``n*`` is below the batch maximum; ``value_target`` and ``actor_objective`` implement the formula.
* Bootstrapping stops at ``terminal`` only; a time-limit ``last`` still bootstraps.
* Buffers are oldest first (rlrd: newest first) and windows may cross episode boundaries (rlrd
  clears them at ``done``); ``n_star`` stops at them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Scalar = float | jax.Array


def influenced(obs_age: jax.Array, executed_age: jax.Array) -> jax.Array:
    """Whether ``x_j`` (its observation, reward and flags) depends on a resampled action.

    ``influenced_j = (j - ω_j - 1 - e_j) >= 0``: the observation held at step ``j`` was emitted
    by env step ``j - ω_j - 1``, which applied ``a_{j - ω_j - 1 - e_j}`` (module docstring).
    Meaningful within ``x_0``'s episode only.

    Args:
      obs_age: int ``[L]`` ``ω_j``.
      executed_age: int ``[L]`` ``e_j``, the executor report held with ``x_j``.
    Returns:
      bool ``[L]``; index 0 is never influenced (ages are non-negative).
    """
    j = jnp.arange(obs_age.shape[0])
    return j - obs_age - 1 - executed_age >= 0


def n_star(
    obs_age: jax.Array, executed_age: jax.Array, first: jax.Array, last: jax.Array
) -> jax.Array:
    """The DCAC horizon ``n*`` of one window: ``x_1 .. x_{n*+1}`` are uninfluenced.

    With ``usable_j = ~influenced_j & ~first_j & ~any(last_{0..j-1})`` (``x_j`` is in ``x_0``'s
    episode: a ``first`` at ``j >= 1`` starts a new one, a ``last`` before ``j`` ended it) and
    ``m`` the length of the leading run of usable steps ``x_1, x_2, ...``::

      n* = min(m, n) - 1   in {-1, ..., n - 1}

    ``n* = -1`` marks a window with no unbiased target: either ``x_1`` is influenced by
    ``a_0`` (``ω_1 = e_1 = 0``) or ``x_0`` is ``last`` (its action is ignored) or ``x_1`` is
    ``first``. Use ``n_star >= 0`` as the loss mask. Only ``x_{n*+1}`` can be ``last`` among
    ``x_0 .. x_{n*+1}``. On ``DelayedEnv`` windows ``i_j >= j - 1 - N`` (``ω <= dmax_o``,
    ``e <= dmax_a``), so ``n* <= N - 1``: windows longer than ``L = N + 1`` add nothing.

    Args:
      obs_age, executed_age: int ``[L]``.
      first, last: bool ``[L]`` flags of ``x_j``.
    Returns:
      int32 ``[]``.
    """
    ended_before = jnp.cumsum(last.astype(jnp.int32)) - last.astype(jnp.int32) > 0
    usable = ~influenced(obs_age, executed_age) & ~first & ~ended_before
    m = jnp.sum(jnp.cumprod(usable[1:].astype(jnp.int32)))  # leading run; at most n
    return (m - 1).astype(jnp.int32)


def resampled_buffer(buffer: jax.Array, actions: jax.Array, j: jax.Array | int) -> jax.Array:
    """``x_j``'s action buffer with ``a_0 .. a_{j-1}`` replaced by the resampled actions.

    Slot ``s`` of ``buffer`` (``[N, A]``, oldest first) holds ``a_{j-N+s}``; the slots with
    ``k = j - N + s >= 0`` (the last ``min(j, N)``) become ``actions[k]``. Differentiable in
    ``actions``; only ``actions[:j]`` are read, so inside a ``lax.scan`` that samples
    ``a^π_j ~ π(·|x^π_j)`` step by step the later rows may hold anything.

    Args:
      buffer: ``[N, A]`` the recorded buffer of ``x_j``.
      actions: ``[n, A]`` resampled ``a^π_0 .. a^π_{n-1}``.
      j: int ``[]`` window index of ``x_j``, ``0 <= j <= n``.
    Returns:
      ``[N, A]`` the buffer of ``x^π_j``.
    """
    if actions.shape[0] == 0:  # a window of one step: nothing to resample
        return buffer
    n_slots = buffer.shape[0]
    k = j - n_slots + jnp.arange(n_slots)
    taken = jnp.take(actions, jnp.clip(k, 0, actions.shape[0] - 1), axis=0)
    return jnp.where((k >= 0)[:, None], taken.astype(buffer.dtype), buffer)


def resample_buffers(buffers: jax.Array, actions: jax.Array) -> jax.Array:
    """Resampled window buffers: row ``j`` is ``resampled_buffer(buffers[j], actions, j)``.

    Args:
      buffers: ``[L, N, A]`` recorded buffers of ``x_0 .. x_n``.
      actions: ``[L - 1, A]`` resampled ``a^π_0 .. a^π_{n-1}``.
    Returns:
      ``[L, N, A]``; row 0 unchanged. Rows past an episode boundary are meaningless (masked by
      ``n_star``).
    """
    steps = jnp.arange(buffers.shape[0])
    return jax.vmap(resampled_buffer, in_axes=(0, None, 0))(buffers, actions, steps)


def _truncated_return(
    instant: jax.Array,
    bootstrap: jax.Array,
    terminal: jax.Array,
    n_star: jax.Array,
    gamma: Scalar,
) -> jax.Array:
    """``Σ_{j=0}^{n*} gamma^j instant_j + gamma^{n*+1} (1 - terminal_{n*+1}) bootstrap_{n*+1}``."""
    steps = jnp.arange(instant.shape[0])
    discounts = jnp.asarray(gamma, instant.dtype) ** steps.astype(instant.dtype)
    head = jnp.sum(jnp.where(steps <= n_star, discounts * instant, 0.0))
    at_end = steps == n_star + 1
    tail = jnp.sum(jnp.where(at_end, discounts * (1.0 - terminal) * bootstrap, 0.0))
    return head + tail


def value_target(
    reward: jax.Array,
    log_prob: jax.Array,
    bootstrap: jax.Array,
    terminal: jax.Array,
    n_star: jax.Array,
    gamma: Scalar,
    reward_scale: Scalar = 1.0,
    entropy_scale: Scalar = 1.0,
) -> jax.Array:
    """DCAC's critic target for ``V(x_0)``::

      v̂ = Σ_{j=0}^{n*} gamma^j (c r_{j+1} - alpha log π(a^π_j|x^π_j))
          + gamma^{n*+1} (1 - terminal_{n*+1}) bootstrap_{n*+1}

    Args:
      reward: ``[L]``, ``reward[j] = r_j`` arrived with ``x_j`` (``reward[0]`` unused).
      log_prob: ``[L]`` ``log π(a^π_j|x^π_j)`` of the resampled actions (last entry unused).
      bootstrap: ``[L]`` ``min_k V̄_k(x^π_j)`` of the target critics on resampled buffers (only
        ``j = n* + 1`` is read).
      terminal: bool ``[L]`` ``x_j`` ends the episode in a terminal state.
      n_star: int ``[]`` from ``n_star``; at ``-1`` the result is finite but meaningless.
      gamma, reward_scale (``c``), entropy_scale (``alpha``): scalars.
    Returns:
      ``[]``. Gradients are not stopped; a critic loss wants ``stop_gradient``.
    """
    next_reward = jnp.concatenate([reward[1:], jnp.zeros_like(reward[:1])])
    instant = reward_scale * next_reward - entropy_scale * log_prob
    return _truncated_return(instant, bootstrap, terminal.astype(instant.dtype), n_star, gamma)


def actor_objective(
    log_prob: jax.Array,
    value: jax.Array,
    terminal: jax.Array,
    n_star: jax.Array,
    gamma: Scalar,
    entropy_scale: Scalar = 1.0,
) -> jax.Array:
    """DCAC's actor objective (to be maximised)::

      J = Σ_{j=0}^{n*} gamma^j (-alpha log π(a^π_j|x^π_j))
          + gamma^{n*+1} (1 - terminal_{n*+1}) value_{n*+1}

    Args:
      log_prob: ``[L]`` ``log π(a^π_j|x^π_j)`` of reparameterised resampled actions.
      value: ``[L]`` ``min_k V_k(x^π_j)`` of the (non-target) critics on the resampled buffers,
        differentiable in the resampled actions (only ``j = n* + 1`` is read).
      terminal: bool ``[L]``.
      n_star: int ``[]``; at ``-1`` the result is finite but meaningless.
      gamma, entropy_scale (``alpha``): scalars.
    Returns:
      ``[]``.
    """
    instant = -entropy_scale * log_prob
    return _truncated_return(instant, value, terminal.astype(instant.dtype), n_star, gamma)
