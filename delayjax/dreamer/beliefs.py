"""Execution beliefs: what the world model assumes about the executed action at a step.

Under random action delays the action applied during step ``k`` is ``a_{k-e_k}`` for an unknown
executed age ``e_k`` (docs/design.md §2.1). The executor's report ``e_{k-1}`` comes with ``o_k``, so
a belief about ``e_k`` is a law conditioned on the last report. Beliefs:

* ``issued``: ``e_k = 0`` — the issued action is taken as executed (plain DreamerV3 on delays).
* ``mode``: one path, the most likely ages from the report (``delays.paths.most_likely_ages``).
* ``expected``: the whole law, ``one_hot(report) P^(i)`` ``i`` steps after the report under the
  ``exact`` chain (``collapsed`` uses the same one-step law), or the per-step Eq. 7-8 law under
  ``paper``; a transition then averages the branches (Eq. 2).
* ``executed``: the reported age itself, known in hindsight in the replay (training only).

Each belief is a small frozen strategy object (:data:`BELIEF` maps the names to them) with the
same three methods, which is all the delay-aware agent asks of it:

* ``path(pmf, report, horizon, model)``: the ages ``e_k .. e_{k+horizon-1}`` it assumes after
  each report ``e_{k-1}`` (int ``[n]``), ``[n, horizon]``; ``None`` for ``expected``, which
  follows no single path (the branch tree of ``delayjax.expected_latent``);
* ``laws(pmf, report, horizon, model)``: the law of each of those ages ``[n, horizon,
  dmax_a + 1]`` (one-hot for a path);
* ``reported(ages, reported, observed)``: ``ages`` with the reports known at the observed steps
  put in (only ``executed`` uses them).

``imagined`` is the belief imagination follows (``executed`` imagines with ``expected``: no
hindsight about steps not yet taken).

Actions of the ages ``dmax_a..0`` at a step are an *age window* ``[..., dmax_a + 1, A]``, oldest
first: age ``e`` is entry ``dmax_a - e``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import jax
import jax.numpy as jnp

from delayjax.delays import execution
from delayjax.delays.paths import most_likely_ages
from delayjax.dreamer.categorical import unimix
from delayjax.dreamer.rssm import RSSM, RSSMState
from delayjax.options import BELIEFS


def law_table(pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
    """Laws of ``e_k .. e_{k+horizon-1}`` given ``e_{k-1}``: ``[..., horizon, dmax_a + 1]``."""
    report = jnp.asarray(report, jnp.int32)
    if model == "paper":
        law = execution.executed_age_marginal(pmf, "paper")
        return jnp.broadcast_to(law, (*report.shape, horizon, law.shape[-1]))
    trans = execution.executed_age_transition(pmf)

    def body(power, _):
        power = power @ trans
        return power, power

    powers = jax.lax.scan(body, jnp.eye(trans.shape[0], dtype=trans.dtype), None, length=horizon)
    rows = powers[1][:, report]  # [horizon, ..., dmax + 1]
    return jnp.moveaxis(rows, 0, -2)


def most_likely_paths(pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
    """The ``mode`` belief: most likely ages ``e_k .. e_{k+horizon-1}`` given each report
    ``e_{k-1}`` (int ``[n]``), ``[n, horizon]`` (``collapsed`` follows the ``exact`` chain)."""
    chain = "paper" if model == "paper" else "exact"
    return jax.vmap(lambda r: most_likely_ages(pmf, horizon, model=chain, init_age=r))(report)


@dataclass(frozen=True)
class Issued:
    """``e_k = 0``: the issued action is taken as executed."""

    name: ClassVar[str] = "issued"
    tree: ClassVar[bool] = False

    @property
    def imagined(self) -> Issued:
        return self

    def path(self, pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
        return jnp.zeros((jnp.shape(report)[0], horizon), jnp.int32)

    def laws(self, pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
        return jax.nn.one_hot(self.path(pmf, report, horizon, model), pmf.shape[-1])

    def reported(
        self, ages: jax.Array, reported: jax.Array, observed: jax.Array | None = None
    ) -> jax.Array:
        """``ages``: this belief does not use the reports (``observed``: bool, where they are
        known; ``None``: everywhere)."""
        return ages


@dataclass(frozen=True)
class Mode(Issued):
    """The most likely ages from the report (:func:`most_likely_paths`)."""

    name: ClassVar[str] = "mode"

    def path(self, pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
        return most_likely_paths(pmf, report, horizon, model)


@dataclass(frozen=True)
class Expected(Issued):
    """The whole law of the age (:func:`law_table`); a transition averages the branches."""

    name: ClassVar[str] = "expected"
    tree: ClassVar[bool] = True

    def path(self, pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> None:
        return None

    def laws(self, pmf: jax.Array, report: jax.Array, horizon: int, model: str) -> jax.Array:
        return law_table(pmf, report, horizon, model)


@dataclass(frozen=True)
class Executed(Mode):
    """The reported age where it is known (every replayed step, in hindsight; the newest step
    of a decision); elsewhere the most likely path. Imagines with ``expected``."""

    name: ClassVar[str] = "executed"

    @property
    def imagined(self) -> Expected:
        return Expected()

    def reported(
        self, ages: jax.Array, reported: jax.Array, observed: jax.Array | None = None
    ) -> jax.Array:
        reported = jnp.asarray(reported, jnp.int32)
        if observed is None:
            return jnp.broadcast_to(reported, jnp.shape(ages))
        return jnp.where(observed, reported, ages)


#: The beliefs by name (``BELIEFS``, in that order).
BELIEF = {b.name: b for b in (Issued(), Mode(), Expected(), Executed())}


def mean_step(rssm: RSSM, params: Any):
    """``(state, action) -> state`` on one unbatched state whose ``z`` is a law: the next ``h``
    and the unimix prior of ``z`` (the transition ``expected_latent`` expands)."""

    def step(state: RSSMState, action: jax.Array) -> RSSMState:
        deter = rssm.core(params, state.deter[None], state.stoch[None], action[None])[0]
        probs = unimix(rssm.prior(params, deter), rssm.unimix)
        return RSSMState(deter, probs.astype(state.stoch.dtype))

    return step


def age_window(buffer: jax.Array, action: jax.Array, dmax_a: int) -> jax.Array:
    """The age window of the step that issues ``action`` ``[..., A]`` after the buffer
    ``[..., N, A]`` of earlier issued actions (oldest first, ``N >= dmax_a``)."""
    window = jnp.concatenate([buffer, action[..., None, :]], -2)
    return window[..., window.shape[-2] - dmax_a - 1 :, :]


def take_age(window: jax.Array, age: jax.Array) -> jax.Array:
    """The action of age ``age`` (int ``[...]``) from an age window ``[..., dmax_a + 1, A]``."""
    index = window.shape[-2] - 1 - jnp.asarray(age, jnp.int32)
    return jnp.take_along_axis(window, index[..., None, None], -2)[..., 0, :]


def expected_transition(
    rssm: RSSM, params: Any, state: RSSMState, window: jax.Array, weights: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """One step averaged over the executed age (Eq. 2 applied to ``h`` and to ``z``'s law).

    Args:
      state: ``[..., ...]`` the state before the step (``stoch`` one-hot or probabilities).
      window: ``[..., dmax_a + 1, A]`` the age window; weights: ``[..., dmax_a + 1]`` the law of
        the age (in window order reversed: ``weights[..., e]`` is age ``e``).
    Returns:
      ``(deter, prior)``: ``Σ_e w_e h_e`` in the state's dtype and the branch-weighted mixture of
      the priors ``Σ_e w_e unimix(softmax(prior(h_e)))`` ``[..., stoch, classes]`` (float32).
    """
    acts = window[..., ::-1, :]  # age order 0..dmax_a
    deter = jnp.broadcast_to(state.deter[..., None, :], (*acts.shape[:-1], state.deter.shape[-1]))
    stoch = jnp.broadcast_to(
        state.stoch[..., None, :, :], (*acts.shape[:-1], *state.stoch.shape[-2:])
    )
    branches = rssm.core(params, deter, stoch, acts)  # [..., n, deter]
    probs = unimix(rssm.prior(params, branches), rssm.unimix)  # [..., n, stoch, classes]
    w = weights.astype(jnp.float32)
    mean_deter = jnp.einsum("...n,...nd->...d", w, branches.astype(jnp.float32))
    mean_prior = jnp.einsum("...n,...nsc->...sc", w, probs)
    return mean_deter.astype(state.deter.dtype), mean_prior


__all__ = [
    "BELIEF",
    "BELIEFS",
    "Executed",
    "Expected",
    "Issued",
    "Mode",
    "age_window",
    "expected_transition",
    "law_table",
    "mean_step",
    "most_likely_paths",
    "take_age",
]
