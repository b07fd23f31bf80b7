"""delayjax: world-model reinforcement learning under random observation and action delays."""

from delayjax import baselines, checkpoint, delays, dreamer, envs, methods, replay, training
from delayjax.agent import Agent, param_count
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.expected import Merged, expected_latent, expected_latent_plan
from delayjax.training import Loop, LoopConfig, delayed_envs

__version__ = "0.1.0"

__all__ = [
    "Agent",
    "DelayConfig",
    "DelayedEnv",
    "Loop",
    "LoopConfig",
    "Merged",
    "__version__",
    "baselines",
    "checkpoint",
    "delayed_envs",
    "delays",
    "dreamer",
    "envs",
    "expected_latent",
    "expected_latent_plan",
    "methods",
    "param_count",
    "replay",
    "training",
]
