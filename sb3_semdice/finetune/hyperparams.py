"""
sb3-semdice's hyperparameter files: the rl_zoo3-format yml files shipped in the package (the repository's
``hyperparams``), which entry of a file applies to an environment, and how the fine-tuning CLI turns an entry
into the algorithm's arguments. ``semdice-zoo`` and ``python -m sb3_semdice.finetune`` both find their
default file here.
"""

from __future__ import annotations

import inspect
import os
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np
import rl_zoo3.utils
import yaml
from gymnasium import spaces
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from sb3_semdice.common.validation import is_real

# The architecture is the pre-trained model's (finetune_kwargs), whatever a file says.
ARCHITECTURE_KEYS = ("policy", "policy_kwargs")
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
# Every entry that rl_zoo3's experiment manager takes out before the rest goes to the algorithm.
ZOO_KEYS = (*_ZOO_ONLY_KEYS, "n_timesteps", "monitor_kwargs", "env_kwargs", "noise_type", "noise_std")
_NOISE_CLASSES = {"normal": NormalActionNoise, "ornstein-uhlenbeck": OrnsteinUhlenbeckActionNoise}


def hyperparams_folder() -> Path:
    """:return: sb3-semdice's hyperparameter folder (the repository's ``hyperparams``, shipped in the package)."""
    return Path(__file__).resolve().parents[1] / "hyperparams"


def shipped_file(algo: str) -> Path:
    """
    :param algo: the algorithm's name in rl_zoo3 (``"semdice"``, ``"sac"``, ...)
    :return: the path of sb3-semdice's ``hyperparams/<algo>.yml``, which may not exist
    """
    return hyperparams_folder() / f"{algo}.yml"


def read_entries(path: Path) -> dict[str, Any]:
    """
    :param path: an rl_zoo3-format yml file
    :return: its entries, by environment id (or ``default``)
    :raises ValueError: naming the file, when it is no YAML mapping
    """
    try:
        entries = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as error:
        raise ValueError(f"{path} is not a YAML file: {error}") from None
    if not isinstance(entries, dict):
        raise ValueError(f"{path} holds a {type(entries).__name__}, not rl_zoo3's entries by environment id.")
    return entries


def check_entry(entries: dict[str, Any], key: str, path: Path) -> dict[str, Any]:
    """
    :param entries: the entries of an rl_zoo3-format file
    :param key: the entry that applies (:func:`entry_key`)
    :param path: the file, for the messages
    :return: the entry, checked: settings by name, with a positive whole ``n_timesteps`` if it has one
    :raises ValueError: naming the file and the entry
    """
    entry = entries[key]
    if not isinstance(entry, dict):
        raise ValueError(f"{path}'s {key!r} entry must map settings to values, not be {entry!r}.")
    if "n_timesteps" in entry:
        check_n_timesteps(entry["n_timesteps"], f"{path}'s {key!r} entry")
    return entry


def check_n_timesteps(value: Any, where: str) -> int:
    """
    :param value: an ``n_timesteps`` setting (rl_zoo3's files write ``1e5`` and ``!!float 1e5`` as well as ``100000``)
    :param where: where it was set, for the message
    :return: it as an int
    :raises ValueError: naming ``where``, unless it is a whole number > 0
    """
    if not is_real(value) or not 0 < value < float("inf") or value != int(value):
        raise ValueError(f"n_timesteps must be a whole number of env steps > 0, got {value!r} in {where}.")
    return int(value)


def parse_settings(arguments: list[str], flag: str) -> dict[str, Any]:
    """
    Read rl_zoo3's ``KEY:VALUE`` command-line settings as its ``StoreDict`` does: the value is Python, evaluated in
    rl_zoo3's own module (``learning_rate:1e-4``, ``train_freq:"(1, 'episode')"``, ``ent_coef:"'auto'"``).

    :param arguments: the ``KEY:VALUE`` strings
    :param flag: the flag they were given with, for the messages
    :return: the settings by name
    :raises ValueError: naming the flag, for an argument without ``KEY:`` or a value that is no Python expression
    """
    settings = {}
    for argument in arguments:
        key, colon, value = argument.partition(":")
        if not colon or not key:
            raise ValueError(f"{flag} takes KEY:VALUE settings, e.g. learning_rate:1e-4, not {argument!r}.")
        try:
            settings[key] = eval(value, vars(rl_zoo3.utils))
        except Exception as error:  # the user's expression may fail in any way
            raise ValueError(
                f"{flag} {argument}: the value is not a Python expression ({type(error).__name__}: {error}); "
                "quote a string twice, e.g. ent_coef:\"'auto'\"."
            ) from None
    return settings


def entry_key(entries: dict[str, Any], env_id: str) -> str | None:
    """
    :param entries: the entries of an rl_zoo3-format file
    :param env_id: the environment id, as the file names it
    :return: the key of the entry that applies, as rl_zoo3 chooses it: ``env_id``, else ``"default"``, else ``None``
    """
    return next((key for key in (env_id, "default") if key in entries), None)


def shipped_conf_file(algo: str, env_id: str) -> Path | None:
    """
    :param algo: the algorithm's name in rl_zoo3
    :param env_id: the environment id, as rl_zoo3 looks it up
    :return: sb3-semdice's ``hyperparams/<algo>.yml`` if it has an entry that applies to ``env_id``, else ``None``
    """
    path = shipped_file(algo)
    if not path.is_file() or entry_key(read_entries(path), env_id) is None:
        return None
    return path


def read_hyperparams(algo: str, env_id: str, conf_file: str | os.PathLike | None = None) -> tuple[dict[str, Any], str]:
    """
    :param algo: ``"sac"``, ``"td3"`` or ``"ddpg"``
    :param env_id: the environment id (a ``module:`` prefix, which names a module to import, is ignored)
    :param conf_file: an rl_zoo3-format yml file; default sb3-semdice's ``hyperparams/<algo>.yml``
    :return: the file's entry for ``env_id`` (else its ``default`` entry, else nothing), and where it came from
    :raises FileNotFoundError: when ``conf_file`` is given and missing
    :raises ValueError: naming the file, when it or its entry is malformed (:func:`check_entry`)
    """
    path = Path(conf_file) if conf_file is not None else shipped_file(algo)
    if not path.is_file():
        if conf_file is not None:
            raise FileNotFoundError(f"No hyperparameter file {path}: pass -conf with an rl_zoo3-format yml file.")
        return {}, f"no {path.name} here, so SB3's defaults"
    entries = read_entries(path)
    gym_id = env_id.split(":")[-1]
    key = entry_key(entries, gym_id)
    if key is None:
        return {}, f"{path.name} has no {gym_id!r} entry, so SB3's defaults"
    return dict(check_entry(entries, key, path)), f"{path.name}'s {key!r} entry"


def algorithm_kwargs(hyperparams: dict[str, Any], action_space: spaces.Space) -> dict[str, Any]:
    """
    :param hyperparams: an entry of an rl_zoo3-format file, without ``n_timesteps``
    :param action_space: the environment's action space (for ``noise_type`` / ``noise_std``)
    :return: the algorithm's keyword arguments: rl_zoo3's ``noise_type`` / ``noise_std`` made an action noise,
        a ``train_freq`` list a tuple; ``policy`` and ``policy_kwargs`` dropped, as the pre-trained model sets them
    :raises ValueError: for entries of rl_zoo3's experiment manager, an unknown noise type or a bad noise std
    """
    zoo_only = sorted(set(hyperparams) & set(_ZOO_ONLY_KEYS))
    if zoo_only:
        raise ValueError(
            f"{', '.join(zoo_only)} configure rl_zoo3's experiment manager, which this CLI does not run: "
            "fine-tune with `semdice-zoo train --pretrained ...`, or remove them."
        )
    kwargs = {
        key: value for key, value in hyperparams.items() if key not in (*ARCHITECTURE_KEYS, "noise_type", "noise_std")
    }
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    noise_type = hyperparams.get("noise_type")
    if noise_type is not None:
        if noise_type not in _NOISE_CLASSES:
            raise ValueError(f"noise_type must be one of {', '.join(_NOISE_CLASSES)}, not {noise_type!r}.")
        if not isinstance(action_space, spaces.Box):
            raise ValueError(f"noise_type adds noise to continuous actions, not to {action_space}'s.")
        noise_std = hyperparams.get("noise_std", 0.1)
        if not is_real(noise_std) or not 0 <= noise_std < float("inf"):
            raise ValueError(f"noise_std must be a finite number >= 0 (the noise's std), not {noise_std!r}.")
        n_actions = action_space.shape[-1]
        sigma = float(noise_std) * np.ones(n_actions)
        kwargs["action_noise"] = _NOISE_CLASSES[noise_type](np.zeros(n_actions), sigma)
    return kwargs


def check_algorithm_settings(algo_class: type, kwargs: dict[str, Any], overrides: Collection[str], source: str) -> None:
    """
    :param algo_class: the algorithm the settings go to
    :param kwargs: its keyword arguments (:func:`algorithm_kwargs`)
    :param overrides: the settings given on the command line (``-params``); the others came from ``source``
    :param source: where the others came from, e.g. ``"td3.yml's 'Pendulum-v1' entry"``
    :raises ValueError: naming each setting that is no argument of ``algo_class``, and where it was set
    """
    accepted = inspect.signature(algo_class).parameters
    unknown = [
        f"{key} (from {'-params/--hyperparams' if key in overrides else source})"
        for key in kwargs
        if key not in accepted
    ]
    if unknown:
        raise ValueError(
            f"{algo_class.__name__} has no argument {', '.join(unknown)}: remove it, or check its spelling against "
            f"{algo_class.__name__}'s documentation."
        )
