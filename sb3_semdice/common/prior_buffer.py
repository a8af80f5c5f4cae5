"""
A replay buffer whose batches mix a fixed set of prior transitions (the pre-training's data, relabelled for the
task) with the transitions the model collects itself: RLPD's symmetric sampling (Ball et al., 2023) by default.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from sb3_semdice.common.spaces import check_same_spaces


class PriorDataReplayBuffer(ReplayBuffer):
    """
    SB3's ``ReplayBuffer`` for the model's own transitions, beside a fixed ``prior`` buffer whose transitions every
    batch mixes in: ``prior_fraction`` of each batch (rounded) comes from the prior data and the rest from the
    model's own, or with ``prior_fraction=None`` the batch is drawn uniformly from both together. While either holds
    nothing, the batch comes from the other.

    The model's zip records only the class and ``prior_fraction``, so ``SAC.load`` rebuilds it empty, without prior
    data; ``save_replay_buffer`` pickles the prior data with the rest, so ``load_replay_buffer`` restores both.

    :param buffer_size: the model's own transitions it holds (the prior data come on top)
    :param observation_space: observation space (not a Dict: use an array-observation environment)
    :param action_space: action space
    :param device: PyTorch device
    :param n_envs: number of parallel environments
    :param optimize_memory_usage: SB3's memory-efficient variant, for the model's own transitions
    :param handle_timeout_termination: handle timeout termination (due to timelimit) separately
    :param prior_fraction: the share of each batch from the prior data, in [0, 1], or ``None`` (one pool)
    """

    #: Draw whole batches from the prior data (an offline update), whatever the model's own transitions.
    prior_only = False

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        prior_fraction: float | None = 0.5,
    ):
        if isinstance(observation_space, spaces.Dict):
            raise ValueError(
                "PriorDataReplayBuffer holds array observations, not a Dict: flatten the observations "
                "(the urlb/... environments do by default)."
            )
        if prior_fraction is not None and not 0 <= prior_fraction <= 1:
            raise ValueError(f"prior_fraction must be in [0, 1] or None, not {prior_fraction!r}.")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.prior_fraction = prior_fraction
        self.prior: ReplayBuffer | None = None

    def set_prior(self, prior: ReplayBuffer) -> None:
        """
        :param prior: the prior transitions, e.g. :func:`~sb3_semdice.common.relabel.relabel`'s buffer; sampled
            on this buffer's device
        :raises ValueError: for a prior of other spaces (a ``SpaceMismatchError``), a Dict one, or an empty one
        """
        if isinstance(prior, DictReplayBuffer) or not isinstance(prior, ReplayBuffer):
            raise ValueError(f"The prior data must be an SB3 ReplayBuffer of array observations, not {prior!r}.")
        if prior.size() == 0:
            raise ValueError("The prior buffer holds no transitions.")
        check_same_spaces(
            "the model",
            (self.observation_space, self.action_space),
            "the prior data",
            (prior.observation_space, prior.action_space),
            refused="Cannot mix this prior data into the model's batches",
            fix="Hand on data of the same domain.",
        )
        prior.device = self.device
        self.prior = prior

    def prior_size(self) -> int:
        """:return: the prior transitions held (0 without prior data)"""
        return 0 if self.prior is None else self.prior.size() * self.prior.n_envs

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        prior_count = self._prior_count(batch_size)
        if prior_count == 0:
            return super().sample(batch_size, env)
        assert self.prior is not None
        prior = self.prior.sample(prior_count, env)
        if prior_count == batch_size:
            return prior
        return _concatenate(prior, super().sample(batch_size - prior_count, env))

    def _prior_count(self, batch_size: int) -> int:
        """:return: how many of a batch's transitions come from the prior data"""
        prior, own = self.prior_size(), self.size() * self.n_envs
        if prior and self.prior_only:
            return batch_size
        if prior == 0 or own == 0:
            return batch_size if prior else 0
        if self.prior_fraction is None:
            return int(np.random.binomial(batch_size, prior / (prior + own)))
        return round(self.prior_fraction * batch_size)


def _concatenate(first: ReplayBufferSamples, second: ReplayBufferSamples) -> ReplayBufferSamples:
    """:return: the two batches as one, field by field (a field that both leave ``None`` stays ``None``)"""
    fields: list[Any] = []
    for one, other in zip(first, second, strict=True):
        if one is None and other is None:
            fields.append(None)
        elif one is None or other is None:
            raise ValueError("The prior and the own batch have different fields: build both with SB3's ReplayBuffer.")
        else:
            fields.append(th.cat([one, other]))
    return type(first)(*fields)
