"""Acting on the delayed environment: the delay-aware agent's carry and its decision step.

:class:`DelayedActing` is the acting half of :class:`delayjax.dreamer.DelayedDreamer` (which
inherits it): from the newly held observation it runs the world model's filter (``filter``,
the one function of training and acting) over the steps since the last held one, then carries
the posterior to the present under the method's inference belief and lets the actor choose.
It relies on the agent's ``config``, ``rssm``, ``modules``, ``policy``, ``filter``,
``branch_step``/``prior_step``/``branch_merge``/``empty_branch``, ``merge_rule``, ``augment``,
the beliefs and the delay bounds.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from delayjax.delays.wrapper import AgentObservation
from delayjax.dreamer.beliefs import mean_step
from delayjax.dreamer.branches import StepInput, gumbel_noise, where
from delayjax.dreamer.rssm import RSSMState
from delayjax.expected import expected_latent


@struct.dataclass
class DelayedActState:
    """Per-environment acting carry (leaves ``[E, ...]``).

    Attributes:
      post: posterior latent at the held observation.
      held_at: int32, episode step of the held observation (``t - age``).
      report: int32, the executor report that came with it (``e_{held_at - 1}``).
      history: ``[E, N + 1, A]`` the last ``N + 1`` issued actions as the environment gets
        them (clipped to [-1, 1]), oldest first (zeros before the episode, as the wrapper's
        default action).
      time: int32, the episode step ``t`` of the last decision.
    """

    post: RSSMState
    held_at: jax.Array
    report: jax.Array
    history: jax.Array
    time: jax.Array


class DelayedActing:
    """The acting methods of ``DelayedDreamer`` (module docstring)."""

    def act_initial(self, num_envs: int) -> DelayedActState:
        zero = jnp.zeros((num_envs,), jnp.int32)
        return DelayedActState(
            post=self.rssm.initial(num_envs),
            held_at=zero,
            report=zero,
            history=jnp.zeros((num_envs, self.buffer_size + 1, self.action_size)),
            time=zero,
        )

    def _since(self, history: jax.Array, t: jax.Array, tau: jax.Array, n: int) -> jax.Array:
        """``[E, n, A]`` issued actions ``a_tau .. a_{tau+n-1}`` from the history at decision
        ``t`` (zeros past the newest)."""
        padded = jnp.concatenate([history, jnp.zeros_like(history[:, :1]).repeat(n, 1)], 1)
        start = tau - t + self.buffer_size + 1  # index of a_tau; >= 0 for tau >= t - N - 1
        return jax.vmap(lambda h, s: jax.lax.dynamic_slice_in_dim(h, s, n, 0))(padded, start)

    def _filter(self, p, carry, history, t, obs, token, first, key, pmf, true_ages=None):
        """The posterior at the newly held observation: :meth:`filter` from the last one over
        the ``gap`` steps since (the skipped observations unobserved), merged at the start.
        ``true_ages``: see :meth:`perceive`."""
        c, d, G = self.config, self.dmax_action, self.dmax_obs + 1
        E = first.shape[0]
        held = t - obs.age
        gap = jnp.where(first, 1, held - carry.held_at)
        i = jnp.arange(G)
        issued = self._since(history, t, carry.held_at - d, d + G)
        resets = first[:, None] & (i == 0)
        report = jnp.where(first, 0, carry.report)
        reports = jnp.where(i == 0, report[:, None], -1)
        observed = i[None] == gap[:, None] - 1
        post_in = self.rssm.posterior_input(p, token)  # once, before the steps that share it
        post_in = jnp.broadcast_to(post_in[:, None], (E, G, post_in.shape[-1]))
        inputs = StepInput(post_in, observed, gumbel_noise(key, E, G, (c.stoch, c.classes)))
        belief, ages = self.training_belief, None
        if true_ages is not None:
            ages = self._true_path(true_ages, t, carry.held_at, G)
        elif not belief.tree:  # the belief's path over exactly the gap's steps
            paths = jnp.stack(
                [
                    jnp.pad(belief.path(pmf, report, n, self.model), ((0, 0), (0, G - n)))
                    for n in range(1, G + 1)
                ],
                1,
            )  # [E, G (gap), G]
            ages = jnp.take_along_axis(paths, (jnp.clip(gap, 1, G) - 1)[:, None, None], 1)[:, 0]
            # the age of the newest step came with the observation
            ages = belief.reported(ages, obs.executed_age[:, None], observed)
        out = self.filter(p, carry.post, issued, inputs, resets, reports, pmf, ages)
        idx = jnp.maximum(gap - 1, 0)
        pick = lambda v: jnp.take_along_axis(v, idx.reshape((-1,) + (1,) * (v.ndim - 1)), 1)[:, 0]  # noqa: E731
        new = RSSMState(pick(out.deter), pick(out.stoch))
        post = jax.tree.map(lambda a, b: where(gap > 0, a, b), new, carry.post)
        return post, held

    def _true_path(self, true_ages, t, start, n) -> jax.Array:
        """``[E, n]`` ages of steps ``start .. start + n - 1`` from ``true_ages`` ``[E, G]``, the
        ages ``e_{t-G} .. e_{t-1}`` (``G = dmax_o + 1``; see :meth:`perceive`)."""
        G = self.dmax_obs + 1
        at = jnp.clip(start[:, None] + jnp.arange(n)[None] - (t[:, None] - G), 0, G - 1)
        return jnp.take_along_axis(true_ages.astype(jnp.int32), at, 1)

    def _current(self, p, post, history, t, held, age, report, key, pmf, true_ages=None,
                 laws=False):  # fmt: skip
        """The state the actor sees at step ``t`` from the posterior at ``held = t - age``."""
        H, d = self.dmax_obs, self.dmax_action
        if (not self.carries_to_present and true_ages is None) or H == 0:
            return post
        ages = None if true_ages is None else self._true_path(true_ages, t, held, H)
        issued = self._since(history, t, held - d, d + H)
        states = self.predict(p, post, issued, report, key, pmf, H, ages, laws)
        level = jnp.clip(age - 1, 0, H - 1)
        picked = jax.tree.map(
            lambda x: jnp.take_along_axis(x, level.reshape((-1,) + (1,) * (x.ndim - 1)), 1)[:, 0],
            states,
        )
        picked = RSSMState(
            picked.deter.astype(post.deter.dtype), picked.stoch.astype(post.stoch.dtype)
        )
        return jax.tree.map(lambda a, b: where(age > 0, a, b), picked, post)

    def predict(
        self, p, post, issued, report, key, pmf, horizon, ages=None, laws=False
    ) -> RSSMState:
        """The states ``[E, horizon]`` after each of ``horizon`` steps from ``post`` ``[E]`` under
        the method's inference belief: ``issued`` ``[E, dmax_a + horizon, A]`` (step ``i``
        executes ``issued[i + dmax_a - e_i]``), ``report`` ``[E]`` the age ``e_{-1}`` before the
        first step, ``p`` the RSSM's parameters.

        Path beliefs step one branch (``z`` sampled): ``dreamer``/``extended`` the issued
        actions (age 0), ``latent`` the most likely path, and ``ages`` ``[E, horizon]`` a given
        path (the ``executed`` upper bound); with ``laws``, ``z`` is carried as its law
        (the prior probabilities, ``mean_step``) instead. ``expected``: the expected latent
        (:meth:`_expected_now`; with ``laws``, ``z`` as the merged law whatever
        ``expected_state``)."""
        d, belief = self.dmax_action, self.inference_belief
        if ages is None and belief.tree:
            return self._expected_now(p, post, issued, report, key, pmf, horizon, laws)
        if ages is None:
            ages = belief.path(pmf, report, horizon, self.model)

        # step i executes issued[i + d - e_i]
        at = jnp.arange(horizon)[None] + d - ages.astype(jnp.int32)
        actions = jnp.take_along_axis(issued, at[..., None], 1)
        return self.rollout(p, post, actions, key, laws)

    def _expected_now(
        self, p, post, issued, report, key, pmf, horizon=None, laws=False
    ) -> RSSMState:
        """The expected latent ``[E, H]`` after each of ``H`` steps (default ``dmax_o``) from
        the held posterior (paper Sec. 4.2): ``z`` the merged law (``mean``, or ``laws``) or
        its one-hot sample with straight-through gradients (``sample``)."""
        H = self.dmax_obs if horizon is None else horizon
        start = RSSMState(post.deter, post.stoch.astype(jnp.float32))
        kw = dict(horizon=H, K=self.K, model=self.model, init_age=report, for_gradients=False)
        kw.update(adapt=self.merge_rule)
        if laws or self.expected_state == "mean":
            states, _, _ = expected_latent(mean_step(self.rssm, p), start, issued, pmf, **kw)
            return states

        # Unobserved filter steps imagined with the prior: the GRU and the actor see the sample
        # of the merged law, which the merge draws with the step's noise.
        E, c = start.deter.shape[0], self.config
        unobserved = StepInput(
            jnp.zeros((E, H, 0)),
            jnp.zeros((E, H), bool),
            gumbel_noise(key, E, H, (c.stoch, c.classes)),
        )
        states, _, _ = expected_latent(
            self.prior_step(p), self.empty_branch(start), issued, pmf,
            merge=self.branch_merge, inputs=unobserved, **kw,
        )  # fmt: skip
        return RSSMState(states.deter, states.stoch)

    def perceive(
        self,
        params: dict,
        carry: DelayedActState,
        obs: AgentObservation,
        is_first: jax.Array,
        key: jax.Array,
        delay: jax.Array,
        true_ages: jax.Array | None = None,
        laws: bool = False,
    ) -> tuple[RSSMState, DelayedActState]:
        """The agent's belief about the present step ``t`` of ``E`` delayed environments, from
        what it knows at decision time (``obs`` the wrapper's ``AgentObservation`` ``[E]``,
        ``is_first`` bool ``[E]``, ``delay`` the action-delay pmf): the posterior at the newly
        held observation carried to ``t`` by the method's inference belief.

        ``true_ages``: int ``[E, dmax_o + 1]``, the true executed ages ``e_{t-1-dmax_o} ..
        e_{t-1}`` (ground truth, for the ``executed`` upper bound of ``experiments.fidelity``):
        the filter and the step to the present then follow the true execution path.
        ``laws``: ``z`` is carried to the present as its law, not a sample (see
        :meth:`predict`; without it ``expected`` follows ``expected_state``).

        Returns ``(state at t [E], carry)``; the carry's action history does not yet hold
        ``a_t`` (:meth:`act` appends it, :meth:`issue` for a given action).
        """
        p = params["rssm"]
        k_filter, k_now, _ = jax.random.split(key, 3)  # the third is act's
        t = jnp.where(is_first, 0, carry.time + 1)
        history = jnp.where(is_first[:, None, None], 0.0, carry.history)
        token = self.modules["enc"].apply(params["enc"], obs.latest)
        post, held = self._filter(
            p, carry, history, t, obs, token, is_first, k_filter, delay, true_ages
        )
        state = self._current(
            p, post, history, t, held, obs.age, obs.executed_age, k_now, delay, true_ages, laws
        )
        new = DelayedActState(
            post=post, held_at=held, report=obs.executed_age.astype(jnp.int32),
            history=history, time=t,
        )  # fmt: skip
        return state, new

    @staticmethod
    def issue(carry: DelayedActState, action: jax.Array) -> DelayedActState:
        """The carry after issuing ``action`` ``[E, A]`` (clipped to [-1, 1], as the environment
        gets it) from the carry of :meth:`perceive`."""
        history = jnp.concatenate([carry.history[:, 1:], jnp.clip(action, -1, 1)[:, None]], 1)
        return carry.replace(history=history)

    def act(
        self,
        params: dict,
        carry: DelayedActState,
        obs: AgentObservation,
        is_first: jax.Array,
        key: jax.Array,
        explore: bool = True,
        delay: jax.Array | None = None,
    ) -> tuple[jax.Array, DelayedActState]:
        """One decision for ``E`` delayed environments: ``obs`` is the wrapper's
        ``AgentObservation`` ``[E]``, ``is_first`` bool ``[E]``, ``delay`` the action-delay pmf.

        Returns ``(action [E, A], carry)``.
        """
        if delay is None:
            raise ValueError("DelayedDreamer.act needs delay=the action-delay pmf")
        state, carry = self.perceive(params, carry, obs, is_first, key, delay)
        k_act = jax.random.split(key, 3)[2]
        mean, std = self.policy(params, state, self.augment(carry.history[:, 1:]))
        action = mean + std * jax.random.normal(k_act, mean.shape) if explore else mean
        return action, self.issue(carry, action)


__all__ = ["DelayedActState", "DelayedActing"]
