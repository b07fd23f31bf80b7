"""Delay-aware DreamerV3: every method against plain DreamerV3 without delays, the expected prior
by hand, end-to-end runs on a delayed task, and the replayed stream against the wrapper."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.delays import DelayConfig, DelayedEnv, constant, uniform
from delayjax.dreamer import Dreamer, LoopConfig, preset
from delayjax.dreamer.beliefs import age_window, take_age
from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.dreamer.delayed_loop import DelayedLoop, delayed_envs
from delayjax.dreamer.rssm import RSSMState
from delayjax.envs import LinearEnv

OBS = (7,)
CFG = preset("debug", batch_length=6, imag_length=3)


def _batch(agent: Dreamer, B: int, L: int, seed: int, dmax_a: int = 0, first: bool = True):
    """A random replay batch ``[B, L]`` with the delay fields (ages in ``0..dmax_a``)."""
    rng = np.random.default_rng(seed)
    out = {}
    for k, s in agent.example_record().items():
        shape = (B, L, *s.shape)
        if s.dtype == jnp.uint8:
            out[k] = jnp.asarray(rng.integers(0, CFG.classes, shape), jnp.uint8)
        elif s.dtype == jnp.bool_:
            out[k] = jnp.asarray(rng.random(shape) < (0.15 if first else 0.0))
        elif jnp.issubdtype(s.dtype, jnp.integer):
            out[k] = jnp.asarray(rng.integers(0, dmax_a + 1, shape), jnp.int32)
        else:
            out[k] = jnp.asarray(rng.normal(size=shape), s.dtype)
    out.setdefault("valid", jnp.ones((B, L), bool))
    out["valid"] = jnp.ones((B, L), bool)
    return out


CASES = [
    ("dreamer", 1, "exact", None),
    ("extended", 1, "exact", None),
    ("latent", 1, "exact", None),
    ("expected", 1, "exact", None),
    ("expected", 3, "exact", None),
    ("expected", 2, "paper", None),
    ("expected", 4, "collapsed", None),
    ("expected", 2, "exact", "executed"),
]


@pytest.fixture(scope="module")
def plain():
    """Plain DreamerV3's losses on a random batch."""
    base = Dreamer(CFG, OBS, 2)
    state = base.init(jax.random.PRNGKey(0))
    batch = _batch(base, 3, 1 + CFG.batch_length, seed=1)
    out = base.loss(state.params, state.slow_critic, state.retnorm, batch, jax.random.PRNGKey(2))
    return state, batch, out


@pytest.mark.parametrize(("method", "K", "model", "train_actions"), CASES)
def test_without_delays_every_method_is_plain_dreamer(plain, method, K, model, train_actions):
    state, batch, (ref_total, (ref, ref_metrics, _, ref_post)) = plain
    agent = DelayedDreamer(
        CFG, OBS, 2, method=method, K=K, model=model, train_actions=train_actions
    )
    dbatch = dict(
        batch,
        valid=jnp.ones(batch["reward"].shape, bool),
        executed_age=jnp.zeros(batch["reward"].shape, jnp.int32),
        prev_age=jnp.zeros(batch["reward"].shape, jnp.int32),
        action_buffer=jnp.zeros((*batch["reward"].shape, 0, 2)),
    )
    total, (losses, metrics, _, post) = agent.loss(
        state.params, state.slow_critic, state.retnorm, dbatch, jax.random.PRNGKey(2), jnp.ones(1)
    )
    np.testing.assert_allclose(total, ref_total, rtol=1e-5)
    for name, a, b in zip(ref._fields, ref, losses, strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6, err_msg=name)
    np.testing.assert_allclose(metrics["imag_return"], ref_metrics["imag_return"], atol=1e-5)
    np.testing.assert_allclose(post.deter, ref_post.deter, atol=1e-5)


def _chain(pmf: np.ndarray) -> np.ndarray:
    """The executed-age chain in float64, written out from its definition (DESIGN.md §3)."""
    n = len(pmf)
    cdf = np.cumsum(pmf)
    trans = np.zeros((n, n))
    for a in range(n):
        trans[a, : a + 1] = pmf[: a + 1]
        if a + 1 < n:
            trans[a, a + 1] = 1.0 - cdf[a]
    return trans


@pytest.mark.parametrize("seed", [0, 1])
def test_expected_prior_at_K1_is_the_branch_weighted_average_of_priors(seed):
    dmax_a, dmax_o = 2, 1
    agent = DelayedDreamer(CFG, OBS, 2, method="expected", dmax_obs=dmax_o, dmax_action=dmax_a, K=1)
    state = agent.init(jax.random.PRNGKey(seed))
    batch = _batch(agent, 2, 1 + CFG.batch_length, seed=10 + seed, dmax_a=dmax_a, first=False)
    pmf = np.random.default_rng(seed).dirichlet(np.ones(dmax_a + 1))
    params, rssm = state.params, agent.rssm
    p = params["rssm"]
    start = jax.tree.map(lambda x: x[:, 0], agent.rssm.initial((2, 1)))
    start = start._replace(
        deter=jax.random.normal(jax.random.PRNGKey(5), start.deter.shape),
        stoch=jax.nn.one_hot(batch["stoch"][:, 0], CFG.classes),
    )
    rest = jax.tree.map(lambda x: x[:, 1:], batch)
    tokens = agent._flat_apply("enc", params["enc"], rest["obs"])
    post, post_probs, prior = agent.observe(
        params, start, tokens, batch, jax.random.PRNGKey(3), jnp.asarray(pmf, jnp.float32)
    )
    trans = _chain(pmf)
    for k in range(CFG.batch_length):  # window step k + 1, from the state at window index k
        parent = start if k == 0 else jax.tree.map(lambda x, k=k: x[:, k - 1], post)
        want_prior, want_post, want_deter = 0.0, 0.0, 0.0
        buffer, issued = batch["action_buffer"][:, k], batch["action"][:, k]
        for b in range(2):
            w = trans[int(batch["prev_age"][b, k])]
            for e in range(dmax_a + 1):
                action = (buffer[b, -e] if e else issued[b])[None]
                h = rssm.core(p, parent.deter[b : b + 1], parent.stoch[b : b + 1], action)
                branch_prior = unimix(rssm.prior(p, h), CFG.unimix)
                branch_post = unimix(rssm.posterior(p, h, tokens[b : b + 1, k]), CFG.unimix)
                if b == 0:
                    want_prior = want_prior + w[e] * np.asarray(branch_prior[0], np.float64)
                    want_post = want_post + w[e] * np.asarray(branch_post[0], np.float64)
                    want_deter = want_deter + w[e] * np.asarray(h[0], np.float64)
        np.testing.assert_allclose(prior[0, k], want_prior, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(post_probs[0, k], want_post, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(post.deter[0, k], want_deter, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(np.asarray(prior[:, k]).sum(-1), 1.0, rtol=1e-5)


def _run(method: str, seed: int = 0, chunks: int = 2, **kwargs):
    env = DelayedEnv(
        LinearEnv(action_size=2, episode_length=10),
        DelayConfig(obs_delay=uniform(2), action_delay=uniform(2)),
    )
    agent = DelayedDreamer(CFG, (5,), 2, method=method, dmax_obs=2, dmax_action=2, **kwargs)
    config = LoopConfig(num_envs=2, train_ratio=24, capacity=128, blocks_per_chunk=25)
    loop = DelayedLoop(agent, delayed_envs(env, 2), config)
    state = loop.init(jax.random.PRNGKey(seed))
    history = []
    for _ in range(chunks):
        state, metrics = loop.chunk(state)
        history.append(jax.device_get(metrics))
    return loop, state, history


def _check_run(state, history):
    assert history[-1]["updates_done"] > 0
    for metrics in history:
        for name, value in metrics.items():
            assert np.all(np.isfinite(value)), name
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.train.params))
    assert sum(m["episodes"] for m in history) > 0


@pytest.mark.parametrize("method", ["dreamer", "extended", "latent"])
def test_every_method_runs_end_to_end_without_nan(method):
    _, state, history = _run(method)
    _check_run(state, history)


@pytest.fixture(scope="module")
def expected_run():
    return _run("expected", K=2, chunks=2)


def test_expected_runs_end_to_end_without_nan(expected_run):
    _, state, history = expected_run
    _check_run(state, history)


@pytest.mark.parametrize(
    "kwargs", [dict(K=2, model="paper", train_actions="executed"), dict(K=3, model="collapsed")]
)
def test_expected_variants_train_on_delayed_batches(kwargs):
    agent = DelayedDreamer(CFG, OBS, 2, method="expected", dmax_obs=2, dmax_action=2, **kwargs)
    state = agent.init(jax.random.PRNGKey(0))
    batch = _batch(agent, 2, 1 + CFG.batch_length, seed=3, dmax_a=2)
    train = jax.jit(agent.train)
    for i in range(3):
        state, _, metrics = train(state, batch, jax.random.PRNGKey(i))
        assert all(np.isfinite(v) for v in jax.device_get(metrics).values())
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.params))


def test_replay_holds_the_relabelled_stream_at_true_steps(expected_run):
    """Each stored record is the observation of its own step, its executed age reproduces the
    applied action that the next observation reveals, and ``prev_age`` is the previous age."""
    _, state, _ = expected_run
    data = jax.device_get(state.replay.data)
    n = int(state.replay.filled)
    valid = data["valid"][:, :n]
    assert valid.mean() > 0.6
    obs, first = data["obs"][:, :n], data["is_first"][:, :n]
    for env in range(valid.shape[0]):
        step = -1
        for t in range(n):
            if not valid[env, t]:
                continue
            step = 0 if first[env, t] else step + 1
            assert obs[env, t, -1] == step  # LinearEnv's observation ends with its step index
            if t + 1 < n and valid[env, t + 1] and not data["is_last"][env, t]:
                window = age_window(
                    jnp.asarray(data["action_buffer"][env, t]),
                    jnp.asarray(data["action"][env, t]),
                    2,
                )
                applied = take_age(window, jnp.asarray(data["executed_age"][env, t]))
                np.testing.assert_allclose(obs[env, t + 1, 2:4], applied, atol=1e-6)
                assert data["prev_age"][env, t + 1] == data["executed_age"][env, t]
            if first[env, t]:
                assert data["prev_age"][env, t] == 0


def test_acting_carry_tracks_the_wrapper(expected_run):
    _, state, _ = expected_run
    env = state.env.inner
    keep = ~np.asarray(env.first)
    history = np.asarray(state.act.history[:, 1:])
    np.testing.assert_allclose(history[keep], np.asarray(env.obs.action_buffer)[keep])
    np.testing.assert_array_equal(state.act.report[keep], env.obs.executed_age[keep])


def test_online_delay_estimate_is_a_pmf_near_the_truth(expected_run):
    loop, state, _ = expected_run
    pmf = np.asarray(loop.agent.delay_input(state.train))
    assert pmf.shape == (3,) and abs(pmf.sum() - 1) < 1e-5 and np.all(pmf >= 0)
    assert np.abs(pmf - 1 / 3).max() < 0.2  # a few hundred reports of U[0, 2]


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (dict(method="oracle"), "unknown method"),
        (dict(method="expected", model="magic"), "execution model"),
        (dict(train_actions="sometimes"), "train_actions"),
        (dict(dmax_action=2, true_pmf=(0.5, 0.5)), "pmf"),
        (dict(K=0), "K must be"),
        (dict(dmax_obs=-1), "dmax_obs"),
    ],
)
def test_bad_configurations_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DelayedDreamer(CFG, OBS, 2, **kwargs)


def test_loop_refuses_an_agent_built_for_other_delays():
    env = DelayedEnv(LinearEnv(action_size=2), DelayConfig(obs_delay=uniform(1)))
    agent = DelayedDreamer(CFG, (5,), 2, method="dreamer", dmax_obs=2)
    with pytest.raises(ValueError, match="dmax_obs=2"):
        DelayedLoop(agent, delayed_envs(env, 2), LoopConfig(num_envs=2, train_ratio=24))


@pytest.mark.parametrize(("K", "model"), [(2, "exact"), (3, "paper"), (3, "collapsed")])
def test_with_a_constant_action_delay_the_expected_filter_is_the_executed_path(K, model):
    """All weight on one path: the branch tree (shared noise across branches) must give the
    plain filter driven by the executed actions ``a_{k-2}``, whatever K and the model."""
    agent = DelayedDreamer(
        CFG, OBS, 2, method="expected", dmax_obs=1, dmax_action=2, K=K, model=model
    )
    state = agent.init(jax.random.PRNGKey(7))
    batch = _batch(agent, 2, 1 + CFG.batch_length, seed=8, dmax_a=2)
    batch["executed_age"] = jnp.full_like(batch["executed_age"], 2)
    batch["prev_age"] = jnp.full_like(batch["prev_age"], 2)
    # One issued sequence a_{-N} .. a_{L-1}: every record's buffer is the N actions before it.
    L, N = batch["action"].shape[1], agent.buffer_size
    issued = jax.random.normal(jax.random.PRNGKey(6), (2, N + L, 2))
    batch["action"] = issued[:, N:]
    batch["action_buffer"] = jnp.stack([issued[:, k : k + N] for k in range(L)], 1)
    params, rssm, key = state.params, agent.rssm, jax.random.PRNGKey(9)
    start = RSSMState(
        jax.random.normal(jax.random.PRNGKey(4), (2, CFG.deter)),
        jax.nn.one_hot(batch["stoch"][:, 0], CFG.classes),
    )
    tokens = agent._flat_apply("enc", params["enc"], batch["obs"][:, 1:])
    post, post_probs, prior = agent.observe(params, start, tokens, batch, key, constant(2))
    executed = batch["action_buffer"][:, :-1, -2]  # a_{k-2} for window step k
    _, want, logits = rssm.observe(
        params["rssm"], start, tokens, executed, batch["is_first"][:, 1:], key
    )
    want_prior = unimix(rssm.prior(params["rssm"], want.deter), CFG.unimix)
    np.testing.assert_allclose(post.deter, want.deter, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(post.stoch, want.stoch, atol=1e-6)
    np.testing.assert_allclose(post_probs, unimix(logits, CFG.unimix), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(prior, want_prior, rtol=1e-5, atol=1e-7)
