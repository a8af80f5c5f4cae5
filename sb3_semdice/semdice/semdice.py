"""SEMDICE: off-policy state-entropy maximisation via stationary distribution correction estimation."""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy, ContinuousCritic
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor
from torch.nn import functional as F

from sb3_semdice.common.buffers import DICEReplayBuffer, DictDICEReplayBuffer, _EpisodeStartTracker
from sb3_semdice.common.density import inverse_intrinsic_dimension, knn_distances, knn_log_density
from sb3_semdice.common.divergences import get_f_divergence
from sb3_semdice.semdice.policies import MlpPolicy, MultiInputPolicy, SEMDICEPolicy, StateFunction

SelfSEMDICE = TypeVar("SelfSEMDICE", bound="SEMDICE")

INITIAL_STATE_MODES = ("data", "p0")
KNN_DIM_MODES = ("observation", "intrinsic")

# What each update records; the losses come first and are checked for NaN/inf.
_LOSS_TERMS = {
    "dual_loss": "dual loss",
    "initial_state_term": "dual loss's initial-state term",
    "divergence_term": "dual loss's f-divergence term",
    "log_partition_term": "dual loss's log-sum-exp term",
    "q_loss": "Q loss",
    "actor_loss": "actor loss",
}
_DIAGNOSTICS = (
    "mean_e",
    "mean_w",
    "zero_w_fraction",
    "f_divergence",
    "entropy_estimate",
    "log_density_mean",
    "log_density_std",
    "density_dim",
    "ent_coef",
    "alpha",
)
_RECORDED = (*_LOSS_TERMS, *_DIAGNOSTICS)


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
            if initial > 0:
                return True, initial
        raise ValueError(f"{name}={value!r} is not understood: pass a positive float, 'auto' or 'auto_<initial value>'.")
    if not float(value) > 0:
        raise ValueError(f"{name} must be > 0, got {value}: pass a positive float, or 'auto' to learn it.")
    return False, float(value)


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


def _set_requires_grad(modules: list[th.nn.Module], requires_grad: bool) -> None:
    for module in modules:
        module.requires_grad_(requires_grad)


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
    regresses twin Q networks to mu(s) + gamma nu(s'), and moves the actor towards actions of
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
        the density varies across the batch) or a positive int.
    :param knn_standardize: Divide each observation dimension by its running standard deviation
        before the k-NN search, so that every dimension counts alike in the distances; otherwise
        the dimensions with the largest raw spread (e.g. joint velocities) decide them.
    :param ent_coef: Coefficient of the actor's entropy bonus, which keeps the policy stochastic:
        a float, or ``"auto"`` (``"auto_<init>"``) to tune it to ``target_entropy`` as SAC does.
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
    critic: ContinuousCritic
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
        f_divergence: str = "soft_chisq",
        initial_state: str = "data",
        knn_k: int = 6,
        knn_shift: float = 1e-6,
        knn_dim: int | str = "observation",
        knn_standardize: bool = False,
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
        if initial_state not in INITIAL_STATE_MODES:
            raise ValueError(f"initial_state={initial_state!r} is not one of {INITIAL_STATE_MODES}.")
        if knn_k < 1:
            raise ValueError(f"knn_k must be at least 1, got {knn_k}.")
        if isinstance(knn_dim, str):
            if knn_dim not in KNN_DIM_MODES:
                raise ValueError(f"knn_dim={knn_dim!r} is not one of {KNN_DIM_MODES} or a positive int.")
            if knn_dim == "intrinsic" and knn_k < 2:
                raise ValueError('knn_dim="intrinsic" estimates the dimension from >= 2 neighbours: set knn_k >= 2.')
        elif not (isinstance(knn_dim, (int, np.integer)) and knn_dim > 0):
            raise ValueError(f"knn_dim must be {' or '.join(map(repr, KNN_DIM_MODES))} or a positive int, got {knn_dim!r}.")
        if batch_size <= knn_k:
            raise ValueError(
                f"batch_size={batch_size} must exceed knn_k={knn_k}: the k-NN density of each batch state needs "
                "knn_k other states in the batch. Raise batch_size or lower knn_k."
            )
        if min(nu_grad_penalty, mu_grad_penalty) < 0:
            raise ValueError("nu_grad_penalty and mu_grad_penalty must be >= 0.")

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
            support_multi_env=True,
        )
        self.alpha = alpha
        self.target_divergence = target_divergence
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
        if not isinstance(self.action_space, spaces.Box):
            raise ValueError(
                f"SEMDICE needs a continuous (Box) action space, got {self.action_space}: its actor is a squashed "
                "Gaussian. For finite state and action spaces, solve the problem exactly with sb3_semdice.tabular.semdice."
            )
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictDICEReplayBuffer if is_dict else DICEReplayBuffer
        elif self.initial_state == "p0" and not issubclass(self.replay_buffer_class, _EpisodeStartTracker):
            raise ValueError(
                f'initial_state="p0" needs the first observation of each episode, which {self.replay_buffer_class.__name__} '
                'does not store: use DICEReplayBuffer (the default) or initial_state="data".'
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
        return result

    def _optimizers(self) -> list[th.optim.Optimizer]:
        optimizers = [self.actor.optimizer, self.critic.optimizer, self.policy.dual_optimizer]
        return optimizers + [opt for opt in (self.ent_coef_optimizer, self.alpha_optimizer) if opt is not None]

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        self.policy.set_training_mode(True)
        self._update_learning_rate(self._optimizers())
        records = []
        for _ in range(gradient_steps):
            replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
            records.append(self._update(replay_data))
        # One host synchronisation per call, not one per scalar per step.
        values = th.stack(records).cpu().numpy()
        self._check_finite(values)
        self._n_updates += gradient_steps
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, column in zip(_RECORDED, values.T):
            self.logger.record(f"train/{name}", float(column.mean()))

    def _update(self, replay_data: Any) -> th.Tensor:
        """One gradient step on the dual, the Q networks, the actor and the temperatures."""
        divergence = self.divergence
        alpha = self.log_alpha.detach().exp()[0] if self.log_alpha is not None else self.alpha_tensor
        ent_coef = self.log_ent_coef.detach().exp()[0] if self.log_ent_coef is not None else self.ent_coef_tensor
        obs, next_obs = replay_data.observations, replay_data.next_observations
        batch_size = replay_data.actions.shape[0]
        not_done = 1.0 - replay_data.dones.flatten()

        log_density, density_dim = self._log_density(obs)

        # 1-2. Bellman residual e and the initial-state term, with nu evaluated in one pass.
        nu_inputs = [obs, next_obs] + ([replay_data.initial_observations] if self.initial_state == "p0" else [])
        nu_values = self.nu_net(_concat_observations(*nu_inputs)).flatten()
        nu, next_nu = nu_values[:batch_size], nu_values[batch_size : 2 * batch_size]
        mu = self.mu_net(obs).flatten()
        discounted_next_nu = self.gamma * not_done * next_nu
        e = mu + discounted_next_nu - nu
        if self.initial_state == "p0":
            initial_state_term = (1.0 - self.gamma) * nu_values[2 * batch_size :].mean()
        else:
            initial_state_term = (nu - discounted_next_nu).mean()
        # 3-4. log sum_s exp(-mu(s)) as an importance-sampled integral with the data as proposal.
        log_weights = -mu - log_density
        log_partition_term = th.logsumexp(log_weights, dim=0) - math.log(batch_size)
        divergence_term = alpha * divergence.f_star_plus(e / alpha).mean()
        dual_loss = initial_state_term + divergence_term + log_partition_term
        if self.nu_grad_penalty > 0 or self.mu_grad_penalty > 0:
            dual_loss = dual_loss + self._gradient_penalties(obs)
        self.policy.dual_optimizer.zero_grad()
        dual_loss.backward()
        self.policy.dual_optimizer.step()

        # 6. Q(s, a) regresses to mu(s) + gamma nu(s'), so that Q - nu extends e to unseen actions.
        q_target = (mu + discounted_next_nu).detach().unsqueeze(1)
        q_values = self.critic(obs, replay_data.actions)
        q_loss = 0.5 * sum(F.mse_loss(q, q_target) for q in q_values)
        self.critic.optimizer.zero_grad()
        q_loss.backward()  # type: ignore[union-attr]
        self.critic.optimizer.step()

        # 7. The actor maximises log w(s, a~pi) plus its entropy. The Q heads are frozen meanwhile:
        # the actor loss needs gradients through them, not for their weights.
        actions_pi, log_prob = self.actor.action_log_prob(obs)
        _set_requires_grad(self.critic.q_networks, False)
        q_pi = th.min(th.cat(self.critic(obs, actions_pi), dim=1), dim=1).values
        log_w_pi = divergence.log_relu_f_prime_inv((q_pi - nu.detach()) / alpha)
        actor_loss = (ent_coef * log_prob - log_w_pi).mean()
        self.actor.optimizer.zero_grad()
        actor_loss.backward()
        self.actor.optimizer.step()
        _set_requires_grad(self.critic.q_networks, True)

        with th.no_grad():
            w = divergence.ratio(e / alpha)
            f_of_w = divergence.f(w).mean()
            # Off-policy estimate of the target policy's state entropy from the same importance weights.
            log_rho = th.log_softmax(log_weights, dim=0) + math.log(batch_size)
            entropy_estimate = -(log_rho.exp() * (log_rho + log_density)).mean()

        if self.ent_coef_optimizer is not None and self.log_ent_coef is not None:
            ent_coef_loss = -(self.log_ent_coef * (log_prob.detach() + self.target_entropy).mean())
            self.ent_coef_optimizer.zero_grad()
            ent_coef_loss.backward()
            self.ent_coef_optimizer.step()
        # 8. alpha rises when w strays further from the data than the target divergence allows.
        if self.alpha_optimizer is not None and self.log_alpha is not None:
            alpha_loss = -(self.log_alpha * (f_of_w - self.target_divergence))
            self.alpha_optimizer.zero_grad()
            alpha_loss.backward()
            self.alpha_optimizer.step()

        statistics = dict(
            dual_loss=dual_loss,
            initial_state_term=initial_state_term,
            divergence_term=divergence_term,
            log_partition_term=log_partition_term,
            q_loss=q_loss,
            actor_loss=actor_loss,
            mean_e=e.mean(),
            mean_w=w.mean(),
            zero_w_fraction=(w == 0).float().mean(),
            f_divergence=f_of_w,
            entropy_estimate=entropy_estimate,
            log_density_mean=log_density.mean(),
            log_density_std=log_density.std(),
            density_dim=density_dim,
            ent_coef=ent_coef,
            alpha=alpha,
        )
        return th.stack([statistics[name].detach() for name in _RECORDED])

    @th.no_grad()
    def _log_density(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """
        The data's k-NN log-density at each batch state, estimated inside the batch, and the
        dimension m of its r^-m; updates the running scales.
        """
        flat_obs = self.policy.flat_observations(obs)
        if self.knn_standardize:
            flat_obs = self.policy.observation_std.standardize(flat_obs)
        distances = knn_distances(flat_obs, self.knn_k)
        mean_distances = distances.mean(dim=1)
        self.policy.distance_rms.update(mean_distances)
        if self.knn_dim == "intrinsic":
            self.policy.inverse_intrinsic_dim.update(inverse_intrinsic_dimension(distances))
            dim = 1.0 / self.policy.inverse_intrinsic_dim.mean
        else:
            dim = self.fixed_density_dim
        scale = self.policy.distance_rms.rms
        return knn_log_density(mean_distances, dim, scale=scale, shift=self.knn_shift), dim

    def _gradient_penalties(self, obs: PyTorchObs) -> th.Tensor:
        penalty = th.zeros((), device=self.device)
        for weight, state_function in ((self.nu_grad_penalty, self.nu_net), (self.mu_grad_penalty, self.mu_net)):
            if weight > 0:
                features = state_function.extract_features(obs, state_function.features_extractor)
                penalty = penalty + weight * _gradient_penalty(state_function, features, self.grad_penalty_threshold)
        return penalty

    def _check_finite(self, values: np.ndarray) -> None:
        """Raise at the first update whose losses are NaN or infinite, naming the term."""
        losses = values[:, : len(_LOSS_TERMS)]
        bad = ~np.isfinite(losses)
        if not bad.any():
            return
        step, column = np.argwhere(bad)[0]
        term = list(_LOSS_TERMS.values())[column]
        raise FloatingPointError(
            f"SEMDICE: the {term} is {losses[step, column]} at update {self._n_updates + step + 1} "
            f"(env step {self.num_timesteps}). Try a lower learning_rate, a larger alpha, a larger knn_shift "
            "or the nu/mu gradient penalties; check the observations for NaN or huge values."
        )

    def learn(
        self: SelfSEMDICE,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SEMDICE",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSEMDICE:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "actor", "critic", "nu_net", "mu_net", "divergence", "fixed_density_dim"]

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
