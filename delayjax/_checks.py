"""Argument checks shared across the library: integer counts, and concrete-or-traced values.

``positive_int`` and ``nonnegative_int`` validate a count (a size, a horizon, a number of
steps) and return it as a Python ``int``; a bool is never a count, although ``bool`` subclasses
``int``. ``numpy=False`` keeps a site's stricter rule of Python ints only (the hashable config
dataclasses, whose fields are stored as given). ``concrete`` tells a value that can be checked on
the host from one that is traced under ``jit``, ``vmap`` or ``grad``.
"""

from __future__ import annotations

import numbers

import numpy as np


def is_int(value: object, *, numpy: bool = True) -> bool:
    """Whether ``value`` is an integer and not a bool.

    Args:
      value: anything.
      numpy: also accept numpy integers (any ``numbers.Integral``, e.g. ``np.int64``); with
        ``False``, Python ints only.
    """
    if isinstance(value, bool):  # np.bool_ is not numbers.Integral, so this is the only bool
        return False
    return isinstance(value, numbers.Integral if numpy else int)


def _describe(what: str, numpy: bool) -> str:
    return what if numpy else f"{what} (a Python int)"


def positive_int(
    value: object, name: str, *, what: str = "a positive integer", numpy: bool = True
) -> int:
    """``value`` as a Python int, or ``ValueError`` unless it is an integer ``>= 1``.

    Args:
      value: the argument to check.
      name: its name, for the message ``"{name} must be {what}, got {value!r}"``.
      what: the requirement as the message states it (e.g. ``"a positive integer number of
        steps"``).
      numpy: accept numpy integers too (see ``is_int``).

    Raises:
      ValueError: for a bool, a non-integer (also ``2.0``), or a value below 1.
    """
    if not is_int(value, numpy=numpy) or value < 1:
        raise ValueError(f"{name} must be {_describe(what, numpy)}, got {value!r}")
    return int(value)


def nonnegative_int(
    value: object, name: str, *, what: str = "a non-negative integer", numpy: bool = True
) -> int:
    """``value`` as a Python int, or ``ValueError`` unless it is an integer ``>= 0``.

    As ``positive_int``, with 0 accepted.
    """
    if not is_int(value, numpy=numpy) or value < 0:
        raise ValueError(f"{name} must be {_describe(what, numpy)}, got {value!r}")
    return int(value)


def boolean(value: object, name: str) -> bool:
    """``value`` unless it is not ``True`` or ``False`` (``ValueError`` naming ``name``)."""
    if not isinstance(value, bool):
        raise ValueError(f"{name} must be True or False, got {value!r}")
    return value


def concrete(x: object) -> np.ndarray | None:
    """``x`` as numpy if it is a concrete value, ``None`` if it is a tracer.

    A tracer (under ``jit``, ``vmap`` or ``grad``) has no value on the host: its checks are left
    to the caller's documented traced behaviour.
    """
    import jax  # here, so that the integer checks serve modules that import no JAX

    try:
        return np.asarray(x)
    except jax.errors.TracerArrayConversionError:
        return None
