"""Gradient variance across the micro-batches of one batch (the paper's Fig. 6 statistic).

Ji, Li, Shen report the variance of the world-model gradients during learning (Fig. 6) to argue
that the expected latent stabilises training. ``microbatch_grad_variance`` estimates it without
extra passes over data: one batch ``[B, ...]`` is split into ``M`` contiguous micro-batches
``[M, B / M, ...]``, their ``M`` gradients are computed at once by one ``jax.vmap`` of
``jax.grad``, and the statistic is the spread of those gradients around their mean.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp

from delayjax._checks import is_int

#: Added to the squared mean-gradient norm in ``grad_var_ratio`` (float32 ``tiny``).
RATIO_TINY = float(jnp.finfo(jnp.float32).tiny)


def _batch_size(batch: Any, num_micro: object) -> int:
    """The common leading axis ``B`` of every leaf of ``batch`` (static shapes only)."""
    leaves = jax.tree_util.tree_leaves_with_path(batch)
    if not leaves:
        raise ValueError(f"microbatch_grad_variance: batch has no leaves (num_micro M={num_micro})")
    sizes = {}
    for path, leaf in leaves:
        shape = jnp.shape(leaf)
        if not shape:
            raise ValueError(
                f"microbatch_grad_variance: batch leaf {jax.tree_util.keystr(path) or '<root>'} "
                f"is a scalar; every leaf needs a leading batch axis B (num_micro M={num_micro})"
            )
        sizes[jax.tree_util.keystr(path) or "<root>"] = shape[0]
    if len(set(sizes.values())) > 1:
        listed = ", ".join(f"{name}: B={b}" for name, b in sizes.items())
        raise ValueError(
            f"microbatch_grad_variance: batch leaves disagree on the batch size B ({listed}); "
            f"num_micro M={num_micro}"
        )
    return next(iter(sizes.values()))


def _check_num_micro(num_micro: object, batch_size: int) -> int:
    """``num_micro`` as an int ``M >= 2`` dividing ``B``, else ``ValueError``."""
    if not is_int(num_micro):
        raise ValueError(
            f"microbatch_grad_variance: num_micro M must be a static Python int, got "
            f"{num_micro!r} (batch size B={batch_size})"
        )
    if num_micro < 2:
        raise ValueError(
            f"microbatch_grad_variance: num_micro M={num_micro} must be at least 2 (a sample "
            f"variance needs two micro-batches); batch size B={batch_size}"
        )
    if batch_size % num_micro:
        raise ValueError(
            f"microbatch_grad_variance: batch size B={batch_size} is not divisible by num_micro "
            f"M={num_micro}"
        )
    return int(num_micro)


def microbatch_grad_variance(
    loss_fn: Callable[..., Any],
    params: Any,
    batch: Any,
    key: jax.Array,
    num_micro: int,
    *,
    has_aux: bool = False,
    select: Callable[[Any], Any] | None = None,
) -> dict[str, jax.Array]:
    """Variance of the gradient of ``loss_fn`` across ``num_micro`` micro-batches of ``batch``.

    The paper's Fig. 6 gradient variance (Ji, Li, Shen: variance of the world-model gradients
    during learning), estimated across the micro-batches of one batch: no extra passes over data
    beyond one batched gradient. Micro-batch ``m`` is rows ``m B/M .. (m+1) B/M - 1`` of every leaf
    and gets key ``jax.random.split(key, M)[m]``; the ``M`` gradient pytrees come from one
    ``jax.vmap`` of ``jax.grad(loss_fn)``. If ``loss_fn`` is a mean over rows, the mean of the
    micro-batch gradients is the full-batch gradient and ``grad_var / M`` estimates the variance
    of that full-batch gradient (for i.i.d. rows).

    Jittable with ``num_micro`` (and ``loss_fn``, ``has_aux``, ``select``) static, e.g.
    ``jax.jit(functools.partial(microbatch_grad_variance, loss_fn, num_micro=4))``.

    Args:
      loss_fn: ``loss_fn(params, batch, key) -> scalar`` (``-> (scalar, aux)`` with ``has_aux``),
        called on one micro-batch (leaves ``[B / M, ...]``).
      params: parameter pytree, differentiated (not batched).
      batch: pytree whose leaves are ``[B, ...]`` with one common ``B``.
      key: PRNG key, split into one key per micro-batch.
      num_micro: ``M >= 2`` micro-batches; must divide ``B``.
      has_aux: whether ``loss_fn`` returns ``(loss, aux)``.
      select: ``select(grads) -> sub-pytree`` of the gradient pytree (same structure as
        ``params``) whose leaves enter the statistic, e.g. the world model only:
        ``lambda g: {k: g[k] for k in ("enc", "rssm", "dec", "rew", "con")}``. Default: all.

    Returns:
      ``dict`` of float32 scalars, with ``g_m`` the flattened (selected) gradient of micro-batch
      ``m`` and ``ḡ`` their mean:
      ``grad_var``: trace of the unbiased sample covariance, ``Σ_m |g_m - ḡ|² / (M - 1)`` (the
      sum over parameters of the ddof-1 variance across micro-batches); ``grad_mean_sq``:
      ``|ḡ|²``; ``grad_var_ratio``: ``grad_var / (grad_mean_sq + RATIO_TINY)``. With
      ``has_aux``, also ``aux``: the ``M`` auxiliary outputs stacked, leaves ``[M, ...]``.

    Raises:
      ValueError: if ``M < 2``, ``B`` is not divisible by ``M``, the leaves of ``batch`` disagree
        on ``B`` or lack a batch axis, or ``select`` picks no leaves.
    """
    if not isinstance(has_aux, bool):
        raise ValueError(f"microbatch_grad_variance: has_aux must be a bool, got {has_aux!r}")
    B = _batch_size(batch, num_micro)
    M = _check_num_micro(num_micro, B)
    micro = jax.tree.map(lambda x: jnp.reshape(x, (M, B // M, *jnp.shape(x)[1:])), batch)
    grad_fn = jax.grad(loss_fn, has_aux=has_aux)

    def one(micro_batch: Any, k: jax.Array) -> tuple[Any, Any]:
        out = grad_fn(params, micro_batch, k)
        grads, aux = out if has_aux else (out, None)
        return (grads if select is None else select(grads)), aux

    grads, aux = jax.vmap(one)(micro, jax.random.split(key, M))  # leaves [M, ...]
    leaves = jax.tree.leaves(grads)
    if not leaves:
        raise ValueError("microbatch_grad_variance: select picked no gradient leaves")
    grad_var = jnp.zeros((), jnp.float32)
    grad_mean_sq = jnp.zeros((), jnp.float32)
    for g in leaves:
        g = g.astype(jnp.float32)
        mean = jnp.mean(g, axis=0)
        grad_var += jnp.sum(jnp.square(g - mean)) / (M - 1)
        grad_mean_sq += jnp.sum(jnp.square(mean))
    out = dict(
        grad_var=grad_var,
        grad_mean_sq=grad_mean_sq,
        grad_var_ratio=grad_var / (grad_mean_sq + RATIO_TINY),
    )
    if has_aux:
        out["aux"] = aux
    return out


__all__ = ["RATIO_TINY", "microbatch_grad_variance"]
