"""Names of the DeepMind Control tasks delayjax targets and ``check_task``; the ``Task`` objects
themselves: ``delayjax.envs.dmc.get_task`` (their base class: ``delayjax.envs.task``)."""

from __future__ import annotations

#: The paper's six tasks, then two cheap ones for tests and quick runs.
PAPER_TASKS = (
    "finger_spin",
    "finger_turn_easy",
    "finger_turn_hard",
    "walker_stand",
    "walker_walk",
    "walker_run",
)
TASKS = (*PAPER_TASKS, "cartpole_balance", "cartpole_swingup")


def check_task(task: str) -> str:
    """Returns ``task`` or raises ``ValueError`` listing the valid names."""
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASKS)}")
    return task
