"""
Choose the warm start's anchor and critic warm-up on a tuning seed, apart from the seeds ``finetune_study.py`` reports.

The protocol is :mod:`sb3_semdice.experiments.finetuning.tuning`'s (docs/benchmarks/finetune.rst, "How the warm
start's defaults were chosen"): the fine-tuning study's ``warm`` arm on walker stand, walk and flip, at the study's
budget, once per variant of ``VARIANTS``, each scored by the area under its return curve divided by the step-0
return; the highest score is chosen. The tuning seeds (``--seeds``, 100) are never the study's reported seeds 0-2.

Outputs: ``--output`` (JSON: the protocol, each variant's WarmStart, normalised curves, score, worst and final ratio,
and the choice), ``--plot`` (PNG: the normalised curves per task) and a table on stdout. The runs are cached per
variant under ``--cache-dir``: a re-run only scores them.

Usage::

    OMP_NUM_THREADS=1 python scripts/tune_warm_start.py --pretrained-dir runs/urlb_pretrain_models --workers 2
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sb3_semdice.experiments.finetuning.config import FinetuneStudyConfig, add_budget_arguments, budget_from_flags
from sb3_semdice.experiments.finetuning.tuning import VARIANTS, check_tuning_seeds, tune_warm_start, variant_config

ROOT = Path(__file__).resolve().parents[1]


def parse_study_args(study_args: list[str]) -> dict[str, Any]:
    """:return: the study's budget that ``--study-args`` gives, as :class:`FinetuneStudyConfig` fields"""
    parser = argparse.ArgumentParser(prog="--study-args", description="the fine-tuning study's budget")
    add_budget_arguments(parser)
    try:
        return budget_from_flags(parser.parse_args(study_args))
    except ValueError as error:
        parser.error(str(error))


def parse_args(argv: list[str] | None) -> tuple[argparse.Namespace, dict[str, FinetuneStudyConfig]]:
    """:return: the flags, and each chosen variant's study"""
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
        help="the fine-tuning study's budget flags (--pretrain-steps, --finetune-steps, --net-width, --batch-size, "
        "--learning-starts, --eval-every, --eval-episodes, --device; a smaller budget for a smoke test), after "
        "everything else",
    )  # fmt: skip
    args = parser.parse_args(argv)
    budget = parse_study_args(args.study_args)
    try:
        check_tuning_seeds(args.seeds)
        configs = {
            name: variant_config(name, args.seeds, args.pretrained_dir, args.cache_dir, args.workers, budget)
            for name in args.variants
        }
    except ValueError as error:
        parser.error(str(error))
    return args, configs


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """
    Run (or score from the cache) each variant, write the JSON and the figure, print the table and the choice.

    :param argv: command-line arguments (default: ``sys.argv``)
    :return: what was written to ``--output``
    """
    args, configs = parse_args(argv)
    return tune_warm_start(configs, args.seeds, args.study_args, args.cache_dir, args.output, args.plot, ROOT)


if __name__ == "__main__":
    main()
