"""SEMDICE: off-policy state-entropy maximisation via stationary distribution correction estimation."""

from __future__ import annotations

import io
import math
import os
import pickle
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import buffers as sb3_buffers
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor
from torch.nn import functional as F

from sb3_semdice.common.buffers import DICEReplayBuffer, DictDICEReplayBuffer, _EpisodeStartTracker
from sb3_semdice.common.density import (
    effective_sample_fraction,
    inverse_intrinsic_dimension,
    knn_distances,
    knn_log_density,
    kozachenko_leonenko_log_density,
    weighted_entropy,
)
from sb3_semdice.common.divergences import get_f_divergence
from sb3_semdice.common.validation import is_int, is_real
from sb3_semdice.semdice.dual import LogDensity, dual_terms
from sb3_semdice.semdice.policies import EnsembleCritic, MlpPolicy, MultiInputPolicy, SEMDICEPolicy, StateFunction
from sb3_semdice.semdice.serialization import check_model_file, with_saved_head_count

SelfSEMDICE = TypeVar("SelfSEMDICE", bound="SEMDICE")

INITIAL_STATE_MODES = ("data", "p0")
KNN_DIM_MODES = ("observation", "intrinsic")

# What each update records, by name; train() logs the mean over its updates under train/.
_DUAL_RECORDS = (
    "dual_loss",
    "initial_state_term",
    "divergence_term",
    "log_partition_term",
    "mean_e",
    "mean_w",
    "f_divergence",
    "w_ess",
    "proposal_ess",
    "dual_state_entropy",
)
_RECORDED = (*_DUAL_RECORDS, "q_loss", "actor_loss", "log_density_std", "density_dim", "ent_coef", "alpha")
# How an error names each checked term.
_TERMS = {
    "observations": "batch's observations",
    "next_observations": "batch's next observations",
    "actions": "batch's actions",
    "initial_observations": "batch's initial observations",
    "initial_state_term": "dual loss's initial-state term",
    "divergence_term": "dual loss's f-divergence term",
    "log_partition_term": "dual loss's log-sum-exp term",
    "dual_loss": "dual loss",
    "q_loss": "Q loss",
    "actor_loss": "actor loss",
    "ent_coef_loss": "entropy coefficient's loss",
    "alpha_loss": "alpha's loss",
}


def _parse_auto(value: float | str, name: str) -> tuple[bool, float]:
    """Read a coefficient given as a positive float, ``"auto"`` or ``"auto_<initial value>"``."""
    if isinstance(value, str):
        if value == "auto":
            return True, 1.0
        if value.startswith("auto_"):
            try:
                initial = float(value[len("auto_") :])
            except ValueError:
                initial = -1.0
            if math.isfinite(initial) and initial > 0:
                return True, initial
        raise ValueError(
            f"{name}={value!r} is not understood: pass a positive float, 'auto' or 'auto_<initial value>'."
        )
    if not is_real(value):
        raise TypeError(f"{name} must be a positive float, 'auto' or 'auto_<initial value>', got {value!r}.")
    _check_positive(value, name, fix="pass a positive float, or 'auto' to learn it")
    return False, float(value)


def _check_positive(value: Any, name: str, fix: str) -> None:
    """Refuse anything but a finite real number > 0, with ``fix`` as the advice."""
    if not is_real(value):
        raise TypeError(f"{name} must be a float, got {value!r}: {fix}.")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 and finite, got {value}: {fix}.")


def _check_int(value: Any, name: str, minimum: int) -> None:
    if not is_int(value):
        raise TypeError(f"{name} must be an int, got {value!r}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")


def _check_target_entropy(target_entropy: Any) -> None:
    if isinstance(target_entropy, str):
        if target_entropy != "auto":
            raise ValueError(f"target_entropy={target_entropy!r} is not understood: pass a float or 'auto' (-dim(A)).")
    elif not (is_real(target_entropy) and math.isfinite(target_entropy)):
        raise TypeError(f"target_entropy must be a finite float or 'auto' (-dim(A)), got {target_entropy!r}.")


def _unsupported_action_space(action_space: spaces.Space) -> ValueError:
    return ValueError(
        f"SEMDICE needs a continuous (Box) action space, got {action_space}: its actor is a squashed "
        "Gaussian. For finite state and action spaces, solve the problem exactly with sb3_semdice.tabular.semdice."
    )


def _gradient_penalty(state_function: StateFunction, features: th.Tensor, threshold: float) -> th.Tensor:
    """
    mean relu(||grad_x f(x)|| - threshold)^2 at random interpolations between batch features,
    which keeps nu and mu Lipschitz between the states the batch happens to contain.
    """
    shuffled = features[th.randperm(features.shape[0], device=features.device)]
    mix = th.rand(features.shape[0], 1, device=features.device)
    points = (mix * features + (1 - mix) * shuffled).detach().requires_grad_(True)
    values = state_function.value_net(points)
    (gradients,) = th.autograd.grad(values.sum(), points, create_graph=True)
    return F.relu(gradients.norm(dim=1) - threshold).pow(2).mean()


# SB3 >= 2.6 ships an n-step buffer; older versions have none to refuse.
_N_STEP_BUFFERS = tuple(cls for cls in (getattr(sb3_buffers, "NStepReplayBuffer", None),) if cls is not None)


def _check_observation_finite(observation: Any, what: str, step: int, env_index: int | None = None) -> None:
    """
    Raise if an observation (an array or a dict of arrays) holds NaN or inf, naming the env: the
    given ``env_index``, or else the row, one per env.
    """
    arrays = observation.items() if isinstance(observation, dict) else [(None, observation)]
    for key, array in arrays:
        bad = ~np.isfinite(np.asarray(array, dtype=np.float64))
        if not bad.any():
            continue
        if env_index is None:
            env_index = int(np.argwhere(bad.reshape(bad.shape[0], -1))[0, 0]) if bad.ndim else 0
        where = f" (key {key!r})" if key is not None else ""
        raise FloatingPointError(
            f"SEMDICE: {what}{where} of env {env_index} holds NaN or inf at env step {step}: SEMDICE's k-NN density and "
            "networks need finite states. Fix the env, or wrap it (e.g. clip or replace non-finite values)."
        )


@contextmanager
def _distribution_validation(enabled: bool) -> Iterator[None]:
    """Set torch.distributions' default argument validation inside the block, and restore it."""
    previous = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(enabled)
    try:
        yield
    finally:
        th.distributions.Distribution.set_default_validate_args(previous)


def _batch_sums(replay_data: Any, with_initial_observations: bool) -> dict[str, th.Tensor]:
    """Each array of a batch summed: NaN or inf exactly when an entry is (finite sums of sane data do not overflow)."""
    names = ["observations", "next_observations", "actions"] + (
        ["initial_observations"] if with_initial_observations else []
    )
    sums = {}
    for name in names:
        array = getattr(replay_data, name)
        sums[name] = sum(value.sum() for value in array.values()) if isinstance(array, dict) else array.sum()
    return sums


def _gradients(optimizer: th.optim.Optimizer) -> list[th.Tensor]:
    """The gradients an optimizer's step would read."""
    return [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]


def _concat_observations(*observations: PyTorchObs) -> PyTorchObs:
    if isinstance(observations[0], dict):
        return {key: th.cat([obs[key] for obs in observations]) for key in observations[0]}  # type: ignore[index]
    return th.cat(observations)  # type: ignore[arg-type]


class SEMDICE(OffPolicyAlgorithm):
    """
    SEMDICE: Off-policy State Entropy Maximization via Stationary Distribution Correction Estimation
    (Lee, Sun & Abbeel, ICLR 2025).

    Reward-free pre-training: it learns a single stationary stochastic policy whose discounted
    state occupancy has maximal entropy, from any replay data, and never reads the rewards.
    Each update takes one gradient step on the convex dual in the state functions nu and mu,
    regresses its Q network(s) to mu(s) + gamma nu(s'), and moves the actor towards actions of
    high correction ratio w(s, a).

    :param policy: The policy model to use (``"MlpPolicy"``, ``"MultiInputPolicy"``, ...).
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param learning_rate: Learning rate for Adam, for every network; a constant or a schedule of
        the progress remaining (from 1 to 0).
    :param buffer_size: Size of the replay buffer.
    :param learning_starts: How many steps of uniformly random actions to collect before learning.
    :param batch_size: Minibatch size of each gradient update; it is also the particle set of the
        k-NN state density, so it must exceed ``knn_k``.
    :param gamma: The discount factor.
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple like ``(2, "episode")``.
    :param gradient_steps: Gradient steps after each rollout; ``-1`` means as many as env steps.
    :param action_noise: Action noise for exploration (``None`` by default).
    :param replay_buffer_class: Replay buffer class; ``None`` picks :class:`DICEReplayBuffer`
        (or its Dict variant).
    :param replay_buffer_kwargs: Keyword arguments for the replay buffer.
    :param optimize_memory_usage: SB3's memory-efficient replay buffer variant.
    :param alpha: Weight of the f-divergence to the data, alpha > 0, or ``"auto"`` (``"auto_<init>"``)
        to tune it so that the f-divergence of w stays at ``target_divergence``.
    :param target_divergence: Target of E_D[f(w)] when ``alpha="auto"``.
    :param min_alpha: Floor of a tuned alpha: alpha falls while w stays near 1, and a small alpha
        makes e / alpha, hence w and the actor's objective, swing wildly.
    :param f_divergence: ``"soft_chisq"`` (default), ``"chisq"`` or ``"kl"``.
    :param initial_state: How the dual's initial-state term is estimated: ``"data"``
        (mean of nu(s) - gamma nu(s') over the batch, the authors' default, valid when the
        data are roughly stationary) or ``"p0"`` ((1 - gamma) mean nu(s0) over the stored
        first observations of the batch's episodes).
    :param knn_k: Neighbours of the in-batch k-NN log-density of the data.
    :param knn_shift: Floor added to the RMS-normalised k-NN distance before the log.
    :param knn_dim: The exponent m of the k-NN density r^-m: ``"observation"`` (the flat observation's
        size, the paper's choice), ``"intrinsic"`` (a running maximum-likelihood estimate of the
        data's intrinsic dimension from the same k-NN distances; observations usually fill far fewer
        dimensions than they have coordinates, and the coordinate count then overstates how much
        the density varies across the batch) or a positive int. The exponent tempers the proposal:
        on data that fill m < dim dimensions r scales as p^(-1/m), so -dim log r = (dim/m) log p, the
        proposal is p^(dim/m), and the objective gains a novelty bonus (dim/m - 1) E[-log d_D], as in
        the authors' code; ``"intrinsic"`` removes it, and an int between m and dim sets it.
    :param knn_standardize: Divide each observation dimension by its running standard deviation
        before the k-NN search (the default), so that every dimension counts alike in the distances;
        otherwise the dimensions with the largest raw spread (e.g. joint velocities) decide them.
    :param ent_coef: Weight of log pi in the actor's loss E_pi[ent_coef log pi - log w]. The optimal
        policy is pi* ∝ pi_D w, and the actor's loss is the information projection onto it,
        E_pi[log pi - log w - log pi_D]; for a uniform behaviour policy pi_D that is ``ent_coef=1``.
        ``"auto"`` (``"auto_<init>"``), the default, tunes it to ``target_entropy`` as SAC does: it scored
        higher on URLB's tuning seeds (``scripts/tune_semdice.py``; README, "How the defaults were chosen").
    :param target_entropy: Target policy entropy for ``ent_coef="auto"``; ``"auto"`` is -dim(A).
    :param nu_grad_penalty: Weight of a gradient penalty on nu (0 disables it).
    :param mu_grad_penalty: Weight of a gradient penalty on mu (0 disables it).
    :param grad_penalty_threshold: Gradient norm above which the penalties apply.
    :param use_sde: Whether to use generalized State Dependent Exploration.
    :param sde_sample_freq: Sample a new gSDE noise matrix every n steps (-1: once per rollout).
    :param use_sde_at_warmup: Whether to use gSDE instead of uniform sampling before learning starts.
    :param stats_window_size: Window size for the rollout logging.
    :param tensorboard_log: The log location for tensorboard (if None, no logging).
    :param policy_kwargs: Additional arguments for the policy (``net_arch``, ``state_net_arch``, ...).
    :param verbose: 0 no output, 1 info messages, 2 debug messages.
    :param seed: Seed for the pseudo random generators.
    :param device: Device (cpu, cuda, ...) on which the code should be run; ``"auto"`` picks a GPU if any.
    :param _init_setup_model: Whether or not to build the network at the creation of the instance.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: SEMDICEPolicy
    actor: Actor
    critic: EnsembleCritic
    nu_net: StateFunction
    mu_net: StateFunction

    def __init__(
        self,
        policy: str | type[SEMDICEPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int = 1000,
        batch_size: int = 256,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        alpha: float | str = 0.5,
        target_divergence: float = 0.1,
        min_alpha: float = 0.01,
        f_divergence: str = "soft_chisq",
        initial_state: str = "data",
        knn_k: int = 6,
        knn_shift: float = 1e-6,
        knn_dim: int | str = "observation",
        knn_standardize: bool = True,
        ent_coef: float | str = "auto",
        target_entropy: float | str = "auto",
        nu_grad_penalty: float = 0.0,
        mu_grad_penalty: float = 0.0,
        grad_penalty_threshold: float = 1.0,
        use_sde: bool = False,
        sde_sample_freq: int = -1,
        use_sde_at_warmup: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        get_f_divergence(f_divergence)
        _parse_auto(alpha, "alpha")
        _parse_auto(ent_coef, "ent_coef")
        if not (is_real(gamma) and 0 < gamma <= 1):
            raise ValueError(f"gamma must be in (0, 1], got {gamma!r}.")
        _check_positive(target_divergence, "target_divergence", fix="the f-divergence that alpha='auto' holds w at")
        _check_target_entropy(target_entropy)
        _check_positive(min_alpha, "min_alpha", fix="the floor of a tuned alpha, e.g. 0.01")
        if initial_state not in INITIAL_STATE_MODES:
            raise ValueError(f"initial_state={initial_state!r} is not one of {INITIAL_STATE_MODES}.")
        _check_int(knn_k, "knn_k", minimum=1)
        if not isinstance(knn_standardize, (bool, np.bool_)):
            raise TypeError(f"knn_standardize must be a bool, got {knn_standardize!r}.")
        if isinstance(knn_dim, str):
            if knn_dim not in KNN_DIM_MODES:
                raise ValueError(f"knn_dim={knn_dim!r} is not one of {KNN_DIM_MODES} or a positive int.")
            if knn_dim == "intrinsic" and knn_k < 2:
                raise ValueError('knn_dim="intrinsic" estimates the dimension from >= 2 neighbours: set knn_k >= 2.')
        elif not (is_int(knn_dim) and knn_dim > 0):
            raise ValueError(
                f"knn_dim must be {' or '.join(map(repr, KNN_DIM_MODES))} or a positive int, got {knn_dim!r}."
            )
        _check_int(batch_size, "batch_size", minimum=1)
        _check_int(buffer_size, "buffer_size", minimum=1)
        _check_int(learning_starts, "learning_starts", minimum=0)
        if batch_size <= knn_k:
            raise ValueError(
                f"batch_size={batch_size} must exceed knn_k={knn_k}: the k-NN density of each batch state needs "
                "knn_k other states in the batch. Raise batch_size or lower knn_k."
            )
        if buffer_size < batch_size:
            raise ValueError(
                f"buffer_size={buffer_size} is smaller than batch_size={batch_size}: every batch would repeat stored "
                "transitions. Raise buffer_size or lower batch_size."
            )
        if learning_starts < batch_size:
            warnings.warn(
                f"learning_starts={learning_starts} is below batch_size={batch_size}: the first updates draw batches of "
                f"{batch_size} from fewer stored transitions, mostly repeats, on which the in-batch k-NN density "
                "degenerates. Set learning_starts >= batch_size.",
                UserWarning,
                stacklevel=2,
            )
        if min(nu_grad_penalty, mu_grad_penalty) < 0:
            raise ValueError("nu_grad_penalty and mu_grad_penalty must be >= 0.")

        try:
            super().__init__(
                policy,
                env,
                learning_rate,
                buffer_size,
                learning_starts,
                batch_size,
                tau=1.0,
                gamma=gamma,
                train_freq=train_freq,
                gradient_steps=gradient_steps,
                action_noise=action_noise,
                replay_buffer_class=replay_buffer_class,
                replay_buffer_kwargs=replay_buffer_kwargs,
                optimize_memory_usage=optimize_memory_usage,
                policy_kwargs=policy_kwargs,
                stats_window_size=stats_window_size,
                tensorboard_log=tensorboard_log,
                verbose=verbose,
                device=device,
                seed=seed,
                use_sde=use_sde,
                sde_sample_freq=sde_sample_freq,
                use_sde_at_warmup=use_sde_at_warmup,
                supported_action_spaces=(spaces.Box,),
                support_multi_env=True,
            )
        except AssertionError as error:
            # SB3's own message for supported_action_spaces names no remedy.
            action_space = getattr(self, "action_space", None)
            if action_space is not None and not isinstance(action_space, spaces.Box):
                raise _unsupported_action_space(action_space) from error
            raise
        self.alpha = alpha
        self.target_divergence = target_divergence
        self.min_alpha = min_alpha
        self.f_divergence = f_divergence
        self.initial_state = initial_state
        self.knn_k = knn_k
        self.knn_shift = knn_shift
        self.knn_dim = knn_dim
        self.knn_standardize = knn_standardize
        self.ent_coef = ent_coef
        self.target_entropy = target_entropy
        self.nu_grad_penalty = nu_grad_penalty
        self.mu_grad_penalty = mu_grad_penalty
        self.grad_penalty_threshold = grad_penalty_threshold
        self.log_ent_coef: th.Tensor | None = None
        self.ent_coef_optimizer: th.optim.Adam | None = None
        self.log_alpha: th.Tensor | None = None
        self.alpha_optimizer: th.optim.Adam | None = None

        if _init_setup_model:
            self._setup_model()

    def _setup_model(self) -> None:
        if self.replay_buffer_class is not None and issubclass(self.replay_buffer_class, _N_STEP_BUFFERS):
            raise ValueError(
                f"SEMDICE cannot learn from {self.replay_buffer_class.__name__}: its next state lies n steps ahead, while "
                "SEMDICE's Bellman-flow residual e = mu(s) + gamma nu(s') - nu(s) needs the next state and would need mu at "
                "every state in between. Use the default DICEReplayBuffer (replay_buffer_class=None)."
            )
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictDICEReplayBuffer if is_dict else DICEReplayBuffer
        elif self.initial_state == "p0" and not issubclass(self.replay_buffer_class, _EpisodeStartTracker):
            raise ValueError(
                f'initial_state="p0" needs the first observation of each episode, which {self.replay_buffer_class.__name__} '
                'does not store: use DICEReplayBuffer (the default) or initial_state="data".'
            )
        if issubclass(self.replay_buffer_class, _EpisodeStartTracker):
            # Only "p0" reads the episodes' first observations; "data" mode then holds exactly SB3's arrays.
            self.replay_buffer_kwargs = {
                "store_initial_observations": self.initial_state == "p0",
                **self.replay_buffer_kwargs,
            }
            if self.initial_state == "p0" and not self.replay_buffer_kwargs["store_initial_observations"]:
                raise ValueError(
                    'initial_state="p0" reads the episodes\' first observations: do not pass store_initial_observations=False.'
                )
        super()._setup_model()
        self._create_aliases()
        self.divergence = get_f_divergence(self.f_divergence)
        observation_size = self.policy.observation_flattener.features_dim
        self.fixed_density_dim = th.tensor(
            float(observation_size if self.knn_dim in KNN_DIM_MODES else self.knn_dim), device=self.device
        )

        if self.target_entropy == "auto":
            self.target_entropy = -float(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        else:
            self.target_entropy = float(self.target_entropy)
        lr = self.lr_schedule(1)
        learn_ent_coef, ent_coef = _parse_auto(self.ent_coef, "ent_coef")
        if learn_ent_coef:
            self.log_ent_coef = th.tensor([math.log(ent_coef)], device=self.device).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=lr)
        else:
            self.ent_coef_tensor = th.tensor(ent_coef, device=self.device)
        learn_alpha, alpha = _parse_auto(self.alpha, "alpha")
        if learn_alpha:
            self.log_alpha = th.tensor([math.log(alpha)], device=self.device).requires_grad_(True)
            self.alpha_optimizer = th.optim.Adam([self.log_alpha], lr=lr)
        else:
            self.alpha_tensor = th.tensor(alpha, device=self.device)

    def _create_aliases(self) -> None:
        self.actor = self.policy.actor
        self.critic = self.policy.critic
        self.nu_net = self.policy.nu_net
        self.mu_net = self.policy.mu_net

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ):
        env_resets = reset_num_timesteps or self._last_obs is None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        if env_resets and isinstance(self.replay_buffer, _EpisodeStartTracker):
            self.replay_buffer.mark_episode_starts()
        self._check_parameters_finite()
        _check_observation_finite(self._last_obs, "the first observation after reset", self.num_timesteps)
        return result

    def _check_parameters_finite(self) -> None:
        """Refuse to learn from weights that are already NaN or infinite, naming the network."""
        for name, module in (
            ("actor", self.actor),
            ("Q networks", self.critic),
            ("nu", self.nu_net),
            ("mu", self.mu_net),
        ):
            for parameter_name, parameter in module.named_parameters():
                if not bool(th.isfinite(parameter).all()):
                    raise FloatingPointError(
                        f"SEMDICE: the {name}'s weights {parameter_name!r} hold NaN or inf before learning starts: load a "
                        "saved model that is finite, or build a new one."
                    )

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        # A non-finite state in the buffer would poison every batch it enters: refuse it as it arrives.
        _check_observation_finite(new_obs, "an observation from the env", self.num_timesteps)
        for env_index, info in enumerate(infos):
            if "terminal_observation" in info:
                terminal = info["terminal_observation"]
                _check_observation_finite(terminal, "a terminal observation", self.num_timesteps, env_index)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[arg-type]

    def load_replay_buffer(self, path: str | os.PathLike | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        previous = self.replay_buffer
        super().load_replay_buffer(path, truncate_last_traj)
        loaded = self.replay_buffer
        if self.initial_state == "p0" and not getattr(loaded, "store_initial_observations", False):
            self.replay_buffer = previous
            raise ValueError(
                f"{path} holds a {type(loaded).__name__} without the episodes' first observations, which "
                'initial_state="p0" reads: load it into a model with initial_state="data", or collect it with initial_state="p0".'
            )
        observations = loaded.observations if isinstance(loaded.observations, dict) else {None: loaded.observations}
        for key, array in observations.items():
            held = array if loaded.full else array[: loaded.pos]
            if not np.isfinite(held).all():
                self.replay_buffer = previous
                where = f" (key {key!r})" if key is not None else ""
                raise ValueError(f"{path} holds NaN or inf observations{where}: SEMDICE cannot learn from them.")

    def _named_optimizers(self) -> dict[str, th.optim.Optimizer]:
        """Every optimizer, by what it trains."""
        optimizers = {
            "actor": self.actor.optimizer,
            "Q networks": self.critic.optimizer,
            "nu and mu": self.policy.dual_optimizer,
        }
        if self.ent_coef_optimizer is not None:
            optimizers["entropy coefficient"] = self.ent_coef_optimizer
        if self.alpha_optimizer is not None:
            optimizers["alpha"] = self.alpha_optimizer
        return optimizers

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(list(self._named_optimizers().values()))
        records: list[dict[str, th.Tensor]] = []
        # torch's argument checks would stop a non-finite batch deep inside the actor's Normal, with a
        # message that names neither the array nor the step; _backward_and_check names both.
        with _distribution_validation(False):
            for _ in range(gradient_steps):
                if self.use_sde:
                    # A fresh noise matrix per step, as SAC does: the old one is part of the previous step's graph.
                    self.actor.reset_noise()
                replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
                records.append(self._update(replay_data))
                self._n_updates += 1
        means = th.stack([th.stack([record[name] for name in _RECORDED]) for record in records]).mean(dim=0).cpu()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, value in zip(_RECORDED, means.tolist()):
            self.logger.record(f"train/{name}", value)

    def _update(self, replay_data: Any) -> dict[str, th.Tensor]:
        """
        One gradient step of every part on one batch: the dual in nu and mu, the Q regression, the
        actor, and the temperatures. Every loss is computed from the parameters as they were before
        the step and all gradients are taken before any optimizer moves, so one finiteness check
        (one host synchronisation) guards all of them and a non-finite loss never reaches a weight.
        """
        alpha, ent_coef = self._temperatures()
        obs = replay_data.observations
        flat_obs = self.policy.flat_observations(obs)
        density = self._log_density(obs, flat_obs)
        dual = self._dual_loss(replay_data, density, alpha, flat_obs)
        critic_features = self._critic_features(obs, flat_obs)
        q_loss = self._q_loss(replay_data, dual, critic_features)
        actor = self._actor_loss(obs, dual["nu"], alpha, ent_coef, critic_features)
        temperature_losses = self._temperature_losses(actor["log_prob"], dual["f_divergence"])
        losses = {
            "dual_loss": dual["dual_loss"],
            "q_loss": q_loss,
            "actor_loss": actor["actor_loss"],
            **temperature_losses,
        }
        parts = {name: dual[name] for name in ("initial_state_term", "divergence_term", "log_partition_term")}
        self._backward_and_check(losses, {**_batch_sums(replay_data, self.initial_state == "p0"), **parts})
        for optimizer in self._named_optimizers().values():
            optimizer.step()
        self._clamp_alpha()
        records = {
            **{name: dual[name] for name in _DUAL_RECORDS},
            "q_loss": q_loss,
            "actor_loss": actor["actor_loss"],
            "log_density_std": density.log_density.std(),
            "density_dim": density.dim,
            "ent_coef": ent_coef,
            "alpha": alpha,
        }
        return {name: value.detach() for name, value in records.items()}

    def _temperatures(self) -> tuple[th.Tensor, th.Tensor]:
        """alpha and the actor's entropy coefficient for this step, as constants of its losses."""
        alpha = self.log_alpha.detach().exp()[0] if self.log_alpha is not None else self.alpha_tensor
        ent_coef = self.log_ent_coef.detach().exp()[0] if self.log_ent_coef is not None else self.ent_coef_tensor
        return alpha, ent_coef

    def _dual_loss(
        self, replay_data: Any, density: LogDensity, alpha: th.Tensor, flat_obs: th.Tensor | None = None
    ) -> dict[str, th.Tensor]:
        """
        Steps 1-5: nu over the batch's states, next states (and first states) in one pass, mu, the dual.

        :param flat_obs: The batch's flat observations, when computed already.
        """
        obs, next_obs = replay_data.observations, replay_data.next_observations
        batch_size = replay_data.actions.shape[0]
        if flat_obs is None:
            flat_obs = self.policy.flat_observations(obs)
        nu_inputs = [obs, next_obs] + ([replay_data.initial_observations] if self.initial_state == "p0" else [])
        nu_values = self._state_values(self.nu_net, nu_inputs, flat_obs)
        terms = dual_terms(
            nu=nu_values[:batch_size],
            next_nu=nu_values[batch_size : 2 * batch_size],
            mu=self._state_values(self.mu_net, [obs], flat_obs),
            not_done=1.0 - replay_data.dones.flatten(),
            log_density=density.log_density,
            alpha=alpha,
            gamma=self.gamma,
            divergence=self.divergence,
            initial_nu=nu_values[2 * batch_size :] if self.initial_state == "p0" else None,
        )
        if self.nu_grad_penalty > 0 or self.mu_grad_penalty > 0:
            terms["dual_loss"] = terms["dual_loss"] + self._gradient_penalties(obs, flat_obs)
        with th.no_grad():
            scaled_e = terms["e"] / alpha
            log_w = self.divergence.log_relu_f_prime_inv(scaled_e)
            w = self.divergence.ratio(scaled_e)
            terms.update(
                mean_e=terms["e"].mean(),
                mean_w=w.mean(),
                f_divergence=self.divergence.f(w).mean(),
                w_ess=effective_sample_fraction(log_w),
                proposal_ess=effective_sample_fraction(terms["log_weights"]),
                dual_state_entropy=weighted_entropy(terms["log_weights"], density.fixed_units_log_density),
            )
        return terms

    def _state_values(
        self, state_function: th.nn.Module, observations: list[PyTorchObs], flat_obs: th.Tensor
    ) -> th.Tensor:
        """
        A state function at the observations concatenated, shape [sum of their batch sizes], from the
        batch's flat observations ``flat_obs`` (those of ``observations[0]``) when its extractor flattens.
        """
        if self.policy.shares_flat_features and isinstance(state_function, StateFunction):
            features = th.cat([flat_obs, *(self.policy.flat_observations(obs) for obs in observations[1:])])
            return state_function.value_net(features).flatten()
        return state_function(_concat_observations(*observations)).flatten()

    def _critic_features(self, obs: PyTorchObs, flat_obs: th.Tensor) -> th.Tensor:
        """What the Q heads read, for both of their passes: the flat observations when the critic's extractor flattens."""
        return flat_obs if self.policy.shares_flat_features else self.critic.features(obs)

    def _q_loss(self, replay_data: Any, dual: dict[str, th.Tensor], critic_features: th.Tensor) -> th.Tensor:
        """
        Step 6: Q(s, a) regresses to mu(s) + gamma nu(s'), so that Q - nu extends e to unseen actions;
        the sum over heads of half their mean squared errors.
        """
        q_target = (dual["mu"] + dual["discounted_next_nu"]).detach().view(1, -1, 1)
        q_values = self.critic.q_values(critic_features, replay_data.actions)
        return 0.5 * (q_values - q_target).pow(2).mean(dim=(1, 2)).sum()

    def _actor_loss(
        self, obs: PyTorchObs, nu: th.Tensor, alpha: th.Tensor, ent_coef: th.Tensor, critic_features: th.Tensor
    ) -> dict[str, th.Tensor]:
        """
        Step 7: the information projection of pi* ∝ pi_D w onto the actor,
        min E_pi[ent_coef log pi - log w(s, a)], whose ent_coef is 1 for a uniform behaviour policy.
        The Q heads enter frozen: the actor's gradient flows through them, not into their weights
        (nor into the critic's features extractor).
        """
        actions_pi, log_prob = self.actor.action_log_prob(obs)
        q_pi = self.critic.q_values(critic_features.detach(), actions_pi, frozen=True).min(dim=0).values.flatten()
        log_w_pi = self.divergence.log_relu_f_prime_inv((q_pi - nu.detach()) / alpha)
        return {"actor_loss": (ent_coef * log_prob - log_w_pi).mean(), "log_prob": log_prob}

    def _temperature_losses(self, log_prob: th.Tensor, f_divergence: th.Tensor) -> dict[str, th.Tensor]:
        """
        Step 8: ent_coef falls while the policy's entropy exceeds its target (SAC's rule), and alpha
        rises while w strays further from the data than the target divergence allows.
        """
        losses = {}
        if self.log_ent_coef is not None:
            # A 0-d loss, as the other terms: log_ent_coef has shape [1].
            losses["ent_coef_loss"] = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy).mean()).sum()
        if self.log_alpha is not None:
            losses["alpha_loss"] = -(self.log_alpha * (f_divergence.detach() - self.target_divergence)).sum()
        return losses

    def _backward_and_check(self, losses: dict[str, th.Tensor], inputs: dict[str, th.Tensor]) -> None:
        """
        Take every loss's gradient, then, before any optimizer steps, raise if one of the ``inputs``
        (the batch's arrays, summed, and the dual's parts), a loss or a gradient is NaN or infinite,
        naming the first such term. The losses' graphs are disjoint (each reads the others' outputs
        detached), so one backward pass over all of them gives each optimizer its own gradient.
        """
        optimizers = self._named_optimizers()
        for optimizer in optimizers.values():
            optimizer.zero_grad()
        th.autograd.backward(list(losses.values()))
        checked = {**inputs, **losses}
        gradients = {name: _gradients(optimizer) for name, optimizer in optimizers.items()}
        names = [_TERMS[name] for name in checked]
        names += [f"gradient of the {name}" for name, tensors in gradients.items() for _ in tensors]
        # Each gradient's norm is NaN or inf exactly when one of its entries is; one kernel takes them all.
        norms = th._foreach_norm([tensor for tensors in gradients.values() for tensor in tensors])
        values = th.stack([*checked.values(), *norms]).detach()
        finite = th.isfinite(values)
        if bool(finite.all()):
            return
        index = int((~finite).nonzero()[0, 0])
        raise FloatingPointError(
            f"SEMDICE: the {names[index]} is {float(values[index])} at update {self._n_updates + 1} "
            f"(env step {self.num_timesteps}); this update changed no weight. Try a lower learning_rate, a larger "
            "alpha, a larger knn_shift or the nu/mu gradient penalties; check the observations for huge values."
        )

    def _clamp_alpha(self) -> None:
        if self.log_alpha is not None:
            with th.no_grad():
                self.log_alpha.clamp_(min=math.log(self.min_alpha))

    @th.no_grad()
    def _log_density(self, obs: PyTorchObs, flat_obs: th.Tensor | None = None) -> LogDensity:
        """
        The data's k-NN log-density at each batch state, estimated inside the batch with copies of a
        state excluded from its neighbours, in two forms (see :class:`LogDensity`); updates the
        running scales.

        :param flat_obs: ``obs`` flattened, when computed already.
        """
        if flat_obs is None:
            flat_obs = self.policy.flat_observations(obs)
        if self.knn_standardize:
            flat_obs = self.policy.observation_std.standardize(flat_obs)
        distances = knn_distances(flat_obs, self.knn_k, exclude_duplicates=True)
        mean_distances = distances.mean(dim=1)
        self.policy.distance_rms.update(mean_distances)
        if self.knn_dim == "intrinsic":
            self.policy.inverse_intrinsic_dim.update(inverse_intrinsic_dimension(distances))
            dim = 1.0 / self.policy.inverse_intrinsic_dim.mean
        else:
            dim = self.fixed_density_dim
        batch_size, observation_size = flat_obs.shape
        fixed_units = kozachenko_leonenko_log_density(distances[:, -1], observation_size, self.knn_k, batch_size)
        if self.knn_standardize:
            # The distances are in units of the running std: map the density back to the observation's units.
            fixed_units = fixed_units - th.log(self.policy.observation_std.std).sum()
        return LogDensity(
            log_density=knn_log_density(mean_distances, dim, scale=self.policy.distance_rms.rms, shift=self.knn_shift),
            dim=dim,
            fixed_units_log_density=fixed_units,
        )

    def _gradient_penalties(self, obs: PyTorchObs, flat_obs: th.Tensor) -> th.Tensor:
        penalty = th.zeros((), device=self.device)
        for weight, state_function in ((self.nu_grad_penalty, self.nu_net), (self.mu_grad_penalty, self.mu_net)):
            if weight > 0:
                features = (
                    flat_obs
                    if self.policy.shares_flat_features
                    else state_function.extract_features(obs, state_function.features_extractor)
                )
                penalty = penalty + weight * _gradient_penalty(state_function, features, self.grad_penalty_threshold)
        return penalty

    def learn(
        self: SelfSEMDICE,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SEMDICE",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSEMDICE:
        last_step = total_timesteps + (0 if reset_num_timesteps else self.num_timesteps)
        if last_step <= self.learning_starts:
            warnings.warn(
                f"total_timesteps={total_timesteps} ends at env step {last_step}, before any update: updates start after "
                f"learning_starts={self.learning_starts} steps, so the policy stays untrained. Raise total_timesteps "
                "or lower learning_starts.",
                UserWarning,
                stacklevel=2,
            )
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfSEMDICE],
        path: str | os.PathLike | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfSEMDICE:
        """
        SB3's ``load``, with a clear error naming the file when it is missing, truncated or corrupted,
        lacks ``data`` or ``policy.pth``, or was saved by another algorithm (SAC, TD3, PPO, ...). A model
        whose ``policy_kwargs`` do not name ``n_critics`` loads with the number of Q heads its weights hold.
        Arguments as in :meth:`stable_baselines3.common.base_class.BaseAlgorithm.load`.
        """
        name = repr(path) if isinstance(path, io.IOBase) else check_model_file(path)
        if "policy_kwargs" not in kwargs:
            custom_objects = with_saved_head_count(path if isinstance(path, io.IOBase) else name, custom_objects)
        try:
            return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except (pickle.UnpicklingError, EOFError) as error:
            raise ValueError(
                f"{name} holds a tensor file that cannot be read ({type(error).__name__}): it is corrupted. Save the model again."
            ) from None

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "actor",
            "critic",
            "nu_net",
            "mu_net",
            "divergence",
            "fixed_density_dim",
        ]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "policy.dual_optimizer"]
        variables = []
        if self.ent_coef_optimizer is not None:
            state_dicts.append("ent_coef_optimizer")
            variables.append("log_ent_coef")
        else:
            variables.append("ent_coef_tensor")
        if self.alpha_optimizer is not None:
            state_dicts.append("alpha_optimizer")
            variables.append("log_alpha")
        else:
            variables.append("alpha_tensor")
        return state_dicts, variables
