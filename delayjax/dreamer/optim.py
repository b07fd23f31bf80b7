"""DreamerV3's (2024) LaProp optimiser with adaptive gradient clipping, as an optax chain.

Semantics follow ``danijar/dreamerv3`` (HEAD ``dreamerv3/agent.py _make_opt`` and
``embodied/jax/opt.py``). With ``g`` the gradient of one parameter tensor ``p`` and
``t = 1, 2, ...`` the update count, one step of :func:`laprop` is::

    g   <- g / max(1, ||g|| / (clip * max(pmin, ||p||)))      per tensor, Frobenius norms
    nu  <- beta2 nu + (1 - beta2) g^2                          nu_0 = 0
    u   <- g / (sqrt(nu / (1 - beta2^t)) + eps)                eps outside the sqrt
    mu  <- beta1 mu + (1 - beta1) u                            mu_0 = 0
    p   <- p - lr(t - 1) mu / (1 - beta1^t)
    lr(k) = lr k / warmup  for k < warmup,  lr  for k >= warmup

so the very first update (``k = 0``) is exactly zero, as in the official code. Unlike Adam,
the gradient is normalised *before* the momentum (LaProp). Weight decay is 0 in the recipe and
not part of this chain. All arithmetic and the optimiser state use (at least) float32, whatever
the gradient dtype, as the official code does; the only deviation is rounding-level: the
debias factors ``1 - beta^t`` are evaluated as ``-expm1(t log beta)`` (upstream's naive float32
``1 - beta**t`` is ~1e-5 relative off for ``beta = 0.999``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from delayjax._checks import is_int

__all__ = [
    "OptimConfig",
    "ScaleByMomentumState",
    "ScaleByRmsState",
    "clip_by_agc",
    "laprop",
    "lr_schedule",
    "scale_by_momentum",
    "scale_by_rms",
]


@dataclass(frozen=True)
class OptimConfig:
    """Hyperparameters of :func:`laprop`; defaults are DreamerV3's ``opt`` config.

    Attributes:
      lr: peak learning rate.
      warmup: number of linear warm-up steps from 0 to ``lr`` (0: constant ``lr``).
      agc: adaptive gradient clipping ratio (0: no clipping).
      agc_pmin: lower bound on the parameter norm used by AGC.
      beta1: momentum decay.
      beta2: decay of the squared-gradient EMA.
      eps: added to the debiased RMS, outside the square root.
    """

    lr: float = 4e-5
    warmup: int = 1000
    agc: float = 0.3
    agc_pmin: float = 1e-3
    beta1: float = 0.9
    beta2: float = 0.999
    eps: float = 1e-20

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if not is_int(self.warmup, numpy=False):
            raise ValueError(f"warmup must be an int, got {self.warmup!r}")
        if self.warmup < 0:
            raise ValueError(f"warmup must be >= 0, got {self.warmup}")
        if not self.agc >= 0:
            raise ValueError(f"agc must be > 0, or 0 to disable clipping, got {self.agc}")
        if not self.agc_pmin > 0:
            raise ValueError(f"agc_pmin must be > 0, got {self.agc_pmin}")
        for name in ("beta1", "beta2"):
            beta = getattr(self, name)
            if not 0 <= beta < 1:
                raise ValueError(f"{name} must be in [0, 1), got {beta}")
        if not self.eps >= 0:
            raise ValueError(f"eps must be >= 0, got {self.eps}")


def _at_least_f32(x: jax.Array) -> jax.Array:
    x = jnp.asarray(x)
    return x.astype(jnp.promote_types(x.dtype, jnp.float32))


def _zeros_f32(x: jax.Array) -> jax.Array:
    x = jnp.asarray(x)
    return jnp.zeros(x.shape, jnp.promote_types(x.dtype, jnp.float32))


def _debias(beta: float, count: jax.Array) -> jax.Array:
    """``1 - beta^t`` in float32 without the cancellation of the naive form (``1 - 0.999``
    loses ~5e-5 relative in float32): ``-expm1(t log beta)``."""
    if beta == 0:
        return jnp.ones([], jnp.float32)
    return -jnp.expm1(count.astype(jnp.float32) * math.log(beta))


def _norm(x: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(jnp.square(x)))


def clip_by_agc(clip: float = 0.3, pmin: float = 1e-3) -> optax.GradientTransformation:
    """Adaptive gradient clipping, per parameter tensor (not a global norm).

    ``g <- g / max(1, ||g|| / (clip * max(pmin, ||p||)))`` with Frobenius norms over each
    leaf: a gradient whose norm is at most ``clip * max(pmin, ||p||)`` passes unchanged, a
    larger one is rescaled to exactly that norm. ``clip == 0`` disables clipping (identity).
    ``update`` needs ``params`` unless clipping is disabled.
    """
    if not clip >= 0:
        raise ValueError(f"clip must be >= 0, got {clip}")
    if not pmin > 0:
        raise ValueError(f"pmin must be > 0, got {pmin}")

    def init_fn(params: optax.Params) -> optax.EmptyState:
        del params
        return optax.EmptyState()

    def update_fn(
        updates: optax.Updates, state: optax.EmptyState, params: optax.Params | None = None
    ) -> tuple[optax.Updates, optax.EmptyState]:
        if clip == 0:
            return updates, state
        if params is None:
            raise ValueError("clip_by_agc needs params: call update(grads, state, params)")

        def leaf(g: jax.Array, p: jax.Array) -> jax.Array:
            g = _at_least_f32(g)
            upper = clip * jnp.maximum(pmin, _norm(_at_least_f32(p)))
            return g / jnp.maximum(1.0, _norm(g) / upper)

        return jax.tree.map(leaf, updates, params), state

    return optax.GradientTransformation(init_fn, update_fn)


class ScaleByRmsState(NamedTuple):
    """State of :func:`scale_by_rms`: update count ``t`` and squared-gradient EMA ``nu``."""

    count: jax.Array
    nu: optax.Updates


def scale_by_rms(beta: float = 0.999, eps: float = 1e-20) -> optax.GradientTransformation:
    """Normalise by the debiased RMS of past gradients (LaProp's first stage).

    ``t <- t + 1;  nu <- beta nu + (1 - beta) g^2;  g <- g / (sqrt(nu / (1 - beta^t)) + eps)``
    with ``nu_0 = 0``; ``eps`` sits outside the square root. State is float32 (at least).
    """

    def init_fn(params: optax.Params) -> ScaleByRmsState:
        return ScaleByRmsState(jnp.zeros([], jnp.int32), jax.tree.map(_zeros_f32, params))

    def update_fn(
        updates: optax.Updates, state: ScaleByRmsState, params: optax.Params | None = None
    ) -> tuple[optax.Updates, ScaleByRmsState]:
        del params
        count = optax.safe_increment(state.count)
        updates = jax.tree.map(_at_least_f32, updates)
        nu = jax.tree.map(lambda v, g: beta * v + (1 - beta) * jnp.square(g), state.nu, updates)
        debias = _debias(beta, count)

        def leaf(g: jax.Array, v: jax.Array) -> jax.Array:
            return g / (jnp.sqrt(v / debias.astype(v.dtype)) + eps)

        return jax.tree.map(leaf, updates, nu), ScaleByRmsState(count, nu)

    return optax.GradientTransformation(init_fn, update_fn)


class ScaleByMomentumState(NamedTuple):
    """State of :func:`scale_by_momentum`: update count ``t`` and EMA ``mu`` of updates."""

    count: jax.Array
    mu: optax.Updates


def scale_by_momentum(beta: float = 0.9) -> optax.GradientTransformation:
    """Debiased momentum (EMA) of the incoming (already normalised) updates.

    ``t <- t + 1;  mu <- beta mu + (1 - beta) u;  u <- mu / (1 - beta^t)`` with ``mu_0 = 0``.
    The first output equals the first input. State is float32 (at least).
    """

    def init_fn(params: optax.Params) -> ScaleByMomentumState:
        return ScaleByMomentumState(jnp.zeros([], jnp.int32), jax.tree.map(_zeros_f32, params))

    def update_fn(
        updates: optax.Updates, state: ScaleByMomentumState, params: optax.Params | None = None
    ) -> tuple[optax.Updates, ScaleByMomentumState]:
        del params
        count = optax.safe_increment(state.count)
        mu = jax.tree.map(lambda m, u: beta * m + (1 - beta) * _at_least_f32(u), state.mu, updates)
        debias = _debias(beta, count)
        out = jax.tree.map(lambda m: m / debias.astype(m.dtype), mu)
        return out, ScaleByMomentumState(count, mu)

    return optax.GradientTransformation(init_fn, update_fn)


def lr_schedule(config: OptimConfig) -> optax.Schedule:
    """Learning rate of update ``k = 0, 1, ...``: ``lr k / warmup`` for ``k < warmup``, then
    ``lr`` (``optax.linear_schedule(0, lr, warmup)`` joined to a constant, as upstream).
    ``k`` counts updates already applied, so the first update has learning rate 0. optax
    evaluates the ramp as ``lr (1 - (1 - k / warmup))``: for ``k / warmup`` near 0 this is off
    by float32 rounding (~5e-5 relative at ``k = 1, warmup = 1000``), exactly as upstream."""
    const = optax.constant_schedule(config.lr)
    if config.warmup == 0:
        return const
    ramp = optax.linear_schedule(0.0, config.lr, config.warmup)
    return optax.join_schedules([ramp, const], [config.warmup])


def laprop(config: OptimConfig | None = None) -> optax.GradientTransformation:
    """DreamerV3's optimiser: AGC -> RMS normalisation -> momentum -> ``-lr(k)`` (see module
    docstring for the full update). ``update`` needs ``params`` (for AGC)."""
    config = OptimConfig() if config is None else config
    return optax.chain(
        clip_by_agc(config.agc, config.agc_pmin),
        scale_by_rms(config.beta2, config.eps),
        scale_by_momentum(config.beta1),
        optax.scale_by_learning_rate(lr_schedule(config)),
    )
