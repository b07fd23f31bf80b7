"""dm_control's finger domain (``dm_control/suite/finger.py``): spin, turn_easy, turn_hard.

A two-link planar finger (actuated proximal and distal hinges) and a free-spinning body on an
unactuated hinge. 0.02 s control steps (2 physics steps of the XML's 0.01 s), 20 s episodes
(1000 control steps).

Observations (dm_control's keys, in order; sizes in floats):

* ``position`` (4): proximal and distal joint angles (rad), then the spinner tip's ``(x, z)``
  relative to the spinner's hinge (m).
* ``velocity`` (3): proximal, distal and spinner hinge angular velocities (rad/s).
* ``touch`` (2): ``log1p`` of the fingertip's top and bottom touch sensors (N).
* turn only: ``target_position`` (2): the target's ``(x, z)`` relative to the hinge (m), and
  ``dist_to_target`` (1): tip-to-target distance minus the target radius (m, negative inside).

Rewards: spin ``1[hinge velocity <= -15 rad/s]``; turn ``1[dist_to_target <= 0]``.

Initial state: joints drawn uniformly (limited finger joints in their range, the spinner hinge
in ``[-pi, pi)``), redrawn until no geoms touch (dm_control's ``_set_random_joint_angles``,
here a ``lax.while_loop`` over at most 1000 attempts; the last draw is kept if all 1000 touch,
where dm_control raises; with about 9 % of draws touching that never happens); velocities
zero. Turn first draws the target angle ``uniform(-pi, pi)`` on the circle of radius
``sum(cap1 size)`` (0.13 m) around the hinge. Every draw has its own key.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from delayjax.envs import physics as sim
from delayjax.envs.task import Task, TaskInit, zeros_target

CONTROL_TIMESTEP = 0.02
TIME_LIMIT = 20.0
SPIN_VELOCITY = 15.0  # rad/s
SPIN_HINGE_DAMPING = 0.03
EASY_TARGET_SIZE = 0.07
HARD_TARGET_SIZE = 0.03
MAX_ATTEMPTS = 1000

_SITE, _JOINT, _GEOM = mujoco.mjtObj.mjOBJ_SITE, mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_GEOM


def collision_free_joint_angles(
    key: jax.Array, m: mjx.Model, d: mjx.Data, max_attempts: int = MAX_ATTEMPTS
) -> tuple[jax.Array, jax.Array]:
    """Random joint angles (``sim.random_joint_positions``) redrawn until no contact.

    Returns ``(qpos [nq], attempts)``, ``attempts`` int32 ``[]`` the number of draws made
    (``max_attempts`` at most; the last draw is kept if all touch). Each draw costs kinematics
    and collision detection only.
    """

    def touching(qpos: jax.Array) -> jax.Array:
        return sim.penetrating_contacts(sim.contacts_at(m, d, qpos)) > 0

    def draw(carry):
        key, _, _, attempts = carry
        key, sub = jax.random.split(key)
        qpos = sim.random_joint_positions(sub, m)
        return key, qpos, touching(qpos), attempts + 1

    def again(carry):
        _, _, touch, attempts = carry
        return touch & (attempts < max_attempts)

    start = (key, m.qpos0, jnp.ones((), bool), jnp.zeros((), jnp.int32))
    _, qpos, _, attempts = jax.lax.while_loop(again, draw, start)
    return qpos, attempts


def _tip_position(m: mjx.Model, d: mjx.Data) -> jax.Array:
    """The tip site's ``(x, z)`` relative to the spinner body (m), ``[2]``."""
    return sim.sensor(m, d, "tip")[::2] - sim.sensor(m, d, "spinner")[::2]


def _target_position(m: mjx.Model, d: mjx.Data, target: jax.Array) -> jax.Array:
    """The target's ``(x, z)`` relative to the spinner body (m), ``[2]``."""
    return target[::2] - sim.sensor(m, d, "spinner")[::2]


def _finger_observation(m: mjx.Model, d: mjx.Data) -> dict[str, jax.Array]:
    position = jnp.concatenate(
        [sim.sensor(m, d, "proximal"), sim.sensor(m, d, "distal"), _tip_position(m, d)]
    )
    velocity = jnp.concatenate(
        [
            sim.sensor(m, d, "proximal_velocity"),
            sim.sensor(m, d, "distal_velocity"),
            sim.sensor(m, d, "hinge_velocity"),
        ]
    )
    touch = jnp.log1p(
        jnp.concatenate([sim.sensor(m, d, "touchtop"), sim.sensor(m, d, "touchbottom")])
    )
    return {"position": position, "velocity": velocity, "touch": touch}


def _initial_joints(key: jax.Array, m: mjx.Model, d: mjx.Data) -> tuple[jax.Array, jax.Array]:
    qpos, _ = collision_free_joint_angles(key, m, d)
    return qpos, jnp.zeros_like(d.qvel)


@dataclasses.dataclass(frozen=True)
class Spin(Task):
    """Spin the body: reward 1 while its hinge turns at <= -15 rad/s."""

    name: str = "finger_spin"
    domain: str = "finger"
    control_timestep: float = CONTROL_TIMESTEP
    time_limit: float = TIME_LIMIT

    def prepare(self, mj_model: mujoco.MjModel) -> mujoco.MjModel:
        """Target and tip sites invisible, spinner hinge damping 0.03 (dm_control's Spin)."""
        m = mj_model.__copy__()
        for site in ("target", "tip"):
            m.site_rgba[sim.object_id(m, _SITE, site), 3] = 0
        hinge = sim.object_id(m, _JOINT, "hinge")
        m.dof_damping[m.jnt_dofadr[hinge]] = SPIN_HINGE_DAMPING
        return m

    def initial_state(self, key: jax.Array, model: mjx.Model, data: mjx.Data) -> TaskInit:
        qpos, qvel = _initial_joints(key, model, data)
        return TaskInit(qpos, qvel, zeros_target())

    def observation(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> dict:
        del target
        return _finger_observation(model, data)

    def reward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> jax.Array:
        del target
        spinning = sim.sensor(model, data, "hinge_velocity")[0] <= -SPIN_VELOCITY
        return spinning.astype(data.qpos.dtype)


@dataclasses.dataclass(frozen=True)
class Turn(Task):
    """Turn the body's tip into a target circle of radius ``target_radius`` (m)."""

    name: str = "finger_turn_easy"
    domain: str = "finger"
    control_timestep: float = CONTROL_TIMESTEP
    time_limit: float = TIME_LIMIT
    target_radius: float = EASY_TARGET_SIZE

    def __post_init__(self) -> None:
        if not self.target_radius > 0:
            raise ValueError(f"target_radius must be positive, got {self.target_radius}")

    def prepare(self, mj_model: mujoco.MjModel) -> mujoco.MjModel:
        """Target site radius ``target_radius`` (dm_control's Turn)."""
        m = mj_model.__copy__()
        m.site_size[sim.object_id(m, _SITE, "target"), 0] = self.target_radius
        return m

    def initial_state(self, key: jax.Array, model: mjx.Model, data: mjx.Data) -> TaskInit:
        k_target, k_joints = jax.random.split(key)
        angle = jax.random.uniform(k_target, (), minval=-jnp.pi, maxval=jnp.pi)
        hinge = sim.object_id(model, _JOINT, "hinge")
        anchor = mjx.kinematics(model, data).xanchor[hinge]
        radius = model.geom_size[sim.object_id(model, _GEOM, "cap1")].sum()
        # dm_control moves the target site's x and z; its y stays the XML's (world frame: the
        # site is a child of the world body).
        site_y = model.site_pos[sim.object_id(model, _SITE, "target"), 1]
        target = jnp.stack(
            [anchor[0] + radius * jnp.sin(angle), site_y, anchor[2] + radius * jnp.cos(angle)]
        ).astype(jnp.float32)
        qpos, qvel = _initial_joints(k_joints, model, data)
        return TaskInit(qpos, qvel, target)

    def after_forward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> mjx.Data:
        """Puts the target site, and the ``target`` sensor reading it, at ``target`` (what
        dm_control's edit of ``model.site_pos`` gives)."""
        site = sim.object_id(model, _SITE, "target")
        sensor = sim.object_id(model, mujoco.mjtObj.mjOBJ_SENSOR, "target")
        adr = int(model.sensor_adr[sensor])
        target = target.astype(data.site_xpos.dtype)
        return data.replace(
            site_xpos=data.site_xpos.at[site].set(target),
            sensordata=data.sensordata.at[adr : adr + 3].set(target),
        )

    def observation(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> dict:
        obs = _finger_observation(model, data)
        obs["target_position"] = _target_position(model, data, target)
        obs["dist_to_target"] = self._dist_to_target(model, data, target)[None]
        return obs

    def reward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> jax.Array:
        return (self._dist_to_target(model, data, target) <= 0).astype(data.qpos.dtype)

    def _dist_to_target(self, m: mjx.Model, d: mjx.Data, target: jax.Array) -> jax.Array:
        """Signed distance from the tip to the target circle (m, negative inside), ``[]``."""
        to_target = _target_position(m, d, target) - _tip_position(m, d)
        return jnp.linalg.norm(to_target) - self.target_radius


TASKS = (
    Spin(),
    Turn(name="finger_turn_easy", target_radius=EASY_TARGET_SIZE),
    Turn(name="finger_turn_hard", target_radius=HARD_TARGET_SIZE),
)
