"""
Choose SEMDICE's class defaults on tuning seeds, apart from the seeds that ``benchmark_urlb.py`` reports.

The protocol (README, "How the defaults were chosen"):

1. **Seeds.** Every tuning run uses the seeds ``--seeds`` (100, 101, 102). The benchmark reports seeds 0-2, which no
   choice here looks at: this script refuses them.
2. **Runs.** Shorter than the reported ones (``--steps`` 10 000, ``--n-states`` 5 000), on every URLB domain, with the
   benchmark's budget (warm-up, one update every 2 steps), through the benchmark's own ``run_one``.
3. **Search.** A coordinate search over ``SEARCH`` from ``BASE`` (the benchmark's settings before this study): stage 1
   runs the base and every knob's other values one at a time; stage 2 runs the combination of each knob's best value,
   unless stage 1 already ran it.
4. **Score.** On each domain, an arm's gain is its mean final entropy over the tuning seeds minus the base's, divided
   by the seeds' spread on that domain (the median over the stage-1 arms of the std over seeds), so that the domains' units
   weigh alike. An arm's score is its mean gain over the domains. An arm is eligible when it loses on no domain by
   more than one seed spread (gain >= -1): the defaults must win on every domain, so a large gain on one domain does
   not buy a loss on another. Each knob's best value, and the chosen configuration, is the eligible arm with the
   highest score (the base is always eligible).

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
import sys
from pathlib import Path
from typing import Any

import benchmark_urlb
import numpy as np
from tqdm import tqdm

from sb3_semdice.experiments.grid import check_backend, failure_message, relative_to, run_grid, save_json

ROOT = Path(__file__).resolve().parents[1]
REPORTED_SEEDS = range(0, 3)
# The SEMDICE settings of the benchmark before this study (found on reported seeds, hence re-checked here).
BASE: dict[str, Any] = {"ent_coef": 1.0, "knn_standardize": True, "knn_k": 6, "actor_std": 1.0, "n_critics": 2}
# Each knob's values besides the base's.
SEARCH: dict[str, list[Any]] = {
    "ent_coef": ["auto"],
    "knn_standardize": [False],
    "actor_std": [0.2, None],  # None: learned, as SAC's
    "n_critics": [1],
    "knn_k": [12],
}
# An arm that loses more than this many seed spreads on any domain is not eligible.
MAX_LOSS = 1.0
# Settings that belong to the policy, not to SEMDICE's constructor.
POLICY_KNOBS = ("actor_std", "n_critics")


def arm_name(settings: dict[str, Any]) -> str:
    changed = [f"{knob}={value}" for knob, value in settings.items() if BASE[knob] != value]
    return ", ".join(changed) if changed else "base"


def semdice_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """:return: the SEMDICE keywords of one arm's settings"""
    kwargs = {knob: value for knob, value in settings.items() if knob not in POLICY_KNOBS}
    kwargs["policy_kwargs"] = {knob: settings[knob] for knob in POLICY_KNOBS}
    return kwargs


def stage_one() -> list[dict[str, Any]]:
    return [dict(BASE)] + [{**BASE, knob: value} for knob, values in SEARCH.items() for value in values]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--seeds", type=int, nargs="+", default=[100, 101, 102], help="tuning seeds (never 0-2)")
    parser.add_argument("--domains", nargs="+", choices=benchmark_urlb.DOMAINS, default=list(benchmark_urlb.DOMAINS))
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--learning-starts", type=int, default=2000)
    parser.add_argument("--n-states", type=int, default=5000)
    parser.add_argument("--eval-points", type=int, default=2)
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
    return args


def benchmark_args(args: argparse.Namespace, settings: dict[str, Any]) -> argparse.Namespace:
    """:return: the benchmark's flags for one arm"""
    return benchmark_urlb.parse_args(
        [
            "--methods", "semdice", "--threads", "1", "--no-progress",
            "--steps", str(args.steps), "--learning-starts", str(args.learning_starts),
            "--n-states", str(args.n_states), "--eval-points", str(args.eval_points),
            "--domains", *args.domains, "--seeds", *map(str, args.seeds),
            "--cache", str(args.cache), "--semdice-kwargs", json.dumps(semdice_kwargs(settings)),
        ]
    )  # fmt: skip


def run_arms(args: argparse.Namespace, arms: list[dict[str, Any]]) -> dict[str, dict[str, list[float]]]:
    """Run every arm (one grid, all arms at once); :return: {arm name: {domain: final entropy per seed}}"""
    plans = {arm_name(settings): (benchmark_args(args, settings), settings) for settings in arms}
    planned = {name: benchmark_urlb.plan_runs(flags) for name, (flags, _) in plans.items()}
    todo = [run for name, plan in planned.items() for run in benchmark_urlb.grid_runs(plan, plans[name][0])]
    total = sum(len(plan) for plan in planned.values())
    print(f"{len(arms)} arms, {total} runs, {total - len(todo)} cached in {args.cache}, {len(todo)} to run.")
    with tqdm(total=args.steps * len(todo), unit="step", disable=args.no_progress, file=sys.stdout) as progress:
        failed = run_grid(todo, args.cache, progress, workers=args.workers)
    if failed:
        raise SystemExit(failure_message(failed))
    finals = {}
    for name, plan in planned.items():
        result = benchmark_urlb.collect(plan, plans[name][0])
        finals[name] = {domain: result[domain]["semdice"]["final_entropy"] for domain in args.domains}
    return finals


def seed_spread(groups: list[list[float]]) -> float:
    """
    :return: the median over groups of the std over seeds (a median, so that one erratic arm does not set every arm's
        unit); 1.0 with a single seed, where there is no spread
    """
    spreads = [np.std(values, ddof=1) for values in groups if len(values) > 1]
    return float(np.median(spreads)) if spreads else 1.0


def scores(finals: dict[str, dict[str, list[float]]], scale: dict[str, float]) -> dict[str, dict[str, Any]]:
    """:return: each arm's per-domain gain over the base (in units of ``scale``) and its mean gain"""
    base = finals["base"]
    table = {}
    for name, per_domain in finals.items():
        gains = {
            domain: (np.mean(values) - np.mean(base[domain])) / scale[domain] for domain, values in per_domain.items()
        }
        worst = float(min(gains.values()))
        table[name] = {"gain": gains, "score": float(np.mean(list(gains.values()))), "eligible": worst >= -MAX_LOSS}
    return table


def best_arm(table: dict[str, dict[str, Any]], names: list[str]) -> str:
    """:return: the eligible arm of ``names`` with the highest score"""
    return max((name for name in names if table[name]["eligible"]), key=lambda name: table[name]["score"])


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    # Ray's local workers import benchmark_urlb (the grid's tasks live there) from this folder.
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(Path(__file__).parent), os.environ.get("PYTHONPATH")]))
    first = stage_one()
    finals = run_arms(args, first)
    scale = {domain: seed_spread([arm[domain] for arm in finals.values()]) for domain in args.domains}
    table = scores(finals, scale)
    # Stage 2: each knob at its best value (the base's if no change beat it).
    best = {}
    for knob, values in SEARCH.items():
        by_name = {arm_name({**BASE, knob: value}): value for value in [BASE[knob], *values]}
        best[knob] = by_name[best_arm(table, list(by_name))]
    arms = {arm_name(settings): settings for settings in first}
    if arm_name(best) not in arms:
        arms[arm_name(best)] = best
        finals.update(run_arms(args, [best]))
        table = scores(finals, scale)
    chosen = best_arm(table, list(arms))
    result = {
        "protocol": {
            "seeds": args.seeds,
            "domains": args.domains,
            "steps": args.steps,
            "learning_starts": args.learning_starts,
            "n_states": args.n_states,
            "eval_points": args.eval_points,
            "base": BASE,
            "search": SEARCH,
            "scale": scale,
            "max_loss": MAX_LOSS,
            "cache": relative_to(args.cache, ROOT),
        },
        "arms": {
            name: {
                "settings": arms[name],
                "semdice_kwargs": semdice_kwargs(arms[name]),
                "final_entropy": finals[name],
                **table[name],
            }
            for name in arms
        },
        "best_per_knob": best,
        "chosen": chosen,
        "chosen_settings": arms[chosen],
    }
    save_json(args.output, result)
    plot(result, args.plot)
    print(markdown_table(result))
    print(f"\nchosen: {chosen} -> {json.dumps(semdice_kwargs(arms[chosen]))}")
    print(f"wrote {args.output}, {args.plot}")
    return result


def markdown_table(result: dict[str, Any]) -> str:
    domains = result["protocol"]["domains"]
    lines = ["| arm | " + " | ".join(domains) + " | score | eligible |", "|---|" + "---|" * (len(domains) + 2)]
    for name, arm in sorted(result["arms"].items(), key=lambda item: -item[1]["score"]):
        cells = [f"{np.mean(arm['final_entropy'][d]):.2f} ± {np.std(arm['final_entropy'][d]):.2f}" for d in domains]
        eligible = "yes" if arm["eligible"] else f"no ({min(arm['gain'].values()):+.1f} spreads)"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {arm['score']:+.2f} | {eligible} |")
    return "\n".join(lines)


def plot(result: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    domains = result["protocol"]["domains"]
    names = sorted(result["arms"], key=lambda name: -result["arms"][name]["score"])
    fig, axes = plt.subplots(1, len(domains), figsize=(4.5 * len(domains), 4), squeeze=False)
    for ax, domain in zip(axes[0], domains):
        for position, name in enumerate(names):
            values = result["arms"][name]["final_entropy"][domain]
            ax.bar(position, np.mean(values), color="C1" if name == result["chosen"] else "C0", alpha=0.6)
            ax.scatter([position] * len(values), values, color="black", s=10, zorder=3)
        lows = [min(result["arms"][name]["final_entropy"][domain]) for name in names]
        ax.set_ylim(min(lows) - 2 * result["protocol"]["scale"][domain], None)
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right", fontsize=8)
        ax.set_title(f"{domain}, seeds {result['protocol']['seeds']}")
        ax.set_ylabel(f"final state entropy after {result['protocol']['steps']} steps")
        ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"SEMDICE tuning (chosen, orange: {result['chosen']})")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
