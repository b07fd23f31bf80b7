"""Symlog squashing and the two-hot discretisation of DreamerV3's reward and value heads.

Recipe (2024, ``danijar/dreamerv3`` ``embodied/jax/heads.py symexp_twohot`` and ``outs.TwoHot``):
the 255 bins are placed at ``symexp(linspace(-20, 20, 255))`` (built as a mirrored half so that
the grid is exactly symmetric with an exact 0), and both the two-hot encoding and the expected
value work on raw (not symlogged) values. ``symexp`` is therefore applied once, to the bin
positions; no ``symlog`` is applied to targets and no ``symexp`` to predictions. (The 2023
recipe instead used linear bins in symlog space with symlog/symexp around encode/decode.)
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def symlog(x: jax.Array) -> jax.Array:
    """``sign(x) * log(1 + |x|)``, elementwise."""
    x = jnp.asarray(x)
    return jnp.sign(x) * jnp.log1p(jnp.abs(x))


def symexp(x: jax.Array) -> jax.Array:
    """``sign(x) * (exp(|x|) - 1)``, elementwise; the inverse of :func:`symlog`."""
    x = jnp.asarray(x)
    return jnp.sign(x) * jnp.expm1(jnp.abs(x))


def twohot_bins(num_bins: int = 255, low: float = -20.0, high: float = 20.0) -> jax.Array:
    """Bin positions ``symexp(linspace(low, high, num_bins))``, shape ``[num_bins]``, increasing.

    For a symmetric range (``low == -high``) the grid is built from its negative half and
    mirrored, so ``bins[::-1] == -bins`` exactly (and the middle bin is exactly 0 for odd
    ``num_bins``), as in DreamerV3.
    """
    if num_bins < 2 or not low < high:
        raise ValueError(f"need num_bins >= 2 and low < high, got {num_bins}, {low}, {high}")
    if low != -high:
        return symexp(jnp.linspace(low, high, num_bins))
    if num_bins % 2 == 1:
        half = symexp(jnp.linspace(low, 0.0, (num_bins + 1) // 2))
        return jnp.concatenate([half, -half[:-1][::-1]])
    half = symexp(jnp.linspace(low, high, num_bins)[: num_bins // 2])
    return jnp.concatenate([half, -half[::-1]])


def twohot_encode(x: jax.Array, bins: jax.Array) -> jax.Array:
    """Two-hot weights of raw values ``x [...]`` on increasing ``bins [B]``, shape ``[..., B]``.

    For ``bins[k] <= x <= bins[k+1]`` the weights are ``(bins[k+1] - x) / (bins[k+1] - bins[k])``
    on bin ``k`` and the rest on bin ``k+1``, so that ``weights @ bins == x``; values outside the
    range put all weight on the nearest edge bin. Weights are non-negative and sum to 1.
    """
    x = jnp.asarray(x)
    num_bins = bins.shape[0]
    k = jnp.clip(jnp.searchsorted(bins, x, side="right") - 1, 0, num_bins - 2)
    lo, hi = bins[k], bins[k + 1]
    above = jnp.clip((x - lo) / (hi - lo), 0.0, 1.0)
    below = 1.0 - above
    dtype = jnp.result_type(x.dtype, bins.dtype)
    return (
        jax.nn.one_hot(k, num_bins, dtype=dtype) * below[..., None]
        + jax.nn.one_hot(k + 1, num_bins, dtype=dtype) * above[..., None]
    )


def twohot_decode(probs: jax.Array, bins: jax.Array) -> jax.Array:
    """Expected raw value ``sum_k probs[..., k] * bins[k]``, shape ``[...]`` from ``[..., B]``.

    The sum pairs bin ``k`` with its mirror ``B-1-k`` before reducing (DreamerV3's symmetric
    sum), so uniform probabilities on a symmetric grid decode to exactly 0. No ``symexp`` is
    applied here: the bins are already in raw space.
    """
    num_bins = bins.shape[0]
    half = num_bins // 2
    lo_b, hi_b = bins[:half][::-1], bins[num_bins - half :]
    lo_p, hi_p = probs[..., :half][..., ::-1], probs[..., num_bins - half :]
    # p_lo b_lo + p_hi b_hi written as (p_hi - p_lo) m + (p_hi + p_lo) o with m, o the pair's
    # half-difference and mid-point (o == 0 on a symmetric grid): equal probabilities then
    # give exactly 0 also when XLA fuses multiply-adds (a plain paired sum does not, under jit).
    mid, off = (hi_b - lo_b) / 2, (hi_b + lo_b) / 2
    paired = (hi_p - lo_p) * mid + (hi_p + lo_p) * off
    middle = (probs[..., half:-half] * bins[half:-half]).sum(-1) if num_bins % 2 == 1 else 0.0
    return middle + paired.sum(-1)
