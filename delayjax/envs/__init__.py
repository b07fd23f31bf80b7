"""Functional environments: the protocol, and a linear test system (MJX DMC tasks: issue 4)."""

from delayjax.envs.linear import LinearEnv, LinearState
from delayjax.envs.protocol import Env

__all__ = ["Env", "LinearEnv", "LinearState"]
