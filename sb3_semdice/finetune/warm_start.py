"""
The warm start of a SAC/TD3 model fine-tuned from SEMDICE: :class:`WarmStart` says how the model starts,
:class:`WarmStartSAC` / :class:`WarmStartTD3` / :class:`WarmStartDDPG` run it in SB3's off-policy loop, with the
data hand-off's prior data (:class:`~sb3_semdice.finetune.prior_data.PriorDataMixin`) or without.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch as th
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.noise import ActionNoise, NormalActionNoise, VectorizedActionNoise
from stable_baselines3.common.type_aliases import Schedule
from stable_baselines3.common.vec_env import VecNormalize
from stable_baselines3.sac.policies import Actor

from sb3_semdice.common.files import AtomicSave
from sb3_semdice.finetune.pretrained import Pretrained, PretrainedActor, load_pretrained, resolve_algo
from sb3_semdice.finetune.prior_data import PriorDataMixin
from sb3_semdice.finetune.settings import WarmStart
from sb3_semdice.finetune.trial import TrialMixin

# Replay states on which the pre-trained actor's entropy / std is measured when the updates start.
_EXPLORATION_STATES = 1024


class _WarmStartMixin(PriorDataMixin, TrialMixin, AtomicSave):
    """
    The warm start's changes to SB3's off-policy loop, shared by :class:`WarmStartSAC` and :class:`WarmStartTD3`.

    With ``warm_start=None`` and no ``prior_buffer`` the model is its SB3 base. None of the warm start's state is
    saved, so the zip is the base algorithm's: ``SAC.load`` / ``TD3.load`` load it and predict the same.
    """

    # Set by WarmStartSAC / WarmStartTD3; declared for the type checker.
    actor: Any
    critic: Any
    replay_buffer: Any
    logger: Any
    device: th.device
    batch_size: int
    lr_schedule: Schedule
    _current_progress_remaining: float
    _n_updates: int
    _vec_normalize_env: VecNormalize | None
    _last_obs: np.ndarray | dict[str, np.ndarray] | None
    _last_original_obs: np.ndarray | dict[str, np.ndarray] | None

    def __init__(
        self,
        *args: Any,
        pretrained: Pretrained | None = None,
        warm_start: WarmStart | None = None,
        **kwargs: Any,
    ) -> None:
        if warm_start is not None and not isinstance(warm_start, WarmStart):
            raise TypeError(f"warm_start must be a WarmStart or None, not {type(warm_start).__name__}.")
        self.warm_start = warm_start
        self._actor_frozen = False
        self._actor_updates = 0
        self._exploration_pending = warm_start is not None and warm_start.match_exploration
        self._fresh_actor: Any = None
        #: The trial's mean return of each actor (``"pretrained"``, ``"fresh"``), once it has ended.
        self.trial_returns: dict[str, float] | None = None
        #: Whether the trial kept the pre-trained actor (``None`` before its end, or without a trial).
        self.kept_pretrained: bool | None = None
        super().__init__(*args, **kwargs)  # type: ignore[call-arg]
        self.pretrained_actor = (
            None if pretrained is None else _frozen_actor_copy(load_pretrained(pretrained), self.device)
        )
        if warm_start is not None:
            self._check_warm_start(warm_start)
            if warm_start.trial_starts > 0:
                self._prepare_trial()

    def _check_warm_start(self, warm_start: WarmStart) -> None:
        if warm_start.trial_starts and self.prior_data is not None and self.prior_data.offline_updates:
            raise ValueError(
                "The warm start's trial compares the pre-trained actor before any update, and the offline warm-up "
                "updates it before the first step: pass PriorData(offline_updates=0) or WarmStart(trial_starts=0)."
            )
        needs_pretrained = [
            name for name in ("anchor", "match_exploration", "trial_starts") if getattr(warm_start, name)
        ]
        if self.pretrained_actor is None and needs_pretrained:
            names = " and ".join(
                [", ".join(needs_pretrained[:-1]), needs_pretrained[-1]] if needs_pretrained[:-1] else needs_pretrained
            )
            verb = "needs" if len(needs_pretrained) == 1 else "need"
            raise ValueError(
                f"WarmStart {names} {verb} the pre-trained model: "
                "pass pretrained=<SEMDICE, APT or CIC model or zip>, or "
                "WarmStart(anchor=None, match_exploration=False, trial_starts=0)."
            )

    def _excluded_save_params(self) -> list[str]:
        # The warm start is a one-off at the start of fine-tuning: the zip stays the base algorithm's.
        extra = ["warm_start", "pretrained_actor", "_actor_frozen", "_actor_updates", "_exploration_pending"]
        extra += ["_fresh_actor", "trial_returns", "kept_pretrained"]
        return super()._excluded_save_params() + extra  # type: ignore[misc]

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        # SB3's train() has no hook between the actor's backward pass and its step, where the anchor's gradient goes.
        self.actor.optimizer.register_step_pre_hook(self._before_actor_step)

    def _sample_action(
        self, learning_starts: int, action_noise: ActionNoise | None = None, n_envs: int = 1
    ) -> tuple[np.ndarray, np.ndarray]:
        if self.warm_start is not None and self.warm_start.policy_warmup:
            # SB3 acts uniformly at random before learning_starts; the updates still wait for it.
            learning_starts = 0
        return super()._sample_action(learning_starts, action_noise, n_envs)  # type: ignore[misc]

    def _drop_pretrained(self) -> None:
        """Become the algorithm from scratch: its own initial actor, and none of the warm start's changes."""
        self.actor.load_state_dict(self._fresh_actor.state_dict())
        for parameter in self.actor.parameters():
            self.actor.optimizer.state.pop(parameter, None)
        self.warm_start = None
        self._exploration_pending = False
        self.pretrained_actor = None

    def train(self, gradient_steps: int, batch_size: int = 100) -> None:
        if self.warm_start is None:
            super().train(gradient_steps, batch_size)  # type: ignore[misc]
            return
        if self._exploration_pending:
            self._match_exploration(self._replay_observations(_EXPLORATION_STATES))
            self._exploration_pending = False
        critic_only = min(gradient_steps, max(0, self.warm_start.critic_warmup_steps - self._n_updates))
        if critic_only > 0:
            with self._frozen_actor():
                super().train(critic_only, batch_size)  # type: ignore[misc]
        if gradient_steps > critic_only:
            super().train(gradient_steps - critic_only, batch_size)  # type: ignore[misc]
        self.logger.record("train/phase", self.warm_start_phase)

    @property
    def warm_start_phase(self) -> str:
        """
        The phase of the latest gradient step: ``"policy_warmup"`` before the first, ``"critic_only"`` in the
        critic warm-up, ``"transition"`` while the anchor weighs or the actor's learning rate ramps up,
        ``"free"`` after (and without a warm start)
        """
        if self.warm_start is None:
            return "free"
        if self._n_updates == 0:
            return "policy_warmup"
        if self._n_updates <= self.warm_start.critic_warmup_steps:
            return "critic_only"
        update = max(0, self._actor_updates - 1)
        if self.warm_start.anchor_weight_at(update) > 0 or self.warm_start.actor_lr_scale_at(update) < 1:
            return "transition"
        return "free"

    @contextmanager
    def _frozen_actor(self) -> Iterator[None]:
        """Leave the actor exactly as it is: with no gradient, its optimizer's step skips every parameter."""
        trainable = [parameter.requires_grad for parameter in self.actor.parameters()]
        self.actor.requires_grad_(False)
        self._actor_frozen = True
        try:
            yield
        finally:
            self._actor_frozen = False
            for parameter, requires_grad in zip(self.actor.parameters(), trainable, strict=True):
                parameter.requires_grad_(requires_grad)

    def _before_actor_step(self, optimizer: th.optim.Optimizer, args: Any, kwargs: Any) -> None:
        """Scale the actor's learning rate and add the anchor's gradient, just before each actor update."""
        if self.warm_start is None or self._actor_frozen:
            return
        update, self._actor_updates = self._actor_updates, self._actor_updates + 1
        learning_rate = self.lr_schedule(self._current_progress_remaining) * self.warm_start.actor_lr_scale_at(update)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate
        if self.pretrained_actor is None:
            return
        weight = self.warm_start.anchor_weight_at(update)
        observations = self._replay_observations(self.batch_size)
        with th.set_grad_enabled(weight > 0):
            distances = self._distance_to_pretrained(observations, self.warm_start.anchor or "mean")
            if weight > 0:
                (weight * (distances * self._anchored_states(observations)).mean()).backward()
        self.logger.record("train/anchor_weight", weight)
        self.logger.record("train/anchor_distance", distances.mean().item())

    def _anchored_states(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """
        :return: 1 on the states where the anchor applies, else 0: all of them, or with ``q_filter`` those where
            the critic values the pre-trained actor's action above the actor's own
        """
        if not self.warm_start.q_filter:  # type: ignore[union-attr]
            return th.ones((), device=self.device)
        with th.no_grad():
            # The pre-trained actor is a stochastic one (SEMDICE's, APT's or CIC's) whatever the algorithm.
            pretrained_actions = self.pretrained_actor(observations, deterministic=True)  # type: ignore[misc]
            pretrained = self._q_value(observations, pretrained_actions)
            own = self._q_value(observations, self._greedy_actions(self.actor, observations))
        anchored = (pretrained > own).float()
        self.logger.record("train/anchor_kept_fraction", anchored.mean().item())
        return anchored

    def _q_value(self, observations: th.Tensor | dict[str, th.Tensor], actions: th.Tensor) -> th.Tensor:
        return th.cat(self.critic(observations, actions), dim=1).min(dim=1).values

    def _fresh_actions(self, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        return self._greedy_actions(self._fresh_actor, observations)

    def _greedy_actions(self, actor: Any, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """:return: the actor's (the model's own or its fresh one's) deterministic actions, in [-1, 1]"""
        raise NotImplementedError

    def _replay_observations(self, n: int) -> th.Tensor | dict[str, th.Tensor]:
        return self.replay_buffer.sample(n, env=self._vec_normalize_env).observations

    def _match_exploration(self, observations: th.Tensor | dict[str, th.Tensor]) -> None:
        raise NotImplementedError

    def _distance_to_pretrained(self, observations: th.Tensor | dict[str, th.Tensor], kind: str) -> th.Tensor:
        """:return: the actor's distance (``kind``: an anchor) to the pre-trained actor on each of the states"""
        raise NotImplementedError


def _frozen_actor_copy(source: PretrainedActor, device: th.device) -> Actor:
    """
    :return: a copy of the pre-trained actor (CIC's with its skill fixed) that no optimizer holds (a deep copy
        fails on its distribution's cached tensors)
    """
    actor = source.policy.make_actor()
    actor.load_state_dict(source.actor.state_dict())
    return actor.to(device).requires_grad_(False)


class WarmStartSAC(_WarmStartMixin, SAC):
    """
    SB3's SAC, fine-tuned from a SEMDICE model with a :class:`WarmStart`. What it changes, and only with a
    ``warm_start``: the warm-up actions (the policy's, not uniform), the first ``critic_warmup_steps``
    gradient steps (critic only), the target entropy and the entropy coefficient's value when the updates
    start, the actor's learning rate during its ramp, and an anchor term added to the actor's gradient.
    It logs ``train/phase``, ``train/anchor_weight`` and ``train/anchor_distance`` (with a pre-trained model).
    Nothing of this is saved: load the zip with ``SAC.load``.

    :param args: SAC's arguments
    :param pretrained: the pre-trained model (SEMDICE, APT or CIC, or its zip) the actor was initialised from
        (:func:`init_from_semdice`):
        the anchor's reference and the exploration to match; a frozen copy of its actor is kept
    :param warm_start: the warm start, or ``None`` for SB3's SAC
    :param prior_buffer: the pre-training's data relabelled for the task
        (:func:`~sb3_semdice.finetune.prior_data.prior_replay_buffer`), mixed into every batch; ``None``: none
    :param prior_data: how the prior data is used (:class:`~sb3_semdice.finetune.settings.PriorData`; with a
        ``prior_buffer``, ``None`` is its defaults)
    :param kwargs: SAC's keyword arguments
    """

    def _check_warm_start(self, warm_start: WarmStart) -> None:
        super()._check_warm_start(warm_start)
        if warm_start.anchor == "kl" and self.use_sde:
            raise ValueError("WarmStart anchor='kl' needs SAC's Gaussian actor, not gSDE: use anchor='mean'.")

    @contextmanager
    def _frozen_actor(self) -> Iterator[None]:
        # SB3's SAC uses the fixed coefficient ent_coef_tensor when it has no coefficient optimizer.
        optimizer = self.ent_coef_optimizer
        if optimizer is not None:
            self.ent_coef_optimizer = None
            # SB3 types log_ent_coef as optional; it is set whenever the coefficient has an optimizer.
            self.ent_coef_tensor = th.exp(self.log_ent_coef.detach())  # type: ignore[union-attr]
        try:
            with super()._frozen_actor():
                yield
        finally:
            if optimizer is not None:
                self.ent_coef_optimizer = optimizer
                del self.ent_coef_tensor

    def _greedy_actions(self, actor: Any, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        return actor(observations, deterministic=True)

    def _match_exploration(self, observations: th.Tensor | dict[str, th.Tensor]) -> None:
        with th.no_grad():
            _, log_prob = self.pretrained_actor.action_log_prob(observations)  # type: ignore[union-attr]
        self.target_entropy = float(-log_prob.mean())
        if self.ent_coef_optimizer is not None:
            with th.no_grad():
                self.log_ent_coef.fill_(np.log(self.warm_start.initial_ent_coef))  # type: ignore[union-attr]
        else:
            self.ent_coef_tensor = th.tensor(float(self.warm_start.initial_ent_coef), device=self.device)  # type: ignore[union-attr]
        if self.verbose >= 1:
            print(
                f"Warm start: target entropy {self.target_entropy:.3f} (the pre-trained actor's), "
                f"entropy coefficient from {self.warm_start.initial_ent_coef}"  # type: ignore[union-attr]
            )

    def _distance_to_pretrained(self, observations: th.Tensor | dict[str, th.Tensor], kind: str) -> th.Tensor:
        mean, log_std, _ = self.actor.get_action_dist_params(observations)
        with th.no_grad():
            reference_mean, reference_log_std, _ = self.pretrained_actor.get_action_dist_params(observations)  # type: ignore[union-attr]
        if kind == "kl":
            # KL(N(m0, s0) || N(m, s)) per dimension; tanh, a bijection, leaves it unchanged.
            kl = log_std - reference_log_std
            kl = kl + (th.exp(2 * reference_log_std) + (reference_mean - mean) ** 2) / (2 * th.exp(2 * log_std)) - 0.5
            return kl.sum(dim=-1)
        return ((th.tanh(mean) - th.tanh(reference_mean)) ** 2).sum(dim=-1)


class WarmStartTD3(_WarmStartMixin, TD3):
    """
    SB3's TD3, fine-tuned from a SEMDICE model with a :class:`WarmStart`. What it changes, and only with a
    ``warm_start``: the warm-up actions (the actor's mean plus the configured action noise, not uniform),
    the first ``critic_warmup_steps`` gradient steps (critic only), the action noise when the updates start,
    the actor's learning rate during its ramp, and an anchor term added to the actor's gradient. It logs
    ``train/phase``, ``train/anchor_weight`` and ``train/anchor_distance`` (with a pre-trained model).
    Nothing of this is saved: load the zip with ``TD3.load``.

    :param args: TD3's arguments
    :param pretrained: the pre-trained model (SEMDICE, APT or CIC, or its zip) the actor was initialised from
        (:func:`init_from_semdice`):
        the anchor's reference and the exploration to match; a frozen copy of its (stochastic) actor is kept
    :param warm_start: the warm start, or ``None`` for SB3's TD3
    :param prior_buffer: the pre-training's data relabelled for the task
        (:func:`~sb3_semdice.finetune.prior_data.prior_replay_buffer`), mixed into every batch; ``None``: none
    :param prior_data: how the prior data is used (:class:`~sb3_semdice.finetune.settings.PriorData`; with a
        ``prior_buffer``, ``None`` is its defaults)
    :param kwargs: TD3's keyword arguments
    """

    def _check_warm_start(self, warm_start: WarmStart) -> None:
        super()._check_warm_start(warm_start)
        if warm_start.anchor == "kl":
            raise ValueError(
                f"WarmStart anchor='kl' needs a stochastic actor, not {type(self).__name__}'s: use anchor='mean'."
            )

    def _greedy_actions(self, actor: Any, observations: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        return actor(observations)

    def _drop_pretrained(self) -> None:
        super()._drop_pretrained()
        self.actor_target.load_state_dict(self.actor.state_dict())

    def _match_exploration(self, observations: th.Tensor | dict[str, th.Tensor]) -> None:
        with th.no_grad():
            actions, other_actions = (self.pretrained_actor(observations) for _ in range(2))  # type: ignore[misc]
        # Two independent draws per state: E[(a - a')^2] / 2 is the variance of the actions given the state.
        std = th.sqrt(((actions - other_actions) ** 2).mean(dim=0) / 2).cpu().numpy()
        noise: ActionNoise = NormalActionNoise(np.zeros_like(std), std)
        self.action_noise = VectorizedActionNoise(noise, self.n_envs) if self.n_envs > 1 else noise
        if self.verbose >= 1:
            print(f"Warm start: Gaussian action noise with the pre-trained actor's std {np.round(std, 3).tolist()}")

    def _distance_to_pretrained(self, observations: th.Tensor | dict[str, th.Tensor], kind: str) -> th.Tensor:
        with th.no_grad():
            reference_mean, _, _ = self.pretrained_actor.get_action_dist_params(observations)  # type: ignore[union-attr]
        return ((self.actor(observations) - th.tanh(reference_mean)) ** 2).sum(dim=-1)


class WarmStartDDPG(WarmStartTD3, DDPG):
    """:class:`WarmStartTD3` with DDPG's settings (SB3's DDPG is a TD3); load its zip with ``DDPG.load``."""


WARM_START_CLASSES: dict[type[SAC] | type[TD3], type[WarmStartSAC] | type[WarmStartTD3]] = {
    SAC: WarmStartSAC,
    TD3: WarmStartTD3,
    DDPG: WarmStartDDPG,
}


def warm_start_class(algo: str | type[SAC] | type[TD3]) -> type[WarmStartSAC] | type[WarmStartTD3]:
    """
    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"``, one of those classes, or a warm-start class
    :return: its warm-start class (:class:`WarmStartSAC`, :class:`WarmStartTD3` or :class:`WarmStartDDPG`)
    """
    algo_class = resolve_algo(algo)
    if issubclass(algo_class, (WarmStartSAC, WarmStartTD3)):
        return algo_class
    if algo_class not in WARM_START_CLASSES:
        raise ValueError(
            f"The warm start is written for SAC, TD3 and DDPG, not their subclass {algo_class.__name__}: "
            "pass warm_start=False for the plain hand-off."
        )
    return WARM_START_CLASSES[algo_class]
