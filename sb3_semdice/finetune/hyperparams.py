"""
sb3-semdice's hyperparameter files: the rl_zoo3-format yml files shipped in the package (the repository's
``hyperparams``), which entry of a file applies to an environment, and how the fine-tuning CLI turns an entry
into the algorithm's arguments. ``semdice-zoo`` and ``python -m sb3_semdice.finetune`` both find their
default file here.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from gymnasium import spaces
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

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
    """
    return yaml.safe_load(path.read_text()) or {}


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
    return dict(entries[key]), f"{path.name}'s {key!r} entry"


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
        n_actions = action_space.shape[-1]
        sigma = float(hyperparams.get("noise_std", 0.1)) * np.ones(n_actions)
        kwargs["action_noise"] = _NOISE_CLASSES[noise_type](np.zeros(n_actions), sigma)
    return kwargs
