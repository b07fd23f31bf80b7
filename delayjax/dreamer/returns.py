"""λ-returns over one imagined sequence and DreamerV3's percentile return normaliser.

Conventions follow ``danijar/dreamerv3`` (HEAD ``dreamerv3/agent.py lambda_return``,
``imag_loss``; ``embodied/jax/utils.py Normalize`` with ``impl: perc``), re-indexed rlax style:
one sequence of length ``T``, batch with ``jax.vmap``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def lambda_return(
    rewards: jax.Array,
    continues: jax.Array,
    values: jax.Array,
    bootstrap: jax.Array,
    lam: float,
    discount: float = 1.0,
) -> jax.Array:
    """λ-returns ``R [T]`` of one sequence of states ``s_0 .. s_T``.

    Args:
      rewards: ``r_t [T]``, the reward of the transition ``s_t -> s_{t+1}``.
      continues: ``c_t [T]``, the continue flag (or predicted continue probability) of
        ``s_{t+1}``. In the recipe (``contdisc: True``) the continue target already contains
        the discount ``1 - 1/horizon``, so ``discount`` stays 1.
      values: ``v_t [T]``, values of ``s_0 .. s_{T-1}``; ``values[0]`` does not enter ``R``
        (it is the baseline of the advantage ``R_0 - v_0``).
      bootstrap: ``v_T []``, the value of the last state ``s_T``.
      lam: λ in ``[0, 1]``.
      discount: gamma, a constant factor on every continue.

    The recursion, computed backwards with ``lax.scan``::

      R_T = v_T
      R_t = r_t + gamma c_t ((1 - λ) v_{t+1} + λ R_{t+1}),   t = T-1 .. 0

    λ = 1 gives the discounted Monte Carlo return bootstrapped at ``v_T``, λ = 0 the one-step
    TD target ``r_t + gamma c_t v_{t+1}``. DreamerV3's arrays of length ``H+1`` map as
    ``rewards = rew[1:]``, ``continues = con[1:]``, ``values = val[:-1]``,
    ``bootstrap = val[-1]``.
    """
    next_values = jnp.concatenate([values[1:], jnp.asarray(bootstrap, values.dtype)[None]])
    live = discount * continues

    def step(carry: jax.Array, inputs: tuple[jax.Array, ...]) -> tuple[jax.Array, jax.Array]:
        r, g, v_next = inputs
        ret = r + g * ((1.0 - lam) * v_next + lam * carry)
        return ret, ret

    init = jnp.asarray(bootstrap, next_values.dtype)
    _, returns = jax.lax.scan(step, init, (rewards, live, next_values), reverse=True)
    return returns


class ReturnNormState(NamedTuple):
    """EMA of the low and high percentiles of the λ-returns (scalars)."""

    lo: jax.Array
    hi: jax.Array


def return_norm_init(dtype: jnp.dtype = jnp.float32) -> ReturnNormState:
    """Zero-initialised state (DreamerV3 starts both EMAs at 0, without debiasing)."""
    return ReturnNormState(lo=jnp.zeros((), dtype), hi=jnp.zeros((), dtype))


def return_norm_update(
    state: ReturnNormState,
    returns: jax.Array,
    rate: float = 0.01,
    low: float = 5.0,
    high: float = 95.0,
) -> ReturnNormState:
    """``lo <- (1 - rate) lo + rate P_low(returns)``, same for ``hi``; percentiles over all of
    ``returns [...]`` (linear interpolation, as ``numpy.percentile``). No gradient flows."""
    returns = jax.lax.stop_gradient(returns)
    p_lo, p_hi = jnp.percentile(returns, jnp.asarray([low, high]))
    lo = (1.0 - rate) * state.lo + rate * p_lo.astype(state.lo.dtype)
    hi = (1.0 - rate) * state.hi + rate * p_hi.astype(state.hi.dtype)
    return ReturnNormState(lo=lo, hi=hi)


def return_norm_scale(state: ReturnNormState, limit: float = 1.0) -> jax.Array:
    """``max(limit, hi - lo)``, a stop-gradient scalar."""
    return jax.lax.stop_gradient(jnp.maximum(limit, state.hi - state.lo))


def return_norm_apply(state: ReturnNormState, x: jax.Array, limit: float = 1.0) -> jax.Array:
    """``x / max(limit, hi - lo)``. DreamerV3 applies it to advantages ``R_t - v_t`` (no offset),
    after updating the state with the current batch of returns."""
    return x / return_norm_scale(state, limit)


def replay_lambda_return(
    rewards: jax.Array,
    is_last: jax.Array,
    is_terminal: jax.Array,
    bootstrap: jax.Array,
    lam: float,
    discount: float,
) -> jax.Array:
    """λ-returns ``R [T-1]`` of a replayed sequence of records ``0 .. T-1`` (the replay critic).

    Args:
      rewards: ``r_t [T]``, the reward received on arriving at record ``t`` (DreamerV3's
        record convention, so ``r_0`` is unused).
      is_last, is_terminal: bool ``[T]`` flags of the records.
      bootstrap: ``b_t [T]``, a value estimate of record ``t`` (in the recipe: the imagined
        λ-return started from it).
      lam, discount: λ and gamma.

    The recursion (``danijar/dreamerv3`` HEAD ``agent.py lambda_return``), backwards::

      R_{T-1} = b_{T-1}
      R_t = r_{t+1} + g_t ((1 - l_t) b_{t+1} + l_t R_{t+1}),   t = T-2 .. 0
      g_t = gamma (1 - terminal_{t+1}),   l_t = λ (1 - last_{t+1})

    so the return never looks past an episode end: it bootstraps from ``b`` there. The
    returned ``R_0 .. R_{T-2}`` are meaningful where ``is_last[t]`` is False (weight the loss
    with ``1 - is_last[:-1]``).
    """
    live = discount * (1.0 - is_terminal[1:].astype(rewards.dtype))
    cont = lam * (1.0 - is_last[1:].astype(rewards.dtype))

    def step(carry: jax.Array, inputs: tuple[jax.Array, ...]) -> tuple[jax.Array, jax.Array]:
        r, g, lam_t, b = inputs
        ret = r + g * ((1.0 - lam_t) * b + lam_t * carry)
        return ret, ret

    init = bootstrap[-1]
    _, returns = jax.lax.scan(step, init, (rewards[1:], live, cont, bootstrap[1:]), reverse=True)
    return returns
