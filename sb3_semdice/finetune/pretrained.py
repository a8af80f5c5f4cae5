"""What fine-tuning starts from: the pre-trained SEMDICE model, and the algorithm (SAC, TD3 or DDPG) it is handed to."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

from stable_baselines3 import DDPG, SAC, TD3

from sb3_semdice.semdice import SEMDICE
from sb3_semdice.semdice.serialization import check_model_file

ALGOS: dict[str, type[SAC] | type[TD3]] = {"sac": SAC, "td3": TD3, "ddpg": DDPG}

# What to pass instead, added to the message of a refused pre-trained file.
PRETRAINED_ADVICE = "Fine-tune from the zip that SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."


@contextmanager
def _pretrained_advice() -> Iterator[None]:
    """Add what to pass instead to the message of a refused pre-trained file, which names the file."""
    try:
        yield
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{error} {PRETRAINED_ADVICE}") from None
    except ValueError as error:
        raise ValueError(f"{error} {PRETRAINED_ADVICE}") from None


def check_pretrained(path: str | os.PathLike) -> str:
    """
    :func:`~sb3_semdice.semdice.serialization.check_model_file` for the model that fine-tuning starts from,
    without loading it.

    :param path: the pre-trained SEMDICE zip (with or without the ``.zip`` suffix, as for ``SEMDICE.load``)
    :return: the path of the file
    :raises FileNotFoundError: when there is no such file
    :raises ValueError: when the file is not a whole model zip saved by SEMDICE
    """
    with _pretrained_advice():
        return check_model_file(path)


def load_semdice(pretrained: SEMDICE | str | os.PathLike) -> SEMDICE:
    """
    :param pretrained: a SEMDICE instance, or the path of a zip that ``SEMDICE.save`` wrote
        (with or without the ``.zip`` suffix)
    :return: the SEMDICE model; a zip's on the CPU, since the hand-off copies the weights to the model's device
    :raises TypeError: when ``pretrained`` is neither
    :raises FileNotFoundError: when there is no such zip
    :raises ValueError: when the zip is not a whole model zip saved by SEMDICE
    """
    if isinstance(pretrained, SEMDICE):
        return pretrained
    if not isinstance(pretrained, (str, os.PathLike)):
        raise TypeError(f"pretrained must be a SEMDICE model or the path of its zip, not {type(pretrained).__name__}.")
    # The file is checked before the load, which then reports an error of its own with its traceback. The hand-off
    # needs the networks only: a one-transition buffer saves allocating the pre-training one.
    return SEMDICE.load(check_pretrained(pretrained), device="cpu", custom_objects={"buffer_size": 1})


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
