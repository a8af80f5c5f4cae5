"""Callbacks that the benchmarks pass to ``learn``."""

from __future__ import annotations

import numbers
from collections import defaultdict
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import VecEnv


class TrainStats(BaseCallback):
    """
    Means of the ``train/*`` values (SEMDICE's and SAC's diagnostics) over the updates since the last
    ``pop``; read at each rollout start, right after the previous rollout's update recorded them.
    """

    def __init__(self) -> None:
        super().__init__()
        self.sums: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    def _on_rollout_start(self) -> None:
        for key, value in self.logger.name_to_value.items():
            if key.startswith("train/") and key != "train/n_updates" and isinstance(value, numbers.Real):
                self.sums[key] += float(value)
                self.counts[key] += 1

    def _on_step(self) -> bool:
        return True

    def pop(self) -> dict[str, float]:
        """:return: the mean of each ``train/*`` value since the last call, which starts the next means afresh"""
        means = {key: total / self.counts[key] for key, total in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means


def evaluate_from_fixed_starts(model: Any, eval_env: VecEnv, episodes: int, seed: int) -> float:
    """
    :return: the deterministic policy's mean return over ``episodes`` episodes from the start states of ``seed``:
        the same ones at every call, so that an unchanged policy scores the same and policies are compared on the
        same start states
    """
    eval_env.seed(seed)
    returns, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes, return_episode_rewards=True)
    return float(np.mean(returns))


class FixedStartsEvaluation(BaseCallback):
    """
    Evaluate the policy (:func:`evaluate_from_fixed_starts`) each time the model's step count reaches a multiple of
    ``every``. Counted in the model's steps rather than in calls of this callback, so that steps taken outside SB3's
    rollouts (a warm start's trial) keep the schedule.

    :param eval_env: the evaluation environment
    :param episodes: episodes per evaluation
    :param every: env steps between evaluations
    :param seed: the seed of the evaluations' start states
    """

    def __init__(self, eval_env: VecEnv, episodes: int, every: int, seed: int) -> None:
        super().__init__()
        self.eval_env, self.episodes, self.every, self.seed = eval_env, episodes, every, seed
        self.timesteps: list[int] = []
        self.returns: list[float] = []

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.every * (len(self.timesteps) + 1):
            self.timesteps.append(self.num_timesteps)
            self.returns.append(evaluate_from_fixed_starts(self.model, self.eval_env, self.episodes, self.seed))
        return True
