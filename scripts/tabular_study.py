"""Tabular study: exact state entropy versus number of collected trajectories on random MDPs.

The paper's tabular experiment (:mod:`sb3_semdice.experiments.tabular`): every method starts from the uniform policy
and, after each trajectory it collects in the true MDP, updates its policy on the maximum-likelihood MDP of all of its
data; at log-spaced checkpoints the exact entropy of its policy's discounted state occupancy in the true MDP is
recorded. Writes ``tabular_study.json`` and ``tabular_study.png`` into ``--out-dir`` and prints a summary table.

Usage: python scripts/tabular_study.py [--seeds 5] [--trajectories 1000] [--states 20] [--alpha 1e-3]
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from sb3_semdice.experiments.tabular import LABELS, TabularStudyConfig, run_study, summary_table, write_study


def parse_args(argv: list[str] | None) -> tuple[TabularStudyConfig, Path]:
    """:return: the study's configuration, and the folder to write into"""
    defaults = TabularStudyConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=defaults.seeds, help="number of random MDPs (seeds 0..n-1)")
    parser.add_argument(
        "--trajectories", type=int, default=defaults.trajectories, help="trajectories collected per method"
    )
    parser.add_argument(
        "--checkpoints", type=int, default=defaults.checkpoints, help="number of log-spaced evaluation points"
    )
    parser.add_argument("--states", type=int, default=defaults.states)
    parser.add_argument("--actions", type=int, default=defaults.actions)
    parser.add_argument("--gamma", type=float, default=defaults.gamma)
    parser.add_argument(
        "--successors", type=int, default=defaults.successors, help="next states per (s, a) of the random MDP"
    )
    parser.add_argument(
        "--concentration", type=float, default=defaults.concentration, help="Dirichlet concentration of transitions"
    )
    parser.add_argument("--alpha", type=float, default=defaults.alpha, help="SEMDICE regularisation strength")
    parser.add_argument("--f", default=defaults.f, choices=("soft_chisq", "chisq", "kl"))
    parser.add_argument(
        "--smoothing", type=float, default=defaults.smoothing, help="uniform mass mixed into SEMDICE's d_D"
    )
    parser.add_argument(
        "--temperature", type=float, default=defaults.temperature, help="soft / softmax baselines' temperature"
    )
    parser.add_argument(
        "--maxent-smoothing", type=float, default=defaults.maxent_smoothing, help="MaxEnt's entropy smoothing sigma"
    )
    parser.add_argument(
        "--maxent-step-size",
        type=float,
        default=defaults.maxent_step_size,
        help="MaxEnt's Frank-Wolfe step (default: 2 / (k + 2))",
    )
    parser.add_argument("--methods", nargs="+", default=defaults.methods, choices=list(LABELS))
    parser.add_argument("--out-dir", type=Path, default=Path(__file__).resolve().parents[1] / "benchmarks")
    args = vars(parser.parse_args(argv))
    out_dir = args.pop("out_dir")
    return TabularStudyConfig(**args), out_dir


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """
    Run the study, write ``tabular_study.json`` and ``tabular_study.png`` into ``--out-dir`` and
    print the summary table.

    :param argv: command-line arguments (``sys.argv[1:]`` when None)
    :return: the results dict written to the JSON file
    """
    config, out_dir = parse_args(argv)
    results = run_study(config)
    write_study(results, out_dir)
    print(summary_table(results))
    print(f"runtime: {results['runtime_s']:.1f} s")
    return results


if __name__ == "__main__":
    main()
