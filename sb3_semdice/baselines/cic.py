"""
Contrastive Intrinsic Control (CIC; Laskin et al., 2022, "CIC: Contrastive Intrinsic Control for Unsupervised Skill
Discovery") as a reward-free pre-training baseline, and the hand-off of its actor, one skill fixed, to a plain SB3
``SAC`` for a downstream task (:func:`~sb3_semdice.baselines.sac_from_cic`).

Taken from the authors' code, github.com/rll-research/cic, ``agent/cic.py`` and ``agent/cic.yaml`` (built on URLB's
``agent/ddpg.py``):

* Skills z ~ U[0, 1]^64 (``skill_dim: 64``), drawn at every episode start and every 50 steps
  (``update_skill_every_step: 50``) and stored with each transition; the actor and the critic see [s; z].
* Three encoders into a space of ``skill_dim`` dimensions, each an MLP with two hidden layers of 1024 units and ReLU
  (``hidden_dim: 1024``): a state encoder (``state_net``) applied to s and to s', a transition encoder of the pair
  of state embeddings (``pred_net``) and a skill encoder (``skill_net``, ``project_skill: true``). The authors'
  ``next_state_net`` is built but never called: s' goes through the state encoder, as here.
* The contrastive loss (``compute_cpc_loss``): with unit-normalised skill embeddings q_i and transition embeddings
  k_j of a batch, the mean of -log[exp(q_i . k_i / T) / sum_{j != i} exp(q_i . k_j / T)] with temperature T = 0.5
  (``temp``), one step of its own Adam optimiser per update (``update_rep: true``), at the rate of the other
  networks (``lr: 1e-4`` for all of them there).
* The intrinsic reward, the authors' "knn" reward (``compute_apt_reward``): APT's particle entropy,
  log(1 + mean distance to the k = 16 nearest neighbours in the batch / a running scale), in the state encoder's
  embedding of the next observation s' (they pass ``next_obs`` as both the points and the neighbours), not in the
  transition embedding's space. The actor learns from this reward alone: the contrastive reward
  (``compute_intr_reward``, scaled by ``scale``) is defined but unused in pre-training.
* Fine-tuning fixes one skill, 0.5 in every dimension (``init_meta`` when not reward-free; the paper's choice of a
  skill by a grid sweep or CEM is not in the code): the default of :func:`~sb3_semdice.baselines.sac_from_cic`.

Where this departs from them:

* SB3's ``SAC`` learns the skill-conditioned policy instead of their DDPG, as for
  :class:`~sb3_semdice.baselines.APT`, with 1-step returns (their ``nstep: 3`` would sum stored env rewards) and
  SAC's defaults for the settings the harness gives every method alike. Theirs, to pass as SAC arguments:
  ``batch_size=1024``, ``learning_rate=1e-4``, ``tau=0.01``, ``train_freq=2``, hidden layers of 1024.
* A skill lasts 50 steps from its draw, and an episode start draws a new one; theirs are redrawn at every
  50th step of the run and at episode starts, which agree with this for their 1000-step episodes.
* Each contrastive step draws a batch of its own, before SAC's updates; theirs uses the update's batch.
* The reward is :class:`~sb3_semdice.baselines.APTReplayBuffer`'s: the neighbours leave out s' itself (their 16
  include it, at distance 0), the distances are divided by their running RMS (theirs by a running variance) and
  are not clipped (theirs subtract 0.0005, floored at 0).
* The denominator sums over j != i exactly, by a log-sum-exp with the positive pair masked; theirs sums over all j
  and subtracts e^(1/T), the largest value the positive term can take, then clamps at 1e-6.
* The networks keep PyTorch's initialisation (theirs is orthogonal).
* :func:`~sb3_semdice.baselines.sac_from_cic` hands off the actor only; theirs also copies the critic's first
  layer (``init_critic``).

The skill reaches the networks through their input, not through the environment:
:class:`~sb3_semdice.baselines.CICPolicy` is SB3's ``SACPolicy`` built on the observation space extended by the
skill, and :class:`~sb3_semdice.baselines.CICReplayBuffer` keeps each transition's skill beside it and samples
[s; z] and [s'; z]. The model's own observation space stays the environment's, so ``set_env``,
``CIC.load(path, env)``, the evaluation code and the downstream tasks see the task's observations, and
:meth:`CIC.predict <sb3_semdice.baselines.CIC.predict>` appends the current skill (or one it is given). A wrapper
appending z to the env's observations would instead put z in the model's observation space and make every caller
supply it. The encoders are a module of the policy, so SB3's ``save`` and ``CIC.load`` keep them with the actor
and the critic, and their optimiser is saved beside the others.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, NamedTuple, cast

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor, create_mlp
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, ReplayBufferSamples, Schedule
from stable_baselines3.common.utils import is_vectorized_observation
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from sb3_semdice.baselines.apt import APTReplayBuffer
from sb3_semdice.common.validation import is_int, is_real
from sb3_semdice.semdice.arguments import UnsupportedSpaceError

# The authors' fine-tuning skill, in every dimension.
FINETUNING_SKILL = 0.5


class CICEncoders(nn.Module):
    """
    CIC's encoders, into one embedding space of ``skill_dim`` dimensions: the contrastive loss pulls the embedding of
    each transition (s, s') towards the embedding of the skill it was taken under.

    :param observation_dim: Size of the flat observation.
    :param skill_dim: Size of the skills and of every embedding.
    :param net_arch: Hidden layer sizes of each encoder.
    :param activation_fn: Activation function.
    """

    optimizer: th.optim.Optimizer

    def __init__(self, observation_dim: int, skill_dim: int, net_arch: list[int], activation_fn: type[nn.Module]):
        super().__init__()
        self.state_net = nn.Sequential(*create_mlp(observation_dim, skill_dim, net_arch, activation_fn))
        self.transition_net = nn.Sequential(*create_mlp(2 * skill_dim, skill_dim, net_arch, activation_fn))
        self.skill_net = nn.Sequential(*create_mlp(skill_dim, skill_dim, net_arch, activation_fn))

    def embed_transitions(self, observations: th.Tensor, next_observations: th.Tensor) -> th.Tensor:
        """:return: The transition embeddings, from the state embeddings of s and s', shape [B, skill_dim]."""
        states = th.cat([self.state_net(observations), self.state_net(next_observations)], dim=1)
        return self.transition_net(states)

    def contrastive_loss(
        self, observations: th.Tensor, next_observations: th.Tensor, skills: th.Tensor, temperature: float
    ) -> th.Tensor:
        """
        CIC's noise-contrastive loss: each skill's embedding against its own transition's (the positive) and the
        batch's other transitions' (the negatives), by cosine similarity over ``temperature``.

        :param observations: Flat observations s, shape [B, observation_dim], B >= 2.
        :param next_observations: Flat next observations s', same shape.
        :param skills: The skills the transitions were taken under, shape [B, skill_dim].
        :param temperature: The temperature T.
        :return: The loss averaged over the batch, a scalar tensor.
        """
        queries = F.normalize(self.skill_net(skills), dim=1)
        keys = F.normalize(self.embed_transitions(observations, next_observations), dim=1)
        logits = queries @ keys.T / temperature
        is_positive = th.eye(len(logits), dtype=th.bool, device=logits.device)
        negatives = th.logsumexp(logits.masked_fill(is_positive, -math.inf), dim=1)
        return (negatives - logits.diagonal()).mean()


def _skill_extended_space(observation_space: spaces.Box, skill_dim: int) -> spaces.Box:
    """:return: The space of the networks' input [s; z]: the flat observation, then a skill in [0, 1]^skill_dim."""
    low = np.concatenate([observation_space.low.ravel(), np.zeros(skill_dim)]).astype(np.float32)
    high = np.concatenate([observation_space.high.ravel(), np.ones(skill_dim)]).astype(np.float32)
    return spaces.Box(low, high, dtype=np.float32)


class CICPolicy(SACPolicy):
    """
    SB3's ``SACPolicy`` whose actor and critic see the observation extended by the skill, [s; z], and which holds
    CIC's encoders (:class:`CICEncoders`) and their optimiser.

    :param observation_space: The environment's observation space (a ``Box``). The policy's own, which its
        ``predict`` expects, is that space flattened and followed by ``skill_dim`` entries in [0, 1].
    :param action_space: Action space.
    :param lr_schedule: Learning rate schedule, of the encoders too.
    :param skill_dim: Size of the skills.
    :param encoder_net_arch: Hidden layer sizes of each encoder (the authors': [1024, 1024]).
    :param kwargs: Keyword arguments of ``SACPolicy`` (``net_arch``, ``activation_fn``, ...).
    """

    def __init__(
        self,
        observation_space: spaces.Box,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        skill_dim: int = 64,
        encoder_net_arch: list[int] | None = None,
        **kwargs: Any,
    ):
        super().__init__(_skill_extended_space(observation_space, skill_dim), action_space, lr_schedule, **kwargs)
        self.env_observation_space = observation_space
        self.skill_dim = skill_dim
        self.encoder_net_arch = [1024, 1024] if encoder_net_arch is None else list(encoder_net_arch)
        observation_dim = int(np.prod(observation_space.shape))
        self.encoders = CICEncoders(observation_dim, skill_dim, self.encoder_net_arch, self.activation_fn)
        self.encoders.optimizer = self.optimizer_class(
            self.encoders.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        # The environment's space: the constructor extends it again.
        data.update(
            observation_space=self.env_observation_space,
            skill_dim=self.skill_dim,
            encoder_net_arch=self.encoder_net_arch,
        )
        return data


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


def sac_from_cic(cic: CIC, env: GymEnv | str, skill: float | np.ndarray = FINETUNING_SKILL, **kwargs: Any) -> SAC:
    """
    A plain SB3 ``SAC`` for a downstream task whose actor is CIC's actor with one skill fixed.

    For a fixed z the actor's first layer W [s; z] + b equals W_s s + (W_z z + b): the SAC's first layer gets W_s
    and the bias W_z z + b, and every other actor weight is copied, so its actions (the deterministic ones, and the
    mean and log-std of the stochastic ones) are CIC's under z for every observation. The critic starts fresh: CIC's
    values the intrinsic reward. The default skill is the authors' for fine-tuning, 0.5 in every dimension.

    :param cic: The pre-trained model.
    :param env: The downstream environment, with CIC's observation and action spaces.
    :param skill: The skill to fix: one float for every dimension, or an array of shape [skill_dim].
    :param kwargs: Further ``SAC`` arguments (``learning_rate``, ``seed``, ``device``, ...). The actor's
        architecture and ``use_sde`` are CIC's: neither they nor ``policy_kwargs`` may set them.
    :return: The SAC model.
    :raises ValueError: for a skill of another shape or not finite, settings that would change the actor, an actor
        the skill cannot be folded into, or an ``env`` whose spaces differ from CIC's
    """
    fixed_skill = _fixed_skill(skill, cic.skill_dim)
    actor_settings = _foldable_actor_settings(cic.policy)
    policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
    overrides = sorted((set(policy_kwargs) | set(kwargs)) & {*actor_settings, "use_sde"})
    if overrides:
        raise ValueError(f"{', '.join(overrides)} are CIC's: the hand-off copies its actor. Leave them out.")
    model = SAC("MlpPolicy", env, use_sde=cic.use_sde, policy_kwargs={**policy_kwargs, **actor_settings}, **kwargs)
    for kind, expected, got in (
        ("observation", cic.observation_space, model.observation_space),
        ("action", cic.action_space, model.action_space),
    ):
        if expected != got:
            raise ValueError(
                f"The {kind} spaces differ: CIC was pre-trained with {expected}, the SAC's environment has {got}. "
                "Fine-tune on a task of the pre-training domain."
            )
    model.actor.load_state_dict(_actor_state_under_skill(cic.actor, fixed_skill))
    return model


def sac_policy_from_cic(cic: CIC, skill: float | np.ndarray = FINETUNING_SKILL) -> SACPolicy:
    """
    A plain SB3 ``SACPolicy`` on the environment's observations whose actor is CIC's actor with one skill fixed, as
    :func:`sac_from_cic` folds it; its critic is fresh. This is the actor the fine-tuning hand-off
    (:func:`sb3_semdice.finetune.make_finetune_model`) copies from a CIC model.

    :param cic: The pre-trained model.
    :param skill: The skill to fix: one float for every dimension, or an array of shape [skill_dim].
    :return: The policy, on the CPU.
    :raises ValueError: for a skill of another shape or not finite, or an actor the skill cannot be folded into
    """
    fixed_skill = _fixed_skill(skill, cic.skill_dim)
    policy = SACPolicy(
        cic.observation_space,
        cast(spaces.Box, cic.action_space),
        cic.lr_schedule,
        use_sde=cic.use_sde,
        **_foldable_actor_settings(cic.policy),
    )
    policy.actor.load_state_dict(_actor_state_under_skill(cic.actor, fixed_skill))
    return policy


def _fixed_skill(skill: float | np.ndarray, skill_dim: int) -> np.ndarray:
    """:return: ``skill`` as an array of shape [skill_dim], a float repeated in every dimension"""
    fixed = np.asarray(skill, dtype=np.float32)
    if fixed.ndim == 0:
        fixed = np.full(skill_dim, fixed, dtype=np.float32)
    if fixed.shape != (skill_dim,) or not np.all(np.isfinite(fixed)):
        raise ValueError(f"skill must be a finite float or an array of shape ({skill_dim},), got {skill!r}.")
    return fixed


def _foldable_actor_settings(policy: CICPolicy) -> dict[str, Any]:
    """:return: The policy settings that give a SAC's actor CIC's architecture, once the skill is folded away."""
    if policy.features_extractor_class is not FlattenExtractor:
        raise ValueError(
            "The hand-off folds the skill into the actor's first linear layer, which needs SB3's FlattenExtractor "
            f"in front of it; CIC's policy has {policy.features_extractor_class.__name__}."
        )
    if not policy.actor_kwargs["net_arch"]:
        raise ValueError("The hand-off folds the skill into the actor's first hidden layer; CIC's actor has none.")
    return {
        "net_arch": policy.net_arch,
        "activation_fn": policy.activation_fn,
        **{key: policy.actor_kwargs[key] for key in ("log_std_init", "use_expln", "clip_mean")},
    }


@th.no_grad()
def _actor_state_under_skill(actor: Actor, skill: np.ndarray) -> dict[str, th.Tensor]:
    """:return: The state dict of ``actor`` with ``skill`` folded into its first layer's bias, for observations only"""
    first_layer = cast(nn.Linear, actor.latent_pi[0])
    observation_dim = first_layer.in_features - len(skill)
    state = actor.state_dict()
    state["latent_pi.0.weight"] = first_layer.weight[:, :observation_dim]
    skill_tensor = th.as_tensor(skill, device=first_layer.weight.device)
    state["latent_pi.0.bias"] = first_layer.bias + first_layer.weight[:, observation_dim:] @ skill_tensor
    return state
