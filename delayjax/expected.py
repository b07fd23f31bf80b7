r"""The expected latent over action-execution paths (paper Sec. 4.2-4.4, DESIGN.md §4).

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
``K >= T`` expands the full tree; ``K = 1`` is the per-step expectation.

``init_age`` is the executed age at the step *before* imagination step 0 (the executor's report
that came with the observation imagination starts from, ``AgentObservation.executed_age``; for a
replay window, the previous record's ``executed_age``; 0 at an episode's first step, where the
default action is held). The ages then follow the chain from it. Without it, ``e_{-1}`` follows
the stationary law, which is wrong within ``dmax_a - 1`` steps of an episode start
(``delays.executed_age_from_start``). The ``paper`` model treats steps as independent and
ignores ``init_age``.
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays import execution
from delayjax.delays.distributions import check_dmax, validate_pmf
from delayjax.delays.execution import AgeTreeLevel

ExpectedModel = Literal["paper", "exact", "collapsed"]
EXPECTED_MODELS = ("paper", "exact", "collapsed")
DEFAULT_MEMORY_LIMIT = 4 * 2**30  # bytes of branch states alive at once

Step = Callable[[Any, jax.Array], Any]
Merge = Callable[[Any, jax.Array], Any]


def weighted_mean(states: Any, weights: jax.Array) -> Any:
    """The default merge: leaf-wise ``Σ_n weights[n] · states[n]`` over the leading axis ``[n]``.

    Integer and boolean leaves (counters, flags) cannot be averaged: they take the value of the
    most probable branch.
    """

    def mean(x: jax.Array) -> jax.Array:
        if jnp.issubdtype(x.dtype, jnp.inexact):
            return jnp.tensordot(weights.astype(x.dtype), x, axes=1)
        return x[jnp.argmax(weights)]

    return jax.tree.map(mean, states)


# -- the static plan --------------------------------------------------------------------------


@dataclass(frozen=True)
class BranchPlan:
    """The static shape of one ``expected_latent`` configuration (computed before tracing).

    Attributes:
      model, dmax, horizon, K: the configuration.
      blocks: ``(start, length)`` of each merge block.
      branch_counts: ``[T]`` branches alive after each step.
      total_nodes: transition evaluations per call (per batch element).
      widest: branches of the widest step.
      peak_states: states alive at once at the widest step of a forward pass (parents,
        gathered parents, children).
      stored_states: states a reverse-mode gradient keeps (every level's gathered parents and
        children); the memory check uses this unless ``for_gradients=False``.
    """

    model: str
    dmax: int
    horizon: int
    K: int
    blocks: tuple[tuple[int, int], ...]
    branch_counts: np.ndarray
    total_nodes: int
    widest: int
    peak_states: int
    stored_states: int


MAX_NODES = 10_000_000  # transitions per call and element; beyond this even the plan is too big


def _level_counts(model: str, dmax: int, length: int) -> list[int]:
    """Branches after each step of a block, counted without building the tree."""
    if model == "paper":
        return [(dmax + 1) ** (j + 1) for j in range(length)]
    return execution.age_tree_counts(dmax, length)


def _collapsed_pairs(dmax: int) -> tuple[np.ndarray, np.ndarray]:
    """The reachable age transitions ``a -> b`` (``b <= a + 1``) as ``(src, dst)`` int32 arrays."""
    ages = range(dmax + 1)
    src = np.concatenate([np.full(min(a + 1, dmax) + 1, a) for a in ages]).astype(np.int32)
    dst = np.concatenate([np.arange(min(a + 1, dmax) + 1) for a in ages]).astype(np.int32)
    return src, dst


@functools.lru_cache(maxsize=256)
def _block_levels(model: str, dmax: int, length: int) -> tuple[AgeTreeLevel, ...]:
    """One block's tree: ``exact`` from ``delays.age_tree``, ``paper`` the full product."""
    if model == "exact":
        return tuple(execution.age_tree(dmax, length))
    width = dmax + 1
    return tuple(
        AgeTreeLevel(
            ages=np.tile(np.arange(width, dtype=np.int32), width**j),
            parent=np.repeat(np.arange(width**j, dtype=np.int32), width)
            if j
            else np.full(width, -1, np.int32),
        )
        for j in range(length)
    )


def expected_latent_plan(dmax: int, *, horizon: int, K: int, model: ExpectedModel) -> BranchPlan:
    """Branch counts of a configuration, without tracing anything. Validates the arguments."""
    dmax = check_dmax(dmax, "dmax_a")
    for name, value in (("horizon", horizon), ("K", K)):
        if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    if model not in EXPECTED_MODELS:
        raise ValueError(
            f"unknown execution model {model!r}; valid choices: {', '.join(EXPECTED_MODELS)}"
        )
    if model == "collapsed":
        pairs = _collapsed_pairs(dmax)[0].size
        return BranchPlan(
            model=model,
            dmax=dmax,
            horizon=horizon,
            K=K,
            blocks=((0, horizon),),
            branch_counts=np.full(horizon, dmax + 1, np.int64),
            total_nodes=(dmax + 1) + (horizon - 1) * pairs,
            widest=dmax + 1,
            peak_states=(dmax + 1) + 2 * pairs,
            stored_states=(dmax + 1) + (horizon - 1) * (2 * pairs + dmax + 1),
        )
    blocks = tuple((s, min(K, horizon - s)) for s in range(0, horizon, K))
    per_block = [_level_counts(model, dmax, n) for _, n in blocks]
    total = sum(sum(c) for c in per_block)
    if total > MAX_NODES:
        raise ValueError(
            f"expected_latent: model {model!r} with dmax_a={dmax}, K={K}, horizon={horizon} "
            f"needs {total:.3g} transitions per call (limit {MAX_NODES:.0e}); use a smaller K, "
            "or the 'exact' or 'collapsed' model"
        )
    counts = np.concatenate(per_block).astype(np.int64)
    peak = max(
        c[0] + 1 if j == 0 else c[j - 1] + 2 * c[j] for c in per_block for j in range(len(c))
    )
    return BranchPlan(
        model=model,
        dmax=dmax,
        horizon=horizon,
        K=K,
        blocks=blocks,
        branch_counts=counts,
        total_nodes=int(counts.sum()),
        widest=int(counts.max()),
        peak_states=int(peak),
        stored_states=int(sum(2 * sum(c) - c[0] for c in per_block)),
    )


def _gib(n: float) -> str:
    return f"{n / 2**30:.2f} GiB" if n >= 2**28 else f"{n / 2**20:.1f} MiB"


def _check_memory(plan: BranchPlan, bytes_per_state: int, limit: int, for_gradients: bool) -> None:
    def need(p: BranchPlan) -> int:
        return (p.stored_states if for_gradients else p.peak_states) * bytes_per_state

    if need(plan) <= limit:
        return
    what = "kept for the gradient" if for_gradients else "alive at once"
    if plan.model == "collapsed":
        hint = "reduce the batch or the horizon"
    else:
        fits = [
            k
            for k in range(1, min(plan.K, plan.horizon))
            if need(expected_latent_plan(plan.dmax, horizon=plan.horizon, K=k, model=plan.model))
            <= limit
        ]
        others = " or ".join(repr(m) for m in ("exact", "collapsed") if m != plan.model)
        smaller = f"K={max(fits)} fits" if fits else "no K fits: reduce the batch"
        hint = f"use a smaller K ({smaller}) or the {others} model"
    raise ValueError(
        f"expected_latent: model {plan.model!r} with dmax_a={plan.dmax}, horizon={plan.horizon}, "
        f"K={plan.K} has {plan.widest} branches at its widest step ({plan.total_nodes} "
        f"transitions per call); about {_gib(need(plan))} of branch states {what}, over the "
        f"memory_limit of {_gib(limit)}. To fit, {hint}, or raise memory_limit."
    )


# -- the computation (one batch element) --------------------------------------------------------


def _age_law_before_start(pmf: jax.Array, init_age: jax.Array | None) -> jax.Array:
    """Law of ``e_{-1}``: a point mass at the reported age, else the stationary marginal."""
    if init_age is None:
        return execution.executed_age_marginal(pmf, "exact")
    return jax.nn.one_hot(init_age, pmf.shape[-1], dtype=jnp.asarray(pmf).dtype)


def branch_probabilities(
    pmf: jax.Array, plan: BranchPlan, init_age: jax.Array | None = None
) -> list[jax.Array]:
    """Path probabilities of the branches after each step of a tree plan (``paper``/``exact``).

    Entry ``k`` is ``[branch_counts[k]]``. Within a block
    ``p(e_0..e_k) = p(e_0..e_{k-1}) · p(e_k | e_{k-1})``, with the Eq. 7-8 marginal for ``paper``
    and the chain for ``exact`` (started at each block from the age marginal carried across
    merges). Every entry sums to one.
    """
    dmax = plan.dmax
    if plan.model == "paper":
        marginal = execution.executed_age_marginal(pmf, "paper")
    else:
        trans = execution.executed_age_transition(pmf)
        before = _age_law_before_start(pmf, init_age)
    out = []
    for _, length in plan.blocks:
        levels = _block_levels(plan.model, dmax, length)
        for j, level in enumerate(levels):
            if plan.model == "paper":
                p_step = marginal[level.ages]
            elif j == 0:
                p_step = (before @ trans)[level.ages]
            else:
                p_step = trans[levels[j - 1].ages[level.parent], level.ages]
            out.append(p_step if j == 0 else out[-1][level.parent] * p_step)
        if plan.model == "exact":
            before = before @ jnp.linalg.matrix_power(trans, length)
    return out


def _expand_tree(step, merge, state, issued, pmf, plan: BranchPlan, init_age):
    """Tree models: returns the expected state after every step, stacked ``[T, ...]``."""
    probs = branch_probabilities(pmf, plan, init_age)
    outputs = []
    for start, length in plan.blocks:
        frontier = state  # one merged state at the block start
        for j, level in enumerate(_block_levels(plan.model, plan.dmax, length)):
            actions = issued[start + j + plan.dmax - level.ages]  # static: each node's action
            if j == 0:
                frontier = jax.vmap(step, in_axes=(None, 0))(frontier, actions)
            else:
                parents = jax.tree.map(lambda x, idx=level.parent: x[idx], frontier)
                frontier = jax.vmap(step)(parents, actions)
            outputs.append(merge(frontier, probs[start + j]))
        state = outputs[-1]
    return jax.tree.map(lambda *xs: jnp.stack(xs), *outputs)


def _collapse(step, merge, state, issued, pmf, plan: BranchPlan, init_age):
    """``collapsed``: one branch per current age, rebuilt every step. Returns ``[T, ...]``."""
    dmax = plan.dmax
    ages = np.arange(dmax + 1)
    trans = execution.executed_age_transition(pmf)
    before = _age_law_before_start(pmf, init_age)
    # Step 0: every branch starts from the one state; branch b executes the action of age b.
    q = before @ trans
    branches = jax.vmap(step, in_axes=(None, 0))(state, issued[dmax - ages])
    first = merge(branches, q)
    # Later steps: reachable transitions a -> b (b <= a + 1), merged by their new age b.
    src, dst = _collapsed_pairs(dmax)
    onto = jnp.asarray(dst[None, :] == ages[:, None])  # [dmax + 1, pairs]

    def one_step(carry, k):
        branches, q = carry
        w = q[src] * trans[src, dst]  # joint P(e_{k-1} = a, e_k = b) per pair
        q_new = jnp.zeros_like(q).at[dst].add(w)
        actions = jax.vmap(lambda b: jax.lax.dynamic_index_in_dim(issued, k + dmax - b, 0, False))(
            jnp.asarray(dst)
        )
        candidates = jax.vmap(step)(jax.tree.map(lambda x: x[src], branches), actions)
        cond = jnp.where(onto, w[None, :], 0.0)
        mass = cond.sum(axis=1, keepdims=True)
        # Ages of zero probability get uniform weights over their pairs (their states are unused).
        uniform = (onto / onto.sum(1, keepdims=True)).astype(w.dtype)
        cond = jnp.where(mass > 0, cond / jnp.where(mass > 0, mass, 1.0), uniform)
        new_branches = jax.vmap(merge, in_axes=(None, 0))(candidates, cond)
        return (new_branches, q_new), merge(new_branches, q_new)

    if plan.horizon == 1:
        return jax.tree.map(lambda x: x[None], first)
    _, rest = jax.lax.scan(one_step, (branches, q), jnp.arange(1, plan.horizon))
    return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, rest)


# -- the public entry point --------------------------------------------------------------------


def _check_init_age(init_age: Any, dmax: int, batch: int | None) -> jax.Array:
    age = jnp.asarray(init_age)
    allowed = [()] if batch is None else [(), (batch,)]
    if age.shape not in allowed:
        raise ValueError(
            f"init_age must have shape {' or '.join(map(str, allowed))}, got {age.shape}"
        )
    if not jnp.issubdtype(age.dtype, jnp.integer):
        raise ValueError(f"init_age must be an integer age, got dtype {age.dtype}")
    if (concrete := _concrete(age)) is not None and (concrete.min() < 0 or concrete.max() > dmax):
        raise ValueError(f"init_age must be in 0..{dmax} (dmax_a), got {concrete.tolist()}")
    return age.astype(jnp.int32)


def _state_bytes(state: Any, batched: bool) -> int:
    """Bytes of one (unbatched) state."""
    total = 0
    for leaf in jax.tree.leaves(state):
        shape = np.shape(leaf)[1:] if batched else np.shape(leaf)
        total += int(np.prod(shape)) * np.dtype(jnp.result_type(leaf)).itemsize
    return total


def _concrete(x: Any) -> np.ndarray | None:
    """``x`` as numpy if it is a concrete value, ``None`` if it is traced."""
    try:
        return np.asarray(x)
    except jax.errors.TracerArrayConversionError:
        return None


def expected_latent(
    step: Step,
    state: Any,
    issued: jax.Array,
    pmf: jax.Array,
    *,
    horizon: int,
    K: int,
    model: ExpectedModel = "exact",
    merge: Merge | None = None,
    init_age: jax.Array | int | None = None,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
    for_gradients: bool = True,
) -> tuple[Any, Any, jax.Array]:
    """The expected state after each of ``horizon`` imagination steps under random execution.

    Args:
      step: transition ``step(state, action) -> state`` on one (unbatched) state pytree; it may
        close over parameters (``jax.grad`` flows through it).
      state: start state pytree; leaves ``[...]``, or ``[B, ...]`` when ``issued`` is batched.
      issued: ``[dmax_a + horizon, A]`` or ``[B, dmax_a + horizon, A]`` issued actions, oldest
        first: step ``k`` executes ``issued[k + dmax_a - e]`` when the executed age is ``e``.
      pmf: ``[dmax_a + 1]`` action-delay pmf (e.g. ``delays.stats.pmf`` of the online estimate).
      horizon: ``T >= 1`` steps.
      K: merge period (``paper``/``exact``); ``K >= T`` expands the full tree.
      model: ``"exact"`` (default: the true law of the executed age under per-message delays,
        as ``DelayedDreamer`` and ``experiments.train`` use), ``"paper"`` (Eq. 7-8 as published)
        or ``"collapsed"`` (see the module docstring).
      merge: ``merge(states, weights) -> state`` rebuilding a state from branches ``[n, ...]``
        and their probabilities ``[n]`` (summing to one); default ``weighted_mean``.
      init_age: executed age at the step before step 0, in ``0..dmax_a`` (int, or ``[B]`` when
        batched); ``None``: stationary. Checked when concrete; a traced value must be in range.
      memory_limit: bytes of branch states allowed; checked before tracing. The estimate counts
        the states reverse-mode differentiation keeps (``for_gradients=True``, the training use)
        or those alive at once in a forward pass (``False``). A ``jax.vmap`` applied on top hides
        the batch from it: pass the batch in ``issued`` instead.
      for_gradients: which of the two estimates ``memory_limit`` applies to.

    Returns:
      ``(per_step, last, branch_counts)``: the expected states stacked ``[T, ...]`` (``[B, T, ...]``
      if batched), the last of them (``[...]`` / ``[B, ...]``), and int32 ``[T]`` branches alive
      after each step.

    Raises:
      ValueError: for a bad configuration, mismatched shapes, or a tree over ``memory_limit``.
    """
    pmf = jnp.asarray(pmf)
    if pmf.ndim != 1:
        raise ValueError(f"pmf must be [dmax_a + 1], got shape {pmf.shape}")
    if (concrete := _concrete(pmf)) is not None:
        validate_pmf(concrete)
    dmax = pmf.shape[0] - 1
    plan = expected_latent_plan(dmax, horizon=horizon, K=K, model=model)
    issued = jnp.asarray(issued)
    if issued.ndim not in (2, 3) or issued.shape[-2] != dmax + horizon:
        raise ValueError(
            f"issued must be [dmax_a + horizon, A] = [{dmax + horizon}, A] (or batched "
            f"[B, {dmax + horizon}, A]) for dmax_a={dmax}, horizon={horizon}; got {issued.shape}"
        )
    batched = issued.ndim == 3
    if batched:
        bad = [
            x.shape for x in jax.tree.leaves(state) if x.ndim == 0 or x.shape[0] != issued.shape[0]
        ]
        if bad:
            raise ValueError(
                f"batched issued [B={issued.shape[0]}, ...] needs state leaves [B, ...]; got {bad}"
            )
    batch = issued.shape[0] if batched else 1
    _check_memory(plan, _state_bytes(state, batched) * batch, memory_limit, for_gradients)
    if init_age is not None:
        init_age = _check_init_age(init_age, dmax, issued.shape[0] if batched else None)
    merge = weighted_mean if merge is None else merge
    body = _collapse if model == "collapsed" else _expand_tree

    def one(s, acts, age):
        return body(step, merge, s, acts, pmf, plan, age)

    if batched:
        age_axis = None if init_age is None or init_age.ndim == 0 else 0
        per_step = jax.vmap(one, in_axes=(0, 0, age_axis))(state, issued, init_age)
        last = jax.tree.map(lambda x: x[:, -1], per_step)
    else:
        per_step = one(state, issued, init_age)
        last = jax.tree.map(lambda x: x[-1], per_step)
    return per_step, last, jnp.asarray(plan.branch_counts, jnp.int32)


__all__ = [
    "DEFAULT_MEMORY_LIMIT",
    "EXPECTED_MODELS",
    "BranchPlan",
    "branch_probabilities",
    "expected_latent",
    "expected_latent_plan",
    "weighted_mean",
]
