"""delayjax.baselines.trpo against independent float64 numpy/scipy references on fresh random
inputs: GAE, diagonal Gaussians, conjugate gradient, Fisher-vector products, the TRPO step."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.flatten_util import ravel_pytree
from scipy import stats

from delayjax.baselines.trpo import (
    conjugate_gradient,
    diag_gaussian_entropy,
    diag_gaussian_kl,
    diag_gaussian_log_prob,
    fisher_vector_product,
    generalized_advantage,
    trpo_step,
)


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


# ---------------------------------------------------------------------------- GAE


def np_gae(reward, discount, value, lam):
    """The explicit sum ``A_t = sum_k (prod_{j<k} g_{t+j} λ) δ_{t+k}`` (no recursion)."""
    T = len(reward)
    delta = [reward[t] + discount[t] * value[t + 1] - value[t] for t in range(T)]
    adv = np.zeros(T)
    for t in range(T):
        weight = 1.0
        for k in range(t, T):
            adv[t] += weight * delta[k]
            weight *= discount[k] * lam
    return adv, adv + np.asarray(value[:T])


def random_episodes(rng, T, gamma=0.97):
    """Rewards, ``gamma (1 - terminal)`` with terminals and episode cuts, values ``[T + 1]``."""
    reward = rng.normal(size=T)
    ends = rng.random(T) < 0.2
    ends[rng.integers(T)] = True  # at least one episode end
    discount = gamma * (1.0 - ends)
    value = rng.normal(size=T + 1)
    return reward, discount, value


@pytest.mark.parametrize("seed", range(4))
def test_generalized_advantage_matches_explicit_sum_with_episode_ends(seed):
    rng = np.random.default_rng(seed)
    T = int(rng.integers(5, 30))
    reward, discount, value = random_episodes(rng, T)
    lam = float(rng.uniform(0.3, 1.0))
    adv, target = generalized_advantage(
        jnp.asarray(reward), jnp.asarray(discount), jnp.asarray(value), lam
    )
    ref_adv, ref_target = np_gae(reward, discount, value, lam)
    np.testing.assert_allclose(adv, ref_adv, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(target, ref_target, rtol=1e-12, atol=1e-12)


def test_generalized_advantage_lambda_limits():
    """λ = 1: target is the discounted return bootstrapped at V_T, cut at episode ends;
    λ = 0: the advantage is the TD error."""
    rng = np.random.default_rng(11)
    T = 17
    reward, discount, value = random_episodes(rng, T)
    _, target = generalized_advantage(*map(jnp.asarray, (reward, discount, value)), 1.0)
    ret = np.zeros(T)
    for t in range(T):
        acc, weight = 0.0, 1.0
        for k in range(t, T):
            acc += weight * reward[k]
            weight *= discount[k]
        ret[t] = acc + weight * value[T]
    np.testing.assert_allclose(target, ret, rtol=1e-12, atol=1e-12)
    adv0, _ = generalized_advantage(*map(jnp.asarray, (reward, discount, value)), 0.0)
    np.testing.assert_allclose(adv0, reward + discount * value[1:] - value[:-1], atol=1e-12)


def test_generalized_advantage_vmap_jit():
    rng = np.random.default_rng(3)
    B, T, lam = 3, 9, 0.9
    batch = [random_episodes(rng, T) for _ in range(B)]
    r, g, v = (jnp.asarray(np.stack(x)) for x in zip(*batch, strict=True))
    adv, target = jax.jit(jax.vmap(generalized_advantage, (0, 0, 0, None)))(r, g, v, lam)
    for b in range(B):
        ref_adv, ref_target = np_gae(*batch[b], lam)
        np.testing.assert_allclose(adv[b], ref_adv, atol=1e-12)
        np.testing.assert_allclose(target[b], ref_target, atol=1e-12)


# ---------------------------------------------------------------------------- Gaussians


def random_gaussians(rng, batch=(4,), A=3):
    mean0, mean1 = rng.normal(size=(2, *batch, A))
    log_std0, log_std1 = rng.uniform(-1.0, 0.7, size=(2, *batch, A))
    return mean0, log_std0, mean1, log_std1


def test_diag_gaussian_log_prob_matches_scipy():
    rng = np.random.default_rng(0)
    mean, log_std, _, _ = random_gaussians(rng, (5,), 4)
    x = rng.normal(size=(5, 4)) * 2.0
    got = diag_gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(x))
    ref = [
        stats.multivariate_normal(mean[i], np.diag(np.exp(2 * log_std[i]))).logpdf(x[i])
        for i in range(5)
    ]
    np.testing.assert_allclose(got, ref, rtol=1e-12)
    # A state-independent log_std [A] broadcasts against [B, A] means.
    got_b = diag_gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std[0]), jnp.asarray(x))
    ref_b = stats.norm(mean, np.exp(log_std[0])).logpdf(x).sum(-1)
    np.testing.assert_allclose(got_b, ref_b, rtol=1e-12)


def test_diag_gaussian_kl_matches_matrix_formula():
    rng = np.random.default_rng(1)
    m0, s0, m1, s1 = random_gaussians(rng, (6,), 3)
    got = diag_gaussian_kl(*map(jnp.asarray, (m0, s0, m1, s1)))
    for i in range(6):
        c0, c1 = np.diag(np.exp(2 * s0[i])), np.diag(np.exp(2 * s1[i]))
        inv1 = np.linalg.inv(c1)
        d = m1[i] - m0[i]
        ref = 0.5 * (
            np.trace(inv1 @ c0) + d @ inv1 @ d - 3 + np.log(np.linalg.det(c1) / np.linalg.det(c0))
        )
        np.testing.assert_allclose(got[i], ref, rtol=1e-12)
    same = diag_gaussian_kl(*map(jnp.asarray, (m0, s0, m0, s0)))
    np.testing.assert_allclose(same, 0.0, atol=1e-14)


def test_diag_gaussian_kl_and_entropy_monte_carlo():
    rng = np.random.default_rng(2)
    m0, s0, m1, s1 = (x[0] for x in random_gaussians(rng, (1,), 3))
    n = 200_000
    x = m0 + np.exp(s0) * rng.normal(size=(n, 3))
    lp0 = np.asarray(diag_gaussian_log_prob(jnp.asarray(m0), jnp.asarray(s0), jnp.asarray(x)))
    lp1 = np.asarray(diag_gaussian_log_prob(jnp.asarray(m1), jnp.asarray(s1), jnp.asarray(x)))
    kl = float(diag_gaussian_kl(*map(jnp.asarray, (m0, s0, m1, s1))))
    diff = lp0 - lp1
    assert abs(diff.mean() - kl) < 5 * diff.std() / math.sqrt(n)
    ent = float(diag_gaussian_entropy(jnp.asarray(s0)))
    assert abs(-lp0.mean() - ent) < 5 * lp0.std() / math.sqrt(n)
    ref = stats.multivariate_normal(m0, np.diag(np.exp(2 * s0))).entropy()
    np.testing.assert_allclose(ent, ref, rtol=1e-12)


# ---------------------------------------------------------------------------- conjugate gradient


def random_spd(rng, n, low=0.5, high=5.0):
    q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return q @ np.diag(rng.uniform(low, high, n)) @ q.T


@pytest.mark.parametrize("seed", range(3))
def test_conjugate_gradient_matches_solve(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(4, 16))
    M, b = random_spd(rng, n), rng.normal(size=n)
    Mj = jnp.asarray(M)
    solve = jax.jit(lambda b: conjugate_gradient(lambda v: Mj @ v, b, iters=3 * n, tol=1e-24))
    np.testing.assert_allclose(solve(jnp.asarray(b)), np.linalg.solve(M, b), rtol=1e-8)


def test_conjugate_gradient_first_iterate():
    """One iteration is the exact line search along ``b``: ``x = (b.b / b.Mb) b``."""
    rng = np.random.default_rng(7)
    M, b = random_spd(rng, 6), rng.normal(size=6)
    x = conjugate_gradient(lambda v: jnp.asarray(M) @ v, jnp.asarray(b), iters=1)
    np.testing.assert_allclose(x, (b @ b) / (b @ M @ b) * b, rtol=1e-12)


def test_conjugate_gradient_masks_after_convergence():
    """On ``c I`` with ``c`` a power of two CG is exact, in floating point too, after one
    iteration; the residual is then exactly 0 and unmasked iterations would divide 0 by 0."""
    rng = np.random.default_rng(8)
    c, b = 2.0 ** float(rng.integers(-3, 4)), rng.normal(size=5)
    x = jax.jit(lambda b: conjugate_gradient(lambda v: c * v, b, iters=10))(jnp.asarray(b))
    assert np.all(np.isfinite(x))
    np.testing.assert_allclose(x, b / c, rtol=1e-12)


# ---------------------------------------------------------------------------- Fisher products


def mlp_policy(params, obs):
    h = jnp.tanh(obs @ params["w1"] + params["b1"])
    mean = h @ params["w2"] + params["b2"]
    return mean, jnp.broadcast_to(params["log_std"], mean.shape)


def init_mlp(rng, obs_dim=3, hidden=4, act=2):
    def arr(*shape):
        return jnp.asarray(rng.normal(size=shape) * 0.7)

    return {
        "w1": arr(obs_dim, hidden),
        "b1": arr(hidden),
        "w2": arr(hidden, act),
        "b2": arr(act),
        "log_std": jnp.asarray(rng.uniform(-1.0, 0.0, act)),
    }


def mean_kl_from(old_params, obs):
    old_mean, old_log_std = mlp_policy(old_params, obs)
    old_mean, old_log_std = jax.lax.stop_gradient((old_mean, old_log_std))

    def kl(params):
        mean, log_std = mlp_policy(params, obs)
        return jnp.mean(diag_gaussian_kl(old_mean, old_log_std, mean, log_std))

    return kl


def test_fisher_vector_product_matches_explicit_hessian_and_fisher():
    rng = np.random.default_rng(4)
    params = init_mlp(rng)
    obs = jnp.asarray(rng.normal(size=(7, 3)))
    kl = mean_kl_from(params, obs)
    flat, unravel = ravel_pytree(params)
    H = jax.hessian(lambda v: kl(unravel(v)))(flat)
    damping = 0.1
    fvp = jax.jit(fisher_vector_product(kl, params, damping))
    for _ in range(3):
        v = jnp.asarray(rng.normal(size=flat.shape))
        np.testing.assert_allclose(fvp(v), H @ v + damping * v, rtol=1e-10, atol=1e-12)
    # At π = π_old the KL's Hessian is the Fisher matrix: the mean over states of J^T F J,
    # J the Jacobian of (mean, log_std) in the parameters and F = diag(1/std^2, 2).
    fisher = np.zeros_like(np.asarray(H))
    for x in obs:
        J = jax.jacfwd(lambda v, x=x: jnp.concatenate(mlp_policy(unravel(v), x[None])[0:2], -1))(
            flat
        )[0]
        std2 = np.exp(2 * np.asarray(params["log_std"]))
        F = np.diag(np.concatenate([1 / std2, 2 * np.ones(2)]))
        fisher += np.asarray(J).T @ F @ np.asarray(J) / len(obs)
    np.testing.assert_allclose(H, fisher, rtol=1e-10, atol=1e-12)


# ---------------------------------------------------------------------------- TRPO step


def linear_policy(params, obs):
    return obs @ params["w"] + params["b"], jnp.broadcast_to(params["log_std"], (len(obs), 2))


def trpo_problem(seed, n=256):
    rng = np.random.default_rng(seed)
    params = {
        "w": jnp.asarray(rng.normal(size=(3, 2)) * 0.5),
        "b": jnp.asarray(rng.normal(size=2) * 0.3),
        "log_std": jnp.asarray(rng.uniform(-0.7, -0.2, 2)),
    }
    obs = rng.normal(size=(n, 3))
    mean, log_std = (np.asarray(x) for x in linear_policy(params, jnp.asarray(obs)))
    act = mean + np.exp(log_std) * rng.normal(size=mean.shape)
    adv = rng.normal(size=n) + act.sum(-1)  # some correlation with the actions
    adv = (adv - adv.mean()) / adv.std()
    logp_old = stats.norm(mean, np.exp(log_std)).logpdf(act).sum(-1)
    return params, obs, act, adv, logp_old, mean, log_std


def np_policy(params, obs):
    p = {k: np.asarray(v) for k, v in params.items()}
    mean = obs @ p["w"] + p["b"]
    return mean, np.broadcast_to(p["log_std"], mean.shape)


def np_surrogate_kl(params, obs, act, adv, logp_old, mean_old, log_std_old):
    mean, log_std = np_policy(params, obs)
    logp = stats.norm(mean, np.exp(log_std)).logpdf(act).sum(-1)
    sur = np.mean(np.exp(logp - logp_old) * adv)
    v0, v1 = np.exp(2 * log_std_old), np.exp(2 * log_std)
    kl = np.mean(np.sum(log_std - log_std_old + (v0 + (mean_old - mean) ** 2) / (2 * v1) - 0.5, -1))
    return sur, kl


def jax_objectives(obs, act, adv, logp_old, mean_old, log_std_old):
    obs, act, adv, logp_old, mean_old, log_std_old = map(
        jnp.asarray, (obs, act, adv, logp_old, mean_old, log_std_old)
    )

    def surrogate(params):
        mean, log_std = linear_policy(params, obs)
        return jnp.mean(jnp.exp(diag_gaussian_log_prob(mean, log_std, act) - logp_old) * adv)

    def kl(params):
        mean, log_std = linear_policy(params, obs)
        return jnp.mean(diag_gaussian_kl(mean_old, log_std_old, mean, log_std))

    return surrogate, kl


@pytest.mark.parametrize("seed", range(2))
def test_trpo_step_respects_trust_region_and_improves(seed):
    params, *data = trpo_problem(seed)
    surrogate, kl = jax_objectives(*data)
    max_kl = 0.01
    new, info = jax.jit(lambda p: trpo_step(p, surrogate, kl, max_kl=max_kl))(params)
    sur0, kl0 = np_surrogate_kl(params, *data)
    sur1, kl1 = np_surrogate_kl(new, *data)
    assert abs(kl0) < 1e-14
    assert bool(info["accepted"])
    assert kl1 <= max_kl + 1e-9
    assert sur1 > sur0
    np.testing.assert_allclose(info["kl"], kl1, rtol=1e-9)
    np.testing.assert_allclose(info["improvement"], sur1 - sur0, rtol=1e-8)
    assert 0.0 < float(info["step_fraction"]) <= 1.0


def test_trpo_step_is_the_scaled_natural_gradient():
    """For a tiny trust region the full step is accepted; it must equal
    ``sqrt(2δ / x.(H+λ)x) x`` with ``x = (H+λ)^{-1} g`` (explicit Hessian, ``np.linalg.solve``),
    its KL must be ~δ, and its length must scale as ``sqrt(δ)``."""
    params, *data = trpo_problem(5)
    surrogate, kl = jax_objectives(*data)
    flat, unravel = ravel_pytree(params)
    g = np.asarray(jax.grad(lambda v: surrogate(unravel(v)))(flat))
    H = np.asarray(jax.hessian(lambda v: kl(unravel(v)))(flat))
    damping = 1e-3
    A = H + damping * np.eye(len(flat))
    x = np.linalg.solve(A, g)
    norms = {}
    for max_kl in (1e-4, 1e-6):
        new, info = trpo_step(params, surrogate, kl, max_kl=max_kl, damping=damping, cg_iters=20)
        step = np.asarray(ravel_pytree(new)[0] - flat)
        # CG stops once |r|^2 < 1e-10 (the paper's tolerance): a ~1e-5 relative error here.
        np.testing.assert_allclose(step, math.sqrt(2 * max_kl / (x @ A @ x)) * x, rtol=1e-3)
        assert float(info["step_fraction"]) == 1.0
        np.testing.assert_allclose(np_surrogate_kl(new, *data)[1], max_kl, rtol=0.05)
        norms[max_kl] = np.linalg.norm(step)
        np.testing.assert_allclose(info["step_norm"], norms[max_kl], rtol=1e-10)
    np.testing.assert_allclose(norms[1e-6] / norms[1e-4], 0.1, rtol=1e-6)


def test_trpo_step_keeps_params_when_line_search_fails():
    """A surrogate whose gradient points up but which falls off at every tried step length."""
    params, *data = trpo_problem(6)
    base, kl = jax_objectives(*data)
    flat0 = ravel_pytree(params)[0]

    def surrogate(p):
        return base(p) - 1e6 * jnp.sum(jnp.square(ravel_pytree(p)[0] - flat0))

    new, info = trpo_step(params, surrogate, kl, max_kl=0.01)
    assert not bool(info["accepted"])
    for k in params:
        np.testing.assert_array_equal(new[k], params[k])
    assert float(info["kl"]) == 0.0 and float(info["step_fraction"]) == 0.0
    assert float(info["expected_improvement"]) > 0.0
