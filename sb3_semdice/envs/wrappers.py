"""Gymnasium wrappers that give dm-control (Shimmy) environments the interface SB3 algorithms expect."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

#: The ``info`` key under which the URLB environments report the physics state (qpos, qvel, act) after each step
#: and reset: what the reward of that step is a function of, so that stored transitions can be relabelled exactly.
PHYSICS_STATE_KEY = "physics_state"


class URLBWrapper(gym.Wrapper):
    """
    Flatten a dm-control environment's Dict observation into one float32 vector and expose float32 actions
    in [-1, 1], rescaled affinely to the native action bounds (quadruped's and jaco's are not all +/-1).

    Works on any Shimmy ``DmControlCompatibilityV0`` environment, so it can serve as rl_zoo3's
    ``env_wrapper`` for Shimmy's own ``dm_control/...`` ids. Every ``reset`` and ``step`` reports the physics
    state it leaves (``physics.get_state()``) as ``info["physics_state"]`` (``PHYSICS_STATE_KEY``).

    :param env: environment with a Dict of Box observations and a bounded Box action space
    :param flatten: concatenate the observation entries, in the Dict space's key order, into one float32
        Box; if False the observation Dict is passed through unchanged
    """

    def __init__(self, env: gym.Env, flatten: bool = True) -> None:
        super().__init__(env)
        native_actions = env.action_space
        assert isinstance(native_actions, spaces.Box) and native_actions.is_bounded(), (
            f"URLBWrapper needs a bounded Box action space, got {native_actions}"
        )
        self._action_low = native_actions.low.astype(np.float64)
        self._action_high = native_actions.high.astype(np.float64)
        self.action_space = spaces.Box(-1.0, 1.0, shape=native_actions.shape, dtype=np.float32)

        self._closed = False
        self._flatten = flatten
        if flatten:
            flat = spaces.flatten_space(env.observation_space)
            if not isinstance(flat, spaces.Box):
                raise TypeError(f"Observations of {env.observation_space} do not flatten to a Box; pass flatten=False.")
            self.observation_space = spaces.Box(
                flat.low.astype(np.float32), flat.high.astype(np.float32), dtype=np.float32
            )

    def observation(self, observation: Any) -> Any:
        """
        :param observation: observation of the wrapped environment
        :return: the flattened float32 observation, or the unchanged one when ``flatten=False``
        """
        if not self._flatten:
            return observation
        # spaces.flatten reshapes scalar (shape ()) entries such as walker's height to length 1.
        return np.asarray(spaces.flatten(self.env.observation_space, observation), dtype=np.float32)

    def action(self, action: np.ndarray) -> np.ndarray:
        """
        :param action: action in [-1, 1]
        :return: the corresponding action within the native bounds
        """
        # Outside [-1, 1] the map would leave the native bounds, which dm-control does not check: clip
        # out-of-range inputs such as unclipped exploration noise.
        unit = (np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) + 1.0) / 2.0
        native = self._action_low + unit * (self._action_high - self._action_low)
        return native.astype(self.env.action_space.dtype)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        observation, info = self.env.reset(seed=seed, options=options)
        return self.observation(observation), self._with_physics_state(info)

    def step(self, action: np.ndarray) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(self.action(action))
        # Shimmy returns the int 0 for a zero reward; keep the reward type stable.
        return self.observation(observation), float(reward), terminated, truncated, self._with_physics_state(info)

    def _with_physics_state(self, info: dict[str, Any]) -> dict[str, Any]:
        info[PHYSICS_STATE_KEY] = self.unwrapped.physics.get_state()  # type: ignore[attr-defined]
        return info

    def close(self) -> None:
        # Gymnasium allows repeated close calls, but Shimmy frees the physics on the first one and a
        # composer environment (jaco) then fails on the second.
        if not self._closed:
            self._closed = True
            super().close()


class RewardFreeWrapper(gym.Wrapper):
    """
    Hide the task reward for reward-free pre-training: ``step`` returns a reward of 0.0 and reports the
    task's reward in ``info["task_reward"]``, so pre-training can still log task progress.

    :param env: environment whose reward to hide
    """

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        observation, reward, terminated, truncated, info = self.env.step(action)
        info["task_reward"] = float(reward)
        return observation, 0.0, terminated, truncated, info
