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
"""

from __future__ import annotations

import functools
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from delayjax._checks import concrete, positive_int
from delayjax.delays import execution
from delayjax.delays.distributions import check_dmax, validate_pmf
from delayjax.delays.execution import AgeTreeLevel

ExpectedModel = Literal["paper", "exact", "collapsed"]
EXPECTED_MODELS = ("paper", "exact", "collapsed")
DEFAULT_MEMORY_LIMIT = 4 * 2**30  # bytes of branch states alive at once

Step = Callable[[Any, jax.Array], Any]
Merge = Callable[[Any, jax.Array], Any]
Adapt = Callable[[Any, jax.Array], jax.Array]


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


def spread_below(threshold: float, field: Callable[[Any], Any] = lambda s: s) -> Adapt:
    """An ``adapt`` predicate for ``expected_latent``: merge when the branches agree.

    ``adapt(children, probs)`` is true when the branch-weighted relative spread

        Σ_n p_n ||x_n - x̄||² / max(||x̄||², 1e-8),    x̄ = Σ_n p_n x_n,

    is at or below ``threshold``, with ``x = field(children)`` (its leaves flattened per branch
    and concatenated to ``[n, -1]``, in float32) and ``p = probs / Σ probs``. ``threshold = 0``
    merges only branches that coincide; ``inf`` merges at every step.

    Raises:
      ValueError: if ``threshold`` is not a real number ``>= 0``.
    """
    if (
        isinstance(threshold, bool)
        or not isinstance(threshold, numbers.Real)
        or not float(threshold) >= 0  # also rejects NaN
    ):
        raise ValueError(f"spread_below: threshold must be a number >= 0, got {threshold!r}")
    limit = float(threshold)

    def adapt(children: Any, probs: jax.Array) -> jax.Array:
        p = jnp.asarray(probs).astype(jnp.float32)
        n = p.shape[0]
        leaves = jax.tree.leaves(field(children))
        if not leaves:
            raise ValueError("spread_below: field(children) has no array leaves")
        x = jnp.concatenate([jnp.reshape(v, (n, -1)).astype(jnp.float32) for v in leaves], axis=1)
        p = p / jnp.maximum(p.sum(), jnp.finfo(jnp.float32).tiny)
        mean = jnp.sum(p[:, None] * x, axis=0)  # elementwise: no reduced-precision matmul
        spread = jnp.sum(p * jnp.sum((x - mean) ** 2, axis=1))
        return spread / jnp.maximum(jnp.sum(mean**2), 1e-8) <= limit

    return adapt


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
        positive_int(value, name)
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

NO_RESET = -(2**30)  # "last reset" before any reset: masks no action


class Merged(NamedTuple):
    """What a ``merge`` may return instead of a bare state: the merged ``state`` (the next block
    starts from it) and ``extra`` outputs of the step, which ``expected_latent`` stacks."""

    state: Any
    extra: Any


class _Steps(NamedTuple):
    """Per-step inputs of one element on the (shifted) step grid ``[S]``."""

    t: jax.Array  # int32 step index; outside 0..T-1 a padding step whose output is dropped
    x: Any  # the caller's inputs of step t (or None)
    reset: jax.Array  # bool: step t starts an episode
    report: jax.Array  # int32: e_{t-1} if known, else -1


def _split(out: Any) -> tuple[Any, Any]:
    return (out.state, out.extra) if isinstance(out, Merged) else (out, None)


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
    merges). Every entry sums to one. (No resets or reports: see ``expected_latent``.)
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


@functools.lru_cache(maxsize=256)
def _depth_tables(model: str, dmax: int, length: int) -> tuple[tuple[np.ndarray, ...], ...]:
    """For each level ``m`` of a block, ``(ages, parent, valid)`` ``[m + 1, W_m]``: row ``δ`` lays
    out level ``δ`` of a tree restarted ``δ`` steps ago in the ``W_m`` slots of the full level
    ``m`` (its first slots; parents index the first slots of level ``m - 1``)."""
    levels = _block_levels(model, dmax, length)
    out = []
    for m in range(length):
        width = levels[m].ages.size
        ages = np.zeros((m + 1, width), np.int32)
        parent = np.zeros((m + 1, width), np.int32)
        valid = np.zeros((m + 1, width), bool)
        for depth in range(m + 1):
            n = levels[depth].ages.size
            ages[depth, :n] = levels[depth].ages
            parent[depth, :n] = np.maximum(levels[depth].parent, 0)
            valid[depth, :n] = True
        out.append((ages, parent, valid))
    return tuple(out)


def _actions(issued: jax.Array, t: jax.Array, ages: Any, last_reset: Any, dmax: int) -> jax.Array:
    """Each branch's executed action ``issued[t + dmax - age]``; those issued before the
    episode's start (at or before step ``last_reset``) are the default action, zeros."""
    idx = t + dmax - jnp.asarray(ages)
    acts = issued[jnp.clip(idx, 0, issued.shape[0] - 1)]
    return jnp.where((idx <= last_reset + dmax)[:, None], jnp.zeros_like(acts), acts)


def _call(fn: Callable, x: Any, *args: Any) -> Any:
    return fn(*args) if x is None else fn(*args, x)


def _take(tree: Any, idx: Any) -> Any:
    return jax.tree.map(lambda v: v[idx], tree)


def _broadcast(tree: Any, n: int) -> Any:
    return jax.tree.map(lambda v: jnp.broadcast_to(v, (n, *v.shape)), tree)


def _where(cond: jax.Array, a: Any, b: Any) -> Any:
    return jax.tree.map(lambda u, v: jnp.where(cond, u, v), a, b)


def _adapt_merge(adapt: Adapt, children: Any, probs: jax.Array, merged: Any) -> Any:
    """``children`` ``[n, ...]``, or ``merged`` broadcast to ``[n, ...]`` where
    ``adapt(children, probs)`` holds."""
    flag = jnp.asarray(adapt(children, probs))
    if flag.shape != () or flag.dtype != jnp.bool_:
        raise ValueError(
            f"adapt(children, probs) must return a bool scalar, got {flag.dtype} {flag.shape}"
        )
    if jax.tree.structure(merged) != jax.tree.structure(children):
        raise ValueError(
            "adapt: the merged state must have the structure of the branch states, got "
            f"{jax.tree.structure(merged)} and {jax.tree.structure(children)}"
        )
    return jax.tree.map(
        lambda c, s: jnp.where(flag, jnp.broadcast_to(jnp.asarray(s, c.dtype), c.shape), c),
        children,
        merged,
    )


def _tree(step, merge, state, issued, pmf, plan: BranchPlan, law0, steps: _Steps, reset_state,
          static: bool, adapt: Adapt | None = None) -> Any:  # fmt: skip
    """``paper``/``exact`` over the step grid ``steps`` ``[S]`` in blocks of ``min(K, T)``
    levels. ``static``: no resets (every block's depth is its level). ``adapt``: at every level
    but a block's last, a true ``adapt(children, probs)`` replaces the frontier's states by the
    step's merged state (ages and probabilities kept). Returns the per-step outputs ``[S, ...]``
    of ``merge``."""
    d, T = plan.dmax, plan.horizon
    length = min(plan.K, T)
    tables = _depth_tables(plan.model, d, length)
    if plan.model == "paper":
        marginal = execution.executed_age_marginal(pmf, "paper")
    else:
        trans = execution.executed_age_transition(pmf)

    def first_weights(inp: _Steps, law: jax.Array) -> jax.Array:
        """``[d + 1]`` probabilities of the ages of a restarted tree's first step."""
        if plan.model == "paper":
            w = marginal
        else:
            known = jax.nn.one_hot(jnp.maximum(inp.report, 0), d + 1, dtype=law.dtype)
            w = jnp.where(inp.report >= 0, known, law) @ trans
        return jnp.where(inp.reset, jax.nn.one_hot(0, d + 1, dtype=w.dtype), w)

    def block(carry, inputs: _Steps):
        start, law, last_reset = carry
        outs, frontier = [], None
        n_levels = inputs.t.shape[0]
        for m in range(n_levels):
            inp = _take(inputs, m)
            last_reset = jnp.where(inp.reset, inp.t, last_reset)
            if static:
                src = start
                ages, parent, valid = (v[m] for v in tables[m])
            else:
                src = _where(inp.reset, reset_state, start)
                restart = (m == 0) | inp.reset | (inp.t <= 0)
                depth = jnp.where(restart, 0, frontier[3] + 1) if m else jnp.zeros((), jnp.int32)
                ages, parent, valid = (jnp.asarray(v)[depth] for v in tables[m])
            acts = _actions(issued, inp.t, ages, last_reset, d)
            w_first = first_weights(inp, law)
            if static and m == 0:
                children = jax.vmap(lambda a, s=src, x=inp.x: _call(step, x, s, a))(acts)
                probs = w_first[ages]
            else:
                src_n = _broadcast(src, ages.shape[0])
                if m:
                    states, p_prev, ages_prev = frontier[:3]
                    gathered = _take(states, parent)
                    parents = gathered if static else _where(depth == 0, src_n, gathered)
                    if plan.model == "paper":
                        p_age = marginal[ages]
                    else:
                        p_age = trans[ages_prev[parent], ages]
                    p_cont = p_prev[parent] * p_age
                    probs = p_cont if static else jnp.where(depth == 0, w_first[ages], p_cont)
                else:
                    parents, probs = src_n, w_first[ages]
                children = jax.vmap(lambda s, a, x=inp.x: _call(step, x, s, a))(parents, acts)
            probs = probs * jnp.asarray(valid, probs.dtype)
            outs.append(_call(merge, inp.x, children, probs))
            if adapt is not None and m < n_levels - 1:  # the block's last level merges anyway
                children = _adapt_merge(adapt, children, probs, _split(outs[-1])[0])
            frontier = (children, probs, ages, None if static else depth)
        last_state = _split(outs[-1])[0]
        law = jnp.zeros(d + 1, frontier[1].dtype).at[frontier[2]].add(frontier[1])
        return (last_state, law, last_reset), jax.tree.map(lambda *v: jnp.stack(v), *outs)

    S = steps.t.shape[0]
    n_full, tail = divmod(S, length)
    carry = (state, law0, jnp.asarray(NO_RESET, jnp.int32))
    full = jax.tree.map(lambda v: v[: n_full * length].reshape(n_full, length, *v.shape[1:]), steps)
    carry, outs = jax.lax.scan(block, carry, full)
    outs = jax.tree.map(lambda v: v.reshape(n_full * length, *v.shape[2:]), outs)
    if tail:
        _, rest = block(carry, jax.tree.map(lambda v: v[n_full * length :], steps))
        outs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs, rest)
    return outs


def _collapse(step, merge, state, issued, pmf, plan: BranchPlan, law0, steps: _Steps, reset_state):
    """``collapsed``: one branch per current age, rebuilt every step from the reachable
    transitions ``a -> b`` (``b <= a + 1``). A restart (step 0, a reset, or every ``K`` steps at
    a known report) starts every branch from one state. Returns the outputs ``[T, ...]``."""
    d, K = plan.dmax, plan.K
    trans = execution.executed_age_transition(pmf)
    src, dst = _collapsed_pairs(d)
    onto = jnp.asarray(dst[None, :] == np.arange(d + 1)[:, None])  # [d + 1, pairs]
    uniform = onto / onto.sum(1, keepdims=True)
    point = jax.nn.one_hot(0, d + 1, dtype=law0.dtype)

    def one_step(carry, inp: _Steps):
        branches, q, merged, since, last_reset = carry
        known = inp.report >= 0
        restart = (inp.t == 0) | inp.reset | (known & (since >= K))
        source = _where(inp.reset, reset_state, _where(inp.t == 0, state, merged))
        before = jnp.where(known, jax.nn.one_hot(jnp.maximum(inp.report, 0), d + 1, dtype=q.dtype),
                           jnp.where(inp.t == 0, law0, q))  # fmt: skip
        branches = _where(restart, _broadcast(source, d + 1), branches)
        q = jnp.where(restart, before, q)
        last_reset = jnp.where(inp.reset, inp.t, last_reset)
        w = q[src] * trans[src, dst]  # joint P(e_{t-1} = a, e_t = b) per pair
        q_new = jnp.where(inp.reset, point, jnp.zeros_like(q).at[dst].add(w))
        acts = _actions(issued, inp.t, dst, last_reset, d)
        cand = jax.vmap(lambda s, a: _call(step, inp.x, s, a))(_take(branches, src), acts)
        cond = jnp.where(onto, w[None, :], 0.0)
        mass = cond.sum(axis=1, keepdims=True)
        # Ages of zero probability get uniform weights over their pairs (their states are unused).
        cond = jnp.where(mass > 0, cond / jnp.where(mass > 0, mass, 1.0), uniform.astype(w.dtype))
        new = jax.vmap(lambda c: _split(_call(merge, inp.x, cand, c))[0])(cond)
        out = _call(merge, inp.x, new, q_new)
        since = jnp.where(restart, 1, since + 1)
        return (new, q_new, _split(out)[0], since, last_reset), out

    carry = (
        _broadcast(state, d + 1),
        law0,
        state,
        jnp.zeros((), jnp.int32),
        jnp.asarray(NO_RESET, jnp.int32),
    )
    return jax.lax.scan(one_step, carry, steps)[1]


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
    if (value := concrete(age)) is not None and (value.min() < 0 or value.max() > dmax):
        raise ValueError(f"init_age must be in 0..{dmax} (dmax_a), got {value.tolist()}")
    return age.astype(jnp.int32)


def _state_bytes(state: Any, batched: bool) -> int:
    """Bytes of one (unbatched) state."""
    total = 0
    for leaf in jax.tree.leaves(state):
        shape = np.shape(leaf)[1:] if batched else np.shape(leaf)
        total += int(np.prod(shape)) * np.dtype(jnp.result_type(leaf)).itemsize
    return total


def _check_steps(name: str, value: Any, batch: int | None, horizon: int, kind: str) -> jax.Array:
    arr = jnp.asarray(value)
    want = (horizon,) if batch is None else (batch, horizon)
    if arr.shape != want:
        raise ValueError(f"{name} must have shape {want}, got {arr.shape}")
    if kind == "bool" and arr.dtype != jnp.bool_:
        raise ValueError(f"{name} must be boolean, got dtype {arr.dtype}")
    if kind == "int" and not jnp.issubdtype(arr.dtype, jnp.integer):
        raise ValueError(f"{name} must be integer ages (-1: unknown), got dtype {arr.dtype}")
    return arr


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
    inputs: Any = None,
    resets: jax.Array | None = None,
    reports: jax.Array | None = None,
    reset_state: Any = None,
    memory_limit: int = DEFAULT_MEMORY_LIMIT,
    for_gradients: bool = True,
    adapt: Adapt | None = None,
) -> tuple[Any, Any, jax.Array]:
    """The expected state after each of ``horizon`` imagination steps under random execution.

    Args:
      step: transition ``step(state, action) -> state`` on one (unbatched) state pytree, or
        ``step(state, action, x)`` when ``inputs`` are given; it may close over parameters
        (``jax.grad`` flows through it).
      state: start state pytree; leaves ``[...]``, or ``[B, ...]`` when ``issued`` is batched.
      issued: ``[dmax_a + horizon, A]`` or ``[B, dmax_a + horizon, A]`` issued actions, oldest
        first: step ``k`` executes ``issued[k + dmax_a - e]`` when the executed age is ``e``.
      pmf: ``[dmax_a + 1]`` action-delay pmf (e.g. ``delays.stats.pmf`` of the online estimate).
      horizon: ``T >= 1`` steps.
      K: merge period; ``K >= T`` expands the full tree. ``collapsed`` uses it only with
        ``reports`` (the period at which a known report restarts it).
      model: ``"exact"`` (default: this project's extension, the exact law of the executed age
        under per-message delays, as ``DelayedDreamer`` and ``experiments.train`` use),
        ``"paper"`` (Eq. 4, 7-8 as published) or ``"collapsed"`` (see the module docstring).
      merge: ``merge(states, weights) -> state`` (``merge(states, weights, x)`` with ``inputs``)
        rebuilding a state from branches ``[n, ...]`` and their probabilities ``[n]`` (summing
        to one; padding branches get weight 0); default ``weighted_mean``. It may return
        ``Merged(state, extra)``: ``extra`` is stacked per step beside the states.
      init_age: executed age at the step before step 0, in ``0..dmax_a`` (int, or ``[B]`` when
        batched); ``None``: stationary. Checked when concrete; a traced value must be in range.
      inputs: optional per-step inputs (observation tokens, keys...), a pytree of ``[T, ...]``
        (``[B, T, ...]`` batched) leaves; step ``k``'s slice goes to ``step`` and ``merge``.
      resets: optional bool ``[T]`` (``[B, T]``): step ``k`` starts an episode. The tree restarts
        there: every branch steps from ``reset_state`` (default: zeros), the actions issued
        before (``issued[<= k + dmax_a]``) are the default zeros, and the age law restarts as a
        point mass at 0 for the step itself (``delays.executed_age_from_start``). The blocks are
        aligned so that one starts at the first reset (the block before it is shortened); a
        later reset in the same horizon starts a new block early.
      reports: optional int ``[T]`` (``[B, T]``): ``e_{k-1}`` when known (the executor's report,
        e.g. a replay record's ``prev_age``), ``-1`` if not; a block that starts at a known
        report starts its age law there instead of from the carried marginal.
      reset_state: the state an episode starts from (one unbatched state), with ``resets``.
      memory_limit: bytes of branch states allowed; checked before tracing. The estimate counts
        the states reverse-mode differentiation keeps (``for_gradients=True``, the training use)
        or those alive at once in a forward pass (``False``). A ``jax.vmap`` applied on top hides
        the batch from it: pass the batch in ``issued`` instead.
      for_gradients: which of the two estimates ``memory_limit`` applies to.
      adapt: optional ``adapt(children, probs) -> bool scalar`` (``paper``/``exact`` only; e.g.
        ``spread_below``), called at every step of a block but its last, after the step's
        branches ``[n, ...]`` and probabilities ``[n]`` are formed and merged (the step's output
        is unchanged). Where it is true (traced, per batch element), every branch's state is
        replaced by the step's merged state, keeping the branches' ages and probabilities: the
        rest of the block expands from the merged state with the carried age law, as a merge
        with restart would, except that a known report is not re-read there. It changes the
        result, not the cost: the branch count is that of ``K`` and nothing is saved under
        ``jit``.

    Returns:
      ``(per_step, last, branch_counts)``: the expected states stacked ``[T, ...]`` (``[B, T, ...]``
      if batched; ``Merged(states, extras)`` when ``merge`` returns ``Merged``), the last state
      (``[...]`` / ``[B, ...]``), and int32 ``[T]`` branches alive after each step without
      resets.

    Raises:
      ValueError: for a bad configuration, mismatched shapes, or a tree over ``memory_limit``.
    """
    pmf = jnp.asarray(pmf)
    if pmf.ndim != 1:
        raise ValueError(f"pmf must be [dmax_a + 1], got shape {pmf.shape}")
    if (value := concrete(pmf)) is not None:
        validate_pmf(value)
    if adapt is not None and model == "collapsed":
        raise ValueError(
            "adapt is not supported with model 'collapsed': it already merges every step"
        )
    if adapt is not None and not callable(adapt):
        raise ValueError(f"adapt must be callable (children, probs) -> bool, got {adapt!r}")
    dmax = pmf.shape[0] - 1
    plan = expected_latent_plan(dmax, horizon=horizon, K=K, model=model)
    issued = jnp.asarray(issued)
    if issued.ndim not in (2, 3) or issued.shape[-2] != dmax + horizon:
        raise ValueError(
            f"issued must be [dmax_a + horizon, A] = [{dmax + horizon}, A] (or batched "
            f"[B, {dmax + horizon}, A]) for dmax_a={dmax}, horizon={horizon}; got {issued.shape}"
        )
    batched = issued.ndim == 3
    batch = issued.shape[0] if batched else None
    if batched:
        bad = [
            x.shape for x in jax.tree.leaves(state) if x.ndim == 0 or x.shape[0] != issued.shape[0]
        ]
        if bad:
            raise ValueError(
                f"batched issued [B={issued.shape[0]}, ...] needs state leaves [B, ...]; got {bad}"
            )
    lead = (horizon,) if batch is None else (batch, horizon)
    bad = [x.shape for x in jax.tree.leaves(inputs) if tuple(x.shape[: len(lead)]) != lead]
    if bad:
        raise ValueError(f"inputs leaves must lead with {lead} ([B, T] or [T]); got {bad}")
    if resets is not None:
        resets = _check_steps("resets", resets, batch, horizon, "bool")
    if reports is not None:
        reports = _check_steps("reports", reports, batch, horizon, "int").astype(jnp.int32)
    length = min(K, horizon)
    shifted = resets is not None and model != "collapsed" and length > 1
    check = plan
    if shifted:  # one more (partly padding) block for the alignment to the first reset
        check = expected_latent_plan(dmax, horizon=horizon + length - 1, K=length, model=model)
    _check_memory(check, _state_bytes(state, batched) * (batch or 1), memory_limit, for_gradients)
    if init_age is not None:
        init_age = _check_init_age(init_age, dmax, batch)
    merge = weighted_mean if merge is None else merge
    if reset_state is None:
        single = jax.tree.map(lambda x: x[0], state) if batched else state
        reset_state = jax.tree.map(jnp.zeros_like, single)

    def one(s, acts, age, x, rst, rep):
        law0 = _age_law_before_start(pmf, age)
        t = jnp.arange(horizon, dtype=jnp.int32)
        rst = jnp.zeros(horizon, bool) if rst is None else rst
        rep = jnp.full(horizon, -1, jnp.int32) if rep is None else rep
        if model == "collapsed":
            steps = _Steps(t, x, rst, rep)
            return _collapse(step, merge, s, acts, pmf, plan, law0, steps, reset_state)
        if not shifted:
            steps = _Steps(t, x, rst, rep)
            static = resets is None
            return _tree(step, merge, s, acts, pmf, plan, law0, steps, reset_state, static, adapt)
        # Shift so that a block starts at the first reset; padding steps in front (t < 0) and
        # behind (t >= T) are dropped.
        first = jnp.where(rst.any(), jnp.argmax(rst), 0).astype(jnp.int32)
        pad = (-first) % length
        grid = jnp.arange(horizon + length - 1, dtype=jnp.int32) - pad
        idx = jnp.clip(grid, 0, horizon - 1)
        real = (grid >= 0) & (grid < horizon)
        steps = _Steps(
            grid,
            jax.tree.map(lambda v: v[idx], x),
            rst[idx] & real,
            jnp.where(real, rep[idx], -1),
        )
        outs = _tree(step, merge, s, acts, pmf, plan, law0, steps, reset_state, False, adapt)
        return jax.tree.map(lambda v: jax.lax.dynamic_slice_in_dim(v, pad, horizon), outs)

    if batched:
        axis = lambda v: None if v is None or jnp.ndim(v) == 0 else 0  # noqa: E731
        in_axes = (0, 0, axis(init_age), None if inputs is None else 0, axis(resets), axis(reports))
        per_step = jax.vmap(one, in_axes=in_axes)(state, issued, init_age, inputs, resets, reports)
        pick = lambda v: v[:, -1]  # noqa: E731
    else:
        per_step = one(state, issued, init_age, inputs, resets, reports)
        pick = lambda v: v[-1]  # noqa: E731
    last = jax.tree.map(pick, _split(per_step)[0])
    return per_step, last, jnp.asarray(plan.branch_counts, jnp.int32)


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
