"""dm_control's soft-indicator rewards in JAX: ``tolerance`` (dm_control.utils.rewards semantics).

``tolerance(x, bounds, margin, sigmoid, value_at_margin)`` is 1 inside the inclusive ``bounds``
and falls off outside with the distance to the nearest bound, measured in units of ``margin``:
at distance ``margin`` it equals ``value_at_margin``. ``margin = 0`` gives a hard indicator.
The shape parameters are static Python floats (validated on the host); ``x`` may be traced.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp

DEFAULT_VALUE_AT_MARGIN = 0.1


def _bounded(scaled: jax.Array, inside: jax.Array) -> jax.Array:
    return jnp.where(jnp.abs(scaled) < 1, inside, 0.0)


# Each entry: (scale from the value v at distance 1, shape f(d * scale)), with f(0) = 1.
_SIGMOIDS: dict[str, tuple[Callable[[float], float], Callable[[jax.Array], jax.Array]]] = {
    "gaussian": (lambda v: math.sqrt(-2 * math.log(v)), lambda u: jnp.exp(-0.5 * u**2)),
    "hyperbolic": (lambda v: math.acosh(1 / v), lambda u: 1 / jnp.cosh(u)),
    "long_tail": (lambda v: math.sqrt(1 / v - 1), lambda u: 1 / (u**2 + 1)),
    "reciprocal": (lambda v: 1 / v - 1, lambda u: 1 / (jnp.abs(u) + 1)),
    "cosine": (
        lambda v: math.acos(2 * v - 1) / math.pi,
        lambda u: _bounded(u, (1 + jnp.cos(math.pi * u)) / 2),
    ),
    "linear": (lambda v: 1 - v, lambda u: _bounded(u, 1 - u)),
    "quadratic": (lambda v: math.sqrt(1 - v), lambda u: _bounded(u, 1 - u**2)),
    "tanh_squared": (lambda v: math.atanh(math.sqrt(1 - v)), lambda u: 1 - jnp.tanh(u) ** 2),
}
_ZERO_AT_MARGIN_OK = ("cosine", "linear", "quadratic")


def tolerance(
    x: jax.Array,
    bounds: tuple[float, float] = (0.0, 0.0),
    margin: float = 0.0,
    sigmoid: str = "gaussian",
    value_at_margin: float = DEFAULT_VALUE_AT_MARGIN,
) -> jax.Array:
    """Soft indicator of ``bounds[0] <= x <= bounds[1]``, values in ``[0, 1]``, the shape of ``x``.

    Raises:
      ValueError: for ``bounds[0] > bounds[1]``, a negative ``margin``, an unknown ``sigmoid``
        (listing the valid ones) or a ``value_at_margin`` outside ``(0, 1)`` (``[0, 1)`` for
        cosine, linear and quadratic).
    """
    lower, upper = (float(b) for b in bounds)
    if lower > upper:
        raise ValueError(f"lower bound {lower} exceeds upper bound {upper}")
    if margin < 0:
        raise ValueError(f"margin must be non-negative, got {margin}")
    if sigmoid not in _SIGMOIDS:
        raise ValueError(f"unknown sigmoid {sigmoid!r}; valid choices: {', '.join(_SIGMOIDS)}")
    low_ok = value_at_margin >= 0 if sigmoid in _ZERO_AT_MARGIN_OK else value_at_margin > 0
    if not (low_ok and value_at_margin < 1):
        raise ValueError(f"value_at_margin={value_at_margin} is out of range for {sigmoid!r}")
    x = jnp.asarray(x)
    inside = (lower <= x) & (x <= upper)
    if margin == 0:
        return jnp.where(inside, 1.0, 0.0).astype(x.dtype)
    distance = jnp.where(x < lower, lower - x, x - upper) / margin
    scale, shape = _SIGMOIDS[sigmoid]
    # Inside the bounds `distance` is meaningless (possibly -inf): evaluate the shape at 0 there.
    soft = shape(jnp.where(inside, 0.0, distance) * scale(value_at_margin))
    return jnp.where(inside, 1.0, soft).astype(x.dtype)
