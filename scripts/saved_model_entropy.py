"""State entropy of saved pre-trained models, at no cost of training.

Measures each ``<domain>[_<method>]_seed<seed>.zip`` of ``--models`` (the fine-tuning study's pre-trained models,
``benchmarks/finetune_cache/<fingerprint>/pretrained``, or the URLB benchmark's ``--save-models``) under the
evaluation protocol, as the URLB benchmark measures its runs; CIC both as in pre-training and under its fine-tuning
skill. Writes ``--out`` (JSON: the settings, every measurement, and per domain each method's seeds, mean and std,
and whether SEMDICE's lowest seed is above each other method's highest) and ``--figure``, and prints a markdown
table.

Usage (the models that the downstream comparison fine-tunes)::

    OMP_NUM_THREADS=1 MUJOCO_GL=disable python scripts/saved_model_entropy.py \
        --models benchmarks/finetune_cache/f3f50608e689/pretrained --domains walker quadruped
"""

from __future__ import annotations

import argparse
from dataclasses import asdict
from pathlib import Path

from sb3_semdice.envs import DOMAINS
from sb3_semdice.experiments.grid import save_json
from sb3_semdice.experiments.saved_entropy import (
    METHOD_CLASSES,
    SavedEntropySettings,
    markdown_table,
    measure_saved_models,
    plot_summary,
    summarise,
)

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> None:
    defaults = SavedEntropySettings(models=Path())
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--models", type=Path, required=True, help="the folder of the zips")
    parser.add_argument("--domains", nargs="+", default=list(defaults.domains), choices=DOMAINS)
    parser.add_argument("--seeds", nargs="+", type=int, default=list(defaults.seeds))
    parser.add_argument("--methods", nargs="+", default=list(defaults.methods), choices=list(METHOD_CLASSES))
    parser.add_argument("--n-states", type=int, default=defaults.n_states, help="states per measurement")
    parser.add_argument("--k", type=int, default=defaults.k, help="the entropy estimator's neighbour")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "saved_model_entropy.json")
    parser.add_argument("--figure", type=Path, default=ROOT / "benchmarks" / "saved_model_entropy.png")
    args = parser.parse_args(argv)
    if not args.models.is_dir():
        parser.error(f"--models {args.models} is not a folder: pass the folder that holds the zips.")
    try:
        settings = SavedEntropySettings(
            args.models, tuple(args.domains), tuple(args.seeds), tuple(args.methods), args.n_states, args.k
        )
        results = measure_saved_models(settings)
    except (ValueError, FileNotFoundError) as error:
        parser.error(str(error))
    summary = summarise(results, settings)
    config = {**asdict(settings), "models": str(settings.models)}
    save_json(args.out, {"config": config, "measurements": results, "domains": summary})
    plot_summary(summary, args.figure)
    print(markdown_table(summary))
    print(f"\nWrote {args.out} and {args.figure}")


if __name__ == "__main__":
    main()
