"""Shared Monte Carlo acceptance rule for frequency tests."""

from __future__ import annotations

from statistics import NormalDist

import numpy as np


def assert_frequencies_match(freq: np.ndarray, p: np.ndarray, n: int, alpha: float = 1e-3) -> None:
    """Every cell within ``z`` binomial standard errors of the model plus one count.

    ``z = max(4, Bonferroni z for a family-wise false-failure rate alpha over the cells)``, so the
    check is at least "within 4 SE" and does not grow flaky with hundreds of cells; the one-count
    continuity term keeps cells of probability ~1/n from failing on a single draw.
    """
    freq, p = np.asarray(freq, np.float64), np.asarray(p, np.float64)
    z = max(4.0, NormalDist().inv_cdf(1 - alpha / (2 * p.size)))
    se = np.sqrt(p * (1 - p) / n)
    bad = np.abs(freq - p) > z * se + 1.0 / n
    assert not np.any(bad), (
        f"frequencies {freq[bad]} vs model {p[bad]} ({z:.1f} SE = {z * se[bad]})"
    )
