"""The methods of the paper's Table 1 and how each is built: the one place that knows them all.

A method is a name (``oracle``, the model-free baselines, the four delay-aware DreamerV3
methods), the family its agent comes from, and what it is trained on: ``oracle`` on the
undelayed task, every other method on :class:`delayjax.delays.DelayedEnv`'s view of it.
:func:`make_agent` builds a method's agent from the environment's shapes, the delay laws and
:class:`AgentOptions`; :func:`training_env` wraps the batched environment the method trains on.
The command line, the grid, the report and the benchmarks use these (the command line's flag
checks keep literal copies of the names, so that they run before JAX is imported).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from delayjax.baselines import DCAC, DTRPO, MemorylessSAC, SACConfig, TRPOConfig
from delayjax.delays import DelayConfig, DelayedEnv
from delayjax.dreamer import DelayedDreamer, Dreamer, preset
from delayjax.dreamer.beliefs import BELIEFS
from delayjax.dreamer.delayed import EXPECTED_STATES, PRIORS
from delayjax.envs.vector import VectorEnv
from delayjax.expected import EXPECTED_MODELS
from delayjax.training.collect import delayed_envs

#: Agent families: DreamerV3 on the undelayed task, the delay-aware DreamerV3, the model-free
#: baselines.
FAMILIES = ("dreamer", "delayed", "model_free")


@dataclass(frozen=True)
class Method:
    """One row of Table 1: ``name``, its agent ``family`` (one of ``FAMILIES``) and a line
    describing it."""

    name: str
    family: str
    summary: str

    @property
    def delayed(self) -> bool:
        """Whether it trains on the delayed task (every method but ``oracle``)."""
        return self.family != "dreamer"

    @property
    def models_chain(self) -> bool:
        """Whether it models the executed action's age chain by itself (``latent``,
        ``expected``), which assumes a fresh action delay per message."""
        return self.name in ("latent", "expected")


#: The methods in Table 1's row order.
METHODS = (
    Method("oracle", "dreamer", "DreamerV3 without delays (the upper reference)"),
    Method("memoryless", "model_free", "SAC on the latest received observation"),
    Method("dcac", "model_free", "delay-correcting actor-critic (Bouteiller et al. 2021)"),
    Method("dtrpo", "model_free", "TRPO on a learned belief, on-policy (Liotet et al. 2021)"),
    Method("dreamer", "delayed", "DreamerV3 on the delayed task"),
    Method("extended", "delayed", "DreamerV3 plus the last dmax_o + dmax_a actions"),
    Method("latent", "delayed", "imagines the present along the most likely execution path"),
    Method("expected", "delayed", "the paper's expected latents"),
)
NAMES = tuple(m.name for m in METHODS)


def get(name: str) -> Method:
    """The method called ``name``; ``ValueError`` naming the valid ones otherwise."""
    for method in METHODS:
        if method.name == name:
            return method
    raise ValueError(f"unknown method {name!r}; valid choices: {', '.join(NAMES)}")


def names(family: str) -> tuple[str, ...]:
    """The methods of one family, in Table 1's order."""
    if family not in FAMILIES:
        raise ValueError(f"unknown family {family!r}; valid choices: {', '.join(FAMILIES)}")
    return tuple(m.name for m in METHODS if m.family == family)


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
        choices = {
            "obs": ("pixels", "proprio"),
            "model": EXPECTED_MODELS,
            "prior": PRIORS,
            "expected_state": EXPECTED_STATES,
        }
        for name, valid in choices.items():
            if getattr(self, name) not in valid:
                raise ValueError(
                    f"unknown {name} {getattr(self, name)!r}; valid choices: {', '.join(valid)}"
                )
        if self.train_actions is not None and self.train_actions not in BELIEFS:
            raise ValueError(
                f"unknown train_actions {self.train_actions!r}; valid choices: {', '.join(BELIEFS)}"
            )

    @property
    def preset_name(self) -> str:
        """The DreamerV3 preset the options select."""
        return self.preset or ("size12m" if self.obs == "pixels" else "size1m")


def sac_batch_size(method: str, preset: str | None = None) -> int:
    """The SAC agents' default batch: rlrd's 128 for DCAC, SAC's 256 otherwise, 16 for the
    ``debug`` preset (the default train ratio of the command line is one update per policy
    step, so this many replayed steps per policy step)."""
    if preset == "debug":
        return 16
    return 128 if method == "dcac" else 256


def sac_config(method: str, options: AgentOptions, delay: DelayConfig) -> SACConfig:
    """The model-free SAC agents' settings: DrQ's networks (1024 hidden units) from pixels,
    rlrd's (256) from proprio, tiny ones for the ``debug`` preset; DCAC's windows span the
    action buffer (``n = dmax_o + dmax_a``, beyond which ``n*`` cannot reach)."""
    window = delay.buffer_size + 1 if method == "dcac" else 2
    batch = options.sac_batch or sac_batch_size(method, options.preset)
    if options.preset == "debug":
        return SACConfig(batch_size=batch, window=window, hidden=(32, 32), features=16, depth=8)
    hidden = (1024, 1024) if options.obs == "pixels" else (256, 256)
    return SACConfig(batch_size=batch, window=window, hidden=hidden)


def trpo_config(options: AgentOptions) -> TRPOConfig:
    """D-TRPO's settings (the paper code's), tiny ones for the ``debug`` preset."""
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
    shapes = (tuple(observation_shape), action_size)
    dmax = (delay.dmax_obs, delay.dmax_action)
    if method.family == "model_free":
        if name == "memoryless":
            return MemorylessSAC(sac_config(name, options, delay), *shapes)
        if name == "dcac":
            return DCAC(sac_config(name, options, delay), *shapes, *dmax)
        return DTRPO(trpo_config(options), *shapes, *dmax)
    overrides = {} if options.precision is None else {"compute_dtype": options.precision}
    config = preset(options.preset_name, **overrides)
    if method.family == "dreamer":
        return Dreamer(config, *shapes)
    return DelayedDreamer(
        config,
        *shapes,
        method=name,
        dmax_obs=delay.dmax_obs,
        dmax_action=delay.dmax_action,
        K=options.K,
        model=options.model,
        prior=options.prior,
        expected_state=options.expected_state,
        train_actions=options.train_actions,
        true_pmf=delay.action_delay if options.true_pmf else None,
        remat=options.remat,
        pred_steps=max(1, min(delay.dmax_obs, config.batch_length)),
    )


def training_env(name: str, env: VectorEnv, delay: DelayConfig) -> VectorEnv:
    """The batched environment method ``name`` trains on: ``env`` itself for ``oracle``, else
    ``env``'s environments behind ``DelayedEnv(·, delay)``, as many of them."""
    if not get(name).delayed:
        return env
    return delayed_envs(DelayedEnv(env.env, delay), env.num_envs)


__all__ = [
    "FAMILIES",
    "METHODS",
    "NAMES",
    "AgentOptions",
    "Method",
    "get",
    "make_agent",
    "names",
    "sac_batch_size",
    "sac_config",
    "training_env",
    "trpo_config",
]
