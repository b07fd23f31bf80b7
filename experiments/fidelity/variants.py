"""The world-model variants of the fidelity benchmark and how each becomes a ``DelayedDreamer``.

Every variant is the same world model (same size, data, updates and seeds); they differ in the
execution belief the filter trains with and the belief that carries the held posterior to the
present (``DelayedDreamer``'s method, ``K``, execution model and KL prior):

* ``executed``: trained and read with the true executed actions (the executor's reports in the
  stream; at decision time the ground-truth ages): the upper bound no agent can reach.
* ``dreamer``: the issued actions; its belief about the present is the held posterior itself.
* ``latent``: the most likely execution path (exact chain).
* ``expected-<model>-K<K>[-open]``: the expected latent with merge period ``K`` and execution
  model ``paper``, ``exact`` or ``collapsed``; ``-open`` the paper's open-loop KL prior
  (Sec. 4.4) instead of the closed-loop one (identical at ``K = 1``, so not repeated).
* ``adaptive-exact-K<K>``: ours, beyond the paper: the exact tree of period ``K`` that also
  merges at any step where the branch-weighted spread of ``h`` falls below ``spread``.

Every variant that imagines is read twice at inference (``mean``: ``z`` carried as its law;
``sample``: one-hot samples; :mod:`.bench`), which changes nothing in training; ``dreamer``
imagines nothing (its belief is the held posterior).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from delayjax import methods
from delayjax.delays import DelayConfig
from delayjax.dreamer import DreamerConfig
from delayjax.dreamer.delayed import DelayedDreamer
from delayjax.methods import delayed_dreamer

MODELS = ("paper", "exact", "collapsed")
#: Relative spread ``Σ p ||h_τ - h̄||² / ||h̄||²`` below which ``adaptive`` merges.
ADAPTIVE_SPREAD = 1e-3


@dataclass(frozen=True)
class Variant:
    """One world-model variant (module docstring). ``spread``: the adaptive merge threshold,
    ``None`` for a fixed period."""

    name: str
    method: str
    train_actions: str | None = None
    K: int = 1
    model: str = "exact"
    prior: str = "closed_loop"
    spread: float | None = None

    @property
    def executed(self) -> bool:
        """Read with the ground-truth execution path (the upper bound)."""
        return self.train_actions == "executed"

    @property
    def readings(self) -> tuple[str, ...]:
        """The ``expected_state`` readings evaluated at inference."""
        return ("mean", "sample") if methods.get(self.method).carries_to_present else ("mean",)

    def agent(self, config: DreamerConfig, obs_shape, action_size: int, delay: DelayConfig):
        """The ``DelayedDreamer`` of this variant, given the true action-delay pmf."""
        return delayed_dreamer(
            config,
            tuple(obs_shape),
            action_size,
            method=self.method,
            dmax_obs=delay.dmax_obs,
            dmax_action=delay.dmax_action,
            K=self.K,
            model=self.model,
            train_actions=self.train_actions,
            true_pmf=delay.action_delay,
            prior=self.prior,
            merge_spread=self.spread,
        )


def expected(model: str, K: int, prior: str = "closed_loop") -> Variant:
    suffix = "-open" if prior == "open_loop" else ""
    return Variant(f"expected-{model}-K{K}{suffix}", "expected", K=K, model=model, prior=prior)


def all_variants(ks: tuple[int, ...] = (1, 2, 4)) -> tuple[Variant, ...]:
    """Every variant of the issue's table, ``K`` in ``ks``, in report order."""
    out = [
        Variant("executed", "latent", train_actions="executed"),
        Variant("dreamer", "dreamer"),
        Variant("latent", "latent"),
    ]
    for K in ks:
        for model in MODELS:
            out.append(expected(model, K))
            if K > 1:
                out.append(expected(model, K, "open_loop"))
    k_max = max(ks)
    out.append(Variant(f"adaptive-exact-K{k_max}", "expected", K=k_max, spread=ADAPTIVE_SPREAD))
    return tuple(out)


def by_name(names: list[str] | None, ks: tuple[int, ...] = (1, 2, 4)) -> tuple[Variant, ...]:
    """The named variants of :func:`all_variants` (all of them for ``None``)."""
    table = {v.name: v for v in all_variants(ks)}
    if names is None:
        return tuple(table.values())
    unknown = [n for n in names if n not in table]
    if unknown:
        raise ValueError(
            f"unknown fidelity variant(s) {', '.join(unknown)}; valid choices: {', '.join(table)}"
        )
    return tuple(table[n] for n in names)


def reading(agent: DelayedDreamer, how: str) -> DelayedDreamer:
    """``agent`` with the inference reading ``how`` of the expected state."""
    return dataclasses.replace(agent, expected_state=how)


__all__ = ["ADAPTIVE_SPREAD", "MODELS", "Variant", "all_variants", "by_name", "expected", "reading"]
