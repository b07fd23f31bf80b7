"""The DCAC agent (Bouteiller et al., ICLR 2021): SAC on the augmented observation with partial
trajectory resampling and the ``n*``-step value target of :mod:`delayjax.baselines.dcac`.

The actor and the two state-value critics see ``x_t`` = features of the latest received
observation, the flattened action buffer ``[N * A]``, one-hots of its age ``ω`` (``dmax_o + 1``)
and of the executor report ``e`` (``dmax_a + 1``) (rlrd's ``Mlp`` input, with our report in
place of its ``kappa``). One update on windows ``x_0 .. x_n`` (``n = window - 1``):

1. resample ``a^π_j ~ π(·|x^π_j)`` for ``j = 0 .. n-1``, ``x^π_j`` the window's step with the
   buffer entries of ``a_0 .. a_{j-1}`` replaced (``dcac.resampled_buffer``), step by step;
2. critic: ``Σ_k (V_k(x_0) - v̂)^2 / 2`` with ``v̂ = dcac.value_target`` on the target critics
   (``min_k V̄_k(x^π_{n*+1})``), ``n* = dcac.n_star``; windows with ``n* = -1`` are masked;
3. actor: maximise ``dcac.actor_objective`` with ``min_k V_k`` of the (fixed) critics, the
   gradient flowing through the reparameterised actions in the buffers.

Deviation from rlrd: the temperature is learned (SAC v2, as for ``memoryless``) instead of a
fixed entropy scale, so that one setting serves every task; docs/decisions/baselines.md.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from delayjax.baselines import dcac, nets, sac
from delayjax.baselines.agent import SACBase, SACConfig

__all__ = ["DCAC"]

_REST = ("action_buffer", "age", "executed_age")  # the record fields besides the observation


class DCAC(SACBase):
    """DCAC on ``DelayedEnv`` observations with delay maxima ``dmax_obs``, ``dmax_action``."""

    def __init__(
        self,
        config: SACConfig,
        observation_shape: tuple[int, ...],
        action_size: int,
        dmax_obs: int,
        dmax_action: int,
    ):
        super().__init__(config, observation_shape, action_size)
        self.dmax_obs, self.dmax_action = int(dmax_obs), int(dmax_action)
        self.buffer_size = self.dmax_obs + self.dmax_action
        if self.buffer_size < 1:
            raise ValueError("DCAC needs delays: dmax_obs + dmax_action must be >= 1")
        self.critic = nets.Critic(2, config.hidden)

    # -- inputs ----------------------------------------------------------------------------

    def example_rest(self) -> dict:
        zero = jnp.zeros((), jnp.int32)
        buffer = jnp.zeros((self.buffer_size, self.action_size), jnp.float32)
        return dict(action_buffer=buffer, age=zero, executed_age=zero)

    def rest_of(self, obs) -> dict:
        return dict(
            action_buffer=obs.action_buffer.astype(jnp.float32),
            age=obs.age.astype(jnp.int32),
            executed_age=obs.executed_age.astype(jnp.int32),
        )

    def inputs(self, feat: jax.Array, rest: dict) -> jax.Array:
        """``[..., F]`` features and the rest -> ``[..., F + N*A + dmax_o + dmax_a + 2]``."""
        buffer = rest["action_buffer"]
        flat = buffer.reshape((*buffer.shape[:-2], -1))
        age = jax.nn.one_hot(rest["age"], self.dmax_obs + 1)
        report = jax.nn.one_hot(rest["executed_age"], self.dmax_action + 1)
        return jnp.concatenate([feat, flat, age, report], axis=-1)

    def critic_inputs(self, x, action):
        return (x,)

    # -- resampling ------------------------------------------------------------------------

    def resample(self, params: dict, feat: jax.Array, window: dict, key: jax.Array):
        """Partial trajectory resampling of ONE window (vmap over the batch).

        Args:
          feat: ``[L, F]`` observation features; ``window``: the ``_REST`` fields ``[L, ...]``.
        Returns:
          the buffers of ``x^π_0 .. x^π_n`` ``[L, N, A]`` (row 0 is ``x_0``'s) and
          ``log π(a^π_j|x^π_j)`` ``[L]`` (0 at ``j = n``, which takes no action).
        """
        steps = feat.shape[0] - 1

        def step(actions, inputs):
            j, k = inputs
            rest = {name: window[name][j] for name in _REST}
            rest["action_buffer"] = dcac.resampled_buffer(rest["action_buffer"], actions, j)
            action, log_prob = self.policy(params, self.inputs(feat[j], rest), k)
            return actions.at[j].set(action), log_prob

        actions = jnp.zeros((steps, self.action_size), jnp.float32)
        actions, log_prob = jax.lax.scan(
            step, actions, (jnp.arange(steps), jax.random.split(key, steps))
        )
        buffers = dcac.resample_buffers(window["action_buffer"], actions)
        return buffers, jnp.concatenate([log_prob, jnp.zeros((1,), log_prob.dtype)])

    def _resampled(self, params, feat, batch, key) -> tuple[dict, jax.Array]:
        """``resample`` over the batch: the resampled windows' rest fields and log-densities."""
        window = {k: batch[k] for k in _REST}
        keys = jax.random.split(key, feat.shape[0])
        buffers, log_prob = jax.vmap(self.resample, in_axes=(None, 0, 0, 0))(
            params, feat, window, keys
        )
        return dict(window, action_buffer=buffers), log_prob

    def n_star(self, batch: dict) -> jax.Array:
        """``n*`` ``[B]`` of every window."""
        return jax.vmap(dcac.n_star)(
            batch["age"], batch["executed_age"], batch["first"], batch["last"]
        )

    def _min_value(self, critic_params, x: jax.Array) -> jax.Array:
        return self.critic.apply({"params": critic_params}, x).min(-1)

    # -- losses ----------------------------------------------------------------------------

    def critic_loss(self, params, target, alpha, batch, key):
        c = self.config
        n_star = self.n_star(batch)
        mask = n_star >= 0
        feat = self.features(params, batch["obs"])  # [B, L, F]
        rest_pi, log_prob = self._resampled(
            jax.lax.stop_gradient(params), jax.lax.stop_gradient(feat), batch, key
        )
        x_target = self.inputs(self.features(target, batch["obs"]), rest_pi)
        bootstrap = self._min_value(target["critic"], x_target)
        terminal = batch["terminal"]
        one = lambda r, lp, b, t, n: dcac.value_target(  # noqa: E731
            r, lp, b, t, n, c.gamma, c.reward_scale, alpha
        )
        v_hat = jax.lax.stop_gradient(
            jax.vmap(one)(batch["reward"], log_prob, bootstrap, terminal, n_star)
        )
        x0 = self.inputs(feat[:, 0], {k: batch[k][:, 0] for k in _REST})
        v = self.critic.apply({"params": params["critic"]}, x0)  # [B, 2]
        metrics = dict(
            value=sac.masked_mean(v.mean(-1), mask),
            value_target=sac.masked_mean(v_hat, mask),
            n_star=sac.masked_mean(n_star.astype(jnp.float32), mask),
        )
        return sac.critic_loss(v, v_hat, mask), metrics

    def actor_loss(self, params, alpha, batch, key):
        c = self.config
        n_star = self.n_star(batch)
        mask = n_star >= 0
        feat = jax.lax.stop_gradient(self.features(params, batch["obs"]))
        rest_pi, log_prob = self._resampled(params, feat, batch, key)
        x_pi = self.inputs(feat, rest_pi)
        value = self._min_value(jax.lax.stop_gradient(params["critic"]), x_pi)
        one = lambda lp, v, t, n: dcac.actor_objective(lp, v, t, n, c.gamma, alpha)  # noqa: E731
        objective = jax.vmap(one)(log_prob, value, batch["terminal"], n_star)
        return -sac.masked_mean(objective, mask), dict(log_prob=log_prob[:, 0], mask=mask)
