"""
URLB from pixels: the ``urlb/<domain>-<task>-pixels-v0`` ids, URLB's way.

Each observation is the last ``frame_stack`` renders of ``size`` x ``size`` RGB pixels, stacked channel-first (uint8,
shape [3 * frame_stack, size, size], the oldest frame first), and each action is repeated ``action_repeat`` times,
the rewards summed. URLB's pixel benchmark renders 84 x 84, stacks 3 frames, repeats each action twice and films
quadruped through its camera 2 (the others through camera 0); those are the defaults. An episode ends where
dm-control's does, after ``EPISODE_STEPS[domain]`` env steps: ``EPISODE_STEPS[domain] // action_repeat`` agent steps.

Rendering needs an OpenGL backend chosen before dm-control is imported: ``MUJOCO_GL=egl`` renders headless, on a
CPU through Mesa.

Every ``reset`` and ``step`` also reports the proprioceptive state that the state-based ``urlb/...`` id would have
returned, as ``info["state"]`` (``STATE_KEY``), so that the state entropy of a policy trained from pixels is measured
in the same space and units as that of a state-based one.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_semdice.envs.registration import (
    make_env,
    register_every_task,
    urlb_env_id,
)
from sb3_semdice.envs.wrappers import RewardFreeWrapper

#: URLB's pixel settings: the image size, the frames stacked and the env steps per action.
PIXEL_SIZE = 84
FRAME_STACK = 3
ACTION_REPEAT = 2
#: The camera each domain is filmed through.
CAMERAS: dict[str, int] = {"walker": 0, "quadruped": 2, "jaco": 0}
#: The ``info`` key of the proprioceptive state, the state-based id's observation.
STATE_KEY = "state"


def pixel_env_id(domain: str, task: str) -> str:
    """
    :param domain: one of ``DOMAINS``
    :param task: one of ``TASKS[domain]``, or ``"pretrain"`` for the domain's reward-free pre-training
    :return: the gymnasium id of that task from pixels
    :raises ValueError: for an unknown domain or task, listing the valid ones
    """
    return urlb_env_id(domain, task).replace("-v0", "-pixels-v0")


class PixelWrapper(gym.Wrapper):
    """
    Observe a URLB environment through its renders, with stacked frames and repeated actions (see the module).

    :param env: a state-based URLB environment with flat observations (``make_env(..., flatten=True)``)
    :param camera_id: the camera to render
    :param size: the height and width of each frame, in pixels
    :param frame_stack: the number of frames in each observation, >= 1
    :param action_repeat: the env steps each action is held for, >= 1
    :raises ValueError: for a size, frame stack or action repeat below 1
    """

    def __init__(
        self,
        env: gym.Env,
        camera_id: int,
        size: int = PIXEL_SIZE,
        frame_stack: int = FRAME_STACK,
        action_repeat: int = ACTION_REPEAT,
    ) -> None:
        super().__init__(env)
        for name, value in (("size", size), ("frame_stack", frame_stack), ("action_repeat", action_repeat)):
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {value!r}.")
        self.camera_id = camera_id
        self.size = size
        self.action_repeat = action_repeat
        self._frames: deque[np.ndarray] = deque(maxlen=frame_stack)
        self.observation_space = spaces.Box(0, 255, (3 * frame_stack, size, size), np.uint8)

    def _render(self) -> np.ndarray:
        """:return: the current frame, channel-first, [3, size, size] uint8"""
        physics = self.unwrapped.physics  # type: ignore[attr-defined]
        frame = physics.render(height=self.size, width=self.size, camera_id=self.camera_id)
        return np.ascontiguousarray(frame.transpose(2, 0, 1))

    def _observation(self) -> np.ndarray:
        return np.concatenate(list(self._frames), axis=0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        state, info = self.env.reset(seed=seed, options=options)
        frame = self._render()
        # As URLB: the first observation repeats the first frame.
        for _ in range(self._frames.maxlen or 1):
            self._frames.append(frame)
        return self._observation(), {**info, STATE_KEY: state}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        total_reward = 0.0
        for _ in range(self.action_repeat):
            state, reward, terminated, truncated, info = self.env.step(action)
            total_reward += float(reward)
            if terminated or truncated:
                break
        self._frames.append(self._render())
        return self._observation(), total_reward, terminated, truncated, {**info, STATE_KEY: state}


def make_pixel_env(
    domain: str,
    task: str,
    reward_free: bool = False,
    seed: int | None = None,
    size: int = PIXEL_SIZE,
    frame_stack: int = FRAME_STACK,
    action_repeat: int = ACTION_REPEAT,
    camera_id: int | None = None,
) -> gym.Env:
    """
    Gymnasium entry point of the ``urlb/...-pixels-v0`` ids: the state-based URLB environment, observed through
    :class:`PixelWrapper` (and with the reward hidden for pre-training, the reward of each agent step, summed over
    its repeats, in ``info["task_reward"]``).

    :param domain: one of ``DOMAINS``
    :param task: one of ``TASKS[domain]``
    :param reward_free: return 0.0 rewards and put the task reward in ``info["task_reward"]``
    :param seed: seed of dm-control's random state
    :param size: the height and width of each frame (URLB: 84)
    :param frame_stack: the frames in each observation (URLB: 3)
    :param action_repeat: the env steps each action is held for (URLB: 2)
    :param camera_id: the camera to render; ``None``: the domain's (``CAMERAS``)
    :return: the wrapped environment
    """
    env = make_env(domain, task, reward_free=False, flatten=True, seed=seed)
    camera = CAMERAS[domain] if camera_id is None else camera_id
    env = PixelWrapper(env, camera, size=size, frame_stack=frame_stack, action_repeat=action_repeat)
    return RewardFreeWrapper(env) if reward_free else env


def register_pixel_envs() -> None:
    """Register every ``urlb/<domain>-<task>-pixels-v0`` id and each domain's pre-training one, once."""
    # No TimeLimit: dm-control ends the episode itself, after the same env steps whatever the action repeat.
    register_every_task(pixel_env_id, make_pixel_env, time_limit=False)
