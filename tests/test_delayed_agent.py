"""Delay-aware DreamerV3: every method against plain DreamerV3 without delays, the expected prior
by hand, end-to-end runs on a delayed task, and the replayed stream against the wrapper."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax.delays import DelayConfig, DelayedEnv, constant, uniform
from delayjax.dreamer import Dreamer, preset
from delayjax.dreamer.beliefs import age_window, take_age
from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.rssm import RSSMState
from delayjax.envs import LinearEnv
from delayjax.methods import delayed_dreamer
from delayjax.training import Loop, LoopConfig, delayed_envs
from tests.reports import true_reports

OBS = (7,)
CFG = preset("debug", batch_length=6, imag_length=3)


def _with_ages(batch: dict, dmax_a: int, seed: int) -> dict:
    """``batch`` with the ages of a sampled execution (uniform delays) that agree with its
    ``is_first``: ``prev_age[k] = executed_age[k - 1]``, and ``e_{k-1} = 0`` where record ``k``
    is first (step ``k - 1``, from record ``k - 1`` to ``k``, starts the episode)."""
    rng = np.random.default_rng(seed + 1000)
    first = np.asarray(batch["is_first"])
    B, L = first.shape
    pmf = np.full(dmax_a + 1, 1.0 / (dmax_a + 1))
    ages = np.stack(
        [
            true_reports(
                rng, pmf, L + 1, 0 if first[b, 0] else None, np.r_[first[b, 1:], False, False], 1
            )
            for b in range(B)
        ]
    )  # [B, L + 1]: e_{k-1} for k = 0..L
    return dict(
        batch,
        prev_age=jnp.asarray(ages[:, :-1], jnp.int32),
        executed_age=jnp.asarray(ages[:, 1:], jnp.int32),
    )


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
    if "prev_age" in out:
        out = _with_ages(out, dmax_a, seed)
    if "action_buffer" in out:  # one issued sequence: each buffer holds the N actions before it
        N = out["action_buffer"].shape[2]
        issued = jnp.asarray(rng.normal(size=(B, N + L, out["action"].shape[-1])), jnp.float32)
        out["action"] = issued[:, N:]
        out["action_buffer"] = jnp.stack([issued[:, k : k + N] for k in range(L)], 1)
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
    agent = delayed_dreamer(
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
    """The executed-age chain in float64, written out from its definition (docs/design.md §3.3)."""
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
    agent = delayed_dreamer(
        CFG, OBS, 2, method="expected", dmax_obs=dmax_o, dmax_action=dmax_a, K=1
    )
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
    tokens = agent.apply_flat("enc", params["enc"], rest["obs"])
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
    agent = delayed_dreamer(CFG, (5,), 2, method=method, dmax_obs=2, dmax_action=2, **kwargs)
    config = LoopConfig(num_envs=2, train_ratio=24, capacity=128, blocks_per_chunk=25)
    loop = Loop(agent, delayed_envs(env, 2), config)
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
    agent = delayed_dreamer(CFG, OBS, 2, method="expected", dmax_obs=2, dmax_action=2, **kwargs)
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
        (dict(method="oracle"), "not a delay-aware"),
        (dict(method="expected", model="magic"), "execution model"),
        (dict(train_actions="sometimes"), "train_actions"),
        (dict(dmax_action=2, true_pmf=(0.5, 0.5)), "pmf"),
        (dict(K=0), "K must be"),
        (dict(dmax_obs=-1), "dmax_obs"),
    ],
)
def test_bad_configurations_are_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        delayed_dreamer(CFG, OBS, 2, **kwargs)


def test_loop_refuses_an_agent_built_for_other_delays():
    env = DelayedEnv(LinearEnv(action_size=2), DelayConfig(obs_delay=uniform(1)))
    agent = delayed_dreamer(CFG, (5,), 2, method="dreamer", dmax_obs=2)
    with pytest.raises(ValueError, match="dmax_obs=2"):
        Loop(agent, delayed_envs(env, 2), LoopConfig(num_envs=2, train_ratio=24))


@pytest.mark.parametrize(("K", "model"), [(2, "exact"), (3, "paper"), (3, "collapsed")])
def test_with_a_constant_action_delay_the_expected_filter_is_the_executed_path(K, model):
    """All weight on one path: the branch tree (shared noise across branches) must give the
    plain filter driven by the executed actions ``a_{k-2}``, whatever K and the model."""
    agent = delayed_dreamer(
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
    tokens = agent.apply_flat("enc", params["enc"], batch["obs"][:, 1:])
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


# -- issue 21: episode starts, one filter for acting and training, the readings ---------------


def _episode_batch(agent, B, L, r, seed):
    """A window ``[B, L]`` whose episode starts at record ``r`` (``is_first``, ``prev_age = 0``,
    the wrapper's zeroed buffer entries before the start) and no other start."""
    batch = _batch(agent, B, L, seed=seed, dmax_a=agent.dmax_action, first=False)
    N = agent.buffer_size
    first = jnp.zeros((B, L), bool).at[:, r].set(True)
    k = jnp.arange(L)[:, None] - N + jnp.arange(N)[None]  # record index of each buffer entry
    stale = (jnp.arange(L)[:, None] >= r) & (k < r)
    batch = dict(
        batch,
        is_first=first,
        action_buffer=jnp.where(stale[None, :, :, None], 0.0, batch["action_buffer"]),
    )
    return _with_ages(batch, agent.dmax_action, seed)


def _renoise(agent, B, T, seed):
    c = agent.config
    return jax.random.gumbel(jax.random.PRNGKey(seed), (B, T, c.stoch, c.classes))


RESTART_CASES = [
    (model, K, "closed_loop") for model in ("paper", "exact", "collapsed") for K in (2, 4)
] + [("exact", 4, "open_loop")]


@pytest.mark.parametrize(("model", "K", "prior"), RESTART_CASES)
def test_an_episode_start_inside_a_block_restarts_the_filter(model, K, prior):
    """Actions issued before an episode start change nothing at or after it (bitwise, float32),
    and from the start on the filter is that of a window that begins at the start."""
    agent = delayed_dreamer(
        CFG, OBS, 2, method="expected", dmax_obs=1, dmax_action=2, K=K, model=model, prior=prior
    )
    state = agent.init(jax.random.PRNGKey(1))
    B, L, r = 2, 11, 4  # record 4 starts the episode: filter step 3, inside a block for K = 2, 4
    batch = _episode_batch(agent, B, L, r, seed=5)
    params, pmf = state.params, jnp.asarray([0.5, 0.3, 0.2])
    start = RSSMState(
        jax.random.normal(jax.random.PRNGKey(4), (B, CFG.deter)),
        jax.nn.one_hot(batch["stoch"][:, 0], CFG.classes),
    )
    noise = _renoise(agent, B, L - 1, 7)
    open_noise = _renoise(agent, B, L - 1, 8)
    run = jax.jit(
        lambda b, s, n, o: agent.observe_noise(
            params, s, agent.apply_flat("enc", params["enc"], b["obs"][:, 1:]), b, pmf, n, o
        )
    )
    base = run(batch, start, noise, open_noise)
    rng = np.random.default_rng(0)
    other = dict(batch, action=batch["action"].at[:, :r].set(rng.normal(size=(B, r, 2))))
    buf = np.asarray(batch["action_buffer"]).copy()
    buf[:, :r] = rng.normal(size=buf[:, :r].shape)  # the old episode's records hold other actions
    other["action_buffer"] = jnp.asarray(buf)
    changed = run(other, start, noise, open_noise)
    s = r - 1  # the filter step that produces record r
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(changed), strict=True):
        np.testing.assert_array_equal(np.asarray(a)[:, s:], np.asarray(b)[:, s:])
    assert not np.allclose(base[0].deter[:, s - 1], changed[0].deter[:, s - 1])
    # The window that begins at the start (its record 1 is the first record), same noise.
    tail = jax.tree.map(lambda x: x[:, s:], batch)
    fresh = run(tail, jax.tree.map(lambda x: x[::-1], start), noise[:, s:], open_noise[:, s:])
    for a, b in zip(jax.tree.leaves(base), jax.tree.leaves(fresh), strict=True):
        np.testing.assert_allclose(np.asarray(a)[:, s:], np.asarray(b), rtol=1e-5, atol=1e-6)


# One case: the tree's remat is tested per model in test_expected.py; here the agent's wiring
# (the filter and, through prior="open_loop", the open-loop prior's call of the tree).
@pytest.mark.parametrize(("model", "K", "prior"), [("paper", 2, "open_loop")])
def test_remat_filter_has_the_same_values_and_gradients(model, K, prior):
    """``remat=True`` recomputes the delay tree in the backward pass: the filter's outputs and
    their gradient with respect to the RSSM are those of the kept tree."""
    kw = dict(method="expected", dmax_obs=1, dmax_action=2, K=K, model=model, prior=prior)
    agents = [delayed_dreamer(CFG, OBS, 2, remat=r, **kw) for r in (False, True)]
    state = agents[0].init(jax.random.PRNGKey(2))
    B, L = 2, 9
    batch = _episode_batch(agents[0], B, L, 3, seed=6)
    pmf = jnp.asarray([0.5, 0.3, 0.2])
    start = agents[0].rssm.initial(B)
    noise, open_noise = _renoise(agents[0], B, L - 1, 9), _renoise(agents[0], B, L - 1, 10)
    tokens = agents[0].apply_flat("enc", state.params["enc"], batch["obs"][:, 1:])
    probe = jax.random.normal(jax.random.PRNGKey(11), (B, L - 1, CFG.stoch, CFG.classes))

    def loss(rssm, agent):
        params = dict(state.params, rssm=rssm)
        post, post_p, prior_p = agent.observe_noise(
            params, start, tokens, batch, pmf, noise, open_noise
        )
        return jnp.sum(post_p * probe) + jnp.sum(prior_p**2) + jnp.sum(post.deter**2)

    (v0, g0), (v1, g1) = (
        jax.jit(jax.value_and_grad(lambda p, a=a: loss(p, a)))(state.params["rssm"]) for a in agents
    )
    np.testing.assert_allclose(v1, v0, rtol=1e-6)
    for a, b in zip(jax.tree.leaves(g1), jax.tree.leaves(g0), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)
    assert max(float(jnp.abs(g).max()) for g in jax.tree.leaves(g0)) > 1e-3
    with pytest.raises(ValueError, match="remat must be True or False"):
        delayed_dreamer(CFG, OBS, 2, remat=1, **kw)


ACT_CASES = [
    dict(method="dreamer"),
    dict(method="extended"),
    dict(method="latent"),
    dict(method="expected", K=1, model="exact"),
    dict(method="expected", K=1, model="paper"),
    dict(method="expected", K=1, model="collapsed"),
    dict(method="expected", K=1, model="exact", train_actions="executed"),
]


@pytest.mark.parametrize("kwargs", ACT_CASES, ids=lambda k: "-".join(map(str, k.values())))
def test_the_acting_filter_is_the_training_filter(kwargs):
    """With a constant observation delay every decision holds at most one new observation: the
    acting carry's posterior at each held observation equals the training filter's over the
    released stream, given the same noise (float32; K = 1)."""
    E, steps, G = 3, 16, 3
    env = DelayedEnv(
        LinearEnv(action_size=2, episode_length=5),
        DelayConfig(obs_delay=constant(2, 2), action_delay=uniform(2)),
    )
    agent = delayed_dreamer(CFG, (5,), 2, dmax_obs=2, dmax_action=2, **kwargs)
    params = agent.init(jax.random.PRNGKey(2)).params
    pmf = jnp.asarray([0.2, 0.5, 0.3])
    env_state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(0), E))
    carry = agent.act_initial(E)
    act = jax.jit(agent.act, static_argnames=("explore",))
    step = jax.jit(jax.vmap(env.step))
    c = agent.config
    held_noise, held_posts, records = {}, [], []
    episode = np.full(E, -1)
    for t in range(steps):
        key = jax.random.PRNGKey(100 + t)
        first = np.asarray(env_state.first)
        episode = episode + first
        action, new = act(params, carry, env_state.obs, env_state.first, key, delay=pmf)
        fresh = first | (np.asarray(new.held_at) != np.asarray(carry.held_at))
        k_filter = jax.random.split(key, 3)[0]
        noise = np.asarray(
            jax.random.gumbel(jax.random.split(k_filter, G)[0], (E, c.stoch, c.classes))
        )
        for e in np.flatnonzero(fresh):
            at = (int(episode[e]), int(new.held_at[e]))
            held_noise[e, at] = noise[e]
            held_posts.append((e, at, np.asarray(new.post.deter[e]), np.asarray(new.post.stoch[e])))
        carry = new
        env_state = step(env_state, jnp.clip(action, -1, 1))
        records.append(agent.stream_record(env_state.record))
    batch = jax.tree.map(lambda *x: jnp.stack(x, 1), *records)  # [E, steps]
    where, count = {}, np.full(E, -1)
    for j in range(steps):
        for e in range(E):
            count[e] += bool(batch["is_first"][e, j])
            if batch["valid"][e, j]:
                where[e, (int(count[e]), int(records[j]["obs"][e, -1]))] = j
    noise = np.asarray(_renoise(agent, E, steps - 1, 9)).copy()
    for (e, at), value in held_noise.items():
        if (e, at) in where and where[e, at] >= 1:
            noise[e, where[e, at] - 1] = value  # filter step j - 1 produces record j
    tokens = agent.apply_flat("enc", params["enc"], batch["obs"][:, 1:])
    start = agent.rssm.initial(E)
    post, _, _ = agent.observe_noise(params, start, tokens, batch, pmf, jnp.asarray(noise))
    compared = 0
    for e, at, deter, stoch in held_posts:
        j = where.get((e, at))
        if j is None or j < 1:
            continue
        np.testing.assert_allclose(post.deter[e, j - 1], deter, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(post.stoch[e, j - 1].argmax(-1), stoch.argmax(-1))
        compared += 1
    assert compared >= 2 * E  # several held observations of every environment, episode starts too


@pytest.mark.parametrize("model", ["exact", "paper"])
def test_open_loop_acting_runs_the_training_chain(model):
    """Issue 39: under the open-loop prior the posterior chain is the ``K = 1`` filter in
    training, so acting must run it too. With a random observation delay (several new
    observations in one decision, skipped steps) the held posteriors of ``K = 2`` open-loop
    acting equal, at every decision, those of ``K = 1`` closed-loop acting (whose filter is
    the training one: ``test_the_acting_filter_is_the_training_filter``) on the same stream,
    keys and actions."""
    E, steps = 3, 18
    env = DelayedEnv(
        LinearEnv(action_size=2, episode_length=7),
        DelayConfig(obs_delay=uniform(3), action_delay=uniform(2)),
    )
    kw = dict(method="expected", dmax_obs=3, dmax_action=2, model=model)
    opened = delayed_dreamer(CFG, (5,), 2, K=2, prior="open_loop", **kw)
    closed = delayed_dreamer(CFG, (5,), 2, K=1, prior="closed_loop", **kw)
    params = opened.init(jax.random.PRNGKey(3)).params
    pmf = jnp.asarray([0.3, 0.4, 0.3])
    env_state = jax.vmap(env.reset)(jax.random.split(jax.random.PRNGKey(1), E))
    carries = [a.act_initial(E) for a in (opened, closed)]
    perceive = [jax.jit(a.perceive) for a in (opened, closed)]
    step = jax.jit(jax.vmap(env.step))
    rng = np.random.default_rng(0)
    widest = 0
    for t in range(steps):
        key = jax.random.PRNGKey(200 + t)
        obs, first = env_state.obs, env_state.first
        (_, a), (_, b) = (
            f(params, c, obs, first, key, pmf) for f, c in zip(perceive, carries, strict=True)
        )
        gap = np.where(env_state.first, 1, np.asarray(a.held_at) - np.asarray(carries[0].held_at))
        widest = max(widest, int(gap.max()))
        np.testing.assert_allclose(a.post.deter, b.post.deter, rtol=1e-5, atol=1e-6)
        np.testing.assert_array_equal(a.post.stoch, b.post.stoch)
        action = jnp.asarray(rng.uniform(-1, 1, (E, 2)), jnp.float32)
        carries = [opened.issue(a, action), closed.issue(b, action)]
        env_state = step(env_state, action)
    assert widest >= 2  # some decision held two or more new observations


def _open_case(dmax_a: int, K: int, prior: str, model: str = "exact", seed: int = 0):
    agent = delayed_dreamer(
        CFG, OBS, 2, method="expected", dmax_obs=1, dmax_action=dmax_a, K=K, model=model,
        prior=prior,
    )  # fmt: skip
    params = agent.init(jax.random.PRNGKey(seed)).params
    B, L = 2, 8
    batch = _batch(agent, B, L, seed=20 + seed, dmax_a=dmax_a, first=False)
    start = RSSMState(
        jax.random.normal(jax.random.PRNGKey(4), (B, CFG.deter)),
        jax.nn.one_hot(batch["stoch"][:, 0], CFG.classes),
    )
    tokens = agent.apply_flat("enc", params["enc"], batch["obs"][:, 1:])
    noise, open_noise = _renoise(agent, B, L - 1, 1), _renoise(agent, B, L - 1, 2)
    pmf = jnp.asarray(np.random.default_rng(seed).dirichlet(np.ones(dmax_a + 1)), jnp.float32)
    out = agent.observe_noise(params, start, tokens, batch, pmf, noise, open_noise)
    return agent, params, batch, start, open_noise, pmf, out


def test_open_and_closed_loop_priors_coincide_at_K1():
    """The mixture readings coincide at K = 1; Eq. 3's ``p(z | h̄)`` differs from the mixture
    in its prior only."""
    *_, closed = _open_case(2, 1, "closed_loop")
    *_, opened = _open_case(2, 1, "open_loop")
    *_, eq3 = _open_case(2, 1, "open_loop_eq3")
    for a, b in zip(jax.tree.leaves(closed), jax.tree.leaves(opened), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(closed[:2]), jax.tree.leaves(eq3[:2]), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    assert not np.allclose(closed[2], eq3[2], atol=1e-4)


OPEN_CASES = [
    (0, 3, "open_loop", "exact"),
    (2, 3, "open_loop", "exact"),
    (2, 2, "open_loop_eq3", "exact"),
    (1, 3, "open_loop", "paper"),
]


@pytest.mark.parametrize(("dmax_a", "K", "prior", "model"), OPEN_CASES)
def test_open_loop_prior_equals_an_enumeration_of_imagined_paths(dmax_a, K, prior, model):
    """From the posterior before each block, every age path imagined with the prior (``z``
    sampled with the level's noise) that agrees with the block's reports; the level's prior is
    the path-weighted mixture of the priors, or ``p(z | h̄)``. With ``dmax_a = 0`` this is
    DreamerV3's K-step open-loop prior."""
    agent, params, batch, start, open_noise, pmf, (post, _, got) = _open_case(
        dmax_a, K, prior, model
    )
    rssm, p, d = agent.rssm, params["rssm"], dmax_a
    trans = _chain(np.asarray(pmf, np.float64))
    raw = np.asarray([pmf[i] * np.prod(1 - np.asarray(pmf)[:i]) for i in range(d + 1)])
    marginal = raw / raw.sum()
    N, T = agent.buffer_size, got.shape[1]
    issued = np.concatenate([batch["action_buffer"][:, 0, N - d :], batch["action"][:, :-1]], 1)
    for b in range(2):
        for j in range(0, T, K):
            s0 = (
                (start.deter[b], start.stoch[b])
                if j == 0
                else (post.deter[b, j - 1], post.stoch[b, j - 1])
            )
            first = np.eye(d + 1)[int(batch["prev_age"][b, j])] @ trans
            for lvl in range(min(K, T - j)):
                mix, hbar, total = 0.0, 0.0, 0.0
                for path in itertools.product(range(d + 1), repeat=lvl + 1):
                    if model == "paper":
                        w = np.prod(marginal[list(path)])
                    else:
                        w = first[path[0]] * np.prod(
                            [trans[x, y] for x, y in itertools.pairwise(path)]
                        )
                    # every step's report e_{k-1} is known: the paths keep to it
                    reported = [int(batch["prev_age"][b, j + i]) for i in range(1, lvl + 1)]
                    if list(path[:-1]) != reported:
                        w = 0.0
                    total += w
                    if w == 0:
                        continue
                    deter, stoch = s0
                    for i, e in enumerate(path):
                        a = jnp.asarray(issued[b, j + i + d - e])
                        deter = rssm.core(p, deter[None], stoch[None], a[None])[0]
                        probs = unimix(rssm.prior(p, deter), CFG.unimix)
                        stoch = rssm.sample_noise(probs, open_noise[b, j + i])
                    mix = mix + w * np.asarray(probs, np.float64)
                    hbar = hbar + w * np.asarray(deter, np.float64)
                mix, hbar = mix / total, hbar / total
                if prior == "open_loop_eq3":
                    h = jnp.asarray(hbar, jnp.float32)
                    mix = np.asarray(unimix(rssm.prior(p, h), CFG.unimix))
                np.testing.assert_allclose(got[b, j + lvl], mix, rtol=2e-5, atol=2e-6)


def test_expected_state_mean_is_the_mixture_and_sample_its_one_hot_draw():
    kw = dict(method="expected", dmax_obs=2, dmax_action=2, K=1)
    mean_agent = delayed_dreamer(CFG, OBS, 2, expected_state="mean", **kw)
    sample_agent = delayed_dreamer(CFG, OBS, 2, expected_state="sample", **kw)
    params = mean_agent.init(jax.random.PRNGKey(3)).params
    p, rssm, E, H, d = params["rssm"], mean_agent.rssm, 3, 2, 2
    post = RSSMState(
        jax.random.normal(jax.random.PRNGKey(1), (E, CFG.deter)),
        jax.nn.one_hot(
            jax.random.randint(jax.random.PRNGKey(2), (E, CFG.stoch), 0, CFG.classes), CFG.classes
        ),
    )
    issued = jax.random.normal(jax.random.PRNGKey(5), (E, d + H, 2))
    report, key = jnp.array([0, 2, 1]), jax.random.PRNGKey(6)
    pmf = jnp.asarray([0.3, 0.3, 0.4])
    mean = mean_agent._expected_now(p, post, issued, report, key, pmf)
    sample = sample_agent._expected_now(p, post, issued, report, key, pmf)
    trans = _chain(np.asarray(pmf, np.float64))
    noise = jax.random.gumbel(jax.random.split(key, H)[0], (E, CFG.stoch, CFG.classes))
    for b in range(E):
        w = trans[int(report[b])]
        mix, hbar = 0.0, 0.0
        for e in range(d + 1):
            h = rssm.core(p, post.deter[b : b + 1], post.stoch[b : b + 1], issued[b, d - e][None])[
                0
            ]
            mix = mix + w[e] * np.asarray(unimix(rssm.prior(p, h), CFG.unimix), np.float64)
            hbar = hbar + w[e] * np.asarray(h, np.float64)
        np.testing.assert_allclose(mean.stoch[b, 0], mix, rtol=2e-5, atol=1e-6)
        np.testing.assert_allclose(sample.deter[b, 0], hbar, rtol=1e-4, atol=1e-5)
        want = np.argmax(np.log(mix) + np.asarray(noise[b]), -1)
        np.testing.assert_array_equal(np.asarray(sample.stoch[b, 0]).argmax(-1), want)
    s = np.asarray(sample.stoch)
    # one-hot at every level (up to the straight-through estimator's float32 rounding)
    np.testing.assert_allclose(s, np.round(s), atol=1e-6)
    np.testing.assert_allclose(s.sum(-1), 1.0, atol=1e-6)
    assert np.all(np.asarray(mean.stoch).max(-1) < 1) and not np.allclose(
        mean.deter[:, 1], sample.deter[:, 1]
    )
