"""dm_control's cartpole domain (``dm_control/suite/cartpole.py``, one pole): balance, swingup.

A cart on a rail (slider, actuated with gear 10) carrying a hinged pole. dm_control sets no
control timestep, so a control step is one physics step of the XML's 0.01 s (RK4); 10 s
episodes (1000 control steps).

Observations (dm_control's keys, in order; sizes in floats):

* ``position`` (3): cart position (m), then the pole's ``zz`` and ``xz`` rotation entries
  (cosine and sine of its angle from upright).
* ``velocity`` (2): ``qvel`` (cart m/s, pole rad/s).

Reward (dense, both tasks): ``upright * centered * small_control * small_velocity`` with
``upright = (cos + 1) / 2``, ``centered = (1 + tolerance(x, margin 2)) / 2``,
``small_control = (4 + tolerance(ctrl, margin 1, quadratic, 0)) / 5``,
``small_velocity = (1 + tolerance(pole velocity, margin 5)) / 2``.

Initial state: balance: cart ``uniform(-0.1, 0.1)``, pole ``uniform(-0.034, 0.034)`` rad;
swingup: cart ``0.01 N(0, 1)``, pole ``pi + 0.01 N(0, 1)``; both: ``qvel = 0.01 N(0, I)``.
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

CONTROL_TIMESTEP = 0.01  # the XML's physics timestep
TIME_LIMIT = 10.0


def _slider_qpos(m: mjx.Model) -> int:
    return int(m.jnt_qposadr[sim.object_id(m, mujoco.mjtObj.mjOBJ_JOINT, "slider")])


@dataclasses.dataclass(frozen=True)
class Balance(Task):
    """Keep the pole up (``swing_up=False``: starts near upright; ``True``: starts hanging)."""

    name: str = "cartpole_balance"
    domain: str = "cartpole"
    control_timestep: float = CONTROL_TIMESTEP
    time_limit: float = TIME_LIMIT
    swing_up: bool = False

    def initial_state(self, key: jax.Array, model: mjx.Model, data: mjx.Data) -> TaskInit:
        k_cart, k_pole, k_vel = jax.random.split(key, 3)
        dtype = data.qpos.dtype
        if self.swing_up:
            cart = 0.01 * jax.random.normal(k_cart, (), dtype)
            pole = jnp.pi + 0.01 * jax.random.normal(k_pole, (model.nq - 1,), dtype)
        else:
            cart = jax.random.uniform(k_cart, (), dtype, -0.1, 0.1)
            pole = jax.random.uniform(k_pole, (model.nq - 1,), dtype, -0.034, 0.034)
        qpos = jnp.concatenate([cart[None], pole])
        qvel = 0.01 * jax.random.normal(k_vel, (model.nv,), dtype)
        return TaskInit(qpos, qvel, zeros_target())

    def observation(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> dict:
        del target
        cart = data.qpos[_slider_qpos(model)]
        poles = data.xmat[2:]
        cos_sin = jnp.stack([poles[:, 2, 2], poles[:, 0, 2]], 1).ravel()  # [zz, xz] per pole
        position = jnp.concatenate([cart[None], cos_sin])
        return {"position": position, "velocity": data.qvel}

    def reward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> jax.Array:
        del target
        upright = (data.xmat[2:, 2, 2] + 1) / 2
        centered = (1 + tolerance(data.qpos[_slider_qpos(model)], margin=2)) / 2
        small_control = tolerance(data.ctrl, margin=1, value_at_margin=0, sigmoid="quadratic")[0]
        small_control = (4 + small_control) / 5
        small_velocity = (1 + tolerance(data.qvel[1:], margin=5).min()) / 2
        return (upright.mean() * small_control * small_velocity * centered).astype(data.qpos.dtype)


TASKS = (
    Balance(name="cartpole_balance", swing_up=False),
    Balance(name="cartpole_swingup", swing_up=True),
)
