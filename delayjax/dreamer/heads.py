"""Encoders, decoders and prediction heads of the 2024 DreamerV3 recipe (flax linen).

Sources: ``danijar/dreamerv3`` HEAD ``dreamerv3/rssm.py`` (``Encoder``, ``Decoder``) and
``embodied/jax/heads.py`` / ``outs.py``. Every module maps ``[N, ...]`` inputs to ``[N, ...]``
outputs; callers flatten ``[B, T]`` into ``N``.

- Pixels (uint8 ``[N, 64, 64, 3]``): ``x / 255 - 0.5``, then per stage a kernel-5 stride-1
  convolution, 2x2 max pool, RMSNorm and SiLU, channels ``depth * (2, 3, 4, 4)``, down to
  ``4 x 4``; tokens are the flattened ``4 x 4 x 4 depth`` map. The decoder mirrors it with
  nearest upsampling; its ``4 x 4`` map comes from a block-linear projection of ``h`` (8 blocks)
  plus a 2-layer MLP of ``z``; the output is a sigmoid image in [0, 1].
- Vectors: ``symlog(x)`` into an MLP; decoded in symlog space (loss ``(pred - symlog(x))^2``).
- Reward and value: an MLP then 255 logits over two-hot bins (zero-initialised output layer,
  so initial predictions are exactly 0). Continue: an MLP then one Bernoulli logit.
- Actor for bounded continuous actions: ``Normal(tanh(mean), std)`` with
  ``std = (maxstd - minstd) * sigmoid(raw + 2) + minstd``; output layer scaled by 0.01.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from delayjax.dreamer.nets import (
    MLP,
    BlockLinear,
    Conv,
    DenseNormAct,
    Linear,
    RMSNorm,
    max_pool2,
    upsample2,
)
from delayjax.dreamer.transforms import symlog, twohot_encode

#: Channel multipliers of the CNN stages (each halves the resolution): depth x (2, 3, 4, 4).
CNN_MULTS = (2, 3, 4, 4)


def is_image(shape: Sequence[int]) -> bool:
    return len(shape) == 3


class Encoder(nn.Module):
    """Observation ``[N, *obs_shape]`` to tokens ``[N, token_size]`` (pixels or vector)."""

    obs_shape: tuple[int, ...]
    depth: int = 16
    mults: tuple[int, ...] = CNN_MULTS
    kernel: int = 5
    layers: int = 3
    units: int = 256
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        if not is_image(self.obs_shape):
            return MLP(self.layers, self.units, dtype=self.dtype)(symlog(obs.astype(jnp.float32)))
        x = obs.astype(self.dtype) / 255.0 - 0.5
        for mult in self.mults:
            x = max_pool2(Conv(self.depth * mult, self.kernel, dtype=self.dtype)(x))
            x = jax.nn.silu(RMSNorm(dtype=self.dtype)(x))
        return x.reshape((x.shape[0], -1))


def token_size(obs_shape: Sequence[int], depth: int, mults: Sequence[int], units: int) -> int:
    if not is_image(obs_shape):
        return units
    f = 2 ** len(mults)
    return (obs_shape[0] // f) * (obs_shape[1] // f) * depth * mults[-1]


class Decoder(nn.Module):
    """Latent ``(h [N, deter], z [N, stoch, classes])`` to a reconstruction ``[N, *obs_shape]``:
    a sigmoid image in [0, 1] for pixels, ``symlog`` space for vectors."""

    obs_shape: tuple[int, ...]
    depth: int = 16
    mults: tuple[int, ...] = CNN_MULTS
    kernel: int = 5
    layers: int = 3
    units: int = 256
    bspace: int = 8
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, deter: jax.Array, stoch: jax.Array) -> jax.Array:
        n = deter.shape[0]
        z = stoch.reshape((n, -1)).astype(self.dtype)
        if not is_image(self.obs_shape):
            x = MLP(self.layers, self.units, dtype=self.dtype)(jnp.concatenate([z, deter], -1))
            return Linear(math.prod(self.obs_shape), dtype=self.dtype)(x).astype(jnp.float32)
        f = 2 ** len(self.mults)
        h, w, c = self.obs_shape[0] // f, self.obs_shape[1] // f, self.depth * self.mults[-1]
        g = self.bspace
        x0 = BlockLinear(h * w * c, g, dtype=self.dtype)(deter)
        # Each block owns c/g channels of every pixel of the map: (g h w c') -> h w (g c').
        x0 = x0.reshape((n, g, h, w, c // g)).transpose(0, 2, 3, 1, 4).reshape((n, h, w, c))
        x1 = DenseNormAct(2 * self.units, dtype=self.dtype)(z)
        x1 = Linear(h * w * c, dtype=self.dtype)(x1).reshape((n, h, w, c))
        x = jax.nn.silu(RMSNorm(dtype=self.dtype)(x0 + x1))
        for mult in reversed(self.mults[:-1]):
            x = Conv(self.depth * mult, self.kernel, dtype=self.dtype)(upsample2(x))
            x = jax.nn.silu(RMSNorm(dtype=self.dtype)(x))
        x = Conv(self.obs_shape[-1], self.kernel, dtype=self.dtype)(upsample2(x))
        return jax.nn.sigmoid(x.astype(jnp.float32))


class Head(nn.Module):
    """MLP then a linear output of ``outputs`` units (float32 ``[N, outputs]``)."""

    outputs: int
    layers: int = 1
    units: int = 256
    outscale: float = 1.0
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, feat: jax.Array) -> jax.Array:
        x = MLP(self.layers, self.units, dtype=self.dtype)(feat)
        return Linear(self.outputs, self.outscale, dtype=self.dtype)(x).astype(jnp.float32)


class Actor(nn.Module):
    """Features ``[N, F]`` to ``(mean [N, A], std [N, A])`` of the bounded normal policy."""

    action_size: int
    layers: int = 3
    units: int = 256
    minstd: float = 0.1
    maxstd: float = 1.0
    outscale: float = 0.01
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, feat: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = MLP(self.layers, self.units, dtype=self.dtype)(feat)
        mean = Linear(self.action_size, self.outscale, dtype=self.dtype)(x).astype(jnp.float32)
        raw = Linear(self.action_size, self.outscale, dtype=self.dtype)(x).astype(jnp.float32)
        std = (self.maxstd - self.minstd) * jax.nn.sigmoid(raw + 2.0) + self.minstd
        return jnp.tanh(mean), std


def normal_log_prob(x: jax.Array, mean: jax.Array, std: jax.Array) -> jax.Array:
    """Log density of a diagonal normal, summed over the last axis: ``[..., A] -> [...]``."""
    z = (x - mean) / std
    return jnp.sum(-0.5 * z**2 - jnp.log(std) - 0.5 * jnp.log(2 * jnp.pi), -1)


def normal_entropy(std: jax.Array) -> jax.Array:
    """Entropy of a diagonal normal, summed over the last axis: ``[..., A] -> [...]``."""
    return jnp.sum(0.5 * jnp.log(2 * jnp.pi * jnp.e) + jnp.log(std), -1)


def twohot_log_prob(logits: jax.Array, target: jax.Array, bins: jax.Array) -> jax.Array:
    """``sum_k twohot(target)_k log softmax(logits)_k``: ``[..., K], [...] -> [...]``."""
    weights = twohot_encode(target.astype(jnp.float32), bins)
    return jnp.sum(weights * jax.nn.log_softmax(logits, -1), -1)
