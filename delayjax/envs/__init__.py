"""Functional environments: the protocol, a linear test system, dm_control-style rewards (MJX DMC
tasks: issue 4)."""

from delayjax.envs.linear import LinearEnv, LinearState
from delayjax.envs.protocol import Env
from delayjax.envs.rewards import tolerance
from delayjax.envs.tasks import PAPER_TASKS, TASKS, check_task

__all__ = ["PAPER_TASKS", "TASKS", "Env", "LinearEnv", "LinearState", "check_task", "tolerance"]
