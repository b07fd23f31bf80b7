"""Executor reports of a sampled execution, for tests that pass ``reports`` to the filters."""

from __future__ import annotations

import numpy as np


def age_chain(pmf: np.ndarray) -> np.ndarray:
    """``P[a, b] = P(e_{k+1} = b | e_k = a)`` of the exact model, written out in float64."""
    d = pmf.size - 1
    F = np.cumsum(pmf)
    P = np.zeros((d + 1, d + 1))
    for a in range(d + 1):
        P[a, : a + 1] = pmf[: a + 1]
        if a < d:
            P[a, a + 1] = 1 - F[a]
    return P


def true_reports(rng, pmf, T, init_age, resets, share=0.5) -> np.ndarray:
    """int ``[T]``: ages drawn from the exact chain from ``e_{-1} = init_age`` (``None``: from
    age 0 run ``dmax`` steps), 0 at a reset; each ``e_{k-1}`` revealed with probability
    ``share``, else -1. Every report is then possible under the pmf."""
    pmf = np.asarray(pmf, np.float64)
    P = age_chain(pmf)
    prev = init_age
    if prev is None:
        prev = 0
        for _ in range(pmf.size):
            prev = rng.choice(pmf.size, p=P[prev])
    reports = np.full(T, -1)
    for k in range(T):
        if rng.random() < share:
            reports[k] = prev
        prev = 0 if resets[k] else rng.choice(pmf.size, p=P[prev])
    return reports
