r"""The expected latent over action-execution paths (paper Sec. 4.2-4.4, docs/design.md §4).

Imagination step ``k = 0..T-1`` applies ``state_{k+1} = step(state_k, issued[k + dmax_a - e_k])``
where ``e_k`` is the (unknown) executed action's age. The expected state after step ``k`` is

    s̄_{k+1} = merge({state_{k+1}(τ)}, {p(τ)})    over age paths τ = (e_0..e_k),

with ``merge`` the probability-weighted mean (Eq. 2) or a caller's rebuild of the state from it
(Eq. 3). Three execution models give ``p(τ)`` and the set of paths:

* ``paper``: ages independent across steps with the normalised Eq. 7-8 law (Eq. 4); every one of
  the ``(dmax_a + 1)^L`` paths of a block of ``L`` steps is expanded.
* ``exact``: the Markov chain of ``delays.executed_age_transition``; only monotone, reachable
  paths (``e_{k+1} <= e_k + 1``) are expanded, through parent indices precomputed in numpy.
* ``collapsed`` (ours): one branch per current age, ``E[state_k | e_k = b]``, rebuilt every step
  from the ``(a -> b)`` transitions (an interacting-multiple-model filter); ``K`` is not used.
  Cost ``O(T (dmax_a + 1)^2)`` steps. Exact for linear (affine) transitions with the default merge.

Merge period ``K`` (``paper``/``exact``): the tree is expanded level by level, ``vmap`` over the
nodes; after every ``K`` steps the frontier is replaced by its merged mean and expansion restarts
from it (Fig. 4, "balanced"), with the executed age's marginal law carried across the merge.
``K >= T`` expands the full tree; ``K = 1`` is the per-step expectation. An optional ``adapt``
predicate (e.g. ``spread_below``) merges the branches' states earlier, at the steps of a block
where it holds; the branch count stays that of ``K``.

``init_age`` is the executed age at the step *before* imagination step 0 (the executor's report
that came with the observation imagination starts from, ``AgentObservation.executed_age``; for a
replay window, the previous record's ``executed_age``; 0 at an episode's first step, where the
default action is held). The ages then follow the chain from it. Without it, ``e_{-1}`` follows
the stationary law, which is wrong within ``dmax_a - 1`` steps of an episode start
(``delays.executed_age_from_start``). The ``paper`` model treats steps as independent and
ignores ``init_age``.

Modules: ``plan`` (the static plan and memory check), ``merge`` (merges and ``spread_below``),
``branches`` (what both expansions share), ``tree`` (``paper``/``exact``), ``collapsed`` and
``latent`` (``expected_latent``).
"""

from delayjax.expected.latent import expected_latent
from delayjax.expected.merge import Merged, spread_below, weighted_mean
from delayjax.expected.plan import (
    DEFAULT_MEMORY_LIMIT,
    EXPECTED_MODELS,
    BranchPlan,
    expected_latent_plan,
)
from delayjax.expected.tree import branch_probabilities

__all__ = [
    "DEFAULT_MEMORY_LIMIT",
    "EXPECTED_MODELS",
    "BranchPlan",
    "Merged",
    "branch_probabilities",
    "expected_latent",
    "expected_latent_plan",
    "spread_below",
    "weighted_mean",
]
