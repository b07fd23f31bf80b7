"""delayjax: world-model reinforcement learning under random observation and action delays."""

from delayjax import checkpoint, delays, dreamer, envs, replay
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.expected import Merged, expected_latent, expected_latent_plan

__version__ = "0.1.0"

__all__ = [
    "DelayConfig",
    "DelayedEnv",
    "Merged",
    "__version__",
    "checkpoint",
    "delays",
    "dreamer",
    "envs",
    "expected_latent",
    "expected_latent_plan",
    "replay",
]
