"""The fidelity benchmark's pieces against independent references, its machinery end to end on a
tiny delayed LinearEnv, and the check that the executed upper bound beats dreamer there."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from delayjax.delays import DelayConfig, DelayedEnv, constant, uniform
from delayjax.dreamer import (
    preset,
    world_model_init,
    world_model_loss,
    world_model_loss_grad_variance,
    world_model_update,
)
from delayjax.dreamer.world_model import WORLD_MODEL
from delayjax.envs import LinearEnv
from delayjax.methods import delayed_dreamer
from experiments.fidelity import bench, report, variants
from experiments.fidelity import data as fdata

CFG = preset("debug")


def _record(delay: DelayConfig, key: int, envs: int, steps: int, length: int = 12):
    env = DelayedEnv(LinearEnv(action_size=1, episode_length=length), delay)
    rec = jax.jit(fdata.record, static_argnums=(0, 1, 3, 4))
    return rec(env, fdata.Behaviour(), jax.random.key(key), envs, steps)


@pytest.fixture(scope="module")
def episodes():
    return _record(DelayConfig(obs_delay=uniform(2), action_delay=uniform(2)), 0, 3, 40)


def test_the_recording_is_what_the_wrapper_showed(episodes):
    """LinearEnv's observation is ``(x_t, u_{t-1}, t)``: the held observation is the true one
    ``age`` steps back, the stream's records are the true observations in order, and the
    executed action is the issued one of the recorded age."""
    true = np.asarray(episodes.true_obs)
    held = np.asarray(episodes.view.latest)
    age = np.asarray(episodes.view.age)
    live = np.asarray(episodes.live)
    E, L = live.shape
    seen = 0
    for e in range(E):
        for t in range(L):
            if live[e, t] and age[e, t] <= true[e, t, -1]:
                assert np.allclose(held[e, t], true[e, t - age[e, t]])
                seen += 1
    assert seen > E * L // 2
    stream = episodes.stream
    valid = np.asarray(stream["valid"])
    assert np.all(np.asarray(stream["obs"])[valid][:, -1] >= 0)
    # u_t, the executed action of step t, is in o_{t+1}; the issued one of age e_t was a_{t-e_t}.
    act = np.asarray(episodes.action)[..., 0]
    ages = np.asarray(episodes.true_age)
    checked = 0
    for e in range(E):
        for t in range(1, L - 1):
            k = int(true[e, t + 1, -1])  # episode step of o_{t+1}
            if live[e, t + 1] and k >= 1 and k - 1 - ages[e, t] >= 0:
                assert np.isclose(true[e, t + 1, 1], act[e, t - ages[e, t]], atol=1e-6)
                checked += 1
    assert checked > E * L // 3


def test_recent_ages_and_windows_are_slices():
    rng = np.random.default_rng(1)
    ages = rng.integers(0, 5, (3, 9)).astype(np.int32)
    got = np.asarray(fdata.recent_ages(jnp.asarray(ages), 4))
    for e in range(3):
        for t in range(9):
            want = [ages[e, t - 4 + i] if t - 4 + i >= 0 else 0 for i in range(4)]
            assert got[e, t].tolist() == want
    stream = dict(valid=jnp.asarray(rng.random((3, 20)) > 0.2), x=jnp.asarray(rng.random((3, 20))))
    w = fdata.windows(stream, jax.random.key(2), 7, 5, lo=2)
    x = np.asarray(stream["x"])
    for row in np.asarray(w["x"]):
        hits = [(e, s) for e in range(3) for s in range(2, 15) if np.allclose(x[e, s : s + 6], row)]
        assert hits
    with pytest.raises(ValueError, match="do not fit"):
        fdata.windows(stream, jax.random.key(0), 2, 19, lo=2)


def test_by_age_interval_and_scale_match_numpy():
    rng = np.random.default_rng(3)
    err, age = rng.random((4, 30)), rng.integers(0, 3, (4, 30))
    live = rng.random((4, 30)) > 0.3
    got = bench.by_age(err, age, live, 3)
    for w in range(3):
        assert np.isclose(got[w], err[live & (age == w)].mean())
    assert np.isnan(got[3])
    x = rng.normal(size=5)
    m, h = report.interval(x)
    lo, hi = stats.t.interval(0.95, 4, loc=x.mean(), scale=stats.sem(x))
    assert np.isclose(m - h, lo) and np.isclose(m + h, hi)
    assert report.below([1.0, 1.1, 0.9], [3.0, 3.1, 2.9]) and not report.below([1, 2, 3], [2, 3, 4])


def test_paired_difference_is_scipys_paired_t_interval():
    rng = np.random.default_rng(11)
    shared = rng.normal(size=5) * 3.0  # what the seeds share: large against the difference
    a, b = shared + rng.normal(size=5) * 0.1, shared + 0.5 + rng.normal(size=5) * 0.1
    m, h = report.paired(a, b)
    ci = stats.ttest_rel(a, b).confidence_interval(0.95)
    assert np.isclose(m - h, ci.low) and np.isclose(m + h, ci.high)
    assert not report.below(a, b)  # the unpaired intervals overlap ...
    assert report.paired_mark(a, b).endswith("▼")  # ... the paired one is below zero
    assert report.paired_mark(b, a).endswith("▲")
    assert report.paired_sign(a, b) == -1 and report.paired_sign(b, a) == 1
    assert not report.paired_mark([1.0, 2.0, 3.0], [1.1, 1.9, 3.05]).endswith(("▼", "▲"))
    with pytest.raises(ValueError, match="different shapes"):
        report.paired([1.0, 2.0], [1.0, 2.0, 3.0])


def test_the_share_of_the_gap_is_given_only_for_a_resolved_gap():
    """A share of the dreamer-to-executed gap is a ratio of two noisy differences: the report
    gives it where ``executed`` is below ``dreamer`` paired by seed, and says so otherwise."""
    rng = np.random.default_rng(12)
    shared = rng.uniform(0.15, 0.25, size=4)  # what the seeds share

    def cell(executed_gain):
        present = dict(dreamer=shared, latent=shared - 0.01, executed=shared - executed_gain,
                       **{"expected-exact-K1": shared - 0.02})  # fmt: skip
        return {k: {"mean": {"present": list(v + rng.normal(size=4) * 1e-3)}}
                for k, v in present.items()}  # fmt: skip

    resolved = cell(0.04)
    m = {k: np.mean(v["mean"]["present"]) for k, v in resolved.items()}
    share = (m["dreamer"] - m["expected-exact-K1"]) / (m["dreamer"] - m["executed"])
    (line,) = [a for a in report.answers(resolved) if "Gap from" in a]
    assert line.endswith(f"closed by `expected-exact-K1`: {100 * share:.0f}%.")
    for unresolved in (cell(0.0), cell(-0.03)):  # executed no better, or worse
        text = "\n".join(report.answers(unresolved))
        assert "Gap from" not in text and "is **not measurably better** than `dreamer`" in text


def _agent(method="dreamer", delay=None, **kw):
    delay = delay or DelayConfig(obs_delay=uniform(2), action_delay=uniform(2))
    return delayed_dreamer(
        CFG, (3,), 1, method=method, dmax_obs=delay.dmax_obs, dmax_action=delay.dmax_action,
        true_pmf=delay.action_delay, **kw,
    )  # fmt: skip


def _batch(agent, episodes, key=0):
    w = fdata.windows(episodes.stream, jax.random.key(key), 4, 8, agent.dmax_obs)
    return fdata.with_latent(w, CFG.deter, CFG.stoch, CFG.compute_dtype)


@pytest.mark.parametrize("method", ["expected"])
def test_world_model_loss_is_the_world_model_part_of_the_full_loss(episodes, method):
    agent = _agent(method, K=2)
    state = agent.init(jax.random.key(1))
    batch, key = _batch(agent, episodes), jax.random.key(4)
    pmf = agent.delay_input(state)
    full = jax.jit(
        lambda: agent.loss(state.params, state.slow_critic, state.retnorm, batch, key, pmf)
    )
    losses = full()[1][0]
    k_obs = jax.random.split(key)[0]  # the full loss filters with the first half of its key
    wm = {m: state.params[m] for m in WORLD_MODEL}
    total, terms = jax.jit(lambda: world_model_loss(agent, wm, batch, k_obs, pmf))()
    for name in ("rec", "rew", "con", "dyn", "rep"):
        assert np.isclose(terms[name], getattr(losses, name), rtol=1e-5), name
    c = CFG
    want = (c.rec_scale * losses.rec + c.rew_scale * losses.rew + c.con_scale * losses.con
            + c.dyn_scale * losses.dyn + c.rep_scale * losses.rep)  # fmt: skip
    assert np.isclose(total, want, rtol=1e-5)
    assert terms["dyn_raw"] <= terms["dyn"] + 1e-6  # free bits only raise it


def test_world_model_update_trains_only_the_world_model_and_lowers_its_loss(episodes):
    agent = _agent("dreamer")
    state = world_model_init(agent, jax.random.key(0))
    assert set(state.params) == set(WORLD_MODEL)
    batch, pmf = _batch(agent, episodes), agent.delay_input(None)
    step = jax.jit(lambda s, k: world_model_update(agent, s, batch, k, pmf))
    first = None
    for i in range(30):
        state, metrics = step(state, jax.random.key(i))
        first = first if first is not None else float(metrics["loss"])
    assert int(state.updates) == 30
    assert float(metrics["loss"]) < 0.8 * first


def test_grad_variance_reports_the_loss_terms_of_its_micro_batches(episodes):
    """Each term is the mean of ``world_model_loss`` over the micro-batches with their keys, and
    the variance is that of the separately taken micro-batch gradients (float64 numpy)."""
    agent = _agent("latent")
    params = world_model_init(agent, jax.random.key(2)).params
    batch, pmf, key, M = (
        _batch(agent, episodes, key=3),
        agent.delay_input(None),
        jax.random.key(5),
        2,
    )
    got = jax.jit(lambda: world_model_loss_grad_variance(agent, params, batch, key, M, pmf))()
    keys = jax.random.split(key, M)
    micro = [jax.tree.map(lambda x, m=m: x[m * 2 : (m + 1) * 2], batch) for m in range(M)]
    f = jax.jit(
        jax.value_and_grad(lambda p, b, k: world_model_loss(agent, p, b, k, pmf), has_aux=True)
    )
    outs = [f(params, b, k) for b, k in zip(micro, keys, strict=True)]
    for name in ("rec", "rew", "con", "dyn", "rep", "dyn_raw", "loss"):
        want = np.mean([float(o[0][1][name]) for o in outs])
        assert np.isclose(float(got[name]), want, rtol=1e-4), name
    flat = [np.concatenate([np.ravel(np.asarray(g, np.float64)) for g in jax.tree.leaves(o[1])])
            for o in outs]  # fmt: skip
    assert np.isclose(float(got["grad_var"]), np.sum(np.var(np.stack(flat), 0, ddof=1)), rtol=1e-3)


@pytest.mark.parametrize("method", ["latent", "expected"])
def test_perceive_then_policy_is_act(episodes, method):
    agent = _agent(method, K=2)
    state = agent.init(jax.random.key(2))
    pmf = agent.delay_input(state)
    view = jax.tree.map(lambda x: x[:, 0], episodes.view)
    first = episodes.first[:, 0]
    carry = agent.act_initial(3)
    key = jax.random.key(5)
    action, after = agent.act(state.params, carry, view, first, key, delay=pmf)
    belief, mid = agent.perceive(state.params, carry, view, first, key, pmf)
    mean, std = agent.policy(state.params, belief, agent.augment(mid.history[:, 1:]))
    noise = jax.random.normal(jax.random.split(key, 3)[2], mean.shape)
    assert np.array_equal(np.asarray(action), np.asarray(mean + std * noise))
    issued = agent.issue(mid, action)
    for a, b in zip(jax.tree.leaves(issued), jax.tree.leaves(after), strict=True):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_with_a_constant_action_delay_the_true_path_is_the_most_likely_one():
    """A constant action delay leaves one execution path: the ground-truth reading of
    ``perceive`` must equal the most likely path's, step after step."""
    delay = DelayConfig(obs_delay=uniform(2), action_delay=constant(2))
    eps = _record(delay, 5, 2, 16)
    agent = _agent("latent", delay)
    params = agent.init(jax.random.key(0)).params
    pmf = agent.delay_input(None)
    ages = fdata.recent_ages(eps.true_age, agent.dmax_obs + 1)

    def both(carries, t):
        a_carry, b_carry = carries
        view = jax.tree.map(lambda x: x[:, t], eps.view)
        first, k, act = eps.first[:, t], jax.random.key(t), eps.action[:, t]
        a, a_carry = agent.perceive(params, a_carry, view, first, k, pmf)
        b, b_carry = agent.perceive(params, b_carry, view, first, k, pmf, ages[:, t])
        return (agent.issue(a_carry, act), agent.issue(b_carry, act)), (a, b)

    carry = agent.act_initial(2)
    _, (a, b) = jax.jit(lambda: jax.lax.scan(both, (carry, carry), jnp.arange(12)))()
    assert np.allclose(a.deter, b.deter, atol=1e-6) and np.allclose(a.stoch, b.stoch)
    assert float(jnp.abs(a.deter[1:] - a.deter[:-1]).max()) > 1e-3  # the states move


def test_workers_take_the_costliest_variants_first_and_each_once(tmp_path):
    from experiments.fidelity import run

    by = {v.name: v for v in variants.all_variants()}
    nodes = lambda n, d: run.cost(by[n], d, 32)  # noqa: E731
    # paper K = 4 at d = 4 expands (d + 1)^j branches at level j of each 4-step block
    assert np.isclose(nodes("expected-paper-K4", 4), 8 * (5 + 25 + 125 + 625) / 32)
    assert nodes("expected-paper-K4", 4) > nodes("expected-exact-K4", 4) > nodes("latent", 4)
    assert nodes("expected-exact-K2-open", 2) == 2 * nodes("expected-exact-K2", 2)
    assert run._claim(tmp_path, "cell-a") and not run._claim(tmp_path, "cell-a")
    assert run._claim(tmp_path, "cell-b") and run._claim(None, "cell-a")
    with pytest.raises(SystemExit):
        run.parse_args(["--jobs", "0"])
    assert run.parse_args(["--jobs", "2", "--jobs", "1"]).jobs == 1  # how workers are started
    quick = run.parse_args(["--size", "cpu-quick"])
    assert quick.root == run.SIZES["cpu-quick"].root and quick.budget.updates == 200
    assert run.parse_args(["--root", str(tmp_path)]).root == tmp_path


def test_variants_are_named_and_validated():
    names = [v.name for v in variants.all_variants()]
    assert names[:3] == ["executed", "dreamer", "latent"]
    assert "expected-exact-K1-open" not in names and "expected-paper-K4-open" in names
    assert len(names) == len(set(names)) == 3 + 3 + 12 + 1
    with pytest.raises(ValueError, match=r"unknown fidelity variant.*valid choices"):
        variants.by_name(["expected-K9"])
    with pytest.raises(ValueError, match="merge_spread needs execution model paper or exact"):
        _agent("expected", model="collapsed", merge_spread=0.1)


def _train_and_report(tmp_path, names, updates, seeds=2, delay=None):
    delay = delay or DelayConfig(obs_delay=uniform(2), action_delay=uniform(2))
    train = _record(delay, 10, 8, 60, length=30)
    test = _record(delay, 11, 4, 48, length=30)
    budget = bench.Budget(updates=updates, chunk=updates // 2, batch=8, length=12, seeds=seeds,
                          eval_batches=1)  # fmt: skip
    cell = tmp_path / "linear-proprio" / "obs2-act2"
    cell.mkdir(parents=True)
    results = {}
    for v in variants.by_name(names):
        agent = v.agent(CFG, (3,), 1, delay)
        out = bench.run_variant(v, agent, train, test, budget, jax.random.key(1), None, ("mean",))
        settings = dict(task="linear", obs="proprio", obs_delay=2, action_delay=2,
                        preset="debug", train_envs=8, test_envs=4, steps=48,
                        budget=dict(seeds=seeds, updates=updates, batch=8, length=12))  # fmt: skip
        out.update(settings=settings, device="cpu")
        (cell / f"{v.name}.json").write_text(json.dumps(out))
        results[v.name] = out
    return results


def test_the_benchmark_runs_end_to_end_and_executed_beats_dreamer(tmp_path):
    """On LinearEnv the observation holds the executed action ``u_{t-1}``: knowing the true
    execution path must predict the present better than the held posterior (dreamer)."""
    results = _train_and_report(tmp_path, ["executed", "dreamer"], 200)
    for out in results.values():
        assert len(out["mean"]["present"]) == 2 and np.isfinite(out["mean"]["present"]).all()
        assert len(out["mean"]["open_loop"][0]) == 2
        assert len(out["mean"]["present_by_age"][0]) == 3
        assert np.isfinite(out["grad_var"]).all() and out["update_s"] > 0
    executed = np.asarray(results["executed"]["mean"]["present"])
    dreamer = np.asarray(results["dreamer"]["mean"]["present"])
    assert np.all(executed < dreamer), (executed, dreamer)
    out = tmp_path / "fidelity.md"
    text = report.write(tmp_path, out)
    assert "| executed |" in text and "| dreamer |" in text
    assert (tmp_path / "fidelity" / "linear-proprio-obs2-act2.png").exists()
    out.write_text(text + "\n" + report.NOTES + "\nkept\n")
    assert report.write(tmp_path, out).endswith("kept\n")


def test_a_path_carried_as_laws_is_the_mean_step_along_it():
    from delayjax.dreamer.beliefs import mean_step, take_age
    from delayjax.dreamer.rssm import RSSMState

    agent = _agent("latent")
    params = agent.init(jax.random.key(3)).params["rssm"]
    rng = np.random.default_rng(4)
    E, H, d = 2, 4, agent.dmax_action
    post = RSSMState(
        jnp.asarray(rng.normal(size=(E, CFG.deter)), jnp.float32),
        jax.nn.one_hot(rng.integers(0, CFG.classes, (E, CFG.stoch)), CFG.classes),
    )
    issued = jnp.asarray(rng.uniform(-1, 1, (E, d + H, 1)), jnp.float32)
    ages = jnp.asarray(rng.integers(0, d + 1, (E, H)), jnp.int32)
    pmf = agent.delay_input(None)
    got = agent.predict(params, post, issued, jnp.zeros(E, jnp.int32), jax.random.key(0), pmf, H,
                        ages, laws=True)  # fmt: skip
    step = mean_step(agent.rssm, params)
    for e in range(E):
        state = RSSMState(post.deter[e], post.stoch[e])
        for i in range(H):
            action = take_age(issued[e, i : i + d + 1], ages[e, i])
            state = step(state, action)
            assert np.allclose(got.deter[e, i], state.deter, atol=1e-5)
            assert np.allclose(got.stoch[e, i], state.stoch, atol=1e-6)
    sampled = agent.predict(params, post, issued, jnp.zeros(E, jnp.int32), jax.random.key(0), pmf,
                            H, ages)  # fmt: skip
    z = np.asarray(sampled.stoch)  # one-hot samples (straight-through: 1 up to rounding)
    assert ((z > 0.5).sum(-1) == 1).all() and np.allclose(z.max(-1), 1)


def _ceiling(gains: dict[str, float]) -> dict:
    """A ceiling result whose paired gains (present-state error) are ``gains``; other keys 0."""
    from experiments.fidelity.ceiling import GAINS, HYPOTHESES

    zero = [0.0, 0.0]
    table = {}
    for a, b in GAINS:
        table[f"{a}-vs-{b}"] = dict(present=[gains.get(f"{a}-vs-{b}", 0.0), 0.001], d_step_H=zero)
    settings = dict(task="linear", obs="proprio", obs_delay=4, action_delay=2)
    return dict(
        hypotheses={h: dict(present=zero, d_step=[zero] * 4) for h in HYPOTHESES},
        gains=table,
        decisions=100,
        envs=8,
        all_paths_mc_se=0.0,
        settings=dict(settings, obs_delay_law="constant"),
    )


def test_a_comparison_below_its_ceiling_is_reported_as_unresolvable(tmp_path):
    """Issue 39: where the physics gain is below the paired resolution the report says
    "cannot resolve here (ceiling X, resolution Y)" instead of a finding; an ungated cell
    (``executed`` not below ``dreamer``) is marked; a ceiling alone still makes a section."""
    rng = np.random.default_rng(3)
    shared = rng.uniform(0.2, 0.3, size=5)
    expected = {"expected-exact-K1": shared - 0.03, "expected-exact-K2": shared - 0.031}
    present = dict(dreamer=shared, latent=shared - 0.02, executed=shared - 0.05, **expected)
    cell = {k: {"mean": {"present": list(v + rng.normal(size=5) * 0.01)}}
            for k, v in present.items()}  # fmt: skip
    tight = _ceiling({"all_paths-vs-latent": 1.0, "all_paths-vs-still": 1.0,
                      "all_paths-vs-mean_step": 1.0})  # fmt: skip
    loose = _ceiling({"all_paths-vs-latent": 0.001, "all_paths-vs-mean_step": 0.002,
                      "all_paths-vs-still": 1.0})  # fmt: skip
    resolved = "\n".join(report.answers(cell, tight))
    assert "cannot resolve" not in resolved and "Ungated" not in resolved
    text = "\n".join(report.answers(cell, loose))
    res = report.paired(
        cell["expected-exact-K1"]["mean"]["present"], cell["latent"]["mean"]["present"]
    )
    assert f"`latent`: cannot resolve here (ceiling 0.001, resolution {res[1]:.2g})" in text
    assert "K=2 cannot resolve here (ceiling 0.002" in text
    # resolved although the ceiling is below the resolution: a finding, marked as not the
    # belief about the present
    k4 = [x - 0.06 for x in cell["expected-exact-K1"]["mean"]["present"]]
    k4 = dict(cell, **{"expected-exact-K4": {"mean": {"present": k4}}})
    marked = "▼ (beyond its physics ceiling 0.002: not the belief about the present)"
    assert marked in "\n".join(report.answers(k4, loose))
    assert "`dreamer`: cannot resolve" not in text
    ungated = dict(cell, executed=cell["dreamer"])
    assert report.answers(ungated, tight)[0].startswith("**Ungated**")
    path = tmp_path / "linear-proprio" / "obs4c-act2"
    path.mkdir(parents=True)
    (path / "ceiling.json").write_text(json.dumps(loose))
    written = report.write(tmp_path, tmp_path / "fidelity.md")
    assert "## linear (proprio), observation delay 4 (constant), action delay U[0, 2]" in written
    assert "**Physics ceiling**" in written and "No variant results yet." in written
    assert report.load(tmp_path) == {}  # the ceiling is no variant
    # the primary metric, the open loop at d = H, is judged against the ceiling's d = H gains
    with_open = {k: {"mean": dict(v["mean"], open_loop=[[x, 2 * x] for x in v["mean"]["present"]])}
                 for k, v in cell.items()}  # fmt: skip
    lines = report.open_loop_answers(with_open, loose)
    assert lines[0].startswith("- **Open loop d=2** (primary)")
    assert "Gate (`executed` minus `dreamer`): -0.0" in lines[1] and lines[1].endswith("▼.")
    assert "`latent` cannot resolve here (ceiling 0," in lines[2]  # loose: d = H gains are 0
    assert "K=2 cannot resolve here" in lines[3]


def test_the_observation_law_and_behaviour_are_options_that_name_the_cell(tmp_path):
    from experiments.fidelity import run

    args = run.parse_args(["--obs-delay-law", "constant", "--behaviour-rho", "0",
                           "--behaviour-sigma", "3", "--root", str(tmp_path)])  # fmt: skip
    assert args.behaviour == fdata.Behaviour(0.0, 3.0)
    np.testing.assert_array_equal(run.obs_law(args), np.eye(9)[8])
    where = run.cell_dir(tmp_path, "cartpole_swingup", "proprio", 8, 4, run.cell_tag(args))
    assert where.name == "obs8c-act4-rho0-s3"
    want = run.settings(args, "cartpole_swingup", 4)
    assert want["obs_delay_law"] == "constant" and want["behaviour"] == dict(rho=0.0, sigma=3.0)
    default = run.parse_args(["--root", str(tmp_path)])
    assert run.cell_tag(default) == "" and "behaviour" not in run.settings(default, "x", 4)
    for bad in (["--behaviour-rho", "1.0"], ["--behaviour-sigma", "0"],
                ["--ceiling", "--obs-delay", "0"], ["--ceiling-samples", "1"]):  # fmt: skip
        with pytest.raises(SystemExit):
            run.parse_args(bad)
