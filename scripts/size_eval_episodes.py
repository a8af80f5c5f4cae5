"""How many episodes the fine-tuning study's evaluations need per domain, so that repeated evaluations agree.

Each domain's deterministic actors (the pre-trained SEMDICE actor of ``--pretrained-dir`` and SAC's untrained actor)
are evaluated for ``--episodes`` episodes on each task; from the spread of their returns follows the episode count at
which two evaluations of one unchanged actor agree within ``--tolerance`` of its mean
(``sb3_semdice.experiments.eval_sizing``). Writes a JSON and a figure of the per-episode returns.

Usage::

    OMP_NUM_THREADS=1 python scripts/size_eval_episodes.py --pretrained-dir runs/urlb_pretrain_models --seed 100
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from sb3_semdice.envs import DOMAINS
from sb3_semdice.experiments.eval_sizing import DEFAULT_TOLERANCE, size_domain
from sb3_semdice.experiments.grid import save_json
from sb3_semdice.experiments.plotting import pyplot, save_figure


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=list(DOMAINS), choices=DOMAINS)
    parser.add_argument(
        "--pretrained-dir", type=Path, help="<domain>_semdice_seed<seed>.zip models (else: untrained only)"
    )
    parser.add_argument("--seed", type=int, default=100, help="a tuning seed: the models' and the evaluations'")
    parser.add_argument("--episodes", type=int, default=30, help="episodes per actor and task")
    parser.add_argument("--net-width", type=int, default=256)
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/eval_episodes.json"))
    parser.add_argument("--figure", type=Path, default=Path("benchmarks/eval_episodes.png"))
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error("--episodes must be at least 2 (a spread needs two returns).")
    if not args.tolerance > 0:
        parser.error("--tolerance must be > 0.")
    results = {"seed": args.seed, "episodes": args.episodes, "tolerance": args.tolerance, "domains": {}}
    for domain in args.domains:
        model = None
        if args.pretrained_dir is not None:
            model = args.pretrained_dir / f"{domain}_semdice_seed{args.seed}.zip"
            if not model.exists():
                parser.error(f"--pretrained-dir has no {model.name}.")
        sized = size_domain(domain, model, args.episodes, args.seed, args.net_width, args.tolerance)
        results["domains"][domain] = sized
        print(f"{domain}: {sized['episodes_needed']} episodes per evaluation")
        for name, entry in sized["actors"].items():
            print(f"  {name}: {entry['mean']:.1f} ± {entry['std']:.1f} -> {entry['episodes_needed']}")
    save_json(args.out, results)
    plot(results, args.figure)
    print(f"Wrote {args.out} and {args.figure}")
    return results


def plot(results: dict, path: Path) -> None:
    """One panel per domain: each actor's per-episode returns on each task, with the episodes it needs."""
    plt = pyplot()
    domains = results["domains"]
    figure, axes = plt.subplots(1, len(domains), figsize=(5 * len(domains), 4), squeeze=False)
    for axis, (domain, sized) in zip(axes[0], domains.items(), strict=True):
        names = list(sized["actors"])
        for position, name in enumerate(names):
            returns = np.asarray(sized["actors"][name]["returns"])
            axis.scatter(np.full(returns.size, position), returns, s=8, alpha=0.5)
        axis.set_xticks(range(len(names)))
        labels = [f"{name}\nn={sized['actors'][name]['episodes_needed']}" for name in names]
        axis.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        axis.set_title(f"{domain}: {sized['episodes_needed']} episodes needed")
        axis.set_ylabel("episode return")
    figure.tight_layout()
    save_figure(figure, path, dpi=100)


if __name__ == "__main__":
    main()
