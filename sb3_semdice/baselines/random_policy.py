"""The uniform random policy, behind SB3's ``predict`` signature."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from gymnasium import spaces


class RandomPolicy:
    """
    The uniform random policy, with SB3's ``predict`` signature so that evaluation code can treat it
    like a trained model.

    :param action_space: The space to sample from (copied, so seeding leaves the original alone).
    :param seed: Seed of the sampler.
    """

    def __init__(self, action_space: spaces.Space, seed: int | None = None):
        self.action_space = copy.deepcopy(action_space)
        self.action_space.seed(seed)

    def predict(
        self,
        observation: Any,
        state: tuple[np.ndarray, ...] | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """
        :param observation: One (unvectorised) observation; ignored.
        :param state: Ignored (no recurrent state).
        :param episode_start: Ignored.
        :param deterministic: Ignored: the policy is uniform either way.
        :return: A uniformly random action, and ``None`` for the recurrent state.
        """
        return self.action_space.sample(), None
