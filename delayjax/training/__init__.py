"""The training layer every agent family shares: the collect-and-train loop (:mod:`.loop`),
its settings and state (:mod:`.state`), the collect-strategy protocol (:mod:`.collect`),
evaluation (:mod:`.evaluate`) and device meshes (:mod:`.sharding`). It knows no agent family:
``dreamer`` and ``baselines`` depend on it, never on each other."""

from delayjax.training.collect import Collect, Windows, check_delayed_env, delayed_envs
from delayjax.training.evaluate import episode_returns, policy, rollout
from delayjax.training.loop import Loop, windows_and_block
from delayjax.training.sharding import (
    DATA_AXIS,
    SEED_AXIS,
    check_mesh,
    check_seed_mesh,
    data_mesh,
    loop_mesh,
    seed_mesh,
    state_sharding,
)
from delayjax.training.state import LoopConfig, LoopState, block_shape

__all__ = [
    "DATA_AXIS",
    "SEED_AXIS",
    "Collect",
    "Loop",
    "LoopConfig",
    "LoopState",
    "Windows",
    "block_shape",
    "check_delayed_env",
    "check_mesh",
    "check_seed_mesh",
    "data_mesh",
    "delayed_envs",
    "episode_returns",
    "loop_mesh",
    "policy",
    "rollout",
    "seed_mesh",
    "state_sharding",
    "windows_and_block",
]
