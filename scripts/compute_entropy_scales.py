"""
Compute the fixed per-domain observation scales of the state-entropy protocol and write
``sb3_semdice/data/entropy_scales.json``.

For each domain, the uniform random policy is rolled out on the domain's reward-free pre-training
environment (``urlb/<domain>-pretrain-v0``) for ``--episodes`` complete episodes from reset (seed
``--seed``); the scale of observation dimension i is the standard deviation of that dimension over
all the observations the policy acted on. The file also records, as a reference point, the
random policy's state entropy under the default protocol (10 000 states, k = 12) with a different
seed, in the new units.

Usage: ``MUJOCO_GL=disable python scripts/compute_entropy_scales.py [--domains walker quadruped jaco]``
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import numpy as np

from sb3_semdice.common.files import atomic_write_text
from sb3_semdice.envs import EPISODE_STEPS, urlb_env_id
from sb3_semdice.evaluation import DEFAULT_K, DEFAULT_N_STATES, collect_states, state_entropy

OUTPUT = Path(__file__).resolve().parents[1] / "sb3_semdice" / "data" / "entropy_scales.json"
# A dimension the random policy never moves keeps unit scale instead of an infinite one.
MIN_STD = 1e-6


def domain_entry(domain: str, episodes: int, seed: int, eval_seed: int) -> dict:
    env_id = urlb_env_id(domain, "pretrain")
    start = time.perf_counter()
    states = collect_states(None, env_id, n_states=episodes * EPISODE_STEPS[domain], seed=seed)
    std = states.std(axis=0)
    scale = np.where(std > MIN_STD, std, 1.0)
    random_entropy = state_entropy(None, env_id, n_states=DEFAULT_N_STATES, k=DEFAULT_K, scale=scale, seed=eval_seed)
    print(
        f"{domain}: {states.shape[1]}-D, {len(states)} states, scale in [{scale.min():.3g}, {scale.max():.3g}], "
        f"random-policy entropy {random_entropy:.3f} nats ({time.perf_counter() - start:.0f} s)"
    )
    return {
        "env_id": env_id,
        "obs_dim": int(states.shape[1]),
        "scale": [float(f"{value:.6g}") for value in scale],
        "random_policy_entropy": {
            "value": round(random_entropy, 4),
            "n_states": DEFAULT_N_STATES,
            "k": DEFAULT_K,
            "seed": eval_seed,
        },
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped", "jaco"])
    parser.add_argument("--episodes", type=int, default=20, help="random-policy episodes per domain")
    parser.add_argument("--seed", type=int, default=0, help="seed of the scale rollouts")
    parser.add_argument("--eval-seed", type=int, default=1, help="seed of the reference random-policy entropy")
    parser.add_argument("--output", type=Path, default=OUTPUT)
    args = parser.parse_args(argv)

    data = {
        "description": (
            "Per-domain observation scales of sb3_semdice.evaluation.state_entropy: observations are divided "
            "by these before the Kozachenko-Leonenko estimate. Made by scripts/compute_entropy_scales.py."
        ),
        "protocol": {
            "policy": "uniform random",
            "statistic": "per-dimension standard deviation of the observations s_0..s_{T-1} of complete episodes",
            "episodes": args.episodes,
            "seed": args.seed,
            "min_std": MIN_STD,
        },
        "domains": {domain: domain_entry(domain, args.episodes, args.seed, args.eval_seed) for domain in args.domains},
    }
    atomic_write_text(args.output, json.dumps(data, indent=1) + "\n")
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
