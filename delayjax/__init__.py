"""delayjax: world-model reinforcement learning under random observation and action delays.

Importing the package loads nothing else: each name below is imported on first use (PEP 562),
so that ``delayjax.methods`` and ``delayjax.options``, which import no JAX, serve a command
line that checks its flags before JAX loads.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

#: The subpackages and modules reachable as attributes.
_MODULES = (
    "baselines",
    "checkpoint",
    "delays",
    "dreamer",
    "envs",
    "expected",
    "methods",
    "options",
    "replay",
    "training",
)
#: Re-exported names and the module each comes from.
_NAMES = {
    "Agent": "delayjax.agent",
    "param_count": "delayjax.agent",
    "DelayConfig": "delayjax.delays",
    "DelayedEnv": "delayjax.delays",
    "Merged": "delayjax.expected",
    "expected_latent": "delayjax.expected",
    "expected_latent_plan": "delayjax.expected",
    "Loop": "delayjax.training",
    "LoopConfig": "delayjax.training",
    "delayed_envs": "delayjax.training",
}

if TYPE_CHECKING:  # what the names are, for type checkers and editors
    from delayjax import baselines, checkpoint, delays, dreamer, envs, methods, replay, training
    from delayjax.agent import Agent, param_count
    from delayjax.delays import DelayConfig, DelayedEnv
    from delayjax.expected import Merged, expected_latent, expected_latent_plan
    from delayjax.training import Loop, LoopConfig, delayed_envs


def __getattr__(name: str) -> Any:
    if name in _MODULES:
        return importlib.import_module(f"delayjax.{name}")
    if name in _NAMES:
        value = getattr(importlib.import_module(_NAMES[name]), name)
        globals()[name] = value  # later lookups skip this function
        return value
    raise AttributeError(f"module 'delayjax' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_MODULES, *_NAMES})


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
