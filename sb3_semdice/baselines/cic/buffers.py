"""CIC's replay buffer: each transition's skill beside it, and the intrinsic reward in the state encoder's space."""

from __future__ import annotations

from typing import Any, NamedTuple, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize
from torch import nn

from sb3_semdice.baselines.apt import APTReplayBuffer


class SkillTransitions(NamedTuple):
    """A batch for the contrastive loss: flat observations, flat next observations and skills, all float32."""

    observations: th.Tensor
    next_observations: th.Tensor
    skills: th.Tensor


class CICReplayBuffer(APTReplayBuffer):
    """
    A replay buffer that keeps the skill each transition was taken under and samples the networks' inputs, [s; z]
    and [s'; z], with CIC's intrinsic reward in place of the stored environment reward: APT's particle reward
    (:class:`~sb3_semdice.baselines.APTReplayBuffer`) of the state encoder's embeddings of s'.

    :class:`CIC` attaches its state encoder as ``state_encoder`` when it builds or loads the buffer; the encoder is
    not pickled with the buffer (the model saves it), the running RMS of the distances is.

    :param buffer_size: Max number of elements in the buffer.
    :param observation_space: The environment's observation space (a ``Box``).
    :param action_space: Action space.
    :param device: PyTorch device.
    :param n_envs: Number of parallel environments.
    :param optimize_memory_usage: Must be False: SB3's memory-efficient variant is not supported.
    :param handle_timeout_termination: Handle timeout termination (due to timelimit) separately
        and treat the task as an infinite horizon task.
    :param skill_dim: Size of the skills.
    :param knn_k: Number of nearest neighbours (the authors' 16).
    :param knn_avg: Average the distances to all ``knn_k`` neighbours (the authors' default); if False,
        use the distance to the ``knn_k``-th only.
    :param knn_rms: Divide the distances by their running RMS.
    :param reward_offset: The c in log(c + distance) (the authors': 1).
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
        skill_dim: int = 64,
        knn_k: int = 16,
        knn_avg: bool = True,
        knn_rms: bool = True,
        reward_offset: float = 1.0,
        store_physics_states: bool = False,
    ):
        if optimize_memory_usage:
            raise ValueError(
                "CICReplayBuffer does not support optimize_memory_usage=True: it samples next observations from "
                "their own array. Pass optimize_memory_usage=False."
            )
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            handle_timeout_termination=handle_timeout_termination,
            knn_k=knn_k,
            knn_avg=knn_avg,
            knn_rms=knn_rms,
            reward_offset=reward_offset,
            store_physics_states=store_physics_states,
        )
        self.skill_dim = skill_dim
        self.skills = np.zeros((self.buffer_size, self.n_envs, skill_dim), dtype=np.float32)
        self.state_encoder: nn.Module | None = None

    def __getstate__(self) -> dict[str, Any]:
        # The encoder is the model's: a pickled copy would go stale as the model trains on.
        return {**self.__dict__, "state_encoder": None}

    def store_skills(self, skills: np.ndarray) -> None:
        """
        Set the skills of the transitions that the next ``add`` stores.

        :param skills: One skill per env, shape [n_envs, skill_dim].
        """
        self.skills[self.pos] = skills

    def sample_transitions(self, batch_size: int, env: VecNormalize | None = None) -> SkillTransitions:
        """
        A batch for the contrastive loss, drawn as SAC's batches are; it carries no reward.

        :param batch_size: Number of transitions.
        :param env: The ``VecNormalize`` that normalises the observations, if any.
        :return: The transitions' observations, next observations and skills.
        """
        upper_bound = self.buffer_size if self.full else self.pos
        batch_inds = np.random.randint(0, upper_bound, size=batch_size)
        env_indices = np.random.randint(0, high=self.n_envs, size=batch_size)
        return self._transitions(batch_inds, env_indices, env)

    def _transitions(
        self, batch_inds: np.ndarray, env_indices: np.ndarray, env: VecNormalize | None
    ) -> SkillTransitions:
        arrays = (
            self._normalize_obs(self.observations[batch_inds, env_indices], env),
            self._normalize_obs(self.next_observations[batch_inds, env_indices], env),
            self.skills[batch_inds, env_indices],
        )
        batch = len(batch_inds)
        return SkillTransitions(
            *(self.to_torch(cast(np.ndarray, array).reshape(batch, -1)).float() for array in arrays)
        )

    def _get_samples(self, batch_inds: np.ndarray, env: VecNormalize | None = None) -> ReplayBufferSamples:
        if self.state_encoder is None:
            raise RuntimeError("CICReplayBuffer has no state encoder to reward with: CIC attaches its own.")
        env_indices = np.random.randint(0, high=self.n_envs, size=len(batch_inds))
        transitions = self._transitions(batch_inds, env_indices, env)
        with th.no_grad():
            embeddings = self.state_encoder(transitions.next_observations)
        rewards = self.intrinsic_reward(embeddings)
        self.last_intrinsic_rewards = rewards
        # As in SB3's buffer: only a termination that is no time-out stops the bootstrap.
        dones = self.dones[batch_inds, env_indices] * (1 - self.timeouts[batch_inds, env_indices])
        return ReplayBufferSamples(
            observations=th.cat([transitions.observations, transitions.skills], dim=1),
            actions=self.to_torch(self.actions[batch_inds, env_indices]),
            next_observations=th.cat([transitions.next_observations, transitions.skills], dim=1),
            dones=self.to_torch(dones.reshape(-1, 1)),
            rewards=rewards,
        )
