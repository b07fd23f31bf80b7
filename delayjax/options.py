"""The names a run is configured with, in a module that imports no JAX: tasks, observations,
physics, DreamerV3 presets, and the delay-aware agent's options.

The modules that implement them re-export these (``delayjax.envs.TASKS``,
``delayjax.envs.dmc.OBS``, ``delayjax.envs.physics.PHYSICS``, ``delayjax.expected.EXPECTED_MODELS``,
``delayjax.dreamer.beliefs.BELIEFS``, ``delayjax.dreamer.delayed.PRIORS`` and
``EXPECTED_STATES``); :mod:`delayjax.methods` validates an agent's options against them before
anything is traced, and a command line builds its choices from them without loading JAX.
"""

from __future__ import annotations

#: The paper's six DeepMind Control tasks, then two cheap ones for tests and quick runs.
PAPER_TASKS = (
    "finger_spin",
    "finger_turn_easy",
    "finger_turn_hard",
    "walker_stand",
    "walker_walk",
    "walker_run",
)
TASKS = (*PAPER_TASKS, "cartpole_balance", "cartpole_swingup")
#: What the agent observes: 64x64 RGB renders or the proprioceptive state.
OBS = ("pixels", "proprio")
#: MJX physics settings: dm_control's own, or fewer solver iterations (``delayjax.envs.physics``).
PHYSICS = ("dm_control", "fast")
#: The DreamerV3 presets (``delayjax.dreamer.PRESETS``), in sorted order.
PRESET_NAMES = ("debug", "size12m", "size1m")
#: The largest action repeat a task accepts (one beyond a whole episode is almost surely a
#: mistake).
MAX_ACTION_REPEAT = 1000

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


def check_task(task: str) -> str:
    """Returns ``task`` or raises ``ValueError`` listing the valid names."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return task


__all__ = [
    "BELIEFS",
    "EXPECTED_MODELS",
    "EXPECTED_STATES",
    "INFERENCE_BELIEFS",
    "MAX_ACTION_REPEAT",
    "OBS",
    "PAPER_TASKS",
    "PHYSICS",
    "PRESET_NAMES",
    "PRIORS",
    "TASKS",
    "check_choice",
    "check_task",
]
