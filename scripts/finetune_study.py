"""Downstream study: SAC fine-tuned from a reward-free pre-training (its actor, its data or both) against scratch.

For each domain and seed, SEMDICE is pre-trained on ``urlb/<domain>-pretrain-v0`` (rewards hidden) for
``--pretrain-steps``, or the model that ``scripts/benchmark_urlb.py --save-models`` saved is taken
(``--pretrained-dir``). Then SAC is trained on each task for ``--finetune-steps`` in each arm (``scratch``, the
``plain`` hand-off, the ``warm`` start and its ablations, the default hand-off from SEMDICE, APT or CIC, and the data
hand-off's arms ``semdice+data``, ``cic+data``, ``apt+data``, ``data``, ``offline``, ...), with the same networks,
hyperparameters, seed and budget.
``--arms`` run on ``--tasks`` x ``--seeds``; ``--ablation-arms`` run, beside ``warm`` as their reference, on
``--ablation-tasks`` (``domain/task`` ids) x ``--ablation-seeds``: one grid of runs, reported as two blocks, each per
task (mean ± std over seeds) and per arm (the IQM over tasks x seeds with a stratified bootstrap 95 % interval). The
warm start's goals are checked on the main block. The study lives in ``sb3_semdice.experiments.finetuning``: its arms
and configuration in ``config``, its runs and their cache in ``runs``, its summaries and goals in ``results``, its
tables (``--rst`` writes them for the docs) and figure in ``report``.

Finished runs are cached under ``--cache-dir`` (``benchmarks/finetune_cache``, whose ``runs.json`` files are
committed): a re-run skips them, so an interrupted study resumes, in a fresh clone too. The runs go
serially by default, on a local Ray with ``--workers N``, on a Ray cluster with ``--ray-address`` (whose nodes must
share the cache folder).

Usage (the reported study, and the comparison of the pre-training methods through the default hand-off)::

    OMP_NUM_THREADS=1 MUJOCO_GL=disable python scripts/finetune_study.py --ablation-arms --workers 2
    OMP_NUM_THREADS=1 MUJOCO_GL=disable python scripts/finetune_study.py --arms scratch warm-anchor apt cic \
        --ablation-arms --workers 2
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sb3_semdice.envs import DOMAINS
from sb3_semdice.experiments.finetuning.config import (
    ARMS,
    DEFAULT_ARM,
    WARM,
    FinetuneStudyConfig,
    add_budget_arguments,
    budget_from_flags,
    parse_task_id,
    parse_warm_start,
)
from sb3_semdice.experiments.finetuning.default_rule import apply_default_rule, describe_rule_result
from sb3_semdice.experiments.finetuning.report import report_study
from sb3_semdice.experiments.finetuning.results import run_finetune_study

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None) -> tuple[FinetuneStudyConfig, argparse.Namespace]:
    """:return: the study's configuration, and the flags (for where to write)"""
    defaults = FinetuneStudyConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=defaults.domains, choices=DOMAINS)
    parser.add_argument("--tasks", nargs="+", help="task names to run (default: every task of each domain)")
    parser.add_argument("--seeds", nargs="+", type=int, default=defaults.seeds)
    parser.add_argument("--arms", nargs="+", default=defaults.arms, choices=ARMS, help="arms on --tasks")
    parser.add_argument(
        "--ablation-arms", nargs="*", default=defaults.ablation_arms, choices=ARMS,
        help=f"arms run beside {WARM} on --ablation-tasks x --ablation-seeds (none: no ablation block)",
    )  # fmt: skip
    parser.add_argument(
        "--ablation-tasks", nargs="+", default=[f"{domain}/{task}" for domain, task in defaults.ablation_tasks],
        metavar="DOMAIN/TASK", help="the ablation block's tasks",
    )  # fmt: skip
    parser.add_argument(
        "--ablation-seeds", nargs="+", type=int, default=defaults.ablation_seeds,
        help="the ablation block's seeds: by default a tuning seed, not one of the reported --seeds, as the "
        "ablations choose WarmStart's defaults",
    )  # fmt: skip
    parser.add_argument(
        "--warm-start", default="{}", metavar="JSON",
        help="WarmStart fields that replace its defaults in every warm arm, e.g. '{\"anchor_steps\": 20000}' "
        "(to tune on other seeds than the reported ones; a run made with other fields is redone)",
    )  # fmt: skip
    parser.add_argument(
        "--pretrained-dir",
        type=Path,
        default=None,
        help="fine-tune the SEMDICE models saved by scripts/benchmark_urlb.py --save-models instead of pre-training",
    )
    add_budget_arguments(parser)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/finetune_study.json"))
    parser.add_argument("--figure", type=Path, default=Path("benchmarks/finetune_study.png"))
    parser.add_argument("--rst", type=Path, help="also write the tables as reST there, for the docs to include")
    parser.add_argument(
        "--choose-default", nargs="+", metavar="ARM", choices=ARMS,
        help=f"apply the rule for the default hand-off (docs/benchmarks/data_handoff.rst) to these arms of --arms, "
        f"against {DEFAULT_ARM}, and record the outcome in --out",
    )  # fmt: skip
    parser.add_argument(
        "--cache-dir", type=Path, default=ROOT / "benchmarks" / "finetune_cache",
        help="models and finished runs (the runs are committed, the models are not: a fresh clone resumes)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=defaults.workers, help="runs at a time, on a local Ray (1: serially, no Ray)"
    )
    parser.add_argument(
        "--ray-address", default=defaults.ray_address, help="run on this Ray cluster instead (e.g. auto)"
    )
    args = parser.parse_args(argv)
    try:
        config = FinetuneStudyConfig(
            domains=args.domains,
            tasks=args.tasks,
            seeds=args.seeds,
            arms=args.arms,
            ablation_arms=args.ablation_arms,
            ablation_tasks=[parse_task_id(task_id) for task_id in dict.fromkeys(args.ablation_tasks)],
            ablation_seeds=args.ablation_seeds,
            warm_start=parse_warm_start(args.warm_start),
            pretrained_dir=args.pretrained_dir,
            cache_dir=args.cache_dir,
            workers=args.workers,
            ray_address=args.ray_address,
            **budget_from_flags(args),
        )
    except ValueError as error:
        parser.error(str(error))
    return config, args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """
    Run the study (or its missing runs), write the JSON and the figure, print the tables and the goal checks.

    :param argv: command-line arguments (default: ``sys.argv``)
    :return: what was written to ``--out``
    """
    config, args = parse_args(argv)
    results = run_finetune_study(config, ROOT)
    if args.choose_default:
        candidates = list(dict.fromkeys([DEFAULT_ARM, *args.choose_default]))
        results["default_rule"] = apply_default_rule(results["blocks"]["main"], candidates, DEFAULT_ARM)
        print(describe_rule_result(results["default_rule"]))
    report_study(results, args.out, args.figure, args.rst)
    return results


if __name__ == "__main__":
    main()
