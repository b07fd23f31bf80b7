"""Micro-batch gradient variance against per-micro-batch gradients computed separately."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.dreamer.gradvar import microbatch_grad_variance

NOISE = 0.3  # scale of the key-dependent term of the linear loss

#: The function under test, jitted (the first eager call compiles op by op and is much slower).
gradvar = jax.jit(
    microbatch_grad_variance, static_argnums=(0, 4), static_argnames=("has_aux", "select")
)


# -- a linear least-squares model with a hand-written numpy gradient ------------------------------


def linear_loss(params, batch, key):
    """Mean squared error of ``x @ w + b`` plus a key-dependent linear term in ``w``."""
    r = batch["x"] @ params["w"] + params["b"] - batch["y"]
    noise = jax.random.normal(key, params["w"].shape)
    return jnp.mean(r**2) + NOISE * jnp.dot(noise, params["w"])


def linear_grads_np(params, batch, key, M):
    """Each micro-batch's gradient by hand, float64, flattened: ``[M, D + 1]``."""
    w, b = np.float64(params["w"]), np.float64(params["b"])
    x, y = np.float64(batch["x"]), np.float64(batch["y"])
    n = x.shape[0] // M
    keys = jax.random.split(key, M)
    rows = []
    for m in range(M):
        xm, ym = x[m * n : (m + 1) * n], y[m * n : (m + 1) * n]
        r = xm @ w + b - ym
        noise = np.float64(jax.random.normal(keys[m], w.shape))
        rows.append(np.concatenate([2.0 * xm.T @ r / n + NOISE * noise, [2.0 * r.mean()]]))
    return np.stack(rows)


def stats_np(g):
    """The three statistics from per-micro-batch flattened gradients ``[M, P]``, float64."""
    var = g.var(axis=0, ddof=1).sum()
    mean_sq = np.square(g.mean(axis=0)).sum()
    return dict(grad_var=var, grad_mean_sq=mean_sq, grad_var_ratio=var / mean_sq)


def linear_problem(seed, B, D=5):
    rng = np.random.default_rng(seed)
    params = dict(w=jnp.asarray(rng.normal(size=D), jnp.float32), b=jnp.float32(rng.normal()))
    batch = dict(
        x=jnp.asarray(rng.normal(size=(B, D)), jnp.float32),
        y=jnp.asarray(rng.normal(size=B), jnp.float32),
    )
    return params, batch, jax.random.key(seed)


def assert_stats_close(got, want, rtol=1e-4):
    for name in ("grad_var", "grad_mean_sq", "grad_var_ratio"):
        assert got[name].shape == () and got[name].dtype == jnp.float32, name
        np.testing.assert_allclose(float(got[name]), want[name], rtol=rtol, err_msg=name)


@pytest.mark.parametrize("B,M", [(12, 2), (12, 12), (30, 5)])
def test_linear_matches_numpy(B, M):
    params, batch, key = linear_problem(B * 10 + M, B)
    got = gradvar(linear_loss, params, batch, key, M)
    assert set(got) == {"grad_var", "grad_mean_sq", "grad_var_ratio"}
    assert_stats_close(got, stats_np(linear_grads_np(params, batch, key, M)))


def test_eager_matches_jit():
    params, batch, key = linear_problem(7, 12)
    eager = microbatch_grad_variance(linear_loss, params, batch, key, 2)
    assert_stats_close(eager, stats_np(linear_grads_np(params, batch, key, 2)))
    jitted = gradvar(linear_loss, params, batch, key, 2)
    for name, value in eager.items():
        np.testing.assert_allclose(jitted[name], value, rtol=1e-6)


# -- a 2-layer tanh MLP against separate float64 jax.grad calls ------------------------------------


def mlp_params(rng, din=3, hidden=8, dout=2):
    def dense(i, o):
        return dict(w=rng.normal(size=(i, o)) / np.sqrt(i), b=0.3 * rng.normal(size=o))

    return dict(l1=dense(din, hidden), l2=dense(hidden, dout))


def mlp_loss(params, batch, key, with_aux=False):
    h = jnp.tanh(batch["x"] @ params["l1"]["w"] + params["l1"]["b"])
    out = h @ params["l2"]["w"] + params["l2"]["b"]
    drop = jax.random.uniform(key, out.shape, jnp.float32) < 0.8  # key-dependent mask
    err = jnp.where(drop, out - batch["y"], 0.0)
    loss = jnp.mean(jnp.sum(err**2, axis=-1))
    return (loss, dict(loss=loss, hmax=jnp.max(jnp.abs(h)))) if with_aux else loss


def mlp_problem(seed, B=24):
    rng = np.random.default_rng(seed)
    params = mlp_params(rng)
    batch = dict(x=rng.normal(size=(B, 3)), y=rng.normal(size=(B, 2)))
    return params, batch, jax.random.key(seed)


mlp_value_and_grad = jax.jit(jax.value_and_grad(mlp_loss))


def mlp_grads_f64(params, batch, key, M, pick=lambda g: g):
    """Each micro-batch's gradient by its own float64 ``jax.grad`` call, flattened ``[M, P]``,
    and the micro-batch losses ``[M]``."""
    n = batch["x"].shape[0] // M
    keys = jax.random.split(key, M)
    rows, losses = [], []
    with jax.enable_x64(True):
        p64 = jax.tree.map(lambda v: jnp.asarray(v, jnp.float64), params)
        for m in range(M):
            part = {k: jnp.asarray(v[m * n : (m + 1) * n], jnp.float64) for k, v in batch.items()}
            loss, g = mlp_value_and_grad(p64, part, keys[m])
            assert loss.dtype == jnp.float64
            rows.append(np.concatenate([np.ravel(v) for v in jax.tree.leaves(pick(g))]))
            losses.append(float(loss))
    return np.stack(rows), np.asarray(losses)


def as_f32(tree):
    return jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), tree)


def test_mlp_matches_separate_grads():
    M = 4  # the other MLP tests reuse this compilation
    params, batch, key = mlp_problem(M)
    got = gradvar(mlp_loss, as_f32(params), as_f32(batch), key, M)
    ref, _ = mlp_grads_f64(params, batch, key, M)
    assert_stats_close(got, stats_np(ref))


def test_has_aux():
    params, batch, key = mlp_problem(11)
    loss = functools.partial(mlp_loss, with_aux=True)
    got = gradvar(loss, as_f32(params), as_f32(batch), key, 4, has_aux=True)
    ref, losses = mlp_grads_f64(params, batch, key, 4)
    assert_stats_close(got, stats_np(ref))
    assert got["aux"]["loss"].shape == (4,) and got["aux"]["hmax"].shape == (4,)
    np.testing.assert_allclose(got["aux"]["loss"], losses, rtol=1e-5)
    plain = gradvar(mlp_loss, as_f32(params), as_f32(batch), key, 4)
    assert "aux" not in plain
    np.testing.assert_allclose(plain["grad_var"], got["grad_var"], rtol=1e-6)


@pytest.mark.parametrize(
    "select",
    [
        lambda g: {"l2": g["l2"]},
        lambda g: [g["l1"]["w"], g["l2"]["b"]],
        lambda g: g["l1"]["b"],
    ],
)
def test_select(select):
    params, batch, key = mlp_problem(5)
    got = gradvar(mlp_loss, as_f32(params), as_f32(batch), key, 4, select=select)
    ref, _ = mlp_grads_f64(params, batch, key, 4, pick=select)
    assert_stats_close(got, stats_np(ref))
    everything = gradvar(mlp_loss, as_f32(params), as_f32(batch), key, 4)
    assert float(got["grad_var"]) < float(everything["grad_var"])


def test_select_world_model_modules():
    # A dreamer-like params dict: the statistic over the world model ignores actor and critic.
    rng = np.random.default_rng(9)
    names = ("enc", "rssm", "dec", "rew", "con", "actor", "critic")
    params = {k: jnp.asarray(rng.normal(size=3), jnp.float32) for k in names}
    x = jnp.asarray(rng.normal(size=(8, 3)), jnp.float32)

    def loss(p, batch, key):
        return sum(jnp.mean((batch @ p[k]) ** 2) * (i + 1) for i, k in enumerate(names))

    world = ("enc", "rssm", "dec", "rew", "con")
    got = gradvar(loss, params, x, jax.random.key(0), 2, select=lambda g: {k: g[k] for k in world})
    xs = np.float64(x).reshape(2, 4, 3)
    rows = []
    for m in range(2):
        gram = 2.0 * xs[m].T @ xs[m] / 4
        rows.append(np.concatenate([(i + 1) * gram @ np.float64(params[k])
                                    for i, k in enumerate(names) if k in world]))  # fmt: skip
    assert_stats_close(got, stats_np(np.stack(rows)))


# -- properties --------------------------------------------------------------------------------


def test_identical_micro_batches_have_zero_variance():
    params, batch, _ = mlp_problem(3, B=6)
    tiled = as_f32({k: np.tile(v, (4, 1)) for k, v in batch.items()})  # [24, ...], 4 copies

    def loss(p, b, key):
        return mlp_loss(p, b, jax.random.key(0))  # key-independent

    got = gradvar(loss, as_f32(params), tiled, jax.random.key(1), 4)
    assert float(got["grad_mean_sq"]) > 1e-3
    assert float(got["grad_var"]) <= 1e-10 * float(got["grad_mean_sq"])
    # Splitting the same rows differently (6 micro-batches of 4) does see variance.
    split6 = gradvar(loss, as_f32(params), tiled, jax.random.key(1), 6)
    assert float(split6["grad_var"]) > 1e-4 * float(split6["grad_mean_sq"])


def test_scaling_the_loss():
    c = -3.7
    params, batch, key = mlp_problem(13)
    params, batch = as_f32(params), as_f32(batch)
    base = gradvar(mlp_loss, params, batch, key, 4)
    scaled = gradvar(lambda *a: c * mlp_loss(*a), params, batch, key, 4)
    np.testing.assert_allclose(scaled["grad_var"], c**2 * base["grad_var"], rtol=1e-5)
    np.testing.assert_allclose(scaled["grad_mean_sq"], c**2 * base["grad_mean_sq"], rtol=1e-5)
    np.testing.assert_allclose(scaled["grad_var_ratio"], base["grad_var_ratio"], rtol=1e-5)


# -- validation ----------------------------------------------------------------------------------


def test_errors():
    params, batch, key = linear_problem(0, 12)
    f = functools.partial(gradvar, linear_loss, params)  # raised while tracing, under jit
    for M in (1, 0, -2):
        with pytest.raises(ValueError, match=rf"M={M} must be at least 2.*B=12"):
            f(batch, key, M)
    with pytest.raises(ValueError, match=r"B=12 is not divisible by num_micro M=5"):
        f(batch, key, 5)
    with pytest.raises(ValueError, match=r"static Python int.*B=12"):
        f(batch, key, 2.0)
    with pytest.raises(ValueError, match=r"static Python int"):
        f(batch, key, True)
    bad = dict(x=batch["x"], y=batch["y"][:10])
    with pytest.raises(ValueError, match=r"disagree on the batch size B.*B=12.*B=10.*M=2"):
        f(bad, key, 2)
    with pytest.raises(ValueError, match=r"\['y'\] is a scalar"):
        f(dict(x=batch["x"], y=jnp.float32(1.0)), key, 2)
    with pytest.raises(ValueError, match="no leaves"):
        f({}, key, 2)
    with pytest.raises(ValueError, match="select picked no gradient leaves"):
        f(batch, key, 2, select=lambda g: {})
    with pytest.raises(ValueError, match="has_aux must be a bool"):
        f(batch, key, 2, has_aux=1)
