"""Belief representation of D-TRPO (Liotet et al., IJCNN 2021, "Learning a Belief
Representation for Delayed Reinforcement Learning"), as flax linen modules.

The agent holds the last received observation ``o_{t-ω}`` (age ``ω`` in ``0..dmax_o``), the
executor's report ``e`` that came with it (the age of the action applied during the step that
produced it, ``0..dmax_a``) and the action buffer ``a_{t-N} .. a_{t-1}`` ``[N, A]``,
``N = dmax_o + dmax_a``, oldest first. The belief is a conditional density over the CURRENT,
undelayed target (the observation or state ``o_t``), learned by maximum likelihood on the
ground truth the simulator provides (privileged training targets, as in the paper):

* :class:`BeliefEncoder` maps ``(o_{t-ω}, buffer, ω, e)`` to a belief feature ``z [Z]`` (the
  policy's and value's input in D-TRPO, gradients stopped there).
* :class:`ConditionalMAF` is a masked autoregressive flow over the target given ``z``.
* :class:`BeliefModel` pairs them; :func:`belief_log_prob` and :func:`belief_loss` (mean NLL).

Design taken from the paper's code (``pierresdr/belief_rpz_dmdp_ijcnn_2021``):
``utils/belief_module.py`` (``InputMapping``: one token per buffered action, ``ReLU(Linear([s,
a_i]))``; ``TransformerEncoder``: position encoding, LayerNorm, post-norm transformer layers,
``Linear`` + ``tanh`` output, the last token read out; ``BeliefModuleStoch.log_probs``: standard
normal base, ``log p = log N(u) + log|det|``, loss ``-mean log p`` in ``algorithm/dtrpo.py``)
and ``utils/flow.py`` (MAF of MADE blocks after ``ikostrikov/pytorch-flows``: context added in
the first masked layer, ``u = (x - m) exp(-a)``, ``log|det| = -sum a``, order reversed after every
block). Deviations are listed in the class docstrings.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_LOG_2PI = math.log(2.0 * math.pi)


# ---------------------------------------------------------------------------- encoder


class BeliefEncoder(nn.Module):
    """``(obs [..., D], actions [..., N, A], age [...], report [...]) -> z [..., features]``.

    One token per buffered action, as the paper's ``InputMapping``:
    ``h_i = ReLU(Dense([obs, a_i])) + P_i + E_age(ω) + E_report(e)``, with a learned position
    embedding ``P [N, width]`` (the paper: fixed sinusoids) and learned embeddings of the age
    and the report (one-hot codes times a matrix). Then ``LayerNorm``, ``layers`` post-norm
    transformer layers (``h = LN(h + MHA(h))``, ``h = LN(h + FF(h))``, ReLU feed-forward, as
    ``torch.nn.TransformerEncoderLayer`` in the paper) and ``tanh(Dense(h_{N-1}))``, the last
    (newest) token: full self-attention lets it see every action.

    Why a transformer and why ``ω, e`` as embeddings: which buffered actions are still to act
    between ``o_{t-ω}`` and ``o_t`` is a window of the buffer set by ``ω`` (how many steps) and
    the unknown action delays, of which ``e`` is the last known value; attention over the
    tokens, each tagged with its position and with ``ω, e``, can select and combine that window
    without a recurrence over ``N`` steps. The paper's buffer grows with the delay instead (and
    has no report); ours has a fixed length ``N`` with ``ω`` given explicitly.

    Defaults are the paper's (``utils/DTRPOCore.py: TRNActorCritic``). The observation should
    be standardised (the paper optionally rescales it to ``[-1, 1]``).

    Attributes:
      max_age: ``dmax_o``, so ``age`` is an integer in ``0..max_age`` (int arrays ``[...]``;
        a larger value gives a NaN feature).
      max_report: ``dmax_a``, so ``report`` is an integer in ``0..max_report``.
      features: ``Z``, the belief feature size (the paper's ``hidden_dim``: 8).
      width: token width (the paper's ``encoder_dim``: 128).
      heads: attention heads (the paper: 2); ``width`` must be a multiple.
      ff_hidden: the feed-forward layer's hidden width (the paper's ``encoder_ff_hid``: 8).
      layers: transformer layers (the paper: 1).
    """

    max_age: int
    max_report: int
    features: int = 8
    width: int = 128
    heads: int = 2
    ff_hidden: int = 8
    layers: int = 1

    @nn.compact
    def __call__(
        self, obs: jax.Array, actions: jax.Array, age: jax.Array, report: jax.Array
    ) -> jax.Array:
        n = actions.shape[-2]
        obs = jnp.broadcast_to(obs[..., None, :], (*actions.shape[:-1], obs.shape[-1]))
        h = nn.relu(nn.Dense(self.width, name="input")(jnp.concatenate([obs, actions], -1)))
        embed = nn.initializers.normal(0.02)
        h = h + self.param("position", embed, (n, self.width))
        tags = nn.Embed(self.max_age + 1, self.width, embedding_init=embed, name="age")(age)
        tags = tags + nn.Embed(
            self.max_report + 1, self.width, embedding_init=embed, name="report"
        )(report)
        h = nn.LayerNorm(name="input_norm")(h + tags[..., None, :])
        for i in range(self.layers):
            h = _TransformerLayer(self.heads, self.ff_hidden, name=f"layer{i}")(h)
        return jnp.tanh(nn.Dense(self.features, name="output")(h[..., -1, :]))


class _TransformerLayer(nn.Module):
    """Post-norm self-attention layer over the token axis: ``[..., N, W] -> [..., N, W]``."""

    heads: int
    ff_hidden: int

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        width = h.shape[-1]
        h = nn.LayerNorm()(h + nn.MultiHeadDotProductAttention(self.heads)(h))
        ff = nn.Dense(width)(nn.relu(nn.Dense(self.ff_hidden)(h)))
        return nn.LayerNorm()(h + ff)


# ---------------------------------------------------------------------------- MADE / MAF


def made_masks(dim: int, hidden: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Connectivity masks of a two-hidden-layer MADE (Germain et al. 2015) over ``dim`` inputs.

    Degrees, 0-based: input ``j`` has ``j``; hidden unit ``k`` has ``k mod max(dim - 1, 1)``
    (in ``0..dim-2``); the outputs of dimension ``i`` have ``i``. A hidden unit of degree
    ``d`` sees inputs ``j <= d``, one of degree ``d'`` sees hidden units of degree ``<= d'``,
    and output ``i`` sees hidden units of degree ``< i``, so output ``i`` depends only on
    inputs ``< i`` (``hidden >= dim - 1`` makes every such input reachable).

    Returns float32 ``(input [dim, hidden], hidden [hidden, hidden], output [hidden, dim])``,
    ``1`` where the ``[in, out]`` kernel entry is kept.
    """
    deg_in = np.arange(dim)
    deg_hidden = np.arange(hidden) % max(dim - 1, 1)
    mask_in = deg_hidden[None, :] >= deg_in[:, None]
    mask_hidden = deg_hidden[None, :] >= deg_hidden[:, None]
    mask_out = deg_in[None, :] > deg_hidden[:, None]
    return tuple(m.astype(np.float32) for m in (mask_in, mask_hidden, mask_out))


class MADE(nn.Module):
    """Conditional MADE: ``(x [..., S], cond [..., C]) -> (shift [..., S], log_scale [..., S])``
    with ``shift_i, log_scale_i`` functions of ``x_{<i}`` and ``cond`` only.

    ``h = ReLU(x W1∘M1 + cond C1 + b1)``, ``h = ReLU(h W2∘M2 + b2)``,
    ``[shift, raw] = h W3∘M3 + cond C3 + b3`` (masks of :func:`made_masks`, shared by both
    outputs), as ``utils/flow.py: MADE`` in the paper's code, with two changes:

    * the unmasked context term ``cond C3``: without it dimension 0's shift and scale (every
      dimension when ``S = 1``) would be constants, blind to the context;
    * ``log_scale = L tanh(raw / L)``, ``L = max_log_scale`` (the paper: ``raw`` itself), which
      is ``raw`` near 0 and keeps ``exp(±log_scale)`` finite far in the tails and early in
      training, where the unbounded form overflows float32.

    ``W3`` and ``C3`` start at zero, so every block starts as the identity.
    """

    hidden: int = 16
    max_log_scale: float = 5.0

    @nn.compact
    def __call__(self, x: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
        dim = x.shape[-1]
        m_in, m_hidden, m_out = (jnp.asarray(m) for m in made_masks(dim, self.hidden))
        m_out = jnp.concatenate([m_out, m_out], -1)
        init = nn.initializers.lecun_normal()
        zeros = nn.initializers.zeros
        w1 = self.param("in_kernel", init, (dim, self.hidden))
        w2 = self.param("hidden_kernel", init, (self.hidden, self.hidden))
        w3 = self.param("out_kernel", zeros, (self.hidden, 2 * dim))
        b1 = self.param("in_bias", zeros, (self.hidden,))
        b2 = self.param("hidden_bias", zeros, (self.hidden,))
        h = nn.relu(x @ (w1 * m_in) + nn.Dense(self.hidden, use_bias=False, name="cond")(cond) + b1)
        h = nn.relu(h @ (w2 * m_hidden) + b2)
        out = h @ (w3 * m_out) + nn.Dense(2 * dim, kernel_init=zeros, name="cond_out")(cond)
        shift, raw = jnp.split(out, 2, axis=-1)
        bound = self.max_log_scale
        return shift, bound * jnp.tanh(raw / bound)


class ConditionalMAF(nn.Module):
    """Masked autoregressive flow over ``x [..., S]`` given a context ``cond [..., C]``.

    Block ``b`` maps ``z -> reverse((z - shift(z)) * exp(-log_scale(z)))`` with a :class:`MADE`
    (``log|det| = -sum log_scale``); the reversal alternates the autoregressive order between
    blocks. ``u = f(x)`` after ``blocks`` blocks has a standard normal base law::

      log p(x | cond) = sum_S [-u^2 / 2 - log(2π) / 2] + sum_b log|det_b|

    The density is exact and one pass evaluates it; sampling inverts each block with ``S``
    passes. With ``S = 1`` every block is affine with a context-set shift and scale, so the
    flow is a conditional Gaussian.

    Deviation from the paper: no ``BatchNormFlow`` between blocks (its training-mode statistics
    make a sample's log-density depend on the rest of the batch; standardise the targets
    instead).

    Attributes:
      blocks: MADE blocks (the paper's ``n_blocks_maf``: 5).
      hidden: MADE hidden width (the paper's ``hidden_dim_maf``: 16).
      max_log_scale: each block's bound on ``|log_scale|`` (see :class:`MADE`).
    """

    blocks: int = 5
    hidden: int = 16
    max_log_scale: float = 5.0

    def setup(self) -> None:
        self.made = [
            MADE(self.hidden, self.max_log_scale, name=f"made{b}") for b in range(self.blocks)
        ]

    def forward(self, x: jax.Array, cond: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``x [..., S] -> (u [..., S], log|det du/dx| [...])``."""
        log_det = jnp.zeros(x.shape[:-1], x.dtype)
        for made in self.made:
            shift, log_scale = made(x, cond)
            x = jnp.flip((x - shift) * jnp.exp(-log_scale), -1)
            log_det = log_det - jnp.sum(log_scale, -1)
        return x, log_det

    def inverse(self, u: jax.Array, cond: jax.Array) -> jax.Array:
        """``u [..., S] -> x [..., S]`` with ``forward(x)[0] = u`` (``S`` passes per block,
        pass ``i`` solving coordinate ``i`` from the coordinates before it)."""
        for made in reversed(self.made):
            u = jnp.flip(u, -1)
            x = jnp.zeros_like(u)
            for i in range(u.shape[-1]):
                shift, log_scale = made(x, cond)
                # Only coordinate i is final after this pass; the later ones stay 0 until
                # theirs, so no overflowing guess ever reaches the masked products.
                exact = jnp.arange(u.shape[-1]) == i
                x = jnp.where(exact, u * jnp.exp(log_scale) + shift, x)
            u = x
        return u

    def __call__(self, x: jax.Array, cond: jax.Array) -> jax.Array:
        """``log p(x | cond)`` (nats): ``[..., S] -> [...]``."""
        u, log_det = self.forward(x, cond)
        return jnp.sum(-0.5 * jnp.square(u) - 0.5 * _LOG_2PI, -1) + log_det


# ---------------------------------------------------------------------------- belief model


class BeliefModel(nn.Module):
    """:class:`BeliefEncoder` feature ``z`` and :class:`ConditionalMAF` density ``p(target | z)``.

    ``__call__(obs, actions, age, report, target) -> log p [...]`` (initialise with it);
    ``encode(obs, actions, age, report) -> z``, ``log_prob(z, target)``,
    ``sample(z, noise) -> target`` (``noise [..., S]`` standard normal).
    The paper trains the encoder and the flow jointly on this likelihood (two Adams, lr 1e-3)
    and feeds ``stop_gradient(z)`` to the TRPO policy and value.
    """

    encoder: BeliefEncoder
    flow: ConditionalMAF

    def encode(
        self, obs: jax.Array, actions: jax.Array, age: jax.Array, report: jax.Array
    ) -> jax.Array:
        return self.encoder(obs, actions, age, report)

    def log_prob(self, feature: jax.Array, target: jax.Array) -> jax.Array:
        return self.flow(target, feature)

    def sample(self, feature: jax.Array, noise: jax.Array) -> jax.Array:
        return self.flow.inverse(noise, feature)

    def __call__(
        self,
        obs: jax.Array,
        actions: jax.Array,
        age: jax.Array,
        report: jax.Array,
        target: jax.Array,
    ) -> jax.Array:
        return self.log_prob(self.encode(obs, actions, age, report), target)


def belief_log_prob(
    model: BeliefModel, params: Any, feature: jax.Array, target: jax.Array
) -> jax.Array:
    """``log p(target | feature)`` (nats) of the model's flow: ``[..., Z], [..., S] -> [...]``."""
    return model.apply(params, feature, target, method=BeliefModel.log_prob)


def belief_loss(
    model: BeliefModel,
    params: Any,
    obs: jax.Array,
    actions: jax.Array,
    age: jax.Array,
    report: jax.Array,
    target: jax.Array,
    weight: jax.Array | None = None,
) -> jax.Array:
    """Mean negative log-likelihood (nats per sample) of the undelayed targets ``[..., S]``:
    ``-sum(w log p) / sum(w)`` over all leading axes (``weight [...]``, e.g. a validity mask;
    uniform if ``None``). Differentiable in the encoder and the flow together."""
    log_p = model.apply(params, obs, actions, age, report, target)
    if weight is None:
        return -jnp.mean(log_p)
    weight = weight.astype(log_p.dtype)
    return -jnp.sum(weight * log_p) / jnp.maximum(jnp.sum(weight), 1e-8)
