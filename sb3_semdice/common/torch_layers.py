"""Features extractors that SB3's own do not cover."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor


class FlattenDictExtractor(BaseFeaturesExtractor):
    """
    Concatenate every entry of a Dict observation into one flat vector.

    SB3's ``CombinedExtractor`` flattens each entry with ``nn.Flatten``, which fails on
    scalar entries such as dm-control walker's ``height`` (a ``Box`` of shape ``()``
    arrives as a batch of shape ``[B]``). Reshaping each entry to ``[B, -1]`` handles
    scalars, vectors and SB3's one-hot encoded discrete entries alike.

    :param observation_space: A Dict observation space.
    """

    def __init__(self, observation_space: spaces.Dict) -> None:
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"FlattenDictExtractor needs a Dict observation space, got {observation_space}.")
        features_dim = sum(get_flattened_obs_dim(subspace) for subspace in observation_space.spaces.values())
        super().__init__(observation_space, features_dim)
        self.keys = list(observation_space.spaces.keys())

    def forward(self, observations: dict[str, th.Tensor]) -> th.Tensor:  # type: ignore[override]
        batch_size = observations[self.keys[0]].shape[0]
        return th.cat([observations[key].reshape(batch_size, -1) for key in self.keys], dim=1)
