"""Delay-aware DreamerV3 (paper Sec. 4 and 5.1): the model-based methods on delayed tasks.

All methods train on the relabelled undelayed stream of ``delays.DelayedEnv`` (observation
delays removed, Sec. 4.2) and differ in what they assume about the executed action
(:mod:`delayjax.dreamer.beliefs`) and in the state the actor sees:

============ ======================= ========================== ============================
method       world model (training)  inference state            actor/critic input
============ ======================= ========================== ============================
``dreamer``  ``issued``              posterior of the held obs  features
``extended`` ``issued``              posterior of the held obs  features + last N actions
``latent``   ``mode``                imagined along the most    features
                                     likely path to step t
``expected`` ``expected``, K-step    expected latent to step t  features + last N actions
             expected KL prior
============ ======================= ========================== ============================

``N = dmax_o + dmax_a``. ``train_actions`` overrides the training belief (``executed``: the
reported ages, the paper-ablation "expectation only at inference"). Imagination for the actor
follows the same belief (``executed`` imagines with ``expected``: no hindsight there), with
the issued actions of the imagined steps pushed through the action buffer.

The ``expected`` prior (Sec. 4.4): the window is cut into blocks of ``K`` steps; from the
posterior at a block's start the branch tree over executed ages is expanded with
:func:`delayjax.expected_latent` (model ``paper``, ``exact`` or ``collapsed``, started from the
executor's report), and the merged state of each level — ``h̄ = Σ p(τ) h_τ`` and
``z̄ = Σ p(τ) p(z | h_τ)``, Eq. 2 applied to both parts — gives the prior of that step. A step
whose block crosses an episode start uses the one-step prior instead. With ``K = 1`` the prior is
the one-step mixture the filter computes anyway.

Replay records add to DreamerV3's: ``valid`` (a real record), ``executed_age`` (``e_k``, the
executor's report for step ``k``), ``prev_age`` (``e_{k-1}``, the report that came with
``o_k``) and ``action_buffer`` (the ``N`` actions issued before ``a_k``).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from delayjax.delays import execution
from delayjax.delays import stats as delay_stats
from delayjax.delays.distributions import validate_pmf
from delayjax.delays.wrapper import AgentObservation, StepRecord
from delayjax.dreamer.agent import Dreamer, TrainState
from delayjax.dreamer.beliefs import (
    BELIEFS,
    age_window,
    expected_transition,
    law_table,
    mean_step,
    most_likely_paths,
    take_age,
)
from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.rssm import RSSMState, _mask, _swap
from delayjax.expected import (
    EXPECTED_MODELS,
    _block_levels,
    _collapsed_pairs,
    branch_probabilities,
    expected_latent,
    expected_latent_plan,
)

sg = jax.lax.stop_gradient

METHODS = ("dreamer", "extended", "latent", "expected")
TRAIN_BELIEF = dict(dreamer="issued", extended="issued", latent="mode", expected="expected")
INFER_BELIEF = dict(dreamer="posterior", extended="posterior", latent="mode", expected="expected")
DELAY_RECORD_KEYS = ("valid", "executed_age", "prev_age", "action_buffer")
#: KL prior of ``expected`` (Sec. 4.4): ``closed_loop`` (every branch also observes each step),
#: ``open_loop`` (branches imagine from the block-start posterior; ``z̄`` the prior mixture) and
#: ``open_loop_eq3`` (the same with ``z̄ = p(z | h̄)``, Eq. 3).
PRIORS = ("closed_loop", "open_loop", "open_loop_eq3")
#: ``z`` of the expected latent the actor sees at inference: the merged law (``mean``) or a
#: one-hot sample of it with straight-through gradients (``sample``).
EXPECTED_STATES = ("mean", "sample")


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


@dataclass(frozen=True)
class DelayedDreamer(Dreamer):
    """DreamerV3 for random observation delays ``0..dmax_obs`` and action delays
    ``0..dmax_action`` (see the module docstring for the methods).

    Attributes:
      method: ``dreamer``, ``extended``, ``latent`` or ``expected``.
      K: merge period of the expected latent (training prior and inference).
      model: execution model of ``expected``: ``paper``, ``exact`` or ``collapsed``.
      train_actions: belief of the world model in training; ``None``: the method's.
      true_pmf: the action-delay pmf to use instead of the online estimate (Eq. 9), or ``None``.
      stats_prior: Dirichlet concentration of the online estimate (per executed age).
      pred_steps: horizon of the d-step prediction-error diagnostic.
      prior: KL prior of ``expected`` in training, one of ``PRIORS``.
      expected_state: ``z`` of the expected latent at inference, one of ``EXPECTED_STATES``.
    """

    method: str = "expected"
    dmax_obs: int = 0
    dmax_action: int = 0
    K: int = 4
    model: str = "exact"
    train_actions: str | None = None
    true_pmf: tuple[float, ...] | None = None
    stats_prior: float = 1.0
    pred_steps: int = 8
    prior: str = "closed_loop"
    expected_state: str = "mean"

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.method not in METHODS:
            raise ValueError(
                f"unknown method {self.method!r}; valid choices: {', '.join(METHODS)} "
                "(oracle is delayjax.dreamer.Dreamer on the undelayed task)"
            )
        for name in ("dmax_obs", "dmax_action"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 0:
                raise ValueError(f"{name} must be a non-negative int, got {v!r}")
        for name in ("K", "pred_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive int, got {v!r}")
        if self.model not in EXPECTED_MODELS:
            raise ValueError(
                f"unknown execution model {self.model!r}; valid choices: "
                f"{', '.join(EXPECTED_MODELS)}"
            )
        if self.train_actions is not None and self.train_actions not in BELIEFS:
            raise ValueError(
                f"unknown train_actions {self.train_actions!r}; valid choices: {', '.join(BELIEFS)}"
            )
        if self.true_pmf is not None:
            pmf = tuple(float(p) for p in validate_pmf(self.true_pmf, self.dmax_action))
            object.__setattr__(self, "true_pmf", pmf)
        for name, valid in (("prior", PRIORS), ("expected_state", EXPECTED_STATES)):
            if getattr(self, name) not in valid:
                raise ValueError(
                    f"unknown {name} {getattr(self, name)!r}; valid choices: {', '.join(valid)}"
                )
        if self.stats_prior < 0:
            raise ValueError(f"stats_prior must be >= 0, got {self.stats_prior}")
        # Fail now, not deep inside jit, on a tree that cannot be planned.
        if self.method == "expected" and self.dmax_obs > 0:
            expected_latent_plan(
                self.dmax_action, horizon=self.dmax_obs, K=self.K, model=self.model
            )
        if self.belief == "expected" and self.K > 1:
            expected_latent_plan(self.dmax_action, horizon=self.K, K=self.K, model=self.model)

    # -- sizes and choices --------------------------------------------------------------------

    @property
    def buffer_size(self) -> int:
        """``N = dmax_o + dmax_a``: issued actions in the agent's buffer."""
        return self.dmax_obs + self.dmax_action

    @property
    def belief(self) -> str:
        """The world model's execution belief in training."""
        return self.train_actions or TRAIN_BELIEF[self.method]

    @property
    def imagine_belief(self) -> str:
        return "expected" if self.belief == "executed" else self.belief

    @property
    def augmented(self) -> bool:
        return self.method in ("extended", "expected")

    @property
    def aug_size(self) -> int:
        return self.buffer_size * self.action_size if self.augmented else 0

    def _aug(self, buffer: jax.Array) -> jax.Array | None:
        """``[..., N, A]`` buffer to the flat actor/critic extra input, if augmented."""
        if not self.augmented:
            return None
        return buffer.reshape((*buffer.shape[:-2], self.aug_size))

    # -- delay statistics (paper Eq. 9) -------------------------------------------------------

    def init(self, key: jax.Array) -> TrainState:
        state = super().init(key)
        return state.replace(delay=delay_stats.init(self.dmax_action, prior=self.stats_prior))

    def delay_input(self, state: TrainState) -> jax.Array:
        """The action-delay pmf ``[dmax_a + 1]`` the agent uses: true or estimated online."""
        if self.true_pmf is not None:
            return jnp.asarray(self.true_pmf, jnp.float32)
        return delay_stats.delay_pmf_from_ages(delay_stats.pmf(state.delay))

    def count_delays(self, state: TrainState, record: StepRecord) -> TrainState:
        """Adds the executed ages of released records ``[E]`` to the online statistics.

        Ages from step ``dmax_a`` on follow the stationary law that ``delay_pmf_from_ages``
        inverts; the drain after an episode's end is skipped.
        """
        use = record.valid & ~record.last & (record.step >= self.dmax_action)
        hist = delay_stats.histogram(record.executed_age, self.dmax_action, use)
        return state.replace(delay=delay_stats.update(state.delay, hist))

    # -- replay records -----------------------------------------------------------------------

    def example_record(self) -> dict:
        S = jax.ShapeDtypeStruct
        return dict(
            super().example_record(),
            valid=S((), jnp.bool_),
            executed_age=S((), jnp.int32),
            prev_age=S((), jnp.int32),
            action_buffer=S((self.buffer_size, self.action_size), jnp.float32),
        )

    def stream_record(self, record: StepRecord) -> dict:
        """A replay record per environment from the wrapper's released records ``[E]``.

        The latent starts at zeros; training writes the posteriors back (replay context).
        """
        c = self.config
        n = record.reward.shape[0]
        return dict(
            obs=record.obs,
            action=record.action.astype(jnp.float32),
            reward=record.reward.astype(jnp.float32),
            is_first=record.first,
            is_last=record.last,
            is_terminal=record.terminal,
            deter=jnp.zeros((n, c.deter), c.compute_dtype),
            stoch=jnp.zeros((n, c.stoch), jnp.uint8),
            valid=record.valid,
            executed_age=record.executed_age.astype(jnp.int32),
            prev_age=record.prev_executed_age.astype(jnp.int32),
            action_buffer=record.action_buffer.astype(jnp.float32),
        )

    def step_mask(self, rest: dict) -> jax.Array:
        return rest["valid"].astype(jnp.float32)

    def replay_aug(self, rest: dict) -> jax.Array | None:
        return self._aug(rest["action_buffer"])

    # -- the world model's filter -------------------------------------------------------------

    def _path_ages(self, belief: str, pmf, report, executed) -> jax.Array:
        if belief == "issued":
            return jnp.zeros_like(report)
        if belief == "executed":
            return executed
        return most_likely_paths(pmf, report.reshape(-1), 1, self.model).reshape(report.shape)

    def observe(self, params, start, tokens, batch, key, delay):
        """The filter over steps ``1..T`` under the training belief (see the module docstring)."""
        c, rssm, p = self.config, self.rssm, params["rssm"]
        belief, pmf = self.belief, delay
        if belief == "issued":
            return super().observe(params, start, tokens, batch, key, delay)
        if belief in ("mode", "executed"):
            windows = age_window(
                batch["action_buffer"][:, :-1], batch["action"][:, :-1], self.dmax_action
            )
            reports = batch["prev_age"][:, :-1]  # e_{k-2}: known with o_{k-1}
            is_first = batch["is_first"][:, 1:]
            ages = self._path_ages(belief, pmf, reports, batch["executed_age"][:, :-1])
            actions = take_age(windows, ages)
            _, post, logits = rssm.observe(p, start, tokens, actions, is_first, key)
            prior = unimix(rssm.prior(p, post.deter), c.unimix)
            return post, unimix(logits, c.unimix), prior

        return self._tree_filter(p, start, tokens, batch, key, pmf)

    def _tree_filter(self, p, start, tokens, batch, key, pmf):
        """The ``expected`` filter: branches over executed ages, merged every ``K`` steps.

        From the merged state at a block start (window index ``j``, executor report
        ``e_{j-1}``) every branch ``τ`` of the block's tree steps with its own action and
        observes ``o_k`` itself (``q(z | h_τ, o_k)``); each step's output is the branch-weighted
        state: ``h̄``, the prior mixture ``Σ p(τ) p(z | h_τ)`` (the KL prior) and the posterior
        mixture, from which ``z`` is sampled. The last step's output starts the next block.
        ``collapsed`` merges the branches of equal age every step inside a block.
        """
        d, N, K = self.dmax_action, self.buffer_size, self.K
        B, T = tokens.shape[:2]
        nb = math.ceil(T / K)
        extra = nb * K - T

        def pad(x):  # [B, T, ...] -> [nb, B, K, ...] with zeros after step T
            x = jnp.concatenate([x, jnp.zeros((B, extra, *x.shape[2:]), x.dtype)], 1)
            return jnp.swapaxes(x.reshape(B, nb, K, *x.shape[2:]), 0, 1)

        j = np.arange(nb) * K
        act = batch["action"]
        act = jnp.concatenate([act, jnp.zeros((B, extra, act.shape[-1]), act.dtype)], 1)
        later = act[:, j[:, None] + np.arange(K)]  # [B, nb, K, A]: a_j .. a_{j+K-1}
        before = batch["action_buffer"][:, j, N - d :]  # a_{j-d} .. a_{j-1}
        issued = jnp.swapaxes(jnp.concatenate([before, later], 2), 0, 1)  # [nb, B, d+K, A]
        init_age = jnp.swapaxes(batch["prev_age"][:, j], 0, 1)  # [nb, B]
        keys = jax.random.split(key, T)  # the plain filter's keys, step by step
        if extra:
            keys = jnp.concatenate([keys, jax.random.split(jax.random.fold_in(key, 1), extra)])
        keys = keys.reshape(nb, K, *keys.shape[1:])
        xs = (pad(tokens), pad(batch["is_first"][:, 1:]), issued, init_age, keys)
        block = self._collapsed_block if self.model == "collapsed" else self._tree_block
        _, (post, post_probs, prior) = jax.lax.scan(functools.partial(block, p, pmf), start, xs)

        def unpad(x):  # [nb, K, B, ...] -> [B, T, ...]
            x = jnp.moveaxis(x, 2, 0).reshape(B, nb * K, *x.shape[3:])
            return x[:, :T]

        return jax.tree.map(unpad, post), unpad(post_probs), unpad(prior)

    def _branch_step(self, p, parents: RSSMState, actions, token, reset, key):
        """Branches ``[n, B]`` take one observed step; returns their states and the per-branch
        posterior and prior probabilities ``[n, B, stoch, classes]``."""
        rssm, mix = self.rssm, self.config.unimix
        parents, actions = _mask((parents, actions), ~reset[None])
        deter = rssm.core(p, parents.deter, parents.stoch, actions)
        prior = unimix(rssm.prior(p, deter), mix)
        token = jnp.broadcast_to(token, (*deter.shape[:-1], token.shape[-1]))
        post = unimix(rssm.posterior(p, deter, token), mix)
        return RSSMState(deter, rssm.sample_probs(post, key, shared=1)), post, prior

    def _merged(self, branches: RSSMState, post, prior, w, key):
        """Branch-weighted output of a step; ``w`` ``[B, n]`` sums to one over ``n``."""
        wt = w.T.astype(jnp.float32)  # [n, B]
        deter = jnp.einsum("nb,nbd->bd", wt, branches.deter.astype(jnp.float32))
        post_m = jnp.einsum("nb,nbsc->bsc", wt, post)
        prior_m = jnp.einsum("nb,nbsc->bsc", wt, prior)
        z = self.rssm.sample_probs(post_m, key)  # the branches' noise: one branch = its own z
        return RSSMState(deter.astype(branches.deter.dtype), z), post_m, prior_m

    def _tree_block(self, p, pmf, start: RSSMState, xs):
        """One block of the ``paper``/``exact`` tree (``K`` levels, unrolled)."""
        tokens, first, issued, init_age, keys = xs
        d, K = self.dmax_action, self.K
        plan = expected_latent_plan(d, horizon=K, K=K, model=self.model)
        probs = jax.vmap(lambda r: branch_probabilities(pmf, plan, r))(init_age)  # K x [B, n]
        frontier = jax.tree.map(lambda x: x[None], start)
        outs = []
        for level, info in enumerate(_block_levels(self.model, d, K)):
            idx = np.maximum(info.parent, 0)
            parents = jax.tree.map(lambda x, i=idx: x[i], frontier)
            acts = jnp.moveaxis(issued[:, level + d - info.ages], 1, 0)  # [n, B, A]
            frontier, post, prior = self._branch_step(
                p, parents, acts, tokens[:, level], first[:, level], keys[level]
            )
            outs.append(self._merged(frontier, post, prior, probs[level], keys[level]))
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *outs)  # [K, B, ...]
        return outs[-1][0], stacked

    def _collapsed_block(self, p, pmf, start: RSSMState, xs):
        """One block of ``collapsed``: a branch per current age, merged by age every step."""
        tokens, first, issued, init_age, keys = xs
        d, K = self.dmax_action, self.K
        ages = np.arange(d + 1)
        trans = execution.executed_age_transition(pmf)
        q = jax.nn.one_hot(init_age, d + 1) @ trans  # [B, d+1] law of the first step's age
        acts = jnp.moveaxis(issued[:, d - ages], 1, 0)  # [d+1, B, A]
        branches, post, prior = self._branch_step(
            p,
            jax.tree.map(lambda x: jnp.broadcast_to(x[None], (d + 1, *x.shape)), start),
            acts,
            tokens[:, 0],
            first[:, 0],
            keys[0],
        )
        outs = [self._merged(branches, post, prior, q, keys[0])]
        src, dst = _collapsed_pairs(d)
        onto = jnp.asarray(dst[None, :] == ages[:, None], jnp.float32)  # [d+1, pairs]
        for level in range(1, K):
            w = q[:, src] * trans[src, dst]  # [B, pairs] joint P(e_prev = a, e = b)
            q = w @ onto.T  # [B, d+1]
            parents = jax.tree.map(lambda x: x[src], branches)
            acts = jnp.moveaxis(issued[:, level + d - dst], 1, 0)  # [pairs, B, A]
            cand, cpost, cprior = self._branch_step(
                p, parents, acts, tokens[:, level], first[:, level], keys[level]
            )
            cond = w[:, None, :] * onto[None]  # [B, d+1, pairs]
            mass = cond.sum(-1, keepdims=True)
            uniform = onto / onto.sum(-1, keepdims=True)
            cond = jnp.where(mass > 0, cond / jnp.where(mass > 0, mass, 1.0), uniform[None])
            per_age = [
                self._merged(cand, cpost, cprior, cond[:, b], keys[level]) for b in range(d + 1)
            ]
            branches = jax.tree.map(lambda *x: jnp.stack(x), *[a[0] for a in per_age])
            post = jnp.stack([a[1] for a in per_age])
            prior = jnp.stack([a[2] for a in per_age])
            outs.append(self._merged(branches, post, prior, q, keys[level]))
        stacked = jax.tree.map(lambda *x: jnp.stack(x), *outs)
        return outs[-1][0], stacked

    # -- imagination for the actor-critic -----------------------------------------------------

    def imagine(self, params, starts, rest, key, delay):
        c, rssm, p, pmf = self.config, self.rssm, params["rssm"], delay
        H, dmax_a = c.imag_length, self.dmax_action
        n = starts.deter.shape[0]
        buffer = rest["action_buffer"].reshape(n, self.buffer_size, self.action_size)
        report = rest["prev_age"].reshape(n)  # e_{k-1}
        belief = self.imagine_belief
        if belief == "expected":
            laws = jnp.swapaxes(law_table(pmf, report, H, self.model), 0, 1)  # [H, n, d+1]
        elif belief == "mode":
            paths = most_likely_paths(pmf, report, H, self.model)
            laws = jax.nn.one_hot(paths.T, dmax_a + 1)
        else:
            laws = jnp.broadcast_to(jax.nn.one_hot(0, dmax_a + 1), (H, n, dmax_a + 1))

        def act(state: RSSMState, buf: jax.Array, k: jax.Array) -> jax.Array:
            mean, std = self.policy(params, state, self._aug(buf))
            return sg(mean + std * jax.random.normal(k, mean.shape))

        def step(carry, inputs):
            state, buf = carry
            law, k = inputs
            k_act, k_step = jax.random.split(k)
            action = act(state, buf, k_act)
            window = age_window(buf, action, dmax_a)
            if belief == "expected":
                deter, prior = expected_transition(rssm, p, state, window, law)
                state = RSSMState(deter, rssm.sample_probs(prior, k_step))
            else:
                state, _ = rssm.img_step(p, state, take_age(window, jnp.argmax(law, -1)), k_step)
            new_buf = jnp.concatenate([buf, action[:, None]], 1)[:, 1:]
            return (state, new_buf), (state, action, buf)

        k_img, k_last = jax.random.split(key)
        keys = jax.random.split(k_img, H)
        (last, last_buf), (states, actions, bufs) = jax.lax.scan(
            step, (starts, buffer), (laws, keys)
        )
        traj = jax.tree.map(lambda s, x: jnp.concatenate([s[:, None], x], 1), starts, _swap(states))
        actions = jnp.concatenate([_swap(actions), act(last, last_buf, k_last)[:, None]], 1)
        bufs = jnp.concatenate([_swap(bufs), last_buf[:, None]], 1)  # [n, H + 1, N, A]
        return traj, actions, self._aug(bufs)

    # -- acting on the delayed environment ----------------------------------------------------

    def act_initial(self, num_envs: int) -> DelayedActState:
        zero = jnp.zeros((num_envs,), jnp.int32)
        return DelayedActState(
            post=self.rssm.initial(num_envs),
            held_at=zero,
            report=zero,
            history=jnp.zeros((num_envs, self.buffer_size + 1, self.action_size)),
            time=zero,
        )

    def _history_window(self, history: jax.Array, t: jax.Array, tau: jax.Array) -> jax.Array:
        """Age window ``[E, dmax_a + 1, A]`` of step ``tau`` from the history at decision ``t``."""
        d, n = self.dmax_action, self.buffer_size
        start = tau - d - t + n + 1  # index of a_{tau - dmax_a}; >= 0 for tau >= t - dmax_o - 1
        return jax.vmap(lambda h, s: jax.lax.dynamic_slice_in_dim(h, s, d + 1, 0))(history, start)

    def _filter(self, p, carry, history, t, obs, token, first, key, pmf):
        """Posterior at the newly held observation (prior steps across skipped ones)."""
        rssm, mix = self.rssm, self.config.unimix
        G = self.dmax_obs + 1
        belief = self.belief
        held = t - obs.age
        gap = jnp.where(first, 1, held - carry.held_at)
        prev = _mask(carry.post, ~first)
        report = jnp.where(first, 0, carry.report)
        if belief in ("expected", "executed"):
            laws = law_table(pmf, report, G, self.model)  # [E, G, d+1]
        if belief == "mode":
            paths = most_likely_paths(pmf, report, G, self.model)
        keys = jax.random.split(key, G)

        def step(state: RSSMState, i):
            active, final = i <= gap, i == gap
            tau = carry.held_at + i - 1
            window = _mask(self._history_window(history, t, tau), ~first)
            if belief in ("expected", "executed"):
                law = laws[:, i - 1]
                if belief == "executed":
                    age = jax.nn.one_hot(obs.executed_age, law.shape[-1])
                    law = jnp.where(final[:, None], age, law)
                deter, prior = expected_transition(rssm, p, state, window, law)
            else:
                ages = jnp.zeros_like(report) if belief == "issued" else paths[:, i - 1]
                deter = rssm.core(p, state.deter, state.stoch, take_age(window, ages))
                prior = unimix(rssm.prior(p, deter), mix)
            k_prior, k_post = jax.random.split(keys[i - 1])
            logits = rssm.posterior(p, deter, token)
            z = jnp.where(
                final[:, None, None],
                rssm.sample(logits, k_post),
                rssm.sample_probs(prior, k_prior),
            )
            new = RSSMState(deter, z)
            return jax.tree.map(lambda a, b: _where(active, a, b), new, state), None

        post, _ = jax.lax.scan(step, prev, jnp.arange(1, G + 1))
        return post, held

    def _current(self, p, post, history, t, held, age, report, key, pmf):
        """The state the actor sees at step ``t`` from the posterior at ``held = t - age``."""
        how, H = INFER_BELIEF[self.method], self.dmax_obs
        if how == "posterior" or H == 0:
            return post
        d = self.dmax_action
        if how == "mode":
            paths = most_likely_paths(pmf, report, H, self.model)

            def step(state, inputs):
                i, k = inputs
                window = self._history_window(history, t, held + i)
                state, _ = self.rssm.img_step(p, state, take_age(window, paths[:, i]), k)
                return state, state

            _, states = jax.lax.scan(step, post, (jnp.arange(H), jax.random.split(key, H)))
            states = _swap(states)  # [E, H]
        else:
            padded = jnp.concatenate([history, jnp.zeros_like(history[:, :H])], 1)
            first = self.buffer_size + 1 - age - d  # index of a_{held - dmax_a}
            issued = jax.vmap(lambda h, s: jax.lax.dynamic_slice_in_dim(h, s, d + H, 0))(
                padded, first
            )
            start = RSSMState(post.deter, post.stoch.astype(jnp.float32))
            states, _, _ = expected_latent(
                mean_step(self.rssm, p),
                start,
                issued,
                pmf,
                horizon=H,
                K=self.K,
                model=self.model,
                init_age=report,
                for_gradients=False,
            )
        level = jnp.clip(age - 1, 0, H - 1)
        picked = jax.tree.map(
            lambda x: jnp.take_along_axis(x, level.reshape((-1,) + (1,) * (x.ndim - 1)), 1)[:, 0],
            states,
        )
        picked = RSSMState(
            picked.deter.astype(post.deter.dtype), picked.stoch.astype(post.stoch.dtype)
        )
        return jax.tree.map(lambda a, b: _where(age > 0, a, b), picked, post)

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
        p = params["rssm"]
        k_filter, k_now, k_act = jax.random.split(key, 3)
        t = jnp.where(is_first, 0, carry.time + 1)
        history = jnp.where(is_first[:, None, None], 0.0, carry.history)
        token = self.modules["enc"].apply(params["enc"], obs.latest)
        post, held = self._filter(p, carry, history, t, obs, token, is_first, k_filter, delay)
        state = self._current(p, post, history, t, held, obs.age, obs.executed_age, k_now, delay)
        mean, std = self.policy(params, state, self._aug(history[:, 1:]))
        action = mean + std * jax.random.normal(k_act, mean.shape) if explore else mean
        new = DelayedActState(
            post=post,
            held_at=held,
            report=obs.executed_age.astype(jnp.int32),
            history=jnp.concatenate([history[:, 1:], jnp.clip(action, -1, 1)[:, None]], 1),
            time=t,
        )
        return action, new


def _where(cond: jax.Array, a: jax.Array, b: jax.Array) -> jax.Array:
    c = cond.reshape(cond.shape + (1,) * (a.ndim - cond.ndim))
    return jnp.where(c, a, b)


__all__ = [
    "DELAY_RECORD_KEYS",
    "EXPECTED_STATES",
    "INFER_BELIEF",
    "METHODS",
    "PRIORS",
    "TRAIN_BELIEF",
    "DelayedActState",
    "DelayedDreamer",
]
