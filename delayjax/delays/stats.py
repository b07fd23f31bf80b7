"""Online delay statistics (paper Eq. 9): ``p(d = k) = N(k) / N``, as pure ``init/update/pmf``.

The state is a counts pytree; every function is jittable and vmappable. An optional Dirichlet
prior with concentration ``alpha`` turns the estimate into the posterior mean
``(N(k) + alpha_k) / (N + sum(alpha))``, which is defined before any data arrives. With no prior
and no data the estimate is the uniform law (stated, not hidden: ``pmf`` documents it).

Typical use with the delayed environment's relabelled stream::

    stats = delays.stats.init(dmax_a, prior=1.0)
    rec = state.record
    stats = delays.stats.update(stats, delays.stats.histogram(
        rec.past_action_delay, dmax_a, mask=rec.valid & rec.past_action_delay_valid))
    pmf = delays.stats.pmf(stats)
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays.distributions import check_dmax


class DelayStats(NamedTuple):
    """Counts of observed delays.

    Attributes:
      counts: ``[dmax + 1]`` float32, ``N(k)``: how many delays equal to ``k`` were observed.
      prior: ``[dmax + 1]`` float32, Dirichlet concentration ``alpha_k >= 0`` (zeros: no prior).
    """

    counts: jax.Array
    prior: jax.Array


def init(dmax: int, prior: float | np.ndarray | jax.Array | None = None) -> DelayStats:
    """Empty statistics over delays ``0..dmax``.

    Args:
      dmax: largest delay.
      prior: ``None`` (Eq. 9 exactly), a scalar concentration for every delay (``1.0`` is
        Laplace smoothing), or a ``[dmax + 1]`` vector, e.g. ``n * known_pmf`` for a prior worth
        ``n`` observations.
    """
    dmax = check_dmax(dmax)
    if prior is None:
        alpha = np.zeros(dmax + 1)
    else:
        alpha = np.asarray(prior, dtype=np.float64)
        if alpha.shape not in ((), (dmax + 1,)):
            raise ValueError(
                f"prior must be a scalar or have {dmax + 1} entries, got {alpha.shape}"
            )
        alpha = np.broadcast_to(alpha, (dmax + 1,))
        if not np.all(np.isfinite(alpha)) or np.any(alpha < 0):
            raise ValueError(
                f"Dirichlet prior must be finite and non-negative, got {alpha.tolist()}"
            )
    return DelayStats(
        counts=jnp.zeros(dmax + 1, jnp.float32), prior=jnp.asarray(alpha, jnp.float32)
    )


def histogram(delays: jax.Array, dmax: int, mask: jax.Array | None = None) -> jax.Array:
    """Counts of ``delays`` (ints, any shape, ``0..dmax``) where ``mask`` holds. ``[dmax + 1]``."""
    one_hot = jax.nn.one_hot(delays, dmax + 1, dtype=jnp.float32)
    if mask is not None:
        one_hot = one_hot * jnp.asarray(mask, jnp.float32)[..., None]
    return one_hot.reshape(-1, dmax + 1).sum(axis=0)


def update(stats: DelayStats, counts: jax.Array) -> DelayStats:
    """Adds a histogram ``counts`` (``[..., dmax + 1]``, leading axes summed) to the statistics."""
    counts = jnp.asarray(counts, jnp.float32)
    if counts.shape[-1:] != stats.counts.shape:
        raise ValueError(
            f"histogram has {counts.shape[-1:]} delay bins, statistics have {stats.counts.shape}"
        )
    return stats._replace(counts=stats.counts + counts.reshape(-1, counts.shape[-1]).sum(axis=0))


def pmf(stats: DelayStats) -> jax.Array:
    """The estimate ``(N(k) + alpha_k) / (N + sum alpha)``, ``[dmax + 1]``; uniform if ``0 / 0``."""
    mass = stats.counts + stats.prior
    total = mass.sum()
    uniform = jnp.full_like(mass, 1.0 / mass.shape[-1])
    return jnp.where(total > 0, mass / jnp.where(total > 0, total, 1.0), uniform)


def count(stats: DelayStats) -> jax.Array:
    """``N``: the number of delays observed so far (the prior excluded)."""
    return stats.counts.sum()
