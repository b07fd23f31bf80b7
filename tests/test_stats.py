"""Online delay statistics (Eq. 9) against numpy counting and the wrapper's relabelled stream."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax import delays
from delayjax.delays import DelayConfig, DelayedEnv, stats
from delayjax.envs import LinearEnv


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


@pytest.mark.slow
def test_estimate_from_the_relabelled_stream_is_unbiased():
    """Eq. 9 over the stream's `past_action_delay` recovers a skewed true pmf within 4 SE."""
    true = delays.from_pmf([0.5, 0.05, 0.05, 0.1, 0.3])
    env = DelayedEnv(
        LinearEnv(action_size=1, episode_length=12),
        DelayConfig(obs_delay=delays.uniform(3), action_delay=true),
    )

    def run(key):
        def body(carry, _):
            state, s = carry
            state = env.step(state, jnp.ones(1))
            rec = state.record
            s = stats.update(
                s,
                stats.histogram(rec.past_action_delay, 4, rec.valid & rec.past_action_delay_valid),
            )
            return (state, s), None

        (_, s), _ = jax.lax.scan(body, (env.reset(key), stats.init(4)), None, length=200)
        return s.counts

    counts = np.asarray(jax.jit(jax.vmap(run))(jax.random.split(jax.random.key(0), 2000))).sum(0)
    n = counts.sum()
    assert n > 100_000
    p = np.asarray(true)
    np.testing.assert_array_less(np.abs(counts / n - p), 4 * np.sqrt(p * (1 - p) / n))
