"""TRPO pieces for the D-TRPO baseline (Liotet et al., IJCNN 2021): GAE, diagonal Gaussians,
conjugate gradient and one trust-region policy step, as pure, jit-able functions.

The update follows the paper's code (``pierresdr/belief_rpz_dmdp_ijcnn_2021``,
``algorithm/dtrpo.py: update_pi, hessian_vector_product``; ``utils/DTRPOCore.py:
conjugate_gradients``), itself Spinning Up's TRPO: natural gradient by conjugate gradient on
Fisher-vector products (the Hessian of the mean KL, plus damping), a full step scaled to the
quadratic KL model's boundary, then a backtracking line search on the exact KL and surrogate.
Sequence functions act on ONE sequence (rlax style); batch them with ``jax.vmap``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

Params = Any  # a pytree of arrays
_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------- advantages


def generalized_advantage(
    reward: jax.Array, discount: jax.Array, value: jax.Array, lam: float | jax.Array
) -> tuple[jax.Array, jax.Array]:
    """GAE(λ) advantages and value targets of one sequence of ``T`` transitions.

    Args:
      reward: ``r_t [T]``, the reward of transition ``t``.
      discount: ``g_t [T]``, ``gamma * (1 - terminal_t)``, and 0 on a transition whose next
        state belongs to another episode (the caller's job: the recursion below then never
        looks across the episode end). For a time-limit cut, fold ``gamma V(s_final)`` into
        ``r_t`` and set ``g_t = 0``.
      value: ``V_t [T + 1]``, value estimates of ``s_0 .. s_T`` (``V_T`` is the bootstrap).
      lam: λ in ``[0, 1]``.

    The recursion, computed backwards with ``lax.scan``::

      δ_t = r_t + g_t V_{t+1} - V_t
      A_T = 0,   A_t = δ_t + g_t λ A_{t+1},   t = T-1 .. 0
      target_t = A_t + V_t

    λ = 1 gives the discounted Monte Carlo return minus ``V_t`` (bootstrapped at ``V_T``),
    λ = 0 the TD error. Returns ``(advantage [T], target [T])``, in reward units. (The paper's
    buffer regresses the value on the discounted reward-to-go instead of ``A + V``; both agree
    at λ = 1.)
    """
    delta = reward + discount * value[1:] - value[:-1]
    decay = discount * lam

    def step(carry: jax.Array, inputs: tuple[jax.Array, jax.Array]) -> tuple[jax.Array, ...]:
        d, c = inputs
        adv = d + c * carry
        return adv, adv

    init = jnp.zeros((), delta.dtype)
    _, advantage = jax.lax.scan(step, init, (delta, decay), reverse=True)
    return advantage, advantage + value[:-1]


# ---------------------------------------------------------------------------- diagonal Gaussians


def diag_gaussian_log_prob(mean: jax.Array, log_std: jax.Array, x: jax.Array) -> jax.Array:
    """``log N(x; mean, diag(exp(2 log_std)))``, summed over the last axis: ``[..., A] -> [...]``.

    ``sum_A [-((x - mean) / std)^2 / 2 - log_std - log(2π) / 2]`` (arguments broadcast).
    """
    z = (x - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * jnp.square(z) - log_std - 0.5 * _LOG_2PI, axis=-1)


def diag_gaussian_kl(
    mean0: jax.Array, log_std0: jax.Array, mean1: jax.Array, log_std1: jax.Array
) -> jax.Array:
    """``KL(p0 || p1)`` of two diagonal Gaussians, summed over the last axis (nats): ``[...]``.

    ``sum_A [log_std1 - log_std0 + (std0^2 + (mean0 - mean1)^2) / (2 std1^2) - 1/2]``.
    """
    var_ratio = jnp.exp(2.0 * (log_std0 - log_std1))
    mahalanobis = jnp.square((mean0 - mean1) * jnp.exp(-log_std1))
    return jnp.sum(log_std1 - log_std0 + 0.5 * (var_ratio + mahalanobis) - 0.5, axis=-1)


def diag_gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Differential entropy ``sum_A [log_std + (1 + log 2π) / 2]`` (nats): ``[..., A] -> [...]``."""
    return jnp.sum(log_std + 0.5 * (1.0 + _LOG_2PI), axis=-1)


# ---------------------------------------------------------------------------- linear algebra


def conjugate_gradient(
    matvec: Callable[[jax.Array], jax.Array],
    b: jax.Array,
    iters: int = 10,
    tol: float = 1e-10,
) -> jax.Array:
    """Approximate solution ``x [n]`` of ``M x = b`` for a symmetric positive definite ``M``.

    Args:
      matvec: ``v [n] -> M v [n]`` (flat vectors; ravel pytrees with ``ravel_pytree``).
      b: ``[n]``.
      iters: a fixed number of iterations (``lax.fori_loop``; exact after ``n`` in exact
        arithmetic).
      tol: stop once the squared residual ``r.r`` falls below it: later iterations are masked
        (no update, no 0/0), so the result is that of the paper's early ``break``.

    From ``x_0 = 0``, ``r_0 = p_0 = b``::

      a_k = r_k.r_k / p_k.M p_k,   x_{k+1} = x_k + a_k p_k,   r_{k+1} = r_k - a_k M p_k
      b_k = r_{k+1}.r_{k+1} / r_k.r_k,   p_{k+1} = r_{k+1} + b_k p_k

    ``matvec`` is still evaluated on masked iterations (a fixed trip count keeps it jit-able
    and differentiable).
    """

    def body(_: int, carry: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
        x, r, p, rr = carry
        live = rr >= tol
        mp = matvec(p)
        alpha = jnp.where(live, rr / jnp.where(live, jnp.vdot(p, mp), 1.0), 0.0)
        x = x + alpha * p
        r = r - alpha * mp
        rr_new = jnp.vdot(r, r)
        beta = rr_new / jnp.where(live, rr, 1.0)
        p = jnp.where(live, r + beta * p, p)
        rr = jnp.where(live, rr_new, rr)
        return x, r, p, rr

    init = (jnp.zeros_like(b), b, b, jnp.vdot(b, b))
    x, _, _, _ = jax.lax.fori_loop(0, iters, body, init)
    return x


def fisher_vector_product(
    kl: Callable[[Params], jax.Array], params: Params, damping: float = 0.0
) -> Callable[[jax.Array], jax.Array]:
    """``v [n] -> (H + damping I) v [n]``, ``H`` the Hessian of ``kl`` at ``params`` (flattened
    with ``ravel_pytree``), as the ``jax.jvp`` of ``jax.grad(kl)`` (forward over reverse).

    With ``kl(θ) = mean KL(π_old || π_θ)`` and ``π_old = π_params`` this is the Fisher
    information of the policy at ``params`` (the paper's ``hessian_vector_product``).
    """
    flat, unravel = ravel_pytree(params)
    grad_kl = jax.grad(lambda v: kl(unravel(v)))

    def fvp(v: jax.Array) -> jax.Array:
        return jax.jvp(grad_kl, (flat,), (v,))[1] + damping * v

    return fvp


# ---------------------------------------------------------------------------- TRPO step


def trpo_step(
    params: Params,
    surrogate: Callable[[Params], jax.Array],
    kl: Callable[[Params], jax.Array],
    max_kl: float = 0.01,
    cg_iters: int = 10,
    damping: float = 0.1,
    backtrack_iters: int = 10,
    backtrack_ratio: float = 0.8,
) -> tuple[Params, dict[str, jax.Array]]:
    """One TRPO policy update (maximises ``surrogate`` subject to ``kl <= max_kl``).

    Args:
      params: the current (old) policy parameters, any pytree.
      surrogate: ``θ -> L(θ)`` to maximise, e.g. ``mean(exp(log π_θ(a|x) - log π_old(a|x)) A)``
        with the old log-probs and advantages held fixed inside it.
      kl: ``θ -> mean KL(π_old || π_θ)`` with ``π_old`` fixed (0 at ``params``).
      max_kl: the trust region δ (nats).
      cg_iters, damping: conjugate-gradient iterations on ``(H + damping I) x = g``.
      backtrack_iters, backtrack_ratio: line search over fractions ``ratio^j``,
        ``j = 0 .. backtrack_iters - 1``.

    With ``g = ∇L(params)`` and ``x ≈ (H + damping I)^{-1} g``, the full step is
    ``s = sqrt(2 max_kl / (x.(H + damping I)x)) x`` (the quadratic KL model equals ``max_kl``
    on it). The first ``θ_j = params + ratio^j s`` with ``kl(θ_j) <= max_kl`` and
    ``L(θ_j) > L(params)`` is accepted (a ``lax.while_loop``, which stops there); if none is,
    ``params`` come back unchanged.

    Returns ``(new_params, info)``; ``info`` scalars: ``accepted`` (bool), ``kl`` (of the new
    params, 0 if rejected), ``improvement`` (``L(new) - L(params)``, 0 if rejected),
    ``step_fraction`` (``ratio^j``, 0 if rejected), ``expected_improvement`` (``g.s``, the
    linear model's gain of the full step), ``step_norm`` (``|new - params|``).
    """
    flat, unravel = ravel_pytree(params)

    def surrogate_flat(v: jax.Array) -> jax.Array:
        return surrogate(unravel(v))

    def kl_flat(v: jax.Array) -> jax.Array:
        return kl(unravel(v))

    loss0, grad = jax.value_and_grad(surrogate_flat)(flat)
    fvp = fisher_vector_product(kl, params, damping)
    direction = conjugate_gradient(fvp, grad, cg_iters)
    shs = jnp.vdot(direction, fvp(direction))
    full_step = jnp.sqrt(2.0 * max_kl / (shs + 1e-8)) * direction

    def cond(carry: tuple[jax.Array, ...]) -> jax.Array:
        j, accepted = carry[0], carry[1]
        return jnp.logical_and(jnp.logical_not(accepted), j < backtrack_iters)

    def body(carry: tuple[jax.Array, ...]) -> tuple[jax.Array, ...]:
        j = carry[0]
        fraction = jnp.asarray(backtrack_ratio, flat.dtype) ** j
        candidate = flat + fraction * full_step
        kl_j = kl_flat(candidate)
        gain = surrogate_flat(candidate) - loss0
        ok = (kl_j <= max_kl) & (gain > 0) & jnp.isfinite(kl_j) & jnp.isfinite(gain)
        return j + 1, ok, fraction, kl_j, gain

    zero = jnp.zeros((), flat.dtype)
    init = (jnp.zeros((), jnp.int32), jnp.zeros((), bool), zero, zero, zero)
    _, accepted, fraction, kl_new, gain = jax.lax.while_loop(cond, body, init)
    fraction = jnp.where(accepted, fraction, 0.0)
    step = fraction * full_step
    info = {
        "accepted": accepted,
        "kl": jnp.where(accepted, kl_new, 0.0),
        "improvement": jnp.where(accepted, gain, 0.0),
        "step_fraction": fraction,
        "expected_improvement": jnp.vdot(grad, full_step),
        "step_norm": jnp.linalg.norm(step),
    }
    return unravel(flat + step), info
