"""The command-line grammar of a delay law, in plain Python (no JAX, no numpy): ``uniform:8``,
``constant:3``, ``geometric:6:0.35``, ``pmf:0.2,0.5,0.3``.

:func:`read_spec` checks a spec and returns its form and arguments (:class:`DelaySpec`);
``delayjax.delays.parse`` builds the pmf from them with the library's constructors, and a
command line refuses a bad spec with the same message before JAX or numpy load.
"""

from __future__ import annotations

import math
from typing import NamedTuple

SPEC_FORMS = "uniform:DMAX, constant:D, geometric:DMAX:P, or pmf:P0,P1,...,PDMAX"
#: How far a pmf's sum may be from one.
PMF_TOLERANCE = 1e-6


class DelaySpec(NamedTuple):
    """A checked spec: its ``form`` (``uniform``, ``constant``, ``geometric``, ``pmf``), its
    arguments (``(dmax,)``, ``(delay,)``, ``(dmax, p)``, the probabilities) and ``dmax``, the
    largest delay of its law (agent steps)."""

    form: str
    args: tuple
    dmax: int


def _steps(text: str, name: str) -> int:
    value = int(text)
    if value < 0:
        raise ValueError(f"{name} must be a non-negative integer number of steps, got {value}")
    return value


def check_probabilities(p: list[float]) -> None:
    """``ValueError`` unless ``p`` is a pmf over ``0..len(p) - 1`` (finite, non-negative, summing
    to one within :data:`PMF_TOLERANCE`), naming the delays that break it."""
    bad = [d for d, x in enumerate(p) if not math.isfinite(x)]
    if bad:
        raise ValueError(f"delay pmf has non-finite entries at delays {bad}")
    bad = [d for d, x in enumerate(p) if x < 0]
    if bad:
        raise ValueError(f"delay pmf has negative entries at delays {bad}")
    total = math.fsum(p)
    if abs(total - 1.0) > PMF_TOLERANCE:
        raise ValueError(f"delay pmf sums to {total!r}, not 1 (tolerance {PMF_TOLERANCE})")


def read_spec(spec: str) -> DelaySpec:
    """The form and arguments of a delay spec (:data:`SPEC_FORMS`), every argument checked.
    Raises ``ValueError`` naming the spec and what is wrong with it, or the valid forms."""
    form, _, rest = str(spec).strip().partition(":")
    args = rest.split(":") if rest else []
    try:
        if form in ("uniform", "constant") and len(args) == 1:
            n = _steps(args[0], "dmax" if form == "uniform" else "delay")
            return DelaySpec(form, (n,), n)
        if form == "geometric" and len(args) == 2:
            int(args[0]), float(args[1])  # both convert before dmax is checked
            dmax, p = _steps(args[0], "dmax"), float(args[1])
            if not 0.0 < p <= 1.0:
                raise ValueError(
                    f"geometric delay needs an arrival probability p in (0, 1], got {p!r}"
                )
            return DelaySpec(form, (dmax, p), dmax)
        if form == "pmf" and len(args) == 1:
            p = [float(x) for x in args[0].split(",")]
            check_probabilities(p)
            return DelaySpec(form, tuple(p), len(p) - 1)
    except ValueError as err:
        raise ValueError(f"bad delay spec {spec!r}: {err}") from None
    raise ValueError(f"bad delay spec {spec!r}; valid forms: {SPEC_FORMS}")


__all__ = ["PMF_TOLERANCE", "SPEC_FORMS", "DelaySpec", "check_probabilities", "read_spec"]
