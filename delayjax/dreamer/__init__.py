"""DreamerV3 (2024 recipe) loss building blocks as pure JAX functions.

Symlog and two-hot heads (:mod:`.transforms`), λ-returns and percentile return normalisation
(:mod:`.returns`), unimix categoricals and the KL loss with free bits (:mod:`.categorical`).
"""

from delayjax.dreamer.categorical import KLTerms, categorical_kl, kl_loss, unimix
from delayjax.dreamer.returns import (
    ReturnNormState,
    lambda_return,
    return_norm_apply,
    return_norm_init,
    return_norm_scale,
    return_norm_update,
)
from delayjax.dreamer.transforms import (
    symexp,
    symlog,
    twohot_bins,
    twohot_decode,
    twohot_encode,
)

__all__ = [
    "KLTerms",
    "ReturnNormState",
    "categorical_kl",
    "kl_loss",
    "lambda_return",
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
]
