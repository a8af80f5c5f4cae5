"""The CIC algorithm: SB3's SAC on a skill-conditioned policy, its encoders trained by the contrastive loss."""

from __future__ import annotations

import math
from typing import Any, ClassVar, cast

import numpy as np
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback
from stable_baselines3.common.utils import is_vectorized_observation

from sb3_semdice.baselines.cic.buffers import CICReplayBuffer
from sb3_semdice.baselines.cic.policies import CICEncoders, CICPolicy
from sb3_semdice.common.validation import is_int, is_real
from sb3_semdice.semdice.arguments import UnsupportedSpaceError


class CIC(SAC):
    """
    Contrastive Intrinsic Control: SB3's ``SAC`` learning a skill-conditioned policy from
    :class:`CICReplayBuffer`'s intrinsic reward, while the encoders learn CIC's contrastive loss. The environment's
    reward is stored but never used.

    Each env acts under a skill z ~ U[0, 1]^skill_dim, drawn at its episode start and after ``skill_update_freq``
    steps under the same skill; ``model.skills`` holds the current ones, one row per env, and each transition is
    stored with its skill. Each ``train`` call takes ``gradient_steps`` contrastive steps of the encoders, each on
    a batch of its own, then SAC's ``gradient_steps`` updates.

    Every ``SAC`` argument is accepted as a keyword (``learning_rate``, ``batch_size``, ``train_freq``,
    ``policy_kwargs`` ...), except ``n_steps`` > 1; ``policy_kwargs`` may also set :class:`CICPolicy`'s
    ``encoder_net_arch``. The batch is also the particle set, so ``batch_size`` must exceed ``knn_k``. Besides SAC's
    logs, each update records ``train/cic_loss`` (mean over the update's contrastive steps),
    ``train/intrinsic_reward`` (mean over the last batch) and ``train/knn_distance_rms``.

    :param policy: ``"MlpPolicy"`` (:class:`CICPolicy`) or a subclass of :class:`CICPolicy`.
    :param env: The environment to learn from (if registered in Gym, can be str), with ``Box`` observations and
        actions.
    :param skill_dim: Size of the skills (the authors': 64).
    :param skill_update_freq: Steps an env acts under one skill before it draws the next (the authors': 50).
    :param temperature: Temperature of the contrastive loss (the authors': 0.5).
    :param knn_k: Number of nearest neighbours in the batch (the authors': 16).
    :param knn_avg: Average over the ``knn_k`` neighbours (True) or use the ``knn_k``-th only.
    :param knn_rms: Normalise the distances by their running RMS.
    :param reward_offset: The c in log(c + distance).
    :param kwargs: Keyword arguments of ``SAC``.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"MlpPolicy": CICPolicy}
    policy: CICPolicy
    replay_buffer: CICReplayBuffer
    encoders: CICEncoders

    def __init__(
        self,
        policy: str | type[CICPolicy],
        env: GymEnv | str,
        skill_dim: int = 64,
        skill_update_freq: int = 50,
        temperature: float = 0.5,
        knn_k: int = 16,
        knn_avg: bool = True,
        knn_rms: bool = True,
        reward_offset: float = 1.0,
        **kwargs: Any,
    ):
        _check_settings(policy, skill_dim, skill_update_freq, temperature, knn_k, kwargs)
        self.skill_dim = skill_dim
        self.skill_update_freq = skill_update_freq
        self.temperature = temperature
        # Drawn once the env count is known (_setup_model), or loaded with the model.
        self.skills = np.empty((0, skill_dim), dtype=np.float32)
        self.skill_steps = np.empty(0, dtype=np.int64)
        replay_buffer_kwargs = {
            "knn_k": knn_k,
            "knn_avg": knn_avg,
            "knn_rms": knn_rms,
            "reward_offset": reward_offset,
            **(kwargs.pop("replay_buffer_kwargs", None) or {}),
            "skill_dim": skill_dim,
        }
        policy_kwargs = {**(kwargs.pop("policy_kwargs", None) or {}), "skill_dim": skill_dim}
        replay_buffer_class = kwargs.pop("replay_buffer_class", None) or CICReplayBuffer
        try:
            super().__init__(
                policy,
                env,
                replay_buffer_class=replay_buffer_class,
                replay_buffer_kwargs=replay_buffer_kwargs,
                policy_kwargs=policy_kwargs,
                **kwargs,
            )
        except (AssertionError, ValueError):
            # SB3's errors for these spaces name no remedy, or one CIC has not (MultiInputPolicy).
            _check_spaces(getattr(self, "observation_space", None), getattr(self, "action_space", None))
            raise

    def _setup_model(self) -> None:
        _check_spaces(self.observation_space, self.action_space)
        super()._setup_model()
        self.replay_buffer.state_encoder = self.encoders.state_net
        # A loaded model keeps the skills it was saved with, if it has as many envs.
        if len(self.skills) != self.n_envs:
            self._start_skills()

    def _create_aliases(self) -> None:
        super()._create_aliases()
        self.encoders = self.policy.encoders

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        env_resets = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        # The envs start new episodes, each under a new skill.
        if env_resets:
            self._start_skills()
        return result

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # Stored under the skill its action was chosen with; the next step may act under a new one.
        self.replay_buffer.store_skills(self.skills)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        self.skill_steps += 1
        self._draw_skills((self.skill_steps >= self.skill_update_freq) | dones)

    def _start_skills(self) -> None:
        """Give every env a fresh skill, as at its episode start."""
        self.skills = np.zeros((self.n_envs, self.skill_dim), dtype=np.float32)
        self.skill_steps = np.zeros(self.n_envs, dtype=np.int64)
        self._draw_skills(np.ones(self.n_envs, dtype=bool))

    def _draw_skills(self, envs: np.ndarray) -> None:
        """
        Draw a skill z ~ U[0, 1]^skill_dim for each env that ``envs`` marks.

        :param envs: Boolean mask over the envs, shape [n_envs].
        """
        self.skills[envs] = np.random.random((int(envs.sum()), self.skill_dim))
        self.skill_steps[envs] = 0

    def train(self, gradient_steps: int, batch_size: int = 64) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.encoders.optimizer)
        losses = [self._contrastive_step(batch_size) for _ in range(gradient_steps)]
        super().train(gradient_steps, batch_size)
        self.logger.record("train/cic_loss", float(np.mean(losses)))
        rewards = self.replay_buffer.last_intrinsic_rewards
        if rewards is not None:
            self.logger.record("train/intrinsic_reward", float(rewards.mean()))
            self.logger.record("train/knn_distance_rms", float(self.replay_buffer.distance_rms.rms))

    def _contrastive_step(self, batch_size: int) -> float:
        """One optimiser step of the encoders on the contrastive loss of a fresh batch; :return: the loss."""
        batch = self.replay_buffer.sample_transitions(batch_size, env=self._vec_normalize_env)
        loss = self.encoders.contrastive_loss(
            batch.observations, batch.next_observations, batch.skills, self.temperature
        )
        self.encoders.optimizer.zero_grad()
        loss.backward()
        self.encoders.optimizer.step()
        return loss.item()

    def predict(
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
        skill: np.ndarray | None = None,
    ) -> tuple[np.ndarray, tuple[np.ndarray, ...] | None]:
        """
        The policy's action for observations of the environment, under a skill.

        :param observation: One observation, or a batch of them.
        :param state: Ignored (no recurrent state).
        :param episode_start: Ignored.
        :param deterministic: Whether to return deterministic actions.
        :param skill: The skill to act under, shape [skill_dim], or one per observation. By default a batch of
            ``n_envs`` observations acts under the envs' current skills (as in training), any other under the
            first env's.
        :return: The actions, and ``None`` for the recurrent state.
        """
        return self.policy.predict(self._with_skills(observation, skill), state, episode_start, deterministic)

    def _with_skills(self, observation: np.ndarray | dict[str, np.ndarray], skill: np.ndarray | None) -> np.ndarray:
        """:return: The networks' input [s; z] for each observation (see :meth:`predict`), batched as given."""
        vectorized = is_vectorized_observation(cast(np.ndarray, observation), self.observation_space)
        observation_size = int(np.prod(self.observation_space.shape))  # type: ignore[arg-type]
        observations = np.asarray(observation, dtype=np.float32).reshape(-1, observation_size)
        if skill is None:
            skill = self.skills if len(observations) == len(self.skills) else self.skills[0]
        skills = np.asarray(skill, dtype=np.float32)
        if skills.shape not in ((self.skill_dim,), (len(observations), self.skill_dim)):
            raise ValueError(
                f"skill must have shape ({self.skill_dim},) or ({len(observations)}, {self.skill_dim}) for these "
                f"observations, got {skills.shape}."
            )
        extended = np.concatenate([observations, np.broadcast_to(skills, (len(observations), self.skill_dim))], axis=1)
        return extended if vectorized else extended[0]

    def load_replay_buffer(self, path: Any, truncate_last_traj: bool = True) -> None:
        super().load_replay_buffer(path, truncate_last_traj)
        if not isinstance(self.replay_buffer, CICReplayBuffer):
            raise ValueError(
                f"CIC learns from a CICReplayBuffer, got a {type(self.replay_buffer).__name__}: its batches would "
                "carry the stored environment rewards."
            )
        self.replay_buffer.state_encoder = self.encoders.state_net

    def _excluded_save_params(self) -> list[str]:
        # An alias of the policy's module, which the policy's state dict saves.
        return [*super()._excluded_save_params(), "encoders"]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts, variables = super()._get_torch_save_params()
        return [*state_dicts, "encoders.optimizer"], variables


def _check_settings(
    policy: Any, skill_dim: Any, skill_update_freq: Any, temperature: Any, knn_k: int, kwargs: dict[str, Any]
) -> None:
    """Refuse CIC's own arguments, and the SAC arguments it cannot take, before anything is built."""
    if isinstance(policy, type) and not issubclass(policy, CICPolicy):
        raise ValueError(f"CIC needs 'MlpPolicy' or a CICPolicy subclass, got {policy.__name__}.")
    for name, value in (("skill_dim", skill_dim), ("skill_update_freq", skill_update_freq)):
        if not is_int(value):
            raise TypeError(f"{name} must be an int, got {value!r}.")
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}.")
    if not is_real(temperature):
        raise TypeError(f"temperature must be a float, got {temperature!r}.")
    if not (math.isfinite(temperature) and temperature > 0):
        raise ValueError(f"temperature must be > 0 and finite, got {temperature}.")
    if kwargs.get("n_steps", 1) != 1:
        raise ValueError("CIC supports 1-step returns only: n-step returns would sum the stored env rewards.")
    batch_size = kwargs.get("batch_size", 256)
    if batch_size <= knn_k:
        raise ValueError(f"batch_size={batch_size} must exceed knn_k={knn_k}: each batch state needs knn_k neighbours.")
    replay_buffer_class = kwargs.get("replay_buffer_class") or CICReplayBuffer
    if not issubclass(replay_buffer_class, CICReplayBuffer):
        raise ValueError(f"CIC needs a CICReplayBuffer (sub)class, got {replay_buffer_class.__name__}.")
    if "skill_dim" in (kwargs.get("policy_kwargs") or {}):
        raise ValueError("Pass skill_dim to CIC itself, not in policy_kwargs: the policy and the buffer share it.")


def _check_spaces(observation_space: spaces.Space | None, action_space: spaces.Space | None) -> None:
    """Refuse the spaces CIC cannot learn in (``None``: not known yet), naming the remedy."""
    if observation_space is not None and not isinstance(observation_space, spaces.Box):
        raise UnsupportedSpaceError(
            f"CIC needs a Box observation space, got {observation_space}: flatten Dict observations first "
            "(gymnasium.wrappers.FlattenObservation)."
        )
    if action_space is not None and not isinstance(action_space, spaces.Box):
        raise UnsupportedSpaceError(
            f"CIC needs a continuous (Box) action space, got {action_space}: its actor is SAC's squashed Gaussian."
        )
