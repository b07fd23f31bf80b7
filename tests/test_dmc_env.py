"""``make`` and ``DMCEnv``: action repeat, episode length, automatic reset, batching, errors.

Behaviour is tested on cartpole (the cheapest to compile); the time limits of all eight tasks
are checked on the constructed environments.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from dm_control import suite

from delayjax import delays, envs
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.envs import DMCEnv, make

TASK = "cartpole_balance"
REPEAT = 3  # does not divide 1000: the last agent step of an episode runs 1 control step
N_ENVS = 3
AGENT_STEPS = 334  # ceil(1000 / 3)


def is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def host(tree):
    """NumPy copies of the leaves (PRNG keys stay JAX arrays)."""
    return jax.tree.map(lambda x: x if is_key(x) else np.asarray(x), tree)


def stack(trees):
    return jax.tree.map(lambda *x: jnp.stack(x) if is_key(x[0]) else np.stack(x), *trees)


@pytest.fixture(scope="module")
def batched():
    return make(TASK, obs="proprio", num_envs=N_ENVS, action_repeat=REPEAT)


@pytest.fixture(scope="module")
def episode(batched):
    """The batched env's first state (on device), the states after each of 340 steps (NumPy:
    one episode and the start of the next) and the actions."""
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1, 1, (AGENT_STEPS + 6, N_ENVS, 1)).astype(np.float32)
    state = batched.reset(jax.random.key(0))
    first = state
    states = []
    for a in actions:
        state = batched.step(state, a)
        states.append(host(state))
    return first, stack(states), actions


@pytest.fixture(scope="module")
def single():
    """One env with no repeat and its jitted functions, to replay control step by control step
    (states passed in always come through NumPy, so the step compiles once)."""
    env = DMCEnv(TASK, obs="proprio", action_repeat=1)
    return env, jax.jit(env.reset), jax.jit(env.step)


def test_episode_ends_after_exactly_1000_control_steps(episode):
    first, s, _ = episode
    first = host(first)
    assert first.first.all() and not first.done.any() and (first.inner.step == 0).all()
    last = AGENT_STEPS - 1  # index of the step that ends the episode
    assert not s.done[:last].any()
    assert s.done[last].all() and s.truncated[last].all()
    np.testing.assert_array_equal(s.inner.step[last], 1000)
    control_steps = np.minimum(REPEAT * np.arange(1, last + 2), 1000)
    np.testing.assert_array_equal(s.inner.step[: last + 1, 0], control_steps)


def test_next_step_starts_a_new_episode_and_ignores_its_action(batched, episode):
    _, s, actions = episode
    end = AGENT_STEPS - 1
    new = jax.tree.map(lambda x: x[end + 1], s)
    assert new.first.all() and not new.done.any() and not new.truncated.any()
    np.testing.assert_array_equal(new.inner.step, 0)
    np.testing.assert_array_equal(new.reward, 0)
    assert not np.allclose(new.obs, s.obs[end]), "a fresh initial state, not the last one"
    # The same done state stepped with other actions restarts identically.
    done_state = jax.tree.map(lambda x: jnp.asarray(x[end]), s)
    again = host(batched.step(done_state, -jnp.asarray(actions[end + 1])))
    np.testing.assert_array_equal(again.obs, new.obs)
    # The episode after continues normally.
    assert not s.first[end + 2].any() and (s.inner.step[end + 2] == REPEAT).all()


def env0(state):
    """Environment 0's ``DMCState`` of a batched host state, on device."""
    return jax.tree.map(lambda x: jnp.asarray(x[0]), state.inner)


def test_reward_is_the_sum_over_the_repeat_of_control_step_rewards(episode, single):
    first, s, actions = episode
    _, _, step = single
    last = AGENT_STEPS - 1
    for t in (0, 1, 2, 150, last - 1, last):
        state = env0(host(first) if t == 0 else jax.tree.map(lambda x, t=t: x[t - 1], s))
        rewards = []
        for _ in range(REPEAT if t < last else 1000 - REPEAT * last):
            state = step(state, actions[t, :1][0])
            rewards.append(float(state.reward))
        np.testing.assert_allclose(s.reward[t, 0], sum(rewards), rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(s.obs[t, 0], np.asarray(state.obs), rtol=1e-5, atol=1e-6)
        assert int(state.step) == int(s.inner.step[t, 0])
    assert bool(state.done) and int(state.step) == 1000
    assert float(step(state, actions[0, 0]).reward) == 0.0, "nothing after the time limit"
    assert s.reward.dtype == np.float32 and s.done.dtype == bool


def test_default_physics_follows_dm_control(episode):
    """Env 0's first 30 agent steps against dm_control's cartpole from the same state (RK4,
    one physics step per control step; ``physics=None`` must stay on dm_control's path)."""
    first, s, actions = episode
    dm = suite.load("cartpole", "balance", task_kwargs={"random": 0})
    dm.reset()
    with dm.physics.reset_context():
        dm.physics.data.qpos[:] = np.asarray(first.inner.data.qpos[0])
        dm.physics.data.qvel[:] = np.asarray(first.inner.data.qvel[0])
    for t in range(30):
        reward = sum(dm.step(actions[t, 0]).reward for _ in range(REPEAT))
        obs = np.concatenate([np.ravel(v) for v in dm.task.get_observation(dm.physics).values()])
        np.testing.assert_allclose(s.obs[t, 0], obs, rtol=1e-5, atol=1e-5, err_msg=f"step {t}")
        np.testing.assert_allclose(s.reward[t, 0], reward, rtol=1e-5, atol=1e-5)
    assert np.abs(s.obs[29, 0] - np.asarray(first.obs[0])).max() > 0.1, "the cart moves"


def test_stepping_a_finished_single_env_changes_nothing(episode, single):
    _, s, actions = episode
    _, _, step = single
    state = env0(jax.tree.map(lambda x: x[AGENT_STEPS - 1], s))
    assert bool(state.done)
    after = step(state, actions[0, 0])
    np.testing.assert_array_equal(np.asarray(after.data.qpos), np.asarray(state.data.qpos))
    assert float(after.reward) == 0.0 and bool(after.done) and bool(after.truncated)


def test_batch_envs_are_independent_and_seeds_reproducible(batched, episode):
    first, _, _ = episode
    first = host(first)
    assert np.unique(first.obs.round(6), axis=0).shape[0] == N_ENVS
    again = host(batched.reset(jax.random.key(0)))
    np.testing.assert_array_equal(again.obs, first.obs)
    other = host(batched.reset(jax.random.key(1)))
    assert not np.allclose(other.obs, first.obs)
    assert first.obs.shape == (N_ENVS, 5) and first.obs.dtype == np.float32
    assert batched.observation_shape == (5,) and batched.action_size == 1
    assert batched.observation_spec == jax.ShapeDtypeStruct((5,), jnp.float32)
    assert batched.num_envs == N_ENVS and isinstance(batched.env, DMCEnv)
    assert batched.physics == "fast"


def test_out_of_range_actions_are_clipped(batched, episode):
    state, _, _ = episode
    big = host(batched.step(state, np.full((N_ENVS, 1), 7.0, np.float32)))
    one = host(batched.step(state, np.ones((N_ENVS, 1), np.float32)))
    np.testing.assert_array_equal(big.obs, one.obs)
    np.testing.assert_array_equal(big.reward, one.reward)


def test_observation_dict_is_dm_controls(batched, episode):
    first, _, _ = episode
    obs = batched.observation_dict(first)
    assert list(obs) == ["position", "velocity"]
    np.testing.assert_array_equal(np.concatenate(list(obs.values()), -1), np.asarray(first.obs))


def test_single_pixel_env_runs_inside_delayed_env():
    inner = DMCEnv("cartpole_swingup", obs="pixels", action_repeat=100)  # 10 steps / episode
    env = DelayedEnv(inner, DelayConfig(obs_delay=delays.uniform(2), action_delay=1))
    step = jax.jit(env.step)
    state = jax.jit(env.reset)(jax.random.key(0))
    frames, firsts, dones = [], [], []
    for _ in range(16):
        state = step(state, jnp.full(1, 0.5))
        frames.append(np.asarray(state.obs.latest))
        firsts.append(bool(state.first))
        dones.append(bool(state.done))
    assert frames[0].shape == (64, 64, 3) and frames[0].dtype == np.uint8
    assert frames[0].std() > 10, "a picture, not a blank"
    assert not np.array_equal(frames[0], frames[8]), "the pole moves"
    assert any(dones) and firsts.index(True) == dones.index(True) + 1
    assert bool(state.truncated) == bool(state.done)


@pytest.mark.parametrize("task", envs.TASKS)
def test_every_task_lasts_1000_control_steps(task):
    env = DMCEnv(task, obs="proprio", action_repeat=2)
    assert env.episode_length == 1000
    assert env.agent_steps_per_episode == 500
    control = env.task.control_timestep
    assert env.n_substeps * env.mj_model.opt.timestep == pytest.approx(control)
    assert env.episode_length * control == pytest.approx(env.task.time_limit)
    assert env.observation_shape == (sum(n for _, n in envs.observation_layout(task)),)


def test_batched_pixel_observations_are_64x64_rgb():
    env = make("cartpole_swingup", obs="pixels", num_envs=2, action_repeat=2)
    state = jax.eval_shape(env.reset, jax.random.key(0))
    state = jax.eval_shape(env.step, state, jax.ShapeDtypeStruct((2, 1), jnp.float32))
    assert state.obs.shape == (2, 64, 64, 3) and state.obs.dtype == jnp.uint8
    assert env.observation_shape == (64, 64, 3)
    assert state.reward.shape == (2,) and state.done.shape == (2,)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(task="cartpole_flip"), "valid tasks: finger_spin"),
        (dict(task=TASK, obs="rgb"), "valid: pixels, proprio"),
        (dict(task=TASK, physics="mujoco"), "valid: dm_control, fast"),
        (dict(task=TASK, action_repeat=0), "action_repeat must be in 1..1000"),
        (dict(task=TASK, action_repeat=2.0), "action_repeat must be an int"),
        (dict(task=TASK, num_envs=0), "num_envs must be a positive int"),
    ],
)
def test_bad_configurations_fail_at_construction(kwargs, message):
    task = kwargs.pop("task")
    with pytest.raises(ValueError, match=message):
        make(task, **{"obs": "proprio", **kwargs})


def test_wrong_action_shape_is_a_clear_error(batched, single):
    state = batched.reset(jax.random.key(0))
    with pytest.raises(ValueError, match=r"shape \(3, 1\) \[num_envs, action_size\]"):
        batched.step(state, jnp.zeros((1,)))
    env, _, _ = single
    with pytest.raises(ValueError, match=r"shape \(1,\) for one environment"):
        env.step(env0(host(state)), jnp.zeros((2, 1)))
