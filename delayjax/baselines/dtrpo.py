"""D-TRPO (Liotet et al., IJCNN 2021): TRPO on a learned belief of the current state.

The agent encodes what it holds — the latest received observation (DrQ's conv encoder first,
from pixels), its age ``ω``, the executor report ``e`` and the action buffer — with the
belief model of :mod:`delayjax.baselines.belief` into a feature ``z``; a conditional MAF on
``z`` is trained by maximum likelihood of the *undelayed* current observation (privileged, in
simulation, as in the paper). The Gaussian policy (state-independent ``log_std``) and the value
act on ``stop_gradient(z)``.

One update per rollout of ``rollout`` steps of every environment (on-policy, stored in order
by :class:`delayjax.training.Loop` with ``collect.OnPolicyRollout``):

1. GAE(λ) advantages per environment (``trpo.generalized_advantage``); the transition of
   ``x_t`` (acting on it, the reward arriving with ``x_{t+1}``) is invalid when ``x_t`` ends its
   episode (its action is ignored); an episode that ends at ``x_{t+1}`` bootstraps from
   ``V(x_{t+1})`` if it was cut by the time limit, never across;
2. a TRPO step of the policy (``trpo.trpo_step``) on the normalised advantages;
3. ``value_steps`` full-batch Adam steps of the value on the GAE targets and ``belief_steps``
   of the belief model (and pixel encoder) on the negative log-likelihood.

Belief targets: the true current observation from proprioception; from pixels, the 8x8
average-pooled grey image of the true frame (64 numbers), since a flow over 64x64x3 pixels is
out of proportion with the rest (docs/decisions/baselines.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax
from flax import struct

from delayjax.baselines import belief, nets, trpo
from delayjax.baselines.collect import OnPolicyRollout
from delayjax.envs.protocol import terminated

__all__ = ["DTRPO", "TRPOConfig", "TRPOState"]


@dataclass(frozen=True)
class TRPOConfig:
    """Settings of D-TRPO (the paper's code's defaults where it has them).

    Attributes:
      rollout: agent steps per environment between updates.
      gamma / lam: discount and GAE λ.
      max_kl / damping / cg_iters: TRPO's trust region, Fisher damping, CG iterations.
      hidden: policy and value MLP hidden units.
      value_lr / value_steps: Adam rate and full-batch steps of the value per update.
      belief_lr / belief_steps: the same for the belief model (and pixel encoder).
      features / depth: pixel encoder output size and filters.
      belief_width / flow_blocks / flow_hidden: belief encoder width, MAF blocks and units.
      init_log_std: initial policy log standard deviation.
    """

    rollout: int = 64
    gamma: float = 0.99
    lam: float = 0.97
    max_kl: float = 0.01
    damping: float = 0.1
    cg_iters: int = 10
    hidden: tuple[int, ...] = (64, 64)
    value_lr: float = 1e-3
    value_steps: int = 20
    belief_lr: float = 1e-3
    belief_steps: int = 10
    features: int = 50
    depth: int = 32
    belief_width: int = 128
    flow_blocks: int = 5
    flow_hidden: int = 16
    init_log_std: float = -0.5

    def __post_init__(self) -> None:
        for name in ("rollout", "cg_iters", "value_steps", "belief_steps", "flow_blocks"):
            if getattr(self, name) < 1:
                raise ValueError(f"TRPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 < self.gamma <= 1 or not 0 <= self.lam <= 1 or self.max_kl <= 0:
            raise ValueError("TRPOConfig needs 0 < gamma <= 1, 0 <= lam <= 1 and max_kl > 0")


@struct.dataclass
class TRPOState:
    """``params`` (``encoder`` from pixels, ``belief``, ``policy``, ``log_std``, ``value``),
    the value's and belief's Adam states and the update count."""

    params: dict
    opt: dict
    updates: jax.Array


class _MLP(nn.Module):
    out: int
    hidden: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for units in self.hidden:
            x = nn.tanh(nn.Dense(units)(x))
        return nn.Dense(
            self.out, kernel_init=nn.initializers.variance_scaling(0.01, "fan_in", "normal")
        )(x)


class DTRPO:
    """D-TRPO on ``DelayedEnv`` observations with delay maxima ``dmax_obs``, ``dmax_action``."""

    collect = OnPolicyRollout()  # how the loop trains it: one rollout, one update

    def __init__(
        self,
        config: TRPOConfig,
        observation_shape: tuple[int, ...],
        action_size: int,
        dmax_obs: int,
        dmax_action: int,
    ):
        self.config, self.action_size = config, int(action_size)
        self.observation_shape = tuple(observation_shape)
        self.dmax_obs, self.dmax_action = int(dmax_obs), int(dmax_action)
        self.buffer_size = self.dmax_obs + self.dmax_action
        if self.buffer_size < 1:
            raise ValueError("D-TRPO needs delays: dmax_obs + dmax_action must be >= 1")
        self.pixels = len(self.observation_shape) == 3
        self.encoder = nets.ConvEncoder(config.features, config.depth) if self.pixels else None
        self.belief = belief.BeliefModel(
            belief.BeliefEncoder(self.dmax_obs, self.dmax_action, width=config.belief_width),
            belief.ConditionalMAF(config.flow_blocks, config.flow_hidden),
        )
        self.policy_net = _MLP(self.action_size, config.hidden)
        self.value_net = _MLP(1, config.hidden)
        self._value_opt = optax.adam(config.value_lr)
        self._belief_opt = optax.adam(config.belief_lr)

    # -- inputs ----------------------------------------------------------------------------

    def target_size(self) -> int:
        return 64 if self.pixels else self.observation_shape[0]

    def belief_target(self, true_obs: jax.Array) -> jax.Array:
        """``[..., S]``: the undelayed observation, or its 8x8 grey thumbnail in ``[-.5, .5]``."""
        if not self.pixels:
            return true_obs.astype(jnp.float32)
        x = true_obs.astype(jnp.float32).mean(-1) / 255.0 - 0.5  # [..., 64, 64]
        h, w = x.shape[-2:]
        x = x.reshape((*x.shape[:-2], 8, h // 8, 8, w // 8)).mean((-3, -1))
        return x.reshape((*x.shape[:-2], 64))

    def _obs_features(self, params: dict, obs: jax.Array) -> jax.Array:
        if self.encoder is None:
            return obs.astype(jnp.float32)
        return self.encoder.apply({"params": params["encoder"]}, obs)

    def feature(self, params: dict, rec: dict) -> jax.Array:
        """The belief feature ``z`` ``[..., Z]`` of records (or an agent observation's fields)."""
        obs = self._obs_features(params, rec["obs"])
        args = (obs, rec["action_buffer"], rec["age"], rec["executed_age"])
        return self.belief.apply(params["belief"], *args, method=belief.BeliefModel.encode)

    def _heads(self, params: dict, z: jax.Array):
        z = jax.lax.stop_gradient(z)
        mean = self.policy_net.apply({"params": params["policy"]}, z)
        value = self.value_net.apply({"params": params["value"]}, z)[..., 0]
        return mean, jnp.broadcast_to(params["log_std"], mean.shape), value

    # -- parameters ------------------------------------------------------------------------

    def example_observation(self) -> jax.Array:
        return jnp.zeros(self.observation_shape, jnp.uint8 if self.pixels else jnp.float32)

    def example_record(self) -> dict:
        zero_i, zero_f, flag = (
            jnp.zeros((), jnp.int32),
            jnp.zeros((), jnp.float32),
            jnp.zeros((), bool),
        )
        return dict(
            obs=self.example_observation(),
            action_buffer=jnp.zeros((self.buffer_size, self.action_size), jnp.float32),
            age=zero_i,
            executed_age=zero_i,
            action=jnp.zeros((self.action_size,), jnp.float32),
            log_prob=zero_f,
            reward=zero_f,
            first=flag,
            last=flag,
            terminal=flag,
            target=jnp.zeros((self.target_size(),), jnp.float32),
        )

    def init_params(self, key: jax.Array) -> dict:
        k_enc, k_belief, k_pi, k_v = jax.random.split(key, 4)
        rec = self.example_record()
        params = {}
        if self.encoder is not None:
            params["encoder"] = self.encoder.init(k_enc, rec["obs"])["params"]
        obs = self._obs_features(params, rec["obs"])
        args = (obs, rec["action_buffer"], rec["age"], rec["executed_age"], rec["target"])
        params["belief"] = self.belief.init(k_belief, *args)
        z = self.feature(params, rec)
        params["policy"] = self.policy_net.init(k_pi, z)["params"]
        params["value"] = self.value_net.init(k_v, z)["params"]
        params["log_std"] = jnp.full((self.action_size,), self.config.init_log_std, jnp.float32)
        return params

    def _belief_part(self, params: dict) -> dict:
        return {k: params[k] for k in ("encoder", "belief") if k in params}

    def init(self, key: jax.Array) -> TRPOState:
        params = self.init_params(key)
        opt = dict(
            value=self._value_opt.init(params["value"]),
            belief=self._belief_opt.init(self._belief_part(params)),
        )
        return TRPOState(params, opt, jnp.zeros((), jnp.int32))

    # -- acting ----------------------------------------------------------------------------

    def act_initial(self, num_envs: int) -> jax.Array:
        return jnp.zeros((num_envs,), jnp.int32)

    def delay_input(self, state: TRPOState) -> None:
        return None

    @staticmethod
    def _fields(obs) -> dict:
        return dict(
            obs=obs.latest,
            action_buffer=obs.action_buffer.astype(jnp.float32),
            age=obs.age.astype(jnp.int32),
            executed_age=obs.executed_age.astype(jnp.int32),
        )

    def sample(self, params: dict, obs, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A Gaussian action ``[N, A]`` for the agent observations and its log-density ``[N]``."""
        mean, log_std, _ = self._heads(params, self.feature(params, self._fields(obs)))
        action = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        return action, trpo.diag_gaussian_log_prob(mean, log_std, action)

    def act(self, params, carry, obs, first, key, explore: bool = True, delay: None = None):
        """``([N, A] actions, carry)``: a Gaussian sample, or its mean with ``explore=False``
        (``delay``: no estimate, :meth:`delay_input`'s ``None``)."""
        if explore:
            return self.sample(params, obs, key)[0], carry
        mean, _, _ = self._heads(params, self.feature(params, self._fields(obs)))
        return mean, carry

    def record(self, obs, action, log_prob, reward, first, last, terminal, true_obs) -> dict:
        """The rollout record of one step of every environment (leaves ``[N, ...]``)."""
        return dict(
            self._fields(obs),
            obs=obs.latest.astype(self.example_observation().dtype),
            action=action,
            log_prob=log_prob,
            reward=reward.astype(jnp.float32),
            first=first,
            last=last,
            terminal=terminal,
            target=self.belief_target(true_obs),
        )

    # -- training --------------------------------------------------------------------------

    def advantages(self, rollout: dict, value: jax.Array, boot: dict) -> tuple:
        """GAE of one environment's rollout ``[T, ...]`` (module docstring, step 1).

        ``value`` ``[T]``; ``boot``: ``value``, ``reward``, ``last``, ``terminal`` of ``x_T``
        (the state after the rollout). Returns ``(advantage [T], target [T], valid [T])``.
        """
        c = self.config
        valid = ~rollout["last"]
        next_reward = jnp.append(rollout["reward"][1:], boot["reward"])
        next_last = jnp.append(rollout["last"][1:], boot["last"])
        next_terminal = jnp.append(rollout["terminal"][1:], boot["terminal"])
        next_value = jnp.append(value[1:], boot["value"])
        cut = next_last & ~next_terminal  # a time limit: bootstrap once, then stop
        reward = next_reward + jnp.where(cut, c.gamma * next_value, 0.0)
        discount = jnp.where(valid & ~next_last, c.gamma, 0.0)
        values = jnp.append(jnp.where(valid, value, 0.0), boot["value"])
        reward = jnp.where(valid, reward, 0.0)
        adv, target = trpo.generalized_advantage(reward, discount, values, c.lam)
        return adv, target, valid

    def train(self, state: TRPOState, rollout: dict, after, key: jax.Array):
        """One D-TRPO update on ``rollout`` ``[N, T, ...]``; ``after``: the batched env state
        after it (its ``obs``, ``reward``, ``done`` and ``truncated``)."""
        c, params = self.config, state.params
        z = self.feature(params, rollout)  # [N, T, Z]
        mean_old, log_std_old, value = self._heads(params, z)
        z_last = self.feature(params, self._fields(after.obs))
        boot = dict(
            value=self._heads(params, z_last)[2],
            reward=after.reward.astype(jnp.float32),
            last=after.done,
            terminal=terminated(after),
        )
        adv, target, valid = jax.vmap(self.advantages)(rollout, value, boot)
        w = valid.astype(jnp.float32)
        count = jnp.maximum(w.sum(), 1.0)
        mean_adv = (adv * w).sum() / count
        std_adv = jnp.sqrt((jnp.square(adv - mean_adv) * w).sum() / count) + 1e-8
        norm_adv = (adv - mean_adv) / std_adv
        z_sg = jax.lax.stop_gradient(z)
        old_logp = rollout["log_prob"]

        def policy_of(pi: dict):
            p = dict(params, policy=pi["policy"], log_std=pi["log_std"])
            mean, log_std, _ = self._heads(p, z_sg)
            return mean, log_std

        def surrogate(pi):
            mean, log_std = policy_of(pi)
            ratio = jnp.exp(
                trpo.diag_gaussian_log_prob(mean, log_std, rollout["action"]) - old_logp
            )
            return (ratio * norm_adv * w).sum() / count

        def kl(pi):
            mean, log_std = policy_of(pi)
            d = trpo.diag_gaussian_kl(mean_old, log_std_old, mean, log_std)
            return (d * w).sum() / count

        pi = dict(policy=params["policy"], log_std=params["log_std"])
        pi, info = trpo.trpo_step(pi, surrogate, kl, c.max_kl, c.cg_iters, c.damping)

        def value_loss(v):
            _, _, pred = self._heads(dict(params, value=v), z_sg)
            return 0.5 * (jnp.square(pred - jax.lax.stop_gradient(target)) * w).sum() / count

        def belief_loss(b):
            p = dict(params, **b)
            obs = self._obs_features(p, rollout["obs"])
            args = (obs, rollout["action_buffer"], rollout["age"], rollout["executed_age"])
            return belief.belief_loss(self.belief, p["belief"], *args, rollout["target"], w)

        v, v_opt, v_loss = _adam_steps(
            value_loss, params["value"], state.opt["value"], self._value_opt, c.value_steps
        )
        b, b_opt, b_loss = _adam_steps(
            belief_loss,
            self._belief_part(params),
            state.opt["belief"],
            self._belief_opt,
            c.belief_steps,
        )
        del key
        params = dict(params, **pi, value=v, **b)
        metrics = dict(
            loss=v_loss + b_loss,
            value_loss=v_loss,
            belief_loss=b_loss,
            trpo_kl=info["kl"],
            trpo_accepted=info["accepted"].astype(jnp.float32),
            surrogate_gain=info["improvement"],
            advantage=mean_adv,
            policy_std=jnp.exp(params["log_std"]).mean(),
            valid_frac=w.mean(),
        )
        return TRPOState(params, dict(value=v_opt, belief=b_opt), state.updates + 1), metrics


def _adam_steps(loss_fn, params, opt_state, optimizer, steps: int):
    """``steps`` full-batch steps of ``optimizer`` on ``loss_fn``; returns the parameters, the
    optimiser state and the loss before the last step."""

    def step(carry, _):
        p, s = carry
        loss, grads = jax.value_and_grad(loss_fn)(p)
        updates, s = optimizer.update(grads, s, p)
        return (optax.apply_updates(p, updates), s), loss

    (params, opt_state), losses = jax.lax.scan(step, (params, opt_state), None, length=steps)
    return params, opt_state, losses[-1]
