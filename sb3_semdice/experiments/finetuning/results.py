"""
The fine-tuning study (:mod:`sb3_semdice.experiments.finetuning.config`) run end to end, and its results.

Each block reports per task the mean ± std over seeds of the final return and of its expert-normalised score (the
return over URLB's expert return, :mod:`sb3_semdice.experiments.expert_scores`). Per arm it aggregates over tasks x
seeds with rliable (Agarwal et al., NeurIPS 2021, "Deep Reinforcement Learning at the Edge of the Statistical
Precipice"), each aggregate with a stratified bootstrap 95 % interval (``BOOTSTRAP``): the interquartile mean (IQM)
of the final returns and of each evaluation along the curve; on the expert-normalised final scores the IQM (pooled
and per domain), the optimality gap (how far the scores fall short of the expert's, 1.0) and the performance profile.
It also reports the area under the curve normalised by the step-0 return (:func:`normalised_area`) and the
probability that the default arm improves on each other arm (:func:`improvement_probability`). The default arm's
goals are checked on the main block (:func:`check_goals`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from rliable import library as rly
from rliable import metrics

from sb3_semdice.envs import urlb_env_id
from sb3_semdice.evaluation import buffer_state_entropy
from sb3_semdice.experiments.expert_scores import expert_normalized
from sb3_semdice.experiments.finetuning.config import (
    DATA_ARMS,
    DEFAULT_ARM,
    SCRATCH,
    WARM,
    FinetuneStudyConfig,
    arm_method,
    grid_runs,
    model_name,
    pretrain_key,
    pretrained_buffer_path,
    pretrained_path,
    recorded_warm_start,
    run_key,
    study_blocks,
)
from sb3_semdice.experiments.finetuning.runs import adopt_pretrained, cache_folder, run_settings, run_study
from sb3_semdice.experiments.grid import relative_to, save_json
from sb3_semdice.finetune import load_prior_buffer


@dataclass(frozen=True)
class Bootstrap:
    """
    rliable's stratified bootstrap: each task's seeds resampled with replacement, the tasks kept.

    :param resamples: bootstrap resamples
    :param confidence: the intervals' coverage, in (0, 1)
    :param seed: the seed of numpy's global generator, from which rliable draws the resamples
    """

    resamples: int = 2000
    confidence: float = 0.95
    seed: int = 0


BOOTSTRAP = Bootstrap()
# The optimality gap's threshold: the expert's normalised score.
EXPERT_SCORE = 1.0
# Thresholds of a performance profile, from 0 to the block's highest score.
PROFILE_THRESHOLDS = 101
# The default arm's goals: its final return reaches both its step-0 return and scratch's on this fraction of the
# tasks (9 of 12) ...
PAYS_FRACTION = 0.75
# ... and its IQM is this many times scratch's, and on this domain no worse than the warm start's.
WORTH_IT_FACTOR = 2.0
WORTH_IT_DOMAIN = "walker"
# URLB's rewards lie in [0, 1] per step: a step-0 return below one step's full reward is no scale to divide by.
MIN_STEP0_RETURN = 1.0


def run_finetune_study(config: FinetuneStudyConfig, root: Path) -> dict[str, Any]:
    """
    Run the study (or its missing runs) and summarise it.

    :param root: the folder that the results record ``pretrained_dir`` relative to (the repository)
    :return: the results: the ``config`` (the run settings, ``pretrained_dir``, the blocks, the device and the
        bootstrap's settings), each arm's ``warm_starts``, ``seconds_per_1k_steps``, ``pretrain_seconds``, the
        ``blocks``' summaries (:func:`summarise_block`; the main one also names the ``default_arm``), the main
        block's goal ``checks``, the ``coverage`` of the data arms' buffers (:func:`buffer_coverage`) and every one
        of the ``runs``
    """
    # Nothing here renders; dm-control reads MUJOCO_GL when the first environment is made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    blocks = study_blocks(config)
    grid = grid_runs(blocks)
    pretrained = sorted({(domain, seed, method) for domain, _, arm, seed in grid if (method := arm_method(arm))})
    settings = run_settings(config, pretrained)
    folder = cache_folder(config, settings)
    folder.mkdir(parents=True, exist_ok=True)
    save_json(folder / "settings.json", settings)
    if config.pretrained_dir is not None:
        adopt_pretrained(config, folder, pretrained)

    cache = run_study(config, grid, folder)
    if config.pretrained_dir is not None:
        settings["pretrained_dir"] = relative_to(config.pretrained_dir, root)
    runs = [cache[run_key(*run)] for run in grid]
    pretrain_keys = [pretrain_key(*model) for model in pretrained]
    pretrain_seconds = {key: cache[key]["seconds"] for key in pretrain_keys if key in cache}
    summaries = {name: summarise_block(cache, block, BOOTSTRAP) for name, block in blocks.items()}
    summaries["main"] = {"default_arm": DEFAULT_ARM, **summaries["main"]}
    selection = {name: {key: summary[key] for key in ("arms", "tasks", "seeds")} for name, summary in summaries.items()}
    return {
        "config": {**settings, "blocks": selection, "device": config.device, "bootstrap": asdict(BOOTSTRAP)},
        "warm_starts": {
            arm: recorded_warm_start(arm, config.warm_start) for arm in dict.fromkeys(a for _, _, a, _ in grid)
        },
        "seconds_per_1k_steps": seconds_per_1k_steps(config, pretrain_seconds, runs),
        "pretrain_seconds": pretrain_seconds,
        "blocks": summaries,
        "checks": check_goals(summaries["main"]),
        "coverage": buffer_coverage(folder, grid),
        "runs": runs,
    }


def buffer_coverage(folder: Path, grid: list[tuple[str, str, str, int]]) -> dict[str, float]:
    """
    The coverage of every pre-training buffer that a data arm of the grid fine-tunes with: the state entropy of its
    states (:func:`~sb3_semdice.evaluation.buffer_state_entropy`, the URLB benchmark's estimator and units).

    :param folder: the study's cache folder, holding the pre-trained models and their buffers
    :return: the entropy of each buffer, by :func:`~sb3_semdice.experiments.finetuning.config.model_name`
    """
    models = sorted({(domain, seed, DATA_ARMS[arm].method) for domain, _, arm, seed in grid if arm in DATA_ARMS})
    coverage = {}
    for domain, seed, method in models:
        buffer = load_prior_buffer(pretrained_buffer_path(pretrained_path(folder, domain, seed, method)))
        coverage[model_name(domain, seed, method)] = buffer_state_entropy(buffer, urlb_env_id(domain, "pretrain"))
    return coverage


def block_curves(cache: dict[str, Any], block: dict[str, Any], arm: str) -> list[np.ndarray]:
    """:return: per task of the block, the arm's evaluation returns, shape (seeds, evaluations)"""
    return [
        np.array([cache[run_key(domain, task, arm, seed)]["returns"] for seed in block["seeds"]])
        for domain, task in block["tasks"]
    ]


def normalised_area(curves: list[np.ndarray]) -> float | None:
    """
    :param curves: per task, the evaluation returns of each seed, shape (seeds, evaluations)
    :return: the mean over tasks, seeds and the evaluations after step 0 of the return divided by the step-0 return:
        the area under the normalised curve, which a forgetting dip lowers and a gain raises. It compares arms that
        start from the same actor (the step-0 returns are then equal), as the ablations and the warm-start tuning do.
        Runs whose step-0 return is below ``MIN_STEP0_RETURN`` are left out (an untrained jaco arm scores 0 or a
        fraction of one step's reward, and a ratio to that says nothing); ``None`` when none is left
    """
    started = [returns[returns[:, 0] >= MIN_STEP0_RETURN] for returns in curves]
    ratios = np.concatenate([(returns[:, 1:] / returns[:, :1]).ravel() for returns in started])
    return float(ratios.mean()) if ratios.size else None


@contextmanager
def seeded_global_rng(seed: int) -> Iterator[None]:
    """
    Seed numpy's global generator for the block, and restore its state after: rliable draws its resamples from it
    (its ``random_state`` argument does not reach the draws), and nothing else should change with the report.
    """
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def interval_estimate(
    scores: np.ndarray | list[np.ndarray], statistic: Callable[..., np.ndarray], bootstrap: Bootstrap = BOOTSTRAP
) -> tuple[np.ndarray, np.ndarray]:
    """
    rliable's ``get_interval_estimates`` for one arm's scores, with the bootstrap's settings and seed.

    :param scores: shape (seeds, tasks, ...); or a list of such arrays (e.g. two arms'), each resampled independently
    :param statistic: maps the scores (each array of the list, in order) to a 1-D array of aggregates
    :return: the aggregates, and their intervals: shape (2, aggregates), the lower ends first
    """
    with seeded_global_rng(bootstrap.seed):
        points, intervals = rly.get_interval_estimates(
            {"scores": scores}, statistic, reps=bootstrap.resamples, confidence_interval_size=bootstrap.confidence
        )
    return np.asarray(points["scores"]), np.asarray(intervals["scores"])


def iqm(scores: np.ndarray) -> np.ndarray:
    """:return: rliable's IQM of the scores (seeds, tasks), as the 1-D array that its bootstrap takes"""
    return np.array([metrics.aggregate_iqm(scores)])


def iqm_and_optimality_gap(scores: np.ndarray) -> np.ndarray:
    """:return: rliable's IQM and optimality gap (below the expert's score, ``EXPERT_SCORE``) of the scores"""
    return np.array([metrics.aggregate_iqm(scores), metrics.aggregate_optimality_gap(scores, EXPERT_SCORE)])


def iqm_per_evaluation(curves: np.ndarray) -> np.ndarray:
    """:return: rliable's IQM of each evaluation of the curves (seeds, tasks, evaluations)"""
    return np.array([metrics.aggregate_iqm(curves[..., index]) for index in range(curves.shape[-1])])


def estimate(value: float, interval: np.ndarray) -> dict[str, Any]:
    """:return: an aggregate as the results hold it: its ``value`` and its interval ``ci`` (low, high)"""
    return {"value": float(value), "ci": [float(interval[0]), float(interval[1])]}


def improvement_probability(
    scores_x: np.ndarray, scores_y: np.ndarray, bootstrap: Bootstrap = BOOTSTRAP
) -> dict[str, Any]:
    """
    rliable's probability of improvement of arm X over arm Y: the probability that a run of X scores above a run of Y
    on the same task (the Mann-Whitney U statistic over their pairs of seeds), averaged over the tasks.

    :param scores_x: X's scores, shape (seeds, tasks)
    :param scores_y: Y's scores on the same tasks, shape (seeds, tasks); its seeds may be other ones
    :param bootstrap: the interval's bootstrap, which resamples each arm's seeds independently
    :return: the probability as an :func:`estimate` (0.5: neither arm is better)
    """

    def probability(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.array([metrics.probability_of_improvement(x, y)])

    (value,), interval = interval_estimate([scores_x, scores_y], probability, bootstrap)
    return estimate(value, interval[:, 0])


def performance_profiles(scores: dict[str, np.ndarray], bootstrap: Bootstrap = BOOTSTRAP) -> dict[str, Any]:
    """
    rliable's performance profiles (score distributions): per arm, the fraction of its runs, over tasks x seeds,
    whose score exceeds each threshold, with its interval.

    :param scores: per arm, its scores, shape (seeds, tasks)
    :return: the ``thresholds`` (from 0 to the highest score) and, per arm, the profile's ``fraction`` and its
        interval ``low`` and ``high``, one of each per threshold
    """
    highest = max(float(arm_scores.max()) for arm_scores in scores.values())
    thresholds = np.linspace(0.0, highest if highest > 0 else EXPERT_SCORE, PROFILE_THRESHOLDS)
    profiles = {}
    for arm, arm_scores in scores.items():
        # One arm at a time, so that an arm's interval does not depend on the arms drawn before it.
        with seeded_global_rng(bootstrap.seed):
            fractions, intervals = rly.create_performance_profile(
                {arm: arm_scores}, thresholds, reps=bootstrap.resamples, confidence_interval_size=bootstrap.confidence
            )
        low, high = intervals[arm]
        profiles[arm] = {"fraction": fractions[arm].tolist(), "low": low.tolist(), "high": high.tolist()}
    return {"thresholds": thresholds.tolist(), "arms": profiles}


def arm_aggregate(
    curves: np.ndarray,
    normalized_curves: np.ndarray,
    domains: list[str],
    timesteps: list[int],
    bootstrap: Bootstrap = BOOTSTRAP,
) -> dict[str, Any]:
    """
    :param curves: the arm's evaluation returns, shape (seeds, tasks, evaluations)
    :param normalized_curves: the same, expert-normalised; the last evaluation's are the arm's final scores
    :param domains: each task's domain
    :param timesteps: the steps of the evaluations
    :return: ``final``: the IQM of the final returns; ``expert_normalized``: the IQM and the optimality gap of the
        scores, and the IQM of each domain's; ``normalised_area`` (:func:`normalised_area`); ``curve``: the IQM of
        each evaluation's returns with its interval, and ``normalized_curve`` the same of the expert-normalised
        scores (the units of the tables: raw returns pool tasks of different scales); every aggregate over tasks x
        seeds, as an :func:`estimate`
    """
    scores = normalized_curves[..., -1]
    (final,), final_interval = interval_estimate(curves[..., -1], iqm, bootstrap)
    (score_iqm, gap), score_intervals = interval_estimate(scores, iqm_and_optimality_gap, bootstrap)
    per_domain = {}
    for domain in dict.fromkeys(domains):
        columns = [index for index, name in enumerate(domains) if name == domain]
        (value,), interval = interval_estimate(scores[:, columns], iqm, bootstrap)
        per_domain[domain] = {"iqm": estimate(value, interval[:, 0])}
    curve, (low, high) = interval_estimate(curves, iqm_per_evaluation, bootstrap)
    scored, (scored_low, scored_high) = interval_estimate(normalized_curves, iqm_per_evaluation, bootstrap)
    return {
        "final": {"iqm": estimate(final, final_interval[:, 0])},
        "expert_normalized": {
            "iqm": estimate(score_iqm, score_intervals[:, 0]),
            "optimality_gap": estimate(gap, score_intervals[:, 1]),
            "domains": per_domain,
        },
        "normalised_area": normalised_area(list(np.moveaxis(curves, 1, 0))),
        "curve": {"timesteps": timesteps, "iqm": curve.tolist(), "low": low.tolist(), "high": high.tolist()},
        "normalized_curve": {
            "timesteps": timesteps,
            "iqm": scored.tolist(),
            "low": scored_low.tolist(),
            "high": scored_high.tolist(),
        },
    }


def task_summary(returns: np.ndarray, scores: np.ndarray) -> dict[str, Any]:
    """
    :param returns: one arm's evaluation returns on one task, shape (seeds, evaluations)
    :param scores: the same returns expert-normalised
    :return: the mean and std over seeds (ddof 0) of the final return, of its ``expert_normalized`` score and of the
        return before fine-tuning (``initial``), the ``n_seeds`` and the mean ``curve``
    """
    return {
        "mean": float(returns[:, -1].mean()),
        "std": float(returns[:, -1].std()),
        "n_seeds": len(returns),
        "expert_normalized": {"mean": float(scores[:, -1].mean()), "std": float(scores[:, -1].std())},
        "initial": {"mean": float(returns[:, 0].mean()), "std": float(returns[:, 0].std())},
        "curve": returns.mean(axis=0).tolist(),
    }


def summarise_block(cache: dict[str, Any], block: dict[str, Any], bootstrap: Bootstrap = BOOTSTRAP) -> dict[str, Any]:
    """
    :param cache: the finished runs, by :func:`~sb3_semdice.experiments.finetuning.config.run_key`
    :param block: the block's ``arms``, ``tasks`` ((domain, task) pairs) and ``seeds``
    :param bootstrap: the settings of every interval
    :return: the block's arms, tasks and seeds; ``per_task``: per task and arm its :func:`task_summary`;
        ``aggregate``: per arm its :func:`arm_aggregate`; ``profile``: the arms' :func:`performance_profiles` of the
        expert-normalised final scores; ``improvement``: the probability that ``DEFAULT_ARM`` improves on each other
        arm of the block (:func:`improvement_probability`; none without ``DEFAULT_ARM``)
    """
    domains = [domain for domain, _ in block["tasks"]]
    curves = {arm: np.stack(block_curves(cache, block, arm), axis=1) for arm in block["arms"]}
    normalized = {
        arm: np.stack(
            [
                expert_normalized(domain, task, arm_curves[:, index])
                for index, (domain, task) in enumerate(block["tasks"])
            ],
            axis=1,
        )
        for arm, arm_curves in curves.items()
    }
    per_task = [
        {
            "domain": domain,
            "task": task,
            **{arm: task_summary(curves[arm][:, index], normalized[arm][:, index]) for arm in block["arms"]},
        }
        for index, (domain, task) in enumerate(block["tasks"])
    ]
    first_domain, first_task = block["tasks"][0]
    timesteps = cache[run_key(first_domain, first_task, block["arms"][0], block["seeds"][0])]["timesteps"]
    scores = {arm: arm_scores[..., -1] for arm, arm_scores in normalized.items()}
    improvement = [
        {"arm": DEFAULT_ARM, "over": arm, **improvement_probability(scores[DEFAULT_ARM], scores[arm], bootstrap)}
        for arm in block["arms"]
        if DEFAULT_ARM in scores and arm != DEFAULT_ARM
    ]
    return {
        "arms": block["arms"],
        "tasks": [f"{domain}/{task}" for domain, task in block["tasks"]],
        "seeds": block["seeds"],
        "per_task": per_task,
        "aggregate": {
            arm: arm_aggregate(curves[arm], normalized[arm], domains, timesteps, bootstrap) for arm in block["arms"]
        },
        "profile": performance_profiles(scores, bootstrap),
        "improvement": improvement,
    }


def not_checked(arms: list[str], needed: list[str]) -> dict[str, Any] | None:
    """:return: a check that needs arms which did not run, saying which; ``None`` when they all ran"""
    missing = [arm for arm in needed if arm not in arms]
    if not missing:
        return None
    return {"met": None, "not_checked": f"needs the {' and '.join(missing)} arm{'s' if len(missing) > 1 else ''}"}


def check_goals(main: dict[str, Any]) -> dict[str, Any]:
    """
    The default arm's goals, on the main block's tasks (only the tasks run count).

    :param main: the main block's summary (:func:`summarise_block`, with its ``default_arm``)
    :return: the ``default_arm`` and its checks :func:`never_hurts`, :func:`it_pays` and :func:`worth_it`, each with
        whether it is ``met``; a check whose arms did not run has ``met`` ``None`` and says why (``not_checked``)
    """
    default, arms = main["default_arm"], main["arms"]
    rows = {f"{row['domain']}/{row['task']}": row for row in main["per_task"]}
    missing = not_checked(arms, [default, SCRATCH])
    return {
        "default_arm": default,
        "never_hurts": missing or never_hurts(rows, default),
        "pays": missing or it_pays(rows, default),
        "worth_it": missing or worth_it(main, default),
    }


def never_hurts(rows: dict[str, dict[str, Any]], default: str) -> dict[str, Any]:
    """
    :param rows: the block's ``per_task`` rows, by ``domain/task``
    :param default: the arm checked
    :return: per task whether the arm's final mean reaches scratch's final mean less scratch's std over seeds, and
        how many do: ``met`` on every task
    """
    tasks = {
        task: {
            "final": row[default]["mean"],
            "scratch_final": row[SCRATCH]["mean"],
            "scratch_std": row[SCRATCH]["std"],
            "passed": bool(row[default]["mean"] >= row[SCRATCH]["mean"] - row[SCRATCH]["std"]),
        }
        for task, row in rows.items()
    }
    passed = sum(task["passed"] for task in tasks.values())
    return {"tasks": tasks, "passed": passed, "of": len(tasks), "met": passed == len(tasks)}


def it_pays(rows: dict[str, dict[str, Any]], default: str) -> dict[str, Any]:
    """
    :param rows: the block's ``per_task`` rows, by ``domain/task``
    :param default: the arm checked
    :return: per task whether the arm's final mean reaches both the pre-trained actor's step-0 return (the mean of
        the arm's evaluations before any step) and scratch's final mean, and how many do: ``met`` on ``required``
        (``PAYS_FRACTION`` of the tasks, rounded up)
    """
    tasks = {
        task: {
            "final": row[default]["mean"],
            "initial": row[default]["initial"]["mean"],
            "scratch_final": row[SCRATCH]["mean"],
            "passed": bool(row[default]["mean"] >= max(row[default]["initial"]["mean"], row[SCRATCH]["mean"])),
        }
        for task, row in rows.items()
    }
    passed = sum(task["passed"] for task in tasks.values())
    required = math.ceil(PAYS_FRACTION * len(tasks))
    return {"tasks": tasks, "passed": passed, "of": len(tasks), "required": required, "met": passed >= required}


def worth_it(main: dict[str, Any], default: str) -> dict[str, Any]:
    """
    :param main: the main block's summary
    :param default: the arm checked
    :return: ``iqm``: the arm's and scratch's IQMs of the expert-normalised scores and their ``ratio`` (``None`` for a
        scratch IQM of 0), ``met`` if the arm's is at least ``WORTH_IT_FACTOR`` times scratch's with the intervals
        apart; ``domain``: :func:`no_worse_than_warm`; ``met`` if both are (or the domain's part could not be checked)
    """
    aggregates = main["aggregate"]
    arm, scratch = aggregates[default]["expert_normalized"]["iqm"], aggregates[SCRATCH]["expert_normalized"]["iqm"]
    above = arm["value"] >= WORTH_IT_FACTOR * scratch["value"] and arm["ci"][0] > scratch["ci"][1]
    ratio = arm["value"] / scratch["value"] if scratch["value"] > 0 else None
    iqm_check = {"arm": arm, "scratch": scratch, "ratio": ratio, "met": bool(above)}
    domain_check = no_worse_than_warm(main, default)
    return {
        "iqm": iqm_check,
        "domain": domain_check,
        "met": bool(iqm_check["met"] and domain_check["met"] is not False),
    }


def no_worse_than_warm(main: dict[str, Any], default: str) -> dict[str, Any]:
    """
    :param main: the main block's summary
    :param default: the arm checked
    :return: on ``WORTH_IT_DOMAIN`` (its ``name``), the arm's and the warm start's IQMs of the expert-normalised scores,
        ``met`` unless the arm's interval lies wholly below the warm start's; ``met`` ``None``, and why, without the
        domain's tasks or the warm arm
    """
    missing = not_checked(main["arms"], [WARM])
    domains = main["aggregate"][default]["expert_normalized"]["domains"]
    if missing is None and WORTH_IT_DOMAIN not in domains:
        missing = {"met": None, "not_checked": f"needs {WORTH_IT_DOMAIN} tasks"}
    if missing is not None:
        return {"name": WORTH_IT_DOMAIN, **missing}
    arm = domains[WORTH_IT_DOMAIN]["iqm"]
    warm = main["aggregate"][WARM]["expert_normalized"]["domains"][WORTH_IT_DOMAIN]["iqm"]
    return {"name": WORTH_IT_DOMAIN, "arm": arm, "warm": warm, "met": bool(arm["ci"][1] >= warm["ci"][0])}


def seconds_per_1k_steps(
    config: FinetuneStudyConfig, pretrain_seconds: dict[str, float], runs: list[dict[str, Any]]
) -> dict[str, float]:
    """
    :param pretrain_seconds: each pre-training's seconds, by
        :func:`~sb3_semdice.experiments.finetuning.config.pretrain_key`
    :return: the mean wall-clock time of 1000 steps of fine-tuning (its evaluations included) and of each method's
        pre-training (``pretrain`` for SEMDICE's, ``pretrain-apt`` and ``pretrain-cic``)
    """
    timing = {"finetune": 1000 * float(np.mean([run["seconds"] for run in runs])) / config.finetune_steps}
    by_method: dict[str, list[float]] = {}
    for key, seconds in pretrain_seconds.items():
        by_method.setdefault(key.split("/")[1], []).append(seconds)
    for name, seconds_list in by_method.items():
        timing[name] = 1000 * float(np.mean(seconds_list)) / config.pretrain_steps
    return timing
