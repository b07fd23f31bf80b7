"""Delay distributions: probability mass functions on ``{0, ..., dmax}`` (in agent steps).

A delay distribution is a plain array ``pmf`` of shape ``[dmax + 1]``, ``pmf[d] = P(delay = d)``;
``dmax`` is its static length minus one. The constructors validate on the host (numpy, float64)
and return a ``jnp`` array, so a pmf can be closed over or passed into jitted code; ``sample`` is
jittable and vmappable.
"""

from __future__ import annotations

import numbers
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from delayjax._checks import nonnegative_int
from delayjax.delay_specs import PMF_TOLERANCE as PMF_TOLERANCE  # re-exported
from delayjax.delay_specs import SPEC_FORMS as SPEC_FORMS  # re-exported
from delayjax.delay_specs import check_probabilities, read_spec


def check_dmax(dmax: object, name: str = "dmax") -> int:
    """Returns ``dmax`` as an int, or raises ``ValueError`` unless it is a non-negative integer."""
    return nonnegative_int(dmax, name, what="a non-negative integer number of steps")


def validate_pmf(
    probs: Sequence[float] | np.ndarray | jax.Array, dmax: int | None = None
) -> np.ndarray:
    """Checks a delay pmf on the host and returns it as float64 numpy.

    Args:
      probs: ``[dmax + 1]`` probabilities of delays ``0..dmax``.
      dmax: if given, the length must be ``dmax + 1``.

    Raises:
      ValueError: if ``probs`` is not one-dimensional and non-empty, has a non-finite or negative
        entry, does not sum to one within ``1e-6``, or its length does not match ``dmax``.
    """
    p = np.asarray(probs, dtype=np.float64)
    if p.ndim != 1 or p.size == 0:
        raise ValueError(
            f"a delay pmf must be a non-empty 1-D array over 0..dmax, got shape {p.shape}"
        )
    if dmax is not None:
        dmax = check_dmax(dmax)
        if p.size != dmax + 1:
            raise ValueError(
                f"a delay pmf for dmax={dmax} needs {dmax + 1} entries (delays 0..{dmax}), "
                f"got {p.size}"
            )
    check_probabilities(p.tolist())  # the entries, as the spec grammar checks them
    return p


def from_pmf(probs: Sequence[float] | np.ndarray | jax.Array, dmax: int | None = None) -> jax.Array:
    """A user-given delay pmf, validated (see ``validate_pmf``). Returns ``[dmax + 1]``."""
    return jnp.asarray(validate_pmf(probs, dmax))


def uniform(dmax: int) -> jax.Array:
    """``U[0, dmax]``, the paper's delay law: ``pmf[d] = 1 / (dmax + 1)``. ``[dmax + 1]``."""
    dmax = check_dmax(dmax)
    return jnp.asarray(np.full(dmax + 1, 1.0 / (dmax + 1)))


def constant(delay: int, dmax: int | None = None) -> jax.Array:
    """All mass on ``delay``; ``dmax`` (default ``delay``) sets the support. ``[dmax + 1]``."""
    delay = check_dmax(delay, "delay")
    dmax = delay if dmax is None else check_dmax(dmax)
    if delay > dmax:
        raise ValueError(f"constant delay {delay} exceeds dmax={dmax}")
    p = np.zeros(dmax + 1)
    p[delay] = 1.0
    return jnp.asarray(p)


def geometric(dmax: int, p: float) -> jax.Array:
    """Geometric law truncated to ``0..dmax``: ``pmf[d] ∝ p (1 - p)^d``. Returns ``[dmax + 1]``.

    ``p`` in ``(0, 1]`` is the per-step arrival probability; ``p = 1`` is the zero delay.
    """
    dmax = check_dmax(dmax)
    if not (isinstance(p, numbers.Real) and 0.0 < float(p) <= 1.0):
        raise ValueError(f"geometric delay needs an arrival probability p in (0, 1], got {p!r}")
    w = float(p) * (1.0 - float(p)) ** np.arange(dmax + 1)
    return jnp.asarray(w / w.sum())


def dmax_of(pmf: jax.Array | np.ndarray) -> int:
    """The largest delay of a pmf (its static length minus one)."""
    return int(np.shape(pmf)[-1]) - 1


def cdf(pmf: jax.Array) -> jax.Array:
    """``F(d) = P(delay <= d)`` for ``d = 0..dmax``, clipped to ``[0, 1]`` against rounding and
    exactly one from the largest delay of positive probability on (so a float32 sum one ulp short
    of one cannot put mass on a zero-probability tail)."""
    pmf = jnp.asarray(pmf)
    index = jnp.arange(pmf.shape[-1])
    top = jnp.max(jnp.where(pmf > 0, index, 0), axis=-1, keepdims=True)
    summed = jnp.cumsum(pmf, axis=-1)
    fixed = jnp.where(index >= top, 1.0, jnp.clip(summed, 0.0, 1.0))
    # The corrected values, with the gradient of the plain sum (d F / d pmf stays exact).
    return summed + jax.lax.stop_gradient(fixed - summed)


def quantile(pmf: jax.Array, u: jax.Array) -> jax.Array:
    """Inverse CDF: the delay ``d`` with ``F(d - 1) <= u < F(d)`` for uniforms ``u`` in ``[0, 1)``.

    Delays of zero probability are never returned. int32, the shape of ``u``.
    """
    return jnp.searchsorted(cdf(jnp.asarray(pmf)), u, side="right").astype(jnp.int32)


def sample(key: jax.Array, pmf: jax.Array, shape: Sequence[int] = ()) -> jax.Array:
    """Draws delays (int32, values in ``0..dmax``) of the given shape. Jittable and vmappable."""
    return quantile(pmf, jax.random.uniform(key, tuple(shape)))


def parse(spec: str) -> jax.Array:
    """A pmf from a command-line spec: ``uniform:8``, ``constant:3``, ``geometric:6:0.35``,
    ``pmf:0.2,0.5,0.3`` (the grammar and its checks: :func:`delayjax.delay_specs.read_spec`).
    Raises ``ValueError`` naming the valid forms."""
    form, args, _ = read_spec(spec)
    build = dict(uniform=uniform, constant=constant, geometric=geometric)
    return build[form](*args) if form in build else from_pmf(args)
