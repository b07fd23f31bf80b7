"""The eight MJX tasks against dm_control itself: observations, rewards, model edits and
initial-state laws.

Observations and rewards are compared on identical physics states: dm_control's physics is set
to random states (and targets), ``mj_forward``-ed, and ``mjx.put_data`` of the same ``MjData``
feeds our functions; float64 (``jax.enable_x64``) must agree to 1e-9, float32 to 1e-5.
Initial states are compared in distribution (two-sample tests of means, variances and
covariances, Bonferroni-corrected) against ``env.reset()`` of dm_control.
"""

from __future__ import annotations

import zlib
from statistics import NormalDist

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite
from mujoco import mjx

from delayjax.envs import TASKS, dmc, finger, observation_layout
from delayjax.envs import physics as sim

N_STATES = 48  # random physics states per task for observations and rewards
N_RESETS = 3000  # initial states per law and side


def dm_env(task: str, seed: int):
    domain, name = task.split("_", 1)
    return suite.load(domain, name, task_kwargs={"random": seed})


def seed_of(*parts) -> int:
    return zlib.crc32(repr(parts).encode())


# ---------------------------------------------------------------- observations and rewards


def random_state(physics, domain: str, rng: np.random.Generator) -> None:
    """Puts a random state (wider than the initial-state laws) into dm_control's ``physics``."""
    data, model = physics.data, physics.model
    if domain == "finger":
        data.qpos[:2] = rng.uniform(*model.jnt_range[0], size=2)
        data.qpos[2] = rng.uniform(-np.pi, np.pi)
        data.qvel[:] = rng.normal(size=3) * [5.0, 5.0, 20.0]  # the spin threshold is -15 rad/s
    elif domain == "walker":
        data.qpos[0] = rng.uniform(-1.2, 0.3)  # torso 0.1 .. 1.6 m: both sides of 1.2 m
        data.qpos[1] = rng.uniform(-3, 3)
        data.qpos[2] = rng.uniform(-np.pi, np.pi)
        data.qpos[3:] = rng.uniform(model.jnt_range[3:, 0], model.jnt_range[3:, 1])
        data.qvel[:] = rng.normal(size=9) * 3.0
        data.qvel[1] = rng.uniform(-2, 12)  # covers the walk (1 m/s) and run (8 m/s) margins
    else:
        data.qpos[:] = [rng.uniform(-1.8, 1.8), rng.uniform(-np.pi, np.pi)]
        data.qvel[:] = rng.normal(size=2) * [2.0, 6.0]
    data.ctrl[:] = rng.uniform(-1.5, 1.5, size=model.nu)  # cartpole's reward reads ctrl


def random_target(physics, rng: np.random.Generator, radius: float) -> np.ndarray:
    """A target on the spinner circle, half the time near the tip (so rewards are 1 too)."""
    hinge = physics.named.data.xanchor["hinge"]
    if rng.uniform() < 0.5:
        angle = rng.uniform(-np.pi, np.pi)
        target = hinge + 0.13 * np.array([np.sin(angle), 0.0, np.cos(angle)])
    else:
        target = physics.named.data.site_xpos["tip"] + rng.uniform(-1.5, 1.5, 3) * radius * [
            1,
            0,
            1,
        ]
    physics.named.model.site_pos["target"] = target
    return target


@pytest.fixture(scope="module", params=TASKS)
def cases(request):
    """``(task, dm_control observations [N] of dicts, rewards [N], MjModel, MjData copies,
    targets [N, 3])`` on random states."""
    task = request.param
    env = dm_env(task, 0)
    env.reset()
    physics = env.physics
    rng = np.random.default_rng(seed_of("obs", task))
    t = dmc.get_task(task)
    obs, rewards, datas, targets = [], [], [], []
    for _ in range(N_STATES):
        random_state(physics, t.domain, rng)
        physics.forward()
        target = np.zeros(3)
        if task.startswith("finger_turn"):
            target = random_target(physics, rng, t.target_radius)
            physics.forward()
        obs.append(
            {k: np.atleast_1d(v).copy() for k, v in env.task.get_observation(physics).items()}
        )
        rewards.append(env.task.get_reward(physics))
        datas.append(physics.data.ptr.__copy__())
        targets.append(target)
    return task, obs, np.array(rewards), physics.model.ptr, datas, np.array(targets)


def ours_on(cases, x64: bool):
    task, _, _, mj_model, datas, targets = cases
    t = dmc.get_task(task)
    with jax.enable_x64(x64):
        model = sim.put_model(t.prepare(sim.suite_model(t.domain, "dm_control")))
        batch = jax.tree.map(lambda *x: jnp.stack(x), *[mjx.put_data(mj_model, d) for d in datas])
        dtype = jnp.float64 if x64 else jnp.float32

        def both(data, target):
            return t.observation(model, data, target), t.reward(model, data, target)

        obs, reward = jax.jit(jax.vmap(both))(batch, jnp.asarray(targets, dtype))
        return jax.tree.map(np.asarray, obs), np.asarray(reward)


@pytest.mark.parametrize("x64, tol", [(True, 1e-9), (False, 1e-5)], ids=["float64", "float32"])
def test_observations_and_rewards_match_dm_control(cases, x64, tol):
    task, want_obs, want_reward, *_ = cases
    obs, reward = ours_on(cases, x64)
    keys = [k for k, _ in observation_layout(task)]
    assert keys == list(want_obs[0]), "dm_control's key order"
    for key in keys:
        want = np.stack([o[key] for o in want_obs])
        np.testing.assert_allclose(obs[key], want, rtol=tol, atol=tol, err_msg=f"{task} {key}")
    np.testing.assert_allclose(reward, want_reward, rtol=tol, atol=tol, err_msg=task)
    assert np.count_nonzero(want_reward) > 0 and np.unique(want_reward).size > 1, "varied rewards"


def test_observation_layout_matches_dm_control_specs():
    for task in TASKS:
        spec = dm_env(task, 0).observation_spec()
        want = tuple((k, int(np.prod(s.shape))) for k, s in spec.items())
        assert observation_layout(task) == want, task


@pytest.mark.parametrize("task", ["finger_spin", "finger_turn_easy", "finger_turn_hard"])
def test_task_model_edits_match_dm_control(task):
    env = dm_env(task, 0)
    env.reset()
    want = env.physics.model
    t = dmc.get_task(task)
    got = t.prepare(sim.load_model(t.domain))
    for name in ("site_rgba", "site_size", "dof_damping", "site_pos"):
        if name == "site_pos":  # turn moves its target every episode; we keep it in the state
            target = sim.object_id(got, mujoco.mjtObj.mjOBJ_SITE, "target")
            keep = np.arange(got.nsite) != target
            np.testing.assert_array_equal(getattr(got, name)[keep], getattr(want, name)[keep])
            continue
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)


# ---------------------------------------------------------------- initial states


def assert_same_moments(ours: np.ndarray, theirs: np.ndarray, names: list[str], alpha=1e-3):
    """Means, variances and covariances of two ``[n, k]`` samples agree within ``z`` two-sample
    standard errors (``z = max(4, Bonferroni z at family-wise alpha)``, as ``tests/mc.py``);
    columns constant in both must be equal."""
    stats, labels = [], []
    for x in (ours, theirs):
        c = x - x.mean(0)
        pairs = [(i, j) for i in range(x.shape[1]) for j in range(i + 1, x.shape[1])]
        stats.append(np.concatenate([x, c**2, *[c[:, [i]] * c[:, [j]] for i, j in pairs]], 1))
        labels = (
            [f"mean {n}" for n in names]
            + [f"var {n}" for n in names]
            + [f"cov {names[i]},{names[j]}" for i, j in pairs]
        )
    a, b = stats
    diff = a.mean(0) - b.mean(0)
    se = np.sqrt(a.var(0) / len(a) + b.var(0) / len(b))
    z = max(4.0, NormalDist().inv_cdf(1 - alpha / (2 * diff.size)))
    bad = np.abs(diff) > z * se + 1e-6
    assert not bad.any(), [(labels[i], diff[i], z * se[i]) for i in np.flatnonzero(bad)]


def dm_resets(task: str, n: int) -> np.ndarray:
    """``[n, nq + nv (+ 3)]``: qpos, qvel (and the target site) of dm_control resets."""
    env = dm_env(task, seed_of("reset", task))
    rows = []
    for _ in range(n):
        env.reset()
        p = env.physics
        row = [p.data.qpos, p.data.qvel]
        if task.startswith("finger_turn"):
            row.append(p.named.model.site_pos["target"])
        rows.append(np.concatenate(row))
    return np.array(rows)


def our_resets(task: str, n: int) -> np.ndarray:
    t = dmc.get_task(task)
    model = sim.put_model(t.prepare(sim.suite_model(t.domain, "dm_control")))
    keys = jax.random.split(jax.random.key(seed_of("ours", task)), n)
    init = jax.jit(jax.vmap(lambda k: t.initial_state(k, model, mjx.make_data(model))))(keys)
    parts = [init.qpos, init.qvel] + ([init.target] if task.startswith("finger_turn") else [])
    return np.concatenate([np.asarray(x, np.float64) for x in parts], 1)


# turn_easy and turn_hard draw initial states alike; walker's three tasks too.
LAWS = ["finger_spin", "finger_turn_hard", "walker_walk", "cartpole_balance", "cartpole_swingup"]


@pytest.mark.parametrize("task", LAWS)
def test_initial_states_follow_dm_control_law(task):
    ours, theirs = our_resets(task, N_RESETS), dm_resets(task, N_RESETS)
    t = dmc.get_task(task)
    mj_model = sim.load_model(t.domain)
    names = [f"qpos{i}" for i in range(mj_model.nq)] + [f"qvel{i}" for i in range(mj_model.nv)]
    names += ["target_x", "target_y", "target_z"][: ours.shape[1] - len(names)]
    assert_same_moments(ours, theirs, names)
    if t.domain == "finger":
        assert_collision_free(mj_model, ours[:, : mj_model.nq])


def assert_collision_free(mj_model: mujoco.MjModel, qpos: np.ndarray) -> None:
    """C MuJoCo finds no contact at any of the states (what dm_control's loop ensures)."""
    data = mujoco.MjData(mj_model)
    touching = []
    for q in qpos:
        data.qpos[:] = q
        mujoco.mj_forward(mj_model, data)
        touching.append(data.ncon)
    assert max(touching) == 0, f"{np.count_nonzero(touching)} of {len(qpos)} states touch"


def test_rejection_sampler_gives_up_after_max_attempts():
    """A finger that touches in every pose (a huge spinner): the loop stops, no hang."""
    mj_model = sim.suite_model("finger", "dm_control")
    mj_model.geom_size[sim.object_id(mj_model, mujoco.mjtObj.mjOBJ_GEOM, "cap1")] = [0.5, 0.1, 0]
    model = sim.put_model(mj_model)
    sample = jax.jit(
        lambda k: finger.collision_free_joint_angles(k, model, mjx.make_data(model), 5)
    )
    qpos, attempts = sample(jax.random.key(0))
    assert int(attempts) == 5 and qpos.shape == (model.nq,)
