"""
The choice of SEMDICE's class defaults (``scripts/tune_semdice.py``): a coordinate search over ``SEARCH`` from ``BASE``
on tuning seeds, apart from those the pre-training benchmark reports, through the benchmark's own runs
(:mod:`sb3_semdice.experiments.pretraining`), shorter than the reported ones. Stage 1 runs the base and each knob's
other values one at a time, stage 2 the combination of each knob's best value; :func:`scores` and :func:`best_arm` say
how arms compare.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sb3_semdice.experiments.grid import GridFailure, relative_to, run_grid
from sb3_semdice.experiments.plotting import pyplot, save_figure
from sb3_semdice.experiments.pretraining import PretrainingSettings, collect, grid_runs, plan_runs

# The seeds the benchmark reports, which no choice here may look at.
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
# {arm name: {domain: final entropy per seed}}
Finals = dict[str, dict[str, list[float]]]


@dataclass(frozen=True)
class TuningProtocol:
    """
    The tuning runs: which, and how long.

    :param seeds: tuning seeds (never the reported ones)
    :param domains: URLB domains
    :param steps: env-step budget of each run
    :param learning_starts: uniform random warm-up steps
    :param n_states: states per entropy evaluation
    :param eval_points: evaluations after step 0
    """

    seeds: list[int]
    domains: list[str]
    steps: int = 10_000
    learning_starts: int = 2000
    n_states: int = 5000
    eval_points: int = 2


def arm_name(settings: dict[str, Any]) -> str:
    """:return: the knobs in which ``settings`` differ from ``BASE``, or ``"base"``"""
    changed = [f"{knob}={value}" for knob, value in settings.items() if BASE[knob] != value]
    return ", ".join(changed) if changed else "base"


def semdice_kwargs(settings: dict[str, Any]) -> dict[str, Any]:
    """:return: the SEMDICE keywords of one arm's settings"""
    kwargs = {knob: value for knob, value in settings.items() if knob not in POLICY_KNOBS}
    kwargs["policy_kwargs"] = {knob: settings[knob] for knob in POLICY_KNOBS}
    return kwargs


def stage_one() -> list[dict[str, Any]]:
    """:return: the base, then every knob's other values one at a time"""
    return [dict(BASE)] + [{**BASE, knob: value} for knob, values in SEARCH.items() for value in values]


def benchmark_settings(protocol: TuningProtocol, settings: dict[str, Any]) -> PretrainingSettings:
    """:return: the benchmark's settings for one arm: its defaults, with the protocol's budget and the arm's SEMDICE"""
    return PretrainingSettings(
        steps=protocol.steps,
        eval_points=protocol.eval_points,
        n_states=protocol.n_states,
        learning_starts=protocol.learning_starts,
        semdice_kwargs=semdice_kwargs(settings),
    )


def run_arms(
    protocol: TuningProtocol, arms: list[dict[str, Any]], cache: Path, workers: int = 1, show_progress: bool = True
) -> Finals:
    """
    Run every arm (one grid, all arms at once), on the benchmark's SEMDICE runs.

    :param cache: the JSON cache of finished runs
    :param workers: runs at a time, on a local Ray (1: serially)
    :return: {arm name: {domain: final entropy per seed}}
    :raises GridFailure: where runs failed every attempt (the others are cached)
    """
    arm_settings = {arm_name(settings): benchmark_settings(protocol, settings) for settings in arms}
    planned = {
        name: plan_runs(settings, protocol.domains, ["semdice"], protocol.seeds)
        for name, settings in arm_settings.items()
    }
    todo = [run for name, plan in planned.items() for run in grid_runs(plan, arm_settings[name], cache)]
    total = sum(len(plan) for plan in planned.values())
    print(f"{len(arms)} arms, {total} runs, {total - len(todo)} cached in {cache}, {len(todo)} to run.")
    with tqdm(total=protocol.steps * len(todo), unit="step", disable=not show_progress, file=sys.stdout) as progress:
        failed = run_grid(todo, cache, progress, workers=workers)
    if failed:
        raise GridFailure(failed)
    finals = {}
    for name, plan in planned.items():
        result = collect(plan, cache)
        finals[name] = {domain: result[domain]["semdice"]["final_entropy"] for domain in protocol.domains}
    return finals


def seed_spread(groups: list[list[float]]) -> float:
    """
    :return: the median over groups of the std over seeds (a median, so that one erratic arm does not set every arm's
        unit); 1.0 with a single seed, where there is no spread
    """
    spreads = [np.std(values, ddof=1) for values in groups if len(values) > 1]
    return float(np.median(spreads)) if spreads else 1.0


def scores(finals: Finals, scale: dict[str, float]) -> dict[str, dict[str, Any]]:
    """:return: each arm's per-domain gain over the base (in units of ``scale``), its mean gain and its eligibility"""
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


def tune(
    protocol: TuningProtocol, cache: Path, root: Path, workers: int = 1, show_progress: bool = True
) -> dict[str, Any]:
    """
    Run the coordinate search and choose.

    :param cache: the JSON cache of finished runs
    :param root: the repository; the result records ``cache`` relative to it when it lies inside
    :param workers: runs at a time, on a local Ray (1: serially)
    :return: the protocol, each arm's settings, per-domain final entropies per seed, gains, score, and the choice
    :raises GridFailure: where runs failed every attempt (the others are cached)
    """
    first = stage_one()
    finals = run_arms(protocol, first, cache, workers, show_progress)
    scale = {domain: seed_spread([arm[domain] for arm in finals.values()]) for domain in protocol.domains}
    table = scores(finals, scale)
    # Stage 2: each knob at its best value (the base's if no change beat it).
    best = {}
    for knob, values in SEARCH.items():
        by_name = {arm_name({**BASE, knob: value}): value for value in [BASE[knob], *values]}
        best[knob] = by_name[best_arm(table, list(by_name))]
    arms = {arm_name(settings): settings for settings in first}
    if arm_name(best) not in arms:
        arms[arm_name(best)] = best
        finals.update(run_arms(protocol, [best], cache, workers, show_progress))
        table = scores(finals, scale)
    chosen = best_arm(table, list(arms))
    return {
        "protocol": {
            "seeds": protocol.seeds,
            "domains": protocol.domains,
            "steps": protocol.steps,
            "learning_starts": protocol.learning_starts,
            "n_states": protocol.n_states,
            "eval_points": protocol.eval_points,
            "base": BASE,
            "search": SEARCH,
            "scale": scale,
            "max_loss": MAX_LOSS,
            "cache": relative_to(cache, root),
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


def markdown_table(result: dict[str, Any]) -> str:
    """:return: each arm's final entropy per domain (mean ± std over seeds), score and eligibility, best first"""
    domains = result["protocol"]["domains"]
    lines = ["| arm | " + " | ".join(domains) + " | score | eligible |", "|---|" + "---|" * (len(domains) + 2)]
    for name, arm in sorted(result["arms"].items(), key=lambda item: -item[1]["score"]):
        cells = [f"{np.mean(arm['final_entropy'][d]):.2f} ± {np.std(arm['final_entropy'][d]):.2f}" for d in domains]
        eligible = "yes" if arm["eligible"] else f"no ({min(arm['gain'].values()):+.1f} spreads)"
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {arm['score']:+.2f} | {eligible} |")
    return "\n".join(lines)


def plot_arms(result: dict[str, Any], path: Path) -> None:
    """Draw each arm's final entropy per domain to ``path``: bars of the mean, seeds as dots, the chosen in orange."""
    plt = pyplot()
    domains = result["protocol"]["domains"]
    names = sorted(result["arms"], key=lambda name: -result["arms"][name]["score"])
    fig, axes = plt.subplots(1, len(domains), figsize=(4.5 * len(domains), 4), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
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
    save_figure(fig, path, dpi=120)
