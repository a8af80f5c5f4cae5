"""
Choose SEMDICE's class defaults on tuning seeds, apart from the seeds that ``benchmark_urlb.py`` reports.

The protocol (docs/benchmarks/defaults.rst):

1. **Seeds.** Every tuning run uses the seeds ``--seeds`` (100, 101, 102). The benchmark reports seeds 0-2, which no
   choice here looks at: this script refuses them.
2. **Runs.** Shorter than the reported ones (``--steps`` 10 000, ``--n-states`` 5 000), on every URLB domain, with the
   benchmark's budget (warm-up, one update every 2 steps), through the benchmark's own ``run_one``.
3. **Search.** A coordinate search over ``SEARCH`` from ``BASE`` (the benchmark's settings before this study): stage 1
   runs the base and every knob's other values one at a time; stage 2 runs the combination of each knob's best value,
   unless stage 1 already ran it.
4. **Score.** On each domain, an arm's gain is its mean final entropy over the tuning seeds minus the base's, divided
   by the seeds' spread on that domain (the median over the stage-1 arms of the std over seeds), so that the domains'
   units weigh alike. An arm's score is its mean gain over the domains. An arm is eligible when it loses on no domain
   by more than one seed spread (gain >= -1): the defaults must win on every domain, so a large gain on one domain
   does not buy a loss on another. Each knob's best value, and the chosen configuration, is the eligible arm with the
   highest score (the base is always eligible).

``BASE``, ``SEARCH`` and the rule are in ``sb3_semdice.experiments.tuning``.

Outputs: ``--output`` (JSON: the protocol, each arm's settings, per-domain final entropies per seed, gains, score,
and the choice), ``--plot`` (PNG: final entropy per arm and domain, seeds as dots), and a table on stdout.

Usage::

    MUJOCO_GL=disable python scripts/tune_semdice.py --workers 2
    python scripts/tune_semdice.py --steps 2000 --n-states 500 --seeds 100 --domains walker   # smoke test
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")

from sb3_semdice.envs import DOMAINS
from sb3_semdice.experiments.grid import GridFailure, check_backend, save_json
from sb3_semdice.experiments.tuning import (
    REPORTED_SEEDS,
    TuningProtocol,
    markdown_table,
    plot_arms,
    semdice_kwargs,
    tune,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = TuningProtocol(seeds=[100, 101, 102], domains=list(DOMAINS))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=DEFAULTS.seeds, help="tuning seeds (never 0-2)")
    parser.add_argument("--domains", nargs="+", choices=DOMAINS, default=DEFAULTS.domains)
    parser.add_argument("--steps", type=int, default=DEFAULTS.steps)
    parser.add_argument("--learning-starts", type=int, default=DEFAULTS.learning_starts)
    parser.add_argument("--n-states", type=int, default=DEFAULTS.n_states)
    parser.add_argument("--eval-points", type=int, default=DEFAULTS.eval_points)
    parser.add_argument("--cache", type=Path, default=ROOT / "benchmarks" / "tuning" / "semdice_tuning_runs.json")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "tuning" / "semdice_tuning.json")
    parser.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "tuning" / "semdice_tuning.png")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, on a local Ray (1: serially)")
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    reported = sorted(set(args.seeds) & set(REPORTED_SEEDS))
    if reported:
        parser.error(f"seeds {reported} are the benchmark's reported seeds: tune on others (e.g. 100 101 102).")
    try:
        check_backend(args.workers, None)
    except ValueError as error:
        parser.error(f"--workers: {error}")
    if args.eval_points < 1 or args.steps % args.eval_points:
        parser.error(f"--steps ({args.steps}) must be a positive multiple of --eval-points ({args.eval_points}).")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    protocol = TuningProtocol(
        seeds=args.seeds,
        domains=args.domains,
        steps=args.steps,
        learning_starts=args.learning_starts,
        n_states=args.n_states,
        eval_points=args.eval_points,
    )
    try:
        result = tune(protocol, args.cache, ROOT, workers=args.workers, show_progress=not args.no_progress)
    except GridFailure as error:
        raise SystemExit(str(error)) from None
    save_json(args.output, result)
    plot_arms(result, args.plot)
    print(markdown_table(result))
    chosen = result["chosen"]
    print(f"\nchosen: {chosen} -> {json.dumps(semdice_kwargs(result['chosen_settings']))}")
    print(f"wrote {args.output}, {args.plot}")
    return result


if __name__ == "__main__":
    main()
