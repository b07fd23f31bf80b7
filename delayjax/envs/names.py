"""Names of the DeepMind Control tasks delayjax targets and ``check_task`` (defined in the JAX-free
``delayjax.options``); the ``Task`` objects themselves: ``delayjax.envs.dmc.get_task`` (their
base class: ``delayjax.envs.task``)."""

from __future__ import annotations

from delayjax.options import PAPER_TASKS, TASKS, check_task

__all__ = ["PAPER_TASKS", "TASKS", "check_task"]
