"""Online delay statistics (Eq. 9) against numpy counting and the wrapper's relabelled stream."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax import delays
from delayjax.delays import DelayConfig, DelayedEnv, stats
from delayjax.envs import LinearEnv
from tests.mc import assert_frequencies_match


def test_counts_match_numpy_with_mask():
    rng = np.random.default_rng(0)
    d = rng.integers(0, 5, size=(7, 11))
    mask = rng.random((7, 11)) < 0.6
    s = stats.init(4)
    s = jax.jit(lambda s: stats.update(s, stats.histogram(d, 4, mask)))(s)
    want = np.bincount(d[mask], minlength=5)
    np.testing.assert_array_equal(s.counts, want)
    np.testing.assert_allclose(stats.pmf(s), want / want.sum(), rtol=1e-6)
    assert int(stats.count(s)) == mask.sum()


def test_dirichlet_prior_is_the_posterior_mean():
    s = stats.init(3, prior=[1.0, 2.0, 0.5, 0.5])
    np.testing.assert_allclose(stats.pmf(s), [0.25, 0.5, 0.125, 0.125], rtol=1e-6)
    s = stats.update(s, stats.histogram(jnp.array([0, 0, 3]), 3))
    np.testing.assert_allclose(stats.pmf(s), np.array([3, 2, 0.5, 1.5]) / 7, rtol=1e-6)


def test_no_prior_no_data_is_uniform_not_nan():
    np.testing.assert_allclose(stats.pmf(stats.init(4)), np.full(5, 0.2))


def test_incremental_updates_equal_one_batch_update_and_vmap():
    rng = np.random.default_rng(1)
    d = rng.integers(0, 3, size=(4, 50))
    seq = stats.init(2, prior=1.0)
    for chunk in d:
        seq = stats.update(seq, stats.histogram(chunk, 2))
    once = stats.update(stats.init(2, prior=1.0), stats.histogram(d, 2))
    np.testing.assert_array_equal(seq.counts, once.counts)
    batched = jax.vmap(lambda c: stats.update(stats.init(2), stats.histogram(c, 2)))(d)
    np.testing.assert_array_equal(batched.counts.sum(0), once.counts)


def test_bad_prior_and_bins_are_rejected():
    with pytest.raises(ValueError, match="non-negative"):
        stats.init(2, prior=-1.0)
    with pytest.raises(ValueError, match="3 entries"):
        stats.init(2, prior=[1.0, 1.0])
    with pytest.raises(ValueError, match="delay bins"):
        stats.update(stats.init(2), jnp.ones(4))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 8), st.integers(0, 2**31 - 1), st.booleans())
def test_delay_pmf_from_ages_inverts_the_exact_marginal(dmax, seed, sparse):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(dmax + 1, 0.6))
    if sparse:  # exact zeros, including a zero tail
        p = p * (rng.random(dmax + 1) < 0.6)
        p[rng.integers(0, dmax + 1)] += 0.3
        p = p / p.sum()
    with jax.enable_x64(True):
        ages = delays.executed_age_marginal(jnp.asarray(p), "exact")
        back = np.asarray(stats.delay_pmf_from_ages(ages))
    np.testing.assert_allclose(back, p, atol=1e-10)


@pytest.mark.slow
def test_delay_estimate_from_executed_age_reports():
    """Counting the stream's executed ages and inverting recovers a skewed true pmf."""
    true = delays.from_pmf([0.5, 0.05, 0.05, 0.1, 0.3])
    dmax = 4
    env = DelayedEnv(
        LinearEnv(action_size=1, episode_length=30),
        DelayConfig(obs_delay=delays.uniform(3), action_delay=true),
    )

    def run(key):
        def body(carry, _):
            state, s = carry
            state = env.step(state, jnp.ones(1))
            rec = state.record
            use = rec.valid & ~rec.last & (rec.step >= dmax)
            s = stats.update(s, stats.histogram(rec.executed_age, dmax, use))
            return (state, s), None

        (_, s), _ = jax.lax.scan(body, (env.reset(key), stats.init(dmax)), None, length=300)
        return s.counts

    counts = np.asarray(jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 1000))).sum(0)
    n = counts.sum()
    assert n > 200_000
    # The age law itself is the exact stationary marginal...
    pi = np.asarray(delays.executed_age_marginal(true, "exact"))
    assert_frequencies_match(counts / n, pi, int(n))
    # ...and its inversion is the delay pmf, to within the propagated sampling error.
    est = np.asarray(stats.delay_pmf_from_ages(counts / n))
    np.testing.assert_allclose(est, np.asarray(true), atol=0.01)
