"""The recurrent state-space model of the 2024 DreamerV3 recipe, as pure functions over params.

The latent state is ``s = (h, z)``: a deterministic ``h`` (``deter`` floats) and a stochastic
``z`` of ``stoch`` one-hot categoricals with ``classes`` classes each. One step::

    h_t = f(h_{t-1}, z_{t-1}, a_{t-1})          block GRU (``core``)
    z_t ~ q(z_t | h_t, x_t)    posterior       (``obs_step``: ``x_t`` the encoder's tokens)
    z_t ~ p(z_t | h_t)         prior           (``img_step``)

Both categoricals are mixed with 1% uniform (unimix) before sampling; samples pass gradients
straight through to the probabilities. ``f`` follows ``danijar/dreamerv3`` HEAD
``dreamerv3/rssm.py RSSM._core``: ``h``, ``z`` and ``a / max(1, |a|)`` are each embedded by
``silu(rmsnorm(linear(.)))``, the embeddings are appended to every one of ``blocks`` groups of
``h``, and block-diagonal layers compute the GRU gates
``h_t = u * tanh(r * c) + (1 - u) * h_{t-1}`` with ``u = sigmoid(. - 1)``.

Shapes are batch-major at the boundaries: ``observe`` and ``imagine`` take and return
``[B, T, ...]``; single steps take ``[B, ...]`` (or no batch axis at all).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.nets import MLP, BlockLinear, DenseNormAct, Linear, RMSNorm

Params = Any
sg = jax.lax.stop_gradient


class RSSMState(NamedTuple):
    """``deter`` ``[..., deter]`` and ``stoch`` ``[..., stoch, classes]`` (one-hot samples)."""

    deter: jax.Array
    stoch: jax.Array


class RSSMNet(nn.Module):
    """The RSSM's parameters and its three maps; called through :class:`RSSM`."""

    deter: int
    hidden: int
    stoch: int
    classes: int
    blocks: int
    imglayers: int = 2
    obslayers: int = 1
    dtype: jnp.dtype = jnp.float32

    def setup(self) -> None:
        d = self.dtype
        self.embed = [DenseNormAct(self.hidden, dtype=d) for _ in range(3)]
        self.dynhid = BlockLinear(self.deter, self.blocks, dtype=d)
        self.dynhid_norm = RMSNorm(dtype=d)
        self.dyngru = BlockLinear(3 * self.deter, self.blocks, dtype=d)
        self.prior_mlp = MLP(self.imglayers, self.hidden, dtype=d)
        self.prior_out = Linear(self.stoch * self.classes, dtype=d)
        self.post_mlp = MLP(self.obslayers, self.hidden, dtype=d)
        self.post_out = Linear(self.stoch * self.classes, dtype=d)

    def __call__(self, deter: jax.Array, stoch: jax.Array, action: jax.Array, token: jax.Array):
        """Touches every parameter (used by ``init``)."""
        deter = self.core(deter, stoch, action)
        x = self.post_mlp(jnp.concatenate([deter, token.astype(deter.dtype)], -1))
        return self.prior_logits(deter), self.post_out(x)

    def core(self, deter: jax.Array, stoch: jax.Array, action: jax.Array) -> jax.Array:
        """Block GRU ``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})``: ``[B, deter]``."""
        g = self.blocks
        stoch = stoch.reshape((*stoch.shape[:-2], -1))
        action = action / sg(jnp.maximum(1.0, jnp.abs(action)))
        emb = jnp.concatenate(
            [m(x) for m, x in zip(self.embed, (deter, stoch, action), strict=True)], -1
        )
        # every group of h sees the whole embedding (``shared``): [h_g, emb] @ W_g per block
        x = jax.nn.silu(self.dynhid_norm(self.dynhid(deter.astype(emb.dtype), shared=emb)))
        gates = self.dyngru(x).reshape((*deter.shape[:-1], g, 3, -1))
        reset, cand, update = (gates[..., i, :].reshape(deter.shape) for i in range(3))
        reset = jax.nn.sigmoid(reset.astype(jnp.float32))
        cand = jnp.tanh(reset * cand.astype(jnp.float32))
        update = jax.nn.sigmoid(update.astype(jnp.float32) - 1.0)
        return (update * cand + (1.0 - update) * deter.astype(jnp.float32)).astype(self.dtype)

    def prior_logits(self, deter: jax.Array) -> jax.Array:
        """``p(z_t | h_t)`` logits ``[B, stoch, classes]`` (float32)."""
        x = self.prior_out(self.prior_mlp(deter))
        return x.reshape((*x.shape[:-1], self.stoch, self.classes)).astype(jnp.float32)

    def _post_layers(self) -> list[dict]:
        """The parameters of the posterior MLP's layers (the first a ``DenseNormAct`` over
        ``[h_t, x_t]``, its kernel ``[deter + N, hidden]``), as ``post_mlp`` created them."""
        layers = self.post_mlp.variables["params"]
        return [layers[f"DenseNormAct_{i}"] for i in range(self.obslayers)]

    def post_input(self, token: jax.Array) -> jax.Array:
        """The observation's part of the posterior's first layer, ``x_t @ W_x`` ``[..., hidden]``
        (float32). It depends on the observation alone, so a filter computes it for every step
        in one product before its scan rather than once per step (and per branch) inside it."""
        kernel = self._post_layers()[0]["Linear_0"]["kernel"][self.deter :]
        d = self.dtype
        return jnp.matmul(token.astype(d), kernel.astype(d), preferred_element_type=jnp.float32)

    def post_logits(self, deter: jax.Array, post_in: jax.Array) -> jax.Array:
        """``q(z_t | h_t, x_t)`` logits ``[B, stoch, classes]`` (float32), given ``x_t``'s part
        of the first layer (:meth:`post_input`): ``[h_t, x_t] @ W = h_t @ W_h + x_t @ W_x``,
        the two products added in float32."""
        d, (first, *rest) = self.dtype, self._post_layers()
        lin = first["Linear_0"]
        kernel = lin["kernel"][: self.deter].astype(d)
        x = jnp.matmul(deter.astype(d), kernel, preferred_element_type=jnp.float32)
        x = x + post_in + lin["bias"].astype(jnp.float32)
        norm = RMSNorm(dtype=d, parent=None)  # applied to the given parameters, not a child
        x = jax.nn.silu(norm.apply({"params": first["RMSNorm_0"]}, x))
        for layer in rest:
            x = DenseNormAct(self.hidden, dtype=d, parent=None).apply({"params": layer}, x)
        x = self.post_out(x)
        return x.reshape((*x.shape[:-1], self.stoch, self.classes)).astype(jnp.float32)


def _mask(tree, keep: jax.Array):
    """Zeros every leaf where ``keep`` (``[B]``) is False."""

    def one(x: jax.Array) -> jax.Array:
        k = keep.reshape(keep.shape + (1,) * (x.ndim - keep.ndim))
        return jnp.where(k, x, jnp.zeros_like(x))

    return jax.tree.map(one, tree)


def _swap(tree):
    """``[B, T, ...] <-> [T, B, ...]`` on every leaf."""
    return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), tree)


@dataclass(frozen=True)
class RSSM:
    """Functional RSSM: ``init`` builds params; every other method is pure in ``params``.

    Attributes:
      deter: size of ``h``. hidden: width of the embeddings and MLPs. stoch, classes: ``z``
      has ``stoch`` categoricals of ``classes`` classes. blocks: GRU blocks (divides ``deter``).
      unimix: uniform mixture of the categoricals. dtype: compute dtype.
    """

    deter: int
    hidden: int
    stoch: int = 32
    classes: int = 16
    blocks: int = 8
    unimix: float = 0.01
    dtype: str = "float32"

    def __post_init__(self) -> None:
        for name in ("deter", "hidden", "stoch", "classes", "blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"RSSM.{name} must be >= 1, got {getattr(self, name)}")
        if self.deter % self.blocks:
            raise ValueError(f"RSSM.deter ({self.deter}) must divide into blocks ({self.blocks})")
        if not 0.0 <= self.unimix < 1.0:
            raise ValueError(f"RSSM.unimix must be in [0, 1), got {self.unimix}")

    @property
    def net(self) -> RSSMNet:
        return RSSMNet(
            self.deter, self.hidden, self.stoch, self.classes, self.blocks, dtype=self.dtype
        )

    @property
    def feature_size(self) -> int:
        """Size of :meth:`features`: ``deter + stoch * classes``."""
        return self.deter + self.stoch * self.classes

    def init(self, key: jax.Array, action_size: int, token_size: int) -> Params:
        s = self.initial(())
        return self.net.init(key, s.deter, s.stoch, jnp.zeros(action_size), jnp.zeros(token_size))

    def initial(self, batch_shape: tuple[int, ...] | int) -> RSSMState:
        """The all-zeros state (the recipe's initial state) with batch shape ``batch_shape``."""
        shape = (batch_shape,) if isinstance(batch_shape, int) else tuple(batch_shape)
        return RSSMState(
            deter=jnp.zeros((*shape, self.deter), self.dtype),
            stoch=jnp.zeros((*shape, self.stoch, self.classes), self.dtype),
        )

    @staticmethod
    def features(state: RSSMState) -> jax.Array:
        """``concat(h, flatten(z))`` ``[..., deter + stoch * classes]``: what the heads see."""
        z = state.stoch.reshape((*state.stoch.shape[:-2], -1))
        return jnp.concatenate([state.deter, z.astype(state.deter.dtype)], -1)

    def sample(self, logits: jax.Array, key: jax.Array) -> jax.Array:
        """One-hot sample of ``unimix(logits)`` with straight-through gradients."""
        return self.sample_probs(unimix(logits, self.unimix), key)

    def sample_probs(self, probs: jax.Array, key: jax.Array, shared: int = 0) -> jax.Array:
        """One-hot sample of probabilities ``[..., stoch, classes]``, straight-through.

        Gumbel-max with noise drawn for ``probs.shape[shared:]``: the ``shared`` leading axes
        (branches of the delay-aware filter) see the same noise, common random numbers, so a
        branch and a merge of branches with all weight on it draw the same sample.
        """
        return self.sample_noise(probs, jax.random.gumbel(key, probs.shape[shared:], jnp.float32))

    def sample_noise(self, probs: jax.Array, noise: jax.Array) -> jax.Array:
        """One-hot sample of ``probs`` ``[..., stoch, classes]`` given its Gumbel noise (of a
        shape that broadcasts against it), straight-through: ``argmax(log probs + noise)``."""
        index = jnp.argmax(jnp.log(probs.astype(jnp.float32)) + noise, -1)
        onehot = jax.nn.one_hot(index, self.classes, dtype=probs.dtype)
        return (onehot + probs - sg(probs)).astype(self.dtype)

    def core(
        self, params: Params, deter: jax.Array, stoch: jax.Array, action: jax.Array
    ) -> jax.Array:
        """``h_t = f(h_{t-1}, z_{t-1}, a_{t-1})`` over any leading axes."""
        return self.net.apply(params, deter, stoch, action, method=RSSMNet.core)

    def prior(self, params: Params, deter: jax.Array) -> jax.Array:
        return self.net.apply(params, deter, method=RSSMNet.prior_logits)

    def posterior_input(self, params: Params, token: jax.Array) -> jax.Array:
        """The observation's part of the posterior's first layer ``[..., hidden]`` (float32) for
        tokens ``[..., N]``: the ``post_in`` of :meth:`posterior_from`."""
        return self.net.apply(params, token, method=RSSMNet.post_input)

    def posterior_from(self, params: Params, deter: jax.Array, post_in: jax.Array) -> jax.Array:
        """Posterior logits from ``h_t`` and :meth:`posterior_input` of the step's tokens."""
        return self.net.apply(params, deter, post_in, method=RSSMNet.post_logits)

    def posterior(self, params: Params, deter: jax.Array, token: jax.Array) -> jax.Array:
        """Posterior logits ``[..., stoch, classes]`` from ``h_t`` and the tokens ``x_t``."""
        return self.posterior_from(params, deter, self.posterior_input(params, token))

    def img_step(
        self, params: Params, state: RSSMState, action: jax.Array, key: jax.Array
    ) -> tuple[RSSMState, jax.Array]:
        """Prior step ``s_{t-1}, a_{t-1} -> s_t``; returns ``(s_t, prior logits)``."""
        noise = self.noise(key, state.deter.shape[:-1])
        return self.img_step_noise(params, state, action, noise)

    def img_step_noise(
        self, params: Params, state: RSSMState, action: jax.Array, noise: jax.Array
    ) -> tuple[RSSMState, jax.Array]:
        """:meth:`img_step` given its Gumbel noise ``[B, stoch, classes]``."""
        deter = self.core(params, state.deter, state.stoch, action)
        logits = self.prior(params, deter)
        return RSSMState(deter, self.sample_noise(unimix(logits, self.unimix), noise)), logits

    def obs_step(
        self,
        params: Params,
        state: RSSMState,
        action: jax.Array,
        token: jax.Array,
        reset: jax.Array,
        key: jax.Array,
    ) -> tuple[RSSMState, jax.Array]:
        """Posterior step; ``reset`` (bool ``[B]``) starts an episode from the zero state and
        zero action. Returns ``(s_t, posterior logits)``."""
        noise = self.noise(key, token.shape[:-1])
        post_in = self.posterior_input(params, token)
        return self.obs_step_noise(params, state, action, post_in, reset, noise)

    def obs_step_noise(
        self,
        params: Params,
        state: RSSMState,
        action: jax.Array,
        post_in: jax.Array,
        reset: jax.Array,
        noise: jax.Array,
    ) -> tuple[RSSMState, jax.Array]:
        """:meth:`obs_step` given its Gumbel noise ``[B, stoch, classes]`` and the tokens' part
        of the posterior, :meth:`posterior_input` ``[B, hidden]``."""
        keep = ~jnp.asarray(reset, bool)
        state, action = _mask((state, action), keep)
        deter = self.core(params, state.deter, state.stoch, action)
        logits = self.posterior_from(params, deter, post_in)
        return RSSMState(deter, self.sample_noise(unimix(logits, self.unimix), noise)), logits

    def noise(self, key: jax.Array, batch_shape: tuple[int, ...]) -> jax.Array:
        """The Gumbel noise of :meth:`sample` for a batch: ``[*batch_shape, stoch, classes]``."""
        return jax.random.gumbel(key, (*batch_shape, self.stoch, self.classes), jnp.float32)

    def step_noise(self, keys: jax.Array, batch_shape: tuple[int, ...]) -> jax.Array:
        """:meth:`noise` for each key of ``keys`` ``[T]``: ``[T, *batch_shape, stoch, classes]``.

        Drawn before a scan so that its steps hold no RNG work; the same bits as drawing each
        step's noise inside the scan from its key."""
        return jax.vmap(lambda k: self.noise(k, batch_shape))(keys)

    def observe(
        self,
        params: Params,
        state: RSSMState,
        tokens: jax.Array,
        prev_actions: jax.Array,
        resets: jax.Array,
        key: jax.Array,
    ) -> tuple[RSSMState, RSSMState, jax.Array]:
        """Posterior states along a sequence.

        Args: ``state`` ``[B, ...]`` before the first step; ``tokens`` ``[B, T, N]``;
        ``prev_actions`` ``[B, T, A]`` (``a_{t-1}``, the action that led to step ``t``);
        ``resets`` bool ``[B, T]`` (episode starts).
        Returns ``(last state [B], states [B, T], posterior logits [B, T, stoch, classes])``.
        """
        noise = self.step_noise(jax.random.split(key, tokens.shape[1]), tokens.shape[:1])
        post_in = self.posterior_input(params, tokens)  # all steps in one product

        def step(carry: RSSMState, inputs):
            x, action, reset, n = inputs
            carry, logits = self.obs_step_noise(params, carry, action, x, reset, n)
            return carry, (carry, logits)

        last, (states, logits) = jax.lax.scan(
            step, state, (*_swap((post_in, prev_actions, resets)), noise)
        )
        return last, _swap(states), _swap(logits)

    def imagine(
        self,
        params: Params,
        state: RSSMState,
        policy: Callable[[RSSMState, jax.Array], jax.Array] | jax.Array,
        length: int,
        key: jax.Array,
    ) -> tuple[RSSMState, RSSMState, jax.Array]:
        """Prior rollout of ``length`` steps from ``state`` ``[B, ...]``.

        ``policy`` is either ``policy(state, key) -> action [B, A]`` or a fixed action sequence
        ``[B, length, A]``. Returns ``(last state, states s_1..s_H [B, H], actions
        a_0..a_{H-1} [B, H, A])``.
        """
        keys = jax.vmap(jax.random.split)(jax.random.split(key, length))  # [H, 2]: act, step
        noise = self.step_noise(keys[:, 1], state.deter.shape[:-1])
        fixed = not callable(policy)

        def step(carry: RSSMState, inputs):
            k_act, n = inputs[-2:]
            action = inputs[0] if fixed else policy(carry, k_act)
            carry, _ = self.img_step_noise(params, carry, action, n)
            return carry, (carry, action)

        xs = (keys[:, 0], noise)
        xs = (jnp.swapaxes(policy, 0, 1), *xs) if fixed else xs
        last, (states, actions) = jax.lax.scan(step, state, xs)
        return last, _swap(states), _swap(actions)
