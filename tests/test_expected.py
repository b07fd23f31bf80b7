"""expected_latent against a float64 numpy enumeration of every execution path."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import delayjax as dj
from delayjax import delays
from delayjax.expected import branch_probabilities
from tests.reports import age_chain as np_transition
from tests.reports import true_reports

S, A = 3, 2  # state and action sizes of the test transitions


# -- independent numpy references ----------------------------------------------------------------


def np_paper_marginal(pmf):
    raw = np.array([pmf[i] * np.prod(1 - pmf[:i]) for i in range(pmf.size)])
    return raw / raw.sum()


def np_stationary(pmf):
    F = np.cumsum(pmf)
    return np.array([F[i] * np.prod(1 - F[:i]) for i in range(pmf.size)])


def np_mean(states, weights):
    return {k: np.tensordot(weights, np.stack([s[k] for s in states]), axes=1) for k in states[0]}


def reference_tree(step, s0, issued, pmf, T, K, model, init_age, merge):
    """Every age path of every merge block enumerated, rolled out and averaged."""
    d = pmf.size - 1
    P, marg = np_transition(pmf), np_paper_marginal(pmf)
    before = np_stationary(pmf) if init_age is None else np.eye(d + 1)[init_age]
    outs, state = [], s0
    for start in range(0, T, K):
        length = min(K, T - start)
        first = before @ P
        for j in range(length):
            states, probs = [], []
            for path in itertools.product(range(d + 1), repeat=j + 1):
                if model == "paper":
                    p = np.prod(marg[list(path)])
                else:
                    p = first[path[0]] * np.prod([P[a, b] for a, b in itertools.pairwise(path)])
                s = state
                for i, e in enumerate(path):
                    s = step(s, issued[start + i + d - e])
                states.append(s)
                probs.append(p)
            outs.append(merge(states, np.array(probs)))
        state = outs[-1]
        before = before @ np.linalg.matrix_power(P, length)
    return outs


def reference_collapsed(step, s0, issued, pmf, T, init_age, merge):
    """One branch per age: E[s_k | e_k = b] from the joint of (e_{k-1}, e_k), step by step."""
    d = pmf.size - 1
    P = np_transition(pmf)
    q = (np_stationary(pmf) if init_age is None else np.eye(d + 1)[init_age]) @ P
    branches = [step(s0, issued[d - b]) for b in range(d + 1)]
    outs = [merge(branches, q)]
    for k in range(1, T):
        joint = q[:, None] * P  # [a, b]
        new = []
        for b in range(d + 1):
            cands = [step(branches[a], issued[k + d - b]) for a in range(d + 1)]
            w = (
                joint[:, b] / joint[:, b].sum()
                if joint[:, b].sum() > 0
                else np.ones(d + 1) / (d + 1)
            )
            new.append(merge(cands, w))
        branches, q = new, joint.sum(axis=0)
        outs.append(merge(branches, q))
    return outs


# -- transitions: the same maths in numpy and in JAX ------------------------------------------


def make_params(rng, kind):
    if kind == "linear":
        return dict(
            A=rng.normal(size=(S, S)) * 0.5, B=rng.normal(size=(S, A)), c=rng.normal(size=S)
        )
    return dict(
        W1=rng.normal(size=(8, S + A)),
        b1=rng.normal(size=8),
        W2=rng.normal(size=(S, 8)) * 0.7,
        b2=rng.normal(size=S),
        G=rng.normal(size=(S, S)),
    )


def transition(params, kind, xp):
    """``step({"h", "z"}, a)``: ``h`` is deterministic, ``z = tanh(G h)`` is re-derived from it."""

    def step(s, a):
        if kind == "linear":
            h = params["A"] @ s["h"] + params["B"] @ a + params["c"]
            return {"h": h, "z": h * 2.0}
        x = xp.concatenate([s["h"], a])
        h = xp.tanh(params["W2"] @ xp.tanh(params["W1"] @ x + params["b1"]) + params["b2"])
        return {"h": h, "z": xp.tanh(params["G"] @ h)}

    def merge(states, weights):  # Eq. 2-3: average h, re-derive z from the merged h
        if xp is np:
            h = np.tensordot(weights, np.stack([s["h"] for s in states]), axes=1)
        else:
            h = jnp.tensordot(weights, states["h"], axes=1)
        return {"h": h, "z": h * 2.0 if kind == "linear" else xp.tanh(params["G"] @ h)}

    return step, merge


def setup(seed, d, T, kind):
    rng = np.random.default_rng(seed)
    pmf = rng.gamma(0.8, size=d + 1)
    pmf = pmf / pmf.sum()
    params = make_params(rng, kind)
    s0 = {"h": rng.normal(size=S), "z": rng.normal(size=S)}
    issued = rng.normal(size=(d + T, A))
    return pmf, params, s0, issued


# K dividing T (4/2), not dividing it (4/3, 5/2, 5/3), K = T (full tree), K > T, K = 1.
CASES = [
    (d, T, K)
    for d in (1, 2, 3)
    for T, K in [(1, 1), (4, 1), (4, 2), (4, 3), (5, 2), (5, 3), (5, 5), (4, 6)]
]
MODEL_AGE = [("paper", None), ("exact", None), ("exact", "known")]  # paper ignores init_age


@pytest.mark.parametrize("kind", ["linear", "tanh_mlp"])
@pytest.mark.parametrize("model, init_age", MODEL_AGE)
@pytest.mark.parametrize("d, T, K", CASES)
def test_tree_models_equal_enumeration(kind, model, d, T, K, init_age):
    with jax.enable_x64(True):
        pmf, params, s0, issued = setup(d * 100 + T * 10 + K, d, T, kind)
        age = None if init_age is None else d - 1
        np_step, np_merge = transition(params, kind, np)
        want = reference_tree(np_step, s0, issued, pmf, T, K, model, age, np_merge)
        jparams = jax.tree.map(jnp.asarray, params)
        step, merge = transition(jparams, kind, jnp)
        per_step, last, counts = jax.jit(
            lambda s, i, p: dj.expected_latent(
                step, s, i, p, horizon=T, K=K, model=model, merge=merge, init_age=age
            )
        )(s0, issued, pmf)
        assert per_step["h"].dtype == jnp.float64
        for k in range(T):
            for name in ("h", "z"):
                np.testing.assert_allclose(per_step[name][k], want[k][name], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(last["h"], want[-1]["h"], rtol=1e-10, atol=1e-12)
        assert counts.shape == (T,)


@pytest.mark.parametrize("kind", ["linear", "tanh_mlp"])
@pytest.mark.parametrize("d", [1, 2, 3])
@pytest.mark.parametrize("T", [1, 3, 5])
@pytest.mark.parametrize("init_age", [None, 0])
def test_collapsed_equals_its_reference(kind, d, T, init_age):
    with jax.enable_x64(True):
        pmf, params, s0, issued = setup(7 + d + T, d, T, kind)
        np_step, np_merge = transition(params, kind, np)
        want = reference_collapsed(np_step, s0, issued, pmf, T, init_age, np_merge)
        step, merge = transition(jax.tree.map(jnp.asarray, params), kind, jnp)
        per_step, _, counts = dj.expected_latent(
            step, s0, issued, pmf, horizon=T, K=1, model="collapsed", merge=merge, init_age=init_age
        )
        for k in range(T):
            np.testing.assert_allclose(per_step["h"][k], want[k]["h"], rtol=1e-10, atol=1e-12)
        np.testing.assert_array_equal(counts, np.full(T, d + 1))


@pytest.mark.parametrize("d, T", [(1, 5), (2, 4), (3, 4)])
def test_linear_transition_collapsed_and_exact_are_the_exact_expectation(d, T):
    """Exact expectation = exact model, full tree; collapsed and merged exact match it if linear."""
    with jax.enable_x64(True):
        pmf, params, s0, issued = setup(d, d, T, "linear")
        np_step, np_merge = transition(params, "linear", np)
        truth = reference_tree(np_step, s0, issued, pmf, T, T, "exact", None, np_merge)
        step, merge = transition(jax.tree.map(jnp.asarray, params), "linear", jnp)
        for model, K in [("collapsed", 1), ("exact", T)]:
            per_step, _, _ = dj.expected_latent(
                step, s0, issued, pmf, horizon=T, K=K, model=model, merge=merge
            )
            for k in range(T):
                np.testing.assert_allclose(per_step["h"][k], truth[k]["h"], rtol=1e-10)


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
@pytest.mark.parametrize("K", [1, 2, 4])
def test_zero_delays_are_the_plain_rollout(model, K):
    """No approximation is left: equal to the rollout of issued[k + dmax] up to float64 rounding
    (XLA may contract or vectorise the same maths differently in the batched and plain graphs)."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        d, T = 3, 5
        params = jax.tree.map(jnp.asarray, make_params(rng, "tanh_mlp"))
        step, _ = transition(params, "tanh_mlp", jnp)
        s0 = {"h": jnp.asarray(rng.normal(size=S)), "z": jnp.ones(S)}
        issued = jnp.asarray(rng.normal(size=(d + T, A)))
        per_step, last, _ = dj.expected_latent(
            step, s0, issued, delays.constant(0, d), horizon=T, K=K, model=model
        )
        s = s0
        for k in range(T):
            s = step(s, issued[k + d])
            np.testing.assert_allclose(per_step["h"][k], s["h"], rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(last["z"], s["z"], rtol=1e-14, atol=1e-15)


@settings(max_examples=20, deadline=None)
@given(
    st.integers(1, 4),
    st.integers(1, 6),
    st.integers(1, 6),
    st.sampled_from(["paper", "exact"]),
    st.one_of(st.none(), st.integers(0, 4)),
    st.integers(0, 2**31 - 1),
)
def test_branch_mass_sums_to_one_at_every_step(d, T, K, model, init_age, seed):
    pmf = np.random.default_rng(seed).dirichlet(np.full(d + 1, 0.5))
    plan = dj.expected_latent_plan(d, horizon=T, K=K, model=model)
    age = None if init_age is None else min(init_age, d)
    probs = branch_probabilities(jnp.asarray(pmf, jnp.float32), plan, age)
    assert [p.shape[0] for p in probs] == plan.branch_counts.tolist()
    for p in probs:
        np.testing.assert_allclose(float(p.sum()), 1.0, rtol=1e-5)
        assert float(p.min()) >= 0


def test_batched_equals_per_element_with_per_element_init_age():
    rng = np.random.default_rng(4)
    d, T, B = 2, 4, 3
    params = jax.tree.map(jnp.asarray, make_params(rng, "tanh_mlp"))
    step, merge = transition(params, "tanh_mlp", jnp)
    s0 = {
        "h": jnp.asarray(rng.normal(size=(B, S)), jnp.float32),
        "z": jnp.asarray(rng.normal(size=(B, S)), jnp.float32),
    }
    issued = jnp.asarray(rng.normal(size=(B, d + T, A)), jnp.float32)
    ages = jnp.array([0, 2, 1])
    pmf = delays.uniform(d)
    for model in ("paper", "exact", "collapsed"):
        per_step, last, _ = jax.jit(
            lambda s, i, a, m=model: dj.expected_latent(
                step, s, i, pmf, horizon=T, K=2, model=m, merge=merge, init_age=a
            )
        )(s0, issued, ages)
        assert per_step["h"].shape == (B, T, S) and last["h"].shape == (B, S)
        for b in range(B):
            one, _, _ = dj.expected_latent(
                step,
                jax.tree.map(lambda x, b=b: x[b], s0),
                issued[b],
                pmf,
                horizon=T,
                K=2,
                model=model,
                merge=merge,
                init_age=int(ages[b]),
            )
            np.testing.assert_allclose(per_step["h"][b], one["h"], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
def test_gradients_match_finite_differences(model):
    with jax.enable_x64(True):
        d, T = 2, 4
        pmf, params, s0, issued = setup(11, d, T, "tanh_mlp")
        params = jax.tree.map(jnp.asarray, params)
        probe = np.random.default_rng(5).normal(size=(T, S))

        def loss(p):
            step, merge = transition(p, "tanh_mlp", jnp)
            per_step, _, _ = dj.expected_latent(
                step, s0, issued, pmf, horizon=T, K=2, model=model, merge=merge, init_age=1
            )
            return jnp.sum(per_step["h"] * probe) + jnp.sum(per_step["z"] ** 2)

        grads = jax.jit(jax.grad(loss))(params)
        loss = jax.jit(loss)
        rng = np.random.default_rng(6)
        for name in ("W1", "b2", "G"):
            for _ in range(3):
                idx = tuple(rng.integers(0, n) for n in params[name].shape)
                eps = 1e-6
                up = jax.tree.map(lambda x: x, params)
                up[name] = params[name].at[idx].add(eps)
                down = dict(params)
                down[name] = params[name].at[idx].add(-eps)
                fd = (loss(up) - loss(down)) / (2 * eps)
                np.testing.assert_allclose(grads[name][idx], fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
@pytest.mark.parametrize("with_resets", [False, True])
def test_remat_keeps_values_and_gradients(model, with_resets):
    """``remat=True`` recomputes blocks in the backward pass: the same outputs and gradients
    (float64), on the static tree, the shifted tree of resets and reports, and ``collapsed``."""
    with jax.enable_x64(True):
        d, T = 2, 5
        pmf, params, s0, issued = setup(17, d, T, "tanh_mlp")
        params = jax.tree.map(jnp.asarray, params)
        rng = np.random.default_rng(18)
        probe = rng.normal(size=(T, S))
        extra = {}
        if with_resets:
            extra = dict(
                resets=jnp.asarray([False, False, True, False, False]),
                reports=jnp.asarray([-1, 1, -1, 0, -1], jnp.int32),
            )

        def loss(p, remat):
            step, merge = transition(p, "tanh_mlp", jnp)
            per_step, _, _ = dj.expected_latent(
                step, s0, issued, pmf, horizon=T, K=2, model=model, merge=merge, init_age=1,
                remat=remat, **extra,
            )  # fmt: skip
            return jnp.sum(per_step["h"] * probe) + jnp.sum(per_step["z"] ** 2)

        plain = jax.jit(jax.value_and_grad(lambda p: loss(p, False)))(params)
        remat = jax.jit(jax.value_and_grad(lambda p: loss(p, True)))(params)
        np.testing.assert_allclose(remat[0], plain[0], rtol=1e-12)
        for name in params:
            assert np.abs(np.asarray(plain[1][name])).max() > 1e-6  # the probe reaches it
            np.testing.assert_allclose(remat[1][name], plain[1][name], rtol=1e-10, atol=1e-12)


def test_remat_lifts_the_gradient_memory_check_to_the_forward_one():
    pmf = np.full(5, 0.2)
    s0 = {"h": jnp.ones((4, 64))}
    issued = jnp.zeros((4, 4 + 8, 2))
    kw = dict(horizon=8, K=4, model="exact", memory_limit=800_000)  # 1.26 MB kept, 0.52 MB alive
    with pytest.raises(ValueError, match="kept for the gradient"):
        dj.expected_latent(lambda s, a: s, s0, issued, pmf, **kw)
    dj.expected_latent(lambda s, a: s, s0, issued, pmf, remat=True, **kw)
    with pytest.raises(ValueError, match="remat must be True or False"):
        dj.expected_latent(lambda s, a: s, s0, issued, pmf, remat="yes", **kw)


def test_memory_limit_fails_early_with_the_count_and_a_smaller_K():
    step = lambda s, a: s + a.sum()  # noqa: E731
    state = jnp.zeros((1024, 512))
    issued = jnp.zeros((1024, 8 + 16, 6))
    with pytest.raises(ValueError, match=r"531441 branches.*K=\d fits"):
        dj.expected_latent(step, state, issued, delays.uniform(8), horizon=16, K=6, model="paper")


def _small_call(**overrides) -> dict:
    """Keyword arguments of a small valid ``expected_latent`` call (dmax_a 2, horizon 4)."""
    args = dict(
        step=lambda s, a: s + a[0],
        state=jnp.zeros(3),
        issued=jnp.ones((6, 2)),
        pmf=delays.uniform(2),
        horizon=4,
        K=2,
        model="exact",
    )
    return {**args, **overrides}


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(K=0), "K must be a positive integer"),
        (dict(horizon=0), "horizon must be a positive integer"),
        (dict(model="sampled"), "valid choices: paper, exact, collapsed"),
        (dict(issued=jnp.zeros((3, 2))), r"issued must be \[dmax_a \+ horizon, A\] = \[6, A\]"),
        (dict(state=jnp.zeros((4, 3)), issued=jnp.zeros((5, 6, 2))), "needs state leaves"),
    ],
)
def test_bad_arguments_are_clear_errors(kwargs, message):
    args = _small_call(**{"step": lambda s, a: s, "issued": jnp.zeros((6, 2)), **kwargs})
    with pytest.raises(ValueError, match=message):
        dj.expected_latent(**args)


def test_exact_expands_fewer_nodes_than_paper():
    for d, K in [(2, 4), (4, 4), (8, 3)]:
        paper = dj.expected_latent_plan(d, horizon=K, K=K, model="paper")
        exact = dj.expected_latent_plan(d, horizon=K, K=K, model="exact")
        assert exact.total_nodes < paper.total_nodes
        assert paper.branch_counts.tolist() == [(d + 1) ** (j + 1) for j in range(K)]
        assert exact.branch_counts[-1] == delays.reachable_age_paths(d, K).shape[0]


def test_init_age_is_checked_when_concrete():
    args = _small_call()
    for bad, message in [
        (3, r"in 0..2"),
        (-1, r"in 0..2"),
        (1.0, "integer"),
        (jnp.array([0, 1]), r"shape \(\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            dj.expected_latent(**args, init_age=bad)
    with pytest.raises(ValueError, match="sums to"):
        dj.expected_latent(**{**args, "pmf": jnp.array([0.5, 0.2, 0.2])})


def test_a_state_with_a_prng_key_leaf_is_carried():
    """An environment state holds a typed PRNG key (e.g. ``DMCState.key``): the memory check
    counts its raw bytes and the merge keeps the most probable branch's key."""
    key = jax.random.key(5)
    state = {"h": jnp.asarray([0.3, -0.2]), "key": key}
    step = lambda s, a: {"h": jnp.tanh(s["h"] + a.sum()), "key": s["key"]}  # noqa: E731
    issued = jnp.asarray(np.random.default_rng(1).normal(size=(2 + 3, 1)), jnp.float32)
    out, last, _ = dj.expected_latent(step, state, issued, delays.uniform(2), horizon=3, K=2)
    plain = lambda h, a: step({"h": h, "key": key}, a)["h"]  # noqa: E731
    want, _, _ = dj.expected_latent(plain, state["h"], issued, delays.uniform(2), horizon=3, K=2)
    np.testing.assert_allclose(out["h"], want, rtol=1e-6)
    assert (jax.random.key_data(last["key"]) == jax.random.key_data(key)).all()


def test_integer_leaves_take_the_most_probable_branch():
    def step(s, a):
        return {"h": s["h"] + a[0], "n": s["n"] + 1}

    state = {"h": jnp.zeros(2), "n": jnp.asarray(5, jnp.int32)}
    pmf = delays.from_pmf([0.7, 0.2, 0.1])
    per_step, last, _ = dj.expected_latent(
        step, state, jnp.ones((2 + 3, 2)), pmf, horizon=3, K=3, model="exact"
    )
    np.testing.assert_array_equal(per_step["n"], [6, 7, 8])
    assert last["n"].dtype == jnp.int32


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
def test_x64_enabled_keeps_float32_inputs_float32(model):
    with jax.enable_x64(True):
        state = jnp.ones(3, jnp.float32)
        issued = jnp.ones((2 + 4, 2), jnp.float32)
        pmf = jnp.asarray([0.6, 0.4, 0.0], jnp.float32)  # a zero-mass age for collapsed

        def merge(states, weights):  # a merge that does not cast its weights
            return jnp.tensordot(weights, states, axes=1)

        per_step, _, _ = jax.jit(
            lambda s: dj.expected_latent(
                lambda x, a: jnp.tanh(x + a.sum()),
                s,
                issued,
                pmf,
                horizon=4,
                K=2,
                model=model,
                merge=merge,
            )
        )(state)
        assert per_step.dtype == jnp.float32


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
def test_gradient_with_respect_to_the_pmf_matches_finite_differences(model):
    """Also with an exact zero in the last delay, where the CDF is corrected."""
    with jax.enable_x64(True):
        rng = np.random.default_rng(3)
        w = jnp.asarray(rng.normal(size=(3, 3)))
        issued = jnp.asarray(rng.normal(size=(3 + 4, 3)))
        s0 = jnp.asarray(rng.normal(size=3))

        def loss(pmf):
            per_step, _, _ = dj.expected_latent(
                lambda x, a: jnp.tanh(w @ x + a),
                s0,
                issued,
                pmf,
                horizon=4,
                K=2,
                model=model,
                init_age=2,
            )
            return jnp.sum(per_step**2)

        pmf = jnp.asarray([0.3, 0.45, 0.25, 0.0])
        grad = jax.grad(loss)(pmf)
        direction = jnp.asarray([0.2, -0.3, 0.1, 0.0])  # stays on the simplex, keeps the zero
        eps = 1e-6
        fd = (loss(pmf + eps * direction) - loss(pmf - eps * direction)) / (2 * eps)
        np.testing.assert_allclose(jnp.dot(grad, direction), fd, rtol=1e-6, atol=1e-9)


def test_the_default_execution_model_is_exact_as_in_the_agent_and_the_cli():
    from experiments import flags

    rng = np.random.default_rng(21)
    w = jnp.asarray(rng.normal(size=(3, 3)) * 0.6, jnp.float32)
    issued = jnp.asarray(rng.normal(size=(4 + 5, 3)), jnp.float32)
    s0 = jnp.asarray(rng.normal(size=3), jnp.float32)
    pmf = delays.uniform(4)
    run = lambda **kw: dj.expected_latent(  # noqa: E731
        lambda x, a: jnp.tanh(w @ x + a), s0, issued, pmf, horizon=5, K=2, init_age=1, **kw
    )[0]
    np.testing.assert_array_equal(run(), run(model="exact"))
    assert np.abs(np.asarray(run()) - np.asarray(run(model="paper"))).max() > 1e-4
    assert flags.build_parser().get_default("execution_model") == "exact"
    import dataclasses

    from delayjax.dreamer.delayed import DelayedDreamer

    fields = {f.name: f.default for f in dataclasses.fields(DelayedDreamer)}
    assert fields["model"] == "exact"


# -- resets, known reports and per-step inputs ---------------------------------------------------


def block_starts(T, K, resets):
    """The documented schedule: blocks of min(K, T) aligned to the first reset; every later
    reset starts a block early."""
    n = min(K, T)
    if not resets.any():
        return sorted(set(range(0, T, n)))
    f = int(np.argmax(resets))
    grid = {p for p in range(T) if (p - f) % n == 0}
    return sorted({0} | grid | {int(r) for r in np.flatnonzero(resets)})


def reference_events(
    step, merge, s0, issued, pmf, T, K, model, init_age, xs, resets, reports, s_reset
):
    """Trees with resets and reports, every path of every block enumerated (float64): a path's
    probability is the model's times the indicator that it agrees with every known report
    ``e_{k-1}`` of its block, renormalised per level (a zero total is a contradiction)."""
    d = pmf.size - 1
    P, marg = np_transition(pmf), np_paper_marginal(pmf)
    law = np_stationary(pmf) if init_age is None else np.eye(d + 1)[init_age]
    starts = [*block_starts(T, K, resets), T]
    outs, state, last_reset = [], s0, None
    for s, e in itertools.pairwise(starts):
        before = marg if model == "paper" else law
        if not resets[s] and reports[s] >= 0 and before[reports[s]] <= 0:
            raise ValueError(f"report at step {s} contradicts every path")
        if resets[s]:
            first, state = np.eye(d + 1)[0], s_reset
        elif model == "paper":
            first = marg
        else:
            first = (np.eye(d + 1)[reports[s]] if reports[s] >= 0 else law) @ P
        if resets[s]:
            last_reset = s
        for j in range(e - s):
            states, probs, ends = [], [], []
            for path in itertools.product(range(d + 1), repeat=j + 1):
                p = first[path[0]]
                for i, (a, b) in enumerate(itertools.pairwise(path)):
                    p *= marg[b] if model == "paper" else P[a, b]
                    if reports[s + i + 1] >= 0 and a != reports[s + i + 1]:
                        p = 0.0
                x = state
                for i, age in enumerate(path):
                    k = s + i
                    act = issued[k + d - age]
                    if last_reset is not None and k - age <= last_reset:
                        act = np.zeros_like(act)
                    x = step(x, act, xs[k])
                states.append(x)
                probs.append(p)
                ends.append(path[-1])
            probs = np.array(probs)
            if probs.sum() <= 0:
                raise ValueError(f"report at step {s + j} contradicts every path")
            probs = probs / probs.sum()
            outs.append(merge(states, probs, xs[s + j]))
        law = np.zeros(d + 1)
        np.add.at(law, np.array(ends), probs)
        state = outs[-1]
    return outs


def event_transition(params):
    """``step(s, a, x)`` and ``merge(states, w, x)`` that use their per-step input ``x``."""

    def step(s, a, x, xp=jnp):
        h = xp.tanh(
            params["W2"] @ xp.tanh(params["W1"] @ xp.concatenate([s["h"], a]) + params["b1"]) + x
        )
        return {"h": h}

    def merge(states, w, x, xp=jnp):
        if xp is np:
            h = np.tensordot(w, np.stack([s["h"] for s in states]), axes=1)
        else:
            h = jnp.tensordot(w, states["h"], axes=1)
        return {"h": h}

    return step, merge


def event_case(seed, d, T, n_resets):
    rng = np.random.default_rng(seed)
    pmf, params, s0, issued = setup(seed, d, T, "tanh_mlp")
    xs = rng.normal(size=(T, S)) * 0.3
    resets = np.zeros(T, bool)
    resets[rng.choice(T, size=n_resets, replace=False)] = True
    reports = true_reports(rng, pmf, T, 1, resets)
    s_reset = {"h": rng.normal(size=S)}
    return pmf, params, {"h": s0["h"]}, issued, xs, resets, reports, s_reset


EVENT_CASES = [(1, 5, 2, 1), (2, 6, 3, 1), (2, 7, 2, 2), (3, 5, 4, 2), (2, 4, 4, 1), (2, 6, 1, 2)]


@pytest.mark.parametrize("model", ["paper", "exact"])
@pytest.mark.parametrize("d, T, K, n_resets", EVENT_CASES)
def test_resets_reports_and_inputs_equal_enumeration(model, d, T, K, n_resets):
    with jax.enable_x64(True):
        pmf, params, s0, issued, xs, resets, reports, s_reset = event_case(
            d * 10 + T + K, d, T, n_resets
        )
        step, merge = event_transition(jax.tree.map(jnp.asarray, params))
        np_step = lambda s, a, x: step(s, a, x, xp=np)  # noqa: E731
        np_merge = lambda st_, w, x: merge(st_, w, x, xp=np)  # noqa: E731
        want = reference_events(
            np_step, np_merge, s0, issued, pmf, T, K, model, 1, xs, resets, reports, s_reset
        )
        per_step, last, _ = jax.jit(
            lambda s, i, p, x, r, rep: dj.expected_latent(
                step,
                s,
                i,
                p,
                horizon=T,
                K=K,
                model=model,
                merge=merge,
                init_age=1,
                inputs=x,
                resets=r,
                reports=rep,
                reset_state=s_reset,
            )
        )(s0, issued, pmf, xs, resets, reports)
        for k in range(T):
            np.testing.assert_allclose(per_step["h"][k], want[k]["h"], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(last["h"], want[-1]["h"], rtol=1e-10, atol=1e-12)


def reference_collapsed_events(
    step, merge, s0, issued, pmf, T, K, init_age, xs, resets, reports, s_reset
):
    d = pmf.size - 1
    P = np_transition(pmf)
    q = np_stationary(pmf) if init_age is None else np.eye(d + 1)[init_age]
    branches, merged, since, last_reset, outs = [s0] * (d + 1), s0, 0, None, []
    for k in range(T):
        if reports[k] >= 0 and not resets[k] and q[reports[k]] <= 0:
            raise ValueError(f"report at step {k} contradicts every path")
        if k == 0 or resets[k] or (reports[k] >= 0 and since >= K):
            source = s_reset if resets[k] else (s0 if k == 0 else merged)
            branches = [source] * (d + 1)
            since = 0
        if reports[k] >= 0:  # the age law given the report, at every step
            q = np.eye(d + 1)[reports[k]]
        if resets[k]:
            last_reset = k
        joint = q[:, None] * P
        new = []
        for b in range(d + 1):
            act = issued[k + d - b]
            if last_reset is not None and k - b <= last_reset:
                act = np.zeros_like(act)
            cands = [step(branches[a], act, xs[k]) for a in range(d + 1)]
            w = (
                joint[:, b] / joint[:, b].sum()
                if joint[:, b].sum() > 0
                else np.ones(d + 1) / (d + 1)
            )
            new.append(merge(cands, w, xs[k]))
        branches = new
        q = np.eye(d + 1)[0] if resets[k] else joint.sum(axis=0)
        merged = merge(branches, q, xs[k])
        outs.append(merged)
        since += 1
    return outs


@pytest.mark.parametrize("d, T, K, n_resets", EVENT_CASES)
def test_collapsed_with_resets_and_reports_equals_its_reference(d, T, K, n_resets):
    with jax.enable_x64(True):
        pmf, params, s0, issued, xs, resets, reports, s_reset = event_case(
            d + T * K, d, T, n_resets
        )
        step, merge = event_transition(jax.tree.map(jnp.asarray, params))
        want = reference_collapsed_events(
            lambda s, a, x: step(s, a, x, xp=np),
            lambda st_, w, x: merge(st_, w, x, xp=np),
            s0,
            issued,
            pmf,
            T,
            K,
            None,
            xs,
            resets,
            reports,
            s_reset,
        )
        per_step, _, _ = dj.expected_latent(
            step,
            s0,
            issued,
            pmf,
            horizon=T,
            K=K,
            model="collapsed",
            merge=merge,
            inputs=xs,
            resets=resets,
            reports=reports,
            reset_state=s_reset,
        )
        for k in range(T):
            np.testing.assert_allclose(per_step["h"][k], want[k]["h"], rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
def test_a_report_at_a_reset_belongs_to_the_old_episode(model):
    """At an episode start the age law restarts at 0 whatever the report (the old episode's
    last age) says: the next report, ``e = 0``, agrees with it, and the steps after it follow
    the restarted law."""
    d, T, K, r = 3, 7, 4, 2
    with jax.enable_x64(True):
        pmf, params, s0, issued, xs, _, _, s_reset = event_case(77, d, T, 0)
        resets = np.arange(T) == r
        reports = np.array([-1, 2, 3, 0, -1, -1, 1])  # e_1 = 3 before the start, e_2 = 0 at it
        step, merge = event_transition(jax.tree.map(jnp.asarray, params))
        np_step = lambda s, a, x: step(s, a, x, xp=np)  # noqa: E731
        np_merge = lambda st_, w, x: merge(st_, w, x, xp=np)  # noqa: E731
        args = (np_step, np_merge, s0, issued, pmf, T, K)
        if model == "collapsed":
            want = reference_collapsed_events(*args, None, xs, resets, reports, s_reset)
        else:
            want = reference_events(*args, model, None, xs, resets, reports, s_reset)
        got, _, _ = dj.expected_latent(
            step, s0, issued, pmf, horizon=T, K=K, model=model, merge=merge, inputs=xs,
            resets=resets, reports=jnp.asarray(reports, jnp.int32), reset_state=s_reset,
        )  # fmt: skip
        for k in range(T):
            np.testing.assert_allclose(got["h"][k], want[k]["h"], rtol=1e-10, atol=1e-12)


def reference_reported_path(step, merge, s0, issued, pmf, T, K, reports, xs):
    """``exact`` with every report known, in closed form: inside a block the path up to ``t - 1``
    is the reported one, so step ``t`` averages one uncertain age, ``P[e_{t-1}, ·]``, over the
    reported path's state; a block starts from the previous step's merged state."""
    d = pmf.size - 1
    P = np_transition(pmf)
    outs, merged, path_state = [], s0, s0
    for t in range(T):
        parent = merged if t % K == 0 else path_state
        kids = [step(parent, issued[t + d - b], xs[t]) for b in range(d + 1)]
        outs.append(merge(kids, P[reports[t]], xs[t]))
        merged = outs[-1]
        if t + 1 < T:  # the next report is e_t: the path's state at t
            path_state = kids[reports[t + 1]]
    return outs


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
@pytest.mark.parametrize("K", [2, 4])
@pytest.mark.parametrize("seed", [0, 1])
def test_reports_at_every_step_condition_every_level(model, K, seed):
    """Issue 39: a report known at every step conditions every level of a block, not only its
    first. Float64 enumeration of every path (``paper``, ``exact``), the collapsed reference,
    and for ``exact``/``collapsed`` the closed form of :func:`reference_reported_path`; K > 1
    then differs from K = 1 (it uses the report at ``t`` to pick the branch of ``t - 1``)."""
    d, T = 2, 7
    with jax.enable_x64(True):
        pmf, params, s0, issued, xs, _, _, s_reset = event_case(40 + seed, d, T, 0)
        rng = np.random.default_rng(seed)
        resets = np.zeros(T, bool)
        reports = true_reports(rng, pmf, T, None, resets, share=1.0)
        step, merge = event_transition(jax.tree.map(jnp.asarray, params))
        np_step = lambda s, a, x: step(s, a, x, xp=np)  # noqa: E731
        np_merge = lambda st_, w, x: merge(st_, w, x, xp=np)  # noqa: E731
        if model == "collapsed":
            want = reference_collapsed_events(
                np_step, np_merge, s0, issued, pmf, T, K, None, xs, resets, reports, s_reset
            )
        else:
            want = reference_events(
                np_step, np_merge, s0, issued, pmf, T, K, model, None, xs, resets, reports, s_reset
            )
        if model != "paper":
            closed = reference_reported_path(np_step, np_merge, s0, issued, pmf, T, K, reports, xs)
            for k in range(T):
                np.testing.assert_allclose(want[k]["h"], closed[k]["h"], rtol=1e-10, atol=1e-12)

        def run(k_merge):
            return jax.jit(
                lambda s, i, p, x, rep: dj.expected_latent(
                    step, s, i, p, horizon=T, K=k_merge, model=model, merge=merge, inputs=x,
                    reports=rep,
                )[0]
            )(s0, issued, pmf, xs, jnp.asarray(reports, jnp.int32))  # fmt: skip

        got, one = run(K), run(1)
        for k in range(T):
            np.testing.assert_allclose(got["h"][k], want[k]["h"], rtol=1e-10, atol=1e-12)
        inner = [t for t in range(T) if t % K]  # steps where K > 1 keeps the reported branch
        assert all(not np.allclose(got["h"][t], one["h"][t], atol=1e-6) for t in inner)


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
def test_a_report_that_contradicts_every_path_is_an_error(model):
    """An impossible report raises with its step named, eagerly and under ``jit``; no NaN."""
    d, T = 3, 5
    pmf = np.array([0.4, 0.0, 0.3, 0.3])  # paper: age 1 has probability zero
    # exact/collapsed: e_{-1} = 0, so e_1 <= 2 and a report e_1 = 3 (at step 2) is impossible
    reports = np.array([-1, -1, 1 if model == "paper" else 3, -1, -1], np.int32)
    step = lambda s, a: jnp.tanh(s + a.sum())  # noqa: E731
    issued = jnp.asarray(np.random.default_rng(0).normal(size=(d + T, 2)), jnp.float32)
    kw = dict(horizon=T, K=4, model=model, init_age=0)
    call = lambda rep: dj.expected_latent(step, jnp.ones(2), issued, pmf, reports=rep, **kw)[0]  # noqa: E731
    with pytest.raises(ValueError, match=r"report at step 2 .* contradicts every execution path"):
        call(jnp.asarray(reports))
    with pytest.raises(Exception, match="contradicts every execution path"):
        jax.block_until_ready(jax.jit(call)(jnp.asarray(reports)))
    fine = np.array([-1, -1, 0 if model == "paper" else 2, -1, -1], np.int32)
    assert np.isfinite(np.asarray(jax.jit(call)(jnp.asarray(fine)))).all()


@pytest.mark.parametrize("model", ["paper", "exact", "collapsed"])
@pytest.mark.parametrize("K", [2, 4])
def test_actions_before_a_reset_change_nothing_from_it_on(model, K):
    """Bitwise in float32: the tree restarts at a reset, whatever was issued before it."""
    rng = np.random.default_rng(K)
    d, T, r = 3, 9, 5
    params = jax.tree.map(lambda v: jnp.asarray(v, jnp.float32), make_params(rng, "tanh_mlp"))
    step, merge = transition(params, "tanh_mlp", jnp)
    s0 = {k: jnp.asarray(rng.normal(size=S), jnp.float32) for k in ("h", "z")}
    issued = rng.normal(size=(d + T, A)).astype(np.float32)
    resets = np.arange(T) == r
    run = jax.jit(
        lambda i: dj.expected_latent(
            step,
            s0,
            i,
            delays.uniform(d),
            horizon=T,
            K=K,
            model=model,
            merge=merge,
            resets=jnp.asarray(resets),
        )[0]
    )
    base = run(issued)
    changed = issued.copy()
    changed[: r + d + 1] = rng.normal(size=(r + d + 1, A))  # every action issued before step r+1
    other = run(changed)
    for name in ("h", "z"):
        np.testing.assert_array_equal(np.asarray(base[name][r:]), np.asarray(other[name][r:]))
        assert not np.allclose(base[name][:r], other[name][:r])


def test_merge_extras_are_stacked_per_step():
    rng = np.random.default_rng(3)
    d, T = 2, 5
    params = jax.tree.map(jnp.asarray, make_params(rng, "tanh_mlp"))
    step, merge = transition(params, "tanh_mlp", jnp)

    def with_extra(states, w):
        return dj.Merged(merge(states, w), {"spread": jnp.tensordot(w, jnp.square(states["h"]), 1)})

    s0 = {k: jnp.asarray(rng.normal(size=S), jnp.float32) for k in ("h", "z")}
    issued = jnp.asarray(rng.normal(size=(d + T, A)), jnp.float32)
    kw = dict(horizon=T, K=2, model="exact")
    plain, _, _ = dj.expected_latent(step, s0, issued, delays.uniform(d), merge=merge, **kw)
    out, last, _ = dj.expected_latent(step, s0, issued, delays.uniform(d), merge=with_extra, **kw)
    assert isinstance(out, dj.Merged) and out.extra["spread"].shape == (T, S)
    np.testing.assert_allclose(out.state["h"], plain["h"], rtol=1e-6)
    np.testing.assert_allclose(last["h"], plain["h"][-1], rtol=1e-6)
    assert bool(jnp.all(out.extra["spread"] >= jnp.square(out.state["h"]) - 1e-5))  # Jensen


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(resets=np.zeros(3, bool)), "resets must have shape"),
        (dict(resets=np.zeros(4, np.int32)), "resets must be boolean"),
        (dict(reports=np.zeros(4)), "reports must be integer"),
        (dict(inputs=np.zeros((3, 2))), "inputs leaves must lead with"),
    ],
)
def test_bad_step_arguments_are_clear_errors(kwargs, message):
    step = lambda s, a, *x: s + a.sum()  # noqa: E731
    with pytest.raises(ValueError, match=message):
        dj.expected_latent(
            step, jnp.ones(2), jnp.ones((6, 1)), delays.uniform(2), horizon=4, K=2, **kwargs
        )
