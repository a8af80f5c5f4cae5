"""
Replay buffers that remember, for every transition, the first observation of its episode.

SEMDICE's ``initial_state="p0"`` mode estimates the initial-state term of its dual,
(1 - gamma) E_{s0 ~ p0}[nu(s0)], from these stored observations.

A copy of the first observation per transition would add 42 % to SB3's memory on walker (46 % on
quadruped), and even a 32-bit index per transition would add 1.8 %. So the buffers keep, per env, a
small table of the episodes they hold: the step at which each began and its first observation. A
transition finds its episode by binary search on its step, and the table costs one observation and
8 bytes per episode held, not per transition.

Opt-in (``store_physics_states=True``), every buffer here, APT's and CIC's included, also keeps each transition's
physics state after its step, from ``info["physics_state"]`` (which the URLB environments report): the reward of
any URLB task is a function of it, so :func:`~sb3_semdice.common.relabel.relabel` can relabel the transitions
exactly for a downstream task.
"""

from __future__ import annotations

from collections.abc import Callable
from operator import itemgetter
from typing import Any, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import TensorDict
from stable_baselines3.common.vec_env import VecNormalize


class DICEReplayBufferSamples(NamedTuple):
    """A batch of transitions with the first observation of each transition's episode (``None`` when not stored)."""

    observations: th.Tensor
    actions: th.Tensor
    next_observations: th.Tensor
    dones: th.Tensor
    rewards: th.Tensor
    initial_observations: th.Tensor | None
    discounts: th.Tensor | None = None


class DictDICEReplayBufferSamples(NamedTuple):
    """A batch of transitions with Dict observations and their episodes' first observations (``None`` if not stored)."""

    observations: TensorDict
    actions: th.Tensor
    next_observations: TensorDict
    dones: th.Tensor
    rewards: th.Tensor
    initial_observations: TensorDict | None
    discounts: th.Tensor | None = None


def _map_observations(fn: Callable[..., Any], *observations: Any) -> Any:
    """Apply ``fn`` to array observations, or key by key to Dict observations."""
    if isinstance(observations[0], dict):
        return {key: fn(*(obs[key] for obs in observations)) for key in observations[0]}
    return fn(*observations)


class _EpisodeTable:
    """
    One env's episodes in a replay buffer: the step at which each began (ascending) and its first observation.

    Episodes enter at the back and leave at the front once the buffer holds none of their transitions;
    the arrays grow by doubling, so the table holds at most about twice the episodes in the buffer.

    :param observation_like: One observation (array, or dict of arrays): only its shapes and dtypes are read.
    :param capacity: Episodes the table holds before it first grows.
    """

    def __init__(self, observation_like: Any, capacity: int = 8) -> None:
        self.start_steps = np.zeros(capacity, dtype=np.int64)
        self.first_observations = _map_observations(
            lambda obs: np.zeros((capacity, *np.shape(obs)), dtype=obs.dtype), observation_like
        )
        self._begin = 0
        self._end = 0

    def append(self, step: int, first_observation: Any, oldest_held_step: int) -> None:
        """
        Add the episode that begins at ``step``.

        :param step: The buffer's step count when the episode's first transition is added.
        :param first_observation: The episode's first observation.
        :param oldest_held_step: The step of the oldest transition the buffer holds after this one is added.
        """
        if self._end == len(self.start_steps):
            self._forget_before(oldest_held_step)
            self._make_room()
        self.start_steps[self._end] = step

        def write(table: np.ndarray, new: Any) -> None:
            table[self._end] = new

        _map_observations(write, self.first_observations, first_observation)
        self._end += 1

    def _forget_before(self, oldest_held_step: int) -> None:
        # An episode is still held while the next one begins after the oldest held step.
        held = np.searchsorted(self.start_steps[self._begin : self._end], oldest_held_step, side="right") - 1
        self._begin += max(int(held), 0)

    def _make_room(self) -> None:
        held = self._end - self._begin
        capacity = len(self.start_steps) * (2 if held > len(self.start_steps) // 2 else 1)

        def moved(table: np.ndarray) -> np.ndarray:
            new = np.zeros((capacity, *table.shape[1:]), dtype=table.dtype)
            new[:held] = table[self._begin : self._end]
            return new

        self.start_steps = moved(self.start_steps)
        self.first_observations = _map_observations(moved, self.first_observations)
        self._begin, self._end = 0, held

    def lookup(self, steps: np.ndarray) -> Any:
        """
        :param steps: Steps of transitions the buffer holds.
        :return: The first observation of each one's episode.
        """
        rows = self._begin + np.searchsorted(self.start_steps[self._begin : self._end], steps, side="right") - 1
        return _map_observations(lambda table: table[rows], self.first_observations)


class PhysicsStateStore:
    """
    Keep, beside each transition, the physics state its step left (``info["physics_state"]``), as float64.

    A mixin before an SB3 ``ReplayBuffer`` (class): ``store_physics_states=False`` (the default) stores nothing and
    leaves the buffer as it was. The states pickle with the buffer (``save_replay_buffer``/``load_replay_buffer``).

    :param store_physics_states: keep the states; each ``add`` then needs ``info["physics_state"]`` from every env
    """

    n_envs: int
    pos: int
    buffer_size: int
    # Class-level defaults, so that buffers pickled before this mixin existed load as not storing states.
    store_physics_states: bool = False
    next_physics_states: np.ndarray | None = None

    def __init__(self, *args: Any, store_physics_states: bool = False, **kwargs: Any) -> None:
        if not isinstance(store_physics_states, bool):
            raise TypeError(f"store_physics_states must be a bool, got {store_physics_states!r}.")
        super().__init__(*args, **kwargs)
        self.store_physics_states = store_physics_states
        # [buffer_size, n_envs, state_size], allocated at the first add, when the state's size is known.
        self.next_physics_states = None

    def add(
        self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: Any
    ) -> None:
        if self.store_physics_states:
            self._record_physics_states(infos)
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]

    def _record_physics_states(self, infos: list[dict[str, Any]]) -> None:
        # Imported here: importing the environments package registers gymnasium ids, which buffers need not do.
        from sb3_semdice.envs.wrappers import PHYSICS_STATE_KEY

        missing = [env for env, info in enumerate(infos) if PHYSICS_STATE_KEY not in info]
        if missing:
            raise ValueError(
                f"store_physics_states=True needs info[{PHYSICS_STATE_KEY!r}] from every env's step; env "
                f"{missing[0]}'s info has none. The urlb/... environments report it; for another environment, "
                "relabel from observations with relabel(..., reward_fn=...) and drop store_physics_states."
            )
        states = np.stack([np.asarray(info[PHYSICS_STATE_KEY], dtype=np.float64) for info in infos])
        if self.next_physics_states is None:
            self.next_physics_states = np.zeros((self.buffer_size, self.n_envs, states.shape[1]), dtype=np.float64)
        self.next_physics_states[self.pos] = states


class _EpisodeStartTracker:
    """
    Bookkeeping shared by both buffers: which env starts a new episode at the next ``add``,
    and one :class:`_EpisodeTable` per env.

    SB3's VecEnvs reset a finished env at once, so the ``obs`` passed to ``add`` right after
    a ``done`` (a termination or a time-limit truncation) is the new episode's first one.

    :param store_initial_observations: Keep each episode's first observation (SEMDICE's
        ``initial_state="p0"`` reads them); ``False`` makes the buffer SB3's, with
        ``initial_observations=None`` in its samples.
    """

    n_envs: int
    pos: int
    full: bool
    buffer_size: int
    obs_shape: Any
    observations: Any

    def __init__(self, *args: Any, store_initial_observations: bool = True, **kwargs: Any) -> None:
        if not isinstance(store_initial_observations, bool):
            raise TypeError(f"store_initial_observations must be a bool, got {store_initial_observations!r}.")
        super().__init__(*args, **kwargs)
        self.store_initial_observations = store_initial_observations
        self._clear_episodes()

    def _clear_episodes(self) -> None:
        if not self.store_initial_observations:
            return
        self._steps_added = 0
        self._starts_episode = np.ones(self.n_envs, dtype=bool)
        observation_like = _map_observations(lambda stored: stored[0, 0], self.observations)
        self._episode_tables = [_EpisodeTable(observation_like) for _ in range(self.n_envs)]

    def __setstate__(self, state: dict[str, Any]) -> None:
        if "initial_observations" in state:
            raise ValueError(
                "This replay buffer was saved by an earlier sb3-semdice, which stored a copy of every transition's "
                "episode-initial observation; this version cannot read it. Collect the data again."
            )
        self.__dict__.update(state)

    def reset(self) -> None:
        super().reset()  # type: ignore[misc]
        self._clear_episodes()

    def mark_episode_starts(self) -> None:
        """Declare that every env's next observation begins a new episode (after an env reset)."""
        if self.store_initial_observations:
            self._starts_episode[:] = True

    def _record_episode_starts(self, obs: Any, done: np.ndarray) -> None:
        oldest_held_step = self._steps_added + 1 - self.buffer_size
        by_env = _map_observations(lambda new, shape: np.asarray(new).reshape(self.n_envs, *shape), obs, self.obs_shape)
        for env in np.flatnonzero(self._starts_episode):
            self._episode_tables[env].append(
                self._steps_added, _map_observations(itemgetter(env), by_env), oldest_held_step
            )
        self._starts_episode = np.asarray(done, dtype=bool).reshape(self.n_envs).copy()

    def add(
        self, obs: Any, next_obs: Any, action: np.ndarray, reward: np.ndarray, done: np.ndarray, infos: Any
    ) -> None:
        if self.store_initial_observations:
            self._record_episode_starts(obs, done)
            self._steps_added += 1
        super().add(obs, next_obs, action, reward, done, infos)  # type: ignore[misc]

    def initial_observations(self, batch_inds: np.ndarray, env_inds: np.ndarray) -> Any:
        """
        :param batch_inds: Buffer positions of held transitions.
        :param env_inds: The env of each.
        :return: The first observation of each transition's episode (array, or dict of arrays), unnormalised.
        """
        if not self.store_initial_observations:
            raise ValueError(
                "This buffer was built with store_initial_observations=False: it holds no initial observations."
            )
        # Position ``pos - 1`` holds the newest transition, step ``_steps_added - 1``.
        steps = self._steps_added - 1 - (self.pos - 1 - np.asarray(batch_inds)) % self.buffer_size
        env_inds = np.asarray(env_inds)
        order = np.argsort(env_inds, kind="stable")
        steps_by_env = np.split(steps[order], np.cumsum(np.bincount(env_inds, minlength=self.n_envs))[:-1])
        per_env = [table.lookup(env_steps) for table, env_steps in zip(self._episode_tables, steps_by_env, strict=True)]
        unsort = np.argsort(order)
        return _map_observations(lambda *parts: np.concatenate(parts)[unsort], *per_env)


def held_nbytes(buffer: Any) -> int:
    """
    :param buffer: A replay buffer.
    :return: The bytes of the numpy arrays it holds, its episode tables' included. Allocated with
        ``np.zeros``, they are committed by the OS page by page as they are first written.
    """
    if isinstance(buffer, np.ndarray):
        return buffer.nbytes
    if isinstance(buffer, dict):
        return sum(held_nbytes(value) for value in buffer.values())
    if isinstance(buffer, (list, tuple)):
        return sum(held_nbytes(value) for value in buffer)
    if isinstance(buffer, (ReplayBuffer, _EpisodeTable)):
        return held_nbytes(vars(buffer))
    return 0


class DICEReplayBuffer(_EpisodeStartTracker, PhysicsStateStore, ReplayBuffer):
    """
    SB3's ``ReplayBuffer`` that also stores the first observation of each transition's episode.

    Correct with several envs, episodes of different lengths, buffer wrap-around,
    ``optimize_memory_usage`` and time-limit truncations; it pickles with
    ``save_replay_buffer``/``load_replay_buffer``. The arguments are those of
    :class:`stable_baselines3.common.buffers.ReplayBuffer`, plus ``store_initial_observations``
    (keep each episode's first observation) and ``store_physics_states`` (see :class:`PhysicsStateStore`).
    """

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> DICEReplayBufferSamples:  # type: ignore[override]
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))
        if self.optimize_memory_usage:
            next_obs = self.observations[(batch_inds + 1) % self.buffer_size, env_inds]
        else:
            next_obs = self.next_observations[batch_inds, env_inds]
        # Time-limit truncations are not terminations: the episode would have gone on.
        dones = self.dones[batch_inds, env_inds] * (1 - self.timeouts[batch_inds, env_inds])
        initial_observations = None
        if self.store_initial_observations:
            initial_observations = self._observations_to_torch(self.initial_observations(batch_inds, env_inds), env)
        return DICEReplayBufferSamples(
            observations=self._observations_to_torch(self.observations[batch_inds, env_inds], env),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=self._observations_to_torch(next_obs, env),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env)),
            initial_observations=initial_observations,
        )

    def _observations_to_torch(self, observations: np.ndarray, env: VecNormalize | None) -> th.Tensor:
        """Observations normalised by ``env``, as a tensor."""
        # SB3 types _normalize_obs for Dict observations too: an array comes back an array.
        return self.to_torch(self._normalize_obs(observations, env))  # type: ignore[arg-type]


class DictDICEReplayBuffer(_EpisodeStartTracker, PhysicsStateStore, DictReplayBuffer):
    """
    SB3's ``DictReplayBuffer`` that also stores the first observation of each transition's episode.

    The arguments are those of :class:`stable_baselines3.common.buffers.DictReplayBuffer`,
    plus ``store_initial_observations`` (keep each episode's first observation) and ``store_physics_states``
    (see :class:`PhysicsStateStore`).
    """

    def _get_samples(  # type: ignore[override]
        self, batch_inds: np.ndarray, env: VecNormalize | None = None
    ) -> DictDICEReplayBufferSamples:
        env_inds = np.random.randint(0, high=self.n_envs, size=(len(batch_inds),))

        def to_torch(observations: dict[str, np.ndarray]) -> TensorDict:
            normalized = self._normalize_obs(observations, env)
            return {key: self.to_torch(obs) for key, obs in normalized.items()}  # type: ignore[union-attr]

        def gather(observations: dict[str, np.ndarray]) -> TensorDict:
            return to_torch({key: obs[batch_inds, env_inds] for key, obs in observations.items()})

        dones = self.dones[batch_inds, env_inds] * (1 - self.timeouts[batch_inds, env_inds])
        return DictDICEReplayBufferSamples(
            observations=gather(self.observations),
            actions=self.to_torch(self.actions[batch_inds, env_inds]),
            next_observations=gather(self.next_observations),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=self.to_torch(self._normalize_reward(self.rewards[batch_inds, env_inds].reshape(-1, 1), env)),
            initial_observations=(
                to_torch(self.initial_observations(batch_inds, env_inds)) if self.store_initial_observations else None
            ),
        )
