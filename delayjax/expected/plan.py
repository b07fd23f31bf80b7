"""The static plan of an ``expected_latent`` configuration: its branch counts, block layout and
age trees, computed in numpy before tracing, and the memory check built on it."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from delayjax._checks import positive_int
from delayjax.delays import execution
from delayjax.delays.distributions import check_dmax
from delayjax.delays.execution import AgeTreeLevel
from delayjax.options import EXPECTED_MODELS

ExpectedModel = Literal["paper", "exact", "collapsed"]
DEFAULT_MEMORY_LIMIT = 4 * 2**30  # bytes of branch states alive at once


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


def collapsed_pairs(dmax: int) -> tuple[np.ndarray, np.ndarray]:
    """The reachable age transitions ``a -> b`` (``b <= a + 1``) as ``(src, dst)`` int32 arrays."""
    ages = range(dmax + 1)
    src = np.concatenate([np.full(min(a + 1, dmax) + 1, a) for a in ages]).astype(np.int32)
    dst = np.concatenate([np.arange(min(a + 1, dmax) + 1) for a in ages]).astype(np.int32)
    return src, dst


@functools.lru_cache(maxsize=256)
def block_levels(model: str, dmax: int, length: int) -> tuple[AgeTreeLevel, ...]:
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
        pairs = collapsed_pairs(dmax)[0].size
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


def check_memory(plan: BranchPlan, bytes_per_state: int, limit: int, for_gradients: bool) -> None:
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
