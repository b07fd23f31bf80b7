"""Soft actor-critic losses (Haarnoja et al. 2018, with the learned temperature of "Soft
Actor-Critic Algorithms and Applications") as pure functions of one batch.

Shapes: ``B`` batch, ``K`` critics. ``discount`` already folds in termination,
``gamma * (1 - terminal)``. ``alpha = exp(log_alpha)`` is the entropy temperature. The losses
average over the batch, or over the samples where ``mask`` (bool ``[B]``) is set.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

Array = jax.Array
Scalar = float | jax.Array


def masked_mean(x: Array, mask: Array | None = None) -> Array:
    """``mean(x)``, or ``sum(mask * x) / max(sum(mask), 1)`` over the samples ``mask`` keeps."""
    if mask is None:
        return jnp.mean(x)
    w = mask.astype(x.dtype)
    return jnp.sum(x * w) / jnp.maximum(jnp.sum(w), 1.0)


def soft_q_target(
    reward: Array, discount: Array, next_q: Array, next_log_prob: Array, alpha: Scalar
) -> Array:
    """``y = r + discount * (min_k Q_k(s', a') - alpha * log pi(a'|s'))``, no gradient.

    ``reward``, ``discount``, ``next_log_prob`` ``[B]``; ``next_q`` ``[B, K]`` -> ``[B]``.
    """
    soft_value = jnp.min(next_q, axis=-1) - alpha * next_log_prob
    return jax.lax.stop_gradient(reward + discount * soft_value)


def critic_loss(q: Array, target: Array, mask: Array | None = None) -> Array:
    """``0.5 * mean_B sum_k (q_k - y)^2``: ``q`` ``[B, K]``, ``target`` ``[B]`` -> scalar."""
    return 0.5 * masked_mean(jnp.sum(jnp.square(q - target[:, None]), axis=-1), mask)


def actor_loss(q: Array, log_prob: Array, alpha: Scalar, mask: Array | None = None) -> Array:
    """``mean_B(alpha * log pi(a|s) - min_k Q_k(s, a))`` with ``alpha`` held constant.

    ``q`` ``[B, K]`` at the policy's reparameterised actions, ``log_prob`` ``[B]`` -> scalar.
    """
    alpha = jax.lax.stop_gradient(alpha)
    return masked_mean(alpha * log_prob - jnp.min(q, axis=-1), mask)


def temperature_loss(
    log_alpha: Scalar, log_prob: Array, target_entropy: Scalar, mask: Array | None = None
) -> Array:
    """``-exp(log_alpha) * mean_B(log pi(a|s) + target_entropy)``, no gradient to ``log_prob``.

    Descending it raises ``alpha`` while the policy entropy ``-mean log pi`` is below
    ``target_entropy`` and lowers it while above. ``log_prob`` ``[B]`` -> scalar.
    """
    gap = jax.lax.stop_gradient(log_prob + target_entropy)
    return -jnp.exp(log_alpha) * masked_mean(gap, mask)


def default_target_entropy(action_size: int) -> float:
    """The usual entropy target ``-action_size`` (one nat below zero per action dimension)."""
    return -float(action_size)


def polyak(target, online, tau: Scalar):
    """Leafwise ``tau * online + (1 - tau) * target`` of two pytrees of the same structure."""
    return jax.tree.map(lambda t, o: tau * o + (1.0 - tau) * t, target, online)
