"""The methods of the paper's Table 1: the one place that knows what a method is.

A :class:`Method` record holds everything that sets a method apart: its name, the family its
agent comes from (:class:`Family`), the delay-aware DreamerV3's training and inference beliefs
and whether its actor sees the action buffer, whether it models the executed action's age
chain, whether it learns on-policy, the agent class (hence its collect strategy, which
:class:`delayjax.training.Loop` runs) and a line for the run's plan. :func:`make_agent` builds a
method's agent from the environment's shapes, the delay laws and :class:`AgentOptions`;
:func:`training_env` wraps the batched environment the method trains on (``oracle`` trains on
the undelayed task, every other method on :class:`delayjax.delays.DelayedEnv`'s view of it).

Nothing else in the library, the command line, the grid or the reports compares a method's
name to a string: they ask its record. This module imports no JAX (the agents are imported when
one is built), so that a command line can check its flags against it before JAX loads.
"""

from __future__ import annotations

import enum
import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from delayjax.options import (
    BELIEFS,
    EXPECTED_MODELS,
    EXPECTED_STATES,
    INFERENCE_BELIEFS,
    PRIORS,
    check_choice,
)

if TYPE_CHECKING:  # the agents and environments import JAX: imported when one is built
    from delayjax.baselines import SACConfig, TRPOConfig
    from delayjax.delays import DelayConfig
    from delayjax.envs.vector import VectorEnv


class Family(enum.Enum):
    """Where a method's agent comes from; the value is the family's name in configs."""

    #: DreamerV3 on the undelayed task (``delayjax.dreamer.Dreamer``).
    UNDELAYED = "dreamer"
    #: The delay-aware DreamerV3 (``delayjax.dreamer.DelayedDreamer``) on the delayed task.
    DELAY_AWARE = "delayed"
    #: The model-free baselines (``delayjax.baselines``) on the delayed task.
    MODEL_FREE = "model_free"


#: The family names, in :class:`Family`'s order.
FAMILIES = tuple(f.value for f in Family)


@dataclass(frozen=True)
class Method:
    """One row of Table 1.

    Attributes:
      name: the method's name (``--method``).
      family: its agent's :class:`Family`.
      summary: one line describing it (the method list, the run's plan).
      agent: ``"module:Class"`` of its agent (imported when asked for, :attr:`agent_class`).
      train_belief: the delay-aware world model's execution belief in training (one of
        ``delayjax.options.BELIEFS``); ``None`` outside that family.
      infer_belief: the belief that carries the held posterior to the present for the actor
        (one of ``INFERENCE_BELIEFS``); ``None``: the actor sees the held posterior itself.
      augmented: the actor and critic also see the last ``dmax_o + dmax_a`` issued actions.
      on_policy: it learns from whole on-policy rollouts (one update per rollout), not from
        replayed windows at a train ratio.
      sac_batch: a SAC agent's default batch at the full presets (``None``: not SAC).
    """

    name: str
    family: Family
    summary: str
    agent: str
    train_belief: str | None = None
    infer_belief: str | None = None
    augmented: bool = False
    on_policy: bool = False
    sac_batch: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.family, Family):
            raise TypeError(f"family must be a Family, got {self.family!r}")
        delay_aware = self.family is Family.DELAY_AWARE
        if delay_aware != (self.train_belief is not None):
            raise ValueError(f"{self.name}: a training belief exactly for the delay-aware family")
        if self.train_belief is not None:
            check_choice(self.train_belief, "train_belief", BELIEFS)
        if self.infer_belief is not None:
            check_choice(self.infer_belief, "infer_belief", INFERENCE_BELIEFS)

    @property
    def delayed(self) -> bool:
        """Whether it trains on the delayed task (every method but ``oracle``, the reference)."""
        return self.family is not Family.UNDELAYED

    @property
    def model_free(self) -> bool:
        return self.family is Family.MODEL_FREE

    @property
    def delay_aware(self) -> bool:
        """Whether its agent is the delay-aware DreamerV3."""
        return self.family is Family.DELAY_AWARE

    @property
    def carries_to_present(self) -> bool:
        """Whether its actor sees the held posterior carried to the present."""
        return self.infer_belief is not None

    @property
    def models_chain(self) -> bool:
        """Whether it models the executed action's age chain by itself (``latent``,
        ``expected``), which assumes a fresh action delay per message."""
        return self.carries_to_present

    @property
    def merges(self) -> bool:
        """Whether it expands the delay branch tree and merges it every ``K`` steps (its runs
        are told apart by ``K`` and the execution model)."""
        return self.infer_belief == "expected"

    @property
    def agent_class(self) -> type:
        """Its agent's class (imports it, and JAX)."""
        module, name = self.agent.split(":")
        return getattr(importlib.import_module(module), name)

    @property
    def collect(self) -> Any:
        """How :class:`delayjax.training.Loop` trains its agent (the agent class's collect
        strategy, :mod:`delayjax.training.collect`)."""
        return self.agent_class.collect

    @property
    def delay_aware_fields(self) -> dict[str, Any]:
        """The ``DelayedDreamer`` fields that make its agent this method (delay-aware only)."""
        if not self.delay_aware:
            raise ValueError(f"{self.name} is not a delay-aware DreamerV3 method")
        return dict(
            train_belief=self.train_belief,
            infer_belief=self.infer_belief,
            augmented=self.augmented,
        )


_DREAMER, _DELAYED = "delayjax.dreamer:Dreamer", "delayjax.dreamer:DelayedDreamer"
_DA = Family.DELAY_AWARE

#: The methods in Table 1's row order.
METHODS = (
    Method("oracle", Family.UNDELAYED, "DreamerV3 without delays (the upper reference)", _DREAMER),
    Method("memoryless", Family.MODEL_FREE, "SAC on the latest received observation",
           "delayjax.baselines:MemorylessSAC", sac_batch=256),
    Method("dcac", Family.MODEL_FREE, "delay-correcting actor-critic (Bouteiller et al. 2021)",
           "delayjax.baselines:DCAC", sac_batch=128),  # rlrd's batch
    Method("dtrpo", Family.MODEL_FREE, "TRPO on a learned belief, on-policy (Liotet et al. 2021)",
           "delayjax.baselines:DTRPO", on_policy=True),
    Method("dreamer", _DA, "DreamerV3 on the delayed task", _DELAYED, train_belief="issued"),
    Method("extended", _DA, "DreamerV3 plus the last dmax_o + dmax_a actions", _DELAYED,
           train_belief="issued", augmented=True),
    Method("latent", _DA, "imagines the present along the most likely execution path", _DELAYED,
           train_belief="mode", infer_belief="mode"),
    Method("expected", _DA, "the paper's expected latents", _DELAYED, train_belief="expected",
           infer_belief="expected", augmented=True),
)  # fmt: skip
NAMES = tuple(m.name for m in METHODS)
#: The delay-unaware DreamerV3 on the delayed task: what the delay-aware methods must beat, and
#: the reference of their update cost.
NAIVE = "dreamer"


def get(name: str) -> Method:
    """The method called ``name``; ``ValueError`` naming the valid ones otherwise."""
    for method in METHODS:
        if method.name == name:
            return method
    raise ValueError(f"unknown method {name!r}; valid choices: {', '.join(NAMES)}")


def names(family: str | Family) -> tuple[str, ...]:
    """The methods of one family (a :class:`Family` or its name), in Table 1's order."""
    if not isinstance(family, Family):
        check_choice(family, "family", FAMILIES)
        family = Family(family)
    return tuple(m.name for m in METHODS if m.family is family)


@dataclass(frozen=True)
class AgentOptions:
    """What a method's agent is built from besides the environment and the delays.

    Attributes:
      obs: ``pixels`` or ``proprio`` (sizes the default networks).
      preset: DreamerV3 preset (default ``size12m`` for pixels, ``size1m`` for proprio);
        ``debug`` also picks tiny model-free networks.
      precision: DreamerV3 compute dtype (``None``: the preset's).
      K / model / prior / expected_state / train_actions: the delay-aware agent's settings
        (``delayjax.dreamer.DelayedDreamer``).
      true_pmf: give the delay-aware agent the true action-delay pmf.
      remat: the delay-aware agent recomputes its delay tree in the backward pass.
      sac_batch: the SAC agents' batch (``None``: :func:`sac_batch_size`).
    """

    obs: str = "pixels"
    preset: str | None = None
    precision: str | None = None
    K: int = 4
    model: str = "exact"
    prior: str = "closed_loop"
    expected_state: str = "mean"
    train_actions: str | None = None
    true_pmf: bool = False
    remat: bool = False
    sac_batch: int | None = None

    def __post_init__(self) -> None:
        check_choice(self.obs, "obs", ("pixels", "proprio"))
        check_choice(self.model, "model", EXPECTED_MODELS)
        check_choice(self.prior, "prior", PRIORS)
        check_choice(self.expected_state, "expected_state", EXPECTED_STATES)
        if self.train_actions is not None:
            check_choice(self.train_actions, "train_actions", BELIEFS)

    @property
    def preset_name(self) -> str:
        """The DreamerV3 preset the options select."""
        return self.preset or ("size12m" if self.obs == "pixels" else "size1m")


def sac_batch_size(method: str, preset: str | None = None) -> int:
    """A SAC agent's default batch: its record's (rlrd's 128 for DCAC, SAC's 256), 16 for the
    ``debug`` preset (the default train ratio of the command line is one update per policy
    step, so this many replayed steps per policy step)."""
    batch = get(method).sac_batch
    if batch is None:
        raise ValueError(f"{method} is not a SAC agent; SAC methods: {', '.join(_sac_names())}")
    return 16 if preset == "debug" else batch


def _sac_names() -> tuple[str, ...]:
    return tuple(m.name for m in METHODS if m.sac_batch is not None)


def sac_config(method: str, options: AgentOptions, delay: DelayConfig) -> SACConfig:
    """The model-free SAC agents' settings: DrQ's networks (1024 hidden units) from pixels,
    rlrd's (256) from proprio, tiny ones for the ``debug`` preset; DCAC's windows span the
    action buffer (``n = dmax_o + dmax_a``, beyond which ``n*`` cannot reach)."""
    from delayjax.baselines import SACConfig

    window = delay.buffer_size + 1 if method == "dcac" else 2
    batch = options.sac_batch or sac_batch_size(method, options.preset)
    if options.preset == "debug":
        return SACConfig(batch_size=batch, window=window, hidden=(32, 32), features=16, depth=8)
    hidden = (1024, 1024) if options.obs == "pixels" else (256, 256)
    return SACConfig(batch_size=batch, window=window, hidden=hidden)


def trpo_config(options: AgentOptions) -> TRPOConfig:
    """D-TRPO's settings (the paper code's), tiny ones for the ``debug`` preset."""
    from delayjax.baselines import TRPOConfig

    if options.preset == "debug":
        small = dict(hidden=(32, 32), features=16, depth=8, belief_width=16, flow_blocks=2)
        return TRPOConfig(rollout=32, value_steps=5, belief_steps=5, **small)
    return TRPOConfig()


def make_agent(
    name: str,
    observation_shape: tuple[int, ...],
    action_size: int,
    delay: DelayConfig,
    options: AgentOptions = AgentOptions(),
) -> Any:
    """The agent of method ``name`` for observations of ``observation_shape`` (one
    environment's) and ``action_size`` actions, under the delay laws ``delay`` (``oracle``
    ignores them)."""
    method = get(name)
    cls = method.agent_class
    shapes = (tuple(observation_shape), action_size)
    dmax = (delay.dmax_obs, delay.dmax_action)
    if method.model_free:
        if method.on_policy:
            return cls(trpo_config(options), *shapes, *dmax)
        config = sac_config(name, options, delay)
        # memoryless SAC sees the latest observation only: it is built without the delay bounds
        return cls(config, *shapes) if name == "memoryless" else cls(config, *shapes, *dmax)
    from delayjax.dreamer import preset

    overrides = {} if options.precision is None else {"compute_dtype": options.precision}
    config = preset(options.preset_name, **overrides)
    if not method.delayed:
        return cls(config, *shapes)
    return delayed_dreamer(
        config,
        *shapes,
        method=name,
        train_actions=options.train_actions,
        dmax_obs=delay.dmax_obs,
        dmax_action=delay.dmax_action,
        K=options.K,
        model=options.model,
        prior=options.prior,
        expected_state=options.expected_state,
        true_pmf=delay.action_delay if options.true_pmf else None,
        remat=options.remat,
        pred_steps=max(1, min(delay.dmax_obs, config.batch_length)),
    )


def delayed_dreamer(
    config: Any,
    observation_shape: tuple[int, ...],
    action_size: int,
    *,
    method: str = "expected",
    train_actions: str | None = None,
    **fields: Any,
) -> Any:
    """The delay-aware DreamerV3 (``delayjax.dreamer.DelayedDreamer``) of ``method`` for one
    environment's observations of ``observation_shape`` and ``action_size`` actions, with
    DreamerV3 settings ``config`` and the other ``DelayedDreamer`` fields (``dmax_obs``, ``K``,
    ...) given; ``train_actions`` replaces the method's training belief (the ablations)."""
    record = get(method)
    if train_actions is not None:
        check_choice(train_actions, "train_actions", BELIEFS)
    beliefs = dict(record.delay_aware_fields, train_belief=train_actions or record.train_belief)
    return record.agent_class(config, tuple(observation_shape), action_size, **beliefs, **fields)


def training_env(name: str, env: VectorEnv, delay: DelayConfig) -> VectorEnv:
    """The batched environment method ``name`` trains on: ``env`` itself for ``oracle``, else
    ``env``'s environments behind ``DelayedEnv(·, delay)``, as many of them."""
    if not get(name).delayed:
        return env
    from delayjax.delays import DelayedEnv
    from delayjax.training.collect import delayed_envs

    return delayed_envs(DelayedEnv(env.env, delay), env.num_envs)


__all__ = [
    "FAMILIES",
    "METHODS",
    "NAIVE",
    "NAMES",
    "AgentOptions",
    "Family",
    "Method",
    "delayed_dreamer",
    "get",
    "make_agent",
    "names",
    "sac_batch_size",
    "sac_config",
    "training_env",
    "trpo_config",
]
