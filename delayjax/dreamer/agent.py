"""The DreamerV3 agent as pure functions: init, act, loss, train.

One loss over one optimiser, as in the 2024 recipe (``danijar/dreamerv3`` HEAD
``dreamerv3/agent.py Agent.loss``, ``imag_loss``, ``repl_loss``):

- World model on a replayed window ``[B, 1 + T]``: the stored latent of step 0 is the start
  state (replay context); steps ``1..T`` are observed. Losses per step: reconstruction,
  two-hot reward, continue (target ``(1 - terminal)(1 - 1/horizon)``), and the KL terms with
  free bits (:func:`delayjax.dreamer.kl_loss`).
- Imagination from every posterior state (``B * T`` starts, ``imag_length`` steps) with the
  actor; rewards, continues and values are predicted on stop-gradient features.
- Actor: REINFORCE on the return-normalised advantage plus an entropy bonus; critic: two-hot
  λ-return targets plus the slow-critic regulariser; replay critic (``repval``): the critic on
  the real sequence with λ-returns bootstrapped by the imagined returns.

Replay records follow DreamerV3's convention: record ``t`` holds ``obs_t``, the reward received
on arriving at ``obs_t``, its flags, the action chosen at ``obs_t`` and the posterior latent
computed at ``obs_t`` (by the actor or by the last training pass).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from delayjax.dreamer.categorical import kl_loss, unimix
from delayjax.dreamer.config import DreamerConfig
from delayjax.dreamer.heads import (
    CNN_MULTS,
    Actor,
    Decoder,
    Encoder,
    Head,
    is_image,
    normal_entropy,
    normal_log_prob,
    token_size,
    twohot_log_prob,
)
from delayjax.dreamer.optim import laprop
from delayjax.dreamer.returns import (
    ReturnNormState,
    lambda_return,
    replay_lambda_return,
    return_norm_init,
    return_norm_scale,
    return_norm_update,
)
from delayjax.dreamer.rssm import RSSM, RSSMState
from delayjax.dreamer.transforms import symlog, twohot_bins, twohot_decode

Params = Any
sg = jax.lax.stop_gradient

#: Keys of one replay record (``Dreamer.record``); leaves ``[..., *shape]``.
RECORD_KEYS = ("obs", "action", "reward", "is_first", "is_last", "is_terminal", "deter", "stoch")


@struct.dataclass
class TrainState:
    """Everything training updates: ``params`` (dict of the modules' params), the slow critic,
    the optimiser state, the return normaliser and the update count."""

    params: dict
    slow_critic: Params
    opt_state: Any
    retnorm: ReturnNormState
    updates: jax.Array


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


@dataclass(frozen=True)
class Dreamer:
    """DreamerV3 for one observation shape and a bounded continuous action space [-1, 1]^A.

    Observations are uint8 ``[64, 64, 3]`` pixels or float ``[D]`` vectors.
    """

    config: DreamerConfig
    obs_shape: tuple[int, ...]
    action_size: int

    def __post_init__(self) -> None:
        if self.action_size < 1:
            raise ValueError(f"action_size must be >= 1, got {self.action_size}")
        shape = tuple(self.obs_shape)
        if is_image(shape):
            f = 2 ** len(CNN_MULTS)
            if shape[0] % f or shape[1] % f or shape[0] // f < 3:
                raise ValueError(
                    f"image observations need height and width divisible by {f} and >= {3 * f}, "
                    f"got {shape}"
                )
        elif len(shape) != 1:
            raise ValueError(f"obs_shape must be (H, W, C) pixels or (D,) vectors, got {shape}")
        object.__setattr__(self, "obs_shape", shape)

    # -- modules ------------------------------------------------------------------------------

    @property
    def rssm(self) -> RSSM:
        c = self.config
        return RSSM(c.deter, c.hidden, c.stoch, c.classes, c.blocks, c.unimix, c.compute_dtype)

    @property
    def modules(self) -> dict:
        c, d = self.config, self.config.compute_dtype
        return dict(
            enc=Encoder(self.obs_shape, c.depth, layers=c.enc_layers, units=c.units, dtype=d),
            dec=Decoder(self.obs_shape, c.depth, layers=c.dec_layers, units=c.units, dtype=d),
            rew=Head(c.bins, c.rew_layers, c.units, outscale=0.0, dtype=d),
            con=Head(1, c.con_layers, c.units, dtype=d),
            actor=Actor(self.action_size, c.actor_layers, c.units, c.minstd, c.maxstd, dtype=d),
            critic=Head(c.bins, c.critic_layers, c.units, outscale=0.0, dtype=d),
        )

    @property
    def bins(self) -> jax.Array:
        return twohot_bins(self.config.bins)

    @property
    def optimizer(self) -> optax.GradientTransformation:
        return laprop(self.config.optim)

    def features(self, state: RSSMState) -> jax.Array:
        return self.rssm.features(state)

    # -- init ---------------------------------------------------------------------------------

    def init_params(self, key: jax.Array) -> dict:
        c = self.config
        m = self.modules
        keys = dict(zip(["rssm", *m], jax.random.split(key, len(m) + 1), strict=True))
        obs = jnp.zeros(
            (1, *self.obs_shape), jnp.uint8 if is_image(self.obs_shape) else jnp.float32
        )
        tokens = token_size(self.obs_shape, c.depth, CNN_MULTS, c.units)
        s = self.rssm.initial(1)
        feat = self.features(s)
        return dict(
            enc=m["enc"].init(keys["enc"], obs),
            rssm=self.rssm.init(keys["rssm"], self.action_size, tokens),
            dec=m["dec"].init(keys["dec"], s.deter, s.stoch),
            rew=m["rew"].init(keys["rew"], feat),
            con=m["con"].init(keys["con"], feat),
            actor=m["actor"].init(keys["actor"], feat),
            critic=m["critic"].init(keys["critic"], feat),
        )

    def init(self, key: jax.Array) -> TrainState:
        params = self.init_params(key)
        return TrainState(
            params=params,
            slow_critic=params["critic"],
            opt_state=self.optimizer.init(params),
            retnorm=return_norm_init(),
            updates=jnp.zeros((), jnp.int32),
        )

    # -- acting -------------------------------------------------------------------------------

    def act_initial(self, num_envs: int) -> ActState:
        return ActState(self.rssm.initial(num_envs), jnp.zeros((num_envs, self.action_size)))

    def policy(self, params: dict, state: RSSMState) -> tuple[jax.Array, jax.Array]:
        """``(mean, std)`` ``[..., A]`` of the actor at latent ``state`` (gradient stopped)."""
        return self.modules["actor"].apply(params["actor"], sg(self.features(state)))

    def act(
        self,
        params: dict,
        carry: ActState,
        obs: jax.Array,
        is_first: jax.Array,
        key: jax.Array,
        explore: bool = True,
    ) -> tuple[jax.Array, ActState]:
        """One policy step for ``N`` environments: ``obs [N, ...]``, ``is_first`` bool ``[N]``.

        Returns ``(action [N, A], carry)``; ``carry.latent`` is the posterior at ``obs`` (what
        the replay stores). ``explore`` samples the policy; otherwise its mean is taken.
        """
        k_obs, k_act = jax.random.split(key)
        token = self.modules["enc"].apply(params["enc"], obs)
        latent, _ = self.rssm.obs_step(
            params["rssm"], carry.latent, carry.action, token, is_first, k_obs
        )
        mean, std = self.policy(params, latent)
        action = mean + std * jax.random.normal(k_act, mean.shape) if explore else mean
        return action, ActState(latent, action)

    def record(self, carry: ActState, obs, action, reward, is_first, is_last, is_terminal) -> dict:
        """One replay record per environment (leaves ``[N, ...]``, see module docstring)."""
        return dict(
            obs=obs,
            action=action.astype(jnp.float32),
            reward=reward.astype(jnp.float32),
            is_first=is_first,
            is_last=is_last,
            is_terminal=is_terminal,
            **self.write_back(carry.latent),
        )

    def example_record(self) -> dict:
        """Shapes and dtypes of one environment's replay record (for ``replay.init``)."""
        c = self.config
        obs_dtype = jnp.uint8 if is_image(self.obs_shape) else jnp.float32
        S = jax.ShapeDtypeStruct
        return dict(
            obs=S(self.obs_shape, obs_dtype),
            action=S((self.action_size,), jnp.float32),
            reward=S((), jnp.float32),
            is_first=S((), jnp.bool_),
            is_last=S((), jnp.bool_),
            is_terminal=S((), jnp.bool_),
            deter=S((c.deter,), jnp.dtype(c.compute_dtype)),
            stoch=S((c.stoch,), jnp.uint8),
        )

    # -- loss ---------------------------------------------------------------------------------

    def _flat_apply(self, name: str, params: Params, *xs: jax.Array) -> jax.Array:
        """Applies module ``name`` to ``[B, T, ...]`` inputs, returning ``[B, T, ...]``."""
        lead = xs[0].shape[:2]
        flat = [x.reshape((-1, *x.shape[2:])) for x in xs]
        out = self.modules[name].apply(params, *flat)
        return jax.tree.map(lambda y: y.reshape((*lead, *y.shape[1:])), out)

    def loss(
        self,
        params: dict,
        slow_critic: Params,
        retnorm: ReturnNormState,
        batch: dict,
        key: jax.Array,
    ) -> tuple[jax.Array, tuple[Losses, dict, ReturnNormState, RSSMState]]:
        """Total scaled loss of one batch of windows ``[B, 1 + T, ...]``.

        Returns ``(loss, (losses, metrics, new return normaliser, posterior states [B, T]))``.
        """
        c = self.config
        rssm, bins = self.rssm, self.bins
        k_obs, k_img = jax.random.split(key)
        start = RSSMState(
            batch["deter"][:, 0].astype(c.compute_dtype),
            jax.nn.one_hot(batch["stoch"][:, 0], c.classes, dtype=c.compute_dtype),
        )
        rest = jax.tree.map(lambda x: x[:, 1:], batch)
        prev_action = batch["action"][:, :-1]
        B, T = rest["reward"].shape

        # World model.
        tokens = self._flat_apply("enc", params["enc"], rest["obs"])
        _, post, post_logits = rssm.observe(
            params["rssm"], start, tokens, prev_action, rest["is_first"], k_obs
        )
        prior_logits = rssm.prior(params["rssm"], post.deter)
        kl = kl_loss(post_logits, prior_logits, c.free_nats, 1.0, 1.0, c.unimix)
        recon = self._flat_apply("dec", params["dec"], post.deter, post.stoch)
        if is_image(self.obs_shape):
            target = rest["obs"].astype(jnp.float32) / 255.0
            rec = jnp.square(recon - target).sum((-3, -2, -1))
        else:
            rec = jnp.square(recon - symlog(rest["obs"])).sum(-1)
        feat = self.features(post)
        rew = -twohot_log_prob(self._flat_apply("rew", params["rew"], feat), rest["reward"], bins)
        con_target = (1.0 - rest["is_terminal"].astype(jnp.float32)) * c.discount
        con_logit = self._flat_apply("con", params["con"], feat)[..., 0]
        con = optax.sigmoid_binary_cross_entropy(con_logit, con_target)

        # Imagination from every posterior state, on stop-gradient features.
        starts = jax.tree.map(lambda x: sg(x.reshape((B * T, *x.shape[2:]))), post)

        def act(state: RSSMState, k: jax.Array) -> jax.Array:
            mean, std = self.policy(params, state)
            return sg(mean + std * jax.random.normal(k, mean.shape))

        k_img, k_last = jax.random.split(k_img)
        last, imagined, actions = rssm.imagine(params["rssm"], starts, act, c.imag_length, k_img)
        traj = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], x], 1), starts, imagined)
        actions = jnp.concatenate([actions, act(last, k_last)[:, None]], 1)  # [BT, H+1, A]
        ifeat = sg(self.features(traj))
        irew = twohot_decode(jax.nn.softmax(self._flat_apply("rew", params["rew"], ifeat)), bins)
        icon = jax.nn.sigmoid(self._flat_apply("con", params["con"], ifeat)[..., 0])
        ival_logits = self._flat_apply("critic", params["critic"], ifeat)
        ival = twohot_decode(jax.nn.softmax(ival_logits), bins)
        islow = twohot_decode(jax.nn.softmax(self._flat_apply("critic", slow_critic, ifeat)), bins)
        weight = sg(jnp.cumprod(icon, 1))  # contdisc: the continue already carries gamma
        ret = jax.vmap(lambda r, cc, v: lambda_return(r, cc, v[:-1], v[-1], c.lam))(
            irew[:, 1:], icon[:, 1:], sg(ival)
        )
        ret = sg(ret)
        retnorm = return_norm_update(retnorm, ret, c.retnorm_rate, c.retnorm_low, c.retnorm_high)
        scale = return_norm_scale(retnorm, c.retnorm_limit)
        adv = (ret - sg(ival[:, :-1])) / scale
        mean, std = self._flat_apply("actor", params["actor"], ifeat)
        logpi = normal_log_prob(sg(actions), mean, std)[:, :-1]
        ent = normal_entropy(std)[:, :-1]
        policy = weight[:, :-1] * -(logpi * sg(adv) + c.actent * ent)
        value = weight[:, :-1] * (
            -twohot_log_prob(ival_logits[:, :-1], ret, bins)
            - c.slowreg * twohot_log_prob(ival_logits[:, :-1], sg(islow[:, :-1]), bins)
        )

        # Replay critic: the real sequence, bootstrapped by the imagined returns.
        rfeat = sg(feat)
        rval_logits = self._flat_apply("critic", params["critic"], rfeat)
        rslow = twohot_decode(jax.nn.softmax(self._flat_apply("critic", slow_critic, rfeat)), bins)
        boot = ret[:, 0].reshape(B, T)
        rret = jax.vmap(
            lambda r, last_, term, b: replay_lambda_return(r, last_, term, b, c.lam, c.discount)
        )(rest["reward"], rest["is_last"], rest["is_terminal"], boot)
        rweight = 1.0 - rest["is_last"][:, :-1].astype(jnp.float32)
        repval = rweight * (
            -twohot_log_prob(rval_logits[:, :-1], sg(rret), bins)
            - c.slowreg * twohot_log_prob(rval_logits[:, :-1], sg(rslow[:, :-1]), bins)
        )

        losses = Losses(
            rec=rec.mean(),
            rew=rew.mean(),
            con=con.mean(),
            dyn=kl.dyn.mean(),
            rep=kl.rep.mean(),
            policy=policy.mean(),
            value=value.mean(),
            repval=repval.mean(),
        )
        total = (
            c.rec_scale * losses.rec
            + c.rew_scale * losses.rew
            + c.con_scale * losses.con
            + c.dyn_scale * losses.dyn
            + c.rep_scale * losses.rep
            + c.policy_scale * losses.policy
            + c.value_scale * losses.value
            + c.repval_scale * losses.repval
        )
        post_ent = _entropy(post_logits, c.unimix).mean()
        prior_ent = _entropy(prior_logits, c.unimix).mean()
        metrics = dict(
            kl=kl.kl.mean(),
            post_ent=post_ent,
            prior_ent=prior_ent,
            imag_return=ret.mean(),
            imag_reward=irew[:, 1:].mean(),
            imag_value=ival.mean(),
            adv_abs=jnp.abs(adv).mean(),
            retnorm_scale=scale,
            policy_entropy=ent.mean(),
            policy_std=std.mean(),
            replay_return=rret.mean(),
        )
        return total, (losses, metrics, retnorm, post)

    # -- train --------------------------------------------------------------------------------

    def train(
        self, state: TrainState, batch: dict, key: jax.Array
    ) -> tuple[TrainState, RSSMState, dict]:
        """One gradient update on ``batch`` (windows ``[B, 1 + T]``).

        Returns ``(state, posterior states [B, T] for the replay write-back, metrics)``.
        """
        grad_fn = jax.value_and_grad(self.loss, has_aux=True)
        (total, (losses, metrics, retnorm, post)), grads = grad_fn(
            state.params, state.slow_critic, state.retnorm, batch, key
        )
        updates, opt_state = self.optimizer.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        rate = self.config.slow_rate
        slow = jax.tree.map(lambda s, p: s + rate * (p - s), state.slow_critic, params["critic"])
        metrics = dict(
            metrics,
            loss=total,
            grad_norm=optax.tree.norm(grads),
            **{f"{k}_loss": v for k, v in losses._asdict().items()},
        )
        new = TrainState(params, slow, opt_state, retnorm, state.updates + 1)
        return new, jax.tree.map(sg, post), metrics

    def write_back(self, post: RSSMState) -> dict:
        """Replay values (``deter``, ``stoch``) of posterior states ``[...]`` (class indices
        for ``z``, ``h`` in the compute dtype)."""
        return dict(
            deter=post.deter.astype(self.config.compute_dtype),
            stoch=jnp.argmax(post.stoch, -1).astype(jnp.uint8),
        )


def _entropy(logits: jax.Array, mix: float) -> jax.Array:
    p = unimix(logits, mix)
    return -(p * jnp.log(p)).sum((-2, -1))


def param_count(params: Params) -> int:
    """Number of scalar parameters in a pytree."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(params)))


__all__ = [
    "RECORD_KEYS",
    "ActState",
    "Dreamer",
    "Losses",
    "TrainState",
    "param_count",
]
