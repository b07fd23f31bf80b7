"""Random delays: distributions, online statistics, execution models, the delayed-env wrapper."""

from delayjax.delays import stats
from delayjax.delays.distributions import (
    cdf,
    constant,
    dmax_of,
    from_pmf,
    geometric,
    parse,
    quantile,
    sample,
    uniform,
    validate_pmf,
)
from delayjax.delays.execution import (
    MODELS,
    AgeTreeLevel,
    PaperExecution,
    age_path_probability,
    age_tree,
    age_tree_counts,
    all_age_paths,
    executed_age_from_start,
    executed_age_marginal,
    executed_age_transition,
    paper_execution,
    reachable_age_paths,
)
from delayjax.delays.paths import most_likely_ages
from delayjax.delays.stats import DelayStats
from delayjax.delays.wrapper import (
    AgentObservation,
    DelayConfig,
    DelayedEnv,
    DelayedState,
    GroundTruth,
    StepRecord,
)

__all__ = [
    "MODELS",
    "AgeTreeLevel",
    "AgentObservation",
    "DelayConfig",
    "DelayStats",
    "DelayedEnv",
    "DelayedState",
    "GroundTruth",
    "PaperExecution",
    "StepRecord",
    "age_path_probability",
    "age_tree",
    "age_tree_counts",
    "all_age_paths",
    "cdf",
    "constant",
    "dmax_of",
    "executed_age_from_start",
    "executed_age_marginal",
    "executed_age_transition",
    "from_pmf",
    "geometric",
    "most_likely_ages",
    "paper_execution",
    "parse",
    "quantile",
    "reachable_age_paths",
    "sample",
    "stats",
    "uniform",
    "validate_pmf",
]
