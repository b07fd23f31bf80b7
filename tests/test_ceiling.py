"""The physics ceiling (experiments.fidelity.ceiling) on LinearEnv, where every hypothesis's
prediction has a closed form: a float64 numpy rollout from the recorded episodes."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.delays import DelayConfig, DelayedEnv, uniform
from delayjax.envs import LinearEnv
from experiments.fidelity import ceiling
from experiments.fidelity import data as fdata
from tests.reports import age_chain

DECAY, D_OBS, D_ACT = 0.8, 3, 2


@pytest.fixture(scope="module")
def case():
    env = DelayedEnv(
        LinearEnv(action_size=2, episode_length=25, decay=DECAY),
        DelayConfig(obs_delay=uniform(D_OBS), action_delay=uniform(D_ACT)),
    )
    pmf = np.array([0.5, 0.3, 0.2])
    behaviour = fdata.Behaviour(rho=0.0, sigma=1.5)
    key, E, L = jax.random.key(3), 3, 70
    rec = jax.jit(ceiling.record_ceiling, static_argnums=(0, 1, 3, 4, 6, 7))
    config = ceiling.CeilingConfig(samples=8, enumerate_nodes=10_000)  # every tree enumerated
    out = rec(env, behaviour, key, E, L, jnp.asarray(pmf, jnp.float32), config, lambda s: s.obs)
    episodes = jax.jit(fdata.record, static_argnums=(0, 1, 3, 4))(env, behaviour, key, E, L)
    return jax.tree.map(np.asarray, out), jax.tree.map(np.asarray, episodes), pmf


def reference(episodes, pmf, e, t):
    """Closed-form predictions ``[H, D]`` of each hypothesis at decision ``t`` of env ``e``."""
    first, action = episodes.first[e], episodes.action[e].astype(np.float64)
    omega = int(episodes.view.age[e, t])
    report = int(episodes.view.executed_age[e, t])
    tau = t - omega
    start = max(k for k in range(t + 1) if first[k])
    o_tau = episodes.true_obs[e, tau].astype(np.float64)
    x0, A = o_tau[:2], action.shape[-1]

    def act(k, age):  # the action executed at step k with age ``age`` (zeros before the start)
        j = k - age
        return action[j] if start <= j < len(action) and j < t else np.zeros(A)

    def rollout(ages):
        x, rows = x0.copy(), []
        for i, age in enumerate(ages):
            u = act(tau + i, age)
            x = DECAY * x + u
            rows.append(np.concatenate([x, u, [tau + i + 1 - start]]))
        return np.array(rows)

    P = age_chain(pmf)
    law, x, mean_rows = np.eye(pmf.size)[report], x0.copy(), []
    for i in range(D_OBS):
        law = law @ P
        u = sum(law[a] * act(tau + i, a) for a in range(pmf.size))
        x = DECAY * x + u
        mean_rows.append(np.concatenate([x, u, [tau + i + 1 - start]]))
    true_ages = episodes.true_age[e, tau : tau + D_OBS]
    return dict(
        issued=rollout([0] * D_OBS),
        executed=rollout(list(true_ages) + [0] * (D_OBS - len(true_ages))),
        mean_step=np.array(mean_rows),
        still=np.broadcast_to(o_tau, (D_OBS, o_tau.size)),
    ), omega


def test_every_hypothesis_matches_its_closed_form(case):
    out, episodes, pmf = case
    checked = 0
    for e in range(episodes.first.shape[0]):
        for t in range(episodes.first.shape[1]):
            if not out["live"][e, t] or out["omega"][e, t] == 0:
                continue
            want, omega = reference(episodes, pmf, e, t)
            assert out["omega"][e, t] == omega
            for name, rows in want.items():
                got = out["pred"][name][e, t][:omega]
                np.testing.assert_allclose(got, rows[:omega], rtol=1e-4, atol=1e-4, err_msg=name)
            # linear dynamics: the mean over all paths is the per-step mean (K = 1) state
            np.testing.assert_allclose(
                out["pred"]["all_paths"][e, t][:omega], want["mean_step"][:omega], atol=1e-4
            )
            # the truth after omega steps is the true present observation
            np.testing.assert_allclose(
                out["truth"][e, t][omega - 1], episodes.true_obs[e, t], atol=1e-6
            )
            checked += 1
    assert checked > 100
    assert (out["omega"][out["live"]] >= 2).any()


def test_the_summary_orders_the_hypotheses_as_the_closed_form_does(case):
    out, episodes, _ = case
    scale = np.maximum(episodes.true_obs[episodes.live].std(0), 1e-6)
    s = ceiling.summarize(out, scale)
    h = s["hypotheses"]
    assert h["executed"]["present"][0] < 1e-8  # the bound: the true path, restored exactly
    assert h["issued"]["present"][0] > h["mean_step"]["present"][0]
    # the per-step mean is the minimum-squared-error estimate of a linear system
    assert h["mean_step"]["present"][0] <= h["latent"]["present"][0] + 1e-9
    gain = s["gains"]["mean_step-vs-latent"]["present"]
    direct = np.mean(
        np.array(s["per_env"]["latent"]["present"]) - np.array(s["per_env"]["mean_step"]["present"])
    )
    assert gain[0] == pytest.approx(direct) and gain[1] > 0
    assert s["all_paths_mc_se"] == 0.0  # enumerated: no Monte Carlo error


def test_monte_carlo_paths_follow_the_chain():
    pmf = jnp.asarray([0.2, 0.5, 0.3])
    paths = np.asarray(ceiling.sample_paths(jax.random.key(0), pmf, jnp.asarray(1), 3, 20_000))
    P = age_chain(np.asarray(pmf, np.float64))
    want = np.eye(3)[1] @ P @ P  # law of e_1 given e_{-1} = 1
    freq = np.bincount(paths[:, 1], minlength=3) / paths.shape[0]
    np.testing.assert_allclose(freq, want, atol=0.015)
    assert (np.diff(paths, axis=1) <= 1).all()  # ages grow by at most one per step


def test_bad_ceiling_settings_are_clear_errors():
    with pytest.raises(ValueError, match="samples must be >= 2"):
        ceiling.CeilingConfig(samples=1)
