"""``DelayConfig``: the delay laws of the observation and action channels, validated.

A delay is a whole number of agent steps (one ``DelayedEnv.step`` call each), given as a
constant or as a pmf over ``0..dmax``; the semantics are in ``delayjax.delays.wrapper``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import jax
import numpy as np

from delayjax.delays.distributions import check_dmax, constant, validate_pmf

Mode = Literal["per_message", "per_episode"]
MODES = ("per_message", "per_episode")

DelaySpec = int | Sequence[float] | np.ndarray | jax.Array


MAX_DELAY = 1000  # agent steps; a larger dmax is almost surely a units mistake


def _as_pmf(spec: DelaySpec, dmax: int | None, channel: str) -> tuple[float, ...]:
    """A constant delay (an integer, also a 0-d array) or a pmf, validated, as a hashable tuple."""
    if np.ndim(spec) == 0:
        value = np.asarray(spec).item()
        if isinstance(value, bool) or not float(value).is_integer():
            raise ValueError(f"{channel} delay must be a whole number of steps, got {spec!r}")
        value = int(value)
        if value < 0:
            raise ValueError(f"{channel} delay must be non-negative, got {value}")
        if dmax is not None and value > dmax:
            raise ValueError(f"{channel} delay: constant delay {value} exceeds dmax={dmax}")
        if value > MAX_DELAY:
            raise ValueError(f"{channel} delay: {value} exceeds {MAX_DELAY} agent steps")
        spec = constant(value, dmax)
    try:
        pmf = tuple(float(p) for p in validate_pmf(spec, dmax))
    except ValueError as err:
        raise ValueError(f"{channel} delay: {err}") from None
    if len(pmf) - 1 > MAX_DELAY:
        raise ValueError(f"{channel} delay: dmax={len(pmf) - 1} exceeds {MAX_DELAY} agent steps")
    return pmf


@dataclass(frozen=True)
class DelayConfig:
    """Delay laws of both channels, validated at construction.

    Attributes:
      obs_delay: observation delay ``D_o``: an int (constant) or a pmf over ``0..dmax_o``.
      action_delay: action delay ``D_a``: an int or a pmf over ``0..dmax_a``.
      obs_mode / action_mode: ``"per_message"`` (a fresh delay for every message) or
        ``"per_episode"`` (one delay per episode).
      dmax_obs / dmax_action: optional; if given they must match the pmfs' lengths.
    """

    obs_delay: DelaySpec = 0
    action_delay: DelaySpec = 0
    obs_mode: Mode = "per_message"
    action_mode: Mode = "per_message"
    dmax_obs: int | None = None
    dmax_action: int | None = None

    def __post_init__(self) -> None:
        for name in ("dmax_obs", "dmax_action"):
            if getattr(self, name) is not None:
                check_dmax(getattr(self, name), name)
        object.__setattr__(self, "obs_delay", _as_pmf(self.obs_delay, self.dmax_obs, "observation"))
        object.__setattr__(
            self, "action_delay", _as_pmf(self.action_delay, self.dmax_action, "action")
        )
        object.__setattr__(self, "dmax_obs", len(self.obs_delay) - 1)
        object.__setattr__(self, "dmax_action", len(self.action_delay) - 1)
        for name in ("obs_mode", "action_mode"):
            if getattr(self, name) not in MODES:
                raise ValueError(
                    f"{name}={getattr(self, name)!r} is not a delay mode; valid choices: "
                    f"{', '.join(MODES)}"
                )

    @property
    def buffer_size(self) -> int:
        """``N = dmax_o + dmax_a``: how many issued actions the agent's action buffer holds."""
        return self.dmax_obs + self.dmax_action
