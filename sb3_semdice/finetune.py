"""
Hand a pre-trained SEMDICE actor to an ordinary SB3 ``SAC`` or ``TD3`` for a downstream task.

SEMDICE's actor is SB3's own SAC ``Actor``, so the hand-off to SAC is an exact weight copy. TD3's
deterministic actor is one MLP ending in tanh; it receives SEMDICE's mean path (latent network and
mean head), so that its actions equal SEMDICE's deterministic actions tanh(mu(s)). ``DDPG`` is a
``TD3`` in SB3 and is handed off the same way (URLB fine-tunes with DDPG).

Usage::

    python -m sb3_semdice.finetune --pretrained semdice_walker.zip --algo sac --env urlb/walker-walk-v0 -n 100000
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
import yaml
from gymnasium import spaces
from rl_zoo3.utils import StoreDict
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import (
    ActionNoise,
    NormalActionNoise,
    OrnsteinUhlenbeckActionNoise,
    VectorizedActionNoise,
)
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.sac.policies import Actor
from torch import nn

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice.common.buffers import DictDICEReplayBuffer
from sb3_semdice.common.validation import is_int, is_real
from sb3_semdice.semdice import SEMDICE

ALGOS: dict[str, type[SAC] | type[TD3]] = {"sac": SAC, "td3": TD3, "ddpg": DDPG}

# Settings that the algorithm, not the policy, passes on: they are fixed by an algorithm argument.
_ALGORITHM_ARGUMENTS = ("use_sde",)


def load_semdice(pretrained: SEMDICE | str | os.PathLike) -> SEMDICE:
    """
    :param pretrained: a SEMDICE instance, or the path of a zip that ``SEMDICE.save`` wrote
        (with or without the ``.zip`` suffix)
    :return: the SEMDICE model; a zip's on the CPU, since the hand-off copies the weights to the model's device
    :raises FileNotFoundError: when there is no such zip
    :raises ValueError: when the zip holds another algorithm's model
    """
    if isinstance(pretrained, SEMDICE):
        return pretrained
    path = Path(pretrained)
    # SB3's load also tries the path with ".zip" appended.
    candidates = [path] if path.suffix == ".zip" else [path, path.with_name(path.name + ".zip")]
    if not any(candidate.is_file() for candidate in candidates):
        raise FileNotFoundError(
            f"No pre-trained SEMDICE model at {' or '.join(map(str, candidates))}: pass the zip that "
            "SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."
        )
    try:
        # The hand-off needs the networks only: a one-transition buffer saves allocating the pre-training one.
        return SEMDICE.load(path, device="cpu", custom_objects={"buffer_size": 1})
    except AttributeError as error:
        raise ValueError(f"{path} could not be loaded as a SEMDICE model; was it saved by SEMDICE.save()?") from error


def resolve_algo(algo: str | type[SAC] | type[TD3]) -> type[SAC] | type[TD3]:
    """
    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or one of those classes (or a subclass)
    :return: the algorithm class
    """
    if isinstance(algo, str):
        if algo.lower() not in ALGOS:
            raise ValueError(f"Unknown algorithm {algo!r}: SEMDICE hands off to one of {', '.join(ALGOS)}.")
        return ALGOS[algo.lower()]
    if not issubclass(algo, (SAC, TD3)):
        raise ValueError(f"SEMDICE hands off to SAC or TD3 (or a subclass), not {algo.__name__}.")
    return algo


def finetune_kwargs(algo: str | type[SAC] | type[TD3], pretrained: SEMDICE | str | os.PathLike) -> dict[str, Any]:
    """
    The constructor arguments that give a SAC/TD3 model the networks of a SEMDICE model,
    so that :func:`init_from_semdice` can copy them.

    :param algo: the algorithm to build (``"sac"``, ``"td3"``, ``"ddpg"`` or the class)
    :param pretrained: a SEMDICE instance or the path of its zip
    :return: ``policy``, ``policy_kwargs``, ``use_sde`` for SAC, and for Dict observations ``replay_buffer_class``
    """
    algo_class = resolve_algo(algo)
    semdice = load_semdice(pretrained)
    policy = semdice.policy
    policy_kwargs = {
        "net_arch": policy.net_arch,
        "activation_fn": policy.activation_fn,
        "features_extractor_class": policy.features_extractor_class,
        "features_extractor_kwargs": policy.features_extractor_kwargs,
        "normalize_images": policy.normalize_images,
    }
    kwargs: dict[str, Any] = {"policy": "MlpPolicy", "policy_kwargs": policy_kwargs}
    if isinstance(semdice.observation_space, spaces.Dict):
        # SB3's DictReplayBuffer indexes every entry as [batch, env, :], which fails on scalar entries
        # such as dm-control walker's height; SEMDICE's Dict buffer gathers entries of any shape.
        kwargs.update(policy="MultiInputPolicy", replay_buffer_class=DictDICEReplayBuffer)
    if issubclass(algo_class, SAC):
        policy_kwargs.update({key: policy.actor_kwargs[key] for key in ("log_std_init", "use_expln", "clip_mean")})
        kwargs["use_sde"] = semdice.use_sde
    return kwargs


def make_finetune_model(
    algo: str | type[SAC] | type[TD3],
    env: GymEnv | str,
    pretrained: SEMDICE | str | os.PathLike,
    copy_critic: bool = False,
    warm_start: WarmStart | bool | None = True,
    **kwargs: Any,
) -> SAC | TD3:
    """
    Build a SAC/TD3 model with SEMDICE's architecture (and, for Dict observations, a replay buffer
    that stores scalar entries), initialise it from SEMDICE, and by default warm-start it.

    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or the class
    :param env: the downstream environment (its spaces must be those SEMDICE was pre-trained on)
    :param pretrained: a SEMDICE instance or the path of its zip
    :param copy_critic: also initialise the Q networks' hidden layers (see :func:`init_from_semdice`)
    :param warm_start: ``True`` for :class:`WarmStart`'s defaults, a :class:`WarmStart`, or ``False`` / ``None``
        for the plain hand-off: the algorithm's own class,
        which starts with SB3's uniform warm-up and settings
    :param kwargs: further arguments of the algorithm (``learning_rate``, ``seed``, ``device``, ...);
        entries of ``policy_kwargs`` override the architecture read from SEMDICE, and the hand-off
        refuses those that make the networks differ
    :return: the initialised model: a :class:`WarmStartSAC` / :class:`WarmStartTD3` / :class:`WarmStartDDPG`
        with a warm start, whose saved zip the base class loads
    """
    algo_class = resolve_algo(algo)
    semdice = load_semdice(pretrained)
    matching = finetune_kwargs(algo_class, semdice)
    policy_kwargs = {**matching.pop("policy_kwargs"), **kwargs.pop("policy_kwargs", {})}
    kwargs = {**matching, **kwargs, "policy_kwargs": policy_kwargs}
    if not warm_start:
        model = algo_class(env=env, **kwargs)
    else:
        config = WarmStart() if warm_start is True else warm_start
        model = warm_start_class(algo_class)(env=env, pretrained=semdice, warm_start=config, **kwargs)
    return init_from_semdice(model, semdice, copy_critic=copy_critic)


def init_from_semdice(
    model: SAC | TD3, pretrained: SEMDICE | str | os.PathLike, copy_critic: bool = False
) -> SAC | TD3:
    """
    Initialise a SAC/TD3 model's actor from a pre-trained SEMDICE actor, in place.

    SAC gets SEMDICE's actor exactly (features extractor, latent network, mean and log-std heads);
    TD3's actor and actor target get its mean path. The weights are copied into the model's own
    modules, so the model's optimizers keep optimising them; their Adam moments for the copied
    weights are reset, since they belonged to other weights.

    :param model: a SAC or TD3 (or DDPG) model with SEMDICE's observation space, action space
        and actor architecture (:func:`make_finetune_model` builds one)
    :param pretrained: a SEMDICE instance or the path of its zip
    :param copy_critic: also copy the hidden layers of SEMDICE's Q networks into the model's
        (URLB's ``init_critic``). Their output layers stay fresh: SEMDICE's Q estimates
        mu(s) + gamma nu(s'), which says nothing of the task's return. The model keeps its own number of
        Q networks (SAC's and TD3's twin minimum guards their bootstrapped targets, which SEMDICE's Q has
        not): its head i gets SEMDICE's head ``i % n_critics``, so one SEMDICE head fills both. The critic
        target is synced.
    :return: the model
    :raises ValueError: when the spaces or the architectures differ, naming the difference and the fix
    """
    if not isinstance(model, (SAC, TD3)):
        raise ValueError(f"SEMDICE hands off to SAC or TD3 (or DDPG), not {type(model).__name__}.")
    semdice = load_semdice(pretrained)
    _check_compatible(model, semdice, copy_critic)
    if isinstance(model, SAC):
        model.actor.load_state_dict(semdice.actor.state_dict())
    else:
        _copy_mean_path(model, semdice)
    _forget_optimizer_state(model.actor.optimizer, model.actor)
    if copy_critic:
        _copy_critic_hidden_layers(model, semdice)
        _forget_optimizer_state(model.critic.optimizer, model.critic)
    return model


def _copy_mean_path(model: TD3, semdice: SEMDICE) -> None:
    """Copy SEMDICE's latent network and mean head into TD3's actor, which applies tanh to their output as SAC does."""
    model.actor.features_extractor.load_state_dict(semdice.actor.features_extractor.state_dict())
    sources = _linear_layers(semdice.actor.latent_pi, semdice.actor.mu)
    for target, source in zip(_linear_layers(model.actor.mu), sources, strict=True):
        target.load_state_dict(source.state_dict())
    model.actor_target.load_state_dict(model.actor.state_dict())


def _copy_critic_hidden_layers(model: SAC | TD3, semdice: SEMDICE) -> None:
    # A features extractor shared with the actor already holds the actor's copy.
    if model.critic.features_extractor is not model.actor.features_extractor:
        model.critic.features_extractor.load_state_dict(semdice.critic.features_extractor.state_dict())
    # SEMDICE's Q head i (cyclically), in the layout of SB3's q_networks[i], with the model's own output layer.
    for index, target_q in enumerate(model.critic.q_networks):
        state = semdice.critic.q_network_state_dict(index % semdice.critic.n_critics)
        state.update({f"{len(target_q) - 1}.{key}": value for key, value in target_q[-1].state_dict().items()})
        target_q.load_state_dict(state)
    model.critic_target.load_state_dict(model.critic.state_dict())


def _linear_layers(*modules: nn.Module) -> list[nn.Linear]:
    return [layer for module in modules for layer in module.modules() if isinstance(layer, nn.Linear)]


def _forget_optimizer_state(optimizer: th.optim.Optimizer, module: nn.Module) -> None:
    for parameter in module.parameters():
        optimizer.state.pop(parameter, None)


def _check_compatible(model: SAC | TD3, semdice: SEMDICE, copy_critic: bool) -> None:
    """Raise one ValueError listing every difference that would make the copy fail or be inexact."""
    # A warm-start class takes its algorithm's arguments: name the algorithm.
    name = next(cls.__name__ for cls in type(model).__mro__ if not issubclass(cls, _WarmStartMixin))
    problems = [
        f"the {kind} spaces differ: SEMDICE was pre-trained with {expected}, the {name} model has {got}. "
        "Fine-tune on a task of the pre-training domain (e.g. urlb/walker-walk-v0 after urlb/walker-pretrain-v0)."
        for kind, expected, got in (
            ("observation", semdice.observation_space, model.observation_space),
            ("action", semdice.action_space, model.action_space),
        )
        if expected != got
    ]
    if isinstance(model, TD3) and semdice.use_sde:
        problems.append(
            f"SEMDICE's actor uses gSDE, whose clipped mean {name}'s actor cannot represent: "
            "fine-tune with SAC(use_sde=True)."
        )
    settings = _settings(model.policy, copy_critic)
    for key, expected in _settings(semdice.policy, copy_critic).items():
        got = settings.get(key, expected)
        if got != expected:
            # net_arch is compared as the layers it builds, but the fix is SEMDICE's own argument.
            value = _describe(semdice.policy.net_arch if key == "net_arch" else expected)
            fix = f"{key}={value}" if key in _ALGORITHM_ARGUMENTS else f"policy_kwargs=dict({key}={value})"
            problems.append(
                f"{key} differs: SEMDICE's is {_describe(expected)}, the {name} model's {_describe(got)}. "
                f"Pass {fix} to {name} (make_finetune_model reads it from the SEMDICE model)."
            )
    if problems:
        raise ValueError("Cannot initialise the model from SEMDICE:\n- " + "\n- ".join(problems))


def _settings(policy: BasePolicy, copy_critic: bool) -> dict[str, Any]:
    """What the copied networks' shapes and outputs depend on, by the constructor argument that sets it."""
    actor_kwargs: dict[str, Any] = policy.actor_kwargs  # type: ignore[attr-defined]
    critic_kwargs: dict[str, Any] = policy.critic_kwargs  # type: ignore[attr-defined]
    settings = {
        "features_extractor_class": policy.features_extractor_class,
        "features_extractor_kwargs": policy.features_extractor_kwargs,
        "normalize_images": policy.normalize_images,
        "net_arch": actor_kwargs["net_arch"],
        "activation_fn": actor_kwargs["activation_fn"],
    }
    if copy_critic:
        settings["net_arch"] = {"pi": actor_kwargs["net_arch"], "qf": critic_kwargs["net_arch"]}
    # SAC's stochastic head; TD3's actor has none.
    if "use_sde" in actor_kwargs:
        settings["use_sde"] = actor_kwargs["use_sde"]
        if actor_kwargs["use_sde"]:
            settings.update(use_expln=actor_kwargs["use_expln"], clip_mean=actor_kwargs["clip_mean"])
    return settings


def _describe(value: Any) -> str:
    return value.__name__ if isinstance(value, type) else repr(value)


# The warm start.
ANCHORS = ("mean", "kl")
# Replay states on which the pre-trained actor's entropy / std is measured when the updates start.
_EXPLORATION_STATES = 1024


@dataclass(frozen=True)
class WarmStart:
    """
    How a SAC/TD3 model fine-tuned from SEMDICE starts, so that its first updates keep what pre-training learned
    instead of replacing the pre-trained actor with what a fresh critic's first noisy gradients say.
    The defaults were chosen on tuning seed 100, apart from the fine-tuning study's reported seeds: the anchor's
    weight and decay by ``scripts/tune_warm_start.py``, which elements are on by the ablation block of
    ``scripts/finetune_study.py`` (README, "How the warm start's defaults were chosen").

    :param policy_warmup: collect the first ``learning_starts`` env steps (SB3's warm-up, with no updates)
        with the pre-trained policy instead of SB3's uniform random actions: SAC samples its actor,
        TD3/DDPG take the actor's mean plus the configured action noise
    :param critic_warmup_steps: the first this many gradient steps update the critic only; the actor
        and SAC's entropy coefficient stay exactly as they were
    :param match_exploration: when the updates start, measure the pre-trained actor on replay states and
        explore as it does: SAC's target entropy becomes its entropy (SB3's default: -dim(A)) and the
        entropy coefficient starts at ``initial_ent_coef`` (SB3's default: 1.0); TD3/DDPG's action noise
        becomes Gaussian with its per-dimension std of the squashed actions
    :param initial_ent_coef: SAC's entropy coefficient when the updates start (with ``match_exploration``).
        The coefficient weighs entropy against the task's reward, which the pre-trained actor says nothing
        of, so it is a setting rather than a measurement; small, as dm-control rewards are at most 1 a step
    :param anchor: a penalty on the actor for moving away from the pre-trained actor on replay states:
        ``"mean"`` (squared distance of the squashed means), ``"kl"`` (SAC only: KL(pre-trained || actor)
        of the Gaussians, which tanh leaves unchanged) or ``None``
    :param anchor_weight: the penalty's weight at the first actor update after the critic warm-up
    :param anchor_steps: the weight decays linearly to 0 over this many actor updates; by default more than the
        fine-tuning study's 6 000 actor updates, as the pre-trained walker forgot once the weight reached 0
    :param actor_lr_ramp_steps: the actor's learning rate rises linearly from 1 / this to its full value
        over this many actor updates after the critic warm-up (0: no ramp)
    """

    policy_warmup: bool = True
    critic_warmup_steps: int = 1000
    match_exploration: bool = True
    initial_ent_coef: float = 0.01
    anchor: str | None = "mean"
    anchor_weight: float = 5.0
    anchor_steps: int = 20_000
    actor_lr_ramp_steps: int = 0

    def __post_init__(self) -> None:
        for name in ("policy_warmup", "match_exploration"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"WarmStart {name} must be True or False, not {getattr(self, name)!r}.")
        for name in ("critic_warmup_steps", "anchor_steps", "actor_lr_ramp_steps"):
            value = getattr(self, name)
            if not is_int(value) or value < 0:
                raise ValueError(f"WarmStart {name} must be an int >= 0 (a number of updates), not {value!r}.")
        if self.anchor not in (*ANCHORS, None):
            raise ValueError(f"WarmStart anchor must be one of {', '.join(ANCHORS)} or None, not {self.anchor!r}.")
        if not is_real(self.anchor_weight) or not 0 <= self.anchor_weight < float("inf"):
            raise ValueError(f"WarmStart anchor_weight must be a finite number >= 0, not {self.anchor_weight!r}.")
        if self.anchor is not None and self.anchor_weight > 0 and self.anchor_steps == 0:
            raise ValueError("WarmStart anchor_steps must be > 0 with an anchor: the weight decays to 0 over them.")
        if not isinstance(self.initial_ent_coef, (int, float)) or not 0 < self.initial_ent_coef < float("inf"):
            raise ValueError(f"WarmStart initial_ent_coef must be a finite number > 0, not {self.initial_ent_coef!r}.")

    def anchor_weight_at(self, actor_update: int) -> float:
        """
        :param actor_update: actor updates since the critic warm-up ended (0 for the first)
        :return: the anchor's weight at that update: ``anchor_weight`` decaying linearly to 0 at ``anchor_steps``
        """
        if self.anchor is None or self.anchor_steps == 0:
            return 0.0
        return self.anchor_weight * max(0.0, 1.0 - actor_update / self.anchor_steps)

    def actor_lr_scale_at(self, actor_update: int) -> float:
        """
        :param actor_update: actor updates since the critic warm-up ended (0 for the first)
        :return: the factor on the actor's learning rate at that update, from ``1 / actor_lr_ramp_steps`` up to 1
        """
        if self.actor_lr_ramp_steps == 0:
            return 1.0
        return min(1.0, (actor_update + 1) / self.actor_lr_ramp_steps)


class _WarmStartMixin:
    """
    The warm start's changes to SB3's off-policy loop, shared by :class:`WarmStartSAC` and :class:`WarmStartTD3`.

    With ``warm_start=None`` the model is its SB3 base. None of the warm start's state is saved, so the zip is
    the base algorithm's: ``SAC.load`` / ``TD3.load`` load it and predict the same.
    """

    # Set by WarmStartSAC / WarmStartTD3; declared for the type checker.
    actor: Any
    replay_buffer: Any
    logger: Any
    device: th.device
    _n_updates: int

    def __init__(
        self,
        *args: Any,
        pretrained: SEMDICE | str | os.PathLike | None = None,
        warm_start: WarmStart | None = None,
        **kwargs: Any,
    ) -> None:
        if warm_start is not None and not isinstance(warm_start, WarmStart):
            raise TypeError(f"warm_start must be a WarmStart or None, not {type(warm_start).__name__}.")
        self.warm_start = warm_start
        self._actor_frozen = False
        self._actor_updates = 0
        self._exploration_pending = warm_start is not None and warm_start.match_exploration
        super().__init__(*args, **kwargs)  # type: ignore[call-arg]
        self.pretrained_actor = (
            None if pretrained is None else _frozen_actor_copy(load_semdice(pretrained), self.device)
        )
        if warm_start is not None:
            self._check_warm_start(warm_start)

    def _check_warm_start(self, warm_start: WarmStart) -> None:
        needs_pretrained = [name for name in ("anchor", "match_exploration") if getattr(warm_start, name)]
        if self.pretrained_actor is None and needs_pretrained:
            raise ValueError(
                f"WarmStart {' and '.join(needs_pretrained)} need the pre-trained model: pass pretrained=<SEMDICE model "
                "or zip>, or WarmStart(anchor=None, match_exploration=False)."
            )

    def _excluded_save_params(self) -> list[str]:
        # The warm start is a one-off at the start of fine-tuning: the zip stays the base algorithm's.
        extra = ["warm_start", "pretrained_actor", "_actor_frozen", "_actor_updates", "_exploration_pending"]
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
            distance = self._distance_to_pretrained(observations, self.warm_start.anchor or "mean")
            if weight > 0:
                (weight * distance).backward()
        self.logger.record("train/anchor_weight", weight)
        self.logger.record("train/anchor_distance", distance.item())

    def _replay_observations(self, n: int) -> th.Tensor | dict[str, th.Tensor]:
        return self.replay_buffer.sample(n, env=self._vec_normalize_env).observations

    def _match_exploration(self, observations: th.Tensor | dict[str, th.Tensor]) -> None:
        raise NotImplementedError

    def _distance_to_pretrained(self, observations: th.Tensor | dict[str, th.Tensor], kind: str) -> th.Tensor:
        raise NotImplementedError


def _frozen_actor_copy(semdice: SEMDICE, device: th.device) -> Actor:
    """:return: a copy of SEMDICE's actor that no optimizer holds (a deep copy fails on its distribution's cached tensors)"""
    actor = semdice.policy.make_actor()
    actor.load_state_dict(semdice.actor.state_dict())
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
    :param pretrained: the SEMDICE model (or zip) the actor was initialised from (:func:`init_from_semdice`):
        the anchor's reference and the exploration to match; a frozen copy of its actor is kept
    :param warm_start: the warm start, or ``None`` for SB3's SAC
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
            self.ent_coef_tensor = th.exp(self.log_ent_coef.detach())
        try:
            with super()._frozen_actor():
                yield
        finally:
            if optimizer is not None:
                self.ent_coef_optimizer = optimizer
                del self.ent_coef_tensor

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
            return kl.sum(dim=-1).mean()
        return ((th.tanh(mean) - th.tanh(reference_mean)) ** 2).sum(dim=-1).mean()


class WarmStartTD3(_WarmStartMixin, TD3):
    """
    SB3's TD3, fine-tuned from a SEMDICE model with a :class:`WarmStart`. What it changes, and only with a
    ``warm_start``: the warm-up actions (the actor's mean plus the configured action noise, not uniform),
    the first ``critic_warmup_steps`` gradient steps (critic only), the action noise when the updates start,
    the actor's learning rate during its ramp, and an anchor term added to the actor's gradient. It logs
    ``train/phase``, ``train/anchor_weight`` and ``train/anchor_distance`` (with a pre-trained model).
    Nothing of this is saved: load the zip with ``TD3.load``.

    :param args: TD3's arguments
    :param pretrained: the SEMDICE model (or zip) the actor was initialised from (:func:`init_from_semdice`):
        the anchor's reference and the exploration to match; a frozen copy of its (stochastic) actor is kept
    :param warm_start: the warm start, or ``None`` for SB3's TD3
    :param kwargs: TD3's keyword arguments
    """

    def _check_warm_start(self, warm_start: WarmStart) -> None:
        super()._check_warm_start(warm_start)
        if warm_start.anchor == "kl":
            raise ValueError(
                f"WarmStart anchor='kl' needs a stochastic actor, not {type(self).__name__}'s: use anchor='mean'."
            )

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
        return ((self.actor(observations) - th.tanh(reference_mean)) ** 2).sum(dim=-1).mean()


class WarmStartDDPG(WarmStartTD3, DDPG):
    """:class:`WarmStartTD3` with DDPG's settings (SB3's DDPG is a TD3); load its zip with ``DDPG.load``."""


WARM_START_CLASSES: dict[type[SAC] | type[TD3], type[SAC] | type[TD3]] = {
    SAC: WarmStartSAC,
    TD3: WarmStartTD3,
    DDPG: WarmStartDDPG,
}


def warm_start_class(algo: str | type[SAC] | type[TD3]) -> type[SAC] | type[TD3]:
    """
    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"``, one of those classes, or a warm-start class
    :return: its warm-start class (:class:`WarmStartSAC`, :class:`WarmStartTD3` or :class:`WarmStartDDPG`)
    """
    algo_class = resolve_algo(algo)
    if issubclass(algo_class, _WarmStartMixin):
        return algo_class
    if algo_class not in WARM_START_CLASSES:
        raise ValueError(
            f"The warm start is written for SAC, TD3 and DDPG, not their subclass {algo_class.__name__}: "
            "pass warm_start=False for the plain hand-off."
        )
    return WARM_START_CLASSES[algo_class]


HYPERPARAMS_FOLDER = Path(__file__).resolve().parent / "hyperparams"
# The architecture is the pre-trained model's (finetune_kwargs), whatever a file says.
_ARCHITECTURE_KEYS = ("policy", "policy_kwargs")
# Entries of rl_zoo3's files that configure its experiment manager, not the algorithm.
_ZOO_ONLY_KEYS = (
    "n_envs",
    "normalize",
    "normalize_kwargs",
    "frame_stack",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
)
_NOISE_CLASSES = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}
# What the CLI prints of the model it built: every setting a fine-tuning run depends on, when the algorithm has it.
_PRINTED_SETTINGS = (
    "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq", "gradient_steps",
    "ent_coef", "target_entropy", "target_update_interval", "action_noise", "policy_delay", "target_policy_noise",
    "target_noise_clip",
)  # fmt: skip


def read_hyperparams(algo: str, env_id: str, conf_file: str | os.PathLike | None = None) -> tuple[dict[str, Any], str]:
    """
    :param algo: ``"sac"``, ``"td3"`` or ``"ddpg"``
    :param env_id: the environment id (a ``module:`` prefix is ignored, as rl_zoo3 does)
    :param conf_file: an rl_zoo3-format yml file; default sb3-semdice's ``hyperparams/<algo>.yml``
    :return: the file's entry for ``env_id`` (else its ``default`` entry, else nothing), and where it came from
    :raises FileNotFoundError: when ``conf_file`` is given and missing
    """
    path = Path(conf_file) if conf_file is not None else HYPERPARAMS_FOLDER / f"{algo}.yml"
    if not path.is_file():
        if conf_file is not None:
            raise FileNotFoundError(f"No hyperparameter file {path}: pass -conf with an rl_zoo3-format yml file.")
        return {}, f"no {path.name} here, so SB3's defaults"
    entries = yaml.safe_load(path.read_text()) or {}
    gym_id = env_id.split(":")[-1]
    for key in (gym_id, "default"):
        if key in entries:
            return dict(entries[key]), f"{path.name}'s {key!r} entry"
    return {}, f"{path.name} has no {gym_id!r} entry, so SB3's defaults"


def algorithm_kwargs(hyperparams: dict[str, Any], action_space: spaces.Space) -> dict[str, Any]:
    """
    :param hyperparams: an entry of an rl_zoo3-format file, without ``n_timesteps``
    :param action_space: the environment's action space (for ``noise_type`` / ``noise_std``)
    :return: the algorithm's keyword arguments: rl_zoo3's ``noise_type`` / ``noise_std`` made an action noise,
        a ``train_freq`` list a tuple; ``policy`` and ``policy_kwargs`` dropped, as the pre-trained model sets them
    :raises ValueError: for entries of rl_zoo3's experiment manager, or an unknown noise type
    """
    zoo_only = sorted(set(hyperparams) & set(_ZOO_ONLY_KEYS))
    if zoo_only:
        raise ValueError(
            f"{', '.join(zoo_only)} configure rl_zoo3's experiment manager, which this CLI does not run: "
            "fine-tune with `semdice-zoo train --pretrained ...`, or remove them."
        )
    kwargs = {
        key: value for key, value in hyperparams.items() if key not in (*_ARCHITECTURE_KEYS, "noise_type", "noise_std")
    }
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = hyperparams.get("noise_type")
    if noise_type is not None:
        if noise_type not in _NOISE_CLASSES:
            raise ValueError(f"noise_type must be one of {', '.join(_NOISE_CLASSES)}, not {noise_type!r}.")
        n_actions = action_space.shape[-1]
        sigma = float(hyperparams.get("noise_std", 0.1)) * np.ones(n_actions)
        kwargs["action_noise"] = _NOISE_CLASSES[noise_type](np.zeros(n_actions), sigma)
    return kwargs


def add_warm_start_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the warm start's flags (:class:`WarmStart`'s fields; unset ones keep its defaults) to ``parser``."""
    group = parser.add_argument_group("warm start (see sb3_semdice.finetune.WarmStart)")
    group.add_argument(
        "--no-warm-start", action="store_true", help="the plain hand-off: SB3's uniform warm-up and settings"
    )
    group.add_argument("--no-policy-warmup", action="store_true", help="SB3's uniform random warm-up actions")
    group.add_argument("--critic-warmup-steps", type=int, help="first gradient steps that update the critic only")
    group.add_argument("--no-match-exploration", action="store_true", help="SB3's target entropy / action noise")
    group.add_argument("--initial-ent-coef", type=float, help="SAC's entropy coefficient when the updates start")
    group.add_argument(
        "--anchor", choices=[*ANCHORS, "none"], help="penalty for moving away from the pre-trained actor"
    )
    group.add_argument("--anchor-weight", type=float, help="the anchor's weight at the first actor update")
    group.add_argument("--anchor-steps", type=int, help="actor updates over which the anchor's weight decays to 0")
    group.add_argument("--actor-lr-ramp-steps", type=int, help="actor updates over which its learning rate ramps up")


def warm_start_from_args(args: argparse.Namespace) -> WarmStart | None:
    """
    :param args: parsed with :func:`add_warm_start_arguments`' flags
    :return: the warm start they ask for, or ``None`` with ``--no-warm-start``
    :raises ValueError: for element flags beside ``--no-warm-start``, or bad values
    """
    given: dict[str, Any] = {
        name: getattr(args, name)
        for name in (
            "critic_warmup_steps",
            "initial_ent_coef",
            "anchor",
            "anchor_weight",
            "anchor_steps",
            "actor_lr_ramp_steps",
        )
        if getattr(args, name) is not None
    }
    if args.no_policy_warmup:
        given["policy_warmup"] = False
    if args.no_match_exploration:
        given["match_exploration"] = False
    if given.get("anchor") == "none":
        given["anchor"] = None
    if args.no_warm_start:
        if given:
            flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
            raise ValueError(f"--no-warm-start turns the warm start off: drop {flags}, or --no-warm-start.")
        return None
    return WarmStart(**given)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """:return: the command line's arguments"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_semdice.finetune",
        description="Fine-tune SAC/TD3 on a downstream task from a pre-trained SEMDICE model. The algorithm's "
        "settings come from sb3-semdice's hyperparams/<algo>.yml (or -conf), then --hyperparams; the architecture "
        "from the pre-trained model.",
    )
    parser.add_argument("--pretrained", required=True, help="zip of the pre-trained SEMDICE model (SEMDICE.save)")
    parser.add_argument("--algo", default="sac", choices=sorted(ALGOS), help="algorithm to fine-tune with")
    parser.add_argument(
        "--env",
        required=True,
        help="gymnasium id, e.g. urlb/walker-walk-v0; prefix a module to import, e.g. shimmy:dm_control/walker-walk-v0",
    )
    parser.add_argument(
        "-n", "--n-timesteps", type=int, help="fine-tuning env steps (default: the file's, else 100000)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--copy-critic", action="store_true", help="also initialise the Q networks' hidden layers")
    parser.add_argument(
        "-conf", "--conf-file", help="rl_zoo3-format yml file (default: sb3-semdice's hyperparams/<algo>.yml)"
    )
    parser.add_argument(
        "-params", "--hyperparams", nargs="+", action=StoreDict, default={}, metavar="KEY:VALUE",
        help="override the file's settings, rl_zoo3's syntax: learning_rate:1e-4 batch_size:256",
    )  # fmt: skip
    parser.add_argument(
        "-f", "--log-folder", help="folder for the evaluations and the final model (default: under logs/finetune)"
    )
    parser.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every N env steps")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument(
        "--action-noise", type=float, help="std of the Gaussian exploration noise (default: the file's; TD3/DDPG: 0.1)"
    )
    parser.add_argument("--device", default="auto", help="torch device")
    add_warm_start_arguments(parser)
    return parser.parse_args(argv)


def _build(args: argparse.Namespace) -> tuple[SAC | TD3, VecEnv, int]:
    """:return: the model (settings printed), the evaluation env and the number of fine-tuning steps"""
    warm_start = warm_start_from_args(args)
    pretrained = load_semdice(args.pretrained)
    hyperparams, source = read_hyperparams(args.algo, args.env, args.conf_file)
    hyperparams.update(args.hyperparams)
    if args.action_noise is not None:
        hyperparams.update(noise_type=hyperparams.get("noise_type", "normal"), noise_std=args.action_noise)
    elif issubclass(ALGOS[args.algo], TD3) and "noise_type" not in hyperparams:
        # SB3's TD3 explores only through its action noise, which is off by default.
        hyperparams.update(noise_type="normal", noise_std=0.1)
    file_timesteps = int(hyperparams.pop("n_timesteps", 100_000))
    n_timesteps = file_timesteps if args.n_timesteps is None else args.n_timesteps
    env = make_vec_env(args.env, seed=args.seed)
    eval_env = make_vec_env(args.env, seed=args.seed + 1000)
    kwargs = algorithm_kwargs(hyperparams, env.action_space)
    model = make_finetune_model(
        args.algo, env, pretrained, copy_critic=args.copy_critic, warm_start=warm_start,
        seed=args.seed, device=args.device, **kwargs,
    )  # fmt: skip
    ignored = [key for key in _ARCHITECTURE_KEYS if key in hyperparams]
    print(
        f"Fine-tuning {args.algo.upper()} on {args.env} for {n_timesteps} steps from {args.pretrained}, seed {args.seed}"
    )
    print(f"  settings ({source}{', then --hyperparams' if args.hyperparams else ''}; the rest SB3's defaults):")
    print("    " + ", ".join(f"{name}={_setting(model, name)}" for name in _PRINTED_SETTINGS if hasattr(model, name)))
    architecture = {key: model.policy_kwargs[key] for key in ("net_arch", "activation_fn")}
    note = f"; the file's {', '.join(ignored)} ignored" if ignored else ""
    print(f"  architecture (the pre-trained model's{note}): {_describe_kwargs(architecture)}")
    print(f"  warm start: {warm_start if warm_start is not None else 'off (plain hand-off)'}")
    return model, eval_env, n_timesteps


def _setting(model: SAC | TD3, name: str) -> str:
    value = getattr(model, name)
    if name == "train_freq":
        return f"{value.frequency} {value.unit.value}"
    return repr(value)


def _describe_kwargs(kwargs: dict[str, Any]) -> str:
    return ", ".join(f"{key}={_describe(value)}" for key, value in kwargs.items())


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point; see ``python -m sb3_semdice.finetune --help``."""
    args = parse_args(argv)
    # Nothing here renders; dm-control reads MUJOCO_GL when an environment is first made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    try:
        model, eval_env, n_timesteps = _build(args)
    except (FileNotFoundError, ValueError, TypeError, gym.error.Error) as error:
        # A user's mistake (a file, a setting, an env id): one line, no traceback.
        raise SystemExit(f"error: {' '.join(str(error).split())}") from None
    env_name = args.env.replace("/", "_").replace(":", "_")
    log_folder = Path(args.log_folder or f"logs/finetune/{args.algo}_{env_name}_seed{args.seed}")
    model.set_logger(configure(str(log_folder), ["csv"]))
    eval_callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(log_folder), verbose=1
    )
    model.learn(n_timesteps, callback=eval_callback, progress_bar=True)
    model.save(log_folder / "final_model.zip")

    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    print(f"Saved the fine-tuned {args.algo.upper()} model to {log_folder / 'final_model.zip'}")
    print(f"Final evaluation over {args.eval_episodes} episodes: return {mean_return:.2f} +/- {std_return:.2f}")


if __name__ == "__main__":
    main()
