"""SAPIEN iiwa environments: the tasks (one file each, see ``task.py``), batched as SB3 VecEnvs and
registered with gymnasium."""

from vcrl.envs.registration import IiwaEnv, IiwaVectorEnv, register
from vcrl.envs.task import STUDY_TASKS, Task, make_task, register_task, task_names
from vcrl.envs.vec import OBS_MODES, IiwaBatch, IiwaVecEnv, make_vec_env

register()

__all__ = [
    "IiwaBatch",
    "IiwaEnv",
    "IiwaVecEnv",
    "IiwaVectorEnv",
    "OBS_MODES",
    "STUDY_TASKS",
    "Task",
    "make_task",
    "make_vec_env",
    "register_task",
    "task_names",
]
