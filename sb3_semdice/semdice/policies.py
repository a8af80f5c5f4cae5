"""
SEMDICE's networks: a SAC-shaped actor, an ensemble of Q networks, and the state functions nu and mu.

The actor is SB3's own ``Actor``, so that a trained SEMDICE actor is an exact weight copy away
from an SB3 ``SAC`` actor. The Q networks are one :class:`EnsembleCritic` whose head i holds
exactly the weights of SB3's ``ContinuousCritic.q_networks[i]`` (``q_network_state_dict``).

From pixels (``CnnPolicy``, or ``MultiInputPolicy`` with image entries) each network reads its observations through
a features extractor of its own by default, as in SB3's SAC, and the k-NN density is estimated in the features of a
fixed, randomly initialised copy of that extractor (RE3's choice; see :class:`SEMDICEPolicy`).
"""

from __future__ import annotations

import math
from functools import cache, partial
from itertools import pairwise
from typing import Any

import torch as th
from gymnasium import spaces
from stable_baselines3.common.policies import BaseModel
from stable_baselines3.common.preprocessing import get_action_dim, is_image_space, preprocess_obs
from stable_baselines3.common.torch_layers import BaseFeaturesExtractor, FlattenExtractor, NatureCNN
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

from sb3_semdice.common import augmentation
from sb3_semdice.common.density import (
    RunningMean,
    RunningRMS,
    RunningStd,
    inverse_intrinsic_dimension,
    knn_distances,
    knn_log_density,
    kozachenko_leonenko_log_density,
)
from sb3_semdice.common.torch_layers import CombinedDictExtractor, FlattenDictExtractor
from sb3_semdice.common.validation import is_int
from sb3_semdice.semdice.arguments import check_policy_arguments
from sb3_semdice.semdice.dual import LogDensity
from sb3_semdice.semdice.serialization import ensemble_optimizer_state, stack_q_network_state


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
    for in_dim, out_dim in pairwise(net_arch):
        layers += [nn.Linear(in_dim, out_dim), nn.ReLU(inplace=True)]
    layers.append(nn.Linear(net_arch[-1], 1))
    return nn.Sequential(*layers)


def _relus_in_place(module: nn.Module) -> None:
    """
    Make the ReLUs of ``module`` work in place: the same values and gradients (ReLU's backward reads its
    output), without a fresh [batch, width] tensor per layer. Only for ReLUs that follow a layer's output,
    never the observations.
    """
    for submodule in module.modules():
        if type(submodule) is nn.ReLU:
            submodule.inplace = True


def concat_observations(*observations: PyTorchObs) -> PyTorchObs:
    """Observations (arrays, or dicts of arrays key by key) concatenated along the batch."""
    if isinstance(observations[0], dict):
        return {key: th.cat([obs[key] for obs in observations]) for key in observations[0]}  # type: ignore[index]
    return th.cat(observations)  # type: ignore[arg-type]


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

    features_extractor: BaseFeaturesExtractor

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


class EnsembleLinear(nn.Module):
    """
    ``n_members`` independent linear layers applied in one batched matrix product.

    :param n_members: Number of members.
    :param in_features: Input size of each member.
    :param out_features: Output size of each member.
    """

    def __init__(self, n_members: int, in_features: int, out_features: int):
        super().__init__()
        # [n, in, out]: the transpose of nn.Linear's weight, as th.baddbmm takes it.
        self.weight = nn.Parameter(th.empty(n_members, in_features, out_features))
        self.bias = nn.Parameter(th.empty(n_members, 1, out_features))
        # nn.Linear's initialisation, member by member: both uniform in +-1/sqrt(in_features).
        bound = 1.0 / math.sqrt(in_features)
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, inputs: th.Tensor, frozen: bool = False) -> th.Tensor:
        """
        :param inputs: [n, B, in], or [B, in] given to every member.
        :param frozen: Treat the weights as constants: gradients reach the inputs only.
        :return: [n, B, out].
        """
        weight, bias = (self.weight.detach(), self.bias.detach()) if frozen else (self.weight, self.bias)
        if inputs.dim() == 2:
            inputs = inputs.expand(weight.shape[0], *inputs.shape)
        return th.baddbmm(bias, inputs, weight)


class EnsembleCritic(BaseModel):
    """
    ``n_critics`` Q networks Q_i(s, a) evaluated together: each layer is one batched matrix product
    over all heads. Head i has the shape of SB3's ``ContinuousCritic.q_networks[i]``
    (``create_mlp(features_dim + action_dim, 1, net_arch, activation_fn)``) and
    :meth:`q_network_state_dict` gives its weights in that module's layout; a state dict of
    that layout (``qf0.0.weight``, ...: SEMDICE models saved with SB3's critic) loads as well.

    :param observation_space: Observation space.
    :param action_space: Action space.
    :param net_arch: Hidden layer sizes of each head.
    :param features_extractor: Network that maps observations to features.
    :param features_dim: Size of the features.
    :param activation_fn: Activation after each hidden layer.
    :param normalize_images: Whether to divide image observations by 255.
    :param n_critics: Number of Q heads.
    :param share_features_extractor: Whether the features extractor is the actor's: then no
        gradient of the Q loss reaches it, as in SB3.
    """

    features_extractor: BaseFeaturesExtractor

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        net_arch: list[int],
        features_extractor: BaseFeaturesExtractor,
        features_dim: int,
        activation_fn: type[nn.Module] = nn.ReLU,
        normalize_images: bool = True,
        n_critics: int = 1,
        share_features_extractor: bool = True,
    ):
        super().__init__(
            observation_space, action_space, features_extractor=features_extractor, normalize_images=normalize_images
        )
        self.net_arch = list(net_arch)
        self.n_critics = n_critics
        self.share_features_extractor = share_features_extractor
        sizes = [features_dim + get_action_dim(self.action_space), *self.net_arch, 1]
        self.layers = nn.ModuleList(EnsembleLinear(n_critics, n_in, n_out) for n_in, n_out in pairwise(sizes))
        self.activation = activation_fn()
        _relus_in_place(self.activation)

    def features(self, obs: PyTorchObs) -> th.Tensor:
        """The features the heads read; a shared extractor is trained by the actor only."""
        with th.set_grad_enabled(not self.share_features_extractor):
            return self.extract_features(obs, self.features_extractor)

    def q_values(self, features: th.Tensor, actions: th.Tensor, frozen: bool = False) -> th.Tensor:
        """
        :param features: The observations' features, [B, features_dim].
        :param actions: [B, action_dim].
        :param frozen: Treat the heads' weights as constants (the actor's loss differentiates
            through them, not into them).
        :return: Every head's Q(s, a), [n_critics, B, 1].
        """
        hidden = th.cat([features, actions], dim=1)
        for layer in self.layers[:-1]:
            hidden = self.activation(layer(hidden, frozen))
        return self.layers[-1](hidden, frozen)

    def forward(self, obs: PyTorchObs, actions: th.Tensor) -> th.Tensor:
        """:return: Every head's Q(s, a), [n_critics, B, 1]."""
        return self.q_values(self.features(obs), actions)

    def q_network_state_dict(self, index: int) -> dict[str, th.Tensor]:
        """Head ``index``'s weights as the state dict of SB3's ``ContinuousCritic.q_networks[index]``."""
        state = {}
        for position, layer in enumerate(self.layers):
            assert isinstance(layer, EnsembleLinear)
            # create_mlp puts an activation module between consecutive linear layers.
            state[f"{2 * position}.weight"] = layer.weight[index].detach().t().clone()
            state[f"{2 * position}.bias"] = layer.bias[index, 0].detach().clone()
        return state

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        stack_q_network_state(state_dict, prefix, self.n_critics, len(self.layers))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


@cache
def _fused_adam_on_cpu() -> bool:
    """Whether this torch has a fused Adam for CPU tensors, where the policy is built: since 2.4 (on CUDA, before)."""
    try:
        th.optim.Adam([nn.Parameter(th.zeros(1))], fused=True)
    except RuntimeError:
        return False
    return True


# What the k-NN density reads (SEMDICEPolicy's knn_features).
KNN_FEATURES = ("auto", "observation", "random")


def has_images(observation_space: spaces.Space, normalize_images: bool) -> bool:
    """
    :param observation_space: A Box or Dict observation space.
    :param normalize_images: The policy's ``normalize_images``: without it, SB3's extractors take any 3-D Box for an
        image, whatever its dtype and bounds.
    :return: Whether the observation, or an entry of it, is an image as SB3's extractors see one.
    """
    return bool(image_keys(observation_space, normalize_images))


def image_keys(observation_space: spaces.Space, normalize_images: bool) -> list[str | None]:
    """:return: The Dict keys of the image entries (see :func:`has_images`), or ``[None]`` for an image Box."""
    entries = observation_space.spaces if isinstance(observation_space, spaces.Dict) else {None: observation_space}
    return [
        key
        for key, subspace in entries.items()
        if is_image_space(subspace, check_channels=False, normalized_image=not normalize_images)
    ]


def _check_pixel_arguments(knn_features: Any, shift: Any, images: bool, observation_space: spaces.Space) -> None:
    """Refuse a k-NN space or a random shift that SEMDICE does not know, or that the observations cannot take."""
    if not (isinstance(knn_features, str) and knn_features in KNN_FEATURES):
        raise ValueError(f"policy_kwargs['knn_features'] must be one of {KNN_FEATURES}, got {knn_features!r}.")
    if not is_int(shift):
        raise TypeError(f"policy_kwargs['random_shift'] must be an int (the largest shift in pixels), got {shift!r}.")
    if shift < 0:
        raise ValueError(f"policy_kwargs['random_shift'] must be >= 0 (0 disables it; DrQ shifts by 4), got {shift}.")
    if shift > 0 and not images:
        raise ValueError(
            f"policy_kwargs['random_shift'] shifts image observations, and {observation_space} holds none: drop it."
        )
    if shift > 0:
        augmentation.require_kornia("policy_kwargs['random_shift']")


# The fixed actor std of the default "auto" (scripts/tune_semdice.py, docs/benchmarks/defaults.rst).
DEFAULT_ACTOR_STD = 1.0
# The hidden layers of SB3's SACPolicy without a net_arch (SEMDICE's actor and Q heads), and of nu and mu by default.
DEFAULT_NET_ARCH = (256, 256)


class SEMDICEPolicy(SACPolicy):
    """
    Policy class for SEMDICE: SB3's SAC actor, the Q networks as one :class:`EnsembleCritic`, plus
    the state functions ``nu_net`` and ``mu_net`` optimised together by ``dual_optimizer``.
    Adam, unless ``optimizer_kwargs`` choose otherwise, steps each network with torch's fused kernel
    (on a CPU 4-5 times faster than its per-tensor loop, equal to float rounding), or where
    torch has none, with its ``foreach`` kernels.

    Takes every argument of :class:`stable_baselines3.sac.policies.SACPolicy`, and:

    :param n_critics: Number of Q heads (default 1). SEMDICE's Q target mu(s) + gamma nu(s') never
        bootstraps on Q, so SAC's twin-Q minimum has no overestimation to guard against here: on the
        tuning seeds one head scored as well as two (docs/benchmarks/defaults.rst) and
        trains 13-22 % faster. The hand-off fills both of SAC's heads from it.
    :param state_net_arch: Hidden layer sizes of ``nu_net`` and ``mu_net`` (default ``[256, 256]``,
        the paper's shape).
    :param actor_std: A fixed, state-independent standard deviation of the actor's Gaussian (before
        the tanh), or ``None`` to learn it as SAC does. It is SAC's log-std layer frozen at zero weights and
        bias log(actor_std), so the hand-off to SAC stays an exact copy (and SAC then learns the std from
        there). ``"auto"`` (default): 1.0, the value ``scripts/tune_semdice.py`` chose (the authors' 0.2 scored
        lowest on every domain, a learned std lower on quadruped and jaco), or ``None`` with ``use_sde``, whose
        noise matrix replaces the log-std layer.
    :param share_features_extractor: ``False`` (default, as SB3's SAC): the actor, the Q networks, nu and mu each have
        a features extractor of their own, trained by their own loss. ``True``: the Q networks read the actor's
        extractor, which only the actor's loss trains, as in SB3's SAC, so that a hand-off to
        ``SAC(share_features_extractor=True)`` goes on training it as it was trained; nu and mu keep their own,
        trained by the dual. DrQ and RAD do the opposite, training a shared encoder with the critic and detaching
        the actor; in SEMDICE nu and mu play the critic's part (Q regresses to mu(s) + gamma nu(s')), and they
        train their own extractors either way.
    :param knn_features: The space of the k-NN state density. ``"observation"``: the flat observation (for images,
        raw pixels). ``"random"``: the features of a fresh copy of the features extractor, frozen at its random
        initialisation and saved with the model, as RE3 (Seo et al., 2021) does: distances between raw pixels say
        little about how far apart states are, a random convolutional encoder preserves much of their structure,
        and a fixed one keeps the density's units still while the policy learns, at the cost of one more forward
        pass per batch. ``"auto"`` (default): ``"random"`` when the observations hold images, else ``"observation"``.
    :param random_shift: DrQ's random-shift augmentation of the image observations of each batch (a replicate pad of
        this many pixels and a random crop back, per sample; needs kornia), as the actor, the Q networks, nu and mu
        read them; the k-NN density reads the stored images. 0 (default) disables it; DrQ uses 4 at 84x84.
    """

    critic: EnsembleCritic  # type: ignore[assignment]  # SACPolicy declares SB3's ContinuousCritic
    actor_std: float | None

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
        n_critics: int = 1,
        share_features_extractor: bool = False,
        state_net_arch: list[int] | None = None,
        actor_std: float | str | None = "auto",
        knn_features: str = "auto",
        random_shift: int = 0,
    ):
        images = has_images(observation_space, normalize_images)
        _check_pixel_arguments(knn_features, random_shift, images, observation_space)
        self.knn_features = ("random" if images else "observation") if knn_features == "auto" else knn_features
        self.random_shift = random_shift
        self.image_keys = image_keys(observation_space, normalize_images)
        if actor_std == "auto":
            actor_std = None if use_sde else DEFAULT_ACTOR_STD
        check_policy_arguments(
            observation_space,
            features_extractor_class,
            net_arch,
            state_net_arch,
            n_critics,
            actor_std,
            use_sde,
            optimizer_kwargs,
        )
        assert not isinstance(actor_std, str)  # check_policy_arguments refused any other string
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
        self.state_net_arch = list(DEFAULT_NET_ARCH if state_net_arch is None else state_net_arch)
        self.nu_net = self.make_state_function()
        self.mu_net = self.make_state_function()
        self.dual_optimizer = self.optimizer_class(
            [*self.nu_net.parameters(), *self.mu_net.parameters()],
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self._optimizer_arguments(),
        )
        # The k-NN density is computed in a fixed space, independent of any learned features.
        self.density_encoder = self.make_density_encoder()
        # Parameter-free flattening extractors all compute the flat observation: SEMDICE then
        # computes it once per batch for the critic, nu and mu (the actor, SB3's, extracts its own).
        self.shares_flat_features = all(
            type(extractor) is type(self.density_encoder) and not list(extractor.parameters())
            for extractor in (
                self.critic.features_extractor,
                self.nu_net.features_extractor,
                self.mu_net.features_extractor,
            )
        )
        self.distance_rms = RunningRMS()
        self.observation_std = RunningStd(self.density_encoder.features_dim)
        self.inverse_intrinsic_dim = RunningMean()

    def _build(self, lr_schedule: Schedule) -> None:
        # SAC's target critic has no use here: the Q target mu(s) + gamma nu(s') is built from nu and mu.
        self.actor = self.make_actor()
        # SB3's Actor builds its ReLUs out of place; only its weights are handed on.
        _relus_in_place(self.actor.latent_pi)
        if self.actor_std is not None:
            log_std_layer = self.actor.log_std
            assert isinstance(log_std_layer, nn.Linear)  # gSDE's log-std is a parameter, but actor_std excludes gSDE
            with th.no_grad():
                log_std_layer.weight.zero_()
                log_std_layer.bias.fill_(math.log(self.actor_std))
            log_std_layer.requires_grad_(False)
        self.actor.optimizer = self.optimizer_class(
            self.actor.parameters(),
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self._optimizer_arguments(),
        )
        if self.share_features_extractor:
            self.critic = self.make_critic(features_extractor=self.actor.features_extractor)
            critic_parameters = [
                param for name, param in self.critic.named_parameters() if "features_extractor" not in name
            ]
        else:
            self.critic = self.make_critic(features_extractor=None)
            critic_parameters = list(self.critic.parameters())
        self.critic.optimizer = self.optimizer_class(
            critic_parameters,
            lr=lr_schedule(1),  # type: ignore[call-arg]
            **self._optimizer_arguments(),
        )
        # Models saved with SB3's ContinuousCritic hold its optimizer state: map it onto the heads.
        n_layers = len(self.critic.layers)
        self.critic.optimizer.register_load_state_dict_pre_hook(
            partial(ensemble_optimizer_state, len(critic_parameters) - 2 * n_layers, self.critic.n_critics, n_layers)
        )

    def make_critic(self, features_extractor: BaseFeaturesExtractor | None = None) -> EnsembleCritic:  # type: ignore[override]
        critic_kwargs = self._update_features_extractor(self.critic_kwargs, features_extractor)
        return EnsembleCritic(**critic_kwargs).to(self.device)

    def _optimizer_arguments(self) -> dict[str, Any]:
        """``optimizer_kwargs``, with Adam's fused (else foreach) kernels unless they choose an implementation."""
        if issubclass(self.optimizer_class, th.optim.Adam) and not {"foreach", "fused"} & self.optimizer_kwargs.keys():
            return {("fused" if _fused_adam_on_cpu() else "foreach"): True, **self.optimizer_kwargs}
        return self.optimizer_kwargs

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

    def make_density_encoder(self) -> BaseFeaturesExtractor:
        """
        The map from observations to the space of the k-NN density (see ``knn_features``): a flattening, or a fresh
        features extractor that no optimizer holds and no gradient reaches.
        """
        if self.knn_features == "observation":
            if isinstance(self.observation_space, spaces.Dict):
                return FlattenDictExtractor(self.observation_space)
            return FlattenExtractor(self.observation_space)
        return self.make_features_extractor().requires_grad_(False).to(self.device)

    def flat_observations(self, obs: PyTorchObs) -> th.Tensor:
        """The observation as one float vector per sample in the space the k-NN density lives in."""
        return self.density_encoder(preprocess_obs(obs, self.observation_space, self.normalize_images))

    def augment(self, obs: PyTorchObs) -> PyTorchObs:
        """The observations with their images randomly shifted (``random_shift``); as they are when it is 0."""
        if self.random_shift == 0:
            return obs
        if isinstance(obs, dict):
            return {
                key: augmentation.random_shift(value, self.random_shift) if key in self.image_keys else value
                for key, value in obs.items()
            }
        return augmentation.random_shift(obs, self.random_shift)

    @th.no_grad()
    def knn_log_density(
        self, flat_obs: th.Tensor, k: int, dim: th.Tensor | None, shift: float, standardize: bool
    ) -> LogDensity:
        """
        The data's k-NN log-density at each batch state, estimated inside the batch with copies of a
        state excluded from its neighbours, in two forms (see :class:`LogDensity`); updates the
        running scales.

        :param flat_obs: The batch's flat observations.
        :param k: The neighbours per state.
        :param dim: The density exponent, or ``None`` for the running estimate of the data's intrinsic dimension.
        :param shift: The floor added to the RMS-normalised k-NN distance before the log.
        :param standardize: Divide each observation dimension by its running standard deviation first.
        """
        if standardize:
            flat_obs = self.observation_std.standardize(flat_obs)
        distances = knn_distances(flat_obs, k, exclude_duplicates=True)
        mean_distances = distances.mean(dim=1)
        self.distance_rms.update(mean_distances)
        if dim is None:
            self.inverse_intrinsic_dim.update(inverse_intrinsic_dimension(distances))
            dim = 1.0 / self.inverse_intrinsic_dim.mean
        batch_size, observation_size = flat_obs.shape
        fixed_units = kozachenko_leonenko_log_density(distances[:, -1], observation_size, k, batch_size)
        if standardize:
            # The distances are in units of the running std: map the density back to the observation's units.
            fixed_units = fixed_units - th.log(self.observation_std.std).sum()
        return LogDensity(
            log_density=knn_log_density(mean_distances, dim, scale=self.distance_rms.rms, shift=shift),
            dim=dim,
            fixed_units_log_density=fixed_units,
        )

    def critic_features(self, obs: PyTorchObs, flat_obs: th.Tensor) -> th.Tensor:
        """What the Q heads read in both passes: ``flat_obs``, ``obs`` flattened, when their extractor flattens."""
        return flat_obs if self.shares_flat_features else self.critic.features(obs)

    def state_features(self, state_function: StateFunction, obs: PyTorchObs, flat_obs: th.Tensor) -> th.Tensor:
        """What a state function's value net reads: ``flat_obs``, ``obs`` flattened, when its extractor flattens."""
        if self.shares_flat_features:
            return flat_obs
        return state_function.extract_features(obs, state_function.features_extractor)

    def state_values(self, state_function: nn.Module, observations: list[PyTorchObs], flat_obs: th.Tensor) -> th.Tensor:
        """
        A state function at the observations concatenated, shape [sum of their batch sizes], in one pass; from
        ``flat_obs``, ``observations[0]`` flattened, when its extractor flattens.

        :param state_function: nu, mu, or any module that maps observations to values [B, 1].
        """
        if self.shares_flat_features and isinstance(state_function, StateFunction):
            features = th.cat([flat_obs, *(self.flat_observations(obs) for obs in observations[1:])])
            return state_function.value_net(features).flatten()
        return state_function(concat_observations(*observations)).flatten()

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(
            share_features_extractor=self.share_features_extractor,
            normalize_images=self.normalize_images,
            state_net_arch=self.state_net_arch,
            actor_std=self.actor_std,
            knn_features=self.knn_features,
            random_shift=self.random_shift,
        )
        return data

    def set_training_mode(self, mode: bool) -> None:
        """
        Put every module of the policy in training (``True``) or evaluation mode, as ``self.train(mode)``.
        SB3 calls this two or three times per env step, and ``nn.Module.train`` reaches each of the policy's
        40-odd modules through a recursive call and ``Module.__setattr__``'s checks: ~90 us a call on a CPU,
        together 2 % of a step at batch 256. One walk that sets each flag takes a third of that; a module with a
        ``train`` of its own still gets it called.
        """
        if not isinstance(mode, bool):
            raise ValueError(f"set_training_mode takes a bool, got {mode!r}.")
        for module in self.modules():
            if type(module).train is nn.Module.train:
                module.__dict__["training"] = mode  # all that nn.Module.train does to each module
            else:
                module.train(mode)


class CnnPolicy(SEMDICEPolicy):
    """
    :class:`SEMDICEPolicy` for image observations, SB3's way: each network reads them through a ``NatureCNN``
    (uint8 images divided by 255 unless ``normalize_images=False``; channel-last images are transposed by the
    ``VecTransposeImage`` that SB3 wraps the env in), and the k-NN density through a frozen random one
    (``knn_features``).
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] = NatureCNN,
        **kwargs: Any,
    ):
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


class MultiInputPolicy(SEMDICEPolicy):
    """
    :class:`SEMDICEPolicy` for Dict observations. By default every entry, scalar ones included, is flattened
    (:class:`~sb3_semdice.common.torch_layers.FlattenDictExtractor`), and where some entries are images, each of
    those goes through a ``NatureCNN`` instead (:class:`~sb3_semdice.common.torch_layers.CombinedDictExtractor`,
    SB3's ``CombinedExtractor`` with scalar entries; its ``cnn_output_dim`` sets the CNNs' features).
    """

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.Box,
        lr_schedule: Schedule,
        features_extractor_class: type[BaseFeaturesExtractor] | None = None,
        **kwargs: Any,
    ):
        if features_extractor_class is None:
            images = has_images(observation_space, kwargs.get("normalize_images", True))
            features_extractor_class = CombinedDictExtractor if images else FlattenDictExtractor
        super().__init__(
            observation_space, action_space, lr_schedule, features_extractor_class=features_extractor_class, **kwargs
        )


MlpPolicy = SEMDICEPolicy
