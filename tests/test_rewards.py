"""delayjax.envs.rewards.tolerance against dm_control.utils.rewards.tolerance itself."""

from __future__ import annotations

import zlib

import jax
import numpy as np
import pytest
from dm_control.utils import rewards as dm_rewards

from delayjax.envs.rewards import tolerance

SIGMOIDS = [
    "gaussian",
    "hyperbolic",
    "long_tail",
    "reciprocal",
    "cosine",
    "linear",
    "quadratic",
    "tanh_squared",
]
BOUNDS = [(0.0, 0.0), (-0.5, 1.2), (1.2, float("inf")), (-float("inf"), -0.3)]


@pytest.mark.parametrize("sigmoid", SIGMOIDS)
@pytest.mark.parametrize("bounds", BOUNDS)
@pytest.mark.parametrize("margin", [0.0, 0.6, 3.0])
def test_tolerance_matches_dm_control(sigmoid, bounds, margin):
    rng = np.random.default_rng(zlib.crc32(repr((sigmoid, bounds, margin)).encode()))
    x = np.concatenate([rng.normal(scale=3.0, size=500), [b for b in bounds if np.isfinite(b)]])
    value = float(rng.uniform(0.05, 0.9))
    with jax.enable_x64(True):
        got = np.asarray(jax.jit(lambda v: tolerance(v, bounds, margin, sigmoid, value))(x))
    want = dm_rewards.tolerance(
        x, bounds=bounds, margin=margin, sigmoid=sigmoid, value_at_margin=value
    )
    # 1 - tanh(u)^2 cancels for large u: agreement is absolute there (1e-14).
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-14)
    assert 0 < (got == 1).sum() < got.size  # the draws hit both sides of the bounds


def test_tolerance_float32_within_1e6():
    x = np.random.default_rng(0).normal(scale=2, size=1000).astype(np.float32)
    got = np.asarray(tolerance(x, (0.1, 0.4), 0.7, "gaussian", 0.2))
    want = dm_rewards.tolerance(
        x.astype(np.float64), bounds=(0.1, 0.4), margin=0.7, value_at_margin=0.2
    )
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(bounds=(1.0, 0.0)), "exceeds upper bound"),
        (dict(margin=-1.0), "non-negative"),
        (dict(margin=1.0, sigmoid="logistic"), "valid choices: gaussian"),
        (dict(margin=1.0, value_at_margin=0.0), "out of range for 'gaussian'"),
        (dict(margin=1.0, sigmoid="linear", value_at_margin=1.0), "out of range"),
    ],
)
def test_bad_parameters(kwargs, message):
    with pytest.raises(ValueError, match=message):
        tolerance(np.zeros(3), **kwargs)
