"""
Reward-free pre-training on URLB: SEMDICE vs APT (SAC on a particle-based intrinsic reward) vs CIC (a
skill-conditioned SAC on APT's reward in a learned embedding) vs the uniform random policy, measured by the state
entropy of the policy under the evaluation protocol. ``--methods`` runs a subset.

Every learning method gets the same network sizes, batch size, learning rate, warm-up, update
frequency and env-step budget. The policy's state entropy (``sb3_semdice.evaluation.state_entropy``:
stochastic policy, ``--n-states`` states of complete episodes, k-NN estimate in the shipped per-domain
units) is measured at step 0 and after every 1/``--eval-points`` of the budget. The random policy does
not change, so it is measured once per seed and its curve is flat. CIC is measured as it behaves in pre-training,
its skills redrawn at every episode start and every 50 steps, and beside that with the skill that fine-tuning fixes
(0.5 in every dimension).

Each finished run (domain, method, seed, configuration) is cached in ``--cache`` at once, so an
interrupted benchmark resumes where it stopped and a re-run with the same flags only re-plots.
Processes running different domains or methods may share one cache (each merges its runs in under a file lock).
Every run is a task of ``sb3_semdice.experiments.grid``: serial by default, on a local Ray with ``--workers N``, on a
Ray cluster with ``--ray-address``; a run that fails twice is reported and the script exits non-zero.

jaco's episodes have 250 steps, walker's and quadruped's 1000: every evaluation uses ``--n-states`` states of
complete episodes whatever their length, so the protocol is the same on every domain.

Outputs:

* ``--output`` (``benchmarks/urlb_pretrain.json``)::

    {"config": {...the flags...},
     "<domain>": {"<method>": {"steps": [0, ...],                   # env steps of the evaluations
                               "entropy": [[seed values] per step],  # entropy[i][j]: step i, seed j
                               "final_entropy": [per seed],          # = entropy[-1]
                               # CIC's, also: "entropy_finetuning_skill", "final_entropy_finetuning_skill"
                               "seeds": [...],
                               "steps_per_second": [per seed],      # env steps/s while learning, evals excluded
                               "steps_to_apt_final": int or null}}} # first step whose mean reaches APT's final mean

* ``--plot`` (``benchmarks/urlb_pretrain.png``): entropy curves, mean +/- std over seeds, one panel per domain;
* a markdown table of the final entropy (mean +/- std over seeds) on stdout.

Usage (CPU-scale defaults: 50k steps, nets [256, 256], batch 256, 3 seeds)::

    MUJOCO_GL=disable python scripts/benchmark_urlb.py
    python scripts/benchmark_urlb.py --steps 3000 --seeds 0 --domains walker   # smoke test
    python scripts/benchmark_urlb.py --workers 2                                # two runs at a time, on a local Ray
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np
import torch as th
from tqdm import tqdm

from sb3_semdice.envs import DOMAINS
from sb3_semdice.experiments.grid import check_backend, failure_message, relative_to, run_grid, save_json
from sb3_semdice.experiments.pretraining import (
    METHODS,
    PretrainingSettings,
    add_steps_to_reach_apt,
    collect,
    grid_runs,
    markdown_table,
    model_remakes,
    plan_runs,
    plot_entropy_curves,
    unmatched_settings,
)

ROOT = Path(__file__).resolve().parents[1]
DEFAULTS = PretrainingSettings()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=DEFAULTS.steps, help="env-step budget of each run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--domains", nargs="+", choices=DOMAINS, default=list(DOMAINS))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument(
        "--eval-points",
        type=int,
        default=DEFAULTS.eval_points,
        help="evaluations after step 0 (every budget/eval-points steps)",
    )
    parser.add_argument("--n-states", type=int, default=DEFAULTS.n_states, help="states per entropy evaluation")
    parser.add_argument("--entropy-k", type=int, default=DEFAULTS.entropy_k, help="neighbour of the entropy estimator")
    # The budget, the same for every method.
    parser.add_argument(
        "--learning-starts", type=int, default=DEFAULTS.learning_starts, help="uniform random warm-up steps"
    )
    parser.add_argument("--train-freq", type=int, default=DEFAULTS.train_freq, help="env steps per gradient update")
    # SEMDICE: its class defaults, unless told otherwise.
    parser.add_argument(
        "--semdice-kwargs",
        type=json.loads,
        default=DEFAULTS.semdice_kwargs,
        help="SEMDICE keywords that replace its class defaults, as JSON (e.g. '{\"ent_coef\": 1.0}')",
    )
    # APT and CIC: SAC's settings, given explicitly so that their runs are cached under them. SEMDICE's class defaults
    # are the same (checked below), so the methods learn with equal networks, batches and learning rates.
    parser.add_argument(
        "--net-arch",
        type=int,
        nargs="+",
        default=DEFAULTS.net_arch,
        help="APT's and CIC's hidden sizes (CIC's encoders' too)",
    )
    parser.add_argument("--batch-size", type=int, default=DEFAULTS.batch_size, help="APT's and CIC's batch size")
    parser.add_argument(
        "--learning-rate", type=float, default=DEFAULTS.learning_rate, help="APT's and CIC's learning rate"
    )
    parser.add_argument("--gamma", type=float, default=DEFAULTS.gamma, help="APT's and CIC's discount")
    parser.add_argument("--apt-knn-k", type=int, default=DEFAULTS.apt_knn_k, help="APT's k nearest neighbours")
    parser.add_argument(
        "--apt-kwargs", type=json.loads, default=DEFAULTS.apt_kwargs, help="further APT / SAC keywords, as JSON"
    )
    # CIC: its own settings are its class defaults, recorded in its runs' configuration, unless told otherwise.
    parser.add_argument("--cic-knn-k", type=int, default=DEFAULTS.cic_knn_k, help="CIC's k nearest neighbours")
    parser.add_argument(
        "--cic-kwargs",
        type=json.loads,
        default=DEFAULTS.cic_kwargs,
        help="further CIC / SAC keywords, as JSON (e.g. '{\"skill_dim\": 16}')",
    )
    # Running.
    parser.add_argument("--device", default=DEFAULTS.device)
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--output", type=Path, default=ROOT / "benchmarks" / "urlb_pretrain.json")
    parser.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "urlb_pretrain.png")
    parser.add_argument(
        "--cache", type=Path, default=ROOT / "benchmarks" / "urlb_pretrain_runs.json", help="per-run results"
    )
    parser.add_argument("--rerun", action="store_true", help="ignore cached runs (and overwrite them)")
    parser.add_argument(
        "--save-models",
        type=Path,
        default=DEFAULTS.save_models,
        help="folder for each trained model, <domain>_<method>_seed<seed>.zip; cached runs whose model it lacks run "
        "again, and their model is saved if they reproduce their cached figures (else they fail: use --rerun)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, on a local Ray (1: serially, no Ray)")
    parser.add_argument("--ray-address", default=None, help="run on this Ray cluster instead (e.g. auto)")
    args = parser.parse_args(argv)
    try:
        check_backend(args.workers, args.ray_address)
    except ValueError as error:
        parser.error(f"--workers / --ray-address: {error}")
    if args.eval_points < 1 or args.steps % args.eval_points:
        parser.error(f"--steps ({args.steps}) must be a positive multiple of --eval-points ({args.eval_points}).")
    for method in ("semdice", "apt", "cic"):
        keywords = getattr(args, f"{method}_kwargs")
        if not isinstance(keywords, dict):
            parser.error(f"--{method}-kwargs must be a JSON object of {method.upper()} keywords, got {keywords!r}.")
    if "semdice" in args.methods and {"apt", "cic"} & set(args.methods):
        for problem in unmatched_settings(settings_of(args)):
            parser.error(
                f"{problem}: pass the same value to both (--semdice-kwargs and the flag of APT and CIC), "
                "or the comparison is unfair."
            )
    return args


def settings_of(args: argparse.Namespace) -> PretrainingSettings:
    """:return: the settings the flags give every run"""
    return PretrainingSettings(**{field.name: getattr(args, field.name) for field in dataclasses.fields(DEFAULTS)})


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    if args.save_models is not None:
        # Absolute: Ray workers need not share this process's working directory.
        args.save_models = args.save_models.resolve()
        args.save_models.mkdir(parents=True, exist_ok=True)
    settings = settings_of(args)
    plan = plan_runs(settings, args.domains, args.methods, args.seeds)
    todo = grid_runs(plan, settings, args.cache, rerun=args.rerun)
    print(f"{len(plan)} runs, {len(plan) - len(todo)} cached in {args.cache}, {len(todo)} to run.")
    if not args.rerun:
        for line in model_remakes(plan, settings, args.cache):
            print(line)
    with tqdm(total=args.steps * len(todo), unit="step", disable=args.no_progress, file=sys.stdout) as progress:
        failed = run_grid(todo, args.cache, progress, workers=args.workers, ray_address=args.ray_address)
    if failed:
        raise SystemExit(failure_message(failed))
    # Paths relative to the repository, so that the JSON does not record the folders of the machine that wrote it.
    config = {key: relative_to(value, ROOT) if isinstance(value, Path) else value for key, value in vars(args).items()}
    result = {"config": config, **collect(plan, args.cache)}
    add_steps_to_reach_apt(result, args.domains)
    save_json(args.output, result)
    plot_entropy_curves(result, args.domains, args.plot)
    print(f"\nFinal state entropy (nats, scaled units), mean ± std over seeds {args.seeds}, {args.steps} steps:\n")
    print(markdown_table(result, args.domains, args.methods))
    speeds = {
        f"{domain}/{method}": np.mean(data["steps_per_second"])
        for domain in args.domains
        for method, data in result[domain].items()
        if method != "random"
    }
    print("\nEnv steps/s while learning: " + ", ".join(f"{name} {speed:.0f}" for name, speed in speeds.items()))
    print(f"wrote {args.output}, {args.plot}")
    return result


if __name__ == "__main__":
    main()
