"""DreamerV3 networks, RSSM, heads and agent (``delayjax.dreamer``) against independent float64
numpy references (explicit loops over blocks, pixels and time) and their defining properties."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.agent import param_count
from delayjax.dreamer import kl_loss, twohot_bins, twohot_decode, unimix
from delayjax.dreamer.agent import RECORD_KEYS, ActState, Dreamer, TrainState
from delayjax.dreamer.config import preset
from delayjax.dreamer.heads import (
    Actor,
    Encoder,
    normal_entropy,
    normal_log_prob,
    twohot_log_prob,
)
from delayjax.dreamer.nets import BlockLinear, Conv, Linear, RMSNorm, max_pool2, upsample2
from delayjax.dreamer.optim import OptimConfig
from delayjax.dreamer.returns import replay_lambda_return, return_norm_init
from delayjax.dreamer.rssm import RSSM, RSSMNet, RSSMState
from tests.mc import assert_frequencies_match
from tests.test_dreamer_math import np_twohot

#: The agent's train/act graphs take most of this file's time to compile; XLA's backend
#: optimisation level 0 halves that. Same program, slower code; rounding can differ (LLVM at -O0
#: does not contract multiply-adds into FMAs).
FAST_COMPILE = {"xla_backend_optimization_level": 0}


def fast_jit(fun, **kwargs):
    return jax.jit(fun, compiler_options=FAST_COMPILE, **kwargs)


# ---------------------------------------------------------------------------- numpy references


def f64(x) -> np.ndarray:
    return np.asarray(x, np.float64)


def np_sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def np_silu(x):
    return x * np_sigmoid(x)


def np_rmsnorm(x, scale, eps=1e-4):
    return x / np.sqrt(np.mean(x**2, -1, keepdims=True) + eps) * f64(scale)


def np_dense_norm_act(p, x):
    """``silu(rmsnorm(x W + b))`` from a DenseNormAct's params."""
    y = x @ f64(p["Linear_0"]["kernel"]) + f64(p["Linear_0"]["bias"])
    return np_silu(np_rmsnorm(y, p["RMSNorm_0"]["scale"]))


def np_mlp(p, x):
    for i in range(len(p)):
        x = np_dense_norm_act(p[f"DenseNormAct_{i}"], x)
    return x


def np_linear(p, x):
    return x @ f64(p["kernel"]) + f64(p["bias"])


def np_block_linear(p, x):
    """Block ``b`` maps input slice ``b`` to output slice ``b`` (explicit loop over blocks)."""
    k = f64(p["kernel"])
    g, i, o = k.shape
    out = np.zeros((*x.shape[:-1], g * o))
    for b in range(g):
        out[..., b * o : (b + 1) * o] = x[..., b * i : (b + 1) * i] @ k[b]
    return out + f64(p["bias"])


def np_log_softmax(x):
    m = x.max(-1, keepdims=True)
    return x - m - np.log(np.exp(x - m).sum(-1, keepdims=True))


def np_replay_return(r, last, term, boot, lam, gamma):
    """DreamerV3's ``lambda_return`` in its own form: ``interm_t = r_{t+1} + (1 - cont_t)
    live_t b_{t+1}``, then ``R_t = interm_t + live_t cont_t R_{t+1}`` backwards from b."""
    T = len(r)
    live = [gamma * (1.0 - float(term[t + 1])) for t in range(T - 1)]
    cont = [lam * (1.0 - float(last[t + 1])) for t in range(T - 1)]
    rets = [boot[-1]]
    for t in reversed(range(T - 1)):
        interm = r[t + 1] + (1 - cont[t]) * live[t] * boot[t + 1]
        rets.append(interm + live[t] * cont[t] * rets[-1])
    return np.array(rets[::-1][:-1])


def trunc_normal_std(a=2.0):
    """Std of a standard normal truncated to [-a, a]."""
    phi = math.exp(-0.5 * a * a) / math.sqrt(2 * math.pi)
    mass = math.erf(a / math.sqrt(2))
    return math.sqrt(1 - 2 * a * phi / mass)


def randomize(params, seed):
    """Fresh random values for every leaf: kernels ~ N(0, 1/fan_in), biases ~ N(0, 0.3^2),
    norm scales ~ U(0.5, 1.5) (init's zero biases and unit scales would hide bugs)."""
    rng = np.random.default_rng(seed)

    def one(path, x):
        name = path[-1].key
        if name == "scale":
            v = rng.uniform(0.5, 1.5, x.shape)
        elif name == "bias":
            v = 0.3 * rng.normal(size=x.shape)
        else:
            v = rng.normal(size=x.shape) / math.sqrt(math.prod(x.shape[:-1]))
        return jnp.asarray(v, x.dtype)

    return jax.tree_util.tree_map_with_path(one, params)


def leaf_names(tree) -> list[str]:
    return [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_leaves_with_path(tree)]


# ------------------------------------------------------------------------------------- returns


@pytest.mark.parametrize("lam", [0.0, 0.6, 0.95, 1.0])
def test_replay_lambda_return_matches_numpy_with_episode_ends(lam):
    rng = np.random.default_rng(100 + int(100 * lam))
    T, gamma = 20, 0.97
    r, boot = rng.normal(size=T), rng.normal(size=T)
    last = np.zeros(T, bool)
    term = np.zeros(T, bool)
    last[[4, 9, 15]] = True  # three episode ends, two of them terminal, one truncated
    term[[4, 15]] = True
    last |= rng.uniform(size=T) < 0.1
    with jax.enable_x64(True):
        fn = jax.jit(lambda *a: replay_lambda_return(*a, lam=lam, discount=gamma))
        got = np.asarray(fn(r, last, term, boot))
        assert got.shape == (T - 1,) and got.dtype == np.float64
        want = np_replay_return(r, last, term, boot, lam, gamma)
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
        # Never looks past an end: a terminal record gives R = r, a truncated one r + gamma b.
        np.testing.assert_allclose(got[3], r[4], rtol=1e-12)
        np.testing.assert_allclose(got[8], r[9] + gamma * boot[9], rtol=1e-12)


def test_replay_lambda_zero_is_one_step_target():
    rng = np.random.default_rng(110)
    T, gamma = 17, 0.9
    r, boot = rng.normal(size=T), rng.normal(size=T)
    last = np.zeros(T, bool)
    last[[3, 8, 12, 16]] = True
    term = last & np.array([t in (3, 12) for t in range(T)])
    with jax.enable_x64(True):
        got = np.asarray(replay_lambda_return(r, last, term, boot, 0.0, gamma))
    want = r[1:] + gamma * (1.0 - term[1:]) * boot[1:]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_replay_lambda_one_without_flags_is_discounted_sum():
    rng = np.random.default_rng(111)
    T, gamma = 14, 0.93
    r, boot = rng.normal(size=T), rng.normal(size=T)
    flags = np.zeros(T, bool)
    with jax.enable_x64(True):
        got = np.asarray(replay_lambda_return(r, flags, flags, boot, 1.0, gamma))
    want = [
        sum(gamma ** (k - t - 1) * r[k] for k in range(t + 1, T)) + gamma ** (T - 1 - t) * boot[-1]
        for t in range(T - 1)
    ]
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_replay_lambda_without_flags_is_mixture_of_n_step_returns():
    """``R_t = (1-λ) Σ_{n<N} λ^{n-1} G^(n) + λ^{N-1} G^(N)`` with ``G^(n)`` the n-step return
    bootstrapped at ``b_{t+n}`` and ``N = T-1-t`` (the definition, not the recursion)."""
    rng = np.random.default_rng(112)
    T, gamma, lam = 11, 0.95, 0.7
    r, boot = rng.normal(size=T), rng.normal(size=T)
    flags = np.zeros(T, bool)

    def G(t, n):
        return sum(gamma ** (k - 1) * r[t + k] for k in range(1, n + 1)) + gamma**n * boot[t + n]

    want = []
    for t in range(T - 1):
        N = T - 1 - t
        mix = sum((1 - lam) * lam ** (n - 1) * G(t, n) for n in range(1, N))
        want.append(mix + lam ** (N - 1) * G(t, N))
    with jax.enable_x64(True):
        got = np.asarray(replay_lambda_return(r, flags, flags, boot, lam, gamma))
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_replay_lambda_return_vmaps_and_keeps_float32():
    rng = np.random.default_rng(113)
    B, T = 3, 9
    r = rng.normal(size=(B, T)).astype(np.float32)
    boot = rng.normal(size=(B, T)).astype(np.float32)
    last = rng.uniform(size=(B, T)) < 0.2
    term = last & (rng.uniform(size=(B, T)) < 0.5)
    got = jax.vmap(lambda *a: replay_lambda_return(*a, 0.95, 0.99))(r, last, term, boot)
    assert got.dtype == jnp.float32 and got.shape == (B, T - 1)
    for b in range(B):
        want = np_replay_return(f64(r[b]), last[b], term[b], f64(boot[b]), 0.95, 0.99)
        np.testing.assert_allclose(np.asarray(got[b]), want, rtol=1e-5, atol=1e-5)


# ---------------------------------------------------------------------------------------- nets


def test_rmsnorm_matches_numpy():
    rng = np.random.default_rng(200)
    x = jnp.asarray(3.0 * rng.normal(size=(4, 5, 7)) + 1.0, jnp.float32)
    params = randomize(RMSNorm().init(jax.random.key(0), x), 1)
    got = RMSNorm().apply(params, x)
    want = np_rmsnorm(f64(x), params["params"]["scale"])
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-6)
    # bfloat16 compute: normalised in float32, rounded once at the end.
    got16 = RMSNorm(dtype=jnp.bfloat16).apply(params, x.astype(jnp.bfloat16))
    assert got16.dtype == jnp.bfloat16
    want16 = np_rmsnorm(f64(x.astype(jnp.bfloat16)), params["params"]["scale"])
    np.testing.assert_allclose(f64(got16), want16, rtol=1e-2, atol=1e-2)


def test_linear_matches_numpy():
    rng = np.random.default_rng(201)
    x = jnp.asarray(rng.normal(size=(3, 2, 6)), jnp.float32)
    params = randomize(Linear(5).init(jax.random.key(0), x), 2)
    got = np.asarray(Linear(5).apply(params, x))
    np.testing.assert_allclose(got, np_linear(params["params"], f64(x)), rtol=1e-5, atol=1e-6)


def test_block_linear_equals_dense_block_diagonal():
    rng = np.random.default_rng(202)
    g, din, dout = 3, 9, 12
    x = jnp.asarray(rng.normal(size=(2, 5, din)), jnp.float32)
    layer = BlockLinear(dout, g)
    params = randomize(layer.init(jax.random.key(0), x), 3)
    kernel = f64(params["params"]["kernel"])
    assert kernel.shape == (g, din // g, dout // g)
    dense = np.zeros((din, dout))
    for b in range(g):
        dense[b * 3 : (b + 1) * 3, b * 4 : (b + 1) * 4] = kernel[b]
    want = f64(x) @ dense + f64(params["params"]["bias"])
    np.testing.assert_allclose(np.asarray(layer.apply(params, x)), want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_block_linear_shared_input_equals_per_group_concatenation(dtype):
    """``shared`` appended to every group's input: each block maps ``[x_b, s] @ W_b`` (the
    recipe's broadcast-and-concatenate, done in float64 by an explicit loop)."""
    rng = np.random.default_rng(203)
    g, own, extra, dout = 4, 3, 5, 8
    x = jnp.asarray(rng.normal(size=(2, 3, g * own)), jnp.float32)
    s = jnp.asarray(rng.normal(size=(2, 3, extra)), jnp.float32)
    layer = BlockLinear(dout, g, dtype=jnp.dtype(dtype))
    params = randomize(layer.init(jax.random.key(1), x, s), 3)
    k = f64(params["params"]["kernel"])
    assert k.shape == (g, own + extra, dout // g)
    xs, ss = f64(x), f64(s)
    want = np.concatenate(
        [np.concatenate([xs[..., b * own : (b + 1) * own], ss], -1) @ k[b] for b in range(g)], -1
    ) + f64(params["params"]["bias"])
    got = layer.apply(params, x, s)
    assert got.dtype == jnp.dtype(dtype)
    tol = 1e-5 if dtype == "float32" else 5e-2
    np.testing.assert_allclose(f64(got.astype(jnp.float32)), want, rtol=tol, atol=tol)


def np_conv_same(x, w, b):
    """Stride-1 'same' NHWC convolution by explicit loops (cross-correlation, zero padding)."""
    n, h, wd, _ = x.shape
    k = w.shape[0]
    pad = (k - 1) // 2
    out = np.zeros((n, h, wd, w.shape[-1]))
    for i in range(h):
        for j in range(wd):
            for di in range(k):
                for dj in range(k):
                    ii, jj = i + di - pad, j + dj - pad
                    if 0 <= ii < h and 0 <= jj < wd:
                        out[:, i, j] += x[:, ii, jj] @ w[di, dj]
    return out + b


@pytest.mark.parametrize("kernel", [3, 5])
def test_conv_matches_numpy_loops(kernel):
    rng = np.random.default_rng(203 + kernel)
    x = jnp.asarray(rng.normal(size=(2, 6, 7, 3)), jnp.float32)
    layer = Conv(4, kernel)
    params = randomize(layer.init(jax.random.key(0), x), 4)
    p = params["params"]
    assert p["kernel"].shape == (kernel, kernel, 3, 4)
    want = np_conv_same(f64(x), f64(p["kernel"]), f64(p["bias"]))
    np.testing.assert_allclose(np.asarray(layer.apply(params, x)), want, rtol=1e-5, atol=1e-5)


def test_init_std_is_one_over_sqrt_fan_in():
    std_tn = trunc_normal_std(2.0)
    assert std_tn == pytest.approx(0.87962, abs=1e-5)
    assert 1.1368 * std_tn == pytest.approx(1.0, abs=1e-3)  # the recipe's constant
    cases = [
        (Linear(1024), (1, 1024), 1024, 1.0),
        (Linear(1024, outscale=0.3), (1, 1024), 1024, 0.3),
        (BlockLinear(1024, 4), (1, 1024), 1024, 1.0),  # fan-in: the whole input width
        (Conv(64, 5), (1, 8, 8, 160), 5 * 5 * 160, 1.0),
    ]
    for i, (layer, shape, fan_in, scale) in enumerate(cases):
        p = layer.init(jax.random.key(i), jnp.ones(shape))["params"]
        w = f64(p["kernel"])
        assert w.size >= 250_000
        want = 1.1368 * std_tn * scale / math.sqrt(fan_in)
        assert w.std() == pytest.approx(want, rel=0.01), type(layer).__name__
        assert abs(w.mean()) < 0.01 * want
        assert np.abs(w).max() <= 2 * 1.1368 * scale / math.sqrt(fan_in) * (1 + 1e-6)
        assert np.abs(w).max() > 1.9 * 1.1368 * scale / math.sqrt(fan_in)  # truncated at 2
        assert not np.any(np.asarray(p["bias"]))


def test_max_pool_and_upsample_match_numpy_loops():
    rng = np.random.default_rng(204)
    x = rng.normal(size=(2, 6, 8, 3)).astype(np.float32)
    pooled = np.zeros((2, 3, 4, 3), np.float32)
    up = np.zeros((2, 12, 16, 3), np.float32)
    for i in range(3):
        for j in range(4):
            window = [x[:, 2 * i + di, 2 * j + dj] for di in (0, 1) for dj in (0, 1)]
            pooled[:, i, j] = np.max(window, axis=0)
    for i in range(12):
        for j in range(16):
            up[:, i, j] = x[:, i // 2, j // 2]
    np.testing.assert_array_equal(np.asarray(max_pool2(jnp.asarray(x))), pooled)
    np.testing.assert_array_equal(np.asarray(upsample2(jnp.asarray(x))), up)


# --------------------------------------------------------------------------------------- heads


def test_normal_log_prob_and_entropy_match_numpy():
    rng = np.random.default_rng(300)
    mean = rng.normal(size=(5, 4, 3))
    std = rng.uniform(0.1, 2.0, size=(5, 4, 3))
    x = mean + std * rng.normal(size=mean.shape) * 2.0
    dens = np.exp(-0.5 * ((x - mean) / std) ** 2) / (std * np.sqrt(2 * np.pi))
    want_lp = np.log(np.prod(dens, -1))
    want_ent = np.sum(np.log(std * np.sqrt(2 * np.pi * np.e)), -1)
    with jax.enable_x64(True):
        lp = np.asarray(normal_log_prob(x, mean, std))
        ent = np.asarray(normal_entropy(std))
    assert lp.shape == ent.shape == (5, 4)
    np.testing.assert_allclose(lp, want_lp, rtol=1e-12)
    np.testing.assert_allclose(ent, want_ent, rtol=1e-12)


def test_normal_entropy_is_expected_negative_log_prob():
    rng = np.random.default_rng(301)
    mean, std = rng.normal(size=2), rng.uniform(0.2, 1.5, size=2)
    n = 200_000
    x = mean + std * rng.normal(size=(n, 2))
    with jax.enable_x64(True):
        lp = np.asarray(normal_log_prob(x, mean, std))
        ent = float(normal_entropy(std))
    assert -lp.mean() == pytest.approx(ent, abs=5 * lp.std() / math.sqrt(n))


def test_twohot_log_prob_matches_numpy():
    rng = np.random.default_rng(302)
    with jax.enable_x64(True):
        bins = twohot_bins()
        logits = 3.0 * rng.normal(size=(40, 255))
        target = np.concatenate([rng.normal(scale=20.0, size=36), [0.0, -1e9, 1e9, 3.5]])
        got = np.asarray(jax.jit(twohot_log_prob)(logits, target, bins))
    target = f64(target.astype(np.float32))  # twohot_log_prob casts targets to float32
    want = np.sum(np_twohot(target, f64(bins)) * np_log_softmax(logits), -1)
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_actor_matches_numpy_and_respects_bounds():
    rng = np.random.default_rng(303)
    actor = Actor(3, layers=2, units=16, minstd=0.1, maxstd=1.0)
    feat = jnp.asarray(rng.normal(size=(64, 10)), jnp.float32)
    params = randomize(actor.init(jax.random.key(0), feat), 5)
    # Output layers wide enough to reach both std bounds, mean kept off tanh's float32 saturation.
    p = dict(params["params"])
    p["Linear_0"] = dict(p["Linear_0"], kernel=p["Linear_0"]["kernel"] * 1.5)
    p["Linear_1"] = dict(p["Linear_1"], kernel=p["Linear_1"]["kernel"] * 25.0)
    params = {"params": p}
    mean, std = actor.apply(params, feat)
    x = np_mlp(p["MLP_0"], f64(feat))
    want_mean = np.tanh(np_linear(p["Linear_0"], x))
    want_std = 0.9 * np_sigmoid(np_linear(p["Linear_1"], x) + 2.0) + 0.1
    np.testing.assert_allclose(np.asarray(mean), want_mean, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(std), want_std, rtol=1e-5, atol=1e-5)
    mean, std = np.asarray(mean), np.asarray(std)
    assert np.all(np.abs(mean) < 1) and np.abs(mean).max() > 0.9
    assert np.all((std >= 0.1) & (std <= 1.0))
    assert std.min() < 0.12 and std.max() > 0.98  # both bounds exercised
    # At init (outscale 0.01) the std sits near (max - min) sigmoid(2) + min.
    m0, s0 = actor.apply(actor.init(jax.random.key(1), feat), feat)
    np.testing.assert_allclose(np.asarray(s0), 0.9 * np_sigmoid(2.0) + 0.1, atol=0.02)
    assert np.abs(np.asarray(m0)).max() < 0.1


def test_vector_encoder_is_mlp_of_symlog():
    rng = np.random.default_rng(304)
    enc = Encoder((6,), layers=2, units=16)
    obs = jnp.asarray(rng.normal(scale=20.0, size=(5, 6)), jnp.float32)
    params = randomize(enc.init(jax.random.key(0), obs), 6)
    x = np.sign(f64(obs)) * np.log1p(np.abs(f64(obs)))
    want = np_mlp(params["params"]["MLP_0"], x)
    np.testing.assert_allclose(np.asarray(enc.apply(params, obs)), want, rtol=1e-5, atol=1e-5)


def test_kl_free_bits_exact_when_post_equals_prior():
    rng = np.random.default_rng(305)
    logits = jnp.asarray(rng.normal(scale=2.0, size=(3, 8, 4)), jnp.float32)
    terms = kl_loss(logits, logits, 1.0, 1.0, 0.1)
    np.testing.assert_array_equal(np.asarray(terms.dyn), 1.0)
    np.testing.assert_array_equal(np.asarray(terms.rep), np.float32(0.1))
    for which in ("dyn", "rep"):
        grad = jax.jit(jax.grad(lambda a, b, w=which: getattr(kl_loss(a, b), w).sum(), (0, 1)))
        assert all(not np.any(np.asarray(g)) for g in grad(logits, logits))


# ---------------------------------------------------------------------------------------- RSSM

A_SIZE, TOKEN = 2, 10


@pytest.fixture(scope="module")
def rssm_setup():
    rssm = RSSM(deter=32, hidden=16, stoch=4, classes=3, blocks=4)
    params = randomize(
        jax.jit(rssm.init, static_argnums=(1, 2))(jax.random.key(0), A_SIZE, TOKEN), 7
    )
    jitted = dict(obs_step=jax.jit(rssm.obs_step), img_step=jax.jit(rssm.img_step))
    return rssm, params, jitted


def random_state(rssm: RSSM, B: int, seed: int) -> RSSMState:
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, rssm.classes, size=(B, rssm.stoch))
    return RSSMState(
        jnp.asarray(rng.normal(size=(B, rssm.deter)), jnp.float32),
        jax.nn.one_hot(idx, rssm.classes, dtype=jnp.float32),
    )


def np_core(p, h, z, a, blocks):
    """Block GRU of ``rssm.py``: embeddings of h, z and a / max(1, |a|) appended to every block
    of h, then block-diagonal dynhid (+ RMSNorm + SiLU) and gates per block."""
    B, deter = h.shape
    dg = deter // blocks
    a = a / np.maximum(1.0, np.abs(a))
    inputs = (h, z.reshape(B, -1), a)
    emb = np.concatenate([np_dense_norm_act(p[f"embed_{i}"], x) for i, x in enumerate(inputs)], -1)
    x = np.concatenate(
        [np.concatenate([h[:, b * dg : (b + 1) * dg], emb], -1) for b in range(blocks)], -1
    )
    x = np_silu(np_rmsnorm(np_block_linear(p["dynhid"], x), p["dynhid_norm"]["scale"]))
    gates = np_block_linear(p["dyngru"], x)
    new = np.zeros_like(h)
    for b in range(blocks):
        blk = gates[:, 3 * dg * b : 3 * dg * (b + 1)]
        reset = np_sigmoid(blk[:, :dg])
        cand = np.tanh(reset * blk[:, dg : 2 * dg])
        update = np_sigmoid(blk[:, 2 * dg :] - 1.0)
        new[:, b * dg : (b + 1) * dg] = update * cand + (1 - update) * h[:, b * dg : (b + 1) * dg]
    return new


def test_rssm_core_and_logits_match_numpy_block_gru(rssm_setup):
    rssm, params, _ = rssm_setup
    rng = np.random.default_rng(400)
    B = 5
    h = rng.normal(size=(B, 32))
    z = rng.uniform(size=(B, 4, 3))
    a = 2.0 * rng.normal(size=(B, A_SIZE))
    assert (np.abs(a) > 1).any() and (np.abs(a) < 1).any()  # both sides of the action clip
    token = rng.normal(size=(B, TOKEN))
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731

    @jax.jit
    def maps(params, h, z, a, token):
        core = rssm.net.apply(params, h, z, a, method=RSSMNet.core)
        post = rssm.posterior(params, h, token)  # through posterior_input and _from
        return core, rssm.prior(params, h), post

    got, prior, post = maps(params, f32(h), f32(z), f32(a), f32(token))
    p = params["params"]
    want = np_core(p, h, z, a, 4)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    want_prior = np_linear(p["prior_out"], np_mlp(p["prior_mlp"], h)).reshape(B, 4, 3)
    np.testing.assert_allclose(np.asarray(prior), want_prior, rtol=1e-5, atol=1e-5)
    x = np.concatenate([h, token], -1)
    want_post = np_linear(p["post_out"], np_mlp(p["post_mlp"], x)).reshape(B, 4, 3)
    np.testing.assert_allclose(np.asarray(post), want_post, rtol=1e-5, atol=1e-5)


def test_posterior_split_at_the_tokens_is_the_mlp_over_their_concatenation():
    """``post_input`` (the tokens' product, hoisted out of the filter's scan) then
    ``post_logits`` is the posterior MLP over ``[h, x]``, for two hidden layers as for one."""
    net = RSSMNet(deter=32, hidden=16, stoch=4, classes=3, blocks=4, obslayers=2)
    rng = np.random.default_rng(403)
    h, z = rng.normal(size=(5, 32)), rng.uniform(size=(5, 4, 3))
    a, token = rng.normal(size=(5, A_SIZE)), rng.normal(size=(5, TOKEN))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    params = randomize(net.init(jax.random.key(1), f32(h), f32(z), f32(a), f32(token)), 8)
    post_in = net.apply(params, f32(token), method=RSSMNet.post_input)
    got = jax.jit(lambda p, h, x: net.apply(p, h, x, method=RSSMNet.post_logits))(
        params, f32(h), post_in
    )
    p = params["params"]
    assert len(p["post_mlp"]) == 2
    x = np.concatenate([h, token], -1)
    want = np_linear(p["post_out"], np_mlp(p["post_mlp"], x)).reshape(5, 4, 3)
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5, atol=1e-5)
    assert np.abs(want).max() > 0.1


def test_rssm_observe_shapes_and_equals_obs_step_loop(rssm_setup):
    rssm, params, fn = rssm_setup
    rng = np.random.default_rng(401)
    B, T = 3, 6
    start = random_state(rssm, B, 1)
    tokens = rng.normal(size=(B, T, TOKEN)).astype(np.float32)
    actions = rng.normal(size=(B, T, A_SIZE)).astype(np.float32)
    resets = rng.uniform(size=(B, T)) < 0.3
    resets[1, 2] = True
    key = jax.random.key(3)
    out = jax.jit(rssm.observe)(params, start, tokens, actions, resets, key)
    last, states, logits = jax.device_get(out)
    assert last.deter.shape == (B, 32) and last.stoch.shape == (B, 4, 3)
    assert states.deter.shape == (B, T, 32) and states.stoch.shape == (B, T, 4, 3)
    assert logits.shape == (B, T, 4, 3) and logits.dtype == jnp.float32
    state, obs_step = start, fn["obs_step"]
    for t, k in enumerate(jax.random.split(key, T)):
        state, lg = jax.device_get(
            obs_step(params, state, actions[:, t], tokens[:, t], resets[:, t], k)
        )
        np.testing.assert_allclose(states.deter[:, t], state.deter, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(states.stoch[:, t].argmax(-1), state.stoch.argmax(-1))
        np.testing.assert_allclose(logits[:, t], lg, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(last.deter, state.deter, rtol=1e-5, atol=1e-5)


def test_rssm_obs_step_reset_rows_start_from_zero_state(rssm_setup):
    rssm, params, fn = rssm_setup
    rng = np.random.default_rng(402)
    B = 3
    state = random_state(rssm, B, 2)
    action = jnp.asarray(rng.normal(size=(B, A_SIZE)), jnp.float32)
    token = jnp.asarray(rng.normal(size=(B, TOKEN)), jnp.float32)
    reset = np.array([True, False, True])
    key = jax.random.key(4)
    step = fn["obs_step"]
    got, got_logits = jax.device_get(step(params, state, action, token, reset, key))
    never = np.zeros(B, bool)
    zero, zero_logits = jax.device_get(
        step(params, rssm.initial(B), jnp.zeros_like(action), token, never, key)
    )
    kept, kept_logits = jax.device_get(step(params, state, action, token, never, key))
    for b in range(B):
        ref, ref_logits = (zero, zero_logits) if reset[b] else (kept, kept_logits)
        np.testing.assert_allclose(got.deter[b], ref.deter[b], rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(got_logits[b], ref_logits[b], rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(got.stoch[b], ref.stoch[b])
    assert np.abs(np.asarray(zero.deter - kept.deter)).max() > 1e-2  # reset changes the step


def test_rssm_imagine_fixed_actions_equals_img_step_loop(rssm_setup):
    rssm, params, fn = rssm_setup
    rng = np.random.default_rng(403)
    B, H = 3, 5
    start = random_state(rssm, B, 3)
    actions = rng.normal(size=(B, H, A_SIZE)).astype(np.float32)
    key = jax.random.key(5)
    out = jax.jit(rssm.imagine, static_argnums=3)(params, start, actions, H, key)
    last, states, out_actions = jax.device_get(out)
    assert states.deter.shape == (B, H, 32) and states.stoch.shape == (B, H, 4, 3)
    np.testing.assert_array_equal(out_actions, actions)
    state, img_step = start, fn["img_step"]
    for t, k in enumerate(jax.random.split(key, H)):
        _, k_step = jax.random.split(k)
        state = jax.device_get(img_step(params, state, actions[:, t], k_step)[0])
        np.testing.assert_allclose(states.deter[:, t], state.deter, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(states.stoch[:, t].argmax(-1), state.stoch.argmax(-1))
    np.testing.assert_allclose(last.deter, state.deter, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(last.stoch, state.stoch, atol=1e-7)


def test_rssm_imagine_with_policy_equals_loop(rssm_setup):
    rssm, params, fn = rssm_setup
    B, H = 3, 4
    start = random_state(rssm, B, 4)

    def policy(s: RSSMState, k: jax.Array) -> jax.Array:
        return jnp.tanh(s.deter[:, :A_SIZE]) + 0.5 * jax.random.normal(k, (B, A_SIZE))

    key = jax.random.key(6)
    imagine = jax.jit(rssm.imagine, static_argnums=(2, 3))
    last, states, actions = jax.device_get(imagine(params, start, policy, H, key))
    assert actions.shape == (B, H, A_SIZE) and states.deter.shape == (B, H, 32)
    state, img_step = start, fn["img_step"]
    for t, k in enumerate(jax.random.split(key, H)):
        k_act, k_step = jax.random.split(k)
        a = policy(state, k_act)
        np.testing.assert_allclose(actions[:, t], a, rtol=1e-5, atol=1e-5)
        state = jax.device_get(img_step(params, state, a, k_step)[0])
        np.testing.assert_allclose(states.deter[:, t], state.deter, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(last.deter, state.deter, rtol=1e-5, atol=1e-5)


def test_rssm_sample_one_hot_straight_through_and_frequencies(rssm_setup):
    rssm = rssm_setup[0]
    rng = np.random.default_rng(404)
    logits = jnp.asarray(rng.normal(scale=2.0, size=(4, 3)), jnp.float32)
    n = 20_000
    sample = jax.jit(rssm.sample)(jnp.broadcast_to(logits, (n, 4, 3)), jax.random.key(7))
    s = np.asarray(sample)
    hot = s.argmax(-1)
    onehot = np.eye(3)[hot]
    np.testing.assert_array_equal(s[onehot == 0], 0.0)  # probs - sg(probs) is exactly 0
    np.testing.assert_allclose(s[onehot == 1], 1.0, atol=2e-7)
    probs = 0.99 * np.exp(np_log_softmax(f64(logits))) + 0.01 / 3
    assert_frequencies_match(onehot.mean(0), probs, n)
    # Straight-through: d sample / d logits is d unimix(logits) / d logits.
    w = jnp.asarray(rng.normal(size=(4, 3)), jnp.float32)
    g = jax.jit(jax.grad(lambda lg: (rssm.sample(lg, jax.random.key(8)) * w).sum()))(logits)
    g_ref = jax.jit(jax.grad(lambda lg: (unimix(lg, 0.01) * w).sum()))(logits)
    assert np.abs(np.asarray(g)).min() > 1e-4
    np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=1e-5, atol=1e-7)


def test_rssm_bfloat16_dtypes(rssm_setup):
    rssm32, params, fn = rssm_setup
    rssm16 = RSSM(32, 16, 4, 3, 4, dtype="bfloat16")
    B = 3
    state = rssm16.initial(B)
    assert state.deter.dtype == state.stoch.dtype == jnp.bfloat16
    token = jnp.asarray(np.random.default_rng(405).normal(size=(B, TOKEN)), jnp.float32)
    action = jnp.ones((B, A_SIZE))
    never = jnp.zeros(B, bool)
    s16, lg16 = jax.jit(rssm16.obs_step)(params, state, action, token, never, jax.random.key(9))
    assert s16.deter.dtype == s16.stoch.dtype == jnp.bfloat16 and lg16.dtype == jnp.float32
    s32, lg32 = fn["obs_step"](params, rssm32.initial(B), action, token, never, jax.random.key(9))
    np.testing.assert_allclose(f64(s16.deter), f64(s32.deter), atol=0.05)
    np.testing.assert_allclose(f64(lg16), f64(lg32), atol=0.1)


# --------------------------------------------------------------------------------------- agent

B_, T_ = 2, 5
LR = 1e-3


def make_batch(agent: Dreamer, seed: int) -> dict:
    """A random replay window ``[B, 1 + T]`` matching ``example_record`` with episode ends."""
    rng = np.random.default_rng(seed)
    L = 1 + T_
    ex = agent.example_record()
    batch = {}
    for k, s in ex.items():
        shape = (B_, L, *s.shape)
        if k == "obs" and s.dtype == jnp.uint8:
            v = rng.integers(0, 256, shape)
        elif k == "obs":
            v = 3.0 * rng.normal(size=shape)
        elif k == "stoch":
            v = rng.integers(0, agent.config.classes, shape)
        elif s.dtype == jnp.bool_:
            v = np.zeros(shape, bool)
        else:
            v = rng.normal(size=shape)
        batch[k] = np.asarray(v, s.dtype)
    # Row 0: terminal at 2, new episode at 3; row 1: truncated at 1, new at 2, terminal at 4.
    for b, t in [(0, 2), (1, 1), (1, 4)]:
        batch["is_last"][b, t] = True
        batch["is_first"][b, t + 1] = True
    batch["is_terminal"][0, 2] = batch["is_terminal"][1, 4] = True
    batch["reward"][batch["is_first"]] = 0.0
    return {k: jnp.asarray(v) for k, v in batch.items()}


def set_head_outputs(params: dict, seed: int | None) -> dict:
    """The reward and critic output layers set to random values (``seed``) or to zero (init)."""
    rng = np.random.default_rng(seed)
    out = dict(params)
    for name in ("rew", "critic"):
        p = out[name]["params"]
        lin = {
            k: jnp.asarray(
                np.zeros(v.shape) if seed is None else 0.1 * rng.normal(size=v.shape), v.dtype
            )
            for k, v in p["Linear_0"].items()
        }
        out[name] = {"params": dict(p, Linear_0=lin)}
    return out


class AgentSetup:
    """One debug agent, a replay batch, and one compiled ``(train, jax.grad(loss))`` pair (XLA
    shares the two passes, so the pair compiles as fast as ``train`` alone).

    ``init``: the vector agent's is ``agent.init``; the pixel agent's (to spare a compile) has
    random params with the zero-initialised head outputs zeroed as ``init`` does. ``state``:
    ``init`` with random reward/critic outputs and a slow critic away from the critic."""

    def __init__(self, obs_shape, real_init: bool):
        cfg = preset("debug", optim=OptimConfig(lr=LR, warmup=0))
        self.agent = agent = Dreamer(cfg, obs_shape, 2)
        if real_init:
            self.init = fast_jit(agent.init)(jax.random.key(0))
        else:
            shapes = jax.eval_shape(agent.init_params, jax.random.key(0))
            params = set_head_outputs(randomize(shapes, 0), None)
            self.init = TrainState(
                params,
                params["critic"],
                agent.optimizer.init(params),
                return_norm_init(),
                jnp.zeros((), jnp.int32),
            )
        params = set_head_outputs(self.init.params, 1)
        slow = randomize(params["critic"], 2)
        self.state = self.init.replace(params=params, slow_critic=slow)
        self.batch = make_batch(agent, 3)
        self.key = jax.random.key(4)

        def total(p, slow_critic, retnorm, batch, key):
            return agent.loss(p, slow_critic, retnorm, batch, key)[0]

        def both(state, batch, key):
            grads = jax.grad(total)(state.params, state.slow_critic, state.retnorm, batch, key)
            return agent.train(state, batch, key), grads

        self.both = fast_jit(both)
        self.out, self.grads = jax.device_get(self.both(self.state, self.batch, self.key))
        self.init_grads = jax.device_get(self.both(self.init, self.batch, self.key)[1])
        self.state = jax.device_get(self.state)


@pytest.fixture(
    scope="module", params=[((64, 64, 3), False), ((7,), True)], ids=["pixels", "vector"]
)
def setup(request):
    return AgentSetup(*request.param)


def test_batch_matches_example_record(setup):
    ex = setup.agent.example_record()
    assert tuple(ex) == RECORD_KEYS
    for k, s in ex.items():
        assert setup.batch[k].shape == (B_, 1 + T_, *s.shape) and setup.batch[k].dtype == s.dtype
    assert int(setup.batch["stoch"].max()) < setup.agent.config.classes


def test_train_returns_finite_metrics_and_moves_params(setup):
    new, post, metrics = setup.out
    assert int(new.updates) == 1
    bad = {k: float(v) for k, v in metrics.items() if not np.isfinite(float(v))}
    assert not bad, bad
    expected = {"loss", "grad_norm", "rec_loss", "rew_loss", "dyn_loss", "policy_loss"}
    assert expected <= set(metrics) and float(metrics["grad_norm"]) > 0
    assert post.deter.shape == (B_, T_, setup.agent.config.deter)
    wb = setup.agent.write_back(post)
    ex = setup.agent.example_record()
    for k in ("deter", "stoch"):
        assert wb[k].shape == (B_, T_, *ex[k].shape) and wb[k].dtype == ex[k].dtype
    moved = jax.tree.map(lambda a, b: bool(np.any(a != b)), new.params, setup.state.params)
    assert all(jax.tree.leaves(moved))


def test_every_param_gets_gradient(setup):
    s, grads = setup.state, setup.grads
    assert jax.tree.structure(grads) == jax.tree.structure(s.params)
    zero = [
        n for n, g in zip(leaf_names(grads), jax.tree.leaves(grads), strict=True) if not np.any(g)
    ]
    bad = [
        n
        for n, g in zip(leaf_names(grads), jax.tree.leaves(grads), strict=True)
        if not np.isfinite(g).all()
    ]
    assert not zero, f"leaves with all-zero gradient: {zero}"
    assert not bad, f"leaves with non-finite gradient: {bad}"


def test_zero_init_heads_block_gradient_at_init(setup):
    """At init the reward and critic outputs are zero: their hidden layers get no gradient, and
    with zero predicted returns the advantage (hence the actor's mean layer) is zero too. Every
    other leaf gets a gradient. (Exact zeros need twohot_decode(uniform) == 0, which
    test_twohot_decode_of_uniform_is_zero_under_jit checks under full optimisation.)"""
    grads = setup.init_grads
    zero = {
        n for n, g in zip(leaf_names(grads), jax.tree.leaves(grads), strict=True) if not np.any(g)
    }
    hidden = [
        f"['{m}']['params']['MLP_0']['DenseNormAct_0']['{layer}']['{p}']"
        for m in ("rew", "critic")
        for layer, p in [("Linear_0", "kernel"), ("Linear_0", "bias"), ("RMSNorm_0", "scale")]
    ]
    mean_layer = [f"['actor']['params']['Linear_0']['{p}']" for p in ("kernel", "bias")]
    assert zero == {*hidden, *mean_layer}


def test_heads_predict_exactly_zero_at_init():
    agent = Dreamer(preset("debug"), (7,), 2)
    feat = jnp.asarray(
        np.random.default_rng(500).normal(size=(6, agent.rssm.feature_size)), jnp.float32
    )
    for i, name in enumerate(("rew", "critic")):
        head = agent.modules[name]
        logits = head.apply(head.init(jax.random.key(i), feat), feat)
        assert logits.shape == (6, 255)
        np.testing.assert_array_equal(np.asarray(logits), 0.0)
        value = twohot_decode(jax.nn.softmax(logits), agent.bins)
        np.testing.assert_array_equal(np.asarray(value), 0.0)


def test_twohot_decode_of_uniform_is_zero_under_jit():
    """XLA CPU contracts multiply-adds into FMAs under jit; a plain paired sum then leaves
    0.02-0.2 for uniform probabilities. twohot_decode is written to give exactly 0 anyway."""
    bins = twohot_bins()
    value = jax.jit(lambda logits: twohot_decode(jax.nn.softmax(logits), bins))(jnp.zeros((6, 255)))
    np.testing.assert_array_equal(np.asarray(value), 0.0)


def test_train_update_is_first_laprop_step_of_loss_gradient(setup):
    """With warmup 0 the first LaProp step is ``-lr * sign(g)`` per element (RMS and momentum of
    one gradient): ties ``train`` to ``jax.grad(loss)``."""
    s, grads = setup.state, setup.grads
    new = setup.out[0]
    for name, g, p0, p1 in zip(
        leaf_names(grads),
        jax.tree.leaves(grads),
        jax.tree.leaves(s.params),
        jax.tree.leaves(new.params),
        strict=True,
    ):
        g, step = f64(g), f64(p1) - f64(p0)
        assert np.abs(step).max() <= LR * (1 + 1e-3), name
        sure = np.abs(g) > 1e-3 * np.abs(g).max()
        np.testing.assert_allclose(step[sure], -LR * np.sign(g[sure]), rtol=1e-3, err_msg=name)


def test_slow_critic_moves_by_slow_rate(setup):
    new = setup.out[0]
    rate = setup.agent.config.slow_rate
    for s0, c1, s1 in zip(
        jax.tree.leaves(setup.state.slow_critic),
        jax.tree.leaves(new.params["critic"]),
        jax.tree.leaves(new.slow_critic),
        strict=True,
    ):
        want = f64(s0) + rate * (f64(c1) - f64(s0))
        np.testing.assert_allclose(f64(s1), want, rtol=1e-6, atol=1e-7)
        assert np.abs(f64(c1) - f64(s0)).max() > 1e-3  # slow and fast critic differ


def test_train_is_deterministic(setup):
    again = jax.device_get(setup.both(setup.state, setup.batch, setup.key))
    jax.tree.map(np.testing.assert_array_equal, again, (setup.out, setup.grads))
    other = setup.both(setup.state, setup.batch, jax.random.key(99))[0]
    assert float(other[2]["loss"]) != float(setup.out[2]["loss"])


def test_act_matches_obs_step_and_record_matches_example(setup):
    agent, params = setup.agent, setup.state.params
    rng = np.random.default_rng(501)
    N = 3
    ex = agent.example_record()
    obs_spec = ex["obs"]

    def obs():
        if obs_spec.dtype == jnp.uint8:
            return jnp.asarray(rng.integers(0, 256, (N, *obs_spec.shape)), jnp.uint8)
        return jnp.asarray(rng.normal(size=(N, *obs_spec.shape)), jnp.float32)

    act = fast_jit(agent.act)
    _, carry = act(params, agent.act_initial(N), obs(), jnp.ones(N, bool), jax.random.key(10))
    o, first, key = obs(), jnp.array([True, False, False]), jax.random.key(11)
    action, new = act(params, carry, o, first, key)
    assert action.shape == (N, agent.action_size) and isinstance(new, ActState)
    np.testing.assert_array_equal(new.action, action)

    @fast_jit
    def reference(params, carry, o, first, key):
        k_obs, k_act = jax.random.split(key)
        token = agent.modules["enc"].apply(params["enc"], o)
        rssm = agent.rssm
        latent, _ = rssm.obs_step(params["rssm"], carry.latent, carry.action, token, first, k_obs)
        mean, std = agent.policy(params, latent)
        return latent, mean + std * jax.random.normal(k_act, mean.shape)

    latent, want = reference(params, carry, o, first, key)
    np.testing.assert_allclose(new.latent.deter, latent.deter, rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(new.latent.stoch.argmax(-1), latent.stoch.argmax(-1))
    np.testing.assert_allclose(action, want, rtol=1e-5, atol=1e-5)

    flags = jnp.zeros(N, bool)
    rec = agent.record(new, o, action, jnp.asarray(rng.normal(size=N)), first, flags, flags)
    assert tuple(rec) == tuple(ex)
    for k, s in ex.items():
        assert rec[k].shape == (N, *s.shape) and rec[k].dtype == s.dtype, k
    np.testing.assert_array_equal(rec["stoch"], np.asarray(latent.stoch).argmax(-1))


def test_param_counts_equal_official():
    def count(name, obs_shape, actions):
        agent = Dreamer(preset(name), obs_shape, actions)
        return param_count(jax.eval_shape(agent.init_params, jax.random.key(0)))

    assert count("size12m", (64, 64, 3), 6) == 10_494_158  # official, dmc_vision walker
    assert count("size1m", (24,), 6) == 640_867  # TorchRL's pinned official, walker proprio


# ------------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: preset("nope"), "unknown preset"),
        (lambda: preset("debug", bogus=1), "unknown DreamerConfig fields"),
        (lambda: preset("debug", deter=30), "divisible by blocks"),
        (lambda: preset("debug", compute_dtype="float16"), "compute_dtype"),
        (lambda: preset("debug", deter=0), "deter must be a positive int"),
        (lambda: preset("debug", hidden=32.0), "hidden must be a positive int"),
        (lambda: preset("debug", stoch=True), "stoch must be a positive int"),
        (lambda: preset("debug", enc_layers=-1), "enc_layers"),
        (lambda: preset("debug", replay_context=2), "replay_context"),
        (lambda: preset("debug", lam=1.5), "lam"),
        (lambda: preset("debug", slow_rate=0.0), "slow_rate"),
        (lambda: preset("debug", retnorm_low=96.0), "retnorm_low"),
        (lambda: preset("debug", minstd=1.0, maxstd=0.5), "minstd"),
        (lambda: Dreamer(preset("debug"), (64, 64, 3), 0), "action_size"),
        (lambda: Dreamer(preset("debug"), (60, 60, 3), 2), "divisible by 16"),
        (lambda: Dreamer(preset("debug"), (32, 32, 3), 2), ">= 48"),
        (lambda: Dreamer(preset("debug"), (8, 8), 2), "obs_shape"),
        (lambda: RSSM(30, 16, blocks=4), "blocks"),
        (lambda: RSSM(32, 16, unimix=1.0), "unimix"),
    ],
)
def test_config_errors_name_the_problem(make, match):
    with pytest.raises(ValueError, match=match):
        make()
