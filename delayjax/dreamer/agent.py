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
from typing import Any, ClassVar

import jax
import jax.numpy as jnp
import optax

from delayjax.dreamer.beliefs import mean_step
from delayjax.dreamer.categorical import kl_loss_probs, unimix
from delayjax.dreamer.collect import WorldModelStream
from delayjax.dreamer.config import DreamerConfig
from delayjax.dreamer.diagnostics import diagnostics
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
from delayjax.dreamer.state import ActState, Losses, TrainState, WorldModelTerms
from delayjax.dreamer.transforms import symlog, twohot_bins, twohot_decode

Params = Any
sg = jax.lax.stop_gradient

#: Keys of one replay record (``Dreamer.record``); leaves ``[..., *shape]``.
RECORD_KEYS = ("obs", "action", "reward", "is_first", "is_last", "is_terminal", "deter", "stoch")


@dataclass(frozen=True)
class Dreamer:
    """DreamerV3 for one observation shape and a bounded continuous action space [-1, 1]^A.

    Observations are uint8 ``[64, 64, 3]`` pixels or float ``[D]`` vectors.
    """

    config: DreamerConfig
    obs_shape: tuple[int, ...]
    action_size: int
    collect: ClassVar[WorldModelStream] = WorldModelStream()  # how the loop trains it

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

    @property
    def aug_size(self) -> int:
        """Size of the extra actor/critic input (0 here; the delay-aware agent's action buffer)."""
        return 0

    @staticmethod
    def head_input(feat: jax.Array, aug: jax.Array | None) -> jax.Array:
        """What the actor and critic see: the features, with ``aug [..., X]`` appended if given."""
        return feat if aug is None else jnp.concatenate([feat, aug.astype(feat.dtype)], -1)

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
        hin = jnp.zeros((1, feat.shape[-1] + self.aug_size), feat.dtype)
        return dict(
            enc=m["enc"].init(keys["enc"], obs),
            rssm=self.rssm.init(keys["rssm"], self.action_size, tokens),
            dec=m["dec"].init(keys["dec"], s.deter, s.stoch),
            rew=m["rew"].init(keys["rew"], feat),
            con=m["con"].init(keys["con"], feat),
            actor=m["actor"].init(keys["actor"], hin),
            critic=m["critic"].init(keys["critic"], hin),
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

    def policy(
        self, params: dict, state: RSSMState, aug: jax.Array | None = None
    ) -> tuple[jax.Array, jax.Array]:
        """``(mean, std)`` ``[..., A]`` of the actor at latent ``state`` (gradient stopped)."""
        return self.modules["actor"].apply(
            params["actor"], sg(self.head_input(self.features(state), aug))
        )

    def act(
        self,
        params: dict,
        carry: ActState,
        obs: jax.Array,
        is_first: jax.Array,
        key: jax.Array,
        explore: bool = True,
        delay: None = None,
    ) -> tuple[jax.Array, ActState]:
        """One policy step for ``N`` environments: ``obs [N, ...]``, ``is_first`` bool ``[N]``.

        Returns ``(action [N, A], carry)``; ``carry.latent`` is the posterior at ``obs`` (what
        the replay stores). ``explore`` samples the policy; otherwise its mean is taken.
        ``delay`` is :meth:`delay_input`'s (nothing: the undelayed agent has no estimate).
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

    def step_mask(self, rest: dict) -> jax.Array:
        """float32 ``[B, T]``: 1 where a window step is a real record (all of them here)."""
        return jnp.ones(rest["reward"].shape, jnp.float32)

    def observe(
        self, params: dict, start: RSSMState, tokens: jax.Array, batch: dict, key, delay
    ) -> tuple[RSSMState, jax.Array, jax.Array]:
        """The world model's filter over steps ``1..T`` of ``batch`` ``[B, 1 + T]`` from
        ``start`` (step 0's stored latent). Returns ``(posterior states [B, T], posterior and
        prior probabilities (unimix applied) [B, T, stoch, classes])``."""
        c = self.config
        prev_action = batch["action"][:, :-1]
        is_first = batch["is_first"][:, 1:]
        _, post, logits = self.rssm.observe(
            params["rssm"], start, tokens, prev_action, is_first, key
        )
        prior = unimix(self.rssm.prior(params["rssm"], post.deter), c.unimix)
        return post, unimix(logits, c.unimix), prior

    def imagine(
        self, params: dict, starts: RSSMState, rest: dict, key: jax.Array, delay
    ) -> tuple[RSSMState, jax.Array, jax.Array | None]:
        """Imagination with the actor from ``starts`` ``[N]`` (``N = B * T``; ``rest`` holds
        their records ``[B, T]``). Returns ``(trajectory [N, H + 1] with the starts first,
        actions [N, H + 1, A], actor/critic extra input [N, H + 1, X] or None)``."""
        c = self.config

        def act(state: RSSMState, k: jax.Array) -> jax.Array:
            mean, std = self.policy(params, state)
            return sg(mean + std * jax.random.normal(k, mean.shape))

        k_img, k_last = jax.random.split(key)
        last, imagined, actions = self.rssm.imagine(
            params["rssm"], starts, act, c.imag_length, k_img
        )
        traj = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], x], 1), starts, imagined)
        actions = jnp.concatenate([actions, act(last, k_last)[:, None]], 1)  # [N, H+1, A]
        return traj, actions, None

    def predict(self, p, post, issued, report, key, pmf, horizon, ages=None, laws=False):
        """The states ``[E, horizon]`` after each step of ``issued`` ``[E, horizon, A]`` from
        ``post`` ``[E]`` (``p`` the RSSM's parameters): undelayed, every issued action executes
        (``report``, ``pmf`` and ``ages`` unused, as the delay-aware agent's ``predict`` takes
        them); ``z`` sampled, or carried as its law with ``laws`` (:meth:`rollout`)."""
        return self.rollout(p, post, issued[:, :horizon], key, laws)

    def rollout(self, p, post, actions, key, laws=False) -> RSSMState:
        """The states ``[E, H]`` after executing ``actions`` ``[E, H, A]`` from ``post`` ``[E]``
        with the prior: ``z`` sampled with ``split(key, H)`` (``RSSM.img_step``), or with
        ``laws`` carried as its law (``beliefs.mean_step``)."""
        law_step = jax.vmap(mean_step(self.rssm, p))

        def step(state: RSSMState, xs) -> tuple[RSSMState, RSSMState]:
            action, k = xs
            state = law_step(state, action) if laws else self.rssm.img_step(p, state, action, k)[0]
            return state, state

        if laws:
            post = RSSMState(post.deter, post.stoch.astype(jnp.float32))
        xs = (jnp.swapaxes(actions, 0, 1), jax.random.split(key, actions.shape[1]))
        return jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), jax.lax.scan(step, post, xs)[1])

    def diagnose(self, state: TrainState, batch: dict, key: jax.Array, steps: int, micro: int):
        """Prediction errors and world-model gradient variance on one replayed batch
        (:func:`delayjax.dreamer.diagnostics.diagnostics`)."""
        return diagnostics(self, state, batch, key, steps, micro)

    def replay_aug(self, rest: dict) -> jax.Array | None:
        """Extra actor/critic input on the replayed steps ``[B, T, X]`` (None here)."""
        return None

    def apply_flat(self, name: str, params: Params, *xs: jax.Array) -> jax.Array:
        """Applies module ``name`` to ``[B, T, ...]`` inputs, returning ``[B, T, ...]``."""
        lead = xs[0].shape[:2]
        flat = [x.reshape((-1, *x.shape[2:])) for x in xs]
        out = self.modules[name].apply(params, *flat)
        return jax.tree.map(lambda y: y.reshape((*lead, *y.shape[1:])), out)

    def world_model_terms(
        self, params: dict, batch: dict, key: jax.Array, delay: Any = None
    ) -> WorldModelTerms:
        """The world model's per-step terms on windows ``[B, 1 + T, ...]`` (``key``: the
        filter's noise): the filter from step 0's stored latent over steps ``1..T``, then
        reconstruction, reward and continue losses and the KL terms (free bits applied)."""
        c = self.config
        start = RSSMState(
            batch["deter"][:, 0].astype(c.compute_dtype),
            jax.nn.one_hot(batch["stoch"][:, 0], c.classes, dtype=c.compute_dtype),
        )
        rest = jax.tree.map(lambda x: x[:, 1:], batch)
        mask = self.step_mask(rest)  # [B, T] 1 where the record is real
        tokens = self.apply_flat("enc", params["enc"], rest["obs"])
        post, post_probs, prior_probs = self.observe(params, start, tokens, batch, key, delay)
        kl = kl_loss_probs(post_probs, prior_probs, c.free_nats, 1.0, 1.0)
        recon = self.apply_flat("dec", params["dec"], post.deter, post.stoch)
        if is_image(self.obs_shape):
            target = rest["obs"].astype(jnp.float32) / 255.0
            rec = jnp.square(recon - target).sum((-3, -2, -1))
        else:
            rec = jnp.square(recon - symlog(rest["obs"])).sum(-1)
        feat = self.features(post)
        rew = -twohot_log_prob(
            self.apply_flat("rew", params["rew"], feat), rest["reward"], self.bins
        )
        con_target = (1.0 - rest["is_terminal"].astype(jnp.float32)) * c.discount
        con_logit = self.apply_flat("con", params["con"], feat)[..., 0]
        con = optax.sigmoid_binary_cross_entropy(con_logit, con_target)
        return WorldModelTerms(post, post_probs, prior_probs, feat, rest, mask, rec, rew, con, kl)

    def loss(
        self,
        params: dict,
        slow_critic: Params,
        retnorm: ReturnNormState,
        batch: dict,
        key: jax.Array,
        delay: Any = None,
    ) -> tuple[jax.Array, tuple[Losses, dict, ReturnNormState, RSSMState]]:
        """Total scaled loss of one batch of windows ``[B, 1 + T, ...]``.

        ``delay``: what the delay-aware agent needs to know about delays (its action-delay pmf);
        unused here. Returns ``(loss, (losses, metrics, new return normaliser, posterior states
        [B, T]))``.
        """
        c = self.config
        bins = self.bins
        k_obs, k_img = jax.random.split(key)
        wm = self.world_model_terms(params, batch, k_obs, delay)
        post, post_probs, prior_probs, feat, rest, mask, kl = (
            wm.post, wm.post_probs, wm.prior_probs, wm.feat, wm.rest, wm.mask, wm.kl
        )  # fmt: skip
        rec, rew, con = wm.rec, wm.rew, wm.con
        B, T = rest["reward"].shape

        # Imagination from every posterior state, on stop-gradient features.
        starts = jax.tree.map(lambda x: sg(x.reshape((B * T, *x.shape[2:]))), post)
        traj, actions, iaug = self.imagine(params, starts, rest, k_img, delay)
        ifeat = sg(self.features(traj))
        ihin = self.head_input(ifeat, iaug)
        irew = twohot_decode(jax.nn.softmax(self.apply_flat("rew", params["rew"], ifeat)), bins)
        icon = jax.nn.sigmoid(self.apply_flat("con", params["con"], ifeat)[..., 0])
        ival_logits = self.apply_flat("critic", params["critic"], ihin)
        ival = twohot_decode(jax.nn.softmax(ival_logits), bins)
        islow = twohot_decode(jax.nn.softmax(self.apply_flat("critic", slow_critic, ihin)), bins)
        weight = sg(jnp.cumprod(icon, 1))  # contdisc: the continue already carries gamma
        ret = jax.vmap(lambda r, cc, v: lambda_return(r, cc, v[:-1], v[-1], c.lam))(
            irew[:, 1:], icon[:, 1:], sg(ival)
        )
        ret = sg(ret)
        retnorm = return_norm_update(retnorm, ret, c.retnorm_rate, c.retnorm_low, c.retnorm_high)
        scale = return_norm_scale(retnorm, c.retnorm_limit)
        adv = (ret - sg(ival[:, :-1])) / scale
        mean, std = self.apply_flat("actor", params["actor"], ihin)
        logpi = normal_log_prob(sg(actions), mean, std)[:, :-1]
        ent = normal_entropy(std)[:, :-1]
        policy = weight[:, :-1] * -(logpi * sg(adv) + c.actent * ent)
        value = weight[:, :-1] * (
            -twohot_log_prob(ival_logits[:, :-1], ret, bins)
            - c.slowreg * twohot_log_prob(ival_logits[:, :-1], sg(islow[:, :-1]), bins)
        )

        # Replay critic: the real sequence, bootstrapped by the imagined returns.
        rfeat = self.head_input(sg(feat), self.replay_aug(rest))
        rval_logits = self.apply_flat("critic", params["critic"], rfeat)
        rslow = twohot_decode(jax.nn.softmax(self.apply_flat("critic", slow_critic, rfeat)), bins)
        boot = ret[:, 0].reshape(B, T)
        rret = jax.vmap(
            lambda r, last_, term, b: replay_lambda_return(r, last_, term, b, c.lam, c.discount)
        )(rest["reward"], rest["is_last"], rest["is_terminal"], boot)
        rweight = (1.0 - rest["is_last"][:, :-1].astype(jnp.float32)) * mask[:, :-1]
        repval = rweight * (
            -twohot_log_prob(rval_logits[:, :-1], sg(rret), bins)
            - c.slowreg * twohot_log_prob(rval_logits[:, :-1], sg(rslow[:, :-1]), bins)
        )

        wmean = lambda x: (x * mask).sum() / jnp.maximum(mask.sum(), 1.0)  # noqa: E731
        imask = mask.reshape(B * T, 1)
        imean = lambda x: (x * imask).sum() / jnp.maximum(imask.sum() * x.shape[1], 1.0)  # noqa: E731
        losses = Losses(
            rec=wmean(rec),
            rew=wmean(rew),
            con=wmean(con),
            dyn=wmean(kl.dyn),
            rep=wmean(kl.rep),
            policy=imean(policy),
            value=imean(value),
            repval=repval.sum() / jnp.maximum(mask[:, :-1].sum(), 1.0),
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
        post_ent = wmean(_entropy(post_probs))
        prior_ent = wmean(_entropy(prior_probs))
        metrics = dict(
            kl=wmean(kl.kl),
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
            state.params, state.slow_critic, state.retnorm, batch, key, self.delay_input(state)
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
        new = state.replace(
            params=params,
            slow_critic=slow,
            opt_state=opt_state,
            retnorm=retnorm,
            updates=state.updates + 1,
        )
        return new, jax.tree.map(sg, post), metrics

    def delay_input(self, state: TrainState) -> Any:
        """What ``loss`` gets as ``delay`` from the training state (nothing here)."""
        return None

    def write_back(self, post: RSSMState) -> dict:
        """Replay values (``deter``, ``stoch``) of posterior states ``[...]`` (class indices
        for ``z``, ``h`` in the compute dtype)."""
        return dict(
            deter=post.deter.astype(self.config.compute_dtype),
            stoch=jnp.argmax(post.stoch, -1).astype(jnp.uint8),
        )


def _entropy(p: jax.Array) -> jax.Array:
    return -(p * jnp.log(p)).sum((-2, -1))


__all__ = [
    "RECORD_KEYS",
    "ActState",
    "Dreamer",
    "Losses",
    "TrainState",
    "WorldModelTerms",
]
