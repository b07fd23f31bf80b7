"""Factorised categorical latents: unimix, KL and the DreamerV3 dynamics/representation loss.

Recipe (2024, ``danijar/dreamerv3`` HEAD ``dreamerv3/rssm.py RSSM.loss, _dist`` and
``embodied/jax/outs.py OneHot``): both distributions are mixed with 1% uniform, the KL of each
latent is summed over latents, free bits clip the per-step sum, ``dyn`` trains the prior
(posterior stopped) and ``rep`` the posterior (prior stopped), scaled 1.0 and 0.1.
Axes: ``[..., latents, classes]``.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def unimix(logits: jax.Array, mix: float = 0.01) -> jax.Array:
    """Probabilities ``(1 - mix) softmax(logits) + mix / classes`` over the last (class) axis,
    shape ``[..., latents, classes]`` like ``logits``."""
    classes = logits.shape[-1]
    return (1.0 - mix) * jax.nn.softmax(logits, axis=-1) + mix / classes


def categorical_kl(p_logits: jax.Array, q_logits: jax.Array) -> jax.Array:
    """``KL(p || q) = sum_{latents, classes} p (log p - log q)`` of factorised categoricals
    given by logits ``[..., latents, classes]``; shape ``[...]``."""
    log_p = jax.nn.log_softmax(p_logits, axis=-1)
    log_q = jax.nn.log_softmax(q_logits, axis=-1)
    return (jnp.exp(log_p) * (log_p - log_q)).sum((-2, -1))


class KLTerms(NamedTuple):
    """Per-step loss terms, each of shape ``[...]`` (average them over batch and time)."""

    dyn: jax.Array  # dyn_scale * max(free, KL(sg(post) || prior))
    rep: jax.Array  # rep_scale * max(free, KL(post || sg(prior)))
    kl: jax.Array  # KL(post || prior), unclipped, for logging (carries gradients to both)


def kl_loss(
    post_logits: jax.Array,
    prior_logits: jax.Array,
    free: float = 1.0,
    dyn_scale: float = 1.0,
    rep_scale: float = 0.1,
    mix: float = 0.01,
) -> KLTerms:
    """DreamerV3's KL balancing with free bits, from raw logits ``[..., latents, classes]``.

    Both distributions are first mixed with ``mix`` uniform (:func:`unimix`); then::

      dyn = dyn_scale * max(free, KL(sg(post) || prior))    # gradient only to the prior
      rep = rep_scale * max(free, KL(post || sg(prior)))    # gradient only to the posterior

    where the KL is summed over latents before the ``max``, so free bits act per step and
    give zero gradient while the summed KL is below ``free`` nats.
    """
    return kl_loss_probs(
        unimix(post_logits, mix), unimix(prior_logits, mix), free, dyn_scale, rep_scale
    )


def kl_loss_probs(
    post: jax.Array,
    prior: jax.Array,
    free: float = 1.0,
    dyn_scale: float = 1.0,
    rep_scale: float = 0.1,
) -> KLTerms:
    """:func:`kl_loss` from (already mixed) probabilities ``[..., latents, classes]``.

    The delay-aware agent's prior is a mixture of branch priors (``delayjax.dreamer.delayed``),
    which has probabilities but no logits of its own.
    """
    post, prior = jnp.log(post), jnp.log(prior)
    sg = jax.lax.stop_gradient
    dyn = jnp.maximum(free, categorical_kl(sg(post), prior))
    rep = jnp.maximum(free, categorical_kl(post, sg(prior)))
    return KLTerms(dyn=dyn_scale * dyn, rep=rep_scale * rep, kl=categorical_kl(post, prior))
