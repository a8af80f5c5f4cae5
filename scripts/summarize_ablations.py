"""
Table and bar chart of the single-seed SEMDICE ablations in ``benchmarks/ablations/``.

Each ablation is one output file of ``scripts/benchmark_urlb.py`` (``--output``), named
``<domain>_<setting>.json``; this reads the SEMDICE settings each one ran with from its ``config``,
so the table says what was run, not what a file name claims. ``--reference`` adds rows from the
main benchmark's output (same budget, same seed) for comparison.

    python scripts/summarize_ablations.py
    python scripts/summarize_ablations.py --reference benchmarks/urlb_pretrain_10k.json

Writes ``benchmarks/ablations.png`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
# SEMDICE's settings before a flag existed, so that older files read right.
DEFAULT_SETTINGS = {"alpha": "0.5", "semdice_ent_coef": "auto", "initial_state": "data", "knn_standardize": False}


def semdice_settings(config: dict[str, Any]) -> dict[str, Any]:
    """The SEMDICE settings of one benchmark run that differ from the class defaults."""
    settings = {name: config.get(name, default) for name, default in DEFAULT_SETTINGS.items()}
    extra = dict(config.get("semdice_kwargs", {}))
    # Policy keywords count one by one; the benchmark's own network sizes are no ablation.
    for name, value in extra.pop("policy_kwargs", {}).items():
        if not (name in ("net_arch", "state_net_arch") and value == config.get("net_arch")):
            extra[name] = value
    settings.update(extra)
    return {name: value for name, value in settings.items() if str(value) != str(DEFAULT_SETTINGS.get(name))}


def label(settings: dict[str, Any]) -> str:
    return (
        ", ".join(f"{name.removeprefix('semdice_')}={value}" for name, value in sorted(settings.items())) or "defaults"
    )


def rows_of(path: Path, methods: tuple[str, ...]) -> list[dict[str, Any]]:
    """One row per (domain, method) of a benchmark output file, for the given seed-0 runs."""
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
                    "file": str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path),
                }
            )
    return rows


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--folder", type=Path, default=ROOT / "benchmarks" / "ablations")
    parser.add_argument("--reference", type=Path, nargs="*", default=[], help="benchmark outputs to add for comparison")
    parser.add_argument("--plot", type=Path, default=ROOT / "benchmarks" / "ablations.png")
    args = parser.parse_args(argv)
    files = sorted(args.folder.glob("*.json"))
    if not files:
        raise SystemExit(f"error: no ablation files in {args.folder}")
    rows = [row for path in files for row in rows_of(path, ("semdice",))]
    rows += [row for path in args.reference for row in rows_of(path, ("semdice", "apt", "random"))]
    rows.sort(key=lambda row: (row["domain"], row["method"] != "semdice", -row["final"]))

    print("| domain | method | setting | steps | final entropy | best after learning starts | step 0 | file |")
    print("|---|---|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['domain']} | {row['method']} | {row['setting']} | {row['steps']} | {row['final']:.1f} | "
            f"{row['best']:.1f} | {row['untrained']:.1f} | `{row['file']}` |"
        )

    domains = sorted({row["domain"] for row in rows})
    fig, axes = plt.subplots(1, len(domains), figsize=(7 * len(domains), 0.45 * len(rows) + 1.5), squeeze=False)
    for ax, domain in zip(axes[0], domains):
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
    args.plot.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.plot, dpi=110)
    plt.close(fig)
    print(f"\nwrote {args.plot}")
    return rows


if __name__ == "__main__":
    main()
