"""
The fine-tuning study (:mod:`sb3_semdice.experiments.finetuning`) run end to end, and its results.

Each block reports per task the mean ± std over seeds, and per arm the interquartile mean (IQM) of the returns pooled
over tasks x seeds with a stratified bootstrap 95 % interval (:mod:`sb3_semdice.common.aggregate`), of the final
returns and along the evaluation curve, and the area under the curve normalised by the step-0 return
(:func:`normalised_area`). The warm start's goals are checked on the main block (:func:`check_goals`).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from sb3_semdice.common.aggregate import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE, iqm_with_interval
from sb3_semdice.experiments.finetuning import (
    SCRATCH,
    WARM,
    FinetuneStudyConfig,
    grid_runs,
    pretrain_key,
    recorded_warm_start,
    run_key,
    study_blocks,
)
from sb3_semdice.experiments.finetuning_runs import adopt_pretrained, cache_folder, run_settings, run_study
from sb3_semdice.experiments.grid import relative_to, save_json

# The warm start's goals: no evaluation below this fraction of its step-0 return on these tasks ...
DIP_FLOOR = 0.9
DIP_TASKS = ("walker/stand", "walker/walk", "walker/flip")
# ... and a final return above both its step-0 return and scratch's on this fraction of the tasks (6 of 8).
PAYS_FRACTION = 0.75


def run_finetune_study(config: FinetuneStudyConfig, root: Path) -> dict[str, Any]:
    """
    Run the study (or its missing runs) and summarise it.

    :param root: the folder that the results record ``pretrained_dir`` relative to (the repository)
    :return: the results: the ``config`` (the run settings, ``pretrained_dir``, the blocks, the device and the
        bootstrap's settings), each arm's ``warm_starts``, ``seconds_per_1k_steps``, ``pretrain_seconds``, the
        ``blocks``' summaries (:func:`summarise_block`), the main block's goal ``checks`` and every one of the ``runs``
    """
    # Nothing here renders; dm-control reads MUJOCO_GL when the first environment is made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    blocks = study_blocks(config)
    grid = grid_runs(blocks)
    pretrained = sorted({(domain, seed) for domain, _, arm, seed in grid if arm != SCRATCH})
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
    pretrain_keys = [pretrain_key(domain, seed) for domain, seed in pretrained]
    pretrain_seconds = {key: cache[key]["seconds"] for key in pretrain_keys if key in cache}
    summaries = {name: summarise_block(cache, block) for name, block in blocks.items()}
    selection = {name: {key: summary[key] for key in ("arms", "tasks", "seeds")} for name, summary in summaries.items()}
    bootstrap = {"resamples": BOOTSTRAP_RESAMPLES, "confidence": CONFIDENCE, "seed": BOOTSTRAP_SEED}
    return {
        "config": {**settings, "blocks": selection, "device": config.device, "bootstrap": bootstrap},
        "warm_starts": {
            arm: recorded_warm_start(arm, config.warm_start) for arm in dict.fromkeys(a for _, _, a, _ in grid)
        },
        "seconds_per_1k_steps": seconds_per_1k_steps(config, list(pretrain_seconds.values()), runs),
        "pretrain_seconds": pretrain_seconds,
        "blocks": summaries,
        "checks": check_goals(summaries["main"]),
        "runs": runs,
    }


def block_curves(cache: dict[str, Any], block: dict[str, Any], arm: str) -> list[np.ndarray]:
    """:return: per task of the block, the arm's evaluation returns, shape (seeds, evaluations)"""
    return [
        np.array([cache[run_key(domain, task, arm, seed)]["returns"] for seed in block["seeds"]])
        for domain, task in block["tasks"]
    ]


def normalised_area(curves: list[np.ndarray]) -> float:
    """
    :param curves: per task, the evaluation returns of each seed, shape (seeds, evaluations)
    :return: the mean over tasks, seeds and the evaluations after step 0 of the return divided by the step-0 return:
        the area under the normalised curve, which a forgetting dip lowers and a gain raises. It compares arms that
        start from the same actor (the step-0 returns are then equal), as the ablations and the warm-start tuning do
    """
    return float(np.concatenate([(returns[:, 1:] / returns[:, :1]).ravel() for returns in curves]).mean())


def summarise_block(cache: dict[str, Any], block: dict[str, Any]) -> dict[str, Any]:
    """
    :return: the block's arms, tasks and seeds; ``per_task``: per task and arm the mean and std (over seeds, ddof 0)
        of the final return and of the return before fine-tuning (``initial``), and the mean ``curve``; ``aggregate``:
        per arm the IQM over tasks x seeds of the final returns and of each evaluation, with their 95 % intervals
    """
    curves = {arm: block_curves(cache, block, arm) for arm in block["arms"]}
    per_task = []
    for index, (domain, task) in enumerate(block["tasks"]):
        row: dict[str, Any] = {"domain": domain, "task": task}
        for arm in block["arms"]:
            returns = curves[arm][index]
            row[arm] = {
                "mean": float(returns[:, -1].mean()),
                "std": float(returns[:, -1].std()),
                "n_seeds": len(returns),
                "initial": {"mean": float(returns[:, 0].mean()), "std": float(returns[:, 0].std())},
                "curve": returns.mean(axis=0).tolist(),
            }
        per_task.append(row)
    first_domain, first_task = block["tasks"][0]
    timesteps = cache[run_key(first_domain, first_task, block["arms"][0], block["seeds"][0])]["timesteps"]
    aggregate = {}
    for arm, scores in curves.items():
        final, final_low, final_high = iqm_with_interval([returns[:, -1] for returns in scores])
        # Curves: one IQM and interval per evaluation.
        iqm, low, high = (np.asarray(values) for values in iqm_with_interval(scores))
        aggregate[arm] = {
            "final": {"iqm": final, "ci": [final_low, final_high]},
            "normalised_area": normalised_area(scores),
            "curve": {"timesteps": timesteps, "iqm": iqm.tolist(), "low": low.tolist(), "high": high.tolist()},
        }
    tasks = [f"{domain}/{task}" for domain, task in block["tasks"]]
    return {
        "arms": block["arms"],
        "tasks": tasks,
        "seeds": block["seeds"],
        "per_task": per_task,
        "aggregate": aggregate,
    }


def check_goals(main: dict[str, Any]) -> dict[str, Any]:
    """
    The warm start's goals, on the main block's tasks (only the tasks run count).

    :param main: the main block's summary (:func:`summarise_block`)
    :return: ``no_forgetting_dip`` (per task of ``DIP_TASKS`` the worst ratio of an evaluation's mean return to the
        step-0 mean), ``it_pays`` (per task whether the final mean reaches both the step-0 mean and scratch's
        final mean) and ``iqm_above_scratch`` (the final IQMs' intervals), each with ``passed`` of ``of`` and
        whether it is ``met``; a goal whose arms did not run is ``None``
    """
    arms = main["arms"]
    rows = {f"{row['domain']}/{row['task']}": row for row in main["per_task"]}
    checks: dict[str, Any] = {"no_forgetting_dip": None, "it_pays": None, "iqm_above_scratch": None}
    if WARM not in arms:
        return checks
    dips = {}
    for task in (task for task in DIP_TASKS if task in rows):
        curve, initial = rows[task][WARM]["curve"], rows[task][WARM]["initial"]["mean"]
        worst = int(np.argmin(curve))
        dips[task] = {
            "worst_ratio": curve[worst] / initial if initial > 0 else None,
            "at_step": main["aggregate"][WARM]["curve"]["timesteps"][worst],
            "passed": bool(curve[worst] >= DIP_FLOOR * initial),
        }
    if dips:
        passed = sum(dip["passed"] for dip in dips.values())
        checks["no_forgetting_dip"] = {"tasks": dips, "passed": passed, "of": len(dips), "met": passed == len(dips)}
    if SCRATCH not in arms:
        return checks
    pays = {
        task: {
            "final": row[WARM]["mean"],
            "initial": row[WARM]["initial"]["mean"],
            "scratch_final": row[SCRATCH]["mean"],
            "passed": bool(row[WARM]["mean"] >= max(row[WARM]["initial"]["mean"], row[SCRATCH]["mean"])),
        }
        for task, row in rows.items()
    }
    passed = sum(task["passed"] for task in pays.values())
    required = math.ceil(PAYS_FRACTION * len(pays))
    checks["it_pays"] = {
        "tasks": pays,
        "passed": passed,
        "of": len(pays),
        "required": required,
        "met": passed >= required,
    }
    warm, scratch = main["aggregate"][WARM]["final"], main["aggregate"][SCRATCH]["final"]
    checks["iqm_above_scratch"] = {"warm": warm, "scratch": scratch, "met": bool(warm["ci"][0] > scratch["ci"][1])}
    return checks


def seconds_per_1k_steps(
    config: FinetuneStudyConfig, pretrain_seconds: list[float], runs: list[dict[str, Any]]
) -> dict[str, float]:
    """:return: the mean wall-clock time of 1000 steps of pre-training and of fine-tuning (its evaluations included)"""
    timing = {"finetune": 1000 * float(np.mean([run["seconds"] for run in runs])) / config.finetune_steps}
    if pretrain_seconds:
        timing["pretrain"] = 1000 * float(np.mean(pretrain_seconds)) / config.pretrain_steps
    return timing
