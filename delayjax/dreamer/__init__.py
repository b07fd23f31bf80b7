"""DreamerV3 (2024 recipe) as pure JAX functions over explicit state.

Building blocks: symlog and two-hot (:mod:`.transforms`), λ-returns and percentile return
normalisation (:mod:`.returns`), unimix categoricals and the KL with free bits
(:mod:`.categorical`), layers (:mod:`.nets`), the block-GRU RSSM (:mod:`.rssm`), encoders,
decoders and heads (:mod:`.heads`), LaProp with adaptive clipping (:mod:`.optim`).
The agent (:mod:`.agent`: init, act, loss, train), its hyperparameters and presets
(:mod:`.config`) and how :class:`delayjax.training.Loop` trains it (:mod:`.collect`). The
delay-aware agent (:mod:`.delayed`, :mod:`.beliefs`) and its dynamics diagnostics
(:mod:`.diagnostics`, :mod:`.gradvar`); the world model trained alone (:mod:`.world_model`).
"""

from delayjax.dreamer.agent import ActState, Dreamer, Losses, TrainState
from delayjax.dreamer.categorical import KLTerms, categorical_kl, kl_loss, unimix
from delayjax.dreamer.collect import DelayedStream, WorldModelStream
from delayjax.dreamer.config import PRESETS, DreamerConfig, preset
from delayjax.dreamer.delayed import DelayedActState, DelayedDreamer
from delayjax.dreamer.diagnostics import diagnostics, prediction_errors
from delayjax.dreamer.gradvar import microbatch_grad_variance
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
    "DelayedStream",
    "Dreamer",
    "DreamerConfig",
    "KLTerms",
    "Losses",
    "OptimConfig",
    "RSSMState",
    "ReturnNormState",
    "TrainState",
    "WorldModelState",
    "WorldModelStream",
    "categorical_kl",
    "diagnostics",
    "kl_loss",
    "lambda_return",
    "laprop",
    "microbatch_grad_variance",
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
