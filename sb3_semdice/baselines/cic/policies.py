"""CIC's encoders, and the SAC policy whose networks see the observation extended by the skill."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.torch_layers import create_mlp
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn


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
