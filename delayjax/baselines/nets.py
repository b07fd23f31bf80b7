"""Networks of the model-free baselines (SAC from pixels or proprioception) as flax linen modules.

Follows DrQ (Kostrikov, Yarats & Fergus 2020, "Image Augmentation Is All You Need") and SAC-AE
(Yarats et al. 2019): a small convolutional encoder ending in ``LayerNorm`` and ``tanh``, random
shift augmentation of the pixels, a tanh-squashed Gaussian actor and a twin critic. Parameters
and compute are float32. Dense kernels are orthogonal (gain 1) and convolution kernels
orthogonal over their flattened ``kh * kw * in`` fan-in (gain ``sqrt(2)``, for the ReLU), as in
DrQ's weight init up to its delta-orthogonal convolutions; biases are zero.

The orthogonal kernels come from :func:`orthogonal`, which draws one matrix at a time even under
``vmap`` (twin critics, vmapped seeds): jaxlib 0.10.2's batched CPU QR deadlocks on small
machines (see its docstring).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def orthogonal(scale: float = 1.0) -> nn.initializers.Initializer:
    """``flax.linen.initializers.orthogonal(scale)``, drawn one matrix at a time under ``vmap``.

    Same values as flax's initializer for the same key (a QR of a normal draw, columns signed by
    ``diag(R)``, times ``scale``), but a batched key is mapped over with ``lax.map`` instead of
    batching the QR. The batched QR is one LAPACK call that splits its batch over XLA:CPU's
    intra-op thread pool and waits for it from a worker of that same pool: on a machine with
    two cores, two such calls running at once wait for each other forever, at idle CPU (a
    vmapped ``Critic`` of width 512 or more hung ``experiments.train`` at its first step).
    """
    base = nn.initializers.orthogonal(scale)

    def init(key: jax.Array, shape, dtype=jnp.float32) -> jax.Array:
        @jax.custom_batching.custom_vmap
        def draw(k: jax.Array) -> jax.Array:
            return base(k, shape, dtype)

        @draw.def_vmap
        def _draw_each(axis_size: int, in_batched: list[bool], k: jax.Array):
            return jax.lax.map(draw, k), True  # called only with its one input batched

        return draw(key)

    return init


def _dense(units: int) -> nn.Dense:
    return nn.Dense(units, kernel_init=orthogonal(1.0))


def random_shift(images: jax.Array, key: jax.Array, pad: int = 4) -> jax.Array:
    """DrQ random shift: each image is edge-padded by ``pad`` pixels on every side and an
    ``H x W`` window is cropped at integer offsets ``(dy, dx)``, each uniform on ``0..2*pad``,
    drawn independently per image.

    ``images`` ``[B, H, W, C]`` of any dtype -> ``[B, H, W, C]`` of the same dtype.
    """
    B, H, W, C = images.shape
    padded = jnp.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    offsets = jax.random.randint(key, (B, 2), 0, 2 * pad + 1)

    def crop(image: jax.Array, offset: jax.Array) -> jax.Array:
        return jax.lax.dynamic_slice(image, (offset[0], offset[1], 0), (H, W, C))

    return jax.vmap(crop)(padded, offsets)


class ConvEncoder(nn.Module):
    """Pixel encoder: ``uint8 [..., 64, 64, 3] -> [..., features]`` in ``(-1, 1)``.

    ``x / 255 - 0.5``, then conv 3x3 stride 2 and three convs 3x3 stride 1 (``depth`` filters,
    VALID padding, ReLU after each; 64 -> 31 -> 29 -> 27 -> 25 pixels), flatten,
    ``Dense(features)``, ``LayerNorm``, ``tanh``.
    """

    features: int = 50
    depth: int = 32

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        batch = images.shape[:-3]
        x = images.reshape((-1, *images.shape[-3:])).astype(jnp.float32) / 255.0 - 0.5
        conv_init = orthogonal(math.sqrt(2.0))
        for stride in (2, 1, 1, 1):
            x = nn.Conv(self.depth, (3, 3), (stride, stride), "VALID", kernel_init=conv_init)(x)
            x = nn.relu(x)
        x = _dense(self.features)(x.reshape((x.shape[0], -1)))
        x = jnp.tanh(nn.LayerNorm()(x))
        return x.reshape((*batch, self.features))


class MLP(nn.Module):
    """``hidden`` ReLU layers, then a linear output: ``[..., in] -> [..., out]``."""

    out: int
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for units in self.hidden:
            x = nn.relu(_dense(units)(x))
        return _dense(self.out)(x)


class TanhGaussianActor(nn.Module):
    """Policy head: ``[..., in] -> (mean [..., A], log_std [..., A])`` of the pre-tanh Gaussian.

    ``log_std = lo + (hi - lo) * (tanh(raw) + 1) / 2`` lies in ``[lo, hi] = [log_std_min,
    log_std_max]`` (DrQ's squashing).
    """

    action_size: int
    hidden: Sequence[int] = (256, 256)
    log_std_min: float = -10.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(2 * self.action_size, self.hidden)(x)
        mean, raw = jnp.split(out, 2, axis=-1)
        lo, hi = self.log_std_min, self.log_std_max
        log_std = lo + 0.5 * (hi - lo) * (jnp.tanh(raw) + 1.0)
        return mean, log_std


def log1m_tanh_sq(u: jax.Array) -> jax.Array:
    """``log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u))``, finite for any finite ``u``."""
    return 2.0 * (math.log(2.0) - u - jax.nn.softplus(-2.0 * u))


def sample_tanh_gaussian(
    mean: jax.Array, log_std: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reparameterised sample of ``a = tanh(u)``, ``u ~ N(mean, exp(log_std)^2)``, with its
    log-density ``log p(a) = sum_A [log N(u; mean, std) - log(1 - tanh(u)^2)]``.

    ``mean``, ``log_std`` ``[..., A]`` -> ``(action [..., A], log_prob [...])``.
    """
    eps = jax.random.normal(key, mean.shape, mean.dtype)
    u = mean + jnp.exp(log_std) * eps
    log_normal = -0.5 * jnp.square(eps) - log_std - 0.5 * math.log(2.0 * math.pi)
    log_prob = jnp.sum(log_normal - log1m_tanh_sq(u), axis=-1)
    return jnp.tanh(u), log_prob


def tanh_gaussian_mode(mean: jax.Array) -> jax.Array:
    """Deterministic (evaluation) action ``tanh(mean)``: ``[..., A] -> [..., A]``."""
    return jnp.tanh(mean)


class _ScalarMLP(nn.Module):
    """:class:`MLP` with one output, squeezed: ``[..., in] -> [...]``."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return MLP(1, self.hidden)(x)[..., 0]


class Critic(nn.Module):
    """``num_critics`` independent MLP critics on the inputs concatenated on the last axis:
    ``Q(x, a)`` as ``critic(x, a)`` or ``V(x)`` as ``critic(x)``; ``-> [..., num_critics]``.

    The critics' parameters are stacked on a leading axis of size ``num_critics``, each slice
    initialised from its own key.
    """

    num_critics: int = 2
    hidden: Sequence[int] = (256, 256)

    @nn.compact
    def __call__(self, *inputs: jax.Array) -> jax.Array:
        x = jnp.concatenate(inputs, axis=-1)
        ensemble = nn.vmap(
            _ScalarMLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=-1,
            axis_size=self.num_critics,
        )
        return ensemble(self.hidden)(x)
