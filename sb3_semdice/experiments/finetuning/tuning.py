"""
The choice of the warm start's anchor and critic warm-up, on a tuning seed apart from the seeds that the fine-tuning
study reports (docs/benchmarks/finetune.rst, "How the warm start's defaults were chosen"):

1. **Seeds.** Tuning seeds (100), each with walker pre-trained on the same seed (``benchmark_urlb.py --domains walker
   --seeds 100 --methods semdice --save-models runs/urlb_pretrain_models``). The study reports seeds 0-2
   (``REPORTED_SEEDS``), which no choice here looks at: :func:`check_tuning_seeds` refuses them.
2. **Runs.** The study's ``warm`` arm at its budget (8 000 steps, evaluations every 1 000) on walker stand, walk and
   flip, the tasks of the no-forgetting goal, once per variant (:func:`variant_config`).
3. **Variants.** ``VARIANTS``: the defaults before this study (``BASE``), a slower anchor decay (the pilot's worst dip
   came when the anchor had decayed to 0), and that with a longer critic-only phase or a stronger anchor.
4. **Score.** Per task and seed, the returns of the evaluations after step 0 divided by the step-0 return (the
   pre-trained actor's, the same in every variant) and averaged: the area under the normalised curve, which a dip
   lowers and a gain raises. A variant's score is its mean over tasks and seeds; the highest score is chosen.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sb3_semdice.experiments.finetuning.config import WARM, FinetuneStudyConfig
from sb3_semdice.experiments.finetuning.report import report_study
from sb3_semdice.experiments.finetuning.results import normalised_area, run_finetune_study
from sb3_semdice.experiments.grid import relative_to, save_json
from sb3_semdice.experiments.plotting import pyplot, save_figure

REPORTED_SEEDS = range(0, 3)
TASKS = ("stand", "walk", "flip")
# WarmStart's anchor and critic warm-up before this study: every variant states them, so that its runs do not change
# meaning when WarmStart's defaults do.
BASE = {"critic_warmup_steps": 1000, "anchor": "mean", "anchor_weight": 1.0, "anchor_steps": 5000}
# The forgetting-dip floor (a fraction of the step-0 return) that the figure draws.
DIP_FLOOR = 0.9
VARIANTS: dict[str, dict[str, Any]] = {
    "base": BASE,
    "anchor20k": {**BASE, "anchor_steps": 20_000},
    "anchor20k_critic2k": {**BASE, "anchor_steps": 20_000, "critic_warmup_steps": 2000},
    "anchor20k_weight5": {**BASE, "anchor_steps": 20_000, "anchor_weight": 5.0},
}


def check_tuning_seeds(seeds: list[int]) -> None:
    """:raises ValueError: for a seed that the fine-tuning study reports"""
    reported = sorted(set(seeds) & set(REPORTED_SEEDS))
    if reported:
        raise ValueError(f"seeds {reported} are the fine-tuning study's reported seeds: tune on others (e.g. 100).")


def variant_config(
    variant: str, seeds: list[int], pretrained_dir: Path, cache_dir: Path, workers: int, budget: dict[str, Any]
) -> FinetuneStudyConfig:
    """
    :param variant: a key of ``VARIANTS``
    :param seeds: the tuning seeds
    :param pretrained_dir: the SEMDICE models, as the study takes them
    :param cache_dir: the folder of one study cache per variant
    :param workers: runs at a time, on a local Ray (1: serially)
    :param budget: :class:`FinetuneStudyConfig` fields that replace the study's budget (a smoke test's)
    :return: the study of one variant: the warm arm on the tuning tasks and seeds, no ablations
    """
    return FinetuneStudyConfig(
        domains=["walker"],
        tasks=list(TASKS),
        seeds=list(seeds),
        arms=[WARM],
        ablation_arms=[],
        warm_start=dict(VARIANTS[variant]),
        pretrained_dir=pretrained_dir,
        cache_dir=cache_dir / variant,
        workers=workers,
        **budget,
    )


def normalised_curves(runs: list[dict[str, Any]]) -> dict[str, list[list[float]]]:
    """:return: per task, each seed's evaluation returns divided by its step-0 return"""
    curves: dict[str, list[list[float]]] = {}
    for run in runs:
        returns = np.asarray(run["returns"])
        curves.setdefault(run["task"], []).append((returns / returns[0]).tolist())
    return curves


def score(curves: dict[str, list[list[float]]]) -> dict[str, float]:
    """
    :return: ``score``, the study's ``normalised_area`` (the mean over tasks and seeds of the normalised returns after
        step 0); ``worst``, the lowest of them (the deepest dip); ``final``, the mean normalised final return
    """
    area = normalised_area([np.array(task) for task in curves.values()])
    if area is None:
        raise ValueError("no tuning run has a positive step-0 return: tune on tasks where the pre-trained actor scores")
    after_start = np.array([curve[1:] for task in curves.values() for curve in task])
    return {"score": area, "worst": float(after_start.min()), "final": float(after_start[:, -1].mean())}


def tune_warm_start(
    configs: dict[str, FinetuneStudyConfig],
    seeds: list[int],
    study_args: list[str],
    cache_dir: Path,
    output: Path,
    figure: Path,
    root: Path,
) -> dict[str, Any]:
    """
    Run (or score from the cache) each variant, write the result's JSON and figure, print its table and the choice.

    :param configs: each variant's study (:func:`variant_config`), by its name
    :param seeds: the tuning seeds
    :param study_args: the flags that replaced the study's budget, for the record
    :param cache_dir: the folder of one study cache per variant
    :param output: where the JSON goes
    :param figure: where the figure goes
    :param root: the folder that the result records paths relative to (the repository)
    :return: what was written to ``output`` (:func:`tuning_result`)
    """
    variants = {}
    for name, config in configs.items():
        print(f"\n== variant {name}: {json.dumps(VARIANTS[name])}")
        variants[name] = tune_variant(config, root)
    result = tuning_result(variants, seeds, study_args, cache_dir, root)
    save_json(output, result)
    plot_tuning(result, figure)
    print(markdown_table(result))
    chosen = result["chosen"]
    print(f"\nchosen: {chosen} -> {json.dumps(VARIANTS[chosen])}")
    print(f"wrote {output}, {figure}")
    return result


def tune_variant(config: FinetuneStudyConfig, root: Path) -> dict[str, Any]:
    """
    Run one variant's study (or score its cached runs), reported as the study is into its cache folder.

    :param config: the variant's study (:func:`variant_config`)
    :param root: the folder that the results record paths relative to (the repository)
    :return: the variant's ``warm_start``, ``timesteps``, ``normalised_returns`` per task, ``initial_returns`` and
        its :func:`score`
    """
    study = run_finetune_study(config, root)
    report_study(study, config.cache_dir / "study.json", config.cache_dir / "study.png")
    curves = normalised_curves(study["runs"])
    return {
        "warm_start": study["warm_starts"][WARM],
        "timesteps": study["runs"][0]["timesteps"],
        "normalised_returns": curves,
        "initial_returns": {run["task"]: run["returns"][0] for run in study["runs"]},
        **score(curves),
    }


def tuning_result(
    variants: dict[str, dict[str, Any]], seeds: list[int], study_args: list[str], cache_dir: Path, root: Path
) -> dict[str, Any]:
    """
    :param variants: each variant's :func:`tune_variant`
    :param study_args: the flags that replaced the study's budget
    :return: the tuning's ``protocol``, its ``variants`` and the ``chosen`` one (the highest score) with its settings
    """
    chosen = max(variants, key=lambda name: variants[name]["score"])
    return {
        "protocol": {
            "seeds": seeds,
            "domain": "walker",
            "tasks": list(TASKS),
            "base": BASE,
            "variants": {name: VARIANTS[name] for name in variants},
            "study_args": study_args,
            "cache_dir": relative_to(cache_dir, root),
        },
        "variants": variants,
        "chosen": chosen,
        "chosen_settings": VARIANTS[chosen],
    }


def markdown_table(result: dict[str, Any]) -> str:
    """:return: per variant, best first, each task's mean and final normalised return, and the score"""
    tasks = result["protocol"]["tasks"]
    header = "| variant | " + " | ".join(f"{task}: mean / final" for task in tasks) + " | score | worst | final |"
    lines = [header, "|---|" + "---|" * (len(tasks) + 3)]
    for name, variant in sorted(result["variants"].items(), key=lambda item: -item[1]["score"]):
        cells = []
        for task in tasks:
            curves = np.array(variant["normalised_returns"][task])
            cells.append(f"{curves[:, 1:].mean():.2f} / {curves[:, -1].mean():.2f}")
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {variant['score']:.3f} | {variant['worst']:.2f} | {variant['final']:.2f} |"
        )
    return "\n".join(lines)


def plot_tuning(result: dict[str, Any], path: Path) -> None:
    """Each variant's mean normalised return per task against fine-tuning steps, the chosen one thick."""
    plt = pyplot()
    tasks = result["protocol"]["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.8), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks, strict=True):
        for index, (name, variant) in enumerate(result["variants"].items()):
            curves = np.array(variant["normalised_returns"][task])
            width = 2.5 if name == result["chosen"] else 1.2
            ax.plot(variant["timesteps"], curves.mean(axis=0), color=f"C{index}", linewidth=width, label=name)
        ax.axhline(1.0, color="black", linewidth=0.8)
        ax.axhline(DIP_FLOOR, color="grey", linestyle="--", linewidth=0.8)
        ax.set_title(f"walker {task}, seeds {result['protocol']['seeds']}")
        ax.set_xlabel("fine-tuning env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return / step-0 return")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(f"Warm-start tuning (chosen, thick: {result['chosen']})")
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
