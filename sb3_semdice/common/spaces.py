"""One check, in one wording, that two things (a model, an environment, a replay buffer) have the same spaces."""

from __future__ import annotations

import operator
from collections.abc import Callable

from gymnasium import spaces
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.vec_env import VecTransposeImage

from sb3_semdice.common.errors import SpaceMismatchError

SpacePair = tuple[spaces.Space, spaces.Space]
SPACE_KINDS = ("observation", "action")


def space_differences(
    first: str,
    first_spaces: SpacePair,
    second: str,
    second_spaces: SpacePair,
    same: Callable[[spaces.Space, spaces.Space], bool] = operator.eq,
) -> list[str]:
    """
    The spaces in which two things differ, in the wording every check of the package uses.

    :param first: What holds ``first_spaces``, as the message names it (e.g. ``"this model"``).
    :param first_spaces: Its observation and action spaces.
    :param second: What holds ``second_spaces`` (e.g. ``"the replay buffer"``).
    :param second_spaces: Its observation and action spaces.
    :param same: Whether a space of ``first`` and the same kind of space of ``second`` match (default: equality).
    :return: One line per kind of space that differs, naming both spaces, e.g. ``"the observation spaces differ
        (this model has Box(...), the replay buffer has Box(...))"``; empty where none does.
    """
    return [
        f"the {kind} spaces differ ({first} has {mine}, {second} has {theirs})"
        for kind, mine, theirs in zip(SPACE_KINDS, first_spaces, second_spaces, strict=True)
        if not same(mine, theirs)
    ]


def check_same_spaces(
    first: str,
    first_spaces: SpacePair,
    second: str,
    second_spaces: SpacePair,
    refused: str,
    fix: str,
    same: Callable[[spaces.Space, spaces.Space], bool] = operator.eq,
) -> None:
    """
    Refuse two things whose spaces differ, naming each space that does (:func:`space_differences`).

    :param first: As in :func:`space_differences`.
    :param first_spaces: As in :func:`space_differences`.
    :param second: As in :func:`space_differences`.
    :param second_spaces: As in :func:`space_differences`.
    :param refused: What cannot be done, the message's start (e.g. ``"Cannot load the replay buffer in 'b.pkl'"``).
    :param fix: What to do instead, the message's end (a sentence).
    :param same: As in :func:`space_differences`.
    :raises sb3_semdice.common.errors.SpaceMismatchError: Where a space differs.
    """
    differences = space_differences(first, first_spaces, second, second_spaces, same)
    if differences:
        raise SpaceMismatchError(f"{refused}: {'; '.join(differences)}. {fix}")


def same_or_transposed(model_space: spaces.Space, env_space: spaces.Space) -> bool:
    """
    :return: Whether the spaces are equal, or the env's are the channel-last images of the model's channel-first ones:
        SB3 trains on channel-first images (VecTransposeImage), and its predict transposes a channel-last one.
    """
    if model_space == env_space:
        return True
    if not (isinstance(env_space, spaces.Box) and is_image_space(env_space)):
        return False
    return VecTransposeImage.transpose_space(env_space) == model_space
