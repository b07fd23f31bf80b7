"""The most likely executed-age path over a horizon (Viterbi / max-product decoding).

Under the execution models of ``delays.execution`` a path ``e_0..e_{H-1}`` of executed ages has
probability ``age_path_probability(pmf, path, model, init_age)``. ``most_likely_ages`` returns
its maximiser: for ``exact`` by max-product dynamic programming over the chain
``executed_age_transition(pmf)``, for ``paper`` (independent steps) the same recursion with every
row equal to the Eq. 7-8 marginal, i.e. the per-step argmax.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from delayjax._checks import concrete, positive_int
from delayjax.delays.distributions import validate_pmf
from delayjax.delays.execution import (
    Model,
    check_model,
    executed_age_marginal,
    executed_age_transition,
)

#: Paths whose log-probabilities differ by at most ``TIE_RTOL * (1 + |log p*|)`` (``p*`` the
#: largest path probability) count as tied: products of the same factors in another order differ
#: by rounding only, and such structural ties are common (``(0, 0, 1)`` and ``(0, 1, 0)`` have
#: the same probability under ``exact``).
TIE_RTOL = 1e-5


def _check_init_age(init_age: object, dmax: int) -> jax.Array:
    age = jnp.asarray(init_age)
    if age.shape != ():
        raise ValueError(
            f"init_age must be a scalar age (vmap for a batch of them), got shape {age.shape}"
        )
    if not jnp.issubdtype(age.dtype, jnp.integer):
        raise ValueError(f"init_age must be an integer age, got dtype {age.dtype}")
    if (value := concrete(age)) is not None and not 0 <= int(value) <= dmax:
        raise ValueError(f"init_age must be in 0..{dmax} (dmax), got {int(value)}")
    return age.astype(jnp.int32)


def most_likely_ages(
    pmf: jax.Array, horizon: int, *, model: Model = "exact", init_age: jax.Array | int | None = None
) -> jax.Array:
    """The most likely executed-age path ``(e_0, ..., e_{horizon-1})``, int32 ``[horizon]``.

    Ages are in agent steps, ``0..dmax`` (``0``: the newest action). ``exact``: the chain
    ``executed_age_transition(pmf)`` started from ``init_age`` (the age at the step before step
    0, a point mass) or, when ``init_age`` is None, with ``e_0`` from the stationary law
    ``executed_age_marginal(pmf, "exact")``, as ``delayjax.expected.branch_probabilities`` does
    for one block. ``paper``: steps independent with ``executed_age_marginal(pmf, "paper")``, so
    the path is the per-step argmax; ``init_age`` does not enter it.

    Ties are broken deterministically toward the youngest age: among the paths whose probability
    is maximal (up to ``TIE_RTOL``, see there) the result has the smallest age at the first step
    where they differ, i.e. it is the lexicographically smallest maximiser. Computed in the log
    domain: one backward max-product pass for the best continuation from every age, then a
    forward pass taking at each step the youngest age that still completes a maximal path.

    Jittable and vmappable; ``pmf`` and ``init_age`` may be traced (a traced ``init_age`` must be
    an int32 scalar in ``0..dmax``; a concrete one is checked).

    Args:
      pmf: ``[dmax + 1]`` action-delay pmf (validated when concrete).
      horizon: ``H >= 1`` steps (static).
      model: ``"exact"`` or ``"paper"``.
      init_age: executed age at the step before step 0, int in ``0..dmax``; None: stationary.

    Raises:
      ValueError: for an unknown model, ``horizon < 1``, a bad pmf or ``init_age``.
    """
    check_model(model)
    positive_int(horizon, "horizon", what="a positive integer number of steps")
    pmf = jnp.asarray(pmf)
    if pmf.ndim != 1:
        raise ValueError(f"pmf must be one delay pmf of shape [dmax + 1], got shape {pmf.shape}")
    if (value := concrete(pmf)) is not None:
        validate_pmf(value)
    dmax = pmf.shape[0] - 1
    if init_age is not None:
        init_age = _check_init_age(init_age, dmax)
    if model == "paper":
        log_first = jnp.log(executed_age_marginal(pmf, "paper"))
        log_trans = jnp.broadcast_to(log_first, (dmax + 1, dmax + 1))
    else:
        log_trans = jnp.log(executed_age_transition(pmf))
        if init_age is None:
            log_first = jnp.log(executed_age_marginal(pmf, "exact"))
        else:
            log_first = log_trans[init_age]

    # Backward: to_go[k, a] = max log-probability of e_{k+1}..e_{H-1} given e_k = a.
    def backward(v_next: jax.Array, _: None) -> tuple[jax.Array, jax.Array]:
        return jnp.max(log_trans + v_next[None, :], axis=1), v_next

    zeros = jnp.zeros(dmax + 1, log_trans.dtype)
    _, to_go = jax.lax.scan(backward, zeros, None, length=horizon, reverse=True)
    best = jnp.max(log_first + to_go[0])
    floor = best - TIE_RTOL * (1.0 + jnp.abs(best))

    # Forward: the youngest age whose best completion stays within the tie tolerance of `best`.
    def forward(
        carry: tuple[jax.Array, jax.Array], v: jax.Array
    ) -> tuple[tuple[jax.Array, jax.Array], jax.Array]:
        log_p, row = carry
        score = (log_p + row) + v
        age = jnp.argmax(score >= jnp.minimum(floor, jnp.max(score))).astype(jnp.int32)
        return (log_p + row[age], log_trans[age]), age

    start = (jnp.zeros((), log_trans.dtype), log_first)
    return jax.lax.scan(forward, start, to_go)[1]


__all__ = ["TIE_RTOL", "most_likely_ages"]
