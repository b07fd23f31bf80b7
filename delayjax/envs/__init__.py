"""Functional environments: the protocol, and a linear test system (MJX DMC tasks: issue 4)."""

from delayjax.envs.linear import LinearEnv, LinearState
from delayjax.envs.protocol import Env
from delayjax.envs.tasks import PAPER_TASKS, TASKS, check_task

__all__ = ["PAPER_TASKS", "TASKS", "Env", "LinearEnv", "LinearState", "check_task"]
