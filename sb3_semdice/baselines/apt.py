"""
APT-style particle-based state-entropy pre-training (Liu & Abbeel, 2021, as in URLB): SB3 ``SAC`` on the reward
r(s) = log(c + mean distance from s to its k nearest neighbours among the sampled batch), computed at sample time
by :class:`APTReplayBuffer`. It maximises the entropy of the replay buffer's states, the objective SEMDICE's paper
argues is biased.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_semdice.common.buffers import PhysicsStateStore
from sb3_semdice.common.density import RunningRMS, RunningStd, knn_distances


class APTReplayBuffer(PhysicsStateStore, ReplayBuffer):
    """
    A replay buffer whose sampled batches carry APT's particle-based intrinsic reward instead of the
    stored environment reward, so an unmodified SB3 ``SAC`` maximises the entropy of the buffer's states.

    For each sampled transition (s, a, r, s'), the reward becomes

        r(s) = log(reward_offset + mean_j d_j(s) / rms)

    with d_1(s) <= ... <= d_k(s) the Euclidean distances, in observation space (after any
    ``VecNormalize``), from s to its ``knn_k`` nearest neighbours among the batch's other
    observations, and rms a running root-mean-square of all those distances. URLB's APT rewards
    the transition's current observation, as here, in the space of a learned representation.

    Two small departures from URLB's ``PBE``, which takes the k nearest among a batch that includes s itself
    (so its k=12 holds s at distance 0 and 11 neighbours) and divides by a running *mean* of the distances:
    here s is excluded and the normaliser is :class:`~sb3_semdice.common.density.RunningRMS`, shared with
    SEMDICE's density. Neither changes which states are rewarded more.

    The running RMS lives on the buffer; it is saved with ``model.save_replay_buffer``.

    :param buffer_size: Max number of elements in the buffer.
    :param observation_space: Observation space (a flat ``Box``).
    :param action_space: Action space.
    :param device: PyTorch device.
    :param n_envs: Number of parallel environments.
    :param optimize_memory_usage: SB3's memory-efficient variant of the buffer.
    :param handle_timeout_termination: Handle timeout termination (due to timelimit) separately
        and treat the task as an infinite horizon task.
    :param knn_k: Number of nearest neighbours (URLB's APT: 12).
    :param knn_avg: Average the distances to all ``knn_k`` neighbours (URLB's default); if False,
        use the distance to the ``knn_k``-th only.
    :param knn_rms: Divide the distances by their running RMS (URLB's default).
    :param reward_offset: The c in log(c + distance) (URLB's APT: 1).
    :param knn_standardize: Divide each observation dimension by its running standard deviation
        before the k-NN search (as SEMDICE's ``knn_standardize``); URLB's APT does not.
    :param store_physics_states: Keep each transition's physics state for relabelling
        (:class:`~sb3_semdice.common.buffers.PhysicsStateStore`).
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        knn_k: int = 12,
        knn_avg: bool = True,
        knn_rms: bool = True,
        reward_offset: float = 1.0,
        knn_standardize: bool = False,
        store_physics_states: bool = False,
    ):
        if not isinstance(observation_space, spaces.Box):
            raise ValueError(
                f"APTReplayBuffer needs a flat Box observation space, got {observation_space}: "
                "flatten Dict observations first (gymnasium.wrappers.FlattenObservation)."
            )
        if knn_k < 1:
            raise ValueError(f"knn_k must be at least 1, got {knn_k}.")
        if reward_offset <= 0:
            raise ValueError(f"reward_offset must be > 0 so that the log is finite, got {reward_offset}.")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            store_physics_states=store_physics_states,
        )
        self.knn_k = knn_k
        self.knn_avg = knn_avg
        self.knn_rms = knn_rms
        self.reward_offset = reward_offset
        self.knn_standardize = knn_standardize
        self.distance_rms = RunningRMS().to(self.device)
        self.observation_std = RunningStd(int(np.prod(observation_space.shape))).to(self.device)
        self.last_intrinsic_rewards: th.Tensor | None = None

    @th.no_grad()
    def intrinsic_reward(self, observations: th.Tensor) -> th.Tensor:
        """
        APT's reward of each observation, from its nearest neighbours among the others; it also
        updates the running RMS of the distances (when ``knn_rms``).

        :param observations: A batch of observations, shape ``[B, *obs_shape]``, B > ``knn_k``.
        :return: The rewards, shape [B, 1].
        """
        flat_observations = observations.flatten(start_dim=1).float()
        if self.knn_standardize:
            flat_observations = self.observation_std.standardize(flat_observations)
        distances = knn_distances(flat_observations, self.knn_k)
        if not self.knn_avg:
            distances = distances[:, -1:]
        if self.knn_rms:
            self.distance_rms.update(distances)
            # RunningRMS.rms is floored: a batch of identical states gets reward log(c), not NaN.
            distances = distances / self.distance_rms.rms
        return th.log(self.reward_offset + distances.mean(dim=1, keepdim=True))

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        samples = super()._get_samples(batch_inds, env)
        rewards = self.intrinsic_reward(samples.observations)
        self.last_intrinsic_rewards = rewards
        return samples._replace(rewards=rewards)


class APT(SAC):
    """
    APT-style particle-based state-entropy pre-training: SB3's ``SAC``, unchanged, learning from
    :class:`APTReplayBuffer`'s intrinsic reward. The environment's reward is stored but never used.

    Every ``SAC`` argument is accepted as a keyword (``learning_rate``, ``batch_size``, ``train_freq``,
    ``policy_kwargs`` ...); the batch is also APT's particle set, so ``batch_size`` must exceed ``knn_k``.
    Besides SAC's logs, each update records ``train/intrinsic_reward`` (mean over the last batch) and
    ``train/knn_distance_rms``.

    :param policy: The policy model to use (``"MlpPolicy"``, ...).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param knn_k: Number of nearest neighbours in the batch (URLB's APT: 12).
    :param knn_avg: Average over the ``knn_k`` neighbours (True) or use the ``knn_k``-th only.
    :param knn_rms: Normalise the distances by their running RMS.
    :param reward_offset: The c in log(c + distance).
    :param knn_standardize: Standardise each observation dimension before the k-NN search.
    :param kwargs: Keyword arguments of ``SAC``.
    """

    replay_buffer: APTReplayBuffer

    def __init__(
        self,
        policy: str | type,
        env: Any,
        knn_k: int = 12,
        knn_avg: bool = True,
        knn_rms: bool = True,
        reward_offset: float = 1.0,
        knn_standardize: bool = False,
        **kwargs: Any,
    ):
        replay_buffer_class = kwargs.pop("replay_buffer_class", None) or APTReplayBuffer
        if not issubclass(replay_buffer_class, APTReplayBuffer):
            raise ValueError(f"APT needs an APTReplayBuffer (sub)class, got {replay_buffer_class.__name__}.")
        if kwargs.get("n_steps", 1) != 1:
            raise ValueError("APT supports 1-step returns only: n-step returns would sum the stored env rewards.")
        batch_size = kwargs.get("batch_size", 256)
        if batch_size <= knn_k:
            raise ValueError(
                f"batch_size={batch_size} must exceed knn_k={knn_k}: each batch state needs knn_k neighbours."
            )
        replay_buffer_kwargs = {
            "knn_k": knn_k,
            "knn_avg": knn_avg,
            "knn_rms": knn_rms,
            "reward_offset": reward_offset,
            "knn_standardize": knn_standardize,
            **(kwargs.pop("replay_buffer_kwargs", None) or {}),
        }
        super().__init__(
            policy, env, replay_buffer_class=replay_buffer_class, replay_buffer_kwargs=replay_buffer_kwargs, **kwargs
        )

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        super().train(gradient_steps, batch_size)
        rewards = self.replay_buffer.last_intrinsic_rewards
        if rewards is not None:
            self.logger.record("train/intrinsic_reward", float(rewards.mean()))
            self.logger.record("train/knn_distance_rms", float(self.replay_buffer.distance_rms.rms))
