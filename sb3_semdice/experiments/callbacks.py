"""Callbacks that the benchmarks pass to ``learn``."""

from __future__ import annotations

import numbers
from collections import defaultdict

from stable_baselines3.common.callbacks import BaseCallback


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
