"""Means and 95% intervals over seeds (Student's t), unpaired and paired by seed, and their
text: what the fidelity report and its ceiling block judge with."""

from __future__ import annotations

import numpy as np

#: Student's t 0.975 quantiles for 1..10 degrees of freedom (where scipy is missing).
T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228)


def t_quantile(df: int) -> float:
    """Student's t 0.975 quantile with ``df`` degrees of freedom."""
    try:
        from scipy.stats import t as student
    except ImportError:  # e.g. on an accelerator image without scipy
        return T975[df - 1] if df <= len(T975) else 1.96
    return float(student.ppf(0.975, df))


def interval(values) -> tuple[float, float]:
    """``(mean, half-width of the 95% t interval)`` of per-seed values (0 for one seed)."""
    x = np.asarray(values, np.float64)
    if x.size < 2:
        return float(x.mean()), 0.0
    half = t_quantile(x.size - 1) * x.std(ddof=1) / np.sqrt(x.size)
    return float(x.mean()), float(half)


def below(a, b) -> bool:
    """The 95% interval of ``a`` lies entirely below that of ``b``."""
    (ma, ha), (mb, hb) = interval(a), interval(b)
    return ma + ha < mb - hb


def paired(a, b) -> tuple[float, float]:
    """``(mean, half-width)`` of the 95% t interval of the per-seed differences ``a - b``.

    Every variant trains seed ``s`` from the same initial key on the same windows, so the
    difference removes what the seeds share (initialisation, data order): a paired test."""
    x, y = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"paired: per-seed values of different shapes {x.shape} and {y.shape}")
    return interval(x - y)


def paired_sign(a, b) -> int:
    """``-1`` where the whole paired interval of ``a - b`` is below zero, ``1`` above, else 0."""
    m, h = paired(a, b)
    return -1 if m + h < 0 else 1 if m - h > 0 else 0


def paired_mark(a, b) -> str:
    """``a - b`` as ``mean ± half``, with ``▼`` where the whole interval is below zero (``a``
    lower) and ``▲`` where it is above."""
    m, h = paired(a, b)
    return f"{m:+.3g} ± {h:.2g}" + {-1: " ▼", 0: "", 1: " ▲"}[paired_sign(a, b)]


def fmt(values, bold: bool = False, digits: int = 3) -> str:
    if values is None:
        return "-"
    m, h = interval(values)
    text = f"{m:.{digits}g} ± {h:.2g}"
    return f"**{text}**" if bold else text


__all__ = ["below", "fmt", "interval", "paired", "paired_mark", "paired_sign", "t_quantile"]
