"""Evaluation environments: Gymnasium MuJoCo v5 tasks with Safety-Gymnasium's velocity costs."""

from aegis.envs.tasks import TASKS, TaskSpec, get_task, make_env

__all__ = ["TASKS", "TaskSpec", "get_task", "make_env"]
