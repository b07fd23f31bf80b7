"""The schema of ``metrics.jsonl``: one JSON object per report line of ``experiments.train``.

Every row has the run-level fields of :data:`RUN_FIELDS`; every other field is *per seed*: a
list with one number per seed (always a list, also for one seed), in the units given below.
``train_return`` is ``null`` when no training episode finished in the interval and
``latest_return`` until every seed has finished one (it and ``running_return`` are absent from
rows written before they existed); the evaluation fields appear only on rows where an
evaluation ran; the diagnostics appear once training has started. Training metrics are means
over the interval's updates; ``episodes`` and ``updates_done`` count the interval.
:func:`validate` checks a row.
"""

from __future__ import annotations

import math
from typing import Any

SCHEMA_VERSION = 2

#: name -> meaning, for the run-level fields (scalars, same for every seed).
RUN_FIELDS: dict[str, str] = {
    "schema": "int: version of this schema",
    "frames": "int: environment frames so far, per seed (policy steps x action repeat)",
    "updates": "int: gradient updates so far, per seed",
    "elapsed_s": "float: wall-clock seconds since this process started the run",
    "fps": "float: frames per second over the interval, all seeds together",
    "ups": "float: updates per second over the interval, per seed",
    "compile_s": "float: seconds of compilation in the interval (left out of fps and ups)",
}

#: name -> meaning, for the per-seed fields (lists of ``seeds`` numbers).
SEED_FIELDS: dict[str, str] = {
    # returns
    "train_return": "mean return of the training episodes finished in the interval (or null)",
    "latest_return": "mean return of the seed's latest finished training episodes: the "
    "interval's, else carried over from earlier reports (null until every seed has finished one)",
    "running_return": "the episodes in progress at the report: return so far / max(agent steps "
    "so far, 1) x agent steps per episode, mean over envs (the summary line's ~ estimate)",
    "episodes": "training episodes finished in the interval",
    "eval_return": "mean return of the evaluation episodes (mean action), if one ran",
    # the interval's updates
    "updates_done": "updates in the interval",
    "loss": "total loss (DreamerV3: scaled sum of the terms below; model-free: critic + actor)",
    "rec_loss": "observation reconstruction loss (nats per step)",
    "rew_loss": "reward two-hot loss",
    "con_loss": "continue loss",
    "dyn_loss": "dynamics loss: KL(sg(posterior) || prior) with free bits (nats per step)",
    "rep_loss": "representation loss: KL(posterior || sg(prior)) with free bits",
    "policy_loss": "actor loss",
    "value_loss": "critic loss (dtrpo: value regression on the GAE targets)",
    "repval_loss": "replay critic loss",
    "kl": "KL(posterior || prior) without free bits (nats per step)",
    "post_ent": "posterior entropy (nats)",
    "prior_ent": "prior entropy (nats)",
    "imag_return": "mean lambda-return of imagined trajectories",
    "imag_reward": "mean imagined reward",
    "imag_value": "mean imagined value",
    "adv_abs": "mean absolute normalised advantage",
    "retnorm_scale": "return normaliser scale (percentile range, >= 1)",
    "policy_entropy": "actor entropy (nats)",
    "policy_std": "actor standard deviation",
    "replay_return": "mean lambda-return on replayed data",
    "grad_norm": "global gradient norm before clipping",
    # model-free baselines (delayjax.baselines)
    "critic_loss": "critic loss: squared error of the twin critics against their target / 2",
    "actor_loss": "actor loss (memoryless: alpha log pi - min Q; dcac: minus the n*-step "
    "objective)",
    "alpha_loss": "temperature loss (towards the entropy -A)",
    "alpha": "temperature (entropy weight) after the update",
    "entropy": "policy entropy estimate -log pi(a|x_0) of a sampled action (nats)",
    "valid_frac": "fraction of sampled windows (dtrpo: rollout steps) with a target (dcac: "
    "n* >= 0; else x_0 not last)",
    "q": "memoryless: mean twin Q(x_0, a_0)",
    "target_q": "memoryless: mean soft one-step target",
    "value": "dcac: mean twin V(x_0)",
    "value_target": "dcac: mean n*-step value target",
    "n_star": "dcac: mean n* of the windows that have a target",
    "belief_loss": "dtrpo: belief model's negative log-likelihood of the undelayed target (nats)",
    "trpo_kl": "dtrpo: KL(old || new) of the accepted TRPO step (0 if rejected)",
    "trpo_accepted": "dtrpo: fraction of TRPO steps the line search accepted",
    "surrogate_gain": "dtrpo: surrogate improvement of the TRPO step",
    "advantage": "dtrpo: mean GAE advantage before normalisation",
    # diagnostics (delayjax.dreamer.diagnostics), on a fresh replay batch each report
    "pred_kl_1": "one-step prediction KL against the executed-action posterior (nats)",
    "pred_kl_d": "d-step prediction KL (d = diag steps) against that posterior (nats)",
    "pred_h_1": "one-step relative squared error of the deterministic state h",
    "pred_h_d": "d-step relative squared error of h",
    "grad_var": "world-model gradient variance: trace of the covariance over micro-batches "
    "(sum over parameters of the ddof-1 variance)",
    "grad_mean_sq": "squared norm of the micro-batches' mean world-model gradient",
    "grad_var_ratio": "grad_var / grad_mean_sq (noise-to-signal of the world-model gradient)",
}

#: Per-seed fields that may be ``null`` (no episode to take a return from).
NULLABLE = ("train_return", "latest_return")

#: Fields every row has.
REQUIRED = (*RUN_FIELDS, "train_return", "episodes", "updates_done")


def _is_number(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def validate(row: dict, seeds: int) -> None:
    """Raises ``ValueError`` naming the first field of ``row`` that breaks the schema."""
    missing = [k for k in REQUIRED if k not in row]
    if missing:
        raise ValueError(f"metrics row lacks {missing}")
    if row["schema"] != SCHEMA_VERSION:
        raise ValueError(f"metrics row has schema {row['schema']!r}, expected {SCHEMA_VERSION}")
    for k in RUN_FIELDS:
        if not _is_number(row[k]):
            raise ValueError(f"metrics field {k} must be a number, got {row[k]!r}")
    for k in ("frames", "updates"):
        if not isinstance(row[k], int) or row[k] < 0:
            raise ValueError(f"metrics field {k} must be a non-negative int, got {row[k]!r}")
    for k, v in row.items():
        if k in RUN_FIELDS:
            continue
        if k not in SEED_FIELDS:
            raise ValueError(f"metrics row has an undocumented field {k!r}")
        if v is None and k in NULLABLE:
            continue
        ok = isinstance(v, list) and len(v) == seeds and all(_is_number(x) for x in v)
        if not ok:
            raise ValueError(f"metrics field {k} must be a list of {seeds} numbers, got {v!r}")
        if k.endswith("loss") and not all(math.isfinite(x) for x in v):
            raise ValueError(f"metrics field {k} is not finite: {v}")


def markdown() -> str:
    """The schema as a markdown table (the copy in docs/experiments.md is checked against it)."""
    lines = ["| field | per | meaning |", "| --- | --- | --- |"]
    lines += [f"| `{k}` | run | {v} |" for k, v in RUN_FIELDS.items()]
    lines += [f"| `{k}` | seed | {v} |" for k, v in SEED_FIELDS.items()]
    return "\n".join(lines) + "\n"
