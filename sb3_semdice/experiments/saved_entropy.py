"""
The state entropy of saved pre-trained models: the fine-tuning study's (``<cache>/<fingerprint>/pretrained``) or the
URLB benchmark's ``--save-models``, each measured under the evaluation protocol (``docs/guide/evaluation.rst``) on
its domain's reward-free task, as the benchmark measures its runs: 10 000 states from the policy's stochastic
actions, rollouts seeded ``EVAL_SEED_OFFSET + seed``. A CIC model is measured as it behaves in pre-training (skills
redrawn) and under the skill that fine-tuning fixes.

It answers whether the models that the downstream comparison fine-tunes differ in state entropy as the methods'
own benchmark runs do, at no cost of training.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from sb3_semdice.baselines import APT, CIC
from sb3_semdice.envs import DOMAINS, urlb_env_id
from sb3_semdice.evaluation import DEFAULT_K, DEFAULT_N_STATES
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET
from sb3_semdice.experiments.finetuning.config import SEMDICE_METHOD, model_name
from sb3_semdice.experiments.plotting import pyplot, save_figure
from sb3_semdice.experiments.pretraining import measure_entropy
from sb3_semdice.semdice import SEMDICE

METHOD_CLASSES: dict[str, type[SEMDICE] | type[APT] | type[CIC]] = {SEMDICE_METHOD: SEMDICE, "apt": APT, "cic": CIC}
METHOD_NAMES = {SEMDICE_METHOD: "SEMDICE", "apt": "APT", "cic": "CIC"}
# What a measurement of each method reports, and how tables and figures call it.
FIGURE_LABELS = {"entropy": "as in pre-training", "entropy_finetuning_skill": "fine-tuning skill"}


@dataclass(frozen=True)
class SavedEntropySettings:
    """
    :param models: the folder of the zips
    :param domains: URLB domains
    :param seeds: pre-training seeds
    :param methods: pre-training methods (``semdice``, ``apt``, ``cic``)
    :param n_states: states per measurement
    :param k: the entropy estimator's neighbour
    """

    models: Path
    domains: tuple[str, ...] = DOMAINS
    seeds: tuple[int, ...] = (0, 1, 2)
    methods: tuple[str, ...] = (SEMDICE_METHOD, "apt", "cic")
    n_states: int = DEFAULT_N_STATES
    k: int = DEFAULT_K

    def __post_init__(self) -> None:
        unknown = sorted(set(self.methods) - set(METHOD_CLASSES))
        if unknown:
            raise ValueError(f"unknown methods {unknown}: choose from {sorted(METHOD_CLASSES)}.")
        unknown = sorted(set(self.domains) - set(DOMAINS))
        if unknown:
            raise ValueError(f"unknown domains {unknown}: choose from {list(DOMAINS)}.")
        if not self.seeds:
            raise ValueError("no seeds: pass at least one.")


def saved_model(folder: Path, domain: str, method: str, seed: int) -> Path:
    """
    :return: the model's zip, named as the fine-tuning study names it (SEMDICE's ``<domain>_seed<seed>.zip``) or
        as the URLB benchmark saves it (``<domain>_<method>_seed<seed>.zip``)
    :raises FileNotFoundError: when neither is there, naming both
    """
    names = dict.fromkeys([model_name(domain, seed, method), f"{domain}_{method}_seed{seed}"])
    for name in names:
        path = folder / f"{name}.zip"
        if path.is_file():
            return path
    raise FileNotFoundError(
        f"{folder} has no {' or '.join(f'{name}.zip' for name in names)}: pre-train it (scripts/finetune_study.py, "
        "or scripts/benchmark_urlb.py --save-models), or leave its domain, method or seed out."
    )


def measure_saved_models(settings: SavedEntropySettings) -> dict[str, dict[str, float]]:
    """
    Measure every (domain, method, seed) model, under one progress bar counting measurements.

    :return: per ``<domain>/<method>/seed<seed>``, :func:`~sb3_semdice.experiments.pretraining.measure_entropy`'s
        figures
    :raises FileNotFoundError: before any measurement, for a missing model
    """
    paths = {
        (domain, method, seed): saved_model(settings.models, domain, method, seed)
        for domain in settings.domains
        for method in settings.methods
        for seed in settings.seeds
    }
    results = {}
    with tqdm(total=len(paths), desc="state entropy of saved models", unit="model") as progress:
        for (domain, method, seed), path in paths.items():
            model = METHOD_CLASSES[method].load(path, device="cpu")
            env = gym.make(urlb_env_id(domain, "pretrain"))
            try:
                measure = {"n_states": settings.n_states, "k": settings.k, "seed": EVAL_SEED_OFFSET + seed}
                results[f"{domain}/{method}/seed{seed}"] = measure_entropy(model, env, measure)
            finally:
                env.close()
            progress.update()
    return results


def summarise(results: dict[str, dict[str, float]], settings: SavedEntropySettings) -> dict[str, Any]:
    """
    :return: per domain, each method's figures over the seeds (``seeds``, ``mean``, ``std``), and per other method
        whether SEMDICE's lowest seed is above that method's highest (``semdice_above``: above it by more than the
        seeds' spread); CIC counts under both of its figures
    """
    summary: dict[str, Any] = {}
    for domain in settings.domains:
        figures: dict[str, dict[str, Any]] = {}
        for method in settings.methods:
            for figure in FIGURE_LABELS:
                measured = [results[f"{domain}/{method}/seed{seed}"] for seed in settings.seeds]
                if any(figure not in measurement for measurement in measured):
                    continue
                values = [measurement[figure] for measurement in measured]
                name = method if figure == "entropy" else f"{method} ({FIGURE_LABELS[figure]})"
                figures[name] = {"seeds": values, "mean": float(np.mean(values)), "std": float(np.std(values))}
        entry: dict[str, Any] = {"figures": figures}
        if SEMDICE_METHOD in figures:
            lowest = min(figures[SEMDICE_METHOD]["seeds"])
            entry["semdice_above"] = {
                name: bool(lowest > max(figure["seeds"])) for name, figure in figures.items() if name != SEMDICE_METHOD
            }
        summary[domain] = entry
    return summary


def markdown_table(summary: dict[str, Any]) -> str:
    """:return: one row per domain, one column per figure: mean ± std (nats) and the seeds' values"""
    names = list(dict.fromkeys(name for entry in summary.values() for name in entry["figures"]))
    lines = [f"| domain | {' | '.join(_label(name) for name in names)} |", f"|---|{'---|' * len(names)}"]
    for domain, entry in summary.items():
        cells = []
        for name in names:
            figure = entry["figures"].get(name)
            seeds = ", ".join(f"{value:.1f}" for value in figure["seeds"]) if figure else ""
            cells.append(f"{figure['mean']:.1f} ± {figure['std']:.1f} ({seeds})" if figure else "")
        lines.append(f"| {domain} | {' | '.join(cells)} |")
    return "\n".join(lines)


def plot_summary(summary: dict[str, Any], path: Path) -> None:
    """Draw each domain's figures, a bar at the mean and a dot per seed, to ``path``."""
    plt = pyplot()
    figure, axes = plt.subplots(1, len(summary), figsize=(4.5 * len(summary), 4.2), squeeze=False)
    for ax, (domain, entry) in zip(axes[0], summary.items(), strict=True):
        names = list(entry["figures"])
        for position, name in enumerate(names):
            values = entry["figures"][name]["seeds"]
            ax.bar(position, np.mean(values), color=f"C{position}", alpha=0.5)
            ax.plot([position] * len(values), values, "o", color=f"C{position}")
        ax.set_xticks(range(len(names)), [_label(name) for name in names], rotation=20, ha="right")
        low = min(min(figure["seeds"]) for figure in entry["figures"].values())
        high = max(max(figure["seeds"]) for figure in entry["figures"].values())
        ax.set_ylim(low - 0.15 * (high - low + 1), high + 0.1 * (high - low + 1))
        ax.set_title(domain)
        ax.set_ylabel("state entropy (nats)")
    figure.suptitle("State entropy of the saved pre-trained models\nbar: mean over the seeds, dot: one seed")
    figure.tight_layout()
    save_figure(figure, path, dpi=120)


def _label(name: str) -> str:
    method, _, rest = name.partition(" ")
    return f"{METHOD_NAMES[method]} {rest}".strip()
