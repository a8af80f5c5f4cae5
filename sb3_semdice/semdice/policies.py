"""
SEMDICE's networks: a SAC-shaped actor, twin Q networks, and the state functions nu and mu.

The actor and critic are SB3's own ``Actor`` and ``ContinuousCritic``, so that a trained
SEMDICE actor is an exact weight copy away from an SB3 ``SAC`` actor.
"""

from __future__ import annotations

import math
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_semdice.common.density import RunningMean, RunningRMS, RunningStd
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.common.validation import is_int, is_real


def create_state_function_net(features_dim: int, net_arch: list[int]) -> nn.Sequential:
    """
    The paper's state-function MLP: Linear -> LayerNorm -> Tanh, then (Linear -> ReLU) for
    each further hidden layer, then Linear(1).

    The LayerNorm + Tanh on the first layer bounds the features that mu sees, which keeps
    the log-sum-exp term from chasing a few extreme states.

    :param features_dim: Input size.
    :param net_arch: Hidden layer sizes; at least one.
    :return: The network, mapping [B, features_dim] to [B, 1].
    """
    if len(net_arch) == 0:
        raise ValueError("The nu/mu networks need at least one hidden layer: pass a non-empty state_net_arch.")
    layers: list[nn.Module] = [nn.Linear(features_dim, net_arch[0]), nn.LayerNorm(net_arch[0]), nn.Tanh()]
    for in_dim, out_dim in zip(net_arch[:-1], net_arch[1:]):
        layers += [nn.Linear(in_dim, out_dim), nn.ReLU()]
    layers.append(nn.Linear(net_arch[-1], 1))
    return nn.Sequential(*layers)


class StateFunction(BaseModel):
    """
    A scalar function of the state, s -> R, used for SEMDICE's nu (Bellman-flow multiplier)
    and mu (marginalisation multiplier).

    :param observation_space: Observation space.
    :param action_space: Action space (unused by the network, required by ``BaseModel``).
    :param net_arch: Hidden layer sizes.
    :param features_extractor: Network that maps observations to features.
    :param features_dim: Size of the features.
    :param normalize_images: Whether to divide image observations by 255.
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        normalize_images: bool = True,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.net_arch = net_arch
        self.value_net = create_state_function_net(features_dim, net_arch)

    def forward(self, obs: PyTorchObs) -> th.Tensor:
        """:return: The value at each observation, shape [B, 1]."""
        return self.value_net(self.extract_features(obs, self.features_extractor))


class SEMDICEPolicy(SACPolicy):
    """
    Policy class for SEMDICE: SB3's SAC actor and twin critic, plus the state functions
    ``nu_net`` and ``mu_net`` optimised together by ``dual_optimizer``.

    Takes every argument of :class:`stable_baselines3.sac.policies.SACPolicy`, and:

    :param state_net_arch: Hidden layer sizes of ``nu_net`` and ``mu_net`` (default ``[256, 256]``,
        the paper's shape).
    :param actor_std: A fixed, state-independent standard deviation of the actor's Gaussian (before
        the tanh), like the authors' exploration std of 0.2; ``None`` (default) learns it as SAC does.
        It is SAC's log-std layer frozen at zero weights and bias log(actor_std), so the hand-off to
        SAC stays an exact copy (and SAC then learns the std from there).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        net_arch: list[int] | dict[str, list[int]] | None = None,
        activation_fn: type[nn.Module] = nn.ReLU,
        use_sde: bool = False,
        log_std_init: float = -3,
        use_expln: bool = False,
        clip_mean: float = 2.0,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenExtractor,
        features_extractor_kwargs: dict[str, Any] | None = None,
        normalize_images: bool = True,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
        n_critics: int = 2,
        share_features_extractor: bool = False,
        state_net_arch: list[int] | None = None,
        actor_std: float | None = None,
    ):
        _check_observation_space(observation_space, features_extractor_class)
        _check_network_arguments(state_net_arch, n_critics)
        if actor_std is not None and not (is_real(actor_std) and math.isfinite(actor_std)):
            raise TypeError(f"actor_std must be a positive float (or None to learn the std), got {actor_std!r}.")
        if actor_std is not None and not actor_std > 0:
            raise ValueError(f"actor_std must be > 0 (or None to learn the std), got {actor_std}.")
        if actor_std is not None and use_sde:
            raise ValueError("actor_std fixes SAC's log-std layer, which gSDE does not have: drop actor_std or use_sde.")
        self.actor_std = actor_std
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=net_arch,
            activation_fn=activation_fn,
            use_sde=use_sde,
            log_std_init=log_std_init,
            use_expln=use_expln,
            clip_mean=clip_mean,
            features_extractor_class=features_extractor_class,
            features_extractor_kwargs=features_extractor_kwargs,
            normalize_images=normalize_images,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
            n_critics=n_critics,
            share_features_extractor=share_features_extractor,
        )
        self.state_net_arch = [256, 256] if state_net_arch is None else list(state_net_arch)
        self.nu_net = self.make_state_function()
        self.mu_net = self.make_state_function()
        self.dual_optimizer = self.optimizer_class(
            [*self.nu_net.parameters(), *self.mu_net.parameters()],
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )
        # The k-NN density is computed on the flat observation, independent of any learned features.
        self.observation_flattener = (
            FlattenDictExtractor(observation_space)
            if isinstance(observation_space, spaces.Dict)
            else FlattenExtractor(observation_space)
        )
        self.distance_rms = RunningRMS()
        self.observation_std = RunningStd(self.observation_flattener.features_dim)
        self.inverse_intrinsic_dim = RunningMean()

    def _build(self, lr_schedule: Schedule) -> None:
        # SAC's target critic has no use here: the Q target mu(s) + gamma nu(s') is built from nu and mu.
        self.actor = self.make_actor()
        if self.actor_std is not None:
            log_std_layer = self.actor.log_std
            with th.no_grad():
                log_std_layer.weight.zero_()
                log_std_layer.bias.fill_(math.log(self.actor_std))
            log_std_layer.requires_grad_(False)
        self.actor.optimizer = self.optimizer_class(
            self.actor.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )
        if self.share_features_extractor:
            self.critic = self.make_critic(features_extractor=self.actor.features_extractor)
            critic_parameters = [param for name, param in self.critic.named_parameters() if "features_extractor" not in name]
        else:
            self.critic = self.make_critic(features_extractor=None)
            critic_parameters = list(self.critic.parameters())
        self.critic.optimizer = self.optimizer_class(
            critic_parameters,
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self.optimizer_kwargs,
        )

    def make_state_function(self) -> StateFunction:
        """Build a fresh nu or mu network with its own features extractor."""
        features_extractor = self.make_features_extractor()
        return StateFunction(
            self.observation_space,
            self.action_space,  # type: ignore[arg-type]
            self.state_net_arch,
            features_extractor,
            features_extractor.features_dim,
            self.normalize_images,
        ).to(self.device)

    def flat_observations(self, obs: PyTorchObs) -> th.Tensor:
        """The observation as one float vector per sample, the space the k-NN density lives in."""
        return self.observation_flattener(preprocess_obs(obs, self.observation_space, self.normalize_images))

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            share_features_extractor=self.share_features_extractor,
            normalize_images=self.normalize_images,
            state_net_arch=self.state_net_arch,
            actor_std=self.actor_std,
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        super().set_training_mode(mode)
        self.nu_net.set_training_mode(mode)
        self.mu_net.set_training_mode(mode)


def _check_network_arguments(state_net_arch: Any, n_critics: Any) -> None:
    """Refuse what would otherwise fail deep inside torch, or build no network at all."""
    if state_net_arch is not None and not (
        isinstance(state_net_arch, (list, tuple)) and len(state_net_arch) > 0 and all(is_int(width) and width > 0 for width in state_net_arch)
    ):
        raise TypeError(
            f"state_net_arch must be a non-empty list of positive ints (the hidden layer sizes of nu and mu), got {state_net_arch!r}."
        )
    if not (is_int(n_critics) and n_critics >= 1):
        raise ValueError(f"n_critics must be an int >= 1 (the number of Q networks), got {n_critics!r}.")


def _check_observation_space(observation_space: spaces.Space, features_extractor_class: type) -> None:
    """Refuse observation spaces the chosen policy would silently mishandle."""
    subspaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
    flattens = issubclass(features_extractor_class, (FlattenExtractor, FlattenDictExtractor))
    if flattens and any(is_image_space(subspace, check_channels=False) for subspace in subspaces):
        raise ValueError(
            f"SEMDICE's policies are state-based, but the observation space {observation_space} holds images: "
            "the k-NN state density and the MLPs would run on raw pixels. Use state observations "
            "(e.g. sb3_semdice.envs or Shimmy's dm_control ids), or pass "
            "policy_kwargs=dict(features_extractor_class=...) with an image encoder of your own."
        )
    if isinstance(observation_space, spaces.Dict) and issubclass(features_extractor_class, FlattenExtractor):
        raise ValueError(
            f"The observation space is a Dict ({list(observation_space.spaces)}): use "
            'SEMDICE("MultiInputPolicy", env), or flatten it with gymnasium.wrappers.FlattenObservation.'
        )


class MultiInputPolicy(SEMDICEPolicy):
    """:class:`SEMDICEPolicy` for Dict observations; every entry, scalar ones included, is flattened."""

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = FlattenDictExtractor,
        **kwargs: Any,
    ):
        super().__init__(observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs)


MlpPolicy = SEMDICEPolicy
