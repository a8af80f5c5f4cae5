"""
The hand-off of a pre-trained SEMDICE actor to an ordinary SB3 ``SAC`` or ``TD3``; the actors of the APT and CIC
baselines go over the same way.

SEMDICE's actor is SB3's own SAC ``Actor``, so the hand-off to SAC is an exact weight copy. TD3's
deterministic actor is one MLP ending in tanh; it receives SEMDICE's mean path (latent network and
mean head), so that its actions equal SEMDICE's deterministic actions tanh(mu(s)). ``DDPG`` is a
``TD3`` in SB3 and is handed off the same way (URLB fine-tunes with DDPG). APT's actor is a SAC actor too. CIC's sees
the skill beside the observation: one skill is fixed and folded into its first layer
(:func:`~sb3_semdice.baselines.cic.sac_policy_from_cic`), which leaves a SAC actor on the task's observations.
:func:`~sb3_semdice.finetune.pretrained.load_pretrained` reads the actor from any of the three.
"""

from __future__ import annotations

import operator
from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.sac.policies import SACPolicy
from stable_baselines3.td3.policies import TD3Policy
from torch import nn

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids that make_finetune_model and the CLI take)
from sb3_semdice.common.buffers import DictDICEReplayBuffer
from sb3_semdice.common.relabel import RewardFn
from sb3_semdice.common.spaces import same_or_transposed, space_differences
from sb3_semdice.finetune.expansion import ExpansionSAC
from sb3_semdice.finetune.pretrained import Pretrained, PretrainedActor, load_pretrained, resolve_algo
from sb3_semdice.finetune.prior_data import PriorBuffer, check_data_hand_off, prior_replay_buffer
from sb3_semdice.finetune.settings import PriorData, WarmStart
from sb3_semdice.finetune.warm_start import warm_start_class
from sb3_semdice.semdice.policies import has_images

# Settings that the algorithm, not the policy, passes on: they are fixed by an algorithm argument.
_ALGORITHM_ARGUMENTS = ("use_sde",)


def finetune_kwargs(algo: str | type[SAC] | type[TD3], pretrained: Pretrained) -> dict[str, Any]:
    """
    The constructor arguments that give a SAC/TD3 model the networks of a SEMDICE (or APT, CIC) model,
    so that :func:`init_from_semdice` can copy them.

    :param algo: the algorithm to build (``"sac"``, ``"td3"``, ``"ddpg"`` or the class)
    :param pretrained: a SEMDICE, APT or CIC model, the path of its zip, or its actor
        (:func:`~sb3_semdice.finetune.pretrained.load_pretrained`)
    :return: ``policy``, ``policy_kwargs``, ``use_sde`` for SAC, and for Dict observations ``replay_buffer_class``
    """
    algo_class = resolve_algo(algo)
    source = load_pretrained(pretrained)
    policy = source.policy
    policy_kwargs: dict[str, Any] = {
        "net_arch": policy.net_arch,
        "activation_fn": policy.activation_fn,
        "features_extractor_class": policy.features_extractor_class,
        "features_extractor_kwargs": policy.features_extractor_kwargs,
        "normalize_images": policy.normalize_images,
        "share_features_extractor": policy.share_features_extractor,
    }
    # SB3's CnnPolicy differs from its MlpPolicy by the default extractor only, which the kwargs name: it is chosen
    # for images as a user would.
    kwargs: dict[str, Any] = {
        "policy": "CnnPolicy" if has_images(source.observation_space, policy.normalize_images) else "MlpPolicy",
        "policy_kwargs": policy_kwargs,
    }
    if isinstance(source.observation_space, spaces.Dict):
        # SB3's DictReplayBuffer indexes every entry as [batch, env, :], which fails on scalar entries
        # such as dm-control walker's height; SEMDICE's Dict buffer gathers entries of any shape.
        kwargs.update(policy="MultiInputPolicy", replay_buffer_class=DictDICEReplayBuffer)
    if issubclass(algo_class, SAC):
        policy_kwargs.update({key: policy.actor_kwargs[key] for key in ("log_std_init", "use_expln", "clip_mean")})
        kwargs["use_sde"] = source.use_sde
    return kwargs


def make_finetune_model(
    algo: str | type[SAC] | type[TD3],
    env: GymEnv | str,
    pretrained: Pretrained,
    copy_critic: bool = False,
    warm_start: WarmStart | bool | None = True,
    expansion: bool | dict[str, Any] | None = None,
    skill: float | np.ndarray | None = None,
    prior_buffer: PriorBuffer | None = None,
    prior_data: PriorData | None = None,
    task: str | None = None,
    reward_fn: RewardFn | None = None,
    copy_actor: bool = True,
    **kwargs: Any,
) -> SAC | TD3:
    """
    Build a SAC/TD3 model with SEMDICE's architecture (and, for Dict observations, a replay buffer
    that stores scalar entries), initialise it from SEMDICE, and by default warm-start it. An APT or CIC model is
    handed off the same way, CIC's actor with one skill fixed (``skill``); the warm start and policy expansion then
    see that same actor.

    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or the class
    :param env: the downstream environment (its spaces must be those SEMDICE was pre-trained on)
    :param pretrained: a SEMDICE, APT or CIC model, the path of its zip, or its actor
        (:func:`~sb3_semdice.finetune.pretrained.load_pretrained`)
    :param copy_critic: also initialise the Q networks' hidden layers (see :func:`init_from_semdice`)
    :param warm_start: ``True`` for :class:`WarmStart`'s defaults, a :class:`WarmStart`, or ``False`` / ``None``
        for the plain hand-off: the algorithm's own class,
        which starts with SB3's uniform warm-up and settings
    :param expansion: policy expansion instead of the warm start (SAC only, :class:`ExpansionSAC`): ``True`` (or
        ``{}``) for its defaults, or a dict of its settings (``learner``, ``policy_warmup``, ``inverse_temperature``,
        ``normalize_q``); the pre-trained actor is then the frozen prior, not the learner's start
    :param skill: for a CIC model, the skill fixed in its actor: a float for every dimension or an array of shape
        [skill_dim]; ``None``: the authors' fine-tuning skill, 0.5 in every dimension
    :param prior_buffer: the data hand-off: the pre-training's replay buffer, or the file its ``save_replay_buffer``
        wrote, relabelled for the task (:func:`~sb3_semdice.finetune.prior_data.prior_replay_buffer`) and mixed into
        every batch as ``prior_data`` says
    :param prior_data: how the prior data is used (:class:`PriorData`; ``None``: its defaults)
    :param task: the URLB task whose reward relabels the prior data (default: ``env``'s id)
    :param reward_fn: relabel the prior data with ``reward_fn(observations, actions, next_observations)`` instead
    :param copy_actor: start from the pre-trained actor; ``False`` keeps the model's own fresh actor (the data
        hand-off without the actor's, with ``warm_start=False``)
    :param kwargs: further arguments of the algorithm (``learning_rate``, ``seed``, ``device``, ...);
        entries of ``policy_kwargs`` override the architecture read from SEMDICE, and the hand-off
        refuses those that make the networks differ
    :return: the initialised model: a :class:`WarmStartSAC` / :class:`WarmStartTD3` / :class:`WarmStartDDPG`
        with a warm start or prior data, whose saved zip the base class loads; an :class:`ExpansionSAC` with
        ``expansion``
    :raises TypeError: for a ``copy_critic`` that is no bool, or a ``warm_start`` that is no WarmStart, bool or None
    :raises ValueError: for an unknown algorithm, an ``env`` whose spaces differ from SEMDICE's, prior data settings
        without ``prior_buffer``, prior data with ``expansion``, or a warm start without the pre-trained actor
    """
    algo_class = resolve_algo(algo)
    _check_copy_critic(copy_critic)
    if not isinstance(warm_start, (WarmStart, bool, np.bool_, type(None))):
        raise TypeError(f"warm_start must be a WarmStart, True, False or None, not {warm_start!r}.")
    source = load_pretrained(pretrained, skill)
    _check_critic_to_copy(source, copy_critic)
    _check_env_spaces(env, source, algo_class.__name__)
    matching = finetune_kwargs(algo_class, source)
    policy_kwargs = {**matching.pop("policy_kwargs"), **kwargs.pop("policy_kwargs", {})}
    kwargs = {**matching, **kwargs, "policy_kwargs": policy_kwargs}
    check_data_hand_off(prior_buffer, prior_data, task, reward_fn, copy_actor, warm_start, expansion)
    if expansion is not None and expansion is not False:
        return _expansion_model(algo_class, env, source, expansion, warm_start, copy_critic, kwargs)
    if prior_buffer is not None:
        kwargs["prior_buffer"] = prior_replay_buffer(prior_buffer, env, task, reward_fn)
        kwargs["prior_data"] = prior_data
    if not warm_start:
        model = (
            algo_class(env=env, **kwargs) if prior_buffer is None else warm_start_class(algo_class)(env=env, **kwargs)
        )
    else:
        config = WarmStart() if warm_start is True else warm_start
        model = warm_start_class(algo_class)(env=env, pretrained=source, warm_start=config, **kwargs)
    if not copy_actor:
        return model
    return init_from_semdice(model, source, copy_critic=copy_critic)


def _expansion_model(
    algo_class: type[SAC] | type[TD3],
    env: GymEnv | str,
    source: PretrainedActor,
    expansion: bool | dict[str, Any],
    warm_start: WarmStart | bool | None,
    copy_critic: bool,
    kwargs: dict[str, Any],
) -> ExpansionSAC:
    """The :class:`ExpansionSAC` of :func:`make_finetune_model`'s ``expansion``, its combinations checked."""
    settings = {} if expansion is True else expansion
    if not isinstance(settings, dict):
        raise TypeError(f"expansion must be True, False, None or a dict of ExpansionSAC's settings, not {expansion!r}.")
    if not issubclass(algo_class, SAC):
        raise ValueError(f"Policy expansion is built on SAC, not {algo_class.__name__}: pass algo='sac'.")
    if isinstance(warm_start, WarmStart) or copy_critic:
        raise ValueError("Policy expansion replaces the warm start and copies no critic: drop warm_start/copy_critic.")
    known = {"learner", "policy_warmup", "inverse_temperature", "normalize_q"}
    unknown = sorted(set(settings) - known)
    if unknown:
        raise ValueError(f"Unknown expansion settings {unknown}: ExpansionSAC takes {', '.join(sorted(known))}.")
    policy_settings = {key: settings[key] for key in ("inverse_temperature", "normalize_q") if key in settings}
    model_settings = {key: settings[key] for key in ("learner", "policy_warmup") if key in settings}
    kwargs = {**kwargs, "policy_kwargs": {**kwargs["policy_kwargs"], **policy_settings}}
    return ExpansionSAC(env=env, pretrained=source, **model_settings, **kwargs)


def init_from_semdice(
    model: SAC | TD3, pretrained: Pretrained, copy_critic: bool = False, skill: float | np.ndarray | None = None
) -> SAC | TD3:
    """
    Initialise a SAC/TD3 model's actor from a pre-trained SEMDICE actor, in place; or from APT's, or CIC's with
    one skill fixed (``skill``), the same way.

    SAC gets SEMDICE's actor exactly (features extractor, latent network, mean and log-std heads);
    TD3's actor and actor target get its mean path. The critic and its target get the pre-trained critic's features
    extractor whatever ``copy_critic`` says, so that from pixels (a SEMDICE ``CnnPolicy`` to SAC's) the whole model
    starts from the pre-trained features. The weights are copied into the model's own
    modules, so the model's optimizers keep optimising them; their Adam moments for the copied
    weights are reset, since they belonged to other weights.

    :param model: a SAC or TD3 (or DDPG) model with SEMDICE's observation space, action space
        and actor architecture (:func:`make_finetune_model` builds one)
    :param pretrained: a SEMDICE, APT or CIC model, the path of its zip, or its actor
        (:func:`~sb3_semdice.finetune.pretrained.load_pretrained`)
    :param copy_critic: also copy the hidden layers of SEMDICE's Q networks into the model's
        (URLB's ``init_critic``). Their output layers stay fresh: SEMDICE's Q estimates
        mu(s) + gamma nu(s'), which says nothing of the task's return. The model keeps its own number of
        Q networks (SAC's and TD3's twin minimum guards their bootstrapped targets, which SEMDICE's Q has
        not): its head i gets SEMDICE's head ``i % n_critics``, so one SEMDICE head fills both. The critic
        target is synced. APT's critic is copied the same way; CIC's, which sees the skill, is not.
    :param skill: for a CIC model, the skill fixed in its actor (see :func:`make_finetune_model`)
    :return: the model
    :raises TypeError: for a ``copy_critic`` that is no bool
    :raises ValueError: when the spaces or the architectures differ, naming the difference and the fix, or for
        ``copy_critic`` from CIC
    """
    if not isinstance(model, (SAC, TD3)):
        raise ValueError(f"SEMDICE hands off to SAC or TD3 (or DDPG), not {type(model).__name__}.")
    _check_copy_critic(copy_critic)
    source = load_pretrained(pretrained, skill)
    _check_critic_to_copy(source, copy_critic)
    _check_compatible(model, source, copy_critic)
    if isinstance(model, SAC):
        model.actor.load_state_dict(source.actor.state_dict())
    else:
        _copy_mean_path(model, source)
    _forget_optimizer_state(model.actor.optimizer, model.actor)
    _copy_critic_features_extractor(model, source)
    if copy_critic:
        _copy_critic_hidden_layers(model, source)
        _forget_optimizer_state(model.critic.optimizer, model.critic)
    return model


def _copy_mean_path(model: TD3, source: PretrainedActor) -> None:
    """Copy the pre-trained latent network and mean head into TD3's actor, which applies tanh to their output as SAC
    does."""
    model.actor.features_extractor.load_state_dict(source.actor.features_extractor.state_dict())
    source_layers = _linear_layers(source.actor.latent_pi, source.actor.mu)
    for target, layer in zip(_linear_layers(model.actor.mu), source_layers, strict=True):
        target.load_state_dict(layer.state_dict())
    model.actor_target.load_state_dict(model.actor.state_dict())


def _copy_critic_features_extractor(model: SAC | TD3, source: PretrainedActor) -> None:
    """
    Start the critic (and its target) from the pre-trained critic's features extractor, as URLB's agents always
    start from the pre-trained encoder: a critic that learned its features anew from pixels would hold the
    fine-tuning back. A parameter-free extractor (state observations) has nothing to copy.
    """
    # CIC's critic sees the skill, and has no extractor to give; one shared with the actor holds the actor's copy.
    if (
        source.critic_features_extractor is not None
        and model.critic.features_extractor is not model.actor.features_extractor
    ):
        critic_extractor = cast(nn.Module, model.critic.features_extractor)
        critic_extractor.load_state_dict(source.critic_features_extractor.state_dict())
        _forget_optimizer_state(model.critic.optimizer, critic_extractor)
    cast(nn.Module, model.critic_target.features_extractor).load_state_dict(
        cast(nn.Module, model.critic.features_extractor).state_dict()
    )


def _copy_critic_hidden_layers(model: SAC | TD3, source: PretrainedActor) -> None:
    # The pre-trained Q head i (cyclically), in the layout of SB3's q_networks[i], with the model's own output layer.
    # SB3 types q_networks as plain modules; each is an nn.Sequential.
    for index, target_q in enumerate(cast(list[nn.Sequential], model.critic.q_networks)):
        state = dict(source.q_networks[index % len(source.q_networks)])
        state.update({f"{len(target_q) - 1}.{key}": value for key, value in target_q[-1].state_dict().items()})
        target_q.load_state_dict(state)
    model.critic_target.load_state_dict(model.critic.state_dict())


def _linear_layers(*modules: nn.Module) -> list[nn.Linear]:
    return [layer for module in modules for layer in module.modules() if isinstance(layer, nn.Linear)]


def _forget_optimizer_state(optimizer: th.optim.Optimizer, module: nn.Module) -> None:
    for parameter in module.parameters():
        optimizer.state.pop(parameter, None)


def _check_copy_critic(copy_critic: Any) -> None:
    if not isinstance(copy_critic, (bool, np.bool_)):
        raise TypeError(f"copy_critic must be True or False, not {copy_critic!r}.")


def _check_critic_to_copy(source: PretrainedActor, copy_critic: bool) -> None:
    """Refuse ``copy_critic`` from a model whose critic the hand-off cannot copy: CIC's, which sees the skill."""
    if copy_critic and not source.q_networks:
        raise ValueError(
            f"{source.method}'s critic sees the skill beside the observation, and the hand-off fixes the skill in the "
            "actor only: pass copy_critic=False."
        )


def _check_env_spaces(env: GymEnv | str, source: PretrainedActor, name: str) -> None:
    """Refuse an environment of another domain before a model is built for it, naming both spaces."""
    if isinstance(env, str):
        # Made for its spaces only: the algorithm makes its own from the id, as SB3 does.
        probe = gym.make(env)
        observation_space, action_space = probe.observation_space, probe.action_space
        probe.close()
    else:
        observation_space, action_space = env.observation_space, env.action_space
    # SB3 makes a channel-last image env channel-first (VecTransposeImage), as the pre-training did.
    problems = _space_problems(
        source, observation_space, action_space, f"the {name} model's environment", same=same_or_transposed
    )
    if problems:
        raise ValueError(
            f"Cannot fine-tune this {source.method} model on this environment:\n- " + "\n- ".join(problems)
        )


def _space_problems(
    source: PretrainedActor,
    observation_space: spaces.Space,
    action_space: spaces.Space,
    owner: str,
    same: Callable[[spaces.Space, spaces.Space], bool] = operator.eq,
) -> list[str]:
    """
    :param same: whether a space of the pre-trained model and the same kind of space of ``owner`` match
    :return: a message for each of the spaces that differs from the pre-trained model's, naming both
    """
    differences = space_differences(
        f"the pre-trained {source.method} model",
        (source.observation_space, source.action_space),
        owner,
        (observation_space, action_space),
        same=same,
    )
    fix = "Fine-tune on a task of the pre-training domain (e.g. urlb/walker-walk-v0 after urlb/walker-pretrain-v0)."
    return [f"{difference}. {fix}" for difference in differences]


def _check_compatible(model: SAC | TD3, source: PretrainedActor, copy_critic: bool) -> None:
    """Raise one ValueError listing every difference that would make the copy fail or be inexact."""
    # A warm-start class takes its algorithm's arguments: name SB3's algorithm.
    name = next(cls.__name__ for cls in type(model).__mro__ if cls.__module__.startswith("stable_baselines3."))
    method = source.method
    problems = _space_problems(source, model.observation_space, model.action_space, f"the {name} model")
    if isinstance(model, TD3) and source.use_sde:
        problems.append(
            f"{method}'s actor uses gSDE, whose clipped mean {name}'s actor cannot represent: "
            "fine-tune with SAC(use_sde=True)."
        )
    settings = _settings(model.policy, copy_critic)
    for key, expected in _settings(source.policy, copy_critic).items():
        got = settings.get(key, expected)
        if got != expected:
            # net_arch is compared as the layers it builds, but the fix is the pre-trained model's own argument.
            value = describe_setting(source.policy.net_arch if key == "net_arch" else expected)
            fix = f"{key}={value}" if key in _ALGORITHM_ARGUMENTS else f"policy_kwargs=dict({key}={value})"
            problems.append(
                f"{key} differs: {method}'s is {describe_setting(expected)}, "
                f"the {name} model's {describe_setting(got)}. "
                f"Pass {fix} to {name} (make_finetune_model reads it from the {method} model)."
            )
    if problems:
        raise ValueError(f"Cannot initialise the model from {method}:\n- " + "\n- ".join(problems))


def _settings(policy: SACPolicy | TD3Policy, copy_critic: bool) -> dict[str, Any]:
    """What the copied networks' shapes and outputs depend on, by the constructor argument that sets it."""
    actor_kwargs, critic_kwargs = policy.actor_kwargs, policy.critic_kwargs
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


def describe_setting(value: Any) -> str:
    """:return: a setting as users write it: a class by its name, anything else by its repr"""
    return value.__name__ if isinstance(value, type) else repr(value)
