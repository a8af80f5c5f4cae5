"""
Throughput of SEMDICE against SB3's SAC: environment steps per second with updates.

Both algorithms run on the same env, walker-walk through Shimmy with its observation
flattened (``urlb/walker-walk-v0``: SB3's own ``CombinedExtractor`` and ``DictReplayBuffer``
both fail on the scalar ``height`` entry of Shimmy's Dict observation), with the same
actor/critic ``net_arch``, batch size, ``train_freq`` and ``gradient_steps``, and are measured
in alternating rounds within one process so that machine load affects both alike.

    python scripts/bench_throughput.py                 # batch 256 and 1024, hidden 256
    python scripts/bench_throughput.py --batch-sizes 256 --steps 2000 --rounds 5

Writes ``benchmarks/throughput.json`` and ``benchmarks/throughput.png`` and prints the table.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch as th  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from tqdm import tqdm  # noqa: E402

import sb3_semdice.envs  # noqa: E402,F401
from sb3_semdice import SEMDICE  # noqa: E402

ALGORITHMS = {"SAC": SAC, "SEMDICE": SEMDICE}


def build(name: str, env_id: str, hidden: int, batch_size: int, train_freq: int, gradient_steps: int, seed: int):
    """One model per algorithm, warmed up past ``learning_starts`` so that every measured step updates."""
    policy_kwargs: dict = dict(net_arch=[hidden, hidden])
    if name == "SEMDICE":
        policy_kwargs["state_net_arch"] = [hidden, hidden]
    model = ALGORITHMS[name](
        "MlpPolicy",
        gym.make(env_id),
        batch_size=batch_size,
        learning_starts=batch_size,
        train_freq=train_freq,
        gradient_steps=gradient_steps,
        policy_kwargs=policy_kwargs,
        seed=seed,
        device="cpu",
    )
    model.learn(batch_size + 50)
    return model


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="urlb/walker-walk-v0")
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--train-freq", type=int, default=1)
    parser.add_argument("--gradient-steps", type=int, default=1)
    parser.add_argument("--steps", type=int, default=300, help="env steps per measured round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--threads", type=int, default=th.get_num_threads())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/throughput.json"))
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)

    results = []
    for batch_size in args.batch_sizes:
        models = {
            name: build(name, args.env, args.hidden, batch_size, args.train_freq, args.gradient_steps, args.seed)
            for name in ALGORITHMS
        }
        rates: dict[str, list[float]] = {name: [] for name in ALGORITHMS}
        for _ in tqdm(range(args.rounds), desc=f"batch {batch_size}"):
            for name, model in models.items():
                rates[name].append(steps_per_second(model, args.steps))
        ratios = [semdice / sac for semdice, sac in zip(rates["SEMDICE"], rates["SAC"])]
        results.append(
            dict(
                batch_size=batch_size,
                steps_per_second=rates,
                median_steps_per_second={name: float(np.median(values)) for name, values in rates.items()},
                ratio_per_round=ratios,
                ratio=float(np.median(rates["SEMDICE"]) / np.median(rates["SAC"])),
            )
        )

    report = dict(
        config=dict(vars(args), out=str(args.out), torch=th.__version__, machine=platform.processor() or platform.machine()),
        results=results,
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    plot(report, args.out.with_suffix(".png"))
    print(f"\n{args.env}, net [{args.hidden}, {args.hidden}], train_freq {args.train_freq}, "
          f"gradient_steps {args.gradient_steps}, {args.threads} torch thread(s), {args.rounds} rounds of {args.steps} steps")
    print("| batch | SAC steps/s | SEMDICE steps/s | SEMDICE/SAC (median; per-round range) |")
    print("|---|---|---|---|")
    for row in results:
        median = row["median_steps_per_second"]
        print(
            f"| {row['batch_size']} | {median['SAC']:.1f} | {median['SEMDICE']:.1f} | "
            f"{row['ratio']:.2f} ({min(row['ratio_per_round']):.2f}-{max(row['ratio_per_round']):.2f}) |"
        )
    return report


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = report["results"]
    fig, ax = plt.subplots(figsize=(6, 4))
    width = 0.38
    for offset, name in ((-width / 2, "SAC"), (width / 2, "SEMDICE")):
        positions = np.arange(len(results)) + offset
        values = [row["steps_per_second"][name] for row in results]
        ax.bar(positions, [np.median(v) for v in values], width, label=name,
               yerr=[[np.median(v) - min(v) for v in values], [max(v) - np.median(v) for v in values]], capsize=4)
    for index, row in enumerate(results):
        top = max(max(values) for values in row["steps_per_second"].values())
        ax.text(index, top * 1.05, f"ratio {row['ratio']:.2f}", ha="center")
    ax.set_xticks(np.arange(len(results)), [f"batch {row['batch_size']}" for row in results])
    config = report["config"]
    ax.set_ylabel("env steps / s (with updates)")
    ax.set_title(f"{config['env']}, hidden {config['hidden']}, {config['threads']} thread(s)")
    ax.legend(loc="lower left")
    ax.margins(y=0.15)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
