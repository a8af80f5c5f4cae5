"""
Choose the warm start's anchor and critic warm-up on a tuning seed, apart from the seeds ``finetune_study.py`` reports.

The protocol (README, "How the warm start's defaults were chosen"):

1. **Seeds.** ``--seeds`` (100), each with walker pre-trained on the same seed (``benchmark_urlb.py --domains walker
   --seeds 100 --methods semdice --save-models runs/urlb_pretrain_models``). The study reports seeds 0-2, which no
   choice here looks at: this script refuses them.
2. **Runs.** The study's ``warm`` arm at its budget (8 000 steps, evaluations every 1 000) on walker stand, walk and
   flip, the tasks of the no-forgetting goal, through ``finetune_study.main`` with ``--warm-start``, once per variant.
3. **Variants.** ``VARIANTS``: the defaults before this study (``BASE``), a slower anchor decay (the pilot's worst dip
   came when the anchor had decayed to 0), and that with a longer critic-only phase or a stronger anchor.
4. **Score.** Per task and seed, the returns of the evaluations after step 0 divided by the step-0 return (the
   pre-trained actor's, the same in every variant) and averaged: the area under the normalised curve, which a dip
   lowers and a gain raises. A variant's score is its mean over tasks and seeds; the highest score is chosen.

Outputs: ``--output`` (JSON: the protocol, each variant's WarmStart, normalised curves, score, worst and final ratio,
and the choice), ``--plot`` (PNG: the normalised curves per task) and a table on stdout. The runs are cached per
variant under ``--cache-dir``: a re-run only scores them.

Usage::

    OMP_NUM_THREADS=1 python scripts/tune_warm_start.py --pretrained-dir runs/urlb_pretrain_models --workers 2
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

import finetune_study
import numpy as np

from sb3_semdice.experiments.grid import relative_to, save_json

ROOT = Path(__file__).resolve().parents[1]
REPORTED_SEEDS = range(0, 3)
TASKS = ("stand", "walk", "flip")
# WarmStart's anchor and critic warm-up before this study: every variant states them, so that its runs do not change
# meaning when WarmStart's defaults do.
BASE = {"critic_warmup_steps": 1000, "anchor_weight": 1.0, "anchor_steps": 5000}
VARIANTS: dict[str, dict[str, Any]] = {
    "base": BASE,
    "anchor20k": {**BASE, "anchor_steps": 20_000},
    "anchor20k_critic2k": {**BASE, "anchor_steps": 20_000, "critic_warmup_steps": 2000},
    "anchor20k_weight5": {**BASE, "anchor_steps": 20_000, "anchor_weight": 5.0},
}


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[100], help="tuning seeds (never 0-2)")
    parser.add_argument(
        "--pretrained-dir", type=Path, required=True, help="the SEMDICE models, as finetune_study.py takes them"
    )
    parser.add_argument("--variants", nargs="+", choices=VARIANTS, default=list(VARIANTS))
    parser.add_argument(
        "--cache-dir", type=Path, default=ROOT / "logs" / "finetune_tuning", help="one study cache per variant"
    )
    parser.add_argument(
        "--output", type=Path, default=ROOT / "benchmarks" / "finetune_tuning" / "warm_start_tuning.json"
    )
    parser.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "finetune_tuning" / "warm_start_tuning.png")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, on a local Ray (1: serially)")
    parser.add_argument(
        "--study-args", nargs=argparse.REMAINDER, default=[],
        help="further finetune_study.py arguments (a smaller budget for a smoke test), after everything else",
    )  # fmt: skip
    args = parser.parse_args(argv)
    reported = sorted(set(args.seeds) & set(REPORTED_SEEDS))
    if reported:
        parser.error(f"seeds {reported} are the fine-tuning study's reported seeds: tune on others (e.g. 100).")
    return args


def study_argv(args: argparse.Namespace, variant: str) -> list[str]:
    """:return: ``finetune_study.py``'s arguments for one variant: the warm arm on the tuning tasks and seeds, no ablations"""
    folder = args.cache_dir / variant
    return [
        *("--pretrained-dir", str(args.pretrained_dir), "--domains", "walker", "--tasks", *TASKS),
        *("--seeds", *map(str, args.seeds), "--arms", finetune_study.WARM, "--ablation-arms"),
        *("--warm-start", json.dumps(VARIANTS[variant]), "--workers", str(args.workers)),
        *("--cache-dir", str(folder), "--out", str(folder / "study.json"), "--figure", str(folder / "study.png")),
        *args.study_args,
    ]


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
    area = finetune_study.normalised_area([np.array(task) for task in curves.values()])
    after_start = np.array([curve[1:] for task in curves.values() for curve in task])
    return {"score": area, "worst": float(after_start.min()), "final": float(after_start[:, -1].mean())}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    # Ray's local workers import finetune_study (the grid's tasks live there) from this folder.
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).parent), os.environ.get("PYTHONPATH")]))
    variants = {}
    for name in args.variants:
        print(f"\n== variant {name}: {json.dumps(VARIANTS[name])}")
        study = finetune_study.main(study_argv(args, name))
        curves = normalised_curves(study["runs"])
        variants[name] = {
            "warm_start": study["warm_starts"][finetune_study.WARM],
            "timesteps": study["runs"][0]["timesteps"],
            "normalised_returns": curves,
            "initial_returns": {run["task"]: run["returns"][0] for run in study["runs"]},
            **score(curves),
        }
    chosen = max(variants, key=lambda name: variants[name]["score"])
    result = {
        "protocol": {
            "seeds": args.seeds,
            "domain": "walker",
            "tasks": list(TASKS),
            "base": BASE,
            "variants": {name: VARIANTS[name] for name in args.variants},
            "study_args": args.study_args,
            "cache_dir": relative_to(args.cache_dir, ROOT),
        },
        "variants": variants,
        "chosen": chosen,
        "chosen_settings": VARIANTS[chosen],
    }
    save_json(args.output, result)
    plot(result, args.plot)
    print(markdown_table(result))
    print(f"\nchosen: {chosen} -> {json.dumps(VARIANTS[chosen])}")
    print(f"wrote {args.output}, {args.plot}")
    return result


def markdown_table(result: dict[str, Any]) -> str:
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


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = result["protocol"]["tasks"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.8), squeeze=False, sharey=True)
    for ax, task in zip(axes[0], tasks):
        for index, (name, variant) in enumerate(result["variants"].items()):
            curves = np.array(variant["normalised_returns"][task])
            width = 2.5 if name == result["chosen"] else 1.2
            ax.plot(variant["timesteps"], curves.mean(axis=0), color=f"C{index}", linewidth=width, label=name)
        ax.axhline(1.0, color="black", linewidth=0.8)
        ax.axhline(finetune_study.DIP_FLOOR, color="grey", linestyle="--", linewidth=0.8)
        ax.set_title(f"walker {task}, seeds {result['protocol']['seeds']}")
        ax.set_xlabel("fine-tuning env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("return / step-0 return")
    axes[0][-1].legend(fontsize=8)
    fig.suptitle(f"Warm-start tuning (chosen, thick: {result['chosen']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
