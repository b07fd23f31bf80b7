"""dm_control's planar walker domain (``dm_control/suite/walker.py``): stand, walk, run.

A planar biped (root slides x, z and hinge y; hips, knees, ankles actuated). 0.025 s control
steps (10 physics steps of the XML's 0.0025 s), 25 s episodes (1000 control steps).

Observations (dm_control's keys, in order; sizes in floats):

* ``orientations`` (14): ``xx`` and ``xz`` of the world rotation matrix of each of the 7 bodies
  (torso, right thigh, leg, foot, left thigh, leg, foot), body-major.
* ``height`` (1): torso height (m, body origin ``z``).
* ``velocity`` (9): ``qvel`` (rootz, rootx m/s; rooty and the six joints rad/s).

Reward: ``stand = (3 * tolerance(height, [1.2, inf], margin 0.6) + (1 + upright) / 2) / 4``
(``upright``: the torso's ``zz``); stand returns it, walk (1 m/s) and run (8 m/s) multiply it by
``(5 * tolerance(v_x, [speed, inf], margin speed / 2, linear, 0.5) + 1) / 6``, ``v_x`` the
torso subtree's centre-of-mass velocity along x.

Initial state (dm_control's ``randomize_limited_and_rotational_joints``): rooty uniform in
``[-pi, pi)``, the six limited joints uniform in their ranges, root slides at 0 (torso origin
1.3 m up), velocities zero; no collision check, so the walker may start in the floor.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx

from delayjax.envs import physics as sim
from delayjax.envs.rewards import tolerance
from delayjax.envs.task import Task, TaskInit, zeros_target

CONTROL_TIMESTEP = 0.025
TIME_LIMIT = 25.0
STAND_HEIGHT = 1.2  # m
WALK_SPEED = 1.0  # m/s
RUN_SPEED = 8.0  # m/s


def _torso(m: mjx.Model) -> int:
    return sim.object_id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")


@dataclasses.dataclass(frozen=True)
class PlanarWalker(Task):
    """Stand up (``move_speed = 0``) or move forward at ``move_speed`` m/s or faster."""

    name: str = "walker_stand"
    domain: str = "walker"
    control_timestep: float = CONTROL_TIMESTEP
    time_limit: float = TIME_LIMIT
    move_speed: float = 0.0

    def __post_init__(self) -> None:
        if self.move_speed < 0:
            raise ValueError(f"move_speed must be non-negative, got {self.move_speed}")

    def initial_state(self, key: jax.Array, model: mjx.Model, data: mjx.Data) -> TaskInit:
        qpos = sim.random_joint_positions(key, model)
        return TaskInit(qpos, jnp.zeros_like(data.qvel), zeros_target())

    def observation(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> dict:
        del target
        return {
            "orientations": data.xmat[1:, 0, ::2].ravel(),
            "height": data.xpos[_torso(model), 2:],
            "velocity": data.qvel,
        }

    def reward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> jax.Array:
        del target
        torso = _torso(model)
        standing = tolerance(
            data.xpos[torso, 2], bounds=(STAND_HEIGHT, float("inf")), margin=STAND_HEIGHT / 2
        )
        upright = (1 + data.xmat[torso, 2, 2]) / 2
        stand = (3 * standing + upright) / 4
        if self.move_speed == 0:
            return stand.astype(data.qpos.dtype)
        move = tolerance(
            sim.sensor(model, data, "torso_subtreelinvel")[0],
            bounds=(self.move_speed, float("inf")),
            margin=self.move_speed / 2,
            value_at_margin=0.5,
            sigmoid="linear",
        )
        return (stand * (5 * move + 1) / 6).astype(data.qpos.dtype)


TASKS = (
    PlanarWalker(name="walker_stand", move_speed=0.0),
    PlanarWalker(name="walker_walk", move_speed=WALK_SPEED),
    PlanarWalker(name="walker_run", move_speed=RUN_SPEED),
)
