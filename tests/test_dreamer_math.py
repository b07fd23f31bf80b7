"""delayjax.dreamer against independent float64 numpy references and their defining properties."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax.dreamer import (
    categorical_kl,
    kl_loss,
    lambda_return,
    return_norm_apply,
    return_norm_init,
    return_norm_scale,
    return_norm_update,
    symexp,
    symlog,
    twohot_bins,
    twohot_decode,
    twohot_encode,
    unimix,
)

FINITE = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


# ---------------------------------------------------------------------------- numpy references


def np_symlog(x):
    return np.array([math.copysign(math.log(1 + abs(v)), v) for v in np.ravel(x)]).reshape(
        np.shape(x)
    )


def np_bins(n=255, low=-20.0, high=20.0):
    return np.array([math.copysign(math.exp(abs(u)) - 1, u) for u in np.linspace(low, high, n)])


def np_twohot(x, bins):
    """Explicit linear search for the bracketing pair."""
    out = np.zeros((len(x), len(bins)))
    for i, v in enumerate(x):
        if v <= bins[0]:
            out[i, 0] = 1.0
        elif v >= bins[-1]:
            out[i, -1] = 1.0
        else:
            k = next(j for j in range(len(bins) - 1) if bins[j] <= v < bins[j + 1])
            w = (v - bins[k]) / (bins[k + 1] - bins[k])
            out[i, k], out[i, k + 1] = 1 - w, w
    return out


def np_lambda_return(r, c, v, boot, lam, gamma):
    T = len(r)
    v_next = [*v[1:], boot]
    out = np.zeros(T)
    ret = boot
    for t in reversed(range(T)):
        ret = r[t] + gamma * c[t] * ((1 - lam) * v_next[t] + lam * ret)
        out[t] = ret
    return out


def np_softmax(logits):
    e = np.exp(logits - logits.max(-1, keepdims=True))
    return e / e.sum(-1, keepdims=True)


def np_kl(p, q):
    """Explicit sum over latents and classes of p log(p / q), probabilities [..., L, K]."""
    total = np.zeros(p.shape[:-2])
    for idx in np.ndindex(*p.shape[:-2]):
        for latent in range(p.shape[-2]):
            for k in range(p.shape[-1]):
                a, b = p[(*idx, latent, k)], q[(*idx, latent, k)]
                total[idx] += a * math.log(a / b)
    return total


# ---------------------------------------------------------------------------------- transforms


def test_symlog_symexp_match_numpy():
    x = np.random.default_rng(0).normal(scale=50.0, size=300)
    np.testing.assert_allclose(np.asarray(symlog(x)), np_symlog(x), rtol=1e-14)
    y = np.random.default_rng(1).normal(scale=5.0, size=300)
    want = np.sign(y) * (np.exp(np.abs(y)) - 1)
    np.testing.assert_allclose(np.asarray(symexp(y)), want, rtol=1e-13)


@settings(max_examples=200, deadline=None)
@given(FINITE)
def test_symexp_inverts_symlog(x):
    got = float(symexp(symlog(jnp.float64(x))))
    assert got == pytest.approx(x, rel=1e-13, abs=1e-300)


def test_bins_are_symexp_linspace_and_symmetric():
    bins = np.asarray(twohot_bins())
    assert bins.shape == (255,)
    np.testing.assert_allclose(bins, np_bins(), rtol=1e-12)
    np.testing.assert_array_equal(bins[::-1], -bins)
    assert bins[127] == 0.0 and np.all(np.diff(bins) > 0)
    even = np.asarray(twohot_bins(8, -3.0, 3.0))
    np.testing.assert_allclose(even, np_bins(8, -3.0, 3.0), rtol=1e-12)
    np.testing.assert_array_equal(even[::-1], -even)
    np.testing.assert_allclose(np.asarray(twohot_bins(9, -1.0, 4.0)), np_bins(9, -1.0, 4.0))


def test_bins_reject_bad_arguments():
    with pytest.raises(ValueError, match="num_bins >= 2"):
        twohot_bins(1)
    with pytest.raises(ValueError, match="low < high"):
        twohot_bins(5, 1.0, 1.0)


def test_twohot_encode_matches_explicit_search():
    rng = np.random.default_rng(2)
    bins = np.asarray(twohot_bins(41, -6.0, 6.0))
    x = np.concatenate(
        [rng.normal(scale=30.0, size=400), bins[[0, 7, 20, 40]], [-1e4, 1e4, bins[-1] * 1.5]]
    )
    got = np.asarray(jax.jit(twohot_encode)(x, bins))
    np.testing.assert_allclose(got, np_twohot(x, bins), atol=1e-12)
    assert np.all(got >= 0)
    np.testing.assert_allclose(got.sum(-1), 1.0, rtol=1e-14)
    assert ((got > 0).sum(-1) <= 2).all()


@settings(max_examples=200, deadline=None)
@given(st.floats(-1e8, 1e8, allow_nan=False))
def test_twohot_round_trip_and_weights(x):
    bins = twohot_bins()
    w = twohot_encode(jnp.float64(x), bins)
    assert float(w.min()) >= 0 and float(w.sum()) == pytest.approx(1.0, abs=1e-15)
    back = float(twohot_decode(w, bins))
    assert back == pytest.approx(x, rel=1e-12, abs=1e-12)


def test_twohot_clips_outside_range():
    bins = twohot_bins(11, -2.0, 2.0)
    w = np.asarray(twohot_encode(jnp.array([-1e3, 1e3]), bins))
    np.testing.assert_array_equal(w[0], np.eye(11)[0])
    np.testing.assert_array_equal(w[1], np.eye(11)[-1])
    np.testing.assert_allclose(np.asarray(twohot_decode(w, bins)), [bins[0], bins[-1]])


def test_twohot_decode_matches_expectation_and_uniform_is_zero():
    rng = np.random.default_rng(3)
    bins = np.asarray(twohot_bins())
    probs = np_softmax(rng.normal(scale=2.0, size=(6, 4, 255)))
    got = np.asarray(jax.jit(twohot_decode)(probs, bins))
    want = np.einsum("...k,k->...", probs, np_bins())
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-9)
    with jax.enable_x64(False):
        uniform = jnp.full((255,), 1 / 255, jnp.float32)
        assert float(twohot_decode(uniform, twohot_bins())) == 0.0


# ------------------------------------------------------------------------------------- returns


@pytest.mark.parametrize("lam", [0.0, 0.3, 0.95, 1.0])
def test_lambda_return_matches_backward_loop(lam):
    rng = np.random.default_rng(int(lam * 100) + 4)
    T = 15
    r, v = rng.normal(size=T), rng.normal(size=T)
    c = rng.uniform(0.2, 1.0, size=T) * (rng.uniform(size=T) > 0.15)
    boot, gamma = rng.normal(), 0.97
    got = jax.jit(lambda *a: lambda_return(*a, lam=lam, discount=gamma))(r, c, v, boot)
    np.testing.assert_allclose(np.asarray(got), np_lambda_return(r, c, v, boot, lam, gamma))


def test_lambda_one_is_monte_carlo_and_zero_is_td():
    rng = np.random.default_rng(5)
    T = 12
    r, v, c = rng.normal(size=T), rng.normal(size=T), rng.uniform(0.5, 1.0, size=T)
    boot, gamma = rng.normal(), 0.9
    mc = [
        sum(r[k] * gamma ** (k - t + 1) / gamma * np.prod(c[t:k]) for k in range(t, T))
        + boot * gamma ** (T - t) * np.prod(c[t:])
        for t in range(T)
    ]
    got1 = lambda_return(r, c, v, boot, lam=1.0, discount=gamma)
    np.testing.assert_allclose(np.asarray(got1), mc, rtol=1e-12)
    v_next = np.append(v[1:], boot)
    got0 = lambda_return(r, c, v, boot, lam=0.0, discount=gamma)
    np.testing.assert_allclose(np.asarray(got0), r + gamma * c * v_next, rtol=1e-12)


def test_lambda_return_vmaps_over_batch():
    rng = np.random.default_rng(6)
    B, T = 5, 9
    r, c, v = rng.normal(size=(B, T)), rng.uniform(size=(B, T)), rng.normal(size=(B, T))
    boot = rng.normal(size=B)
    got = np.asarray(jax.vmap(lambda *a: lambda_return(*a, lam=0.95))(r, c, v, boot))
    for b in range(B):
        np.testing.assert_allclose(got[b], np_lambda_return(r[b], c[b], v[b], boot[b], 0.95, 1))


def test_return_normaliser_matches_numpy_ema():
    rng = np.random.default_rng(7)
    update = jax.jit(return_norm_update)
    state, lo, hi = return_norm_init(jnp.float64), 0.0, 0.0
    assert float(return_norm_scale(state)) == 1.0
    for i in range(5):
        x = rng.normal(loc=i, scale=30.0 * (i + 1), size=(16, 15))
        state = update(state, x)
        lo = 0.99 * lo + 0.01 * np.percentile(x, 5)
        hi = 0.99 * hi + 0.01 * np.percentile(x, 95)
        np.testing.assert_allclose([float(state.lo), float(state.hi)], [lo, hi], rtol=1e-12)
        scale = max(1.0, hi - lo)
        np.testing.assert_allclose(float(return_norm_scale(state)), scale, rtol=1e-12)
        adv = rng.normal(size=7)
        np.testing.assert_allclose(np.asarray(return_norm_apply(state, adv)), adv / scale)
    assert hi - lo > 1  # the draws exercise the range branch as well as the limit branch


def test_return_normaliser_passes_no_gradient_to_scale():
    state = return_norm_update(return_norm_init(jnp.float64), jnp.linspace(-300.0, 300.0, 50))
    grad = jax.grad(lambda s: return_norm_apply(s, jnp.float64(2.0)))(state)
    assert float(grad.lo) == 0.0 and float(grad.hi) == 0.0


# --------------------------------------------------------------------------------- categorical


def test_unimix_matches_numpy_and_bounds():
    rng = np.random.default_rng(8)
    logits = rng.normal(scale=10.0, size=(3, 32, 16))
    got = np.asarray(unimix(logits, 0.01))
    np.testing.assert_allclose(got, 0.99 * np_softmax(logits) + 0.01 / 16, rtol=1e-13)
    np.testing.assert_allclose(got.sum(-1), 1.0, rtol=1e-14)
    assert np.all(got >= 0.01 / 16)


def test_categorical_kl_matches_explicit_sums():
    rng = np.random.default_rng(9)
    p, q = rng.normal(scale=2.0, size=(2, 3, 4, 5)), rng.normal(scale=2.0, size=(2, 3, 4, 5))
    got = np.asarray(jax.jit(categorical_kl)(p, q))
    assert got.shape == (2, 3)
    np.testing.assert_allclose(got, np_kl(np_softmax(p), np_softmax(q)), rtol=1e-12)
    assert np.all(got > 0)
    np.testing.assert_allclose(np.asarray(categorical_kl(p, p)), 0.0, atol=1e-14)


@settings(max_examples=50, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_categorical_kl_nonnegative(seed):
    rng = np.random.default_rng(seed)
    p, q = rng.normal(scale=5.0, size=(2, 4, 6)), rng.normal(scale=5.0, size=(2, 4, 6))
    assert np.all(np.asarray(categorical_kl(p, q)) >= -1e-12)


def test_kl_loss_matches_numpy():
    rng = np.random.default_rng(10)
    post = rng.normal(scale=2.0, size=(2, 6, 4, 5))
    spread = np.linspace(0.1, 3.0, 12).reshape(2, 6, 1, 1)
    prior = post + spread * rng.normal(size=post.shape)
    terms = jax.jit(kl_loss)(post, prior)
    kl = np_kl(0.99 * np_softmax(post) + 0.002, 0.99 * np_softmax(prior) + 0.002)
    assert (kl > 1).any() and (kl < 1).any()  # both sides of the free-bits threshold
    np.testing.assert_allclose(np.asarray(terms.kl), kl, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(terms.dyn), np.maximum(1.0, kl), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(terms.rep), 0.1 * np.maximum(1.0, kl), rtol=1e-12)
    zero = kl_loss(post, post, free=0.0)
    np.testing.assert_allclose(np.asarray(zero.dyn), 0.0, atol=1e-14)


def _grads(post, prior, **kw):
    def f(which):
        return lambda a, b: getattr(kl_loss(a, b, **kw), which).sum()

    return {w: jax.grad(f(w), argnums=(0, 1))(post, prior) for w in ("dyn", "rep")}


def test_stop_gradients_dyn_trains_prior_rep_trains_posterior():
    rng = np.random.default_rng(11)
    post, prior = rng.normal(scale=3.0, size=(6, 4, 5)), rng.normal(scale=3.0, size=(6, 4, 5))
    assert np.all(np.asarray(kl_loss(post, prior).kl) > 1.0)  # above free bits everywhere
    g = _grads(post, prior)
    assert np.all(np.asarray(g["dyn"][0]) == 0) and np.abs(np.asarray(g["dyn"][1])).max() > 1e-3
    assert np.all(np.asarray(g["rep"][1]) == 0) and np.abs(np.asarray(g["rep"][0])).max() > 1e-3


def test_free_bits_zero_gradient_below_threshold():
    rng = np.random.default_rng(12)
    post = rng.normal(size=(6, 4, 5))
    prior = post + 0.1 * rng.normal(size=post.shape)
    kl = np.asarray(kl_loss(post, prior).kl)
    assert np.all((kl > 0) & (kl < 1.0))
    for grad in _grads(post, prior).values():
        assert all(np.all(np.asarray(g) == 0) for g in grad)
    for grad in _grads(post, prior, free=0.0).values():  # no free bits: gradients return
        assert max(np.abs(np.asarray(g)).max() for g in grad) > 1e-4


def test_float32_in_float32_out():
    rng = np.random.default_rng(14)
    with jax.enable_x64(False):
        bins = twohot_bins()
        x = jnp.asarray(rng.normal(scale=100.0, size=64), jnp.float32)
        w = twohot_encode(x, bins)
        assert bins.dtype == w.dtype == twohot_decode(w, bins).dtype == jnp.float32
        np.testing.assert_allclose(np.asarray(twohot_decode(w, bins)), np.asarray(x), rtol=1e-5)
        r = jnp.asarray(rng.normal(size=10), jnp.float32)
        assert lambda_return(r, r, r, r[0], 0.95).dtype == jnp.float32
        state = return_norm_update(return_norm_init(), r)
        assert state.lo.dtype == state.hi.dtype == jnp.float32
        logits = jnp.asarray(rng.normal(size=(3, 4, 5)), jnp.float32)
        assert unimix(logits).dtype == kl_loss(logits, logits[::-1]).dyn.dtype == jnp.float32
