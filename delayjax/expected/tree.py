"""The ``paper``/``exact`` models: the tree of age paths of one batch element, expanded level by
level in merge blocks, and the path probabilities of its branches."""

from __future__ import annotations

import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays import execution
from delayjax.expected.branches import (
    NO_RESET,
    Steps,
    age_law_before_start,
    call_with,
    executed_actions,
    tree_broadcast,
    tree_take,
    tree_where,
)
from delayjax.expected.merge import Adapt, split_merged
from delayjax.expected.plan import BranchPlan, block_levels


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
        before = age_law_before_start(pmf, init_age)
    out = []
    for _, length in plan.blocks:
        levels = block_levels(plan.model, dmax, length)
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
    levels = block_levels(model, dmax, length)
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


def expand_tree(step, merge, state, issued, pmf, plan: BranchPlan, law0, steps: Steps, reset_state,
                static: bool, adapt: Adapt | None = None, remat: bool = False) -> Any:  # fmt: skip
    """``paper``/``exact`` over the step grid ``steps`` ``[S]`` in blocks of ``min(K, T)``
    levels. ``static``: no resets (every block's depth is its level). ``adapt``: at every level
    but a block's last, a true ``adapt(children, probs)`` replaces the frontier's states by the
    step's merged state (ages and probabilities kept). ``remat``: each block is recomputed in
    the backward pass (``jax.checkpoint``) rather than its branches kept.

    A known report ``e_{t-1}`` conditions every level: at a block's first level it replaces the
    carried age law (``exact``); at an inner level it keeps the paths whose age at ``t - 1``
    agrees, renormalised. Returns the per-step outputs ``[S, ...]`` of ``merge`` and bool
    ``[S]``: the step's report contradicts every path (probability zero)."""
    d, T = plan.dmax, plan.horizon
    length = min(plan.K, T)
    tables = _depth_tables(plan.model, d, length)
    if plan.model == "paper":
        marginal = execution.executed_age_marginal(pmf, "paper")
    else:
        trans = execution.executed_age_transition(pmf)

    def first_weights(inp: Steps, law: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``[d + 1]`` probabilities of the ages of a restarted tree's first step, and whether
        its report ``e_{t-1}`` has probability zero under the age law before it."""
        before = marginal if plan.model == "paper" else law
        known = inp.report >= 0
        point = jax.nn.one_hot(jnp.maximum(inp.report, 0), d + 1, dtype=before.dtype)
        w = marginal if plan.model == "paper" else jnp.where(known, point, law) @ trans
        bad = known & ~inp.reset & (jnp.sum(point * before) <= 0)
        return jnp.where(inp.reset, jax.nn.one_hot(0, d + 1, dtype=w.dtype), w), bad

    def condition(probs, parent_ages, inp: Steps, restart) -> tuple[jax.Array, jax.Array]:
        """Path probabilities given the report ``e_{t-1}`` (the parent's age), renormalised;
        unchanged where it is unknown, where the level restarts (its first weights read it),
        or where it contradicts every path (then flagged: the caller raises)."""
        use = (inp.report >= 0) & ~restart
        kept = jnp.where(parent_ages == inp.report, probs, 0.0)
        mass = kept.sum()
        bad = use & (mass <= 0)
        kept = kept / jnp.where(mass > 0, mass, 1.0)
        return jnp.where(use & ~bad, kept, probs), bad

    def block(carry, inputs: Steps):
        start, law, last_reset = carry
        outs, flags, frontier = [], [], None
        n_levels = inputs.t.shape[0]
        for m in range(n_levels):
            inp = tree_take(inputs, m)
            last_reset = jnp.where(inp.reset, inp.t, last_reset)
            if static:
                src = start
                ages, parent, valid = (v[m] for v in tables[m])
            else:
                src = tree_where(inp.reset, reset_state, start)
                restart = (m == 0) | inp.reset | (inp.t <= 0)
                depth = jnp.where(restart, 0, frontier[3] + 1) if m else jnp.zeros((), jnp.int32)
                ages, parent, valid = (jnp.asarray(v)[depth] for v in tables[m])
            acts = executed_actions(issued, inp.t, ages, last_reset, d)
            w_first, bad = first_weights(inp, law)
            if static and m == 0:
                children = jax.vmap(lambda a, s=src, x=inp.x: call_with(step, x, s, a))(acts)
                probs = w_first[ages]
            else:
                src_n = tree_broadcast(src, ages.shape[0])
                if m:
                    states, p_prev, ages_prev = frontier[:3]
                    gathered = tree_take(states, parent)
                    parents = gathered if static else tree_where(depth == 0, src_n, gathered)
                    if plan.model == "paper":
                        p_age = marginal[ages]
                    else:
                        p_age = trans[ages_prev[parent], ages]
                    p_cont = p_prev[parent] * p_age
                    probs = p_cont if static else jnp.where(depth == 0, w_first[ages], p_cont)
                else:
                    parents, probs = src_n, w_first[ages]
                children = jax.vmap(lambda s, a, x=inp.x: call_with(step, x, s, a))(parents, acts)
            probs = probs * jnp.asarray(valid, probs.dtype)
            if m:  # inner levels read the report too: K > 1 is never less informed than K = 1
                restart = jnp.asarray(False) if static else depth == 0
                probs, bad_inner = condition(probs, frontier[2][parent], inp, restart)
                bad = jnp.where(restart, bad, bad_inner)
            flags.append(bad & (inp.t >= 0))
            outs.append(call_with(merge, inp.x, children, probs))
            if adapt is not None and m < n_levels - 1:  # the block's last level merges anyway
                children = _adapt_merge(adapt, children, probs, split_merged(outs[-1])[0])
            frontier = (children, probs, ages, None if static else depth)
        last_state = split_merged(outs[-1])[0]
        law = jnp.zeros(d + 1, frontier[1].dtype).at[frontier[2]].add(frontier[1])
        stacked = jax.tree.map(lambda *v: jnp.stack(v), *outs)
        return (last_state, law, last_reset), (stacked, jnp.stack(flags))

    if remat:
        block = jax.checkpoint(block)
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
