"""Network layers of the 2024 DreamerV3 recipe as flax linen modules.

Parameters are float32; ``dtype`` is the compute dtype (float32, or bfloat16 for mixed
precision). Normalisation always computes in float32. Initialisation follows the recipe
(``danijar/dreamerv3`` HEAD, ``embodied/jax/nets.py``): weights truncated normal in [-2, 2]
scaled by ``1.1368 / sqrt(fan_in)`` (``trunc_normal_in``; 1.1368 restores unit variance after
truncation), times an ``outscale`` for output layers; biases zero.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = jnp.dtype


def trunc_normal_in(scale: float = 1.0, fan_in_axes: Sequence[int] = (-2,)) -> Callable:
    """Initializer: truncated normal with std ``scale / sqrt(fan_in)`` (see module docstring)."""

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Dtype = jnp.float32) -> jax.Array:
        fan_in = math.prod(shape[a] for a in fan_in_axes)
        x = jax.random.truncated_normal(key, -2.0, 2.0, shape, jnp.float32)
        return (x * (1.1368 * scale / np.sqrt(fan_in))).astype(dtype)

    return init


class Linear(nn.Module):
    """``x @ W + b`` over the last axis: ``[..., in] -> [..., units]``."""

    units: int
    outscale: float = 1.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", trunc_normal_in(self.outscale), (x.shape[-1], self.units))
        bias = self.param("bias", nn.initializers.zeros, (self.units,))
        x = x.astype(self.dtype)
        return x @ kernel.astype(self.dtype) + bias.astype(self.dtype)


class BlockLinear(nn.Module):
    """Block-diagonal linear map: ``[..., in] -> [..., units]`` with ``blocks`` independent
    groups, ``in / blocks -> units / blocks`` each (the block GRU's recurrent weights)."""

    units: int
    blocks: int
    outscale: float = 1.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, shared: jax.Array | None = None) -> jax.Array:
        """``x`` ``[..., in]`` split into ``blocks`` groups; ``shared`` ``[..., S]`` (optional) is
        appended to every group's input, so each block maps ``in / blocks + S -> units / blocks``.

        The shared part is one dense product ``shared @ W_shared`` ``[S, units]`` rather than a
        copy of ``shared`` per group: the same sum, without the ``[..., blocks, in / blocks + S]``
        input and its group-major transpose (the two products are added in float32)."""
        g = self.blocks
        own = x.shape[-1] // g
        extra = 0 if shared is None else shared.shape[-1]
        shape = (g, own + extra, self.units // g)
        # The recipe's fan-in of a block kernel is the whole input width (blocks x in/blocks).
        kernel = self.param("kernel", trunc_normal_in(self.outscale, (0, 1)), shape)
        bias = self.param("bias", nn.initializers.zeros, (self.units,))
        x = x.astype(self.dtype).reshape((*x.shape[:-1], g, own))
        k = kernel.astype(self.dtype)
        if shared is None:
            x = jnp.einsum("...gi,gio->...go", x, k)
            return x.reshape((*x.shape[:-2], self.units)) + bias.astype(self.dtype)
        f32 = jnp.float32
        y = jnp.einsum("...gi,gio->...go", x, k[:, :own]).astype(f32)
        y = y.reshape((*y.shape[:-2], self.units))
        w = k[:, own:].transpose(1, 0, 2).reshape(extra, self.units)
        y = y + (shared.astype(self.dtype) @ w).astype(f32)
        return (y + bias.astype(f32)).astype(self.dtype)


class Conv(nn.Module):
    """Stride-1 'same' convolution, NHWC: ``[N, H, W, C] -> [N, H, W, depth]``."""

    depth: int
    kernel: int = 5
    outscale: float = 1.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        k = self.kernel
        shape = (k, k, x.shape[-1], self.depth)
        w = self.param("kernel", trunc_normal_in(self.outscale, (0, 1, 2)), shape)
        b = self.param("bias", nn.initializers.zeros, (self.depth,))
        x = jax.lax.conv_general_dilated(
            x.astype(self.dtype),
            w.astype(self.dtype),
            (1, 1),
            "SAME",
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        return x + b.astype(self.dtype)


class RMSNorm(nn.Module):
    """``x / sqrt(mean(x^2) + eps) * scale`` over the last axis, computed in float32."""

    eps: float = 1e-4
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param("scale", nn.initializers.ones, (x.shape[-1],))
        x32 = x.astype(jnp.float32)
        x32 = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), -1, keepdims=True) + self.eps)
        return (x32 * scale).astype(self.dtype)


class DenseNormAct(nn.Module):
    """``silu(rmsnorm(linear(x)))``, the recipe's hidden layer."""

    units: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = Linear(self.units, dtype=self.dtype)(x)
        return jax.nn.silu(RMSNorm(dtype=self.dtype)(x))


class MLP(nn.Module):
    """``layers`` hidden layers (:class:`DenseNormAct`): ``[..., in] -> [..., units]``."""

    layers: int
    units: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for _ in range(self.layers):
            x = DenseNormAct(self.units, dtype=self.dtype)(x)
        return x


def max_pool2(x: jax.Array) -> jax.Array:
    """2x2 max pooling, NHWC: ``[N, H, W, C] -> [N, H/2, W/2, C]``."""
    n, h, w, c = x.shape
    return x.reshape((n, h // 2, 2, w // 2, 2, c)).max((2, 4))


def upsample2(x: jax.Array) -> jax.Array:
    """Nearest-neighbour 2x upsampling, NHWC: ``[N, H, W, C] -> [N, 2H, 2W, C]``."""
    return x.repeat(2, axis=1).repeat(2, axis=2)
