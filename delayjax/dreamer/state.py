"""The DreamerV3 agent's state and loss records: what training updates (``TrainState``), the
acting carry (``ActState``), the scalar loss terms (``Losses``) and the world model's part of
the loss (``WorldModelTerms``)."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
from flax import struct

from delayjax.dreamer.returns import ReturnNormState
from delayjax.dreamer.rssm import RSSMState

Params = Any


@struct.dataclass
class TrainState:
    """Everything training updates: ``params`` (dict of the modules' params), the slow critic,
    the optimiser state, the return normaliser and the update count; ``delay``: the online
    delay statistics of the delay-aware agent (``None`` for plain DreamerV3)."""

    params: dict
    slow_critic: Params
    opt_state: Any
    retnorm: ReturnNormState
    updates: jax.Array
    delay: Any = None


@struct.dataclass
class ActState:
    """Per-environment acting carry: the posterior ``latent`` ``[N, ...]`` and the previous
    ``action`` ``[N, A]``."""

    latent: RSSMState
    action: jax.Array


class Losses(NamedTuple):
    """Scalar loss terms (means over their steps) before scaling."""

    rec: jax.Array
    rew: jax.Array
    con: jax.Array
    dyn: jax.Array
    rep: jax.Array
    policy: jax.Array
    value: jax.Array
    repval: jax.Array


class WorldModelTerms(NamedTuple):
    """The world model's part of the loss on windows ``[B, 1 + T]`` (``Dreamer.world_model_terms``).

    Attributes:
      post: posterior states ``[B, T]``. post_probs / prior_probs: ``[B, T, stoch, classes]``
        (unimix applied). feat: features ``[B, T, F]``. rest: the records of steps ``1..T``.
      mask: float32 ``[B, T]``, 1 on real records. rec / rew / con: per-step losses ``[B, T]``.
      kl: ``KLTerms`` per step (``dyn`` and ``rep`` with free bits, ``kl`` without).
    """

    post: RSSMState
    post_probs: jax.Array
    prior_probs: jax.Array
    feat: jax.Array
    rest: dict
    mask: jax.Array
    rec: jax.Array
    rew: jax.Array
    con: jax.Array
    kl: Any


__all__ = ["ActState", "Losses", "TrainState", "WorldModelTerms"]
