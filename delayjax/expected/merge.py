"""Merging branches into one state: the default ``weighted_mean``, the ``Merged`` return of a
caller's merge, and the ``spread_below`` predicate for early (adaptive) merges."""

from __future__ import annotations

import numbers
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

Merge = Callable[[Any, jax.Array], Any]
Adapt = Callable[[Any, jax.Array], jax.Array]


def weighted_mean(states: Any, weights: jax.Array) -> Any:
    """The default merge: leaf-wise ``Σ_n weights[n] · states[n]`` over the leading axis ``[n]``.

    Integer and boolean leaves (counters, flags) cannot be averaged: they take the value of the
    most probable branch.
    """

    def mean(x: jax.Array) -> jax.Array:
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.tensordot(weights.astype(x.dtype), x, axes=1)
        return x[jnp.argmax(weights)]

    return jax.tree.map(mean, states)


def spread_below(threshold: float, field: Callable[[Any], Any] = lambda s: s) -> Adapt:
    """An ``adapt`` predicate for ``expected_latent``: merge when the branches agree.

    ``adapt(children, probs)`` is true when the branch-weighted relative spread

        Σ_n p_n ||x_n - x̄||² / max(||x̄||², 1e-8),    x̄ = Σ_n p_n x_n,

    is at or below ``threshold``, with ``x = field(children)`` (its leaves flattened per branch
    and concatenated to ``[n, -1]``, in float32) and ``p = probs / Σ probs``. ``threshold = 0``
    merges only branches that coincide; ``inf`` merges at every step.

    Raises:
      ValueError: if ``threshold`` is not a real number ``>= 0``.
    """
    if (
        isinstance(threshold, bool)
        or not isinstance(threshold, numbers.Real)
        or not float(threshold) >= 0  # also rejects NaN
    ):
        raise ValueError(f"spread_below: threshold must be a number >= 0, got {threshold!r}")
    limit = float(threshold)

    def adapt(children: Any, probs: jax.Array) -> jax.Array:
        p = jnp.asarray(probs).astype(jnp.float32)
        n = p.shape[0]
        leaves = jax.tree.leaves(field(children))
        if not leaves:
            raise ValueError("spread_below: field(children) has no array leaves")
        x = jnp.concatenate([jnp.reshape(v, (n, -1)).astype(jnp.float32) for v in leaves], axis=1)
        p = p / jnp.maximum(p.sum(), jnp.finfo(jnp.float32).tiny)
        mean = jnp.sum(p[:, None] * x, axis=0)  # elementwise: no reduced-precision matmul
        spread = jnp.sum(p * jnp.sum((x - mean) ** 2, axis=1))
        return spread / jnp.maximum(jnp.sum(mean**2), 1e-8) <= limit

    return adapt


class Merged(NamedTuple):
    """What a ``merge`` may return instead of a bare state: the merged ``state`` (the next block
    starts from it) and ``extra`` outputs of the step, which ``expected_latent`` stacks."""

    state: Any
    extra: Any


def split_merged(out: Any) -> tuple[Any, Any]:
    """``(state, extra)`` of a merge's output; ``extra`` is ``None`` for a bare state."""
    return (out.state, out.extra) if isinstance(out, Merged) else (out, None)
