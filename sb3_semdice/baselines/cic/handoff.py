"""The hand-off of CIC's actor, one skill folded into its first layer, to a plain SB3 SAC."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, cast

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from sb3_semdice.baselines.cic.policies import CICPolicy

if TYPE_CHECKING:
    from sb3_semdice.baselines.cic.cic import CIC

# The authors' fine-tuning skill, in every dimension.
FINETUNING_SKILL = 0.5


def sac_from_cic(cic: CIC, env: GymEnv | str, skill: float | np.ndarray = FINETUNING_SKILL, **kwargs: Any) -> SAC:
    """
    A plain SB3 ``SAC`` for a downstream task whose actor is CIC's actor with one skill fixed.

    For a fixed z the actor's first layer W [s; z] + b equals W_s s + (W_z z + b): the SAC's first layer gets W_s
    and the bias W_z z + b, and every other actor weight is copied, so its actions (the deterministic ones, and the
    mean and log-std of the stochastic ones) are CIC's under z for every observation. The critic starts fresh: CIC's
    values the intrinsic reward. The default skill is the authors' for fine-tuning, 0.5 in every dimension.

    :param cic: The pre-trained model.
    :param env: The downstream environment, with CIC's observation and action spaces.
    :param skill: The skill to fix: one float for every dimension, or an array of shape [skill_dim].
    :param kwargs: Further ``SAC`` arguments (``learning_rate``, ``seed``, ``device``, ...). The actor's
        architecture and ``use_sde`` are CIC's: neither they nor ``policy_kwargs`` may set them.
    :return: The SAC model.
    :raises ValueError: for a skill of another shape or not finite, settings that would change the actor, an actor
        the skill cannot be folded into, or an ``env`` whose spaces differ from CIC's
    """
    fixed_skill = _fixed_skill(skill, cic.skill_dim)
    actor_settings = _foldable_actor_settings(cic.policy)
    policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
    overrides = sorted((set(policy_kwargs) | set(kwargs)) & {*actor_settings, "use_sde"})
    if overrides:
        raise ValueError(f"{', '.join(overrides)} are CIC's: the hand-off copies its actor. Leave them out.")
    model = SAC("MlpPolicy", env, use_sde=cic.use_sde, policy_kwargs={**policy_kwargs, **actor_settings}, **kwargs)
    for kind, expected, got in (
        ("observation", cic.observation_space, model.observation_space),
        ("action", cic.action_space, model.action_space),
    ):
        if expected != got:
            raise ValueError(
                f"The {kind} spaces differ: CIC was pre-trained with {expected}, the SAC's environment has {got}. "
                "Fine-tune on a task of the pre-training domain."
            )
    model.actor.load_state_dict(_actor_state_under_skill(cic.actor, fixed_skill))
    return model


def sac_policy_from_cic(cic: CIC, skill: float | np.ndarray = FINETUNING_SKILL) -> SACPolicy:
    """
    A plain SB3 ``SACPolicy`` on the environment's observations whose actor is CIC's actor with one skill fixed, as
    :func:`sac_from_cic` folds it; its critic is fresh. This is the actor the fine-tuning hand-off
    (:func:`sb3_semdice.finetune.make_finetune_model`) copies from a CIC model.

    :param cic: The pre-trained model.
    :param skill: The skill to fix: one float for every dimension, or an array of shape [skill_dim].
    :return: The policy, on the CPU.
    :raises ValueError: for a skill of another shape or not finite, or an actor the skill cannot be folded into
    """
    fixed_skill = _fixed_skill(skill, cic.skill_dim)
    policy = SACPolicy(
        cic.observation_space,
        cast(spaces.Box, cic.action_space),
        cic.lr_schedule,
        use_sde=cic.use_sde,
        **_foldable_actor_settings(cic.policy),
    )
    policy.actor.load_state_dict(_actor_state_under_skill(cic.actor, fixed_skill))
    return policy


def _fixed_skill(skill: float | np.ndarray, skill_dim: int) -> np.ndarray:
    """:return: ``skill`` as an array of shape [skill_dim], a float repeated in every dimension"""
    fixed = np.asarray(skill, dtype=np.float32)
    if fixed.ndim == 0:
        fixed = np.full(skill_dim, fixed, dtype=np.float32)
    if fixed.shape != (skill_dim,) or not np.all(np.isfinite(fixed)):
        raise ValueError(f"skill must be a finite float or an array of shape ({skill_dim},), got {skill!r}.")
    return fixed


def _foldable_actor_settings(policy: CICPolicy) -> dict[str, Any]:
    """:return: The policy settings that give a SAC's actor CIC's architecture, once the skill is folded away."""
    if policy.features_extractor_class is not FlattenExtractor:
        raise ValueError(
            "The hand-off folds the skill into the actor's first linear layer, which needs SB3's FlattenExtractor "
            f"in front of it; CIC's policy has {policy.features_extractor_class.__name__}."
        )
    if not policy.actor_kwargs["net_arch"]:
        raise ValueError("The hand-off folds the skill into the actor's first hidden layer; CIC's actor has none.")
    return {
        "net_arch": policy.net_arch,
        "activation_fn": policy.activation_fn,
        **{key: policy.actor_kwargs[key] for key in ("log_std_init", "use_expln", "clip_mean")},
    }


@th.no_grad()
def _actor_state_under_skill(actor: Actor, skill: np.ndarray) -> dict[str, th.Tensor]:
    """:return: The state dict of ``actor`` with ``skill`` folded into its first layer's bias, for observations only"""
    first_layer = cast(nn.Linear, actor.latent_pi[0])
    observation_dim = first_layer.in_features - len(skill)
    state = actor.state_dict()
    state["latent_pi.0.weight"] = first_layer.weight[:, :observation_dim]
    skill_tensor = th.as_tensor(skill, device=first_layer.weight.device)
    state["latent_pi.0.bias"] = first_layer.bias + first_layer.weight[:, observation_dim:] @ skill_tensor
    return state
