"""Soft actor-critic agents on delayed environments: the shared machinery and ``memoryless``.

An agent here is trained by :class:`delayjax.training.Loop` with the ``AgentView`` strategy of
:mod:`.collect` (the same ``init / act / record / train`` shape as the DreamerV3 agents, so the
loop, checkpoints, logs, evaluation and videos are shared):

* ``init(key) -> SACState``; ``act(params, carry, obs, first, key, explore=True)`` on the
  wrapper's ``AgentObservation`` ``[N, ...]``;
* ``record(obs, action, reward, first, last, terminal)``: the replay record of one agent step in
  DreamerV3's convention (record ``k`` holds ``x_k``, the reward that arrived with it, the
  action issued after it and ``x_k``'s flags);
* ``train(state, batch, key) -> (state, metrics)`` on windows ``[B, L, ...]`` of ``L = window``
  consecutive records.

Pixels go through DrQ's encoder (``nets.ConvEncoder``) with random-shift augmentation of every
sampled frame; the critic's loss trains the encoder, the actor sees its features with the
gradient stopped (DrQ). The temperature is learned towards the entropy ``-A`` (SAC v2).

``MemorylessSAC`` (Schuitema et al. 2010 as the paper uses it): SAC on the latest received
observation only, ``Q(o_{t-ω}, a)``, one-step targets, no action buffer.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from delayjax.baselines import nets, sac
from delayjax.baselines.collect import AgentView

__all__ = ["MemorylessSAC", "SACConfig", "SACState"]


@dataclass(frozen=True)
class SACConfig:
    """Hyperparameters shared by the SAC-based baselines (DrQ's for pixels, rlrd's otherwise).

    Attributes:
      batch_size: windows per update.
      window: consecutive agent steps per window (``memoryless``: 2; ``dcac``: ``n + 1``).
      hidden: hidden units of the actor and critic MLPs.
      features / depth: pixel encoder output size and conv filters (DrQ: 50, 32).
      lr / alpha_lr: Adam learning rates of actor and critic (with encoder) / temperature.
      init_alpha: initial temperature.
      gamma: discount per agent step.
      tau: Polyak rate of the target critic (and target encoder).
      reward_scale: ``c``, multiplies rewards in the targets.
      shift: random-shift padding of pixels (0: none).
    """

    batch_size: int = 256
    window: int = 2
    hidden: tuple[int, ...] = (256, 256)
    features: int = 50
    depth: int = 32
    lr: float = 3e-4
    alpha_lr: float = 3e-4
    init_alpha: float = 0.1
    gamma: float = 0.99
    tau: float = 0.005
    reward_scale: float = 1.0
    shift: int = 4

    def __post_init__(self) -> None:
        for name in ("batch_size", "features", "depth"):
            if getattr(self, name) < 1:
                raise ValueError(f"SACConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.window < 2:
            raise ValueError(f"SACConfig.window must be >= 2 (a transition), got {self.window}")
        if not 0 < self.gamma <= 1 or not 0 < self.tau <= 1:
            raise ValueError(f"SACConfig needs 0 < gamma, tau <= 1, got {self.gamma}, {self.tau}")
        if self.init_alpha <= 0 or self.lr <= 0 or self.alpha_lr <= 0 or self.shift < 0:
            raise ValueError("SACConfig: init_alpha, lr and alpha_lr must be > 0, shift >= 0")


@struct.dataclass
class SACState:
    """Everything an SAC agent trains: ``params`` (``encoder``, ``actor``, ``critic``),
    ``target`` (``encoder``, ``critic``), ``log_alpha`` ``[]``, the Adam states and the
    update count."""

    params: dict
    target: dict
    log_alpha: jax.Array
    opt: dict
    updates: jax.Array


class SACBase:
    """Encoder, networks, optimisers and the update skeleton; subclasses define the agent's
    input (``inputs``, ``critic_inputs``), its record fields (``rest_of``, ``example_rest``),
    ``critic_loss`` and ``actor_loss``."""

    collect = AgentView()  # how the loop trains it
    dmax_obs: int | None = None  # the delay bounds it was built for (None: any)
    dmax_action: int | None = None

    def __init__(self, config: SACConfig, observation_shape: tuple[int, ...], action_size: int):
        self.config, self.action_size = config, int(action_size)
        self.observation_shape = tuple(observation_shape)
        self.pixels = len(self.observation_shape) == 3
        self.encoder = nets.ConvEncoder(config.features, config.depth) if self.pixels else None
        self.actor = nets.TanhGaussianActor(action_size, config.hidden)
        self.target_entropy = sac.default_target_entropy(action_size)
        self._opt = optax.adam(config.lr)
        self._alpha_opt = optax.adam(config.alpha_lr)

    # -- inputs ----------------------------------------------------------------------------

    def features(self, params: dict, obs: jax.Array) -> jax.Array:
        """``[..., *obs_shape] -> [..., F]``: the encoder on pixels, the float vector otherwise."""
        if self.encoder is None:
            return obs.astype(jnp.float32)
        return self.encoder.apply({"params": params["encoder"]}, obs)

    def augment(self, obs: jax.Array, key: jax.Array) -> jax.Array:
        """Random shift of every frame of ``[B, L, H, W, C]`` (pixels only)."""
        if self.encoder is None or self.config.shift == 0:
            return obs
        flat = obs.reshape((-1, *obs.shape[-3:]))
        return nets.random_shift(flat, key, self.config.shift).reshape(obs.shape)

    def inputs(self, feat: jax.Array, rest: dict) -> jax.Array:
        """The actor's and critic's input from observation features and the record's rest."""
        raise NotImplementedError

    def critic_inputs(self, x: jax.Array, action: jax.Array | None) -> tuple[jax.Array, ...]:
        raise NotImplementedError

    # -- parameters ------------------------------------------------------------------------

    def example_observation(self) -> jax.Array:
        dtype = jnp.uint8 if self.pixels else jnp.float32
        return jnp.zeros(self.observation_shape, dtype)

    def init_params(self, key: jax.Array) -> dict:
        k_enc, k_actor, k_critic = jax.random.split(key, 3)
        params = {}
        if self.encoder is not None:
            params["encoder"] = self.encoder.init(k_enc, self.example_observation())["params"]
        feat = self.features(params, self.example_observation())
        x = self.inputs(feat, self.example_rest())
        params["actor"] = self.actor.init(k_actor, x)["params"]
        action = jnp.zeros((self.action_size,))
        params["critic"] = self.critic.init(k_critic, *self.critic_inputs(x, action))["params"]
        return params

    def init(self, key: jax.Array) -> SACState:
        params = self.init_params(key)
        target = {k: v for k, v in params.items() if k != "actor"}
        log_alpha = jnp.asarray(np.log(self.config.init_alpha), jnp.float32)
        opt = dict(
            critic=self._opt.init(target),
            actor=self._opt.init(params["actor"]),
            alpha=self._alpha_opt.init(log_alpha),
        )
        return SACState(params, target, log_alpha, opt, jnp.zeros((), jnp.int32))

    # -- acting ----------------------------------------------------------------------------

    def act_initial(self, num_envs: int) -> jax.Array:
        """The (empty) recurrent state of a memoryless policy: one int per environment."""
        return jnp.zeros((num_envs,), jnp.int32)

    def delay_input(self, state: SACState) -> None:
        return None

    def act(self, params, carry, obs, first, key, explore: bool = True, delay: None = None):
        """``([N, A] actions in (-1, 1), carry)`` for the agent observations ``obs`` ``[N, ...]``:
        a sample of the squashed Gaussian, or its mode with ``explore=False`` (``delay``: no
        estimate, :meth:`delay_input`'s ``None``)."""
        x = self.inputs(self.features(params, obs.latest), self.rest_of(obs))
        mean, log_std = self.actor.apply({"params": params["actor"]}, x)
        if not explore:
            return nets.tanh_gaussian_mode(mean), carry
        action, _ = nets.sample_tanh_gaussian(mean, log_std, key)
        return action, carry

    def rest_of(self, obs: Any) -> dict:
        """The record fields besides ``obs`` that ``inputs`` reads, from an ``AgentObservation``."""
        return {}

    def example_rest(self) -> dict:
        return {}

    # -- replay ----------------------------------------------------------------------------

    def example_record(self) -> dict:
        a = jnp.zeros((self.action_size,), jnp.float32)
        flag = jnp.zeros((), bool)
        return dict(
            obs=self.example_observation(),
            action=a,
            reward=jnp.zeros((), jnp.float32),
            first=flag,
            last=flag,
            terminal=flag,
            **self.example_rest(),
        )

    def record(self, obs, action, reward, first, last, terminal) -> dict:
        """The replay record of one step of every environment (leaves ``[N, ...]``)."""
        return dict(
            obs=obs.latest.astype(self.example_observation().dtype),
            action=action,
            reward=reward.astype(jnp.float32),
            first=first,
            last=last,
            terminal=terminal,
            **self.rest_of(obs),
        )

    # -- training --------------------------------------------------------------------------

    def policy(self, params: dict, x: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """A reparameterised action and its log-density: ``[..., X] -> ([..., A], [...])``."""
        mean, log_std = self.actor.apply({"params": params["actor"]}, x)
        return nets.sample_tanh_gaussian(mean, log_std, key)

    def critic_loss(self, params, target, alpha, batch, key) -> tuple[jax.Array, dict]:
        """``(loss, metrics)``, differentiated w.r.t. the encoder and critic in ``params``."""
        raise NotImplementedError

    def actor_loss(self, params, alpha, batch, key) -> tuple[jax.Array, dict]:
        """``(loss, metrics)``, differentiated w.r.t. the actor; ``metrics`` carries the
        policy's ``log_prob`` ``[B]`` and the sample ``mask`` ``[B]`` for the temperature."""
        raise NotImplementedError

    def train(self, state: SACState, batch: dict, key: jax.Array) -> tuple[SACState, dict]:
        """One update: critic (and encoder), then actor and temperature, then the targets."""
        k_aug, k_critic, k_actor = jax.random.split(key, 3)
        batch = dict(batch, obs=self.augment(batch["obs"], k_aug))
        alpha = jnp.exp(state.log_alpha)
        critic_keys = [k for k in ("encoder", "critic") if k in state.params]
        trained = {k: state.params[k] for k in critic_keys}

        def critic_part(trained: dict):
            return self.critic_loss(
                dict(state.params, **trained), state.target, alpha, batch, k_critic
            )

        (critic_loss, metrics), grads = jax.value_and_grad(critic_part, has_aux=True)(trained)
        updates, critic_opt = self._opt.update(grads, state.opt["critic"], trained)
        params = dict(state.params, **optax.apply_updates(trained, updates))

        def actor_part(actor: dict):
            return self.actor_loss(dict(params, actor=actor), alpha, batch, k_actor)

        (actor_loss, actor_metrics), grads = jax.value_and_grad(actor_part, has_aux=True)(
            params["actor"]
        )
        updates, actor_opt = self._opt.update(grads, state.opt["actor"], params["actor"])
        params["actor"] = optax.apply_updates(params["actor"], updates)

        log_prob = jax.lax.stop_gradient(actor_metrics.pop("log_prob"))
        mask = actor_metrics.pop("mask")

        def alpha_part(log_alpha):
            return sac.temperature_loss(log_alpha, log_prob, self.target_entropy, mask)

        alpha_loss, g_alpha = jax.value_and_grad(alpha_part)(state.log_alpha)
        updates, alpha_opt = self._alpha_opt.update(g_alpha, state.opt["alpha"], state.log_alpha)
        log_alpha = optax.apply_updates(state.log_alpha, updates)

        target = sac.polyak(state.target, {k: params[k] for k in critic_keys}, self.config.tau)
        metrics = dict(
            metrics,
            **actor_metrics,
            loss=critic_loss + actor_loss,
            critic_loss=critic_loss,
            actor_loss=actor_loss,
            alpha_loss=alpha_loss,
            alpha=jnp.exp(log_alpha),
            entropy=-sac.masked_mean(log_prob, mask),
            valid_frac=mask.astype(jnp.float32).mean(),
        )
        opt = dict(critic=critic_opt, actor=actor_opt, alpha=alpha_opt)
        return SACState(params, target, log_alpha, opt, state.updates + 1), metrics


class MemorylessSAC(SACBase):
    """SAC on the latest received observation: ``π(a | o_{t-ω})``, ``Q(o_{t-ω}, a)``, one-step
    soft targets on consecutive agent steps (``window = 2``)."""

    def __init__(self, config: SACConfig, observation_shape: tuple[int, ...], action_size: int):
        if config.window != 2:
            raise ValueError(f"memoryless SAC trains on windows of 2 steps, got {config.window}")
        super().__init__(config, observation_shape, action_size)
        self.critic = nets.Critic(2, config.hidden)

    def inputs(self, feat: jax.Array, rest: dict) -> jax.Array:
        return feat

    def critic_inputs(self, x, action):
        return (x, action)

    def critic_loss(self, params, target, alpha, batch, key):
        """One-step soft Q-learning on ``(x_0, a_0, r_1, x_1)``; windows whose ``x_0`` ends an
        episode (its action was ignored) are masked."""
        c = self.config
        mask = ~batch["last"][:, 0]
        feat = self.features(params, batch["obs"])  # [B, 2, F]
        feat_target = self.features(target, batch["obs"][:, 1])
        next_action, next_log_prob = self.policy(params, jax.lax.stop_gradient(feat[:, 1]), key)
        next_q = self.critic.apply({"params": target["critic"]}, feat_target, next_action)
        discount = c.gamma * (1.0 - batch["terminal"][:, 1].astype(jnp.float32))
        reward = c.reward_scale * batch["reward"][:, 1]
        y = sac.soft_q_target(reward, discount, next_q, next_log_prob, alpha)
        q = self.critic.apply({"params": params["critic"]}, feat[:, 0], batch["action"][:, 0])
        metrics = dict(q=sac.masked_mean(q.mean(-1), mask), target_q=sac.masked_mean(y, mask))
        return sac.critic_loss(q, y, mask), metrics

    def actor_loss(self, params, alpha, batch, key):
        """``E[alpha log π(a|x_0) - min_k Q_k(x_0, a)]``, ``a ~ π(·|x_0)``, critic held fixed."""
        mask = ~batch["last"][:, 0]
        x0 = jax.lax.stop_gradient(self.features(params, batch["obs"][:, 0]))
        action, log_prob = self.policy(params, x0, key)
        critic = jax.lax.stop_gradient(params["critic"])
        q = self.critic.apply({"params": critic}, x0, action)
        return sac.actor_loss(q, log_prob, alpha, mask), dict(log_prob=log_prob, mask=mask)
