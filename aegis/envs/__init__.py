"""Evaluation environments: Gymnasium MuJoCo v5 tasks with Safety-Gymnasium's velocity costs.

A bottom-layer package: it imports only the helpers (`aegis.errors`).
"""

from aegis.envs.tasks import TASKS, TaskSpec, get_task, make_env

__all__ = ["TASKS", "TaskSpec", "get_task", "make_env"]
