"""
Reward-free pre-training on URLB: SEMDICE vs APT (SAC on a particle-based intrinsic reward) vs the
uniform random policy, measured by the state entropy of the policy (DESIGN.md §5).

Every learning method gets the same network sizes, batch size, learning rate, warm-up, update
frequency and env-step budget. The policy's state entropy (``sb3_semdice.evaluation.state_entropy``:
stochastic policy, ``--n-states`` states of complete episodes, k-NN estimate in the shipped per-domain
units) is measured at step 0 and after every 1/``--eval-points`` of the budget. The random policy does
not change, so it is measured once per seed and its curve is flat.

Each finished run (domain, method, seed, configuration) is cached in ``--cache`` at once, so an
interrupted benchmark resumes where it stopped and a re-run with the same flags only re-plots.
Processes running different domains or methods may share one cache (each merges its runs in under a file lock).
Every run is a task of ``sb3_semdice.experiments.grid``: serial by default, on a local Ray with ``--workers N``, on a Ray
cluster with ``--ray-address``; a run that fails twice is reported and the script exits non-zero.

jaco's episodes have 250 steps, walker's and quadruped's 1000: every evaluation uses ``--n-states`` states of
complete episodes whatever their length, so the protocol is the same on every domain.

Outputs:

* ``--output`` (``benchmarks/urlb_pretrain.json``)::

    {"config": {...the flags...},
     "<domain>": {"<method>": {"steps": [0, ...],                   # env steps of the evaluations
                               "entropy": [[seed values] per step],  # entropy[i][j]: step i, seed j
                               "final_entropy": [per seed],          # = entropy[-1]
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
import copy
import hashlib
import json
import numbers
import os
import sys
import time
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any, NamedTuple

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym
import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from tqdm import tqdm

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT
from sb3_semdice.envs import urlb_env_id
from sb3_semdice.evaluation import state_entropy
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET, semdice_defaults
from sb3_semdice.experiments.grid import (
    GridRun,
    check_backend,
    failure_message,
    load_json,
    relative_to,
    run_grid,
    save_json,
)
from sb3_semdice.semdice.policies import DEFAULT_NET_ARCH

DOMAINS = ("walker", "quadruped", "jaco")
METHODS = ("semdice", "apt", "random")
ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.ArgumentDefaultsHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=50_000, help="env-step budget of each run")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--domains", nargs="+", choices=DOMAINS, default=list(DOMAINS))
    parser.add_argument("--methods", nargs="+", choices=METHODS, default=list(METHODS))
    parser.add_argument(
        "--eval-points", type=int, default=10, help="evaluations after step 0 (every budget/eval-points steps)"
    )
    parser.add_argument("--n-states", type=int, default=10_000, help="states per entropy evaluation")
    parser.add_argument("--entropy-k", type=int, default=12, help="neighbour of the entropy estimator")
    # The budget, the same for SEMDICE and APT.
    parser.add_argument("--learning-starts", type=int, default=5000, help="uniform random warm-up steps")
    parser.add_argument("--train-freq", type=int, default=2, help="env steps per gradient update")
    # SEMDICE: its class defaults, unless told otherwise.
    parser.add_argument(
        "--semdice-kwargs",
        type=json.loads,
        default={},
        help="SEMDICE keywords that replace its class defaults, as JSON (e.g. '{\"ent_coef\": 1.0}')",
    )
    # APT: SAC's settings, given explicitly so that its runs are cached under them. SEMDICE's class defaults are the
    # same (checked below), so the two methods learn with equal networks, batches and learning rates.
    parser.add_argument("--net-arch", type=int, nargs="+", default=[256, 256], help="APT's hidden sizes")
    parser.add_argument("--batch-size", type=int, default=256, help="APT's batch size")
    parser.add_argument("--learning-rate", type=float, default=3e-4, help="APT's learning rate")
    parser.add_argument("--gamma", type=float, default=0.99, help="APT's discount")
    parser.add_argument("--apt-knn-k", type=int, default=12, help="APT's k nearest neighbours")
    parser.add_argument("--apt-kwargs", type=json.loads, default={}, help="further APT / SAC keywords, as JSON")
    # Running.
    parser.add_argument("--device", default="cpu")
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
        default=None,
        help="folder for each trained model, <domain>_<method>_seed<seed>.zip; cached runs whose model it lacks run again",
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
    if not isinstance(args.semdice_kwargs, dict):
        parser.error(f"--semdice-kwargs must be a JSON object of SEMDICE keywords, got {args.semdice_kwargs!r}.")
    if "semdice" in args.methods and "apt" in args.methods:
        for problem in unmatched_settings(args):
            parser.error(
                f"{problem}: pass the same value to both (--semdice-kwargs and the APT flag), or the comparison is unfair."
            )
    return args


def unmatched_settings(args: argparse.Namespace) -> list[str]:
    """:return: each network or optimisation setting in which SEMDICE (class defaults + ``--semdice-kwargs``) and APT differ"""
    defaults = semdice_defaults()
    semdice, policy = defaults["SEMDICE"], defaults["SEMDICEPolicy"]
    semdice.update(args.semdice_kwargs)
    policy.update(args.semdice_kwargs.get("policy_kwargs", {}))
    arch = DEFAULT_NET_ARCH if policy["net_arch"] is None else policy["net_arch"]
    state_arch = DEFAULT_NET_ARCH if policy["state_net_arch"] is None else policy["state_net_arch"]
    pairs = {
        "batch_size": (semdice["batch_size"], args.batch_size),
        "learning_rate": (semdice["learning_rate"], args.learning_rate),
        "gamma": (semdice["gamma"], args.gamma),
        "net_arch": (list(arch), args.net_arch),
        "state_net_arch": (list(state_arch), args.net_arch),
    }
    return [
        f"SEMDICE's {name} is {mine!r}, APT's {theirs!r}" for name, (mine, theirs) in pairs.items() if mine != theirs
    ]


def shared_config(args: argparse.Namespace) -> dict[str, Any]:
    """Settings every run's result depends on."""
    return {
        "steps": args.steps,
        "eval_points": args.eval_points,
        "n_states": args.n_states,
        "entropy_k": args.entropy_k,
    }


def method_config(args: argparse.Namespace, method: str) -> dict[str, Any]:
    """The model's keyword arguments (JSON-able); empty for the random policy."""
    if method == "random":
        return {}
    common = {
        "learning_rate": args.learning_rate,
        "buffer_size": args.steps,
        "batch_size": args.batch_size,
        "learning_starts": args.learning_starts,
        "train_freq": args.train_freq,
        "gradient_steps": 1,
        "gamma": args.gamma,
    }
    if method == "semdice":
        # Only the budget: everything else is SEMDICE's class defaults, or what --semdice-kwargs replaces.
        budget = ("buffer_size", "learning_starts", "train_freq", "gradient_steps")
        kwargs = {**{key: common[key] for key in budget}, **args.semdice_kwargs}
    else:
        kwargs = {**common, "knn_k": args.apt_knn_k, "policy_kwargs": {"net_arch": args.net_arch}, **args.apt_kwargs}
    return kwargs


def run_key(domain: str, method: str, seed: int, config: dict[str, Any]) -> str:
    digest = hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    return f"{domain}/{method}/seed{seed}/{digest}"


class _TrainStats(BaseCallback):
    """
    Means of the ``train/*`` values (SEMDICE's and SAC's diagnostics) over the updates since the last
    ``pop``; read at each rollout start, right after the previous rollout's update recorded them.
    """

    def __init__(self) -> None:
        super().__init__()
        self.sums: dict[str, float] = defaultdict(float)
        self.counts: dict[str, int] = defaultdict(int)

    def _on_rollout_start(self) -> None:
        for key, value in self.logger.name_to_value.items():
            if key.startswith("train/") and key != "train/n_updates" and isinstance(value, numbers.Real):
                self.sums[key] += float(value)
                self.counts[key] += 1

    def _on_step(self) -> bool:
        return True

    def pop(self) -> dict[str, float]:
        means = {key: total / self.counts[key] for key, total in self.sums.items()}
        self.sums.clear()
        self.counts.clear()
        return means


def run_one(
    domain: str, method: str, seed: int, args: argparse.Namespace, config: dict[str, Any], progress: tqdm
) -> dict[str, Any]:
    """Pre-train one method on one domain with one seed, evaluating along the way."""
    env_id = urlb_env_id(domain, "pretrain")
    eval_seed = EVAL_SEED_OFFSET + seed
    chunk = args.steps // args.eval_points
    steps = [i * chunk for i in range(args.eval_points + 1)]
    measure = dict(n_states=args.n_states, k=args.entropy_k, seed=eval_seed)
    eval_seconds = train_seconds = 0.0

    if method == "random":
        start = time.perf_counter()
        entropy = state_entropy("random", env_id, **measure)
        eval_seconds = time.perf_counter() - start
        progress.update(args.steps)
        return {"config": config, "steps": steps, "entropy": [entropy] * len(steps), "eval_seconds": eval_seconds}

    algo = SEMDICE if method == "semdice" else APT
    env = gym.make(env_id)
    eval_env = gym.make(env_id)
    # A copy: SB3 writes into the policy_kwargs it is given (use_sde), which would change the recorded config.
    model = algo("MlpPolicy", env, seed=seed, device=args.device, **copy.deepcopy(config["model"]))
    train_stats = _TrainStats()
    entropies, history = [], []
    try:
        for i, step in enumerate(steps):
            if i > 0:
                start = time.perf_counter()
                with warnings.catch_warnings():
                    if args.steps > model.learning_starts:
                        # A chunk may end inside the warm-up; SEMDICE's warning is for a run that never updates.
                        warnings.filterwarnings(
                            "ignore", message="total_timesteps=.*before any update", category=UserWarning
                        )
                    model.learn(chunk, callback=train_stats, reset_num_timesteps=i == 1)
                train_seconds += time.perf_counter() - start
                progress.update(chunk)
                history.append({"step": step, **train_stats.pop()})
            start = time.perf_counter()
            entropies.append(state_entropy(model, eval_env, **measure))
            eval_seconds += time.perf_counter() - start
            progress.set_postfix_str(f"{domain}/{method}/seed{seed} step {step}: H={entropies[-1]:.2f}")
        if args.save_models is not None:
            model.save(model_path(args.save_models, domain, method, seed))
    finally:
        env.close()
        eval_env.close()
    return {
        "config": config,
        "steps": steps,
        "entropy": entropies,
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        "steps_per_second": args.steps / train_seconds,
        "diagnostics": history,
    }


def model_path(folder: Path, domain: str, method: str, seed: int) -> Path:
    """:return: where ``--save-models`` keeps the model of one run"""
    return folder / f"{domain}_{method}_seed{seed}.zip"


def needs_run(args: argparse.Namespace, cache: dict[str, Any], key: str, domain: str, method: str, seed: int) -> bool:
    """
    :return: whether a run must be done: it is not cached, ``--rerun`` asks for it, or ``--save-models`` wants its
        model and the folder lacks it (the cache keeps results, not models, e.g. in a fresh clone)
    """
    if args.rerun or key not in cache:
        return True
    wants_model = args.save_models is not None and method != "random"
    return wants_model and not model_path(args.save_models, domain, method, seed).exists()


def aggregate(
    runs: dict[tuple[str, str], list[tuple[int, dict[str, Any]]]], args: argparse.Namespace
) -> dict[str, Any]:
    """The output schema: {domain: {method: {steps, entropy[step][seed], final_entropy[seed], ...}}}."""
    # Paths relative to the repository, so that the JSON does not record the folders of the machine that wrote it.
    config = {key: relative_to(value, ROOT) if isinstance(value, Path) else value for key, value in vars(args).items()}
    result: dict[str, Any] = {"config": config}
    for (domain, method), seeded in runs.items():
        curves = np.array([run["entropy"] for _, run in seeded])  # [seed, step]
        result.setdefault(domain, {})[method] = {
            "steps": seeded[0][1]["steps"],
            "entropy": curves.T.tolist(),
            "final_entropy": curves[:, -1].tolist(),
            "seeds": [seed for seed, _ in seeded],
            "steps_per_second": [run.get("steps_per_second") for _, run in seeded],
        }
    return result


def plot(result: dict[str, Any], domains: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(domains), figsize=(5.5 * len(domains), 4), squeeze=False)
    for ax, domain in zip(axes[0], domains):
        for method, data in result[domain].items():
            steps = np.array(data["steps"])
            values = np.array(data["entropy"])  # [step, seed]
            mean, std = values.mean(axis=1), values.std(axis=1)
            ax.plot(steps, mean, marker="o", markersize=3, label=f"{method} (n={values.shape[1]})")
            ax.fill_between(steps, mean - std, mean + std, alpha=0.2)
        ax.set_title(f"{domain} ({urlb_env_id(domain, 'pretrain')})")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("state entropy of the policy (nats, scaled units)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)


def steps_to_reach(data: dict[str, Any], target: float) -> int | None:
    """:return: the first evaluation step at which the mean entropy over seeds reaches ``target`` (None: never)"""
    means = np.mean(data["entropy"], axis=1)
    reached = np.flatnonzero(means >= target)
    return int(data["steps"][reached[0]]) if reached.size else None


def add_steps_to_reach_apt(result: dict[str, Any], domains: list[str]) -> None:
    """Record, for each method, the steps it needs to reach APT's final mean entropy (where APT ran)."""
    for domain in domains:
        if "apt" not in result[domain]:
            continue
        target = float(np.mean(result[domain]["apt"]["final_entropy"]))
        for data in result[domain].values():
            data["steps_to_apt_final"] = steps_to_reach(data, target)


def markdown_table(result: dict[str, Any], domains: list[str], methods: list[str]) -> str:
    with_apt = all("apt" in result[domain] for domain in domains)
    header = " | ".join(methods) + (" | steps to reach APT's final: " + " / ".join(methods) if with_apt else "")
    lines = [f"| domain | {header} |", "|---|" + "---|" * (len(methods) + with_apt)]
    for domain in domains:
        cells = []
        for method in methods:
            final = np.array(result[domain][method]["final_entropy"])
            cells.append(f"{final.mean():.2f} ± {final.std():.2f}")
        if with_apt:
            reach = [result[domain][method]["steps_to_apt_final"] for method in methods]
            cells.append(" / ".join("never" if steps is None else f"{steps:,}" for steps in reach))
        lines.append(f"| {domain} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


class PlannedRun(NamedTuple):
    domain: str
    method: str
    seed: int
    config: dict[str, Any]
    key: str


def plan_runs(args: argparse.Namespace) -> list[PlannedRun]:
    """:return: every (domain, method, seed) run the flags ask for, with its configuration and cache key"""
    plan = []
    for domain in args.domains:
        for method in args.methods:
            config = {**shared_config(args), "model": method_config(args, method)}
            if method == "semdice":
                config["class_defaults"] = semdice_defaults(config["model"])
            for seed in args.seeds:
                plan.append(PlannedRun(domain, method, seed, config, run_key(domain, method, seed, config)))
    return plan


def grid_runs(plan: list[PlannedRun], args: argparse.Namespace) -> list[GridRun]:
    """:return: the planned runs that must be done (see :func:`needs_run`), as grid tasks"""
    cache = load_json(args.cache)
    return [
        GridRun(
            run.key,
            f"{run.domain}/{run.method}/seed{run.seed}",
            run_one,
            (run.domain, run.method, run.seed, args, run.config),
            args.steps,
        )
        for run in plan
        if needs_run(args, cache, run.key, run.domain, run.method, run.seed)
    ]


def collect(plan: list[PlannedRun], args: argparse.Namespace) -> dict[str, Any]:
    """:return: the planned runs' results from the cache, in the output schema (:func:`aggregate`)"""
    # Re-read: the grid merged its runs in, beside those of any other process sharing this cache.
    cache = load_json(args.cache)
    runs: dict[tuple[str, str], list[tuple[int, dict[str, Any]]]] = {}
    for run in plan:
        runs.setdefault((run.domain, run.method), []).append((run.seed, cache[run.key]))
    return aggregate(runs, args)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    if args.save_models is not None:
        # Absolute: Ray workers need not share this process's working directory.
        args.save_models = args.save_models.resolve()
        args.save_models.mkdir(parents=True, exist_ok=True)
    plan = plan_runs(args)
    todo = grid_runs(plan, args)
    print(f"{len(plan)} runs, {len(plan) - len(todo)} cached in {args.cache}, {len(todo)} to run.")
    with tqdm(total=args.steps * len(todo), unit="step", disable=args.no_progress, file=sys.stdout) as progress:
        failed = run_grid(todo, args.cache, progress, workers=args.workers, ray_address=args.ray_address)
    if failed:
        raise SystemExit(failure_message(failed))
    result = collect(plan, args)
    add_steps_to_reach_apt(result, args.domains)
    save_json(args.output, result)
    plot(result, args.domains, args.plot)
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
