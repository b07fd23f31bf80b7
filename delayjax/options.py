"""The names a delay-aware agent is configured with, in a module that imports no JAX.

The modules that implement them re-export these (``delayjax.expected.EXPECTED_MODELS``,
``delayjax.dreamer.beliefs.BELIEFS``, ``delayjax.dreamer.delayed.PRIORS`` and
``EXPECTED_STATES``); :mod:`delayjax.methods` validates an agent's options against them before
anything is traced, and a command line can build its choices from them without loading JAX.
"""

from __future__ import annotations

#: Execution models of ``delayjax.expected_latent``: the paper's per-step Eq. 7-8 law, the exact
#: age chain, and the chain collapsed to its one-step law (``docs/design.md`` §2).
EXPECTED_MODELS = ("paper", "exact", "collapsed")
#: Execution beliefs (``delayjax.dreamer.beliefs``): the issued action, the most likely path,
#: the whole law (the branch tree), the reported age (training only, in hindsight).
BELIEFS = ("issued", "mode", "expected", "executed")
#: Beliefs that can carry the held posterior to the present at inference (``executed`` needs
#: the reports of steps not yet reported).
INFERENCE_BELIEFS = ("issued", "mode", "expected")
#: KL prior of the ``expected`` world model (paper Sec. 4.4): ``closed_loop`` (every branch also
#: observes each step), ``open_loop`` (branches imagine from the block-start posterior; ``z̄`` the
#: prior mixture) and ``open_loop_eq3`` (the same with ``z̄ = p(z | h̄)``, Eq. 3).
PRIORS = ("closed_loop", "open_loop", "open_loop_eq3")
#: ``z`` of the expected latent the actor sees at inference: the merged law (``mean``) or a
#: one-hot sample of it with straight-through gradients (``sample``).
EXPECTED_STATES = ("mean", "sample")


def check_choice(value: object, name: str, valid: tuple[str, ...]) -> None:
    """``ValueError`` naming ``name``, ``value`` and the valid choices unless ``value`` is one."""
    if value not in valid:
        raise ValueError(f"unknown {name} {value!r}; valid choices: {', '.join(valid)}")


__all__ = [
    "BELIEFS",
    "EXPECTED_MODELS",
    "EXPECTED_STATES",
    "INFERENCE_BELIEFS",
    "PRIORS",
    "check_choice",
]
