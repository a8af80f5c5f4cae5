"""
URLB (Unsupervised RL Benchmark) domains and tasks as gymnasium environments, via Shimmy.

Importing this package registers ``urlb/<domain>-<task>-v0`` for every task in ``TASKS`` and
``urlb/<domain>-pretrain-v0`` for each domain's reward-free pre-training task (``PRETRAIN_TASKS``), and the same
tasks from pixels as ``urlb/<domain>-<task>-pixels-v0`` (:mod:`sb3_semdice.envs.pixels`).
Without importing it first, ``gym.make("sb3_semdice.envs:urlb/walker-flip-v0")`` does the same.
dm-control is only imported when an environment is made, so ``MUJOCO_GL`` may be set after this import.
"""

from sb3_semdice.envs.pixels import PixelWrapper, make_pixel_env, pixel_env_id, register_pixel_envs
from sb3_semdice.envs.registration import (
    DOMAINS,
    EPISODE_STEPS,
    PRETRAIN_TASKS,
    TASKS,
    make_urlb_env,
    register_urlb_envs,
    urlb_env_id,
)
from sb3_semdice.envs.wrappers import PHYSICS_STATE_KEY, RewardFreeWrapper, URLBWrapper

register_urlb_envs()
register_pixel_envs()

__all__ = [
    "DOMAINS",
    "EPISODE_STEPS",
    "PHYSICS_STATE_KEY",
    "PRETRAIN_TASKS",
    "TASKS",
    "PixelWrapper",
    "RewardFreeWrapper",
    "URLBWrapper",
    "make_pixel_env",
    "make_urlb_env",
    "pixel_env_id",
    "register_pixel_envs",
    "register_urlb_envs",
    "urlb_env_id",
]
