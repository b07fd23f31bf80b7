"""delayjax: world-model reinforcement learning under random observation and action delays."""

from delayjax import delays, envs
from delayjax.delays import DelayConfig, DelayedEnv

__version__ = "0.1.0"

__all__ = ["DelayConfig", "DelayedEnv", "__version__", "delays", "envs"]
