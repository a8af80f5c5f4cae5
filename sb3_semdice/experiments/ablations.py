"""
The single-seed SEMDICE ablations: each one an output file of the pre-training benchmark
(``scripts/benchmark_urlb.py --output``), whose ``config`` says which SEMDICE settings it ran with.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from sb3_semdice.experiments.plotting import pyplot, save_figure

# SEMDICE's settings before a flag existed, so that older files read right.
DEFAULT_SETTINGS = {"alpha": "0.5", "semdice_ent_coef": "auto", "initial_state": "data", "knn_standardize": False}


def semdice_settings(config: dict[str, Any]) -> dict[str, Any]:
    """:return: the SEMDICE settings of one benchmark run that differ from the class defaults"""
    settings = {name: config.get(name, default) for name, default in DEFAULT_SETTINGS.items()}
    extra = dict(config.get("semdice_kwargs", {}))
    # Policy keywords count one by one; the benchmark's own network sizes are no ablation.
    for name, value in extra.pop("policy_kwargs", {}).items():
        if not (name in ("net_arch", "state_net_arch") and value == config.get("net_arch")):
            extra[name] = value
    settings.update(extra)
    return {name: value for name, value in settings.items() if str(value) != str(DEFAULT_SETTINGS.get(name))}


def label(settings: dict[str, Any]) -> str:
    """:return: the settings as ``name=value``, sorted by name, or ``"defaults"``"""
    return (
        ", ".join(f"{name.removeprefix('semdice_')}={value}" for name, value in sorted(settings.items())) or "defaults"
    )


def rows_of(path: Path, methods: tuple[str, ...], root: Path) -> list[dict[str, Any]]:
    """
    :param path: a benchmark output file
    :param methods: the methods to read from it
    :param root: the repository; a file inside it is named relative to it
    :return: one row per (domain, method) of the file, for its seed-0 runs: the setting, the budget, and the entropy
        at step 0, at the end and at its best after learning starts
    """
    result = json.loads(path.read_text())
    config = result["config"]
    rows = []
    for domain in config["domains"]:
        for method in methods:
            if method not in result.get(domain, {}):
                continue
            data = result[domain][method]
            curve = np.array(data["entropy"])[:, 0]
            # The first evaluations can predate learning: the untrained actor, not the method.
            learned = curve[np.array(data["steps"]) > config["learning_starts"]]
            rows.append(
                {
                    "domain": domain,
                    "method": method,
                    "setting": label(semdice_settings(config)) if method == "semdice" else "(baseline)",
                    "steps": config["steps"],
                    "untrained": float(curve[0]),
                    "final": float(curve[-1]),
                    "best": float(learned.max()),
                    "file": str(path.relative_to(root)) if path.is_relative_to(root) else str(path),
                }
            )
    return rows


def plot_ablations(rows: list[dict[str, Any]], path: Path) -> None:
    """Draw the rows to ``path``: one panel per domain, a bar of each row's final entropy with its best and step 0."""
    plt = pyplot()
    domains = sorted({row["domain"] for row in rows})
    fig, axes = plt.subplots(1, len(domains), figsize=(7 * len(domains), 0.45 * len(rows) + 1.5), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
        mine = [row for row in rows if row["domain"] == domain][::-1]
        names = [f"{row['method']}: {row['setting']} ({row['steps']:,} steps)" for row in mine]
        colours = ["tab:blue" if row["method"] == "semdice" else "tab:gray" for row in mine]
        ax.barh(names, [row["final"] for row in mine], color=colours)
        ax.scatter(
            [row["best"] for row in mine], names, color="black", marker="|", s=120, label="best after learning starts"
        )
        ax.scatter(
            [row["untrained"] for row in mine], names, color="tab:red", marker="x", label="untrained actor (step 0)"
        )
        low = min(min(row["final"], row["untrained"]) for row in mine)
        ax.set_xlim(left=low - 0.05 * abs(low) - 1)
        ax.set_xlabel("state entropy of the policy, seed 0 (nats, scaled units)")
        ax.set_title(f"{domain}: single-seed ablations")
        ax.legend(loc="lower right")
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
