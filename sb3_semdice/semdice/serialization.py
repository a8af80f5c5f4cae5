"""Reading SEMDICE model zips: the checks that name what is wrong with a file, and models saved by earlier layouts."""

from __future__ import annotations

import io
import json
import os
import pickle
import zipfile
import zlib
from typing import Any

import torch as th
from stable_baselines3.common.save_util import json_to_data


def _saved_by(data: Any) -> str:
    """The algorithm an SB3 zip was saved by, read from its ``data``'s policy module (``stable_baselines3.sac.policies``: SAC)."""
    policy_class = data.get("policy_class") if isinstance(data, dict) else None
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    if module == "stable_baselines3.common.policies":
        return "PPO" if "clip_range" in data else "A2C"
    parts = module.split(".")
    if len(parts) >= 2 and parts[-1] == "policies":
        return "TD3 or DDPG" if parts[-2] == "td3" else parts[-2].upper()
    return f"an algorithm whose policy is defined in {module!r}" if module else "an unknown algorithm"


def check_model_file(path: str | os.PathLike) -> str:
    """
    Refuse, naming the file, a model zip that SB3 would fail to read with an error about something
    else: a missing, truncated or corrupted file, one without ``data`` or ``policy.pth``, or one
    saved by another algorithm.

    :param path: The path as given to ``load`` (SB3 adds ``.zip`` when it is missing).
    :return: The path of the file.
    """
    name = os.fspath(path)
    if not os.path.isfile(name) and os.path.isfile(f"{name}.zip"):
        name = f"{name}.zip"
    if not os.path.isfile(name):
        raise FileNotFoundError(f"No SEMDICE model at {name!r} (nor at {name + '.zip'!r}).")
    try:
        with zipfile.ZipFile(name) as archive:
            missing = [member for member in ("data", "policy.pth") if member not in archive.namelist()]
            if missing:
                raise ValueError(
                    f"{name} is not a whole SB3 model zip: it has no {' and no '.join(missing)}. It is truncated, "
                    "or SEMDICE.save did not write it."
                )
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, zlib.error, EOFError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{name} cannot be read as a model zip ({error}): it is truncated or corrupted. Save the model again."
        ) from error
    algorithm = _saved_by(data)
    if not algorithm.startswith("SEMDICE"):
        raise ValueError(
            f"{name} holds a model saved by {algorithm}, not SEMDICE: load it with that algorithm's load()."
        )
    return name


def with_saved_head_count(source: str | io.IOBase, custom_objects: dict[str, Any] | None) -> dict[str, Any] | None:
    """
    ``custom_objects`` plus the saved ``policy_kwargs`` with the number of Q heads that the saved weights hold, when
    those ``policy_kwargs`` do not name it: a model saved while two heads were the default (before one head was
    chosen) then loads with its two heads instead of failing on the weights' shapes.

    :param source: The model zip, a path or a seekable file object (left where it was).
    """
    if custom_objects is not None and "policy_kwargs" in custom_objects:
        return custom_objects
    start = source.tell() if isinstance(source, io.IOBase) else None
    try:
        with zipfile.ZipFile(source) as archive:
            policy_kwargs = json_to_data(archive.read("data").decode()).get("policy_kwargs") or {}
            state = th.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, KeyError, ValueError, RuntimeError, pickle.UnpicklingError, EOFError):
        return custom_objects  # SB3's load reports what is wrong with the file
    finally:
        if start is not None:
            source.seek(start)
    stacked = state.get("critic.layers.0.weight")
    n_critics = (
        stacked.shape[0]
        if stacked is not None
        else len({key.split(".")[1] for key in state if key.startswith("critic.qf")})
    )
    if "n_critics" in policy_kwargs or n_critics == 0:
        return custom_objects
    return {**(custom_objects or {}), "policy_kwargs": {**policy_kwargs, "n_critics": n_critics}}
