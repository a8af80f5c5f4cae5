"""SEMDICE: off-policy state-entropy maximisation via stationary distribution correction estimation."""

from __future__ import annotations

import math
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, PyTorchObs, Schedule
from stable_baselines3.sac.policies import Actor

from sb3_semdice.common.buffers import DICEReplayBuffer, DictDICEReplayBuffer, _EpisodeStartTracker
from sb3_semdice.common.divergences import F_DIVERGENCES
from sb3_semdice.semdice import arguments, faults, serialization
from sb3_semdice.semdice.dual import LogDensity, dual_diagnostics, dual_terms, gradient_penalty
from sb3_semdice.semdice.policies import (
    CnnPolicy,
    EnsembleCritic,
    MlpPolicy,
    MultiInputPolicy,
    SEMDICEPolicy,
    StateFunction,
)

SelfSEMDICE = TypeVar("SelfSEMDICE", bound="SEMDICE")


class SEMDICE(serialization.SEMDICEFiles):
    """
    SEMDICE: Off-policy State Entropy Maximization via Stationary Distribution Correction Estimation
    (Lee, Sun & Abbeel, ICLR 2025).

    Reward-free pre-training: it learns a single stationary stochastic policy whose discounted state occupancy has
    maximal entropy, from any replay data, and never reads the rewards. Each update takes one gradient step on the
    convex dual in the state functions nu and mu, regresses its Q network(s) to mu(s) + gamma nu(s'), and moves the
    actor towards actions of high correction ratio w(s, a).

    :param policy: The policy model to use: ``"MlpPolicy"``, ``"CnnPolicy"`` (images), ``"MultiInputPolicy"`` (Dict
        observations, with or without images) or a :class:`SEMDICEPolicy` class.
    :param env: The environment to learn from (if registered in Gym, can be str).
    :param learning_rate: Learning rate for Adam, for every network; a constant or a schedule of the progress
        remaining (from 1 to 0).
    :param buffer_size: Size of the replay buffer.
    :param learning_starts: How many steps of uniformly random actions to collect before learning.
    :param batch_size: Minibatch size of each gradient update; it is also the particle set of the k-NN state
        density, so it should exceed ``knn_k`` (a smaller batch warns, and caps ``knn_k`` at ``batch_size - 1``).
    :param tau: Refused unless left out (or 1.0): SEMDICE has no target network to average, as its Q networks
        regress to the dual's state functions, which have their own convex loss.
    :param gamma: The discount factor.
    :param train_freq: Update the model every ``train_freq`` steps, or a tuple like ``(2, "episode")``.
    :param gradient_steps: Gradient steps after each rollout; ``-1`` means as many as env steps.
    :param action_noise: Action noise for exploration (``None`` by default).
    :param replay_buffer_class: Replay buffer class; ``None`` picks :class:`DICEReplayBuffer` (or its Dict variant).
    :param replay_buffer_kwargs: Keyword arguments for the replay buffer.
    :param optimize_memory_usage: SB3's memory-efficient replay buffer variant.
    :param n_steps: Only 1, SAC's default: the dual's Bellman-flow residual needs the next state, not an n-step
        return.
    :param alpha: Weight of the f-divergence to the data, alpha > 0, or ``"auto"`` (``"auto_<init>"``) to tune it so
        that the f-divergence of w stays at ``target_divergence``.
    :param target_divergence: Target of E_D[f(w)] when ``alpha="auto"``.
    :param min_alpha: Floor of a tuned alpha: alpha falls while w stays near 1, and a small alpha makes e / alpha,
        hence w and the actor's objective, swing wildly.
    :param f_divergence: ``"soft_chisq"`` (default), ``"chisq"`` or ``"kl"``.
    :param initial_state: How the dual's initial-state term is estimated: ``"data"`` (mean of nu(s) - gamma nu(s')
        over the batch, the authors' default, valid when the data are roughly stationary) or ``"p0"`` ((1 - gamma)
        mean nu(s0) over the stored first observations of the batch's episodes).
    :param knn_k: Neighbours of the in-batch k-NN log-density of the data.
    :param knn_shift: Floor added to the RMS-normalised k-NN distance before the log.
    :param knn_dim: The exponent m of the k-NN density r^-m: ``"observation"`` (the flat observation's size, the
        paper's choice), ``"intrinsic"`` (a running maximum-likelihood estimate of the data's intrinsic dimension
        from the same k-NN distances; observations usually fill far fewer dimensions than they have coordinates, and
        the coordinate count then overstates how much the density varies across the batch) or a positive int. The
        exponent tempers the proposal: on data that fill m < dim dimensions r scales as p^(-1/m), so
        -dim log r = (dim/m) log p, the proposal is p^(dim/m), and the objective gains a novelty bonus
        (dim/m - 1) E[-log d_D], as in the authors' code; ``"intrinsic"`` removes it, and an int between m and dim
        sets it.
    :param knn_standardize: Divide each observation dimension by its running standard deviation before the k-NN
        search (the default), so that every dimension counts alike in the distances; otherwise the dimensions with
        the largest raw spread (e.g. joint velocities) decide them.
    :param ent_coef: Weight of log pi in the actor's loss E_pi[ent_coef log pi - log w]. The optimal policy is
        pi* ∝ pi_D w, and the actor's loss is the information projection onto it, E_pi[log pi - log w - log pi_D];
        for a uniform behaviour policy pi_D that is ``ent_coef=1``. ``"auto"`` (``"auto_<init>"``), the default,
        tunes it to ``target_entropy`` as SAC does: it scored higher on URLB's tuning seeds
        (``scripts/tune_semdice.py``; docs/benchmarks/defaults.rst).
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
        "CnnPolicy": CnnPolicy,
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
        tau: float | None = None,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        n_steps: int = 1,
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
        # The other arguments are checked in _setup_model, which a loaded model runs too.
        arguments.check_base_arguments(env, _init_setup_model, policy_kwargs, verbose, device)
        try:
            super().__init__(
                policy,
                env,
                learning_rate,
                buffer_size,
                learning_starts,
                batch_size,
                tau=1.0 if tau is None else tau,  # checked in _setup_model: only 1.0, no averaging, is accepted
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
            arguments.check_action_space(getattr(self, "action_space", None), error)
            raise
        # Set here, not passed on: SB3 < 2.6 takes no n_steps. Checked in _setup_model, as tau.
        self.n_steps = n_steps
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
            arguments.warn_about_updates(self)

    def _setup_model(self) -> None:
        arguments.check_model_arguments(self)  # a new model's arguments, or a loaded one's with load's overrides
        if self.replay_buffer_class is None:
            is_dict = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictDICEReplayBuffer if is_dict else DICEReplayBuffer
        if issubclass(self.replay_buffer_class, _EpisodeStartTracker):
            # Only "p0" reads the episodes' first observations; "data" mode then holds exactly SB3's arrays.
            store = self.initial_state == "p0"
            self.replay_buffer_kwargs = {"store_initial_observations": store, **self.replay_buffer_kwargs}
        super()._setup_model()
        self._create_aliases()
        self.divergence = F_DIVERGENCES[self.f_divergence]
        observation_size = self.policy.density_encoder.features_dim
        fixed_density_dim = observation_size if self.knn_dim in arguments.KNN_DIM_MODES else self.knn_dim
        self.fixed_density_dim = th.tensor(float(fixed_density_dim), device=self.device)
        auto_entropy = -float(np.prod(self.action_space.shape))  # type: ignore[arg-type]
        self.target_entropy = auto_entropy if self.target_entropy == "auto" else float(self.target_entropy)
        lr = self.lr_schedule(1)
        learn_ent_coef, ent_coef = arguments.read_coefficient(self.ent_coef)
        if learn_ent_coef:
            self.log_ent_coef = th.tensor([math.log(ent_coef)], device=self.device).requires_grad_(True)
            self.ent_coef_optimizer = th.optim.Adam([self.log_ent_coef], lr=lr)
        else:
            self.ent_coef_tensor = th.tensor(ent_coef, device=self.device)
        learn_alpha, alpha = arguments.read_coefficient(self.alpha)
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
        faults.check_parameters_finite(self.policy)
        faults.check_observation_finite(self._last_obs, "the first observation after reset", self.num_timesteps)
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
        # A non-finite state in the buffer would poison every batch it enters: refuse it as it arrives.
        faults.check_transition_finite(new_obs, infos, self.num_timesteps)
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)  # type: ignore[arg-type]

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
        optimizers = self._named_optimizers()
        # A NaN or negative rate would pass every check of _update and move every weight: refuse it first.
        faults.check_optimizer_settings(self.lr_schedule, self._current_progress_remaining, optimizers)
        self._update_learning_rate(list(optimizers.values()))
        records: list[dict[str, th.Tensor]] = []
        # torch's argument checks would stop a non-finite batch deep inside the actor's Normal, with a message that
        # names neither the array nor the step; _backward_and_check names both.
        with faults.distribution_validation(False):
            for _ in range(gradient_steps):
                if self.use_sde:
                    # A fresh noise matrix per step, as SAC does: the old one is part of the previous step's graph.
                    self.actor.reset_noise()
                replay_data = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)  # type: ignore[union-attr]
                records.append(self._update(replay_data))
                self._n_updates += 1
        means = th.stack([th.stack(list(record.values())) for record in records]).mean(dim=0).cpu()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        for name, value in zip(records[0], means.tolist(), strict=True):
            self.logger.record(f"train/{name}", value)

    def _update(self, replay_data: Any) -> dict[str, th.Tensor]:
        """
        One gradient step of every part on one batch: the dual in nu and mu, the Q regression, the actor, and the
        temperatures. Every loss is computed from the parameters as they were before the step and all gradients are
        taken before any optimizer moves, so one finiteness check (one host synchronisation) guards all of them and a
        non-finite loss never reaches a weight.
        """
        alpha, ent_coef = self._temperatures()
        # The k-NN density reads the stored states; the networks read them randomly shifted, if policy_kwargs say so.
        flat_obs = self.policy.flat_observations(replay_data.observations)
        replay_data = self._augmented(replay_data)
        obs = replay_data.observations
        density = self._log_density(flat_obs)
        dual = self._dual_loss(replay_data, density, alpha, flat_obs)
        critic_features = self.policy.critic_features(obs, flat_obs)
        q_loss = self._q_loss(replay_data, dual, critic_features)
        actor = self._actor_loss(obs, dual["nu"], alpha, ent_coef, critic_features)
        losses = {"dual_loss": dual["dual_loss"], "q_loss": q_loss, "actor_loss": actor["actor_loss"]}
        losses.update(self._temperature_losses(actor["log_prob"], dual["f_divergence"]))
        parts = {name: dual[name] for name in ("initial_state_term", "divergence_term", "log_partition_term")}
        self._backward_and_check(losses, {**faults.batch_sums(replay_data, self.initial_state == "p0"), **parts})
        for optimizer in self._named_optimizers().values():
            optimizer.step()
        self._clamp_alpha()
        # The dual's scalars are its loss, the loss's parts and its diagnostics; its vectors feed the other losses.
        records = {
            **{name: value for name, value in dual.items() if value.dim() == 0},
            "q_loss": q_loss,
            "actor_loss": actor["actor_loss"],
            # A batch of one state has a flat density: its spread is 0, not the sample std's NaN.
            "log_density_std": density.log_density.std(correction=min(1, flat_obs.shape[0] - 1)),
            "density_dim": density.dim,
            "ent_coef": ent_coef,
            "alpha": alpha,
        }
        return {name: value.detach() for name, value in records.items()}

    def _augmented(self, replay_data: Any) -> Any:
        """The batch with each of its observations augmented (``policy.augment``), independently, as DrQ does."""
        fields = ("observations", "next_observations", "initial_observations")
        present = [name for name in fields if getattr(replay_data, name, None) is not None]
        return replay_data._replace(**{name: self.policy.augment(getattr(replay_data, name)) for name in present})

    def _temperatures(self) -> tuple[th.Tensor, th.Tensor]:
        """alpha and the actor's entropy coefficient for this step, as constants of its losses."""
        alpha = self.log_alpha.detach().exp()[0] if self.log_alpha is not None else self.alpha_tensor
        ent_coef = self.log_ent_coef.detach().exp()[0] if self.log_ent_coef is not None else self.ent_coef_tensor
        return alpha, ent_coef

    def _log_density(self, flat_obs: th.Tensor) -> LogDensity:
        """
        Step 0: the data's k-NN log-density at the batch's flat observations (see ``policy.knn_log_density``), with
        ``knn_k`` capped at the batch's other states (a small batch warned when the model was built). A batch of one
        state has none: its density is flat, and its entropy in fixed units undefined (NaN).
        """
        neighbours = min(self.knn_k, flat_obs.shape[0] - 1)
        if neighbours == 0:
            flat = flat_obs.new_zeros(flat_obs.shape[0])
            return LogDensity(flat, self.fixed_density_dim, th.full_like(flat, math.nan))
        dim = None if self.knn_dim == "intrinsic" else self.fixed_density_dim
        return self.policy.knn_log_density(flat_obs, neighbours, dim, self.knn_shift, self.knn_standardize)

    def _dual_loss(
        self, replay_data: Any, density: LogDensity, alpha: th.Tensor, flat_obs: th.Tensor
    ) -> dict[str, th.Tensor]:
        """
        Steps 1-5: nu over the batch's states, next states (and first states) in one pass, mu, the dual.

        :param flat_obs: The batch's flat observations.
        """
        obs, next_obs = replay_data.observations, replay_data.next_observations
        batch_size = replay_data.actions.shape[0]
        nu_inputs = [obs, next_obs] + ([replay_data.initial_observations] if self.initial_state == "p0" else [])
        nu_values = self.policy.state_values(self.nu_net, nu_inputs, flat_obs)
        terms = dual_terms(
            nu=nu_values[:batch_size],
            next_nu=nu_values[batch_size : 2 * batch_size],
            mu=self.policy.state_values(self.mu_net, [obs], flat_obs),
            not_done=1.0 - replay_data.dones.flatten(),
            log_density=density.log_density,
            alpha=alpha,
            gamma=self.gamma,
            divergence=self.divergence,
            initial_nu=nu_values[2 * batch_size :] if self.initial_state == "p0" else None,
        )
        if self.nu_grad_penalty > 0 or self.mu_grad_penalty > 0:
            terms["dual_loss"] = terms["dual_loss"] + self._gradient_penalties(obs, flat_obs)
        return {**terms, **dual_diagnostics(terms, alpha, self.divergence, density.fixed_units_log_density)}

    def _gradient_penalties(self, obs: PyTorchObs, flat_obs: th.Tensor) -> th.Tensor:
        """The weighted gradient penalties of nu and mu that are switched on."""
        penalty, threshold = th.zeros((), device=self.device), self.grad_penalty_threshold
        for weight, state_function in ((self.nu_grad_penalty, self.nu_net), (self.mu_grad_penalty, self.mu_net)):
            if weight > 0:
                features = self.policy.state_features(state_function, obs, flat_obs)
                penalty = penalty + weight * gradient_penalty(state_function.value_net, features, threshold)
        return penalty

    def _q_loss(self, replay_data: Any, dual: dict[str, th.Tensor], critic_features: th.Tensor) -> th.Tensor:
        """
        Step 6: Q(s, a) regresses to mu(s) + gamma nu(s'), so that Q - nu extends e to unseen actions; the sum over
        heads of half their mean squared errors.
        """
        q_target = (dual["mu"] + dual["discounted_next_nu"]).detach().view(1, -1, 1)
        q_values = self.critic.q_values(critic_features, replay_data.actions)
        return 0.5 * (q_values - q_target).pow(2).mean(dim=(1, 2)).sum()

    def _actor_loss(
        self, obs: PyTorchObs, nu: th.Tensor, alpha: th.Tensor, ent_coef: th.Tensor, critic_features: th.Tensor
    ) -> dict[str, th.Tensor]:
        """
        Step 7: the information projection of pi* ∝ pi_D w onto the actor, min E_pi[ent_coef log pi - log w(s, a)],
        whose ent_coef is 1 for a uniform behaviour policy. The Q heads enter frozen: the actor's gradient flows
        through them, not into their weights (nor into the critic's features extractor).
        """
        actions_pi, log_prob = self.actor.action_log_prob(obs)
        q_pi = self.critic.q_values(critic_features.detach(), actions_pi, frozen=True).min(dim=0).values.flatten()
        log_w_pi = self.divergence.log_relu_f_prime_inv((q_pi - nu.detach()) / alpha)
        return {"actor_loss": (ent_coef * log_prob - log_w_pi).mean(), "log_prob": log_prob}

    def _temperature_losses(self, log_prob: th.Tensor, f_divergence: th.Tensor) -> dict[str, th.Tensor]:
        """
        Step 8: ent_coef falls while the policy's entropy exceeds its target (SAC's rule), and alpha rises while w
        strays further from the data than the target divergence allows.
        """
        losses = {}
        if self.log_ent_coef is not None:
            entropy_deficit = (log_prob.detach() + float(self.target_entropy)).mean()
            # A 0-d loss, as the other terms: log_ent_coef has shape [1].
            losses["ent_coef_loss"] = -(self.log_ent_coef * entropy_deficit).sum()
        if self.log_alpha is not None:
            losses["alpha_loss"] = -(self.log_alpha * (f_divergence.detach() - self.target_divergence)).sum()
        return losses

    def _backward_and_check(self, losses: dict[str, th.Tensor], inputs: dict[str, th.Tensor]) -> None:
        """
        Take every loss's gradient, then, before any optimizer steps, raise if one of the ``inputs`` (the batch's
        arrays, summed, and the dual's parts), a loss or a gradient is NaN or infinite, naming the first such term.
        The losses' graphs are disjoint (each reads the others' outputs detached), so one backward pass over all of
        them gives each optimizer its own gradient.
        """
        optimizers = self._named_optimizers()
        for optimizer in optimizers.values():
            optimizer.zero_grad()
        th.autograd.backward(list(losses.values()))
        faults.check_update_finite({**inputs, **losses}, optimizers, self._n_updates + 1, self.num_timesteps)

    def _clamp_alpha(self) -> None:
        if self.log_alpha is not None:
            with th.no_grad():
                self.log_alpha.clamp_(min=math.log(self.min_alpha))

    def learn(
        self: SelfSEMDICE,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "SEMDICE",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfSEMDICE:
        arguments.warn_if_no_update(total_timesteps, reset_num_timesteps, self.num_timesteps, self.learning_starts)
        if not reset_num_timesteps:
            arguments.warn_if_buffer_short(self)
        return super().learn(total_timesteps, callback, log_interval, tb_log_name, reset_num_timesteps, progress_bar)

    def _excluded_save_params(self) -> list[str]:
        # The aliases of the policy's networks, and what _setup_model derives from the saved arguments.
        derived = ["actor", "critic", "nu_net", "mu_net", "divergence", "fixed_density_dim"]
        return [*super()._excluded_save_params(), *derived]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        state_dicts = ["policy", "actor.optimizer", "critic.optimizer", "policy.dual_optimizer"]
        variables = []
        # A learned coefficient is saved as its log and its optimizer, a fixed one as its constant.
        for name, optimizer in (("ent_coef", self.ent_coef_optimizer), ("alpha", self.alpha_optimizer)):
            if optimizer is not None:
                state_dicts.append(f"{name}_optimizer")
                variables.append(f"log_{name}")
            else:
                variables.append(f"{name}_tensor")
        return state_dicts, variables
