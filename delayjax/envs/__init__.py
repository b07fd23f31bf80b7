"""Functional environments: the protocol, a linear test system, dm_control-style rewards and the
DeepMind Control tasks on MJX (``make``, ``DMCEnv``) and their on-device renderer (``render``)."""

from delayjax.envs import _mjx, raycast, render  # noqa: F401  (_mjx first: quiet mjx import)
from delayjax.envs.dmc import (
    DMCConfig,
    DMCEnv,
    DMCState,
    get_task,
    make,
    observation_layout,
)
from delayjax.envs.linear import LinearEnv, LinearState
from delayjax.envs.names import PAPER_TASKS, TASKS, check_task
from delayjax.envs.protocol import Env
from delayjax.envs.render import Scene, make_scene, render_ids, render_rgb
from delayjax.envs.rewards import tolerance
from delayjax.envs.vector import VectorEnv, VectorState

__all__ = [
    "PAPER_TASKS",
    "TASKS",
    "DMCConfig",
    "DMCEnv",
    "DMCState",
    "Env",
    "LinearEnv",
    "LinearState",
    "Scene",
    "VectorEnv",
    "VectorState",
    "check_task",
    "get_task",
    "make",
    "make_scene",
    "observation_layout",
    "raycast",
    "render",
    "render_ids",
    "render_rgb",
    "tolerance",
]
