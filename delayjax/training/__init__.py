"""The training layer every agent family shares: the collect-and-train loop (:mod:`.loop`),
its settings and state (:mod:`.state`), the collect-strategy protocol (:mod:`.collect`) and
evaluation (:mod:`.evaluate`). It knows no agent family: ``dreamer`` and ``baselines`` depend
on it, never on each other."""

from delayjax.training.collect import Collect, Windows, check_delayed_env, delayed_envs
from delayjax.training.evaluate import episode_returns, policy, rollout
from delayjax.training.loop import Loop, windows_and_block
from delayjax.training.sharding import SEED_AXIS, check_seed_mesh, seed_mesh
from delayjax.training.state import LoopConfig, LoopState, block_shape

__all__ = [
    "SEED_AXIS",
    "Collect",
    "Loop",
    "LoopConfig",
    "LoopState",
    "Windows",
    "block_shape",
    "check_delayed_env",
    "check_seed_mesh",
    "delayed_envs",
    "episode_returns",
    "policy",
    "rollout",
    "seed_mesh",
    "windows_and_block",
]
