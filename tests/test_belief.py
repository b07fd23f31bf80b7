"""delayjax.baselines.belief: MADE masks, the conditional MAF against the change of variables
(explicit Jacobians), normalisation on a grid, the encoder's batching and inputs, and fitting a
synthetic delayed linear system to its true noise likelihood."""

from __future__ import annotations

import math
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from scipy import stats

from delayjax.baselines.belief import (
    MADE,
    BeliefEncoder,
    BeliefModel,
    ConditionalMAF,
    belief_log_prob,
    belief_loss,
    made_masks,
)


@pytest.fixture
def x64():
    with jax.enable_x64(True):
        yield


def perturb(params, seed, scale):
    """Add N(0, scale^2) numpy noise to every parameter (the MADE output layers start at
    zero); the leaves come back as numpy arrays of the parameters' dtype."""
    rng = np.random.default_rng(seed)

    def noisy(p):
        p = np.asarray(p)
        return (p + scale * rng.normal(size=p.shape)).astype(p.dtype)

    return jax.tree_util.tree_map(noisy, params)


# ---------------------------------------------------------------------------- MADE


@pytest.mark.parametrize(("dim", "hidden"), [(1, 4), (2, 1), (3, 2), (4, 7), (5, 16)])
def test_made_masks_connect_exactly_the_earlier_inputs(dim, hidden):
    m_in, m_hidden, m_out = made_masks(dim, hidden)
    reach = (m_in @ m_hidden @ m_out) > 0  # [in, out]: a path from input j to output i
    earlier = np.arange(dim)[:, None] < np.arange(dim)[None, :]
    np.testing.assert_array_equal(reach, earlier)


def test_made_is_autoregressive_and_conditional(x64):
    dim, cdim = 4, 3
    made = MADE(hidden=12)
    key = jax.random.key(0)
    x = jax.random.normal(jax.random.key(1), (dim,), jnp.float64)
    cond = jax.random.normal(jax.random.key(2), (cdim,), jnp.float64)
    params = perturb(jax.jit(made.init)(key, x, cond), 3, 0.5)

    def out(x, cond):
        return jnp.concatenate(made.apply(params, x, cond))  # [shift, log_scale]: [2 dim]

    jacobians = jax.jit(jax.jacfwd(out, argnums=(0, 1)))
    lower = np.arange(dim)[:, None] > np.arange(dim)[None, :]  # [out i, in j]: j < i
    seen = np.zeros((2 * dim, dim), bool)
    for k in range(4):
        xk = jax.random.normal(jax.random.fold_in(key, k), (dim,), jnp.float64)
        J, Jc = (np.asarray(j) for j in jacobians(xk, cond))  # [2 dim, dim], [2 dim, cdim]
        for half in (J[:dim], J[dim:]):
            assert np.all(half[~lower] == 0.0)  # exactly: no path through the masks
        seen |= np.abs(J) > 1e-9
        assert np.all(np.abs(Jc).sum(-1) > 1e-6)  # every output (dimension 0 too) sees cond
    np.testing.assert_array_equal(seen, np.concatenate([lower, lower]))


# ---------------------------------------------------------------------------- flow


def init_flow(dim, cdim, blocks=3, hidden=10, scale=0.4, seed=0):
    flow = ConditionalMAF(blocks=blocks, hidden=hidden)
    x = jnp.zeros((dim,), jnp.float64)
    c = jnp.zeros((cdim,), jnp.float64)
    params = jax.jit(flow.init)(jax.random.key(seed), x, c)
    return flow, perturb(params, seed + 1, scale)


def test_maf_log_prob_is_the_change_of_variables(x64):
    dim, cdim = 3, 2
    flow, params = init_flow(dim, cdim)
    rng = np.random.default_rng(0)

    @jax.jit
    def evaluate(x, c):
        def u_of(x):
            return flow.apply(params, x, c, method=ConditionalMAF.forward)[0]

        u, log_det = flow.apply(params, x, c, method=ConditionalMAF.forward)
        return jax.jacfwd(u_of)(x), u, log_det, flow.apply(params, x, c)

    for _ in range(3):
        x, c = jnp.asarray(rng.normal(size=dim)), jnp.asarray(rng.normal(size=cdim))
        J, u, log_det, log_p = (np.asarray(v) for v in evaluate(x, c))
        assert np.abs(np.triu(J, 1)).max() > 1e-6  # reversals: not one triangular map
        _, logdet = np.linalg.slogdet(J)
        ref = stats.norm.logpdf(u).sum() + logdet
        np.testing.assert_allclose(log_p, ref, rtol=1e-10)
        np.testing.assert_allclose(log_det, logdet, rtol=1e-10)


def test_maf_inverse_round_trip(x64):
    dim, cdim = 4, 3
    flow, params = init_flow(dim, cdim, blocks=2)
    rng = np.random.default_rng(1)
    u, c = jnp.asarray(rng.normal(size=(5, dim))), jnp.asarray(rng.normal(size=(5, cdim)))
    x = jax.jit(partial(flow.apply, method=ConditionalMAF.inverse))(params, u, c)
    back, _ = jax.jit(partial(flow.apply, method=ConditionalMAF.forward))(params, x, c)
    np.testing.assert_allclose(back, u, rtol=1e-10, atol=1e-10)
    assert np.abs(np.asarray(x - u)).max() > 1e-2  # the flow is not the identity


def test_maf_density_integrates_to_one_1d(x64):
    flow, params = init_flow(1, 2, scale=1.0, seed=4)
    c = jnp.asarray(np.random.default_rng(2).normal(size=2))
    grid = np.linspace(-30.0, 30.0, 60_001)
    logp = jax.jit(flow.apply)(params, jnp.asarray(grid[:, None]), c)
    _, log_det = jax.jit(partial(flow.apply, method=ConditionalMAF.forward))(
        params, jnp.asarray(grid[:, None]), c
    )
    p = np.exp(np.asarray(logp))
    assert p[0] < 1e-10 and p[-1] < 1e-10  # the grid covers the mass
    # In 1-D every block is an affine map set by the context alone (a conditional Gaussian);
    # its volume change must be far from 0 for the check to bite.
    assert np.ptp(np.asarray(log_det)) < 1e-9 and abs(float(log_det[0])) > 0.2
    np.testing.assert_allclose(np.trapezoid(p, grid), 1.0, atol=1e-4)


def test_maf_density_integrates_to_one_2d(x64):
    flow, params = init_flow(2, 3, scale=0.15, seed=6)
    c = jnp.asarray(np.random.default_rng(3).normal(size=3))
    g = np.linspace(-14.0, 14.0, 561)
    xx, yy = np.meshgrid(g, g, indexing="ij")
    pts = jnp.asarray(np.stack([xx.ravel(), yy.ravel()], -1))
    logp = jax.jit(flow.apply)(params, pts, c)  # the context broadcasts over the grid
    _, log_det = jax.jit(partial(flow.apply, method=ConditionalMAF.forward))(params, pts, c)
    p = np.exp(np.asarray(logp)).reshape(xx.shape)
    edge = np.concatenate([p[0], p[-1], p[:, 0], p[:, -1]])
    assert edge.max() < 1e-8
    # Far from a volume-preserving map: a wrong log|det| would not integrate to 1.
    assert np.ptp(np.asarray(log_det)[p.ravel() > 1e-3]) > 1.0
    total = np.trapezoid(np.trapezoid(p, g, axis=1), g)
    np.testing.assert_allclose(total, 1.0, atol=1e-3)


# ---------------------------------------------------------------------------- encoder


def encoder_inputs(key, batch, N, A, D, max_age, max_report):
    k = jax.random.split(key, 4)
    obs = jax.random.normal(k[0], (*batch, D))
    actions = jax.random.uniform(k[1], (*batch, N, A), minval=-1.0, maxval=1.0)
    age = jax.random.randint(k[2], batch, 0, max_age + 1)
    report = jax.random.randint(k[3], batch, 0, max_report + 1)
    return obs, actions, age, report


def test_encoder_batches_independently_and_uses_every_input():
    max_age, max_report, N, A, D, Z = 3, 2, 5, 2, 4, 6
    enc = BeliefEncoder(max_age, max_report, features=Z, width=16, heads=2, ff_hidden=16)
    inputs = encoder_inputs(jax.random.key(0), (2, 3), N, A, D, max_age, max_report)
    params = jax.jit(enc.init)(jax.random.key(1), *inputs)
    apply = jax.jit(enc.apply)
    z = apply(params, *inputs)
    assert z.shape == (2, 3, Z)
    assert np.all(np.abs(np.asarray(z)) < 1.0)  # tanh output
    single = apply(params, *(x[1, 2] for x in inputs))
    np.testing.assert_allclose(z[1, 2], single, rtol=1e-5, atol=1e-6)
    # Change one element of the batch: the others must not move.
    obs, actions, age, report = inputs
    moved = apply(params, obs.at[0, 0].add(1.0), actions, age, report)
    np.testing.assert_array_equal(moved[1], z[1])
    np.testing.assert_array_equal(moved[0, 1:], z[0, 1:])
    assert np.abs(np.asarray(moved[0, 0] - z[0, 0])).max() > 1e-4
    # Every buffered action, the age and the report change the feature.
    x = tuple(v[0, 0] for v in inputs)
    base = apply(params, *x)
    for i in range(N):
        other = apply(params, x[0], x[1].at[i].add(0.5), x[2], x[3])
        assert np.abs(np.asarray(other - base)).max() > 1e-4, f"action {i} ignored"
    other_age = apply(params, x[0], x[1], (x[2] + 1) % (max_age + 1), x[3])
    other_report = apply(params, x[0], x[1], x[2], (x[3] + 1) % (max_report + 1))
    assert np.abs(np.asarray(other_age - base)).max() > 1e-4
    assert np.abs(np.asarray(other_report - base)).max() > 1e-4


def small_model(max_age, max_report):
    return BeliefModel(
        BeliefEncoder(max_age, max_report, features=16, width=32, heads=2, ff_hidden=32),
        ConditionalMAF(blocks=2, hidden=8),
    )


def test_model_log_prob_loss_and_sample_agree():
    max_age, max_report, N, S = 2, 1, 3, 2
    model = small_model(max_age, max_report)
    inputs = encoder_inputs(jax.random.key(0), (6,), N, S, S, max_age, max_report)
    target = jax.random.normal(jax.random.key(1), (6, S))
    weight = jax.random.uniform(jax.random.key(4), (6,))
    noise = jax.random.normal(jax.random.key(5), (6, S))
    params = perturb(jax.jit(model.init)(jax.random.key(2), *inputs, target), 3, 0.1)

    @jax.jit
    def run(params):
        log_p = model.apply(params, *inputs, target)
        z = model.apply(params, *inputs, method=BeliefModel.encode)
        sample = model.apply(params, z, noise, method=BeliefModel.sample)
        return {
            "log_p": log_p,
            "log_p_z": belief_log_prob(model, params, z, target),
            "loss_w": belief_loss(model, params, *inputs, target, weight),
            "loss": belief_loss(model, params, *inputs, target),
            "sample": sample,
            "noise_back": model.apply(
                params, sample, z, method=lambda m, x, z: m.flow.forward(x, z)[0]
            ),
        }

    out = {k: np.asarray(v) for k, v in run(params).items()}
    np.testing.assert_allclose(out["log_p_z"], out["log_p"], rtol=1e-6)
    w = np.asarray(weight)
    np.testing.assert_allclose(out["loss_w"], -np.sum(w * out["log_p"]) / w.sum(), rtol=1e-6)
    np.testing.assert_allclose(out["loss"], -out["log_p"].mean(), rtol=1e-6)
    # Sampling inverts the model's flow at the encoded feature.
    np.testing.assert_allclose(out["noise_back"], noise, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------------------- learning


def delayed_linear_system(key, n, max_age, max_report, S, sigma):
    """``target = obs + sum of the pending actions + sigma eps``: with the report ``e`` taken as
    a constant action delay, the steps between ``o_{t-ω}`` and ``o_t`` applied the buffer
    entries ``N - ω - e .. N - 1 - e`` (oldest first)."""
    N = max_age + max_report
    k = jax.random.split(key, 2)
    obs, actions, age, report = encoder_inputs(k[0], (n,), N, S, S, max_age, max_report)
    i = jnp.arange(N)
    start = (N - age - report)[:, None]
    pending = (i >= start) & (i < start + age[:, None])
    target = obs + jnp.sum(actions * pending[..., None], -2)
    return obs, actions, age, report, target + sigma * jax.random.normal(k[1], target.shape)


def test_belief_fits_a_delayed_linear_system_to_the_noise_likelihood():
    max_age, max_report, S, sigma, steps = 2, 1, 2, 0.5, 2000
    model = small_model(max_age, max_report)
    test = delayed_linear_system(jax.random.key(1), 4096, max_age, max_report, S, sigma)
    params = jax.jit(model.init)(jax.random.key(2), *(x[:2] for x in test))
    opt = optax.adam(optax.cosine_decay_schedule(3e-3, steps))

    @jax.jit
    def fit(params):
        def step(carry, key):
            params, state = carry
            batch = delayed_linear_system(key, 128, max_age, max_report, S, sigma)
            loss, grad = jax.value_and_grad(lambda p: belief_loss(model, p, *batch))(params)
            updates, state = opt.update(grad, state, params)
            return (optax.apply_updates(params, updates), state), loss

        keys = jax.random.split(jax.random.key(3), steps)
        (params, _), losses = jax.lax.scan(step, (params, opt.init(params)), keys)
        return params, losses

    loss = jax.jit(lambda p: belief_loss(model, p, *test))
    before = float(loss(params))
    params, losses = fit(params)
    after = float(loss(params))
    # The true conditional law is N(mean, sigma^2 I): its NLL on the same test targets.
    target = test[-1]
    clean = delayed_linear_system(jax.random.key(1), 4096, max_age, max_report, S, 0.0)[-1]
    truth = -stats.norm(np.asarray(clean), sigma).logpdf(np.asarray(target)).sum(-1).mean()
    assert abs(truth - S * (0.5 * math.log(2 * math.pi * sigma**2) + 0.5)) < 0.1
    assert np.all(np.isfinite(np.asarray(losses)))
    assert before > truth + 1.5
    # Observed: ~0.03 above the truth over 5 seeds; the same model with age and report hidden
    # stays ~0.6 above (it cannot tell which actions are pending).
    assert after < truth + 0.1, (before, after, truth)
