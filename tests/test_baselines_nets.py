"""delayjax.baselines.nets against float64 numpy forward passes and defining properties."""

from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view

from delayjax.baselines import nets

RNG = np.random.default_rng(20240611)


def init_params(module, seed, *inputs):
    """Init params plus noise, so zero biases and unit norm scales are exercised too."""
    params = jax.jit(module.init)(jax.random.key(seed), *inputs)["params"]
    noise = np.random.default_rng(seed)
    return jax.tree.map(lambda p: p + 0.1 * noise.normal(size=p.shape).astype(p.dtype), params)


def to64(tree):
    return jax.tree.map(lambda p: np.asarray(p, np.float64), tree)


# ---------------------------------------------------------------------------- numpy references


def np_dense(x, p):
    return x @ p["kernel"] + p["bias"]


def np_mlp(x, p, layers):
    for i in range(layers - 1):
        x = np.maximum(np_dense(x, p[f"Dense_{i}"]), 0.0)
    return np_dense(x, p[f"Dense_{layers - 1}"])


def np_conv_valid(x, p, stride):
    """``[N, H, W, C]`` 3x3 VALID cross-correlation, HWIO kernel, explicit windows."""
    win = sliding_window_view(x, (3, 3), axis=(1, 2))[:, ::stride, ::stride]  # [N,h,w,C,3,3]
    return np.einsum("nhwcab,abco->nhwo", win, p["kernel"]) + p["bias"]


def np_layernorm(x, p, eps=1e-6):
    mu = x.mean(-1, keepdims=True)
    var = ((x - mu) ** 2).mean(-1, keepdims=True)
    return (x - mu) / np.sqrt(var + eps) * p["scale"] + p["bias"]


def np_encoder(images, p):
    x = images.astype(np.float64) / 255.0 - 0.5
    for i, stride in enumerate((2, 1, 1, 1)):
        x = np.maximum(np_conv_valid(x, p[f"Conv_{i}"], stride), 0.0)
    x = np_dense(x.reshape(x.shape[0], -1), p["Dense_0"])
    return np.tanh(np_layernorm(x, p["LayerNorm_0"]))


def np_log_normal(u, mean, std):
    return -0.5 * ((u - mean) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)


# ---------------------------------------------------------------------------- random_shift


def matching_offsets(out, image, pad):
    """All ``(dy, dx)`` at which ``out`` equals a crop of the edge-padded ``image``."""
    H, W, _ = image.shape
    padded = np.pad(image, ((pad, pad), (pad, pad), (0, 0)), mode="edge")
    return [
        (dy, dx)
        for dy in range(2 * pad + 1)
        for dx in range(2 * pad + 1)
        if np.array_equal(padded[dy : dy + H, dx : dx + W], out)
    ]


def test_random_shift_is_a_crop_of_the_edge_padded_image_at_varied_offsets():
    B, H, W, C, pad = 96, 6, 10, 3, 2  # non-square to catch swapped axes
    images = RNG.integers(0, 256, (B, H, W, C), dtype=np.uint8)
    out = jax.jit(nets.random_shift, static_argnames="pad")(
        jnp.asarray(images), jax.random.key(0), pad=pad
    )
    assert out.shape == images.shape and out.dtype == jnp.uint8
    offsets = []
    for b in range(B):
        found = matching_offsets(np.asarray(out[b]), images[b], pad)
        assert len(found) == 1, (b, found)  # random content: exactly one crop matches
        offsets.append(found[0])
    dys, dxs = zip(*offsets, strict=True)
    # Every offset on each axis occurs, and the two axes are not tied together.
    assert set(dys) == set(range(2 * pad + 1)) and set(dxs) == set(range(2 * pad + 1))
    assert len(set(offsets)) > 2 * pad + 1
    # Shifts beyond the border (offset 0 or 2*pad) replicate the edge rather than wrap or zero.
    assert {0, 2 * pad} <= set(dys)


def test_random_shift_pad_zero_is_identity_and_keys_matter():
    images = jnp.asarray(RNG.normal(size=(8, 5, 7, 2)), jnp.float32)
    same = nets.random_shift(images, jax.random.key(1), pad=0)
    assert same.dtype == jnp.float32
    np.testing.assert_array_equal(np.asarray(same), np.asarray(images))
    a = nets.random_shift(images, jax.random.key(1), pad=3)
    b = nets.random_shift(images, jax.random.key(2), pad=3)
    assert a.dtype == jnp.float32 and not np.array_equal(np.asarray(a), np.asarray(b))


# ---------------------------------------------------------------------------- ConvEncoder


def test_conv_encoder_matches_numpy_forward_with_leading_axes():
    enc = nets.ConvEncoder(features=12)
    images = RNG.integers(0, 256, (2, 1, 64, 64, 3), dtype=np.uint8)
    params = init_params(enc, 3, jnp.asarray(images))
    out = enc.apply({"params": params}, jnp.asarray(images))
    assert out.shape == (2, 1, 12) and out.dtype == jnp.float32
    want = np_encoder(images.reshape(2, 64, 64, 3), to64(params)).reshape(2, 1, 12)
    np.testing.assert_allclose(np.asarray(out), want, rtol=1e-4, atol=1e-5)
    assert np.all(np.abs(np.asarray(out)) < 1.0) and np.std(np.asarray(out)) > 0.1


def test_conv_encoder_layer_sizes_and_default_features():
    enc = nets.ConvEncoder()
    images = jnp.asarray(RNG.integers(0, 256, (1, 64, 64, 3), dtype=np.uint8))
    params = jax.eval_shape(enc.init, jax.random.key(5), images)
    out, state = jax.eval_shape(lambda p: enc.apply(p, images, capture_intermediates=True), params)
    assert out.shape == (1, 50)
    sizes = [state["intermediates"][f"Conv_{i}"]["__call__"][0].shape for i in range(4)]
    assert sizes == [(1, 31, 31, 32), (1, 29, 29, 32), (1, 27, 27, 32), (1, 25, 25, 32)]
    assert params["params"]["Dense_0"]["kernel"].shape == (25 * 25 * 32, 50)


# ---------------------------------------------------------------------------- MLP and actor


def test_mlp_matches_numpy():
    mlp = nets.MLP(out=3, hidden=(7, 5))
    x = RNG.normal(size=(4, 2, 6))
    params = init_params(mlp, 6, jnp.asarray(x, jnp.float32))
    out = mlp.apply({"params": params}, jnp.asarray(x, jnp.float32))
    assert out.shape == (4, 2, 3)
    np.testing.assert_allclose(np.asarray(out), np_mlp(x, to64(params), 3), rtol=1e-5, atol=1e-5)
    assert [params[f"Dense_{i}"]["kernel"].shape for i in range(3)] == [(6, 7), (7, 5), (5, 3)]


def test_mlp_default_hidden_is_256_256():
    params = jax.eval_shape(nets.MLP(out=2).init, jax.random.key(8), jnp.ones((1, 3)))["params"]
    assert [params[f"Dense_{i}"]["kernel"].shape for i in range(3)] == [
        (3, 256),
        (256, 256),
        (256, 2),
    ]


@pytest.mark.parametrize("scale", [1.0, 1e3])
def test_tanh_gaussian_actor_matches_numpy_and_bounds_log_std(scale):
    actor = nets.TanhGaussianActor(action_size=3, hidden=(8,))
    x = scale * RNG.normal(size=(5, 4))
    xj = jnp.asarray(x, jnp.float32)
    params = init_params(actor, 9, xj)
    mean, log_std = actor.apply({"params": params}, xj)
    assert mean.shape == log_std.shape == (5, 3)
    raw = np_mlp(x, to64(params)["MLP_0"], 2)
    want_log_std = -10.0 + 6.0 * (np.tanh(raw[:, 3:]) + 1.0)
    np.testing.assert_allclose(np.asarray(mean), raw[:, :3], rtol=1e-4, atol=1e-4 * scale)
    np.testing.assert_allclose(np.asarray(log_std), want_log_std, rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(log_std) >= -10.0) and np.all(np.asarray(log_std) <= 2.0)
    if scale > 1:  # saturated: both bounds are reached
        assert np.isclose(np.asarray(log_std).min(), -10.0) and np.isclose(
            np.asarray(log_std).max(), 2.0
        )


# ---------------------------------------------------------------------------- tanh Gaussian


def test_sample_tanh_gaussian_log_prob_matches_naive_change_of_variables():
    with jax.enable_x64(True):
        mean = RNG.normal(size=(64, 3))
        log_std = RNG.uniform(-1.0, 0.5, size=(64, 3))
        action, log_prob = nets.sample_tanh_gaussian(
            jnp.asarray(mean), jnp.asarray(log_std), jax.random.key(11)
        )
        action, log_prob = np.asarray(action), np.asarray(log_prob)
    assert action.shape == (64, 3) and log_prob.shape == (64,)
    assert np.all(np.abs(action) < 1.0)
    u = np.arctanh(action)
    assert np.abs(u).max() < 6.0  # moderate u: the naive formula is accurate here
    want = np.sum(np_log_normal(u, mean, np.exp(log_std)) - np.log(1.0 - np.tanh(u) ** 2 + 0.0), -1)
    np.testing.assert_allclose(log_prob, want, rtol=1e-8, atol=1e-8)


def test_sample_tanh_gaussian_is_reparameterised_standard_normal_noise():
    n = 20000
    mean = jnp.full((n, 1), 0.3, jnp.float32)
    log_std = jnp.full((n, 1), -0.7, jnp.float32)
    action, _ = nets.sample_tanh_gaussian(mean, log_std, jax.random.key(12))
    eps = (np.arctanh(np.asarray(action, np.float64)) - 0.3) / math.exp(-0.7)
    assert abs(eps.mean()) < 4.0 / math.sqrt(n) and abs(eps.std() - 1.0) < 0.03
    # Pathwise gradient: d a / d mean = 1 - tanh(u)^2 for the same noise.
    grad = jax.grad(lambda m: nets.sample_tanh_gaussian(m, log_std, jax.random.key(12))[0].sum())
    np.testing.assert_allclose(np.asarray(grad(mean)), 1.0 - np.asarray(action) ** 2, rtol=1e-5)


def test_tanh_gaussian_density_integrates_to_one_and_matches_sample_cdf():
    """exp(log_prob) at the sorted samples, integrated by trapezoids, is ~1 and its running
    integral tracks the empirical CDF: the density is the one the sampler draws from."""
    n = 40000
    mean = jnp.full((n, 1), 0.4, jnp.float32)
    log_std = jnp.full((n, 1), math.log(0.8), jnp.float32)
    action, log_prob = nets.sample_tanh_gaussian(mean, log_std, jax.random.key(13))
    a = np.asarray(action, np.float64)[:, 0]
    order = np.argsort(a)
    a, dens = a[order], np.exp(np.asarray(log_prob, np.float64)[order])
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (dens[1:] + dens[:-1]) * np.diff(a))])
    assert abs(cum[-1] - 1.0) < 0.01
    assert np.max(np.abs(cum - np.arange(n) / (n - 1))) < 0.015


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_sample_tanh_gaussian_is_finite_and_accurate_at_u_20(sign):
    """Same key, hence same noise, at mean +-20 and at mean 0: the log-probs differ only by the
    tanh correction, ``-log(1 - tanh(20)^2) = 2 log cosh 20`` (the naive form gives inf)."""
    log_std = jnp.full((4, 2), -10.0, jnp.float32)
    far = nets.sample_tanh_gaussian(jnp.full((4, 2), sign * 20.0), log_std, jax.random.key(14))
    near = nets.sample_tanh_gaussian(jnp.zeros((4, 2)), log_std, jax.random.key(14))
    assert np.all(np.isfinite(np.asarray(far[1])))
    np.testing.assert_array_equal(np.asarray(far[0]), sign * np.ones((4, 2), np.float32))
    want = 2 * 2 * math.log(math.cosh(20.0))  # two action dimensions
    np.testing.assert_allclose(np.asarray(far[1] - near[1]), want, rtol=1e-5)
    grad = jax.grad(lambda m: nets.sample_tanh_gaussian(m, log_std, jax.random.key(14))[1].sum())
    assert np.all(np.isfinite(np.asarray(grad(jnp.full((4, 2), sign * 20.0)))))


def test_log1m_tanh_sq_matches_float64_reference():
    u = np.concatenate([RNG.normal(scale=3.0, size=50), [-20.0, 20.0, -80.0, 80.0]])
    want = np.array([-2.0 * (abs(v) + math.log1p(math.exp(-2 * abs(v))) - math.log(2)) for v in u])
    moderate = np.abs(u) < 8
    np.testing.assert_allclose(want[moderate], np.log(1 - np.tanh(u[moderate]) ** 2), rtol=1e-9)
    got = np.asarray(nets.log1m_tanh_sq(jnp.asarray(u, jnp.float32)), np.float64)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_tanh_gaussian_mode():
    mean = RNG.normal(scale=2.0, size=(3, 4))
    got = nets.tanh_gaussian_mode(jnp.asarray(mean, jnp.float32))
    np.testing.assert_allclose(np.asarray(got), np.tanh(mean), rtol=1e-6, atol=1e-7)


# ---------------------------------------------------------------------------- Critic


def critic_slice(params, k):
    return jax.tree.map(lambda p: np.asarray(p, np.float64)[k], params)


def test_critic_q_matches_independent_numpy_mlps():
    K = 3
    critic = nets.Critic(num_critics=K, hidden=(9, 7))
    x, a = RNG.normal(size=(2, 5, 4)), RNG.uniform(-1, 1, size=(2, 5, 2))
    xj, aj = jnp.asarray(x, jnp.float32), jnp.asarray(a, jnp.float32)
    params = init_params(critic, 15, xj, aj)
    q = np.asarray(jax.jit(critic.apply)({"params": params}, xj, aj))
    assert q.shape == (2, 5, K)
    (inner,) = params.values()  # the vmapped ensemble
    xa = np.concatenate([x, a], -1)
    for k in range(K):
        want = np_mlp(xa, critic_slice(inner, k)["MLP_0"], 3)[..., 0]
        np.testing.assert_allclose(q[..., k], want, rtol=1e-5, atol=1e-5)
    assert np.min(np.abs(q[..., 0] - q[..., 1])) > 1e-4


def test_critic_params_are_independent_at_init_and_under_gradients():
    critic = nets.Critic()  # defaults: 2 critics, (256, 256)
    x = jnp.asarray(RNG.normal(size=(6, 5)), jnp.float32)
    params = jax.jit(critic.init)(jax.random.key(17), x)["params"]
    (inner,) = params.values()
    for leaf in jax.tree.leaves(inner):
        assert leaf.shape[0] == 2
    kernels = [leaf for leaf in jax.tree.leaves(inner) if leaf.ndim == 3]
    assert [k.shape[1:] for k in kernels] == [(5, 256), (256, 256), (256, 1)]
    for kern in kernels:
        assert not np.allclose(np.asarray(kern[0]), np.asarray(kern[1]))
    v = jax.jit(critic.apply)({"params": params}, x)
    assert v.shape == (6, 2) and not np.allclose(np.asarray(v[:, 0]), np.asarray(v[:, 1]))
    grads = jax.jit(jax.grad(lambda p: critic.apply({"params": p}, x)[:, 0].sum()))(params)
    for g in jax.tree.leaves(grads):
        assert np.all(np.asarray(g[1]) == 0.0)
    assert any(np.any(np.asarray(g[0]) != 0.0) for g in jax.tree.leaves(grads))


# ---------------------------------------------------------------------------- orthogonal


def lapack_batch_dims(lowered_text: str) -> list[str]:
    """``num_batch_dims`` of every LAPACK custom call in a lowered program."""
    calls = [line for line in lowered_text.splitlines() if "custom_call @lapack_" in line]
    return [line.split('num_batch_dims = "')[1].split('"')[0] for line in calls]


@pytest.mark.parametrize(("shape", "scale"), [((7, 5), 1.0), ((4, 9), 2.0), ((3, 3, 2, 6), 1.5)])
def test_orthogonal_equals_flax_per_key_unbatched_and_vmapped(shape, scale):
    keys = jax.random.split(jax.random.key(int(RNG.integers(1 << 30))), 3)
    ours = nets.orthogonal(scale)
    flax_init = nn.initializers.orthogonal(scale)
    vmapped = np.asarray(jax.jit(jax.vmap(lambda k: ours(k, shape)))(keys), np.float64)
    nested = jax.jit(jax.vmap(jax.vmap(lambda k: ours(k, shape))))(keys.reshape(1, 3))[0]
    for i, key in enumerate(keys):
        want = np.asarray(flax_init(key, shape), np.float64)
        np.testing.assert_allclose(np.asarray(ours(key, shape)), want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(vmapped[i], want, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(np.asarray(nested[i]), want, rtol=1e-5, atol=1e-6)
        m = vmapped[i].reshape(-1, shape[-1])  # flax: columns of the flattened fan-in
        gram = m.T @ m if m.shape[0] >= m.shape[1] else m @ m.T
        np.testing.assert_allclose(gram, scale**2 * np.eye(len(gram)), atol=1e-5)
    assert not np.allclose(vmapped[0], vmapped[1])


def test_orthogonal_never_batches_the_lapack_qr_where_flax_does():
    keys = jax.random.split(jax.random.key(3), 2)
    flax_init = nn.initializers.orthogonal(1.0)
    flax_text = jax.jit(jax.vmap(lambda k: flax_init(k, (16, 8)))).lower(keys).as_text()
    assert set(lapack_batch_dims(flax_text)) == {"1"}  # the hazard the initializer avoids
    ours = nets.orthogonal(1.0)
    text = jax.jit(jax.vmap(jax.vmap(lambda k: ours(k, (16, 8))))).lower(keys[None]).as_text()
    assert lapack_batch_dims(text) and set(lapack_batch_dims(text)) == {"0"}


def test_vmapped_seeds_of_a_twin_critic_init_run_one_qr_at_a_time():
    """The init that hung at idle CPU on two cores (two seeds x two critics, width 1024)."""
    critic = nets.Critic(hidden=(1024, 1024))
    x = jnp.ones((56,), jnp.float32)
    keys = jax.random.split(jax.random.key(4), 2)
    text = jax.jit(jax.vmap(lambda k: critic.init(k, x))).lower(keys).as_text()
    dims = lapack_batch_dims(text)
    assert len(dims) >= 6 and set(dims) == {"0"}
