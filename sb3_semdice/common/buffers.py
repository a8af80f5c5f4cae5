"""
Replay buffers that remember, for every transition, the first observation of its episode.

SEMDICE's ``initial_state="p0"`` mode estimates the initial-state term of its dual,
(1 - gamma) E_{s0 ~ p0}[nu(s0)], from these stored observations (DESIGN.md §3).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize


class DICEReplayBufferSamples(NamedTuple):
    """A batch of transitions with the first observation of each transition's episode."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    initial_observations: th.Tensor
    discounts: th.Tensor | None = None


class DictDICEReplayBufferSamples(NamedTuple):
    """A batch of transitions with Dict observations and their episodes' first observations."""

    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    initial_observations: TensorDict
    discounts: th.Tensor | None = None


def _map_observations(fn: Callable[..., Any], *observations: Any) -> Any:
    """Apply ``fn`` to array observations, or key by key to Dict observations."""
    if isinstance(observations[0], dict):
        return {key: fn(*(obs[key] for obs in observations)) for key in observations[0]}
    return fn(*observations)


class _EpisodeStartTracker:
    """
    Bookkeeping shared by both buffers: which env starts a new episode at the next ``add``,
    and the first observation of every env's current episode.

    SB3's VecEnvs reset a finished env at once, so the ``obs`` passed to ``add`` right after
    a ``done`` (a termination or a time-limit truncation) is the new episode's first one.
    """

    n_envs: int
    pos: int
    observations: Any

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.initial_observations = _map_observations(np.zeros_like, self.observations)
        self._episode_first_observations = _map_observations(lambda stored: np.zeros_like(stored[0]), self.observations)
        self._starts_episode = np.ones(self.n_envs, dtype=bool)

    def mark_episode_starts(self) -> None:
        """Declare that every env's next observation begins a new episode (after an env reset)."""
        self._starts_episode[:] = True

    def _record_episode_starts(self, obs: Any, done: np.ndarray) -> None:
        starts = self._starts_episode

        def record(first: np.ndarray, initial: np.ndarray, new: np.ndarray) -> None:
            first[starts] = np.asarray(new).reshape(first.shape)[starts]
            initial[self.pos] = first

        _map_observations(record, self._episode_first_observations, self.initial_observations, obs)
        self._starts_episode = np.asarray(done, dtype=bool).reshape(self.n_envs).copy()

    def add(self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: Any) -> None:
        self._record_episode_starts(obs, done)
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]


class DICEReplayBuffer(_EpisodeStartTracker, ReplayBuffer):
    """
    SB3's ``ReplayBuffer`` that also stores the first observation of each transition's episode.

    Correct with several envs, episodes of different lengths, buffer wrap-around and
    time-limit truncations; it pickles with ``save_replay_buffer``/``load_replay_buffer``.
    The arguments are those of :class:`stable_baselines3.common.buffers.ReplayBuffer`.
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DICEReplayBufferSamples:  # type: ignore[override]
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_inds]
        else:
            next_obs = self.next_observations[batch_inds, env_inds]
        # Time-limit truncations are not terminations: the episode would have gone on.
        dones = self.dones[batch_inds, env_inds] * (1 - self.timeouts[batch_inds, env_inds])
        return DICEReplayBufferSamples(
            observations=self.to_torch(self._normalize_obs(self.observations[batch_inds, env_inds], env)),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=self.to_torch(self._normalize_obs(next_obs, env)),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env)),
            initial_observations=self.to_torch(self._normalize_obs(self.initial_observations[batch_inds, env_inds], env)),
        )


class DictDICEReplayBuffer(_EpisodeStartTracker, DictReplayBuffer):
    """
    SB3's ``DictReplayBuffer`` that also stores the first observation of each transition's episode.

    The arguments are those of :class:`stable_baselines3.common.buffers.DictReplayBuffer`.
    """

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> DictDICEReplayBufferSamples:
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))

        def gather(observations: dict[str, np.ndarray]) -> TensorDict:
            picked = self._normalize_obs({key: obs[batch_inds, env_inds] for key, obs in observations.items()}, env)
            return {key: self.to_torch(obs) for key, obs in picked.items()}  # type: ignore[union-attr]

        dones = self.dones[batch_inds, env_inds] * (1 - self.timeouts[batch_inds, env_inds])
        return DictDICEReplayBufferSamples(
            observations=gather(self.observations),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=gather(self.next_observations),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env)),
            initial_observations=gather(self.initial_observations),
        )
