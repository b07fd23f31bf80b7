"""The interface between one DeepMind Control task and the MJX environment that runs it.

A ``Task`` holds the static facts of a dm_control task (its domain, control timestep, time limit)
and four pure functions over MJX model and data. The environment (``delayjax.envs.dmc``) owns
physics stepping, action repeat, time limits, resets and rendering; a task only says how an
episode starts, what the agent observes and what it is rewarded. All functions act on one
environment instance; the environment batches them with ``jax.vmap``.

``target`` is a float32 ``[3]`` world position that a task may randomise per episode (finger
turn's target site); tasks without one return and ignore zeros. dm_control moves the target by
editing ``model.site_pos``; a per-environment model would be costly under ``vmap``, so the target
lives in the environment state and ``after_forward`` writes it into ``data.site_xpos`` (and the
sensors that read it) after every physics update.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import jax
import jax.numpy as jnp
import mujoco
from mujoco import mjx


class TaskInit(NamedTuple):
    """An episode's initial state: ``qpos [nq]``, ``qvel [nv]``, ``target [3]`` (world, metres)."""

    qpos: jax.Array
    qvel: jax.Array
    target: jax.Array


@dataclasses.dataclass(frozen=True)
class Task:
    """One dm_control task. Subclasses override the methods; instances are static (hashable).

    Attributes:
      name: delayjax task name, e.g. ``"finger_spin"``.
      domain: the ``dm_control.suite`` module the model XML comes from, e.g. ``"finger"``.
      control_timestep: seconds per control step (dm_control's ``_CONTROL_TIMESTEP``, or the
        physics timestep where the domain sets none).
      time_limit: episode length in seconds (1000 control steps for every task here).
    """

    name: str
    domain: str
    control_timestep: float
    time_limit: float

    def prepare(self, mj_model: mujoco.MjModel) -> mujoco.MjModel:
        """A copy of the suite model with the task's constant edits (dm_control makes them in
        ``initialize_episode``, the same every episode: site colours, sizes, damping)."""
        return mj_model

    def initial_state(self, key: jax.Array, model: mjx.Model, data: mjx.Data) -> TaskInit:
        """Draws an episode's initial state with dm_control's law (``data`` is a fresh
        ``mjx.make_data`` to run ``mjx.forward`` on, e.g. for collision checks)."""
        raise NotImplementedError

    def after_forward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> mjx.Data:
        """Puts per-episode quantities held outside the model (``target``) into ``data``, where
        dm_control's model edits would put them (site positions, sensor readings)."""
        del model, target
        return data

    def observation(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> dict:
        """dm_control's observation dict, same keys, order and values (arrays of the data's
        float dtype, each at least 1-d)."""
        raise NotImplementedError

    def reward(self, model: mjx.Model, data: mjx.Data, target: jax.Array) -> jax.Array:
        """dm_control's reward for the state in ``data`` (``[]``, the data's float dtype)."""
        raise NotImplementedError


def zeros_target() -> jax.Array:
    """The ``target`` of tasks that have none."""
    return jnp.zeros(3, jnp.float32)
