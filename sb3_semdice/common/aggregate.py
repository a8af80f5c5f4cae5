"""
Aggregate scores over tasks and seeds as rliable does (Agarwal et al., NeurIPS 2021, "Deep Reinforcement
Learning at the Edge of the Statistical Precipice"): the interquartile mean with a stratified percentile
bootstrap 95 % interval.

``rliable`` itself is not a dependency: it is not on this project's offline package index, and it would
bring ``arch`` for one bootstrap. This module implements the same estimators (not its code):

* the IQM is ``rliable.metrics.aggregate_iqm``, i.e. ``scipy.stats.trim_mean(scores, 0.25)`` of the pooled
  scores: ``int(n / 4)`` scores are cut from each end (fewer when ``n`` is not a multiple of 4, as scipy
  does) and the rest averaged;
* the interval is rliable's default: resample the seeds (runs) of each task with replacement, the tasks
  themselves fixed, pool, take the statistic, and report the percentiles of its bootstrap distribution.

Scores are pooled as they are given: pass returns of comparable scale (dm-control returns all lie in [0, 1000]).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike

from sb3_semdice.common.validation import is_int

# rliable's trimming: a quarter of the scores at each end.
IQM_TRIM = 0.25
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def interquartile_mean(scores: ArrayLike, axis: int | None = None) -> np.ndarray | float:
    """
    :param scores: the scores, pooled over ``axis``
    :param axis: the axis to pool over (``None``: all the scores)
    :return: the mean of the scores left after cutting ``int(n / 4)`` from each end of the ``n`` sorted ones
        (``scipy.stats.trim_mean(scores, 0.25, axis)``), a float for ``axis=None``
    :raises ValueError: for no scores
    """
    values = np.asarray(scores, dtype=float)
    if axis is None:
        values, axis = values.ravel(), 0
    count = values.shape[axis]
    if count == 0:
        raise ValueError("interquartile_mean needs at least one score: pass a non-empty array.")
    cut = int(IQM_TRIM * count)
    middle = np.take(np.sort(values, axis=axis), np.arange(cut, count - cut), axis=axis)
    mean = middle.mean(axis=axis)
    return float(mean) if mean.ndim == 0 else mean


def stratified_resamples(scores_by_task: Sequence[ArrayLike], n_resamples: int, rng: np.random.Generator) -> np.ndarray:
    """
    Resample each task's seeds with replacement, keeping the tasks: task ``i``'s ``n_i`` seeds are replaced by
    ``n_i`` draws from its own seeds, so that a resample never mixes tasks.

    :param scores_by_task: per task, an array whose first axis is the seeds (further axes, e.g. evaluation
        steps, are carried along)
    :param n_resamples: how many resamples to draw
    :param rng: the random generator
    :return: shape ``(n_resamples, sum of n_i, ...)``: each resample's scores, task by task in the given order
    :raises ValueError: for no tasks, a task without seeds, or tasks whose further axes differ
    """
    tasks = [np.asarray(scores, dtype=float) for scores in scores_by_task]
    if not tasks or any(len(scores) == 0 for scores in tasks):
        raise ValueError("scores_by_task needs at least one task, each with at least one seed's scores.")
    if len({scores.shape[1:] for scores in tasks}) > 1:
        shapes = [scores.shape for scores in tasks]
        raise ValueError(f"every task's scores need the same shape after the seed axis, not {shapes}.")
    draws = [scores[rng.integers(len(scores), size=(n_resamples, len(scores)))] for scores in tasks]
    return np.concatenate(draws, axis=1)


def iqm_with_interval(
    scores_by_task: Sequence[ArrayLike],
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    confidence: float = CONFIDENCE,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[np.ndarray | float, np.ndarray | float, np.ndarray | float]:
    """
    The IQM of the scores pooled over tasks and seeds, with its stratified percentile bootstrap interval.

    :param scores_by_task: per task, an array whose first axis is the seeds; further axes (e.g. the
        evaluation steps of a curve) get an IQM and an interval each
    :param n_resamples: bootstrap resamples
    :param confidence: the interval's coverage, in (0, 1)
    :param seed: the bootstrap's random seed, fixed so that a report is reproducible
    :return: the IQM, and the interval's lower and upper ends
    :raises ValueError: for a bad ``n_resamples`` or ``confidence``, or scores that :func:`stratified_resamples` refuses
    """
    if not is_int(n_resamples) or n_resamples < 1:
        raise ValueError(f"n_resamples must be an int >= 1, not {n_resamples!r}.")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must lie strictly between 0 and 1 (0.95: a 95 % interval), not {confidence!r}.")
    resamples = stratified_resamples(scores_by_task, n_resamples, np.random.default_rng(seed))
    pooled = np.concatenate([np.asarray(scores, dtype=float) for scores in scores_by_task])
    point = interquartile_mean(pooled, axis=0)
    tail = 100 * (1 - confidence) / 2
    low, high = np.percentile(interquartile_mean(resamples, axis=1), [tail, 100 - tail], axis=0)
    return point, (float(low) if np.ndim(low) == 0 else low), (float(high) if np.ndim(high) == 0 else high)
