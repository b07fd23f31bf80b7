"""LaProp + AGC optimiser (``delayjax.dreamer.optim``) against an independent float64 numpy
reference of DreamerV3's update (``embodied/jax/opt.py``, ``dreamerv3/agent.py _make_opt``)."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from delayjax.dreamer.optim import (
    OptimConfig,
    clip_by_agc,
    laprop,
    lr_schedule,
    scale_by_momentum,
    scale_by_rms,
)

SHAPES = {"w": (3, 4), "b": (4,), "conv": (2, 3, 3, 2), "gain": ()}


def _params(rng: np.random.Generator) -> dict[str, np.ndarray]:
    params = {k: rng.normal(size=s).astype(np.float32) for k, s in SHAPES.items()}
    params["b"] = np.zeros(SHAPES["b"], np.float32)  # ||p|| = 0: AGC falls back to pmin
    return params


class _Reference:
    """float64 numpy LaProp: per-tensor AGC, debiased RMS normalisation, debiased momentum,
    lr linear warm-up from 0 counted in updates already applied."""

    def __init__(self, config: OptimConfig, params: dict[str, np.ndarray]) -> None:
        self.c = config
        self.nu = {k: np.zeros(np.shape(v)) for k, v in params.items()}
        self.mu = {k: np.zeros(np.shape(v)) for k, v in params.items()}
        self.k = 0
        self.clipped = 0
        self.unclipped = 0

    def update(self, grads: dict, params: dict) -> dict[str, np.ndarray]:
        c = self.c
        self.k += 1
        t = self.k
        lr = c.lr * min(1.0, (t - 1) / c.warmup) if c.warmup else c.lr
        out = {}
        for key, g in grads.items():
            g = np.asarray(g, np.float64)
            p = np.asarray(params[key], np.float64)
            limit = c.agc * max(c.agc_pmin, np.sqrt(np.sum(p**2)))
            gnorm = np.sqrt(np.sum(g**2))
            if gnorm > limit:
                g = g * (limit / gnorm)
                self.clipped += 1
            else:
                self.unclipped += 1
            self.nu[key] = c.beta2 * self.nu[key] + (1 - c.beta2) * g**2
            u = g / (np.sqrt(self.nu[key] / (1 - c.beta2**t)) + c.eps)
            self.mu[key] = c.beta1 * self.mu[key] + (1 - c.beta1) * u
            out[key] = -lr * self.mu[key] / (1 - c.beta1**t)
        return out


def test_laprop_matches_float64_reference() -> None:
    rng = np.random.default_rng(0)
    config = OptimConfig(lr=0.05, warmup=4)  # recipe betas, eps, AGC
    params = _params(rng)
    ref_params = {k: v.astype(np.float64) for k, v in params.items()}
    ref = _Reference(config, ref_params)
    opt = laprop(config)
    state = opt.init(params)

    @jax.jit
    def step(grads, state, params):
        updates, state = opt.update(grads, state, params)
        return updates, state, optax.apply_updates(params, updates)

    jparams = jax.tree.map(jnp.asarray, params)
    for k in range(10):
        # Per tensor a fresh gradient, either far below or far above the AGC limit.
        grads = {
            key: (rng.normal(size=s) * rng.choice([1e-3, 30.0])).astype(np.float32)
            for key, s in SHAPES.items()
        }
        updates, state, jparams = step(grads, state, jparams)
        ref_updates = ref.update(grads, ref_params)
        ref_params = {key: ref_params[key] + ref_updates[key] for key in ref_params}
        for key in SHAPES:
            assert updates[key].dtype == jnp.float32
            np.testing.assert_allclose(
                updates[key], ref_updates[key], rtol=1e-5, atol=1e-6 * config.lr, err_msg=key
            )
            np.testing.assert_allclose(jparams[key], ref_params[key], rtol=1e-5, atol=1e-7)
        if k == 0:  # official convention: the first update has lr = 0
            assert all(np.all(np.asarray(u) == 0) for u in jax.tree.leaves(updates))
    assert ref.clipped > 5 and ref.unclipped > 5  # both AGC branches exercised
    assert int(state[1].count) == 10


def test_agc_per_tensor() -> None:
    clip, pmin = 0.3, 1e-3
    params = {
        "small": jnp.full((4, 5), 2.0),  # ||p|| = 2 sqrt(20)
        "large": jnp.full((3,), -1.0),  # ||p|| = sqrt(3)
        "zero": jnp.zeros((2, 2)),  # limit clip * pmin
    }
    rng = np.random.default_rng(1)
    grads = {
        "small": jnp.asarray(rng.normal(size=(4, 5)) * 0.01, jnp.float32),
        "large": jnp.asarray(rng.normal(size=(3,)) * 100.0, jnp.float32),
        "zero": jnp.asarray(rng.normal(size=(2, 2)), jnp.float32),
    }
    tx = clip_by_agc(clip, pmin)
    out, _ = tx.update(grads, tx.init(params), params)
    np.testing.assert_array_equal(out["small"], grads["small"])  # untouched, bit for bit
    for key, pnorm in (("large", np.sqrt(3.0)), ("zero", 0.0)):
        g, o = np.asarray(grads[key], np.float64), np.asarray(out[key], np.float64)
        limit = clip * max(pmin, pnorm)
        np.testing.assert_allclose(np.linalg.norm(o), limit, rtol=1e-6)
        np.testing.assert_allclose(o, g * limit / np.linalg.norm(g), rtol=1e-6)

    off = clip_by_agc(0.0, pmin)
    out_off, _ = off.update(grads, off.init(params))  # no params needed when disabled
    assert out_off is grads
    with pytest.raises(ValueError, match="params"):
        tx.update(grads, tx.init(params))


def test_rms_and_momentum_first_steps() -> None:
    g = jnp.asarray([3.0, -0.5, 0.0, 1e-8], jnp.float32)
    rms = scale_by_rms(0.999, 1e-20)
    u, s = rms.update(g, rms.init(g))
    # t = 1: nu_hat = g^2, so u = g / (|g| + eps) = sign(g); eps keeps 0 / 0 at 0.
    np.testing.assert_allclose(u, [1.0, -1.0, 0.0, 1.0], rtol=1e-6)
    assert s.nu.dtype == jnp.float32 and int(s.count) == 1

    mom = scale_by_momentum(0.9)
    m, ms = mom.update(g, mom.init(g))
    np.testing.assert_allclose(m, g, rtol=1e-6)  # debiased: first output = first input
    m, ms = mom.update(2 * g, ms)
    np.testing.assert_allclose(m, g * (0.1 * 0.9 + 0.2) / (1 - 0.81), rtol=1e-6)

    gb = g.astype(jnp.bfloat16)  # low-precision grads: state and arithmetic stay float32
    u, s = rms.update(gb, rms.init(gb))
    assert u.dtype == jnp.float32 and s.nu.dtype == jnp.float32


def test_lr_schedule_warmup() -> None:
    sched = lr_schedule(OptimConfig(lr=1e-3, warmup=10))
    values = np.asarray([sched(k) for k in range(14)])
    np.testing.assert_allclose(values, 1e-3 * np.minimum(np.arange(14) / 10, 1.0), rtol=1e-6)
    assert values[0] == 0.0
    assert float(lr_schedule(OptimConfig(lr=1e-3, warmup=0))(0)) == pytest.approx(1e-3)
    defaults = OptimConfig()
    assert (defaults.lr, defaults.warmup, defaults.agc, defaults.agc_pmin) == (
        4e-5,
        1000,
        0.3,
        1e-3,
    )
    assert (defaults.beta1, defaults.beta2, defaults.eps) == (0.9, 0.999, 1e-20)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lr": 0.0}, "lr"),
        ({"lr": -1e-4}, "lr"),
        ({"lr": float("nan")}, "lr"),
        ({"warmup": -1}, "warmup"),
        ({"warmup": 2.5}, "warmup"),
        ({"agc": -0.1}, "agc"),
        ({"agc_pmin": 0.0}, "agc_pmin"),
        ({"beta1": 1.0}, "beta1"),
        ({"beta1": -0.1}, "beta1"),
        ({"beta2": 1.0}, "beta2"),
        ({"eps": -1e-8}, "eps"),
    ],
)
def test_config_validation(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        OptimConfig(**kwargs)


def test_config_frozen_and_agc_off() -> None:
    config = OptimConfig(lr=1e-3, warmup=4, agc=0.0, beta1=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.lr = 1.0  # type: ignore[misc]
    opt = laprop(config)
    params = {"w": jnp.ones((2,))}
    state = opt.init(params)
    for _ in range(2):
        updates, state = opt.update({"w": jnp.asarray([1e3, -1e3])}, state, params)
    # No clipping; beta1 = 0: pure sign-like normalised step of size lr(1) = lr / warmup.
    np.testing.assert_allclose(
        updates["w"], [-config.lr / config.warmup, config.lr / config.warmup], rtol=1e-5
    )
