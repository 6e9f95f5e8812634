"""LIBERO environments, scripted experts and rollouts."""

from t2s.envs.libero_env import CAMERA_NAMES, EnvConfig, LiberoEnv, make_env
from t2s.envs.suites import TaskSpec, available_suites, evaluation_init_states, get_task, list_tasks

__all__ = [
    "CAMERA_NAMES",
    "EnvConfig",
    "LiberoEnv",
    "TaskSpec",
    "available_suites",
    "evaluation_init_states",
    "get_task",
    "list_tasks",
    "make_env",
]
