"""Imagination for the actor-critic of the delay-aware agent: the mixin
:class:`DelayedImagination` of :class:`delayjax.dreamer.DelayedDreamer`.

From replayed posteriors the actor imagines ``imag_length`` steps. Each step's action joins
the action buffer, and the executed action's age follows the training belief's imagined laws
given the replay record's report: the ``expected`` transition over the ages, or the most likely
age. It relies on the agent's ``config``, ``rssm``, ``policy``, ``augment``, ``buffer_size``,
``action_size``, ``dmax_action``, ``model`` and ``training_belief``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from delayjax.dreamer.beliefs import age_window, expected_transition, take_age
from delayjax.dreamer.branches import swap_tree
from delayjax.dreamer.rssm import RSSMState

sg = jax.lax.stop_gradient


class DelayedImagination:
    """The imagination method of ``DelayedDreamer`` (module docstring)."""

    def imagine(self, params, starts, rest, key, delay):
        c, rssm, p, pmf = self.config, self.rssm, params["rssm"], delay
        H, dmax_a = c.imag_length, self.dmax_action
        n = starts.deter.shape[0]
        buffer = rest["action_buffer"].reshape(n, self.buffer_size, self.action_size)
        report = rest["prev_age"].reshape(n)  # e_{k-1}
        belief = self.training_belief.imagined
        laws = jnp.swapaxes(belief.laws(pmf, report, H, self.model), 0, 1)  # [H, n, d+1]

        def act(state: RSSMState, buf: jax.Array, noise: jax.Array) -> jax.Array:
            mean, std = self.policy(params, state, self.augment(buf))
            return sg(mean + std * noise)

        def step(carry, inputs):
            state, buf = carry
            law, act_noise, z_noise = inputs
            action = act(state, buf, act_noise)
            window = age_window(buf, action, dmax_a)
            if belief.tree:
                deter, prior = expected_transition(rssm, p, state, window, law)
                state = RSSMState(deter, rssm.sample_noise(prior, z_noise))
            else:
                a = take_age(window, jnp.argmax(law, -1))
                state, _ = rssm.img_step_noise(p, state, a, z_noise)
            new_buf = jnp.concatenate([buf, action[:, None]], 1)[:, 1:]
            return (state, new_buf), (state, action, buf)

        k_img, k_last = jax.random.split(key)  # all draws before the scan, the same bits
        keys = jax.vmap(jax.random.split)(jax.random.split(k_img, H))  # [H, 2]: act, step
        act_noise = jax.vmap(lambda k: jax.random.normal(k, (n, self.action_size)))(keys[:, 0])
        z_noise = rssm.step_noise(keys[:, 1], (n,))
        (last, last_buf), (states, actions, bufs) = jax.lax.scan(
            step, (starts, buffer), (laws, act_noise, z_noise)
        )
        traj = jax.tree.map(
            lambda s, x: jnp.concatenate([s[:, None], x], 1), starts, swap_tree(states)
        )
        last_action = act(last, last_buf, jax.random.normal(k_last, (n, self.action_size)))
        actions = jnp.concatenate([swap_tree(actions), last_action[:, None]], 1)
        bufs = jnp.concatenate([swap_tree(bufs), last_buf[:, None]], 1)  # [n, H + 1, N, A]
        return traj, actions, self.augment(bufs)


__all__ = ["DelayedImagination"]
