"""Most likely executed-age paths against brute-force enumeration of every path (numpy float64)."""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax import delays
from delayjax.delays.paths import TIE_RTOL, most_likely_ages

ml_jit = jax.jit(most_likely_ages, static_argnames=("horizon", "model"))


# -- numpy float64 reference --------------------------------------------------------------------


def np_cdf(p: np.ndarray) -> np.ndarray:
    """F(d) = P(delay <= d), exactly 1 from the largest delay of positive probability on."""
    f = np.clip(np.cumsum(p), 0.0, 1.0)
    f[np.flatnonzero(p > 0).max() :] = 1.0
    return f


def np_transition(p: np.ndarray) -> np.ndarray:
    """From age a the next age is b with prob p(b) for b <= a, and a + 1 with prob P(delta > a)."""
    n = p.size
    f = np_cdf(p)
    t = np.zeros((n, n))
    for a in range(n):
        t[a, : a + 1] = p[: a + 1]
        if a + 1 < n:
            t[a, a + 1] = 1.0 - f[a]
    return t


def np_stationary(p: np.ndarray) -> np.ndarray:
    f = np_cdf(p)
    return f * np.concatenate([[1.0], np.cumprod(1.0 - f)[:-1]])


def np_paper(p: np.ndarray) -> np.ndarray:
    raw = p * np.concatenate([[1.0], np.cumprod(1.0 - p)[:-1]])
    return raw / raw.sum()


def all_paths(n: int, horizon: int) -> np.ndarray:
    """Every path in lexicographic order (youngest first), [n**horizon, horizon]."""
    return np.asarray(list(itertools.product(range(n), repeat=horizon)), np.int64)


def np_path_logprob(p: np.ndarray, paths: np.ndarray, model: str, init_age) -> np.ndarray:
    with np.errstate(divide="ignore"):
        if model == "paper":
            return np.log(np_paper(p))[paths].sum(axis=1)
        t = np_transition(p)
        first = np_stationary(p) if init_age is None else t[init_age]
        return np.log(first[paths[:, 0]]) + np.log(t[paths[:, :-1], paths[:, 1:]]).sum(axis=1)


def expected_band(p: np.ndarray, horizon: int, model: str, init_age):
    """Brute force: (log-probability of every path, wide band indices, youngest of each band).

    Ties are decided within TIE_RTOL in float32; the reference uses bands half and twice as wide,
    so our path must lie in the wide band and sort between the youngest (lexicographically
    smallest) paths of the two bands, usually the same path, making that an equality.
    """
    paths = all_paths(p.size, horizon)
    logp = np_path_logprob(p, paths, model, init_age)
    best = logp.max()
    tol = TIE_RTOL * (1.0 + abs(best))
    narrow = paths[np.flatnonzero(logp >= best - 0.5 * tol)[0]]
    wide_idx = np.flatnonzero(logp >= best - 2.0 * tol)
    return logp, wide_idx, paths[wide_idx[0]], narrow


def assert_most_likely(ours, p: np.ndarray, horizon: int, model: str, init_age) -> None:
    """``ours`` is a maximal path and the lexicographically smallest maximiser."""
    ours = np.asarray(ours)
    assert ours.shape == (horizon,) and ours.dtype == np.int32
    logp, wide_idx, wide, narrow = expected_band(p, horizon, model, init_age)
    ours_idx = int(np.ravel_multi_index(tuple(ours), (p.size,) * horizon))
    assert ours_idx in wide_idx, (ours, logp[ours_idx], logp.max(), p)
    assert tuple(wide) <= tuple(ours) <= tuple(narrow), (ours, wide, narrow, p)


#: Horizon tested for each dmax (one compilation per dmax and model, shared by the tests).
HORIZON = {0: 4, 1: 5, 2: 5, 3: 4, 4: 4}


@functools.partial(jax.jit, static_argnames="horizon")
def paths_for_every_start(pmf, *, horizon):
    """Our paths for both models (``exact``, ``paper``), from the stationary law and from every
    init_age: ``[2, dmax + 2, horizon]``."""
    ages = jnp.arange(pmf.shape[0], dtype=jnp.int32)

    def starts(model):
        one = functools.partial(most_likely_ages, pmf, horizon, model=model)
        return jnp.concatenate([one()[None], jax.vmap(lambda a: one(init_age=a))(ages)])

    return jnp.stack([starts("exact"), starts("paper")])


def every_start(p, model: str = "exact") -> np.ndarray:
    """``paths_for_every_start`` of one model at the shared horizon of the pmf's dmax."""
    p = jnp.asarray(p, jnp.float32)
    got = paths_for_every_start(p, horizon=HORIZON[p.shape[0] - 1])
    return np.asarray(got[("exact", "paper").index(model)])


def check_against_brute_force(p: np.ndarray, horizon: int) -> None:
    got = paths_for_every_start(jnp.asarray(p, jnp.float32), horizon=horizon)
    for model, paths in zip(("exact", "paper"), got, strict=True):
        for init_age, ours in zip([None, *range(p.size)], paths, strict=True):
            assert_most_likely(ours, p, horizon, model, init_age)


def random_pmfs(rng: np.random.Generator) -> list[np.ndarray]:
    """Dirichlet draws for dmax 1..4, uniform laws, and pmfs with zeros (inner and tail)."""
    out = [rng.dirichlet(np.full(d + 1, 0.8)) for d in (1, 2, 3, 4) for _ in range(6)]
    out += [np.full(d + 1, 1.0 / (d + 1)) for d in (1, 2, 3, 4)]
    out += [
        np.array([0.0, 0.5, 0.0, 0.5]),
        np.array([0.3, 0.7, 0.0, 0.0]),
        np.array([0.0, 0.0, 0.0, 1.0]),
        np.array([0.2, 0.0, 0.5, 0.0, 0.3]),
    ]
    return out


# -- the reference itself -------------------------------------------------------------------------


@jax.jit
def library_tables(pmf, paths):
    """The library's chain, marginals and path probabilities, to check the numpy reference."""
    dmax = pmf.shape[0] - 1
    prob = functools.partial(delays.age_path_probability, pmf, paths)
    return dict(
        trans=delays.executed_age_transition(pmf),
        exact=delays.executed_age_marginal(pmf, "exact"),
        paper=delays.executed_age_marginal(pmf, "paper"),
        paths=jnp.stack([prob("exact"), prob("exact", dmax), prob("paper")]),
    )


def test_numpy_chain_matches_library():
    rng = np.random.default_rng(3)
    for dmax in (1, 2, 3, 4):
        for p in (rng.dirichlet(np.ones(dmax + 1)), np.array([0.0] * dmax + [1.0])):
            lib = library_tables(jnp.asarray(p, jnp.float32), all_paths(dmax + 1, 3))
            t = np_transition(p)
            np.testing.assert_allclose(t.sum(axis=1), 1.0, atol=1e-12)
            np.testing.assert_allclose(t, lib["trans"], atol=1e-6)
            pi = np_stationary(p)
            np.testing.assert_allclose(pi @ t, pi, atol=1e-12)
            np.testing.assert_allclose(pi, lib["exact"], atol=1e-6)
            np.testing.assert_allclose(np_paper(p), lib["paper"], atol=1e-6)
            paths = all_paths(dmax + 1, 3)
            for row, (model, age) in enumerate([("exact", None), ("exact", dmax), ("paper", None)]):
                ref = np.exp(np_path_logprob(p, paths, model, age))
                np.testing.assert_allclose(ref.sum(), 1.0, atol=1e-12)
                np.testing.assert_allclose(lib["paths"][row], ref, atol=1e-6)


# -- brute force ----------------------------------------------------------------------------------


def test_matches_brute_force():
    rng = np.random.default_rng(0)
    for p in random_pmfs(rng):
        for horizon in (1, HORIZON[2]) if p.size == 3 else (HORIZON[p.size - 1],):
            check_against_brute_force(p, horizon)


@settings(max_examples=30, deadline=None)
@given(
    w=st.integers(0, 4).flatmap(
        lambda d: st.lists(
            st.one_of(st.just(0.0), st.floats(0.01, 1.0)), min_size=d + 1, max_size=d + 1
        ).filter(lambda w: sum(w) > 0)
    ),
)
def test_matches_brute_force_property(w):
    p = np.asarray(w) / np.sum(w)
    check_against_brute_force(p, HORIZON[p.size - 1])


def test_paper_is_per_step_argmax():
    rng = np.random.default_rng(1)
    for d in (1, 2, 3, 4):
        p = rng.dirichlet(np.ones(d + 1))
        got = every_start(p, "paper")  # init_age does not enter the paper model
        np.testing.assert_array_equal(got, np.full(got.shape, np.argmax(np_paper(p))))


# -- known answers and ties -----------------------------------------------------------------------


@pytest.mark.parametrize("delay,dmax", [(0, 2), (2, 2), (3, 4)])
def test_constant_delay(delay, dmax):
    got = every_start(delays.constant(delay, dmax))
    h = HORIZON[dmax]
    np.testing.assert_array_equal(got[0], np.full(h, delay))  # stationary: always `delay`
    for a in range(dmax + 1):
        want = [min(a + 1 + k, delay) if a < delay else delay for k in range(h)]
        np.testing.assert_array_equal(got[1 + a], want)


def test_all_paths_tied_gives_youngest():
    # U[0, 1]: every transition has probability 1/2 and the stationary law is (1/2, 1/2).
    for model in ("exact", "paper"):
        np.testing.assert_array_equal(every_start(delays.uniform(1), model), np.zeros((3, 5)))


def test_structural_tie_broken_toward_youngest():
    # U[0, 3] from age 0: (1, 0, 1, 2) and (1, 2, 0, 1) both have probability 3/4·1/2·1/4·3/4.
    p = np.full(4, 0.25)
    logp = np_path_logprob(p, np.array([[1, 0, 1, 2], [1, 2, 0, 1]]), "exact", 0)
    assert np.isclose(logp[0], logp[1]) and np.isclose(logp[0], np.log(9 / 128))
    assert HORIZON[3] == 4
    np.testing.assert_array_equal(every_start(p)[1], [1, 0, 1, 2])


@pytest.mark.parametrize(
    "p,init_age,want",
    [
        # Ties in exact arithmetic whose float32 log-probabilities favour the older path by an ulp
        # (a plain argmax at each step returns the path in the comment).
        ([0.2, 0.4, 0.4], 0, [1, 0, 1, 0, 1]),  # argmax: (1, 1, 1, 0, 1)
        (np.array([4.0, 2.0, 5.0]) / 11, 1, [0, 1, 0, 1, 2]),  # argmax: (0, 1, 2, 0, 1)
        (np.array([4.0, 5.0, 2.0]) / 11, 2, [0, 1, 0, 1, 1]),  # argmax: (0, 1, 1, 0, 1)
        ([0.4488069881680671, 0.0709508177526708, 0.4802421940792621], 1, [0, 1, 0, 1, 2]),
        ([0.4583024586719075, 0.3803820703539844, 0.1613154709741081], 2, [0, 0, 1, 0, 1]),
    ],
)
def test_float_rounding_does_not_break_ties(p, init_age, want):
    p = np.asarray(p, np.float64)
    assert HORIZON[2] == 5
    got = every_start(p)[1 + init_age]
    np.testing.assert_array_equal(got, want)
    assert_most_likely(got, p, 5, "exact", init_age)
    logp = np_path_logprob(p, np.asarray([want]), "exact", init_age)
    assert np.isclose(logp[0], np_path_logprob(p, all_paths(3, 5), "exact", init_age).max())


def test_long_horizon_no_underflow():
    # P(e_{t+1} | e_t) rows: 0 -> (.3, .7, 0), 1 and 2 -> (.3, .1, .6). From age 0 the best path is
    # 1, 2, 2, ... (0.7 · 0.6^399); its probability underflows float32, the log domain does not.
    p = np.array([0.3, 0.1, 0.6])
    np.testing.assert_allclose(np_transition(p)[0], [0.3, 0.7, 0.0])
    assert np.float32(0.7) * np.float32(0.6) ** 399 == 0.0
    np.testing.assert_array_equal(ml_jit(p, 400, init_age=0), [1] + [2] * 399)


# -- transforms -----------------------------------------------------------------------------------


def test_vmap_over_init_age_and_jit():
    rng = np.random.default_rng(2)
    d, h = 3, HORIZON[3]
    p = jnp.asarray(rng.dirichlet(np.ones(d + 1)), jnp.float32)
    got = every_start(p)  # jit(vmap(init_age))
    assert got.shape == (d + 2, h) and got.dtype == np.int32
    # Eager with a concrete init_age, jitted with a traced one: the same paths as under vmap.
    np.testing.assert_array_equal(got[1], most_likely_ages(p, h, init_age=0))
    for a in range(d + 1):
        np.testing.assert_array_equal(got[1 + a], ml_jit(p, h, init_age=a))
        assert_most_likely(got[1 + a], np.asarray(p, np.float64), h, "exact", a)
    # vmap over pmfs (pmf traced), stationary start: row 0 of the vmap over init_age.
    over_pmf = jax.jit(jax.vmap(lambda q: most_likely_ages(q, h)))(jnp.stack([p, p[::-1]]))
    np.testing.assert_array_equal(over_pmf[0], got[0])
    assert_most_likely(over_pmf[1], np.asarray(p[::-1], np.float64), h, "exact", None)


# -- validation -----------------------------------------------------------------------------------


def test_validation():
    p = delays.uniform(2)
    with pytest.raises(ValueError, match="valid choices: paper, exact"):
        most_likely_ages(p, 3, model="collapsed")
    for bad in (0, -1, 2.5, True, None):
        with pytest.raises(ValueError, match="horizon must be a positive integer"):
            most_likely_ages(p, bad)
    with pytest.raises(ValueError, match=r"init_age must be in 0..2"):
        most_likely_ages(p, 3, init_age=3)
    with pytest.raises(ValueError, match=r"init_age must be in 0..2"):
        most_likely_ages(p, 3, init_age=-1)
    with pytest.raises(ValueError, match="integer age"):
        most_likely_ages(p, 3, init_age=1.0)
    with pytest.raises(ValueError, match="scalar age"):
        most_likely_ages(p, 3, init_age=jnp.array([0, 1]))
    with pytest.raises(ValueError, match="shape"):
        most_likely_ages(jnp.ones((2, 3)) / 3, 3)
    with pytest.raises(ValueError, match="sums to"):
        most_likely_ages(jnp.array([0.5, 0.6]), 3)
