"""delayjax.baselines.sac against float64 numpy references, gradients and defining properties."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax.baselines import sac

RNG = np.random.default_rng(7)
B, K = 9, 3


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def batch():
    return {
        "reward": RNG.normal(size=B),
        "discount": 0.99 * RNG.integers(0, 2, size=B),  # some terminal transitions
        "q": RNG.normal(size=(B, K)),
        "log_prob": RNG.normal(scale=2.0, size=B),
        "alpha": float(RNG.uniform(0.05, 2.0)),
    }


# ---------------------------------------------------------------------------- numpy references


def np_soft_q_target(r, d, next_q, next_lp, alpha):
    return np.array([r[i] + d[i] * (min(next_q[i]) - alpha * next_lp[i]) for i in range(len(r))])


def np_critic_loss(q, y):
    return 0.5 * np.mean(
        [sum((q[i, k] - y[i]) ** 2 for k in range(q.shape[1])) for i in range(len(y))]
    )


def np_actor_loss(q, lp, alpha):
    return np.mean([alpha * lp[i] - min(q[i]) for i in range(len(lp))])


def np_temperature_loss(log_alpha, lp, target_entropy):
    return -np.exp(log_alpha) * np.mean(lp + target_entropy)


# ---------------------------------------------------------------------------- soft Q target


def test_soft_q_target_matches_numpy_and_has_no_gradient():
    b = batch()
    args = (b["reward"], b["discount"], b["q"], b["log_prob"], b["alpha"])
    y = sac.soft_q_target(*map(jnp.asarray, args))
    assert y.shape == (B,)
    np.testing.assert_allclose(np.asarray(y), np_soft_q_target(*args), rtol=1e-12)
    grads = jax.grad(lambda *a: sac.soft_q_target(*a).sum(), argnums=(0, 1, 2, 3, 4))(
        *map(jnp.asarray, args)
    )
    for g in grads:
        assert np.all(np.asarray(g) == 0.0)


def test_soft_q_target_terminal_is_reward():
    b = batch()
    y = sac.soft_q_target(b["reward"], np.zeros(B), b["q"], b["log_prob"], b["alpha"])
    np.testing.assert_array_equal(np.asarray(y), b["reward"])


# ---------------------------------------------------------------------------- critic loss


def test_critic_loss_matches_numpy_and_its_gradient():
    b = batch()
    y = RNG.normal(size=B)
    loss, grad = jax.value_and_grad(sac.critic_loss)(jnp.asarray(b["q"]), jnp.asarray(y))
    assert loss.shape == ()
    np.testing.assert_allclose(float(loss), np_critic_loss(b["q"], y), rtol=1e-12)
    np.testing.assert_allclose(np.asarray(grad), (b["q"] - y[:, None]) / B, rtol=1e-12)


# ---------------------------------------------------------------------------- actor loss


def test_actor_loss_matches_numpy_and_uses_the_min_critic():
    b = batch()
    q, lp = jnp.asarray(b["q"]), jnp.asarray(b["log_prob"])
    loss = sac.actor_loss(q, lp, b["alpha"])
    np.testing.assert_allclose(
        float(loss), np_actor_loss(b["q"], b["log_prob"], b["alpha"]), rtol=1e-12
    )
    dq, dlp = jax.grad(sac.actor_loss, argnums=(0, 1))(q, lp, b["alpha"])
    want_dq = np.zeros((B, K))
    want_dq[np.arange(B), np.argmin(b["q"], -1)] = -1.0 / B
    np.testing.assert_allclose(np.asarray(dq), want_dq, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(dlp), np.full(B, b["alpha"] / B), rtol=1e-12)


def test_actor_loss_gradient_does_not_flow_into_alpha():
    b = batch()
    q, lp = jnp.asarray(b["q"]), jnp.asarray(b["log_prob"])
    d_log_alpha = jax.grad(lambda la: sac.actor_loss(q, lp, jnp.exp(la)))(jnp.log(b["alpha"]))
    assert float(d_log_alpha) == 0.0
    # ... although the loss does depend on alpha's value.
    assert float(sac.actor_loss(q, lp, 2 * b["alpha"])) != float(sac.actor_loss(q, lp, b["alpha"]))


# ---------------------------------------------------------------------------- temperature


def test_temperature_loss_matches_numpy_and_blocks_log_prob_gradient():
    lp, log_alpha = RNG.normal(scale=2.0, size=B), float(RNG.normal())
    target = sac.default_target_entropy(4)
    assert target == -4.0
    loss = sac.temperature_loss(jnp.asarray(log_alpha), jnp.asarray(lp), target)
    np.testing.assert_allclose(float(loss), np_temperature_loss(log_alpha, lp, target), rtol=1e-12)
    dlp = jax.grad(sac.temperature_loss, argnums=1)(jnp.asarray(log_alpha), jnp.asarray(lp), target)
    assert np.all(np.asarray(dlp) == 0.0)


@pytest.mark.parametrize("entropy_gap", [-1.5, 1.5])
def test_temperature_gradient_sign_by_finite_difference(entropy_gap):
    """Entropy ``-mean log_prob`` below target: descending the loss raises alpha; above: lowers."""
    target = sac.default_target_entropy(3)
    lp = RNG.normal(scale=0.3, size=B)
    lp = lp - lp.mean() - target - entropy_gap  # entropy = target + entropy_gap
    log_alpha, h = float(RNG.normal()), 1e-6
    f = lambda la: float(sac.temperature_loss(jnp.asarray(la), jnp.asarray(lp), target))  # noqa: E731
    fd = (f(log_alpha + h) - f(log_alpha - h)) / (2 * h)
    grad = float(jax.grad(sac.temperature_loss)(jnp.asarray(log_alpha), jnp.asarray(lp), target))
    np.testing.assert_allclose(grad, fd, rtol=1e-6)
    np.testing.assert_allclose(grad, -np.exp(log_alpha) * -entropy_gap, rtol=1e-9)
    # A gradient step moves log_alpha up when entropy is short of the target, down otherwise.
    assert np.sign(-grad) == np.sign(-entropy_gap)


# ---------------------------------------------------------------------------- polyak


def tree(rng, shift=0.0):
    return {"a": rng.normal(size=(3, 2)) + shift, "b": [rng.normal(size=4), rng.normal(size=())]}


def test_polyak_matches_numpy_leafwise():
    target, online, tau = tree(RNG), tree(RNG, 1.0), 0.005
    out = sac.polyak(jax.tree.map(jnp.asarray, target), jax.tree.map(jnp.asarray, online), tau)
    assert jax.tree.structure(out) == jax.tree.structure(target)
    for o, t, n in zip(
        jax.tree.leaves(out), jax.tree.leaves(target), jax.tree.leaves(online), strict=True
    ):
        np.testing.assert_allclose(np.asarray(o), tau * n + (1 - tau) * t, rtol=1e-12)


@settings(max_examples=25, deadline=None)
@given(tau=st.floats(0.0, 1.0), seed=st.integers(0, 2**31 - 1))
def test_polyak_interpolates_and_endpoints_are_exact(tau, seed):
    rng = np.random.default_rng(seed)
    target, online = tree(rng), tree(rng)
    out = sac.polyak(target, online, tau)
    for o, t, n in zip(
        jax.tree.leaves(out), jax.tree.leaves(target), jax.tree.leaves(online), strict=True
    ):
        lo, hi = np.minimum(t, n), np.maximum(t, n)
        assert np.all(np.asarray(o) >= lo - 1e-12) and np.all(np.asarray(o) <= hi + 1e-12)
    copy = sac.polyak(target, online, 1.0)
    keep = sac.polyak(target, online, 0.0)
    for c, k, t, n in zip(*(jax.tree.leaves(x) for x in (copy, keep, target, online)), strict=True):
        np.testing.assert_array_equal(np.asarray(c), n)
        np.testing.assert_array_equal(np.asarray(k), t)


def test_a_mask_averages_the_losses_over_the_kept_samples_only():
    rng = np.random.default_rng(21)
    q, y = rng.normal(size=(7, 2)), rng.normal(size=7)
    log_prob, mask = rng.normal(size=7), np.array([1, 0, 1, 1, 0, 1, 0], bool)
    keep = np.flatnonzero(mask)
    pairs = [
        (sac.critic_loss(jnp.asarray(q), jnp.asarray(y), jnp.asarray(mask)),
         sac.critic_loss(jnp.asarray(q[keep]), jnp.asarray(y[keep]))),
        (sac.actor_loss(jnp.asarray(q), jnp.asarray(log_prob), 0.3, jnp.asarray(mask)),
         sac.actor_loss(jnp.asarray(q[keep]), jnp.asarray(log_prob[keep]), 0.3)),
        (sac.temperature_loss(0.2, jnp.asarray(log_prob), -2.0, jnp.asarray(mask)),
         sac.temperature_loss(0.2, jnp.asarray(log_prob[keep]), -2.0)),
    ]  # fmt: skip
    for masked, subset in pairs:
        np.testing.assert_allclose(float(masked), float(subset), rtol=1e-6)
    assert float(sac.masked_mean(jnp.asarray(y), jnp.zeros(7, bool))) == 0.0
