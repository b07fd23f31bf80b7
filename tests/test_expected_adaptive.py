"""expected_latent(adapt=...) against a float64 numpy enumeration of the adaptive merges."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import delayjax as dj
from delayjax import delays
from delayjax.expected import spread_below, weighted_mean
from tests.reports import true_reports

S, A = 3, 2  # state and action sizes of the test transitions


# -- the transition: a random tanh MLP, the same maths in numpy and in JAX ----------------------


def make_case(seed, d, T):
    rng = np.random.default_rng(seed)
    pmf = rng.gamma(0.8, size=d + 1) + 0.05
    params = dict(
        W1=rng.normal(size=(8, S + A)),
        b1=rng.normal(size=8),
        W2=rng.normal(size=(S, 8)) * 0.7,
        b2=rng.normal(size=S),
        G=rng.normal(size=(S, S)),
    )
    s0 = {"h": rng.normal(size=S), "z": rng.normal(size=S)}
    issued = rng.normal(size=(d + T, A))
    return pmf / pmf.sum(), params, s0, issued


def transition(params, xp):
    """``step({"h", "z"}, a)`` and the two merges: the plain mean, or the mean of ``h`` with ``z``
    re-derived from it (Eq. 3)."""

    def step(s, a):
        x = xp.concatenate([s["h"], a])
        h = xp.tanh(params["W2"] @ xp.tanh(params["W1"] @ x + params["b1"]) + params["b2"])
        return {"h": h, "z": xp.tanh(params["G"] @ h)}

    def mean(states, w):
        if xp is np:
            return {k: np.tensordot(w, np.stack([s[k] for s in states]), axes=1) for k in "hz"}
        return weighted_mean(states, w)

    def rebuild(states, w):
        if xp is np:
            h = np.tensordot(w, np.stack([s["h"] for s in states]), axes=1)
        else:
            h = jnp.tensordot(w, states["h"], axes=1)
        return {"h": h, "z": xp.tanh(params["G"] @ h)}

    return step, {"mean": mean, "rebuild": rebuild}


# -- the independent reference -------------------------------------------------------------------


def np_spread(states, probs):
    """The relative spread of ``spread_below`` in float64 over every leaf (h and z)."""
    x = np.stack([np.concatenate([s["h"], s["z"]]) for s in states])
    p = probs / probs.sum()
    mean = p @ x
    return float(p @ ((x - mean) ** 2).sum(axis=1) / max(mean @ mean, 1e-8))


def reference_adaptive(step, merge, s0, issued, pmf, T, K, model, init_age, threshold):
    """Every age path of every block enumerated level by level (float64); at a level that is not
    its block's last, if the spread is at or below ``threshold`` every path's state becomes the
    step's merged state. Returns the outputs, and per such level ``(spread, merged?)``."""
    d = pmf.size - 1
    P = np.asarray(delays.executed_age_transition(pmf), np.float64)
    marg = np.asarray(delays.executed_age_marginal(pmf, "paper"), np.float64)
    if init_age is None:
        law = np.asarray(delays.executed_age_marginal(pmf, "exact"), np.float64)
    else:
        law = np.eye(d + 1)[init_age]
    outs, levels, state = [], [], s0
    for start in range(0, T, K):
        length = min(K, T - start)
        first = law @ P
        paths, probs, states = [()], [1.0], [state]
        for j in range(length):

            def p_age(path, e, j=j, first=first):
                if model == "paper":
                    return marg[e]
                return first[e] if j == 0 else P[path[-1], e]

            new = [
                ((*path, e), p * p_age(path, e), step(s, issued[start + j + d - e]))
                for path, p, s in zip(paths, probs, states, strict=True)
                for e in range(d + 1)
            ]
            paths, probs, states = (list(v) for v in zip(*new, strict=True))
            w = np.array(probs)
            merged = merge(states, w)
            outs.append(merged)
            if j < length - 1:
                spread = np_spread(states, w)
                levels.append((spread, spread <= threshold))
                if spread <= threshold:
                    states = [merged] * len(states)
        state = outs[-1]
        law = law @ np.linalg.matrix_power(P, length)
    return outs, levels


def run(step, merge, s0, issued, pmf, variants, **kw):
    """``expected_latent`` once per dict of keyword arguments in ``variants`` (each overriding
    ``kw``), all in one ``jit`` (one compilation)."""
    return jax.jit(
        lambda s, i, p: [
            dj.expected_latent(step, s, i, p, merge=merge, **{**kw, **v}) for v in variants
        ]
    )(s0, issued, pmf)


# -- 1. a predicate that never holds changes nothing ---------------------------------------------


@pytest.mark.parametrize("model", ["paper", "exact"])
@pytest.mark.parametrize("d, T, K", [(2, 5, 2), (1, 5, 3), (2, 4, 4)])
def test_never_true_adapt_is_bit_identical_to_none(model, d, T, K):
    pmf, params, s0, issued = make_case(10 * d + T + K, d, T)
    step, merges = transition(jax.tree.map(jnp.asarray, params), jnp)
    variants = [dict(adapt=None), dict(adapt=lambda c, p: False)]
    kw = dict(horizon=T, K=K, model=model, init_age=d - 1)
    calls = run(step, merges["rebuild"], s0, issued, pmf, variants, **kw)
    for a, b in zip(jax.tree.leaves(calls[0]), jax.tree.leaves(calls[1]), strict=True):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("model", ["paper", "exact"])
def test_never_true_adapt_is_bit_identical_with_resets_reports_and_inputs(model):
    d, T, K = 2, 6, 3
    rng = np.random.default_rng(5)
    pmf, params, s0, issued = make_case(5, d, T)
    step, merges = transition(jax.tree.map(jnp.asarray, params), jnp)
    xs = jnp.asarray(rng.normal(size=(T, S)), jnp.float32)
    kw = dict(
        inputs=xs,
        resets=jnp.asarray(np.arange(T) == 4),
        reports=jnp.asarray(true_reports(rng, pmf, T, 1, np.arange(T) == 4), jnp.int32),
        reset_state={"h": jnp.asarray(rng.normal(size=S)), "z": jnp.ones(S)},
    )
    step_x = lambda s, a, x: step({"h": s["h"] + x, "z": s["z"]}, a)  # noqa: E731
    merge_x = lambda st_, w, x: merges["mean"](st_, w)  # noqa: E731
    variants = [dict(adapt=None), dict(adapt=lambda c, p: False)]
    kw.update(horizon=T, K=K, model=model, init_age=1)
    calls = run(step_x, merge_x, s0, issued, pmf, variants, **kw)
    for a, b in zip(jax.tree.leaves(calls[0]), jax.tree.leaves(calls[1]), strict=True):
        np.testing.assert_array_equal(a, b)


# -- 2. spread_below against the enumeration -----------------------------------------------------


def pick_middle_threshold(reference):
    """A threshold between two spreads of the never-merging run, at which the adaptive
    reference merges at some levels and not at others, every spread at least 2% from it."""
    spreads = sorted(s for s, _ in reference(0.0)[1])
    mids = [np.sqrt(a * b) for a, b in itertools.pairwise(spreads) if b > 1.05 * a]
    for thr in sorted(mids, key=lambda t: abs(np.log(t / np.median(spreads)))):
        levels = reference(thr)[1]
        flags = [f for _, f in levels]
        if any(flags) and not all(flags) and all(abs(np.log(s / thr)) > 0.02 for s, _ in levels):
            return thr
    raise AssertionError("no threshold splits the levels")


ADAPTIVE_CASES = [  # model, d, T, K, init_age, merge
    ("paper", 1, 6, 3, None, "mean"),
    ("paper", 2, 5, 5, None, "rebuild"),
    ("exact", 2, 6, 3, 1, "rebuild"),
    ("exact", 3, 5, 4, None, "mean"),
]


@pytest.mark.parametrize("model, d, T, K, init_age, merge", ADAPTIVE_CASES)
def test_spread_below_equals_the_adaptive_enumeration(model, d, T, K, init_age, merge):
    with jax.enable_x64(True):
        pmf, params, s0, issued = make_case(100 * d + 10 * T + K, d, T)
        np_step, np_merges = transition(params, np)
        step, merges = transition(jax.tree.map(jnp.asarray, params), jnp)

        def reference(thr):
            return reference_adaptive(
                np_step, np_merges[merge], s0, issued, pmf, T, K, model, init_age, thr
            )

        cases = [(0.0, "none"), (1e30, "all"), (pick_middle_threshold(reference), "some")]
        variants = [dict(adapt=spread_below(thr)) for thr, _ in cases]
        kw = dict(horizon=T, K=K, model=model, init_age=init_age)
        results = run(step, merges[merge], s0, issued, pmf, variants, **kw)
        for (thr, expect), (per_step, last, _) in zip(cases, results, strict=True):
            want, levels = reference(thr)
            flags = [f for _, f in levels]
            assert {"none": not any(flags), "all": all(flags), "some": 0 < sum(flags) < len(flags)}[
                expect
            ], (thr, levels)
            for k in range(T):
                for name in ("h", "z"):
                    np.testing.assert_allclose(
                        per_step[name][k], want[k][name], rtol=1e-10, atol=1e-12
                    )
            np.testing.assert_allclose(last["h"], want[-1]["h"], rtol=1e-10, atol=1e-12)


# -- 3. merging at every level is K = 1 ----------------------------------------------------------


@pytest.mark.parametrize("model", ["exact", "paper"])
def test_always_true_adapt_equals_K_one(model):
    with jax.enable_x64(True):
        d, T = 2, 5
        pmf, params, s0, issued = make_case(31, d, T)
        step, merges = transition(jax.tree.map(jnp.asarray, params), jnp)
        variants = [dict(K=T, adapt=lambda c, p: True), dict(K=1), dict(K=T)]
        kw = dict(horizon=T, model=model, init_age=0)
        got, want, full = run(step, merges["rebuild"], s0, issued, pmf, variants, **kw)
        for name in ("h", "z"):
            np.testing.assert_allclose(got[0][name], want[0][name], rtol=1e-10, atol=1e-12)
            assert np.abs(np.asarray(full[0][name] - want[0][name])).max() > 1e-4  # not vacuous
        np.testing.assert_array_equal(got[2], full[2])  # the branch count is that of K


# -- 4. batched: the predicate per element -------------------------------------------------------


@pytest.mark.parametrize("model", ["paper", "exact"])
def test_batched_adapt_is_per_element(model):
    """The step copies a per-step input ``mode`` into the state and ``adapt`` reads it, so the
    predicate differs per element and per step; resets, reports and inputs as in training."""
    d, T, K, B = 2, 6, 3, 3
    rng = np.random.default_rng(17)
    pmf, params, _, _ = make_case(17, d, T)
    step, _ = transition(jax.tree.map(jnp.asarray, params), jnp)
    modes = np.array([[0, 0, 0, 0, 0, 0], [1, 1, 1, 1, 1, 1], [1, 0, 0, 0, 1, 0]], np.float32)
    inputs = {"u": jnp.asarray(rng.normal(size=(B, T, S)) * 0.3, jnp.float32), "mode": modes}
    state = {"h": jnp.asarray(rng.normal(size=(B, S)), jnp.float32), "m": jnp.zeros(B)}
    state["z"] = jnp.asarray(rng.normal(size=(B, S)), jnp.float32)
    issued = jnp.asarray(rng.normal(size=(B, d + T, A)), jnp.float32)
    resets = jnp.asarray(np.arange(T)[None, :] == np.array([[4], [2], [5]]))
    reports = np.stack([true_reports(rng, pmf, T, 1, r) for r in np.asarray(resets)])
    reports = jnp.asarray(reports, jnp.int32)
    reset_state = {"h": jnp.ones(S), "m": jnp.zeros(()), "z": jnp.zeros(S)}

    def step_x(s, a, x):
        out = step({"h": s["h"] + x["u"], "z": s["z"]}, a)
        return {**out, "m": x["mode"]}

    def merge_x(states, w, x):
        return weighted_mean(states, w)

    def call(s, i, x, r, rep, adapt):
        return dj.expected_latent(
            step_x,
            s,
            i,
            pmf,
            horizon=T,
            K=K,
            model=model,
            merge=merge_x,
            init_age=1,
            inputs=x,
            resets=r,
            reports=rep,
            reset_state=reset_state,
            adapt=adapt,
        )[0]["h"]

    adapt = lambda c, p: c["m"][0] > 0.5  # noqa: E731
    args = (state, issued, inputs, resets, reports)
    batched, plain = jax.jit(lambda *a: (call(*a, adapt), call(*a, None)))(*args)
    one = jax.jit(lambda *a: call(*a, adapt))
    for b in range(B):
        np.testing.assert_allclose(
            batched[b], one(*jax.tree.map(lambda v, b=b: v[b], args)), rtol=1e-6, atol=1e-6
        )
    np.testing.assert_allclose(batched[0], plain[0], rtol=1e-6, atol=1e-6)  # mode 0: no merge
    for b in (1, 2):  # a merge changes the later steps of its block
        assert np.abs(np.asarray(batched[b] - plain[b])).max() > 1e-3


# -- 5. errors ---------------------------------------------------------------------------------


def test_adapt_errors_are_clear():
    pmf, params, s0, issued = make_case(3, 1, 3)
    step, _ = transition(jax.tree.map(jnp.asarray, params), jnp)
    kw = dict(horizon=3, K=2)
    with pytest.raises(ValueError, match=r"collapsed.*merges every step"):
        dj.expected_latent(step, s0, issued, pmf, model="collapsed", adapt=spread_below(1.0), **kw)
    for bad in (-1e-3, float("nan"), "0.1"):
        with pytest.raises(ValueError, match="threshold must be a number >= 0"):
            spread_below(bad)
    with pytest.raises(ValueError, match="bool scalar"):
        dj.expected_latent(step, s0, issued, pmf, adapt=lambda c, p: c["h"][:, 0] > 0, **kw)
