"""``RunSpec``: one run of ``experiments.train``, its flags checked and completed (a frozen
record; :func:`experiments.flags.parse_args` builds it). Imports nothing heavy."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass


@dataclass(frozen=True)
class RunSpec:
    """One run of ``experiments.train``: every flag (the parser's destinations), checked, with
    the preset's defaults filled in. Built once, by :func:`parse_args`; never changed in
    place (``replace`` gives a copy with other values)."""

    task: str
    obs_delay: str
    action_delay: str
    delay_mode: str
    obs: str
    physics: str | None
    action_repeat: int
    method: str
    K: int
    execution_model: str
    prior: str
    expected_state: str
    train_actions: str | None
    true_pmf: bool
    remat: bool
    eval_every: int
    eval_episodes: int
    random_baseline: bool
    preset: str | None
    frames: int
    num_envs: int
    train_ratio: float
    seeds: int
    data_parallel: int
    seed: int
    precision: str | None
    report_every: int | None
    logdir: str | None
    no_logdir: bool
    resume: str | None
    from_step: int | None
    checkpoint_every: int
    keep_checkpoints: int
    checkpoint_replay: bool
    progress: str
    compilation_cache: str | None
    verbose: bool
    dry_run: bool

    def replace(self, **changes) -> RunSpec:
        return dataclasses.replace(self, **changes)


__all__ = ["RunSpec"]
