"""The ``collapsed`` model (ours): one branch per current executed age, rebuilt every step from
the age transitions (an interacting-multiple-model filter)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from delayjax.delays import execution
from delayjax.expected.branches import (
    NO_RESET,
    Steps,
    call_with,
    executed_actions,
    tree_broadcast,
    tree_take,
    tree_where,
)
from delayjax.expected.merge import split_merged
from delayjax.expected.plan import BranchPlan, collapsed_pairs


def collapse(step, merge, state, issued, pmf, plan: BranchPlan, law0, steps: Steps, reset_state,
             remat: bool = False):  # fmt: skip
    """``collapsed``: one branch per current age, rebuilt every step from the reachable
    transitions ``a -> b`` (``b <= a + 1``). A restart (step 0, a reset, or every ``K`` steps at
    a known report) starts every branch from one state. A known report ``e_{t-1}`` sets the age
    law at every step. ``remat``: each step is recomputed in the backward pass
    (``jax.checkpoint``). Returns the outputs ``[T, ...]`` and bool ``[T]``: the step's report
    has probability zero under the law before it."""
    d, K = plan.dmax, plan.K
    trans = execution.executed_age_transition(pmf)
    src, dst = collapsed_pairs(d)
    onto = jnp.asarray(dst[None, :] == np.arange(d + 1)[:, None])  # [d + 1, pairs]
    uniform = onto / onto.sum(1, keepdims=True)
    point = jax.nn.one_hot(0, d + 1, dtype=law0.dtype)

    def one_step(carry, inp: Steps):
        branches, q, merged, since, last_reset = carry
        known = inp.report >= 0
        restart = (inp.t == 0) | inp.reset | (known & (since >= K))
        source = tree_where(inp.reset, reset_state, tree_where(inp.t == 0, state, merged))
        law = jnp.where(inp.t == 0, law0, q)  # of e_{t-1}
        reported = jax.nn.one_hot(jnp.maximum(inp.report, 0), d + 1, dtype=q.dtype)
        bad = known & ~inp.reset & (jnp.sum(reported * law) <= 0)
        branches = tree_where(restart, tree_broadcast(source, d + 1), branches)
        # A known report conditions the age law at every step; the branches are already the
        # states given each age, so only a restart (every K steps) replaces them by their mean.
        q = jnp.where(known & ~bad, reported, law)
        last_reset = jnp.where(inp.reset, inp.t, last_reset)
        w = q[src] * trans[src, dst]  # joint P(e_{t-1} = a, e_t = b) per pair
        q_new = jnp.where(inp.reset, point, jnp.zeros_like(q).at[dst].add(w))
        acts = executed_actions(issued, inp.t, dst, last_reset, d)
        cand = jax.vmap(lambda s, a: call_with(step, inp.x, s, a))(tree_take(branches, src), acts)
        cond = jnp.where(onto, w[None, :], 0.0)
        mass = cond.sum(axis=1, keepdims=True)
        # Ages of zero probability get uniform weights over their pairs (their states are unused).
        cond = jnp.where(mass > 0, cond / jnp.where(mass > 0, mass, 1.0), uniform.astype(w.dtype))
        new = jax.vmap(lambda c: split_merged(call_with(merge, inp.x, cand, c))[0])(cond)
        out = call_with(merge, inp.x, new, q_new)
        since = jnp.where(restart, 1, since + 1)
        return (new, q_new, split_merged(out)[0], since, last_reset), (out, bad)

    carry = (
        tree_broadcast(state, d + 1),
        law0,
        state,
        jnp.zeros((), jnp.int32),
        jnp.asarray(NO_RESET, jnp.int32),
    )
    return jax.lax.scan(jax.checkpoint(one_step) if remat else one_step, carry, steps)[1]
