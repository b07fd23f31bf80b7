"""What the tree expansion and the collapsed filter share: the per-step inputs ``Steps``, the age
law before step 0, each branch's executed action, and small pytree helpers over branches."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from delayjax.delays import execution

Step = Callable[[Any, jax.Array], Any]

NO_RESET = -(2**30)  # "last reset" before any reset: masks no action


class Steps(NamedTuple):
    """Per-step inputs of one element on the (shifted) step grid ``[S]``."""

    t: jax.Array  # int32 step index; outside 0..T-1 a padding step whose output is dropped
    x: Any  # the caller's inputs of step t (or None)
    reset: jax.Array  # bool: step t starts an episode
    report: jax.Array  # int32: e_{t-1} if known, else -1


def age_law_before_start(pmf: jax.Array, init_age: jax.Array | None) -> jax.Array:
    """Law of ``e_{-1}``: a point mass at the reported age, else the stationary marginal."""
    if init_age is None:
        return execution.executed_age_marginal(pmf, "exact")
    return jax.nn.one_hot(init_age, pmf.shape[-1], dtype=jnp.asarray(pmf).dtype)


def executed_actions(
    issued: jax.Array, t: jax.Array, ages: Any, last_reset: Any, dmax: int
) -> jax.Array:
    """Each branch's executed action ``issued[t + dmax - age]``; those issued before the
    episode's start (at or before step ``last_reset``) are the default action, zeros."""
    idx = t + dmax - jnp.asarray(ages)
    acts = issued[jnp.clip(idx, 0, issued.shape[0] - 1)]
    return jnp.where((idx <= last_reset + dmax)[:, None], jnp.zeros_like(acts), acts)


def call_with(fn: Callable, x: Any, *args: Any) -> Any:
    """``fn(*args)``, with the step's inputs ``x`` appended when there are any."""
    return fn(*args) if x is None else fn(*args, x)


def tree_take(tree: Any, idx: Any) -> Any:
    """Every leaf indexed by ``idx`` along its leading (branch) axis."""
    return jax.tree.map(lambda v: v[idx], tree)


def tree_broadcast(tree: Any, n: int) -> Any:
    """``n`` copies of one state, stacked along a new leading axis."""
    return jax.tree.map(lambda v: jnp.broadcast_to(v, (n, *v.shape)), tree)


def tree_where(cond: jax.Array, a: Any, b: Any) -> Any:
    """Leaf-wise ``jnp.where(cond, a, b)`` over two pytrees of one structure."""
    return jax.tree.map(lambda u, v: jnp.where(cond, u, v), a, b)
