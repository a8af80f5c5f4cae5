"""Downstream study: SAC fine-tuned from a reward-free SEMDICE pre-training versus SAC from scratch.

Protocol (DESIGN.md §5, "Downstream"): for each domain and seed, pre-train SEMDICE on
``urlb/<domain>-pretrain-v0`` (rewards hidden) for ``--pretrain-steps``; then, for each task of the
domain, fine-tune SAC from it (``sb3_semdice.finetune.make_finetune_model``) and train SAC from scratch,
with the same networks, hyperparameters, seed and budget (``--finetune-steps``). Both are evaluated
(deterministic actions) before the first step and at ``--eval-points`` evenly spaced points.

Finished runs are cached in ``<cache-dir>/<fingerprint>/`` (the pre-trained zips and ``runs.json``),
where the fingerprint hashes the settings that a run's result depends on: a re-run skips them, so an
interrupted study resumes, and more seeds or tasks add to the same cache. ``--pretrained-dir`` fine-tunes
the SEMDICE models that ``scripts/benchmark_urlb.py --save-models`` saved, instead of pre-training.
Every run is a task of ``sb3_semdice.grid``: serial by default, on a local Ray with ``--workers N``, on a Ray
cluster with ``--ray-address`` (whose nodes must share the cache folder: fine-tuning reads the pre-trained zips).

Usage (CPU-sized defaults; URLB's budget is ``--pretrain-steps 2000000 --finetune-steps 100000``)::

    OMP_NUM_THREADS=1 python scripts/finetune_study.py [--domains walker quadruped] [--seeds 0 1 2] [--tasks walk run] [--workers 2]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from stable_baselines3 import SAC  # noqa: E402
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback  # noqa: E402
from stable_baselines3.common.env_util import make_vec_env  # noqa: E402
from stable_baselines3.common.evaluation import evaluate_policy  # noqa: E402
from stable_baselines3.common.save_util import load_from_zip_file  # noqa: E402
from tqdm import tqdm  # noqa: E402

from sb3_semdice import SEMDICE  # noqa: E402
from sb3_semdice.envs import DOMAINS, TASKS, urlb_env_id  # noqa: E402
from sb3_semdice.finetune import make_finetune_model  # noqa: E402
from sb3_semdice.grid import (  # noqa: E402
    GridRun,
    check_backend,
    failure_message,
    load_json,
    relative_to,
    run_grid,
    save_json,
)

ROOT = Path(__file__).resolve().parents[1]

INITS = {"scratch": "SAC from scratch", "semdice": "SAC from SEMDICE"}
# Evaluation episodes start from other initial states than the training ones.
EVAL_SEED_OFFSET = 10_000
# The settings a run's result depends on; the others only choose which runs to do, or where to write.
RUN_SETTINGS = (
    "pretrain_steps",
    "finetune_steps",
    "net_width",
    "batch_size",
    "learning_starts",
    "eval_points",
    "eval_episodes",
)


class ProgressCallback(BaseCallback):
    """
    Advance the study-wide progress bar by the env steps of each ``learn()`` call.

    :param progress: the study's progress bar, counting env steps
    """

    def __init__(self, progress: tqdm) -> None:
        super().__init__()
        self.progress = progress

    def _on_step(self) -> bool:
        self.progress.update(self.training_env.num_envs)
        return True


def run_key(domain: str, task: str, init: str, seed: int) -> str:
    """:return: the cache key of one fine-tuning run"""
    return f"{domain}/{task}/{init}/seed{seed}"


def pretrain_key(domain: str, seed: int) -> str:
    """:return: the cache key of one pre-training run"""
    return f"{domain}/pretrain/seed{seed}"


def pretrained_path(folder: Path, domain: str, seed: int) -> Path:
    """:return: where the domain's SEMDICE model pre-trained with this seed is cached"""
    return folder / "pretrained" / f"{domain}_seed{seed}.zip"


def common_kwargs(args: argparse.Namespace, steps: int, seed: int) -> dict[str, Any]:
    """The algorithm arguments that pre-training, fine-tuning and the scratch baseline share."""
    return {
        "batch_size": args.batch_size,
        "learning_starts": args.learning_starts,
        # A buffer for the whole run, and no larger, so that no memory goes unused.
        "buffer_size": min(steps, 1_000_000),
        "seed": seed,
        "device": args.device,
    }


def network_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """The actor and critic of every method; SEMDICE's nu and mu get the same hidden layers."""
    return {"net_arch": [args.net_width, args.net_width]}


def pretrain(domain: str, seed: int, args: argparse.Namespace, path: Path, progress: tqdm) -> dict[str, float]:
    """
    Pre-train SEMDICE reward-free on the domain and save it.

    :return: the wall-clock ``seconds`` it took
    """
    start = time.perf_counter()
    env = make_vec_env(urlb_env_id(domain, "pretrain"), seed=seed)
    policy_kwargs = {**network_kwargs(args), "state_net_arch": network_kwargs(args)["net_arch"]}
    model = SEMDICE("MlpPolicy", env, policy_kwargs=policy_kwargs, **common_kwargs(args, args.pretrain_steps, seed))
    model.learn(args.pretrain_steps, callback=ProgressCallback(progress))
    path.parent.mkdir(parents=True, exist_ok=True)
    partial = path.with_name(path.stem + ".partial.zip")
    model.save(partial)
    os.replace(partial, path)
    env.close()
    return {"seconds": time.perf_counter() - start}


def adopt_pretrained(args: argparse.Namespace, folder: Path) -> None:
    """
    Put the models of ``--pretrained-dir`` (``scripts/benchmark_urlb.py --save-models``'s
    ``<domain>_semdice_seed<seed>.zip``) where the study looks for its pre-trained models, so that
    nothing is pre-trained again.
    """
    for domain in args.domains:
        for seed in args.seeds:
            source = args.pretrained_dir / f"{domain}_semdice_seed{seed}.zip"
            if not source.exists():
                raise SystemExit(f"error: --pretrained-dir has no {source.name}; pre-train it or drop --pretrained-dir.")
            steps = int(load_from_zip_file(source, device="cpu", load_data=True)[0]["num_timesteps"])
            if steps != args.pretrain_steps:
                raise SystemExit(
                    f"error: {source} was pre-trained for {steps} steps, not --pretrain-steps {args.pretrain_steps}: "
                    f"pass --pretrain-steps {steps}."
                )
            target = pretrained_path(folder, domain, seed)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(source, target)


def finetune(
    domain: str, task: str, init: str, seed: int, args: argparse.Namespace, folder: Path, progress: tqdm
) -> dict[str, Any]:
    """
    Train SAC on one task, from scratch or from the pre-trained SEMDICE model, with an evaluation curve.

    :param init: ``"scratch"`` or ``"semdice"``
    :param folder: the cache folder, holding the pre-trained models; each run's ``evaluations.npz`` goes there too
    :return: the run's evaluation curve (``timesteps``, mean ``returns``), ``final_return`` and ``seconds``
    """
    start = time.perf_counter()
    env_id = urlb_env_id(domain, task)
    env = make_vec_env(env_id, seed=seed)
    eval_env = make_vec_env(env_id, seed=seed + EVAL_SEED_OFFSET)
    kwargs = common_kwargs(args, args.finetune_steps, seed)
    if init == "semdice":
        # The plain hand-off this study's cache fingerprints were made with; the warm start needs arms of its own.
        model = make_finetune_model("sac", env, pretrained_path(folder, domain, seed), warm_start=False, **kwargs)
    else:
        model = SAC("MlpPolicy", env, policy_kwargs=network_kwargs(args), **kwargs)

    initial_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    evaluations = EvalCallback(
        eval_env,
        n_eval_episodes=args.eval_episodes,
        eval_freq=args.finetune_steps // args.eval_points,
        # EvalCallback keeps its results only when it also writes them.
        log_path=str(folder / "evaluations" / f"{domain}_{task}_{init}_seed{seed}"),
        verbose=0,
    )
    model.learn(args.finetune_steps, callback=[evaluations, ProgressCallback(progress)])
    env.close()
    eval_env.close()
    returns = [float(initial_return), *(float(np.mean(episodes)) for episodes in evaluations.evaluations_results)]
    seconds = time.perf_counter() - start
    progress.write(f"{domain} {task}, {INITS[init]}, seed {seed}: final return {returns[-1]:.1f} ({seconds:.0f} s)")
    return {
        "domain": domain,
        "task": task,
        "init": init,
        "seed": seed,
        "timesteps": [0, *evaluations.evaluations_timesteps],
        "returns": returns,
        "final_return": returns[-1],
        "seconds": seconds,
    }


def study_tasks(args: argparse.Namespace) -> list[tuple[str, str]]:
    """:return: the (domain, task) pairs to run, in ``TASKS`` order"""
    pairs = [
        (domain, task) for domain in args.domains for task in TASKS[domain] if not args.tasks or task in args.tasks
    ]
    unknown = set(args.tasks or ()) - {task for _, task in pairs}
    if unknown:
        valid = ", ".join(f"{domain}: {' '.join(TASKS[domain])}" for domain in args.domains)
        raise SystemExit(f"error: unknown tasks {sorted(unknown)} for domains {args.domains}; valid tasks: {valid}")
    return pairs


def run_study(args: argparse.Namespace, pairs: list[tuple[str, str]], folder: Path) -> dict[str, Any]:
    """
    Do every run the cache does not hold yet, under one progress bar counting env steps: first the
    pre-training and the from-scratch runs, then the fine-tuning runs whose pre-trained model exists.

    :return: the cache's runs
    """
    cache_path = folder / "runs.json"
    cache = load_json(cache_path)
    pending = [
        (domain, task, init, seed)
        for domain, task in pairs
        for seed in args.seeds
        for init in INITS
        if run_key(domain, task, init, seed) not in cache
    ]
    to_pretrain = sorted(
        {(d, s) for d, _, init, s in pending if init == "semdice" and not pretrained_path(folder, d, s).exists()}
    )
    pretraining = {
        (domain, seed): GridRun(
            pretrain_key(domain, seed),
            f"pre-training SEMDICE on {domain}, seed {seed}",
            pretrain,
            (domain, seed, args, pretrained_path(folder, domain, seed)),
            args.pretrain_steps,
        )
        for domain, seed in to_pretrain
    }
    finetuning = {
        (domain, task, init, seed): GridRun(
            run_key(domain, task, init, seed),
            f"{INITS[init]} on {domain} {task}, seed {seed}",
            finetune,
            (domain, task, init, seed, args, folder),
            args.finetune_steps,
        )
        for domain, task, init, seed in pending
    }
    scratch = [run for (_, _, init, _), run in finetuning.items() if init == "scratch"]
    total = len(pretraining) * args.pretrain_steps + len(pending) * args.finetune_steps
    backend = {"workers": args.workers, "ray_address": args.ray_address}
    with tqdm(total=total, desc="finetune study", unit="step", unit_scale=True) as progress:
        failed = run_grid([*pretraining.values(), *scratch], cache_path, progress, **backend)
        failed_keys = {run.key for run in failed}
        not_pretrained = {pair for pair, run in pretraining.items() if run.key in failed_keys}
        from_semdice = [((d, s), run) for (d, _, init, s), run in finetuning.items() if init == "semdice"]
        # A fine-tuning run whose pre-training failed fails with it.
        failed += [run for pair, run in from_semdice if pair in not_pretrained]
        ready = [run for pair, run in from_semdice if pair not in not_pretrained]
        failed += run_grid(ready, cache_path, progress, **backend)
    if failed:
        raise SystemExit(failure_message(failed))
    return load_json(cache_path)


def group_runs(runs: list[dict[str, Any]]) -> dict[tuple[str, str, str], list[dict[str, Any]]]:
    """:return: the runs of each (domain, task, init), one per seed"""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    for run in runs:
        groups.setdefault((run["domain"], run["task"], run["init"]), []).append(run)
    return groups


def summarise(runs: list[dict[str, Any]], pairs: list[tuple[str, str]]) -> list[dict[str, Any]]:
    """
    :return: per task and initialisation, the mean and std (over seeds, ddof 0) of the final return, and
        of the return before fine-tuning (``initial``)
    """
    groups = group_runs(runs)
    summary = []
    for domain, task in pairs:
        row: dict[str, Any] = {"domain": domain, "task": task}
        for init in INITS:
            finals = [run["final_return"] for run in groups[domain, task, init]]
            initials = [run["returns"][0] for run in groups[domain, task, init]]
            row[init] = {
                "mean": float(np.mean(finals)),
                "std": float(np.std(finals)),
                "n_seeds": len(finals),
                "initial": {"mean": float(np.mean(initials)), "std": float(np.std(initials))},
            }
        summary.append(row)
    return summary


def verdict(summary: list[dict[str, Any]]) -> str:
    """:return: on how many tasks the pre-trained start ends ahead, and on how many by more than both seed spreads"""
    gaps = [row["semdice"]["mean"] - row["scratch"]["mean"] for row in summary]
    clear = [
        abs(gap) > max(row["semdice"]["std"], row["scratch"]["std"]) for gap, row in zip(gaps, summary, strict=True)
    ]
    ahead = sum(gap > 0 for gap in gaps)
    clearly_ahead = sum(gap > 0 and c for gap, c in zip(gaps, clear, strict=True))
    clearly_behind = sum(gap < 0 and c for gap, c in zip(gaps, clear, strict=True))
    return (
        f"SAC from SEMDICE ends ahead of SAC from scratch on {ahead} of {len(summary)} tasks "
        f"(by more than the larger seed std on {clearly_ahead}; behind by more than it on {clearly_behind})"
    )


def seconds_per_1k_steps(
    args: argparse.Namespace, pretrain_seconds: list[float], runs: list[dict[str, Any]]
) -> dict[str, float]:
    """:return: the mean wall-clock time of 1000 steps of pre-training and of fine-tuning (its evaluations included)"""
    timing = {"finetune": 1000 * float(np.mean([run["seconds"] for run in runs])) / args.finetune_steps}
    if pretrain_seconds:
        timing["pretrain"] = 1000 * float(np.mean(pretrain_seconds)) / args.pretrain_steps
    return timing


def markdown_table(summary: list[dict[str, Any]]) -> str:
    """:return: the final returns, and the returns before fine-tuning, as a markdown table, mean ± std over seeds"""
    lines = [
        f"| domain | task | {' | '.join(INITS.values())} | before fine-tuning: {' / '.join(INITS)} |",
        f"|---|---|{'---|' * (len(INITS) + 1)}",
    ]
    for row in summary:
        cells = [f"{row[init]['mean']:.1f} ± {row[init]['std']:.1f}" for init in INITS]
        initial = " / ".join(f"{row[init]['initial']['mean']:.1f} ± {row[init]['initial']['std']:.1f}" for init in INITS)
        lines.append(f"| {row['domain']} | {row['task']} | {' | '.join(cells)} | {initial} |")
    return "\n".join(lines)


def plot(runs: list[dict[str, Any]], pairs: list[tuple[str, str]], args: argparse.Namespace) -> None:
    """Evaluation return against fine-tuning steps, mean ± std over seeds, one panel per task."""
    groups = group_runs(runs)
    domains = list(dict.fromkeys(domain for domain, _ in pairs))
    columns = max(sum(d == domain for d, _ in pairs) for domain in domains)
    width = max(3.6 * columns, 4.8)  # room for the title above a single column
    fig, axes = plt.subplots(len(domains), columns, figsize=(width, 3.0 * len(domains) + 0.4), squeeze=False)
    for ax in axes.flat:
        ax.set_visible(False)
    for row, domain in enumerate(domains):
        for ax, task in zip(axes[row], [t for d, t in pairs if d == domain]):
            ax.set_visible(True)
            for init, label in INITS.items():
                curves = groups[domain, task, init]
                returns = np.array([run["returns"] for run in curves])
                mean, std = returns.mean(axis=0), returns.std(axis=0)
                line = ax.plot(curves[0]["timesteps"], mean, label=label)[0]
                ax.fill_between(curves[0]["timesteps"], mean - std, mean + std, color=line.get_color(), alpha=0.2)
            ax.set_title(f"{domain} {task}")
            ax.set_xlabel("fine-tuning env steps")
            ax.set_ylabel("evaluation return")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="best", fontsize="small")
    fig.suptitle(
        f"SAC fine-tuning after {args.pretrain_steps:,} reward-free SEMDICE steps\n"
        f"mean ± std over {len(args.seeds)} seeds, {args.eval_episodes} episodes per evaluation",
        fontsize="medium",
    )
    fig.tight_layout()
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=120)
    plt.close(fig)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """:return: the study's configuration"""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"], choices=DOMAINS)
    parser.add_argument("--tasks", nargs="+", help="task names to run (default: every task of each domain)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--pretrain-steps", type=int, default=50_000, help="SEMDICE env steps per domain and seed")
    parser.add_argument(
        "--pretrained-dir",
        type=Path,
        default=None,
        help="fine-tune the SEMDICE models saved by scripts/benchmark_urlb.py --save-models instead of pre-training",
    )
    parser.add_argument("--finetune-steps", type=int, default=50_000, help="SAC env steps per task and seed")
    parser.add_argument("--net-width", type=int, default=256, help="width of the two hidden layers of every network")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-starts", type=int, default=1000, help="random-action steps before a run's updates")
    parser.add_argument("--eval-points", type=int, default=10, help="evaluations during fine-tuning (plus one before)")
    parser.add_argument("--eval-episodes", type=int, default=3, help="episodes per evaluation")
    parser.add_argument("--device", default="auto", help="torch device")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/finetune_study.json"))
    parser.add_argument("--figure", type=Path, default=Path("benchmarks/finetune_study.png"))
    parser.add_argument("--cache-dir", type=Path, default=Path("logs/finetune_study"), help="models and finished runs")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, on a local Ray (1: serially, no Ray)")
    parser.add_argument("--ray-address", default=None, help="run on this Ray cluster instead (e.g. auto)")
    args = parser.parse_args(argv)
    if not 0 < args.eval_points <= args.finetune_steps:
        parser.error("--eval-points must be between 1 and --finetune-steps")
    try:
        check_backend(args.workers, args.ray_address)
    except ValueError as error:
        parser.error(f"--workers / --ray-address: {error}")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """
    Run the study (or its missing runs), write the JSON and the figure, print the table.

    :param argv: command-line arguments (default: ``sys.argv``)
    :return: what was written to ``--out``
    """
    args = parse_args(argv)
    # Nothing here renders; dm-control reads MUJOCO_GL when the first environment is made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    pairs = study_tasks(args)
    settings = {name: getattr(args, name) for name in RUN_SETTINGS}
    if args.pretrained_dir is not None:
        # Absolute in the fingerprint (as the caches made so far have it), relative to the repository in the JSON.
        settings["pretrained_dir"] = str(args.pretrained_dir.resolve())
    fingerprint = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    # Absolute: Ray workers need not share this process's working directory.
    folder = args.cache_dir.resolve() / fingerprint
    folder.mkdir(parents=True, exist_ok=True)
    save_json(folder / "settings.json", settings)
    if args.pretrained_dir is not None:
        adopt_pretrained(args, folder)

    cache = run_study(args, pairs, folder)
    if args.pretrained_dir is not None:
        settings["pretrained_dir"] = relative_to(args.pretrained_dir, ROOT)
    runs = [cache[run_key(d, t, init, seed)] for d, t in pairs for seed in args.seeds for init in INITS]
    pretrain_keys = [pretrain_key(domain, seed) for domain in args.domains for seed in args.seeds]
    pretrain_seconds = {key: cache[key]["seconds"] for key in pretrain_keys if key in cache}
    summary = summarise(runs, pairs)
    timing = seconds_per_1k_steps(args, list(pretrain_seconds.values()), runs)
    selection = {"domains": args.domains, "tasks": [f"{d}/{t}" for d, t in pairs], "seeds": args.seeds}
    results = {
        "config": {**settings, **selection, "device": args.device},
        "seconds_per_1k_steps": timing,
        "pretrain_seconds": pretrain_seconds,
        "summary": summary,
        "verdict": verdict(summary),
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_json(args.out, results)
    plot(runs, pairs, args)
    print(markdown_table(summary))
    print(f"\nFinal evaluation return, mean ± std over {len(args.seeds)} seeds; wrote {args.out} and {args.figure}")
    print(results["verdict"])
    print("Wall-clock seconds per 1000 steps: " + ", ".join(f"{name} {value:.1f}" for name, value in timing.items()))
    return results


if __name__ == "__main__":
    main()
