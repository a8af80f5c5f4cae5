"""Features extractors that SB3's own do not cover."""

from __future__ import annotations

import torch as th
from gymnasium import spaces
from stable_baselines3.common.preprocessing import get_flattened_obs_dim
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, CombinedExtractor
from torch import nn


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


class _FlattenBatch(nn.Module):
    """Reshape each sample to one vector: scalar entries (a batch of shape ``[B]``) as well as any others."""

    def forward(self, observations: th.Tensor) -> th.Tensor:
        return observations.reshape(observations.shape[0], -1)


class CombinedDictExtractor(CombinedExtractor):
    """
    SB3's ``CombinedExtractor`` for Dict observations with images: a ``NatureCNN`` for each image entry, every other
    entry flattened, all concatenated. Its other entries are reshaped to ``[B, -1]`` instead of SB3's ``nn.Flatten``,
    which fails on scalar entries (see :class:`FlattenDictExtractor`); the weights and their names are SB3's, so that
    a SAC model built with this class takes them as they are.

    :param observation_space: A Dict observation space.
    :param cnn_output_dim: Number of features of each image entry's CNN.
    :param normalized_image: Whether the images are normalized already (this disables SB3's dtype and bounds checks).
    """

    def __init__(self, observation_space: spaces.Dict, cnn_output_dim: int = 256, normalized_image: bool = False):
        if not isinstance(observation_space, spaces.Dict):
            raise ValueError(f"CombinedDictExtractor needs a Dict observation space, got {observation_space}.")
        super().__init__(observation_space, cnn_output_dim=cnn_output_dim, normalized_image=normalized_image)
        for key, extractor in self.extractors.items():
            if isinstance(extractor, nn.Flatten):
                self.extractors[key] = _FlattenBatch()
