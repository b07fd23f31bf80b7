"""DCAC math: hand cases, float64 loops, a brute-force horizon, and the real ``DelayedEnv``."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from delayjax.baselines import dcac
from delayjax.delays import DelayConfig, DelayedEnv, from_pmf
from delayjax.envs.linear import LinearEnv

# ---------------------------------------------------------------------------------------------
# value_target / actor_objective

REWARD = np.array([7.0, 1.0, 10.0, 100.0], np.float32)  # reward[0] belongs to the step before
BOOT = np.full(4, 1000.0, np.float32)
LOGP = np.array([0.5, -1.0, 2.0, 3.0], np.float32)
NO_TERMINAL = np.zeros(4, bool)


def test_value_target_notes_example_is_501_not_506():
    # rlrd's loop gives 506 for the n*=0 element of a batch whose maximum n* is 2.
    batch = jax.vmap(dcac.value_target, in_axes=(None, None, None, None, 0, None, None, None))
    got = batch(REWARD, LOGP, BOOT, NO_TERMINAL, jnp.array([0, 2]), 0.5, 1.0, 0.0)
    np.testing.assert_allclose(got, [1 + 0.5 * 1000, 1 + 0.5 * 10 + 0.25 * 100 + 0.125 * 1000])


def test_value_target_terminal_at_bootstrap_step():
    terminal = np.array([False, False, True, False])
    got = dcac.value_target(REWARD, LOGP, BOOT, terminal, jnp.int32(1), 0.5, 1.0, 0.0)
    np.testing.assert_allclose(got, 1 + 0.5 * 10)
    # A terminal elsewhere does not cut the bootstrap at n* + 1.
    got = dcac.value_target(REWARD, LOGP, BOOT, terminal, jnp.int32(0), 0.5, 1.0, 0.0)
    np.testing.assert_allclose(got, 1 + 0.5 * 1000)


def test_value_target_entropy_and_reward_scale():
    got = dcac.value_target(REWARD, LOGP, BOOT, NO_TERMINAL, jnp.int32(1), 0.5, 2.0, 0.2)
    want = (2 * 1 - 0.2 * 0.5) + 0.5 * (2 * 10 + 0.2 * 1.0) + 0.25 * 1000
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_value_target_full_window():
    got = dcac.value_target(REWARD, LOGP, BOOT * 2, NO_TERMINAL, jnp.int32(2), 0.5, 1.0, 0.1)
    want = (1 - 0.05) + 0.5 * (10 + 0.1) + 0.25 * (100 - 0.2) + 0.125 * 2000
    np.testing.assert_allclose(got, want, rtol=1e-6)


def test_actor_objective_hand():
    value = np.array([9.0, 8.0, 7.0, 6.0], np.float32)
    got = dcac.actor_objective(LOGP, value, NO_TERMINAL, jnp.int32(1), 0.5, 0.2)
    np.testing.assert_allclose(got, -0.2 * 0.5 + 0.5 * 0.2 + 0.25 * 7, rtol=1e-6)
    terminal = np.array([False, False, True, False])
    got = dcac.actor_objective(LOGP, value, terminal, jnp.int32(1), 0.5, 0.2)
    np.testing.assert_allclose(got, 0.0, atol=1e-7)
    got = dcac.actor_objective(LOGP, value, NO_TERMINAL, jnp.int32(2), 0.5, 0.2)
    np.testing.assert_allclose(got, -0.1 + 0.1 - 0.25 * 0.4 + 0.125 * 6, rtol=1e-6)
    assert np.isfinite(dcac.actor_objective(LOGP, value, NO_TERMINAL, jnp.int32(-1), 0.5, 0.2))


def loop_target(reward, logp, boot, terminal, ns, gamma, c, alpha):
    v = 0.0
    for j in range(ns + 1):
        v += gamma**j * (c * reward[j + 1] - alpha * logp[j])
    return v + gamma ** (ns + 1) * (1.0 - terminal[ns + 1]) * boot[ns + 1]


def test_targets_match_float64_loop_vmapped():
    rng = np.random.default_rng(3)
    B, L, gamma, c, alpha = 64, 7, 0.93, 5.0, 0.37
    reward = rng.normal(size=(B, L)).astype(np.float32)
    logp = rng.normal(size=(B, L)).astype(np.float32)
    boot = rng.normal(3.0, 2.0, size=(B, L)).astype(np.float32)
    terminal = rng.random((B, L)) < 0.3
    ns = rng.integers(0, L - 1, B).astype(np.int32)
    assert len(set(ns)) >= 5 and terminal.any()
    value = jax.jit(jax.vmap(dcac.value_target, in_axes=(0, 0, 0, 0, 0, None, None, None)))
    actor = jax.jit(jax.vmap(dcac.actor_objective, in_axes=(0, 0, 0, 0, None, None)))
    got_v = value(reward, logp, boot, terminal, ns, gamma, c, alpha)
    got_a = actor(logp, boot, terminal, ns, gamma, alpha)
    f64 = [x.astype(np.float64) for x in (reward, logp, boot, terminal)]
    for b in range(B):
        r, lp, v, t = (x[b] for x in f64)
        want = loop_target(r, lp, v, t, int(ns[b]), gamma, c, alpha)
        np.testing.assert_allclose(got_v[b], want, rtol=1e-5, atol=1e-5)
        want = loop_target(r, lp, v, t, int(ns[b]), gamma, 0.0, alpha)
        np.testing.assert_allclose(got_a[b], want, rtol=1e-5, atol=1e-5)


def test_actor_gradient_reaches_only_used_entries():
    rng = np.random.default_rng(4)
    logp, value = (rng.normal(size=6).astype(np.float32) for _ in range(2))
    grads = jax.grad(dcac.actor_objective, argnums=(0, 1))(
        logp, value, np.zeros(6, bool), jnp.int32(2), 0.9, 0.5
    )
    np.testing.assert_allclose(grads[0], [-0.5, -0.45, -0.405, 0, 0, 0], rtol=1e-6)
    np.testing.assert_allclose(grads[1], [0, 0, 0, 0.729, 0, 0], rtol=1e-6)


# ---------------------------------------------------------------------------------------------
# n_star


def brute_n_star(age, report, first, last):
    L = len(age)
    m = 0
    if not last[0]:
        for j in range(1, L):
            if first[j] or j - age[j] - 1 - report[j] >= 0:
                break
            m += 1
            if last[j]:
                break
    return min(m, L - 1) - 1


@st.composite
def windows(draw):
    L = draw(st.integers(1, 8))
    ints = st.lists(st.integers(0, 4), min_size=L, max_size=L)
    bools = st.lists(st.booleans(), min_size=L, max_size=L)
    return draw(ints), draw(ints), draw(bools), draw(bools)


_n_star = jax.jit(dcac.n_star)


@settings(max_examples=150, deadline=None)
@given(windows())
def test_n_star_matches_brute_force(window):
    age, report, first, last = window
    got = _n_star(*(np.asarray(x) for x in (age, report, first, last)))
    assert got.dtype == jnp.int32 and got.shape == ()
    assert int(got) == brute_n_star(age, report, first, last)


def test_n_star_vmapped_covers_every_horizon():
    rng = np.random.default_rng(5)
    B, L = 400, 6
    age, report = rng.integers(0, 5, (2, B, L))
    first, last = rng.random((2, B, L)) < 0.08
    got = np.asarray(jax.jit(jax.vmap(dcac.n_star))(age, report, first, last))
    want = [brute_n_star(age[b], report[b], first[b], last[b]) for b in range(B)]
    np.testing.assert_array_equal(got, want)
    assert set(want) == set(range(-1, L - 1))


# ---------------------------------------------------------------------------------------------
# resample_buffers


def numpy_resample(buffers, actions):
    L, N, _ = buffers.shape
    want = buffers.copy()
    for j in range(L):
        for s in range(N):
            if j - N + s >= 0:
                want[j, s] = actions[j - N + s]
    return want


def test_resample_buffers_matches_numpy_and_its_jacobian():
    rng = np.random.default_rng(6)
    for L, N, A in [(6, 3, 2), (3, 5, 1), (5, 4, 3), (1, 2, 2)]:
        buffers = rng.normal(size=(L, N, A)).astype(np.float32)
        actions = rng.normal(size=(L - 1, A)).astype(np.float32)
        got = jax.jit(dcac.resample_buffers)(buffers, actions)
        np.testing.assert_array_equal(got, numpy_resample(buffers, actions))
        if L == 1:
            continue
        jac = np.asarray(jax.jacobian(dcac.resample_buffers, argnums=1)(buffers, actions))
        want = np.zeros((L, N, A, L - 1, A), np.float32)
        for j in range(L):
            for s in range(N):
                if j - N + s >= 0:
                    want[j, s, :, j - N + s, :] = np.eye(A)
        np.testing.assert_array_equal(jac, want)
        assert want.any()


# ---------------------------------------------------------------------------------------------
# influenced / n_star / resample_buffers against the real DelayedEnv

N_STEPS, BATCH = 7, 48


def _two_runs(warmup):
    cfg = DelayConfig(obs_delay=from_pmf([0.4, 0.3, 0.3]), action_delay=from_pmf([0.4, 0.2, 0.4]))
    env = DelayedEnv(LinearEnv(action_size=2, episode_length=1000, decay=0.8), cfg)

    def rollout(state, actions):
        def body(s, a):
            s = env.step(s, a)
            return s, s

        return jax.lax.scan(body, state, actions)

    def one(key):
        k_reset, k_warm, k_a, k_b = jax.random.split(key, 4)
        warm = jax.random.uniform(k_warm, (warmup, 2), minval=-1, maxval=1)
        x0, _ = rollout(env.reset(k_reset), warm)
        out = []
        for k in (k_a, k_b):
            actions = jax.random.uniform(k, (N_STEPS, 2), minval=-1, maxval=1)
            _, states = rollout(x0, actions)
            window = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), x0, states)
            out.append((window.replace(core=None), actions))
        return out

    keys = jax.random.split(jax.random.key(7), BATCH)
    return cfg, jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(keys))


@pytest.mark.parametrize("warmup", [0, 6])  # windows from an episode's start, and later
def test_influenced_matches_the_real_environment(warmup):
    cfg, ((wa, _), (wb, act_b)) = _two_runs(warmup)
    assert not wa.first[:, 1:].any() and not wa.done.any()  # one episode per window
    # Delays (and so ages and reports) come from the state's key, not from the actions.
    for field in ("action_delay", "obs_delay", "executed_age"):
        np.testing.assert_array_equal(getattr(wa.info, field), getattr(wb.info, field))
    np.testing.assert_array_equal(wa.obs.age, wb.obs.age)
    np.testing.assert_array_equal(wa.obs.executed_age, wb.obs.executed_age)

    infl = np.asarray(jax.vmap(dcac.influenced)(wa.obs.age, wa.obs.executed_age))
    same_obs = (wa.obs.latest == wb.obs.latest).all(-1)
    np.testing.assert_array_equal(same_obs, ~infl)  # the obs carries the applied action
    same_reward = wa.reward == wb.reward
    assert same_reward[~infl].all()
    held_at = np.arange(N_STEPS + 1) - wa.obs.age
    new = np.concatenate([np.zeros((BATCH, 1), bool), np.diff(held_at, axis=1) > 0], axis=1)
    assert not same_reward[infl & new].any()
    assert (np.diff(infl.astype(int), axis=1) >= 0).all()  # influence is a suffix
    assert infl.any() and (~infl[:, 1:]).any() and (infl & new).any()

    # n_star: x_1 .. x_{n*+1} are exactly the env's steps under the resampled actions, with the
    # buffers given by resample_buffers; x_{n*+2} (if in the window) is not.
    ns = np.asarray(jax.vmap(dcac.n_star)(wa.obs.age, wa.obs.executed_age, wa.first, wa.done))
    # x_j needs ω_j + e_j >= j <= N to be uninfluenced, so n* <= N - 1; both ends occur.
    assert ns.max() == cfg.buffer_size - 1 and (ns == -1).any()
    bufs = np.asarray(jax.vmap(dcac.resample_buffers)(wa.obs.action_buffer, act_b))
    np.testing.assert_array_equal(bufs, wb.obs.action_buffer)
    for b in range(BATCH):
        upto = ns[b] + 2
        assert same_obs[b, :upto].all() and same_reward[b, :upto].all()
        assert upto > N_STEPS or not same_obs[b, upto]
