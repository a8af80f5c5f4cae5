"""
What fine-tuning starts from: the pre-trained model (SEMDICE's, or the APT or CIC baseline's) and the actor read from
it, and the algorithm (SAC, TD3 or DDPG) it is handed to.
"""

from __future__ import annotations

import json
import os
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.sac.policies import Actor, SACPolicy
from torch import nn

from sb3_semdice.baselines.apt import APT
from sb3_semdice.baselines.cic import CIC, FINETUNING_SKILL, sac_policy_from_cic
from sb3_semdice.semdice import SEMDICE
from sb3_semdice.semdice.serialization import check_model_file

ALGOS: dict[str, type[SAC] | type[TD3]] = {"sac": SAC, "td3": TD3, "ddpg": DDPG}

# What to pass instead, added to the message of a refused pre-trained file.
PRETRAINED_ADVICE = "Fine-tune from the zip that SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."
# The arguments that each baseline saves and the others do not: CIC's its own, APT's those it hands to its replay
# buffer. A zip with neither is SEMDICE's or refused (check_model_file).
_CIC_ARGUMENTS = ("skill_dim", "skill_update_freq", "temperature")
_APT_BUFFER_ARGUMENTS = ("knn_k", "reward_offset")


@dataclass(frozen=True)
class PretrainedActor:
    """
    The pre-trained actor that fine-tuning starts from, as :func:`load_pretrained` reads it from a SEMDICE, APT or
    CIC model: an SB3 SAC actor on the task's observations, whichever method pre-trained it, with what the hand-off
    copies beside it. The hand-off, the warm start and policy expansion all take one in place of the model, so that
    they see the same actor.

    :param method: the method that pre-trained it, as messages name it: ``"SEMDICE"``, ``"APT"`` or ``"CIC"``
    :param policy: the policy that holds the actor and the settings it was built with: SEMDICE's or APT's own; for
        CIC, a SAC policy whose actor is CIC's with the fine-tuning skill fixed
        (:func:`~sb3_semdice.baselines.cic.sac_policy_from_cic`)
    :param observation_space: the observation space it was pre-trained on
    :param action_space: the action space it was pre-trained on
    :param use_sde: whether its actor uses gSDE
    :param critic_features_extractor: the features extractor of the pre-trained critic, for ``copy_critic``
    :param q_networks: the state dict of each pre-trained Q head, in the layout of SB3's ``critic.q_networks[i]``, for
        ``copy_critic``; none for CIC, whose critic sees the skill
    """

    method: str
    policy: SACPolicy
    observation_space: spaces.Space
    action_space: spaces.Space
    use_sde: bool
    critic_features_extractor: nn.Module | None
    q_networks: tuple[dict[str, th.Tensor], ...]

    @property
    def actor(self) -> Actor:
        """The pre-trained actor."""
        return self.policy.actor


# The models that fine-tuning starts from, and what the hand-off takes as one: a model, the actor read from one, or
# the path of its zip.
PretrainedModel = SEMDICE | APT | CIC
Pretrained = PretrainedModel | PretrainedActor | str | os.PathLike


@contextmanager
def _pretrained_advice() -> Iterator[None]:
    """Add what to pass instead to the message of a refused pre-trained file, which names the file."""
    try:
        yield
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{error} {PRETRAINED_ADVICE}") from None
    except ValueError as error:
        raise ValueError(f"{error} {PRETRAINED_ADVICE}") from None


def _zip_name(path: str | os.PathLike) -> str:
    """:return: the file of ``path``, to which SB3's ``load`` adds ``.zip`` when it is missing"""
    name = os.fspath(path)
    return f"{name}.zip" if not os.path.isfile(name) and os.path.isfile(f"{name}.zip") else name


def _baseline_saved_in(name: str) -> type[APT] | type[CIC] | None:
    """
    :return: the baseline that saved the model zip ``name``, read from the arguments it saved; ``None`` for any
        other file, or one that cannot be read, which :func:`check_model_file` then accepts or names
    """
    try:
        with zipfile.ZipFile(name) as archive:
            if "policy.pth" not in archive.namelist():
                return None
            data = json.loads(archive.read("data"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile, zlib.error, EOFError):
        return None
    if not isinstance(data, dict):
        return None
    if all(argument in data for argument in _CIC_ARGUMENTS):
        return CIC
    buffer_arguments = data.get("replay_buffer_kwargs")
    if isinstance(buffer_arguments, dict) and all(argument in buffer_arguments for argument in _APT_BUFFER_ARGUMENTS):
        return APT
    return None


def _pretrained_file(path: str | os.PathLike) -> tuple[str, type[PretrainedModel]]:
    """:return: the file of ``path`` and the class of the model it holds (see :func:`check_pretrained`)"""
    with _pretrained_advice():
        baseline = _baseline_saved_in(_zip_name(path))
        if baseline is not None:
            return _zip_name(path), baseline
        return check_model_file(path), SEMDICE


def check_pretrained(path: str | os.PathLike) -> str:
    """
    Refuse, without loading it, a file that fine-tuning cannot start from: :func:`check_model_file`'s checks, which
    a zip saved by the APT or CIC baseline passes too.

    :param path: the pre-trained model's zip (with or without the ``.zip`` suffix, as for ``SEMDICE.load``)
    :return: the path of the file
    :raises FileNotFoundError: when there is no such file
    :raises ValueError: when the file is not a whole model zip saved by SEMDICE, APT or CIC
    """
    return _pretrained_file(path)[0]


def load_pretrained(pretrained: Pretrained, skill: float | np.ndarray | None = None) -> PretrainedActor:
    """
    The one reader of what fine-tuning starts from: it decides what a zip holds, loads it, and reads its actor.

    :param pretrained: a SEMDICE, APT or CIC model, the path of a zip that one's ``save`` wrote (with or without the
        ``.zip`` suffix), or a :class:`PretrainedActor` already read, which is returned as it is
    :param skill: for a CIC model, the skill fixed in its actor: one float for every dimension, or an array of shape
        [skill_dim]; ``None`` for the authors' fine-tuning skill, 0.5 in every dimension. Other models have no skill.
    :return: the actor; a zip's on the CPU, since the hand-off copies the weights to the model's device
    :raises TypeError: when ``pretrained`` is none of these
    :raises FileNotFoundError: when there is no such zip
    :raises ValueError: when the zip is not a whole model zip saved by SEMDICE, APT or CIC, or for a ``skill`` of a
        model without skills, or one of another shape
    """
    if isinstance(pretrained, PretrainedActor):
        if skill is not None:
            raise ValueError(f"This {pretrained.method} actor was read already: pass skill= where it is read.")
        return pretrained
    if isinstance(pretrained, (SEMDICE, APT, CIC)):
        model: PretrainedModel = pretrained
    elif isinstance(pretrained, (str, os.PathLike)):
        name, model_class = _pretrained_file(pretrained)
        # The hand-off needs the networks only: a one-transition buffer saves allocating the pre-training one.
        model = model_class.load(name, device="cpu", custom_objects={"buffer_size": 1})
    else:
        raise TypeError(
            "pretrained must be a SEMDICE model or the path of its zip, or an APT or CIC one, "
            f"not {type(pretrained).__name__}."
        )
    return _actor_of(model, skill)


def _actor_of(model: PretrainedModel, skill: float | np.ndarray | None) -> PretrainedActor:
    """:return: the actor of a pre-trained model (see :func:`load_pretrained`)"""
    if isinstance(model, CIC):
        policy = sac_policy_from_cic(model, FINETUNING_SKILL if skill is None else skill)
        return PretrainedActor("CIC", policy, model.observation_space, model.action_space, model.use_sde, None, ())
    method = "SEMDICE" if isinstance(model, SEMDICE) else "APT"
    if skill is not None:
        raise ValueError(f"skill= fixes the skill of a CIC model's actor; {method} models have no skills.")
    # SEMDICE's Q heads are one ensemble, whose layers stack every head's weights; APT's are SB3's, one module each.
    if isinstance(model, SEMDICE):
        q_networks = tuple(model.critic.q_network_state_dict(index) for index in range(model.critic.n_critics))
    else:
        q_networks = tuple(q_network.state_dict() for q_network in model.critic.q_networks)
    return PretrainedActor(
        method,
        model.policy,
        model.observation_space,
        model.action_space,
        model.use_sde,
        model.critic.features_extractor,
        q_networks,
    )


def load_semdice(pretrained: SEMDICE | str | os.PathLike) -> SEMDICE:
    """
    :param pretrained: a SEMDICE instance, or the path of a zip that ``SEMDICE.save`` wrote
        (with or without the ``.zip`` suffix)
    :return: the SEMDICE model; a zip's on the CPU
    :raises TypeError: when ``pretrained`` is neither
    :raises FileNotFoundError: when there is no such zip
    :raises ValueError: when the zip is not a whole model zip saved by SEMDICE
    """
    if isinstance(pretrained, SEMDICE):
        return pretrained
    if not isinstance(pretrained, (str, os.PathLike)):
        raise TypeError(f"pretrained must be a SEMDICE model or the path of its zip, not {type(pretrained).__name__}.")
    with _pretrained_advice():
        name = check_model_file(pretrained)
    return SEMDICE.load(name, device="cpu", custom_objects={"buffer_size": 1})


def resolve_algo(algo: str | type[SAC] | type[TD3]) -> type[SAC] | type[TD3]:
    """
    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or one of those classes (or a subclass)
    :return: the algorithm class
    :raises ValueError: for any other algorithm or value
    """
    if isinstance(algo, str):
        if algo.lower() not in ALGOS:
            raise ValueError(f"Unknown algorithm {algo!r}: SEMDICE hands off to one of {', '.join(ALGOS)}.")
        return ALGOS[algo.lower()]
    if not isinstance(algo, type) or not issubclass(algo, (SAC, TD3)):
        name = algo.__name__ if isinstance(algo, type) else repr(algo)
        raise ValueError(
            f"SEMDICE hands off to SAC or TD3 (or a subclass), not {name}: pass algo='sac', 'td3', 'ddpg' or the class."
        )
    return algo
