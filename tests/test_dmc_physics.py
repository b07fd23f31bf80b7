"""MJX physics against dm_control itself.

The physics settings' options, and trajectories of ``DMCEnv(physics="dm_control")`` (float32)
from the same initial states as dm_control (float64 C MuJoCo) under the same random actions:
``qpos``/``qvel`` after 1 and ``STEPS`` control steps, observations and rewards along the way.
For finger half the runs start in contact (reached by dm_control itself), so that the touch
sensors are exercised.

Bounds (max abs errors): while no contact has occurred MJX follows C to float32 rounding. Once
geoms touch, MJX's capsule-capsule and capsule-plane contact normals differ from C's by
1e-5 .. 1e-3 rad on penetrating contacts (the distances agree; measured in float64, see
``benchmarks/results/physics_divergence.md``), so runs in contact get looser bounds. Touch
readings depend on those contact forces and get their own tolerance.
"""

from __future__ import annotations

import zlib

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from dm_control import suite

from delayjax.envs import DMCEnv, observation_layout
from delayjax.envs import physics as sim

# Cartpole (RK4, no contacts) is checked against dm_control in test_dmc_env.py.
TASKS = ("finger_turn_easy", "walker_walk")
N_RUNS = 8
STEPS = 10
# Max abs error bounds of float32 MJX against float64 C, after 1 and after STEPS control steps,
# (free motion so far, in contact since the start or on the way); observed about 10x below.
BOUNDS = {
    "qpos": {"free": (1e-5, 1e-4), "contact": (1e-4, 1e-3)},
    "qvel": {"free": (1e-4, 1e-3), "contact": (1e-2, 1e-1)},
}
OBS_TOL = {"free": 1e-4, "contact": 1e-2}
# Touch (log1p of the force in N).
TOUCH_ATOL, TOUCH_RTOL = 0.05, 0.05


def seed_of(*parts) -> int:
    return zlib.crc32(repr(parts).encode())


def flat(observation) -> np.ndarray:
    return np.concatenate([np.ravel(v) for v in observation.values()])


def touching_state(env, rng) -> None:
    """Drives dm_control's finger with a held random action until the fingertip touches the
    spinner (a contact as the task meets it, not a random interpenetration)."""
    while True:
        env.reset()
        action = rng.uniform(-1, 1, 2)
        for _ in range(50):
            env.step(action)
            if env.physics.data.ncon > 0:
                return


def dm_control_runs(task: str, actions: np.ndarray) -> dict[str, np.ndarray]:
    """dm_control's env from its own resets (for finger, half of them moved to a state in
    contact): initial state, target, observations ``[n, T + 1, D]``, rewards, qpos, qvel."""
    domain, name = task.split("_", 1)
    env = suite.load(domain, name, task_kwargs={"random": seed_of("dm", task)})
    rng = np.random.default_rng(seed_of("touch", task))
    keys = ("qpos0", "qvel0", "target", "obs", "reward", "qpos", "qvel", "contact")
    out = {k: [] for k in keys}
    for i, acts in enumerate(actions):
        step = env.reset()
        physics = env.physics
        if domain == "finger" and i % 2:
            touching_state(env, rng)
            qpos, qvel = physics.data.qpos.copy(), physics.data.qvel.copy()
            step = env.reset()  # a new episode (and target) starting in the touching state
            with physics.reset_context():
                physics.data.qpos[:] = qpos
                physics.data.qvel[:] = qvel
            step = step._replace(observation=env.task.get_observation(physics))
        out["qpos0"].append(physics.data.qpos.copy())
        out["qvel0"].append(physics.data.qvel.copy())
        target = physics.named.model.site_pos["target"] if domain == "finger" else np.zeros(3)
        out["target"].append(np.array(target))
        obs, rewards, qpos, qvel = [flat(step.observation)], [], [], []
        contact = [physics.data.ncon > 0]
        for a in acts:
            step = env.step(a)
            obs.append(flat(step.observation))
            rewards.append(step.reward)
            qpos.append(physics.data.qpos.copy())
            qvel.append(physics.data.qvel.copy())
            contact.append(contact[-1] or physics.data.ncon > 0)
        out["contact"].append(contact)  # [T + 1]: a contact so far (at the start or a step)
        out["obs"].append(obs)
        out["reward"].append(rewards)
        out["qpos"].append(qpos)
        out["qvel"].append(qvel)
    return {k: np.array(v) for k, v in out.items()}


def mjx_runs(task: str, want: dict, actions: np.ndarray) -> dict[str, np.ndarray]:
    env = DMCEnv(task, obs="proprio", action_repeat=1, physics="dm_control")

    def run(qpos, qvel, target, acts):
        first = env.reset_to(qpos, qvel, target, jax.random.key(0))

        def body(state, action):
            state = env.step(state, action)
            return state, (state.obs, state.reward, state.data.qpos, state.data.qvel)

        _, (obs, reward, q, v) = jax.lax.scan(body, first, acts)
        return jnp.concatenate([first.obs[None], obs]), reward, q, v

    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    args = (want["qpos0"], want["qvel0"], want["target"], actions)
    obs, reward, q, v = jax.jit(jax.vmap(run))(*map(f32, args))
    return {"obs": np.asarray(obs), "reward": np.asarray(reward), "qpos": q, "qvel": v}


@pytest.fixture(scope="module", params=TASKS)
def runs(request):
    task = request.param
    nu = sim.load_model(task.split("_")[0]).nu
    actions = np.random.default_rng(seed_of("actions", task)).uniform(-1, 1, (N_RUNS, STEPS, nu))
    want = dm_control_runs(task, actions)
    return task, mjx_runs(task, want, actions), want


def test_trajectories_match_dm_control(runs):
    task, got, want = runs
    contact = want["contact"][:, 1:]  # [n, T]: before or at step t
    for key, bounds in BOUNDS.items():
        err = np.abs(np.asarray(got[key]) - want[key]).max(-1)  # [n, T]
        for kind, (first, last) in bounds.items():
            runs_ = contact[:, -1] if kind == "contact" else ~contact[:, -1]
            if not runs_.any():
                continue
            e1, e_last = err[runs_, 0].max(), err[runs_, -1].max()
            assert e1 <= first, f"{task} {key} ({kind}) after 1 step: {e1:.2e}"
            assert e_last <= last, f"{task} {key} ({kind}) after {STEPS} steps: {e_last:.2e}"
        assert err[:, 0].max() > 0, "the runs are not dm_control's own"
    moved = np.abs(want["qpos"][:, -1] - want["qpos0"]).max()
    assert moved > 1e-2, "the actions move the system"


def touch_columns(task: str) -> np.ndarray:
    layout = observation_layout(task)
    start = np.cumsum([0] + [n for _, n in layout])
    return np.concatenate(
        [np.arange(s, s + n) for (k, n), s in zip(layout, start, strict=False) if k == "touch"]
        or [np.zeros(0, int)]
    )


def test_observations_and_rewards_along_trajectories_match(runs):
    task, got, want = runs
    touch = touch_columns(task)
    rest = np.setdiff1d(np.arange(want["obs"].shape[-1]), touch)
    for kind, runs_ in (("free", ~want["contact"][:, -1]), ("contact", want["contact"][:, -1])):
        tol = OBS_TOL[kind]
        np.testing.assert_allclose(
            got["obs"][runs_][..., rest],
            want["obs"][runs_][..., rest],
            rtol=tol,
            atol=tol,
            err_msg=f"{task} ({kind})",
        )
        np.testing.assert_allclose(
            got["reward"][runs_], want["reward"][runs_], rtol=tol, atol=tol, err_msg=task
        )
    assert got["reward"].dtype == np.float32
    if touch.size:
        np.testing.assert_allclose(
            got["obs"][..., touch],
            want["obs"][..., touch],
            rtol=TOUCH_RTOL,
            atol=TOUCH_ATOL,
            err_msg=f"{task} touch",
        )
        assert np.count_nonzero(want["obs"][..., touch] > 0.1) >= 4, "touch is exercised"


@pytest.mark.parametrize("domain", sim.DOMAINS)
def test_dm_control_setting_is_the_xml_and_fast_keeps_the_control_timestep(domain):
    domain_name = {"finger": "spin", "walker": "walk", "cartpole": "swingup"}[domain]
    want = suite.load(domain, domain_name).physics.model.opt
    got = sim.suite_model(domain, "dm_control").opt
    for name in ("timestep", "integrator", "cone", "solver", "iterations", "ls_iterations"):
        assert getattr(got, name) == getattr(want, name), name
    for name in ("tolerance", "ls_tolerance", "impratio", "disableflags", "gravity"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    energy = int(mujoco.mjtEnableBit.mjENBL_ENERGY)
    assert got.enableflags == want.enableflags & ~energy

    fast = sim.suite_model(domain, "fast").opt
    options = sim.FAST_OPTIONS[domain]
    assert fast.iterations == options.iterations < want.iterations
    assert fast.ls_iterations == options.ls_iterations < want.ls_iterations
    for name in ("timestep", "integrator", "cone"):
        assert getattr(fast, name) == getattr(want, name), name


def test_physics_setting_errors_and_default():
    defaults = {domain: sim.check_physics(None, domain) for domain in sim.DOMAINS}
    assert defaults == {"finger": "fast", "walker": "dm_control", "cartpole": "fast"}
    assert sim.check_physics("dm_control", "finger") == "dm_control"
    with pytest.raises(ValueError, match="valid: dm_control, fast"):
        sim.check_physics("mujoco", "finger")
    with pytest.raises(ValueError, match="whole multiple"):
        sim.n_substeps(0.025, 0.01)
    with pytest.raises(ValueError, match="iterations must be >= 1"):
        sim.PhysicsOptions(iterations=0)
    with pytest.raises(ValueError, match="unknown integrator"):
        sim.PhysicsOptions(integrator="verlet")


def test_control_is_clipped_to_ctrlrange():
    model = sim.put_model(sim.suite_model("walker", "fast"))
    ctrl = np.random.default_rng(0).uniform(-3, 3, (64, 6)).astype(np.float32)
    got = np.asarray(jax.vmap(lambda c: sim.clip_ctrl(model, c))(ctrl))
    np.testing.assert_array_equal(got, np.clip(ctrl, -1, 1))
    assert np.abs(ctrl).max() > 1
