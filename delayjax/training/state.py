"""The loop's settings and state: :class:`LoopConfig`, :func:`block_shape`, :class:`LoopState`.

A block is ``env_steps`` steps of the batched environment followed by ``updates`` gradient
updates; ``updates / env_steps`` realises the train ratio::

    updates per env step = train_ratio * num_envs / (batch_size * batch_length)

(train ratio = replayed steps per policy step, DreamerV3's definition; ``batch_length`` is
the steps of a window that are trained on, one for the model-free agents).
"""

from __future__ import annotations

from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import jax
from flax import struct

from delayjax import replay as rb
from delayjax._checks import positive_int


@dataclass(frozen=True)
class LoopConfig:
    """Static settings of the loop.

    Attributes:
      num_envs: environments stepped together (policy steps per env step = ``num_envs``).
      train_ratio: replayed steps per policy step (DreamerV3's; 512 for DMC).
      capacity: replay steps stored per environment.
      train_start: steps per environment in the replay before updates begin (at least one
        window of ``batch_length + 1`` steps is always required).
      blocks_per_chunk: blocks per jitted ``chunk`` call (see module docstring).
      max_denominator: largest ``env_steps`` a block may take to realise the train ratio.
      max_replay_bytes: refuse (``ValueError``, before anything is allocated) a replay larger
        than this, summed over seeds; ``None``: no limit.
      diag_steps / diag_micro: horizon of the d-step prediction error (at most the batch
        length) and the most micro-batches of the gradient variance in ``Loop.diagnose`` (the
        largest count up to it that divides the batch size).
      data_shards: env groups the replay samples apart (``ReplayConfig.shards``), each drawing
        its share of an update's windows from its own envs; data parallelism lays one group or
        more on each device of a mesh's data axis (:mod:`.sharding`). Must divide ``num_envs``
        and the update's batch size. 1: one uniform draw over all envs.
    """

    num_envs: int = 16
    train_ratio: float = 512.0
    capacity: int = 100_000
    train_start: int = 0
    blocks_per_chunk: int = 64
    max_denominator: int = 64
    max_replay_bytes: int | None = None
    diag_steps: int = 8
    diag_micro: int = 4
    data_shards: int = 1

    def __post_init__(self) -> None:
        for name in ("num_envs", "capacity", "blocks_per_chunk", "max_denominator", "data_shards"):
            positive_int(getattr(self, name), f"LoopConfig.{name}", numpy=False)
        if not self.train_ratio > 0:
            raise ValueError(f"LoopConfig.train_ratio must be > 0, got {self.train_ratio}")
        if self.diag_steps < 1 or self.diag_micro < 2:
            raise ValueError(
                f"LoopConfig needs diag_steps >= 1 and diag_micro >= 2, got {self.diag_steps}, "
                f"{self.diag_micro}"
            )
        if self.num_envs % self.data_shards:
            raise ValueError(
                f"LoopConfig.data_shards ({self.data_shards}) must divide num_envs "
                f"({self.num_envs}): every shard steps the same number of envs"
            )
        if self.train_start < 0:
            raise ValueError(f"LoopConfig.train_start must be >= 0, got {self.train_start}")


def block_shape(config: LoopConfig, batch_size: int, batch_length: int) -> tuple[int, int]:
    """``(env_steps, updates)`` per block, the train ratio as a small fraction.

    Raises ``ValueError`` if the ratio cannot be met within ``max_denominator`` env steps to 1%.
    """
    want = config.train_ratio * config.num_envs / (batch_size * batch_length)
    frac = Fraction(want).limit_denominator(config.max_denominator)
    if frac == 0 or abs(float(frac) - want) > 0.01 * want:
        raise ValueError(
            f"train_ratio {config.train_ratio} with {config.num_envs} envs and batch "
            f"{batch_size}x{batch_length} needs {want:.4g} updates per env step, which no block "
            f"of <= {config.max_denominator} env steps realises; change train_ratio or num_envs"
        )
    return frac.denominator, frac.numerator


@struct.dataclass
class LoopState:
    """Everything the loop carries (one agent; ``seeds > 1`` adds a leading seed axis).

    ``episode_return``/``episode_length`` ``[N]`` run over the current episodes;
    ``env_steps`` counts batched env steps (policy steps = ``env_steps * num_envs``).
    """

    train: Any
    env: Any
    act: Any
    replay: rb.ReplayState
    key: jax.Array
    env_steps: jax.Array
    episode_return: jax.Array
    episode_length: jax.Array


__all__ = ["LoopConfig", "LoopState", "block_shape"]
