"""DelayedEnv against the event-by-event reference simulator, and its configuration errors."""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from delayjax import delays
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.envs import LinearEnv
from tests.mc import assert_frequencies_match
from tests.reference_delay_sim import LinearSystem, ReferenceDelaySim

SETTINGS = [
    # (obs pmf, action pmf, obs mode, action mode, episode length, terminal bound)
    (delays.uniform(3), delays.uniform(2), "per_message", "per_message", 12, None),
    (delays.uniform(0), delays.uniform(4), "per_message", "per_message", 9, None),
    (delays.uniform(4), delays.uniform(0), "per_message", "per_message", 7, None),
    (
        delays.from_pmf([0.1, 0.0, 0.6, 0.3]),
        delays.geometric(3, 0.4),
        "per_message",
        "per_message",
        15,
        2.5,
    ),
    (delays.uniform(3), delays.uniform(3), "per_episode", "per_episode", 10, None),
    (delays.uniform(2), delays.uniform(5), "per_episode", "per_message", 8, 3.0),
    (delays.constant(0), delays.constant(0), "per_message", "per_message", 6, None),
]


def run_wrapper(env: DelayedEnv, actions: np.ndarray, seed: int):
    def body(state, action):
        state = env.step(state, action)
        return state, state

    first = env.reset(jax.random.key(seed))
    _, states = jax.jit(lambda s: jax.lax.scan(body, s, jnp.asarray(actions)))(first)
    states = states.replace(core=None)  # drop the internals (and their PRNG keys)
    return first, jax.tree.map(np.asarray, states)


def at(tree, i):
    return jax.tree.map(lambda x: x[i], tree)


def assert_observation(got, want, where):
    np.testing.assert_allclose(got.latest, want["latest"], rtol=1e-5, atol=1e-5, err_msg=where)
    assert int(got.age) == want["age"], where
    np.testing.assert_allclose(got.action_buffer, want["action_buffer"], atol=1e-6, err_msg=where)
    assert int(got.executed_age) == want["executed_age"], where


@pytest.mark.parametrize("setting", range(len(SETTINGS)))
@pytest.mark.parametrize("seed", [0, 1])
def test_wrapper_matches_reference(setting, seed):
    obs_pmf, act_pmf, obs_mode, act_mode, length, bound = SETTINGS[setting]
    cfg = DelayConfig(
        obs_delay=obs_pmf, action_delay=act_pmf, obs_mode=obs_mode, action_mode=act_mode
    )
    inner = LinearEnv(
        action_size=2, episode_length=length, decay=0.8, init_scale=0.0, terminal_bound=bound
    )
    env = DelayedEnv(inner, cfg)
    n_steps = 6 * length
    actions = np.random.default_rng(100 + seed).uniform(-1, 1, (n_steps, 2)).astype(np.float32)
    first, states = run_wrapper(env, actions, seed)

    sim = ReferenceDelaySim(LinearSystem(2, length, 0.8, bound), cfg.dmax_obs, cfg.dmax_action)
    assert_observation(first.obs, sim.observation(), "reset")
    n_episodes, n_records = 0, 0
    for t in range(n_steps):
        s = at(states, t)
        want = sim.step(actions[t], int(s.info.action_delay), int(s.info.obs_delay))
        where = f"step {t}"
        assert_observation(s.obs, want["obs"], where)
        np.testing.assert_allclose(s.reward, want["reward"], rtol=1e-5, atol=1e-5, err_msg=where)
        assert bool(s.done) == want["done"], where
        assert bool(s.terminal) == want["terminal"], where
        assert bool(s.truncated) == (want["done"] and not want["terminal"]), where
        assert bool(s.first) == want["first"], where
        n_episodes += want["first"]
        truth = want["info"]
        np.testing.assert_allclose(s.info.executed_action, truth["executed_action"], atol=1e-6)
        assert int(s.info.executed_age) == truth["executed_age"], where
        assert bool(s.info.env_stepped) == truth["env_stepped"], where
        np.testing.assert_allclose(s.info.true_obs, truth["true_obs"], rtol=1e-5, atol=1e-5)
        rec, want_rec = s.record, want["record"]
        assert bool(rec.valid) == (want_rec is not None and want_rec["valid"]), where
        if rec.valid:
            n_records += 1
            for name in ("first", "last", "terminal"):
                assert bool(getattr(rec, name)) == want_rec[name], (where, name)
            for name in ("executed_age", "obs_age", "step"):
                assert int(getattr(rec, name)) == want_rec[name], (where, name)
            for name in ("obs", "reward", "action", "action_buffer"):
                np.testing.assert_allclose(
                    getattr(rec, name),
                    want_rec[name],
                    rtol=1e-5,
                    atol=1e-5,
                    err_msg=f"{where} record.{name}",
                )
    assert n_episodes >= 3, "the run must cross several episode ends"
    assert n_records > n_steps // 2


@pytest.mark.parametrize(
    "obs_mode, act_mode", [("per_episode", "per_message"), ("per_message", "per_episode")]
)
def test_per_episode_delays_are_constant_within_an_episode(obs_mode, act_mode):
    cfg = DelayConfig(
        obs_delay=delays.uniform(3),
        action_delay=delays.uniform(3),
        obs_mode=obs_mode,
        action_mode=act_mode,
    )
    env = DelayedEnv(LinearEnv(action_size=1, episode_length=10), cfg)
    actions = np.ones((400, 1), np.float32)
    _, s = run_wrapper(env, actions, seed=3)
    # Call t acts in the episode that was running before it (a starting call ends the old one).
    episode = np.concatenate([[0], np.cumsum(s.first)[:-1]])
    per_ep = s.info.obs_delay if obs_mode == "per_episode" else s.info.action_delay
    per_msg = s.info.action_delay if obs_mode == "per_episode" else s.info.obs_delay
    for e in np.unique(episode):
        values = per_ep[episode == e]
        assert np.unique(values).size == 1, f"episode {e}: per-episode delays {values}"
    assert np.unique(per_ep).size > 1, "episodes must draw different delays"
    assert np.unique(per_msg[:30]).size > 1, "the other channel stays per message"


def test_zero_delays_are_the_undelayed_environment():
    inner = LinearEnv(action_size=2, episode_length=20, init_scale=1.0)
    env = DelayedEnv(inner, DelayConfig())
    actions = np.random.default_rng(0).normal(size=(45, 2)).astype(np.float32)
    first, s = run_wrapper(env, actions, seed=5)
    x = first.core.env
    assert float(jnp.abs(x.x).sum()) > 0, "start from a random state"
    for t in range(45):
        if s.first[t]:  # the call after `done` starts the next episode: the plain env resets
            assert s.done[t - 1] and t in (20, 41)
            np.testing.assert_allclose(s.obs.latest[t], s.info.true_obs[t])
            x = inner.reset(jax.random.key(0)).replace(
                x=jnp.asarray(s.obs.latest[t][:2]), obs=jnp.asarray(s.obs.latest[t])
            )
            continue
        x = inner.step(x, actions[t])
        np.testing.assert_allclose(s.obs.latest[t], x.obs, rtol=1e-6)
        np.testing.assert_allclose(s.reward[t], x.reward, rtol=1e-6)
        assert bool(s.done[t]) == bool(x.done) and bool(s.truncated[t]) == bool(x.done)
    assert np.all(s.obs.age == 0)
    stepped = s.info.env_stepped
    assert np.all(s.info.executed_age[stepped] == 0)
    np.testing.assert_allclose(s.info.executed_action[stepped], actions[stepped])
    # Without delays every call releases its own record: 21 per 20-step episode, none lost.
    assert np.all(s.record.valid)
    np.testing.assert_allclose(s.record.action, actions)
    np.testing.assert_array_equal(np.flatnonzero(s.record.last), [20, 41])


def test_seeded_runs_are_reproducible_and_seeds_differ():
    cfg = DelayConfig(obs_delay=delays.uniform(4), action_delay=delays.uniform(4))
    env = DelayedEnv(LinearEnv(action_size=1), cfg)
    actions = np.ones((30, 1), np.float32)
    _, a = run_wrapper(env, actions, seed=7)
    _, b = run_wrapper(env, actions, seed=7)
    _, c = run_wrapper(env, actions, seed=8)
    np.testing.assert_array_equal(a.info.action_delay, b.info.action_delay)
    np.testing.assert_array_equal(a.obs.latest, b.obs.latest)
    assert not np.array_equal(a.info.action_delay, c.info.action_delay)


def test_vmap_over_environments_gives_independent_delays():
    cfg = DelayConfig(obs_delay=delays.uniform(2), action_delay=delays.uniform(2))
    env = DelayedEnv(LinearEnv(action_size=1), cfg)
    keys = jax.random.split(jax.random.key(0), 8)
    state = jax.vmap(env.reset)(keys)
    state = jax.jit(jax.vmap(env.step))(state, jnp.ones((8, 1)))
    assert state.obs.action_buffer.shape == (8, 4, 1)
    assert np.unique(np.asarray(state.info.action_delay)).size > 1


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(action_delay=-1), "non-negative"),
        (dict(obs_delay=2.5), "whole number"),
        (dict(action_delay=[0.5, 0.6]), "sums to"),
        (dict(action_delay=[0.5, -0.5, 1.0]), "negative"),
        (dict(obs_delay=[0.5, np.nan]), "non-finite"),
        (dict(action_delay=delays.uniform(3), dmax_action=4), "needs 5 entries"),
        (dict(obs_delay=delays.uniform(2), dmax_obs=-1), "non-negative integer"),
        (dict(obs_mode="per_step"), "valid choices: per_message, per_episode"),
    ],
)
def test_bad_configurations_fail_at_construction(kwargs, message):
    with pytest.raises(ValueError, match=message):
        DelayConfig(**kwargs)


def test_wrong_action_shape_is_a_clear_error():
    env = DelayedEnv(LinearEnv(action_size=2), DelayConfig(action_delay=1))
    state = env.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"action must have shape \(2,\)"):
        env.step(state, jnp.zeros(3))


def test_env_without_protocol_is_rejected():
    with pytest.raises(TypeError, match="Env protocol"):
        DelayedEnv(object(), DelayConfig())


@dataclass(frozen=True)
class DictObsEnv:
    """``LinearEnv`` with a dict observation: the vector plus a tiny uint8 image of its state."""

    inner: LinearEnv

    @property
    def action_size(self) -> int:
        return self.inner.action_size

    def _dict(self, s):
        level = jnp.clip(128 + 50 * s.obs[0], 0, 255).astype(jnp.uint8)
        return s.replace(obs={"vec": s.obs, "pixels": jnp.full((4, 4, 3), level, jnp.uint8)})

    def reset(self, key):
        return self._dict(self.inner.reset(key))

    def step(self, state, action):
        return self._dict(self.inner.step(state.replace(obs=state.obs["vec"]), action))


@pytest.mark.parametrize("x64", [False, True])
def test_dict_observations_and_x64_keep_structure_and_dtypes(x64):
    with jax.enable_x64(x64):
        inner = LinearEnv(action_size=2, episode_length=6, init_scale=0.0)
        env = DelayedEnv(
            DictObsEnv(inner),
            DelayConfig(obs_delay=delays.uniform(2), action_delay=delays.uniform(2)),
        )
        actions = np.random.default_rng(3).uniform(-1, 1, (40, 2)).astype(np.float32)
        _, s = run_wrapper(env, actions, seed=0)
        assert s.obs.latest["pixels"].dtype == np.uint8
        assert s.obs.latest["pixels"].shape == (40, 4, 4, 3)
        assert s.record.obs["pixels"].dtype == np.uint8
        # The vector part behaves exactly as the plain env under the same key.
        _, plain = run_wrapper(DelayedEnv(inner, env.config), actions, seed=0)
        np.testing.assert_allclose(s.obs.latest["vec"], plain.obs.latest)
        np.testing.assert_array_equal(s.record.valid, plain.record.valid)


def assert_frequencies(samples: np.ndarray, p: np.ndarray) -> None:
    freq = np.bincount(samples.ravel(), minlength=p.size) / samples.size
    assert_frequencies_match(freq, p, samples.size)


OBS_LAW = np.array([0.1, 0.2, 0.3, 0.4])
ACT_LAW = np.array([0.5, 0.0, 0.25, 0.25])


def delay_draws(mode: str, episode_length: int, steps: int, envs: int):
    cfg = DelayConfig(obs_delay=OBS_LAW, action_delay=ACT_LAW, obs_mode=mode, action_mode=mode)
    env = DelayedEnv(LinearEnv(action_size=1, episode_length=episode_length), cfg)

    def one(key):
        def body(state, _):
            state = env.step(state, jnp.ones(1))
            info = state.info
            return state, (info.obs_delay, info.action_delay, info.env_stepped, state.first)

        return jax.lax.scan(body, env.reset(key), None, length=steps)[1]

    keys = jax.random.split(jax.random.key(11), envs)
    return jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(keys))


@pytest.mark.slow
def test_per_message_delays_follow_their_laws_independently():
    obs, act, stepped, _ = delay_draws("per_message", 10_000, 100, 2000)
    assert stepped.all()
    assert_frequencies(obs, OBS_LAW)
    assert_frequencies(act, ACT_LAW)
    joint = obs * 4 + act  # the two channels are independent: the joint is the product law
    assert_frequencies(joint, np.outer(OBS_LAW, ACT_LAW).ravel())
    lagged = act[:, 1:] * 4 + act[:, :-1]  # and successive messages are independent
    assert_frequencies(lagged, np.outer(ACT_LAW, ACT_LAW).ravel())


@pytest.mark.slow
def test_per_episode_delays_follow_their_laws_independently():
    obs, act, _, first = delay_draws("per_episode", 3, 200, 1000)
    # The first call of each episode (after a state with `first`) carries that episode's draws.
    starts = np.zeros_like(first)
    starts[:, 1:] = first[:, :-1]
    o, a = obs[starts], act[starts]
    assert o.size > 30_000
    assert_frequencies(o, OBS_LAW)
    assert_frequencies(a, ACT_LAW)
    assert_frequencies(o * 4 + a, np.outer(OBS_LAW, ACT_LAW).ravel())


def test_every_episode_starts_from_a_fresh_random_state():
    env = DelayedEnv(
        LinearEnv(action_size=2, episode_length=3, init_scale=1.0),
        DelayConfig(obs_delay=delays.uniform(1)),
    )
    _, s = run_wrapper(env, np.zeros((60, 2), np.float32), seed=2)
    starts = s.info.true_obs[s.first][:, :2]
    assert starts.shape[0] >= 10
    assert np.unique(starts.round(6), axis=0).shape[0] == starts.shape[0]
