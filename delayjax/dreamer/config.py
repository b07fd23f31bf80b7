"""DreamerV3 hyperparameters (2024 recipe) and the model-size presets.

Defaults are ``danijar/dreamerv3``'s (``dreamerv3/configs.yaml`` of commit ``2411f7d`` as run
by the code of ``e3f0224``, docs/design.md §9); sizes are the official presets ``size12m``
(deter 2048, hidden 256, classes 16, depth 16, units 256) and ``size1m`` (512, 64, 4, 4, 64),
plus ``debug``, a tiny model for tests on the CPU.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from delayjax._checks import positive_int
from delayjax.dreamer.optim import OptimConfig

COMPUTE_DTYPES = ("float32", "bfloat16")


@dataclass(frozen=True)
class DreamerConfig:
    """Every DreamerV3 hyperparameter; validated at construction.

    Sizes: ``deter`` (GRU state), ``hidden`` (RSSM MLPs), ``stoch`` x ``classes`` (latent),
    ``blocks`` (GRU blocks), ``depth`` (CNN base channels), ``units`` (MLP widths).
    Losses: KL ``free_nats``, ``dyn_scale``/``rep_scale``, reconstruction/reward/continue,
    ``policy``/``value``/``repval`` scales and ``slowreg`` (the slow-critic regulariser).
    Behaviour: ``horizon`` (discount ``1 - 1/horizon``), ``lam`` (λ), ``imag_length``,
    ``actent`` (entropy), ``slow_rate`` (slow critic EMA), return-normaliser percentiles and rate.
    Batches: ``batch_size`` x ``batch_length`` trained steps, plus ``replay_context`` stored
    latent steps in front of each window. ``compute_dtype``: float32 or bfloat16 (parameters
    stay float32).
    """

    deter: int = 2048
    hidden: int = 256
    stoch: int = 32
    classes: int = 16
    blocks: int = 8
    depth: int = 16
    units: int = 256
    enc_layers: int = 3
    dec_layers: int = 3
    rew_layers: int = 1
    con_layers: int = 1
    actor_layers: int = 3
    critic_layers: int = 3
    unimix: float = 0.01
    bins: int = 255
    free_nats: float = 1.0
    dyn_scale: float = 1.0
    rep_scale: float = 0.1
    rec_scale: float = 1.0
    rew_scale: float = 1.0
    con_scale: float = 1.0
    policy_scale: float = 1.0
    value_scale: float = 1.0
    repval_scale: float = 0.3
    slowreg: float = 1.0
    horizon: int = 333
    lam: float = 0.95
    imag_length: int = 15
    actent: float = 3e-4
    minstd: float = 0.1
    maxstd: float = 1.0
    slow_rate: float = 0.02
    retnorm_rate: float = 0.01
    retnorm_limit: float = 1.0
    retnorm_low: float = 5.0
    retnorm_high: float = 95.0
    batch_size: int = 16
    batch_length: int = 64
    replay_context: int = 1
    compute_dtype: str = "bfloat16"
    optim: OptimConfig = field(default_factory=OptimConfig)

    def __post_init__(self) -> None:
        positive = [
            "deter",
            "hidden",
            "stoch",
            "classes",
            "blocks",
            "depth",
            "units",
            "bins",
            "horizon",
            "imag_length",
            "batch_size",
            "batch_length",
        ]
        for name in positive:
            positive_int(getattr(self, name), f"DreamerConfig.{name}", numpy=False)
        for name in [
            "enc_layers",
            "dec_layers",
            "rew_layers",
            "con_layers",
            "actor_layers",
            "critic_layers",
        ]:
            if getattr(self, name) < 0:
                raise ValueError(f"DreamerConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.deter % self.blocks:
            raise ValueError(f"deter ({self.deter}) must be divisible by blocks ({self.blocks})")
        if self.replay_context != 1:
            raise ValueError(f"replay_context must be 1 (the recipe's), got {self.replay_context}")
        if not 0 <= self.lam <= 1 or not 0 < self.slow_rate <= 1 or not 0 < self.retnorm_rate <= 1:
            raise ValueError("lam must be in [0, 1]; slow_rate and retnorm_rate in (0, 1]")
        if not 0 <= self.retnorm_low < self.retnorm_high <= 100:
            raise ValueError("need 0 <= retnorm_low < retnorm_high <= 100")
        if not 0 < self.minstd < self.maxstd:
            raise ValueError(f"need 0 < minstd < maxstd, got {self.minstd}, {self.maxstd}")
        if self.compute_dtype not in COMPUTE_DTYPES:
            raise ValueError(
                f"compute_dtype must be one of {COMPUTE_DTYPES}, got {self.compute_dtype!r}"
            )

    @property
    def discount(self) -> float:
        return 1.0 - 1.0 / self.horizon

    def replace(self, **changes) -> DreamerConfig:
        return dataclasses.replace(self, **changes)


PRESETS: dict[str, dict] = {
    "size12m": dict(deter=2048, hidden=256, classes=16, depth=16, units=256),
    "size1m": dict(deter=512, hidden=64, classes=4, depth=4, units=64),
    "debug": dict(
        deter=64,
        hidden=32,
        stoch=8,
        classes=4,
        blocks=4,
        depth=4,
        units=32,
        enc_layers=1,
        dec_layers=1,
        actor_layers=1,
        critic_layers=1,
        batch_size=4,
        batch_length=16,
        imag_length=5,
        compute_dtype="float32",
        # The tiny model learns far too slowly at the recipe's 4e-5 for a CPU test
        # (docs/decisions/dreamer.md).
        optim=OptimConfig(lr=1e-3, warmup=100),
    ),
}


def preset(name: str, **overrides) -> DreamerConfig:
    """The named preset (``size12m``, ``size1m``, ``debug``) with ``overrides`` applied."""
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    unknown = set(overrides) - {f.name for f in dataclasses.fields(DreamerConfig)}
    if unknown:
        raise ValueError(f"unknown DreamerConfig fields {sorted(unknown)}")
    return DreamerConfig(**{**PRESETS[name], **overrides})
