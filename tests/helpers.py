"""Small environments, model settings and helpers shared by the tests."""

from __future__ import annotations

import copy
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces

from sb3_semdice import SEMDICE


class EpisodeMarkerEnv(gym.Env):
    """
    Observation [env_id, episode, t]: every state says which episode it belongs to and how far in it is,
    so the tests can tell whether a transition was filed under its episode's first observation.

    :param env_id: Written into the observation.
    :param episode_length: Steps per episode.
    :param truncate: End episodes by truncation (a time limit) rather than termination.
    :param dict_observations: Return a Dict observation with a scalar entry, as dm-control does.
    """

    def __init__(
        self, env_id: int = 0, episode_length: int = 5, truncate: bool = False, dict_observations: bool = False
    ):
        self.env_id = env_id
        self.episode_length = episode_length
        self.truncate = truncate
        self.dict_observations = dict_observations
        box = spaces.Box(-np.inf, np.inf, (3,), np.float32)
        self.observation_space = (
            spaces.Dict({"marker": box, "scalar": spaces.Box(-np.inf, np.inf, (), np.float32)})
            if dict_observations
            else box
        )
        self.action_space = spaces.Box(-1, 1, (2,), np.float32)
        self.episode = -1
        self.t = 0

    def _obs(self):
        marker = np.array([self.env_id, self.episode, self.t], dtype=np.float32)
        if self.dict_observations:
            return {"marker": marker, "scalar": np.float32(self.t)}
        return marker

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode += 1
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        ended = self.t >= self.episode_length
        reward = float(self.np_random.normal())
        return self._obs(), reward, ended and not self.truncate, ended and self.truncate, {}


class Settings(Mapping[str, Any]):
    """
    Keyword arguments shared by many tests, handed out as fresh copies: SB3 writes into the ``policy_kwargs`` dict
    it is given (``use_sde``), which would otherwise leak from one test into the next.
    """

    def __init__(self, **values: Any) -> None:
        self._values = values

    def __getitem__(self, key: str) -> Any:
        return copy.deepcopy(self._values[key])

    def __iter__(self) -> Iterator[str]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)


# The model most tests build: updates from step 64 on, on batches of 32, with small networks, seeded.
TINY = Settings(
    learning_starts=64, batch_size=32, policy_kwargs=dict(net_arch=[32, 32], state_net_arch=[32, 32]), seed=0
)
# Smaller still, unseeded and with a small buffer: for tests that build a model to refuse an argument or save it.
MINIMAL = Settings(
    learning_starts=64, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[8], state_net_arch=[8])
)
# The networks and run of the tests that compare the Q ensemble with SB3's critic and its saved layout.
ARCH = Settings(net_arch=[16, 16], state_net_arch=[16, 16])
FAST = Settings(learning_starts=40, batch_size=32, seed=0)


def policy_parameters(model) -> th.Tensor:
    """Every parameter of the model's policy, flattened into one tensor."""
    return th.cat([p.detach().flatten() for p in model.policy.parameters()])


# The fine-tuning tests' settings, and a SEMDICE model trained a little to fine-tune from.

ROOT = Path(__file__).resolve().parents[1]
SMALL_ARCH = [32, 32]
FINETUNE_FAST = Settings(learning_starts=50, batch_size=32)


def small(**extra) -> dict:
    """Fresh policy kwargs each time: SB3 writes into the dict it is given (``use_sde`` for SAC)."""
    return {"net_arch": SMALL_ARCH, **extra}


def pretrained_semdice() -> SEMDICE:
    """A SEMDICE model on Pendulum-v1, trained a little, so that its networks are no longer at their initialisation."""
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(state_net_arch=[32]), seed=0, **FINETUNE_FAST)
    return model.learn(200)


class MoveRightEnv(gym.Env):
    """A point on a line that earns its action as reward: pushing right (+1) is best, pushing left (-1) worst."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.position = np.zeros(1, dtype=np.float32)
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-0.5, 0.5, 1).astype(np.float32)
        self.t = 0
        return self.position.copy(), {}

    def step(self, action):
        self.t += 1
        self.position = np.clip(self.position + 0.05 * action, -1.0, 1.0).astype(np.float32)
        return self.position.copy(), float(action[0]), False, self.t >= 20, {}


def constant_prior(action: float) -> SEMDICE:
    """A SEMDICE model whose actor's mean action is ``action`` in every state."""
    semdice = SEMDICE("MlpPolicy", MoveRightEnv(), policy_kwargs=dict(net_arch=[16], state_net_arch=[16]), seed=0)
    with th.no_grad():
        for parameter in semdice.actor.latent_pi.parameters():
            parameter.zero_()
        semdice.actor.mu.weight.zero_()
        semdice.actor.mu.bias.fill_(float(np.arctanh(action)))
    return semdice
