"""
How many episodes an evaluation needs: the per-episode returns of unchanged actors, and the episode count at which
repeated evaluations of one actor agree.

An evaluation's mean over ``n`` episodes has a standard error of ``std / sqrt(n)``. Two evaluations of one unchanged
actor agree within ``tolerance`` of its mean return about 84 % of the time when that standard error is
``tolerance / 2`` of the mean (their difference then has a standard deviation of ``tolerance / sqrt(2)``), so the
episodes needed are ``(2 * std / (tolerance * mean)) ** 2``. Each domain is measured on the actors a fine-tuning
study starts from: the pre-trained actor and SAC's untrained one, each deterministic, on each task.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_semdice import SEMDICE
from sb3_semdice.envs import TASKS, urlb_env_id
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET

DEFAULT_TOLERANCE = 0.1


def episodes_needed(returns: np.ndarray, tolerance: float = DEFAULT_TOLERANCE) -> int:
    """
    :param returns: one actor's per-episode returns (at least 2)
    :param tolerance: how far apart, relative to the mean return, two evaluations may be
    :return: the episodes per evaluation at which two evaluations agree within ``tolerance`` about 84 % of the time
    :raises ValueError: for fewer than 2 returns or a tolerance that is not positive
    """
    returns = np.asarray(returns, dtype=float)
    if returns.size < 2:
        raise ValueError(f"episodes_needed needs at least 2 returns, got {returns.size}.")
    if not tolerance > 0:
        raise ValueError(f"tolerance must be > 0, got {tolerance!r}.")
    mean = abs(float(returns.mean()))
    std = float(returns.std(ddof=1))
    if std == 0:
        return 1
    if mean == 0:
        raise ValueError("The mean return is 0, so no relative tolerance can be met: measure another actor.")
    # Rounded first, so that float noise in an exact count does not add an episode.
    return max(1, math.ceil(round((2 * std / (tolerance * mean)) ** 2, 9)))


def measure_actor(model: Any, domain: str, task: str, episodes: int, seed: int) -> dict[str, Any]:
    """
    :param model: an SB3 model whose deterministic ``predict`` is evaluated
    :return: the per-episode ``returns``, their ``mean`` and ``std``, and ``seconds_per_episode``
    """
    env = make_vec_env(urlb_env_id(domain, task), seed=seed + EVAL_SEED_OFFSET)
    start = time.perf_counter()
    returns, _ = evaluate_policy(model, env, n_eval_episodes=episodes, return_episode_rewards=True)
    seconds = time.perf_counter() - start
    env.close()
    values = np.asarray(returns, dtype=float)
    return {
        "returns": values.tolist(),
        "mean": float(values.mean()),
        "std": float(values.std(ddof=1)),
        "seconds_per_episode": seconds / episodes,
    }


def size_domain(
    domain: str, pretrained: Path | None, episodes: int, seed: int, net_width: int, tolerance: float
) -> dict[str, Any]:
    """
    Measure the deterministic pre-trained actor (when ``pretrained`` is given) and SAC's untrained actor on each of
    the domain's tasks.

    :return: per ``task/actor``: :func:`measure_actor`'s figures and ``episodes_needed``; and the domain's
        ``episodes_needed``, the largest of them
    """
    task_env = make_vec_env(urlb_env_id(domain, TASKS[domain][0]), seed=seed)
    actors: dict[str, Any] = {
        "untrained SAC": SAC("MlpPolicy", task_env, policy_kwargs={"net_arch": [net_width, net_width]}, seed=seed)
    }
    if pretrained is not None:
        actors["pre-trained"] = SEMDICE.load(pretrained, device="cpu")
    measured: dict[str, Any] = {}
    for task in TASKS[domain]:
        for name, model in actors.items():
            figures = measure_actor(model, domain, task, episodes, seed)
            figures["episodes_needed"] = episodes_needed(np.asarray(figures["returns"]), tolerance)
            measured[f"{task}/{name}"] = figures
    task_env.close()
    return {"actors": measured, "episodes_needed": max(entry["episodes_needed"] for entry in measured.values())}
