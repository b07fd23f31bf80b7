"""DreamerV3 (2024 recipe) as pure JAX functions over explicit state.

Building blocks: symlog and two-hot (:mod:`.transforms`), λ-returns and percentile return
normalisation (:mod:`.returns`), unimix categoricals and the KL with free bits
(:mod:`.categorical`), layers (:mod:`.nets`), the block-GRU RSSM (:mod:`.rssm`), encoders,
decoders and heads (:mod:`.heads`), LaProp with adaptive clipping (:mod:`.optim`).
The agent (:mod:`.agent`: init, act, loss, train), its hyperparameters and presets
(:mod:`.config`) and the jitted collect-and-train loop (:mod:`.loop`). The delay-aware agent
(:mod:`.delayed`, :mod:`.beliefs`, :mod:`.delayed_loop`) and its dynamics diagnostics
(:mod:`.diagnostics`, :mod:`.gradvar`); the world model trained alone (:mod:`.world_model`).
"""

from delayjax.dreamer.agent import ActState, Dreamer, Losses, TrainState, param_count
from delayjax.dreamer.categorical import KLTerms, categorical_kl, kl_loss, unimix
from delayjax.dreamer.config import PRESETS, DreamerConfig, preset
from delayjax.dreamer.delayed import DelayedActState, DelayedDreamer
from delayjax.dreamer.delayed_loop import DelayedLoop, delayed_envs
from delayjax.dreamer.diagnostics import diagnostics, prediction_errors
from delayjax.dreamer.gradvar import microbatch_grad_variance
from delayjax.dreamer.loop import Loop, LoopConfig, LoopState, block_shape
from delayjax.dreamer.optim import OptimConfig, laprop
from delayjax.dreamer.returns import (
    ReturnNormState,
    lambda_return,
    replay_lambda_return,
    return_norm_apply,
    return_norm_init,
    return_norm_scale,
    return_norm_update,
)
from delayjax.dreamer.rssm import RSSM, RSSMState
from delayjax.dreamer.transforms import (
    symexp,
    symlog,
    twohot_bins,
    twohot_decode,
    twohot_encode,
)
from delayjax.dreamer.world_model import (
    WorldModelState,
    world_model_init,
    world_model_loss,
    world_model_loss_grad_variance,
    world_model_update,
)

__all__ = [
    "PRESETS",
    "RSSM",
    "ActState",
    "DelayedActState",
    "DelayedDreamer",
    "DelayedLoop",
    "Dreamer",
    "DreamerConfig",
    "KLTerms",
    "Loop",
    "LoopConfig",
    "LoopState",
    "Losses",
    "OptimConfig",
    "RSSMState",
    "ReturnNormState",
    "TrainState",
    "WorldModelState",
    "block_shape",
    "categorical_kl",
    "delayed_envs",
    "diagnostics",
    "kl_loss",
    "lambda_return",
    "laprop",
    "microbatch_grad_variance",
    "param_count",
    "prediction_errors",
    "preset",
    "replay_lambda_return",
    "return_norm_apply",
    "return_norm_init",
    "return_norm_scale",
    "return_norm_update",
    "symexp",
    "symlog",
    "twohot_bins",
    "twohot_decode",
    "twohot_encode",
    "unimix",
    "world_model_init",
    "world_model_loss",
    "world_model_loss_grad_variance",
    "world_model_update",
]
