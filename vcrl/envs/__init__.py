"""SAPIEN iiwa environments: the two tasks, batched as SB3 VecEnvs and registered with gymnasium."""

from vcrl.envs.registration import IiwaEnv, IiwaVectorEnv, register
from vcrl.envs.vec import OBS_MODES, TASKS, IiwaBatch, IiwaVecEnv, make_task, make_vec_env

register()

__all__ = ["IiwaBatch", "IiwaEnv", "IiwaVecEnv", "IiwaVectorEnv", "OBS_MODES", "TASKS", "make_task", "make_vec_env"]
