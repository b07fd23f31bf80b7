"""Delay pmf constructors, validation and sampling."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax import delays
from tests.mc import assert_frequencies_match


@pytest.mark.parametrize("dmax", [0, 1, 4, 8])
def test_uniform(dmax):
    np.testing.assert_allclose(delays.uniform(dmax), np.full(dmax + 1, 1 / (dmax + 1)), rtol=1e-6)


def test_constant_and_geometric_against_numpy():
    np.testing.assert_array_equal(delays.constant(2, 4), [0, 0, 1, 0, 0])
    np.testing.assert_array_equal(delays.constant(3), [0, 0, 0, 1])
    p, dmax = 0.3, 5
    w = np.array([p * (1 - p) ** k for k in range(dmax + 1)])
    np.testing.assert_allclose(delays.geometric(dmax, p), w / w.sum(), rtol=1e-6)
    np.testing.assert_array_equal(delays.geometric(3, 1.0), [1, 0, 0, 0])


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=10).filter(lambda w: sum(w) > 1e-3))
def test_from_pmf_accepts_every_normalised_vector(w):
    p = np.asarray(w) / np.sum(w)
    out = delays.from_pmf(p, dmax=len(w) - 1)
    np.testing.assert_allclose(out, p, rtol=1e-6, atol=1e-7)
    assert delays.dmax_of(out) == len(w) - 1


@pytest.mark.parametrize(
    "probs, dmax, message",
    [
        ([0.5, 0.4], None, "sums to"),
        ([1.2, -0.2], None, "negative entries at delays \\[1\\]"),
        ([np.inf, 0.0], None, "non-finite"),
        ([], None, "non-empty"),
        ([[0.5, 0.5]], None, "1-D"),
        ([0.5, 0.5], 2, "needs 3 entries"),
        ([1.0], -1, "non-negative integer"),
        ([1.0], 0.5, "non-negative integer"),
    ],
)
def test_invalid_pmfs_are_rejected(probs, dmax, message):
    with pytest.raises(ValueError, match=message):
        delays.from_pmf(probs, dmax)


def test_constructor_arguments_are_checked():
    with pytest.raises(ValueError, match="non-negative integer"):
        delays.uniform(-2)
    with pytest.raises(ValueError, match="exceeds dmax"):
        delays.constant(3, 2)
    with pytest.raises(ValueError, match=r"p in \(0, 1\]"):
        delays.geometric(4, 0.0)


def test_sample_frequencies_match_the_pmf():
    pmf = delays.from_pmf([0.05, 0.0, 0.5, 0.15, 0.3])
    n = 200_000
    draws = np.asarray(jax.jit(delays.sample, static_argnums=2)(jax.random.key(0), pmf, (n,)))
    assert draws.dtype == np.int32 and draws.min() >= 0 and draws.max() <= 4
    freq = np.bincount(draws, minlength=5) / n
    p = np.asarray(pmf)
    assert_frequencies_match(freq, p, n)


def test_sample_vmaps_over_keys_and_pmfs():
    keys = jax.random.split(jax.random.key(1), 64)
    pmfs = jnp.stack([delays.constant(0, 3), delays.constant(3)] * 32)
    out = jax.vmap(delays.sample)(keys, pmfs)
    np.testing.assert_array_equal(out, np.tile([0, 3], 32))


def test_parse_specs():
    np.testing.assert_allclose(delays.parse("uniform:4"), delays.uniform(4))
    np.testing.assert_allclose(delays.parse("constant:2"), delays.constant(2))
    np.testing.assert_allclose(delays.parse("geometric:6:0.35"), delays.geometric(6, 0.35))
    np.testing.assert_allclose(delays.parse("pmf:0.2,0.8"), [0.2, 0.8], rtol=1e-6)
    with pytest.raises(ValueError, match="valid forms: uniform:DMAX"):
        delays.parse("poisson:3")
    with pytest.raises(ValueError, match="bad delay spec 'uniform:-1'"):
        delays.parse("uniform:-1")
    with pytest.raises(ValueError, match="sums to"):
        delays.parse("pmf:0.2,0.2")


def test_quantile_never_returns_a_zero_probability_tail():
    """A float32 CDF one ulp short of one must not leak mass into a zero tail."""
    rng = np.random.default_rng(0)
    for _ in range(50):
        w = np.concatenate([rng.random(30), [0.0, 0.0]])
        pmf = jnp.asarray(w / w.sum(), jnp.float32)
        u = jnp.asarray([0.0, 0.5, np.nextafter(np.float32(1), np.float32(0))], jnp.float32)
        assert int(jnp.max(delays.quantile(pmf, u))) <= 29
        np.testing.assert_array_equal(delays.cdf(pmf)[29:], 1.0)
