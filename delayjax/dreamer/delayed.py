"""Delay-aware DreamerV3 (paper Sec. 4 and 5.1): the model-based methods on delayed tasks.

All methods train on the relabelled undelayed stream of ``delays.DelayedEnv`` (observation
delays removed, Sec. 4.2) and differ in what they assume about the executed action
(:mod:`delayjax.dreamer.beliefs`) and in the state the actor sees: the agent's
``train_belief``, ``infer_belief`` and ``augmented``, which :mod:`delayjax.methods` sets for each
method (``methods.get(name).delay_aware_fields``):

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

``N = dmax_o + dmax_a``. Other training beliefs make the ablations (``executed``: the
reported ages, the paper-ablation "expectation only at inference"). Imagination for the actor
follows the same belief (``executed`` imagines with ``expected``: no hindsight there), with
the issued actions of the imagined steps pushed through the action buffer.

The world model's filter (:meth:`DelayedDreamer.filter`) is one function for training and
acting. Path beliefs step one branch with the chosen age's action. ``expected`` expands the
branch tree over executed ages with :func:`delayjax.expected_latent` (model ``paper``, ``exact``
or ``collapsed``; blocks of ``K`` steps, each block's age law started from the executor's report
at its first step): every branch ``τ`` steps with its own action and observes ``o_k``; a step's
output is the branch-weighted state ``h̄``, the posterior and prior mixtures, and ``z`` sampled
from the posterior mixture with the branches' shared noise. The KL prior (``prior``):

* ``closed_loop`` (this project's): the prior mixture ``Σ p(τ) p(z | h_τ)`` of that tree, whose
  branches also observed the block's earlier steps.
* ``open_loop`` (the paper's Sec. 4.4 as written): the posterior chain is the ``K = 1`` filter;
  from its state before each block the branches imagine with the prior for ``K`` steps
  (Eq. 5-6) and each level's mixture is the prior; ``open_loop_eq3`` takes ``p(z | h̄)``
  (Eq. 3) instead. With ``K = 1`` both readings are the closed-loop one.

An episode start (``is_first``) restarts the tree: the branches start from the zero state, the
actions issued before the start are the default zeros, the age law restarts from the start
(``e_{-1} = 0``), and the blocks are aligned so that one begins at the window's first start, so
that from it on the filter is that of a window beginning there. Acting runs the same filter from
the last held observation's posterior over the steps to the new one (the skipped observations
unobserved): with one new observation per decision and ``K = 1`` it is the training filter
step for step; with ``K > 1`` acting merges at every held observation. The actor then sees the
expected latent from the held posterior to the present (``expected_state``: ``z`` as the merged
law, ``mean``, or a one-hot sample of it, ``sample``).

Replay records add to DreamerV3's: ``valid`` (a real record), ``executed_age`` (``e_k``, the
executor's report for step ``k``), ``prev_age`` (``e_{k-1}``, the report that came with
``o_k``) and ``action_buffer`` (the ``N`` actions issued before ``a_k``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import jax
import jax.numpy as jnp

from delayjax._checks import boolean, nonnegative_int, positive_int
from delayjax.delays import stats as delay_stats
from delayjax.delays.distributions import validate_pmf
from delayjax.delays.wrapper import StepRecord
from delayjax.dreamer.agent import Dreamer, TrainState
from delayjax.dreamer.beliefs import BELIEF, Issued
from delayjax.dreamer.branches import (
    Branch,
    OpenInput,
    StepInput,
    expand,
    gumbel_noise,
    path_actions,
    stream_fields,
    swap_tree,
)
from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.collect import DelayedStream
from delayjax.dreamer.delayed_act import DelayedActing, DelayedActState
from delayjax.dreamer.delayed_imagine import DelayedImagination
from delayjax.dreamer.rssm import RSSMState
from delayjax.expected import (
    EXPECTED_MODELS,
    Merged,
    expected_latent,
    expected_latent_plan,
    spread_below,
)
from delayjax.options import (
    BELIEFS,
    EXPECTED_STATES,
    INFERENCE_BELIEFS,
    PRIORS,
    check_choice,
)

sg = jax.lax.stop_gradient

DELAY_RECORD_KEYS = ("valid", "executed_age", "prev_age", "action_buffer")
ESTIMATE_FLOOR = 1e-6  # share of the uniform law in the estimated delay pmf (delay_input)


@dataclass(frozen=True)
class DelayedDreamer(DelayedActing, DelayedImagination, Dreamer):
    """DreamerV3 for random observation delays ``0..dmax_obs`` and action delays
    ``0..dmax_action`` (see the module docstring for the methods; the defaults are
    ``expected``'s).

    Attributes:
      train_belief: the world model's execution belief in training (``options.BELIEFS``).
      infer_belief: the belief that carries the held posterior to the present for the actor
        (``options.INFERENCE_BELIEFS``); ``None``: the actor sees the held posterior.
      augmented: the actor and critic also see the last ``dmax_o + dmax_a`` issued actions.
      K: merge period of the expected latent (training prior and inference).
      model: execution model of the branch tree: ``paper``, ``exact`` or ``collapsed``.
      true_pmf: the action-delay pmf to use instead of the online estimate (Eq. 9), or ``None``.
      stats_prior: Dirichlet concentration of the online estimate (per executed age).
      pred_steps: horizon of the d-step prediction-error diagnostic.
      prior: KL prior of ``expected`` in training, one of ``PRIORS``.
      expected_state: ``z`` of the expected latent at inference, one of ``EXPECTED_STATES``.
      merge_spread: adaptive merge (ours, ``paper``/``exact`` only): the tree also merges at
        any step where the branch-weighted relative spread of ``h`` is below this threshold
        (:func:`delayjax.expected.spread_below`); ``None``: every ``K`` steps only.
      remat: recompute the training filter's delay tree in the backward pass instead of
        keeping its branches (``expected_latent(remat=True)``; the same update).
    """

    train_belief: str = "expected"
    infer_belief: str | None = "expected"
    augmented: bool = True
    dmax_obs: int = 0
    dmax_action: int = 0
    K: int = 4
    model: str = "exact"
    true_pmf: tuple[float, ...] | None = None
    stats_prior: float = 1.0
    pred_steps: int = 8
    prior: str = "closed_loop"
    expected_state: str = "mean"
    merge_spread: float | None = None
    remat: bool = False
    collect: ClassVar[DelayedStream] = DelayedStream()

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice(self.train_belief, "train_belief", BELIEFS)
        if self.infer_belief is not None:
            check_choice(self.infer_belief, "infer_belief", INFERENCE_BELIEFS)
        boolean(self.augmented, "augmented")
        for name in ("dmax_obs", "dmax_action"):
            nonnegative_int(getattr(self, name), name, numpy=False)
        for name in ("K", "pred_steps"):
            positive_int(getattr(self, name), name, numpy=False)
        if self.model not in EXPECTED_MODELS:
            raise ValueError(
                f"unknown execution model {self.model!r}; valid choices: "
                f"{', '.join(EXPECTED_MODELS)}"
            )
        if self.true_pmf is not None:
            pmf = tuple(float(p) for p in validate_pmf(self.true_pmf, self.dmax_action))
            object.__setattr__(self, "true_pmf", pmf)
        for name, valid in (("prior", PRIORS), ("expected_state", EXPECTED_STATES)):
            if getattr(self, name) not in valid:
                raise ValueError(
                    f"unknown {name} {getattr(self, name)!r}; valid choices: {', '.join(valid)}"
                )
        if self.merge_spread is not None:
            if self.model == "collapsed":
                raise ValueError(
                    "merge_spread needs execution model paper or exact: collapsed already "
                    "merges every step"
                )
            spread_below(self.merge_spread)  # validates the threshold
        boolean(self.remat, "remat")
        if self.stats_prior < 0:
            raise ValueError(f"stats_prior must be >= 0, got {self.stats_prior}")
        # Fail now, not deep inside jit, on a tree that cannot be planned.
        if self.inference_belief.tree and self.dmax_obs > 0:
            expected_latent_plan(
                self.dmax_action, horizon=self.dmax_obs, K=self.K, model=self.model
            )
        if self.training_belief.tree and self.K > 1:
            expected_latent_plan(self.dmax_action, horizon=self.K, K=self.K, model=self.model)

    # -- sizes and choices --------------------------------------------------------------------

    @property
    def buffer_size(self) -> int:
        """``N = dmax_o + dmax_a``: issued actions in the agent's buffer."""
        return self.dmax_obs + self.dmax_action

    @property
    def training_belief(self) -> Issued:
        """The training belief's strategy object (:mod:`delayjax.dreamer.beliefs`)."""
        return BELIEF[self.train_belief]

    @property
    def inference_belief(self) -> Issued:
        """The belief that carries the held posterior to the present (``issued`` for the
        agents that act on the posterior itself, which only diagnostics carry)."""
        return BELIEF[self.infer_belief or "issued"]

    @property
    def carries_to_present(self) -> bool:
        """Whether the actor sees the held posterior carried to the present rather than the
        posterior itself."""
        return self.infer_belief is not None

    @property
    def uses_age_chain(self) -> bool:
        """Whether the agent models the executed action's age chain (in training or acting):
        it carries the posterior to the present, or trains on a belief other than ``issued``."""
        return self.carries_to_present or self.train_belief != "issued"

    @property
    def open_loop(self) -> bool:
        """The world model's KL prior is the paper's open-loop one (``prior`` not closed-loop)."""
        return self.training_belief.tree and self.prior != "closed_loop"

    @property
    def filter_period(self) -> int:
        """The merge period of the posterior chain, in training and in acting alike: ``1``
        under an open-loop prior (its chain is the ``K = 1`` filter), else ``K``."""
        return 1 if self.open_loop else self.K

    @property
    def aug_size(self) -> int:
        return self.buffer_size * self.action_size if self.augmented else 0

    def augment(self, buffer: jax.Array) -> jax.Array | None:
        """``[..., N, A]`` buffer to the flat actor/critic extra input, if augmented."""
        if not self.augmented:
            return None
        return buffer.reshape((*buffer.shape[:-2], self.aug_size))

    # -- delay statistics (paper Eq. 9) -------------------------------------------------------

    def init(self, key: jax.Array) -> TrainState:
        state = super().init(key)
        return state.replace(delay=delay_stats.init(self.dmax_action, prior=self.stats_prior))

    def delay_input(self, state: TrainState) -> jax.Array:
        """The action-delay pmf ``[dmax_a + 1]`` the agent uses: true or estimated online.

        The estimate is mixed with ``ESTIMATE_FLOOR`` of the uniform law: the hazard's running
        maximum in ``delay_pmf_from_ages`` can give a delay probability zero, and the executor's
        reports, which condition the filter, must never have probability zero."""
        if self.true_pmf is not None:
            return jnp.asarray(self.true_pmf, jnp.float32)
        pmf = delay_stats.delay_pmf_from_ages(delay_stats.pmf(state.delay))
        return (1.0 - ESTIMATE_FLOOR) * pmf + ESTIMATE_FLOOR / pmf.shape[-1]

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
        c, n = self.config, record.reward.shape[0]
        return dict(
            stream_fields(record),
            deter=jnp.zeros((n, c.deter), c.compute_dtype),
            stoch=jnp.zeros((n, c.stoch), jnp.uint8),
        )

    def step_mask(self, rest: dict) -> jax.Array:
        return rest["valid"].astype(jnp.float32)

    def replay_aug(self, rest: dict) -> jax.Array | None:
        return self.augment(rest["action_buffer"])

    # -- the world model's filter (training and acting) ----------------------------------------

    def branch_step(self, p):
        """``step(branch, action, x) -> branch``: one observed step of one branch (the filter's
        transition, expanded by ``expected_latent``)."""
        rssm, mix = self.rssm, self.config.unimix

        def step(s: Branch, action: jax.Array, x: StepInput) -> Branch:
            deter = rssm.core(p, s.deter[None], s.stoch[None], action[None])[0]
            prior = unimix(rssm.prior(p, deter), mix)
            post = unimix(rssm.posterior_from(p, deter, x.post_in), mix)
            post = jnp.where(x.observed, post, prior)
            return Branch(deter, rssm.sample_noise(post, x.noise), post, prior)

        return step

    def prior_step(self, p):
        """``step(branch, action, x) -> branch``: one imagined step of one branch, ``z`` sampled
        from the prior with ``x.noise`` (Eq. 5-6; the branch's posterior is its prior)."""
        rssm, mix = self.rssm, self.config.unimix

        def step(s: Branch, action: jax.Array, x) -> Branch:
            deter = rssm.core(p, s.deter[None], s.stoch[None], action[None])[0]
            prior = unimix(rssm.prior(p, deter), mix)
            return Branch(deter, rssm.sample_noise(prior, x.noise), prior, prior)

        return step

    def branch_merge(self, b: Branch, w: jax.Array, x: StepInput) -> Branch:
        """The branch-weighted state of a step: ``h̄``, the posterior and prior mixtures, and
        ``z`` sampled from the posterior mixture with the branches' noise (one branch = its z)."""
        wt = w.astype(jnp.float32)
        deter = jnp.tensordot(wt, b.deter.astype(jnp.float32), 1).astype(b.deter.dtype)
        post = jnp.tensordot(wt, b.post, 1)
        prior = jnp.tensordot(wt, b.prior, 1)
        return Branch(deter, self.rssm.sample_noise(post, x.noise), post, prior)

    @property
    def merge_rule(self):
        """The adaptive merge predicate on the branches' ``h`` (``None``: fixed period)."""
        if self.merge_spread is None:
            return None
        return spread_below(self.merge_spread, lambda s: s.deter)

    def empty_branch(self, state: RSSMState) -> Branch:
        probs = jnp.zeros(state.stoch.shape, jnp.float32)
        return Branch(state.deter, state.stoch, probs, probs)

    def filter(
        self,
        p: dict,
        start: RSSMState,
        issued: jax.Array,
        inputs: StepInput,
        resets: jax.Array,
        reports: jax.Array,
        pmf: jax.Array,
        ages: jax.Array | None = None,
        K: int | None = None,
    ) -> Branch:
        """The world model's filter over ``T`` steps, the one function of training and acting.

        Args:
          p: RSSM parameters. start: the state before step 0 ``[B]``.
          issued: ``[B, dmax_a + T, A]`` issued actions; step ``k`` executes
            ``issued[k + dmax_a - e_k]`` (``expected_latent``'s convention).
          inputs: ``StepInput`` ``[B, T]``: posterior inputs, whether observed, noise.
          resets: bool ``[B, T]``, the step starts an episode; reports: int ``[B, T]``,
            ``e_{k-1}`` when known, else ``-1``. pmf: the action-delay pmf.
          ages: int ``[B, T]`` executed ages of a path belief; ``None``: the ``expected`` tree,
            ``delayjax.expected_latent`` with merge period ``K`` (default ``self.K``).
        Returns:
          ``Branch`` ``[B, T]``: ``h``, the ``z`` sample, posterior and prior probabilities.
        """
        start = self.empty_branch(start)
        step = self.branch_step(p)
        if ages is None:  # the reset state is expected_latent's default: zeros
            out, _, _ = expected_latent(
                step, start, issued, pmf, horizon=resets.shape[1], K=K or self.filter_period,
                model=self.model, merge=self.branch_merge, inputs=inputs, resets=resets,
                reports=reports, adapt=self.merge_rule, remat=self.remat,
            )  # fmt: skip
            return out
        actions = path_actions(issued, ages, resets, self.dmax_action)

        def body(state: Branch, xs):
            action, x, reset = xs
            state = jax.tree.map(lambda v: jnp.where(expand(reset, v), 0, v), state)
            new = jax.vmap(step)(state, action, x)
            return new, new

        _, out = jax.lax.scan(body, start, swap_tree((actions, inputs, resets)))
        return swap_tree(out)

    def window_inputs(self, post_in: jax.Array, batch: dict, noise: jax.Array):
        """:meth:`filter`'s inputs for steps ``1..T`` of a replay window ``batch`` ``[B, 1 + T]``
        (``post_in`` ``[B, T, hidden]`` of its observations ``1..T``, ``noise`` ``[B, T, stoch,
        classes]``): ``(issued [B, dmax_a + T, A], StepInput [B, T], resets, reports)``.

        Step ``k`` goes from record ``k`` to ``k + 1`` and executes ``a_{k - e_k}``; the
        actions before the window come from record 0's buffer, the others from the records;
        ``resets`` are the records' ``is_first`` and ``reports`` their ``prev_age``."""
        B, T = post_in.shape[:2]
        d, N = self.dmax_action, self.buffer_size
        before = batch["action_buffer"][:, 0, N - d :]
        issued = jnp.concatenate([before, batch["action"][:, :-1]], 1)
        inputs = StepInput(post_in, jnp.ones((B, T), bool), noise)
        return issued, inputs, batch["is_first"][:, 1:], batch["prev_age"][:, :-1].astype(jnp.int32)

    def observe(self, params, start, tokens, batch, key, delay):
        """The filter over steps ``1..T`` under the training belief (see the module docstring)."""
        c, B, T = self.config, *tokens.shape[:2]
        noise = gumbel_noise(key, B, T, (c.stoch, c.classes))
        open_noise = None
        if self.open_loop:
            open_noise = gumbel_noise(jax.random.fold_in(key, 1), B, T, (c.stoch, c.classes))
        return self.observe_noise(params, start, tokens, batch, delay, noise, open_noise)

    def observe_noise(self, params, start, tokens, batch, pmf, noise, open_noise=None):
        """:meth:`observe` with its Gumbel noise given ``[B, T, stoch, classes]``: the filter's,
        and the open-loop prior's branches' (only used by that prior)."""
        belief, (B, T), p = self.training_belief, tokens.shape[:2], params["rssm"]
        post_in = self.rssm.posterior_input(p, tokens)  # every step's in one product
        issued, inputs, resets, reports = self.window_inputs(post_in, batch, noise)
        ages = belief.path(pmf, reports.reshape(-1), 1, self.model)  # each step from its report
        if ages is not None:  # every replayed step is observed: its report is known
            ages = belief.reported(ages.reshape(B, T), batch["executed_age"][:, :-1])
        out = self.filter(p, start, issued, inputs, resets, reports, pmf, ages)
        post = RSSMState(out.deter, out.stoch)
        if not self.open_loop:
            return post, out.post, out.prior
        prior = self._open_loop_prior(p, start, post, issued, resets, reports, pmf, open_noise)
        return post, out.post, prior

    def _open_loop_prior(self, p, start, post, issued, resets, reports, pmf, noise) -> jax.Array:
        """The paper's prior (Sec. 4.4): from the posterior at each block start the branches
        imagine with the prior for ``K`` steps (``z`` sampled, Eq. 5-6); each level's
        expectation is the KL prior: the mixture ``Σ p(τ) p(z | h_τ)`` (``open_loop``) or
        ``p(z | h̄)`` (``open_loop_eq3``, Eq. 3). ``[B, T, stoch, classes]``."""
        rssm, mix = self.rssm, self.config.unimix
        T = resets.shape[1]
        eq3 = self.prior == "open_loop_eq3"

        def merge(b: Branch, w: jax.Array, x: OpenInput) -> Merged:
            wt = w.astype(jnp.float32)
            if eq3:
                deter = jnp.tensordot(wt, b.deter.astype(jnp.float32), 1).astype(b.deter.dtype)
                prior = unimix(rssm.prior(p, deter), mix)
            else:
                prior = jnp.tensordot(wt, b.prior, 1)
            return Merged(Branch(x.deter, x.stoch, prior, prior), prior)

        inputs = OpenInput(post.deter, post.stoch, noise)
        start = self.empty_branch(start)
        out, _, _ = expected_latent(
            self.prior_step(p), start, issued, pmf, horizon=T, K=self.K, model=self.model,
            merge=merge, inputs=inputs, resets=resets, reports=reports, remat=self.remat,
        )  # fmt: skip
        return out.extra


__all__ = [
    "DELAY_RECORD_KEYS",
    "EXPECTED_STATES",
    "PRIORS",
    "Branch",
    "DelayedActState",
    "DelayedDreamer",
    "OpenInput",
    "StepInput",
    "stream_fields",
]
