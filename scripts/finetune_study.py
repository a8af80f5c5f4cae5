"""Downstream study: SAC fine-tuned from a reward-free SEMDICE pre-training (warm start or not) versus SAC from scratch.

Protocol (DESIGN.md §5, "Downstream"; issue 12): for each domain and seed, pre-train SEMDICE on
``urlb/<domain>-pretrain-v0`` (rewards hidden) for ``--pretrain-steps``, or take the model that
``scripts/benchmark_urlb.py --save-models`` saved (``--pretrained-dir``). Then train SAC on each task for
``--finetune-steps`` in each arm, with the same networks, hyperparameters, seed and budget:

* ``scratch``: SAC from scratch;
* ``plain``: the plain hand-off (``make_finetune_model(..., warm_start=False)``: SEMDICE's actor, SB3's warm-up);
* ``warm``: the warm start with ``WarmStart``'s defaults;
* the ablations ``warm-<element>``: the warm start with one element switched off, and ``warm+lr-ramp`` with the
  (by default off) actor learning-rate ramp switched on.

``--arms`` run on ``--tasks`` x ``--seeds``; ``--ablation-arms`` run, beside ``warm`` as their reference, on
``--ablation-tasks`` (``domain/task`` ids) x ``--ablation-seeds``: one grid of runs, reported as two blocks.
The deterministic policy is evaluated before the first step and every ``--eval-every`` steps, over
``--eval-episodes`` episodes (per domain: quadruped needs more). Each block reports per task the mean ± std over
seeds, and per arm the interquartile mean (IQM) of the returns pooled over tasks x seeds with a stratified
bootstrap 95 % interval (``sb3_semdice.common.aggregate``), of the final returns and along the evaluation curve.
The issue's goals are checked on the main block.

Finished runs are cached in ``<cache-dir>/<fingerprint>/`` (the pre-trained zips and ``runs.json``),
where the fingerprint hashes the settings that a run's result depends on: a re-run skips them, so an
interrupted study resumes, and more seeds, tasks or arms add to the same cache. A warm-start run records
its ``WarmStart``; when ``WarmStart``'s defaults change, the runs made with the old ones are redone.
Every run is a task of ``sb3_semdice.experiments.grid``: serial by default, on a local Ray with ``--workers N``, on a Ray
cluster with ``--ray-address`` (whose nodes must share the cache folder: fine-tuning reads the pre-trained zips).

Usage (the issue's budget on a CPU)::

    OMP_NUM_THREADS=1 python scripts/finetune_study.py --pretrained-dir runs/urlb_pretrain_models --workers 2
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.save_util import load_from_zip_file
from tqdm import tqdm

from sb3_semdice import SEMDICE
from sb3_semdice.common.aggregate import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    CONFIDENCE,
    iqm_with_interval,
)
from sb3_semdice.envs import DOMAINS, TASKS, urlb_env_id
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
from sb3_semdice.finetune import WarmStart, make_finetune_model
from sb3_semdice.semdice.policies import DEFAULT_NET_ARCH

ROOT = Path(__file__).resolve().parents[1]

SCRATCH = "scratch"
# The arms fine-tuned from SEMDICE: the WarmStart fields that differ from its defaults, or None for the plain hand-off.
HANDOFF_ARMS: dict[str, dict[str, Any] | None] = {
    "plain": None,
    "warm": {},
    "warm-policy-warmup": {"policy_warmup": False},
    "warm-critic-warmup": {"critic_warmup_steps": 0},
    "warm-match-exploration": {"match_exploration": False},
    "warm-anchor": {"anchor": None},
    "warm+lr-ramp": {"actor_lr_ramp_steps": 2000},
}
ARMS = (SCRATCH, *HANDOFF_ARMS)
WARM = "warm"
ABLATION_ARMS = tuple(arm for arm in HANDOFF_ARMS if arm.startswith((f"{WARM}-", f"{WARM}+")))
# Episodes per evaluation: quadruped's returns follow the start states with 3, so it gets more.
EVAL_EPISODES = {"walker": 5, "quadruped": 10}
# The settings a run's result depends on; the others only choose which runs to do, or where to write.
RUN_SETTINGS = (
    "pretrain_steps",
    "finetune_steps",
    "net_width",
    "batch_size",
    "learning_starts",
    "eval_every",
    "eval_episodes",
)
# The issue's goals: no evaluation of the warm start below this fraction of its step-0 return on these tasks ...
DIP_FLOOR = 0.9
DIP_TASKS = ("walker/stand", "walker/walk", "walker/flip")
# ... and a final return above both its step-0 return and scratch's on this fraction of the tasks (6 of 8).
PAYS_FRACTION = 0.75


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


def arm_label(arm: str) -> str:
    """:return: what the table, the figure and the progress bar call an arm"""
    if arm == SCRATCH:
        return "SAC from scratch"
    if arm == "plain":
        return "plain hand-off"
    if arm == WARM:
        return "warm start"
    element = arm[len(WARM) + 1 :].replace("-", " ")
    return f"warm start without {element}" if arm.startswith(f"{WARM}-") else f"warm start with {element}"


def arm_warm_start(arm: str, base: dict[str, Any] | None = None) -> WarmStart | None:
    """
    :param base: ``WarmStart`` fields that replace its defaults in every warm arm (``--warm-start``)
    :return: the arm's warm start; ``None`` for SAC from scratch and the plain hand-off
    """
    overrides = HANDOFF_ARMS.get(arm)
    return None if overrides is None else WarmStart(**{**(base or {}), **overrides})


def recorded_warm_start(arm: str, base: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """:return: the arm's warm start as its runs record it (``None``: none), which tells stale cached runs apart"""
    warm_start = arm_warm_start(arm, base)
    return None if warm_start is None else asdict(warm_start)


def parse_warm_start(text: str) -> dict[str, Any]:
    """
    :param text: a JSON object of ``WarmStart`` fields, e.g. ``'{"anchor_steps": 20000}'``
    :return: the fields, checked by building a ``WarmStart`` from them
    :raises ValueError: for text that is not a JSON object, an unknown field or a bad value
    """
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"--warm-start is not JSON ({error}): pass e.g. '{{\"anchor_steps\": 20000}}'.") from None
    if not isinstance(fields, dict):
        raise ValueError(f"--warm-start must be a JSON object of WarmStart fields, not {text!r}.")
    known = set(WarmStart.__dataclass_fields__)
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"--warm-start has unknown fields {unknown}: WarmStart's are {', '.join(sorted(known))}.")
    WarmStart(**fields)
    return fields


def parse_eval_episodes(items: list[str]) -> dict[str, int]:
    """
    :param items: ``domain=episodes`` entries, e.g. ``["walker=5", "quadruped=10"]``
    :return: the episodes per evaluation of each domain: ``EVAL_EPISODES`` updated with the entries
    :raises ValueError: for an entry that is not ``domain=N`` with a known domain and an int N >= 1, or a domain twice
    """
    given: dict[str, int] = {}
    for item in items:
        domain, separator, count = item.partition("=")
        if not separator or domain not in DOMAINS:
            domains = ", ".join(DOMAINS)
            raise ValueError(f"{item!r} is not domain=episodes with a domain of {domains}: pass e.g. walker=5.")
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"{item!r}: the episodes must be an int >= 1, e.g. {domain}=5.")
        if domain in given:
            raise ValueError(f"{domain} is given twice ({domain}={given[domain]} and {item}): keep one.")
        given[domain] = int(count)
    return {**EVAL_EPISODES, **given}


def run_key(domain: str, task: str, arm: str, seed: int) -> str:
    """:return: the cache key of one fine-tuning run"""
    return f"{domain}/{task}/{arm}/seed{seed}"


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


def pretrained_source(args: argparse.Namespace, domain: str, seed: int) -> Path:
    """:return: ``--pretrained-dir``'s model of ``domain`` and ``seed``, which must exist"""
    source = args.pretrained_dir / f"{domain}_semdice_seed{seed}.zip"
    if not source.exists():
        raise SystemExit(f"error: --pretrained-dir has no {source.name}; pre-train it or drop --pretrained-dir.")
    return source


def run_settings(args: argparse.Namespace, pretrained: list[tuple[str, int]]) -> dict[str, Any]:
    """
    What every run's result depends on, hashed into the cache folder's name. Besides the flags, that is
    each adopted model's content, or (when the study pre-trains) SEMDICE's class defaults: a re-made model
    or a changed default must not reuse the runs of the old one. The folder the models lie in is not part
    of it, so models moved elsewhere keep their runs.

    :param pretrained: the (domain, seed) pairs whose model the grid fine-tunes
    """
    settings: dict[str, Any] = {name: getattr(args, name) for name in RUN_SETTINGS}
    if args.pretrained_dir is None:
        settings["semdice_defaults"] = semdice_defaults()
        return settings
    settings["pretrained_models"] = {
        f"{domain}_seed{seed}": hashlib.sha1(pretrained_source(args, domain, seed).read_bytes()).hexdigest()[:12]
        for domain, seed in pretrained
    }
    return settings


def adopt_pretrained(args: argparse.Namespace, folder: Path, needed: list[tuple[str, int]]) -> None:
    """
    Put the models of ``--pretrained-dir`` (``scripts/benchmark_urlb.py --save-models``'s
    ``<domain>_semdice_seed<seed>.zip``) where the study looks for its pre-trained models, so that
    nothing is pre-trained again.

    :param needed: the (domain, seed) pairs whose model the grid fine-tunes
    """
    for domain, seed in needed:
        source = pretrained_source(args, domain, seed)
        data = load_from_zip_file(source, device="cpu", load_data=True)[0]
        steps = int(data["num_timesteps"])
        if steps != args.pretrain_steps:
            raise SystemExit(
                f"error: {source} was pre-trained for {steps} steps, not --pretrain-steps {args.pretrain_steps}: "
                f"pass --pretrain-steps {steps}."
            )
        # The fine-tuned arms take the pre-trained networks: scratch must get the same ones to be comparable.
        # A model built with SEMDICE's default networks saved no net_arch: SACPolicy's default.
        net_arch = data["policy_kwargs"].get("net_arch") or list(DEFAULT_NET_ARCH)
        if net_arch != network_kwargs(args)["net_arch"]:
            raise SystemExit(
                f"error: {source} has hidden layers {net_arch}, not --net-width {args.net_width}'s "
                f"{network_kwargs(args)['net_arch']}: pass the --net-width it was pre-trained with."
            )
        target = pretrained_path(folder, domain, seed)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, target)


def finetune(
    domain: str, task: str, arm: str, seed: int, args: argparse.Namespace, folder: Path, progress: tqdm
) -> dict[str, Any]:
    """
    Train SAC on one task in one arm, with an evaluation curve.

    :param arm: one of ``ARMS``
    :param folder: the cache folder, holding the pre-trained models; each run's ``evaluations.npz`` goes there too
    :return: the run's evaluation curve (``timesteps``, mean ``returns``), ``final_return``, ``seconds``, and
        the ``warm_start`` it ran with
    """
    start = time.perf_counter()
    env_id = urlb_env_id(domain, task)
    env = make_vec_env(env_id, seed=seed)
    eval_env = make_vec_env(env_id, seed=seed + EVAL_SEED_OFFSET)
    kwargs = common_kwargs(args, args.finetune_steps, seed)
    if arm == SCRATCH:
        model = SAC("MlpPolicy", env, policy_kwargs=network_kwargs(args), **kwargs)
    else:
        path = pretrained_path(folder, domain, seed)
        model = make_finetune_model("sac", env, path, warm_start=arm_warm_start(arm, args.warm_start), **kwargs)

    episodes = args.eval_episodes[domain]
    initial_return, _ = evaluate_policy(model, eval_env, n_eval_episodes=episodes)
    evaluations = EvalCallback(
        eval_env,
        n_eval_episodes=episodes,
        eval_freq=args.eval_every,
        # EvalCallback keeps its results only when it also writes them.
        log_path=str(folder / "evaluations" / f"{domain}_{task}_{arm}_seed{seed}"),
        verbose=0,
    )
    model.learn(args.finetune_steps, callback=[evaluations, ProgressCallback(progress)])
    env.close()
    eval_env.close()
    returns = [float(initial_return), *(float(np.mean(results)) for results in evaluations.evaluations_results)]
    seconds = time.perf_counter() - start
    progress.write(f"{domain} {task}, {arm_label(arm)}, seed {seed}: final return {returns[-1]:.1f} ({seconds:.0f} s)")
    return {
        "domain": domain,
        "task": task,
        "arm": arm,
        "seed": seed,
        "warm_start": recorded_warm_start(arm, args.warm_start),
        "timesteps": [0, *evaluations.evaluations_timesteps],
        "returns": returns,
        "final_return": returns[-1],
        "seconds": seconds,
    }


def study_tasks(args: argparse.Namespace) -> list[tuple[str, str]]:
    """:return: the (domain, task) pairs of the main block, in ``TASKS`` order"""
    pairs = [
        (domain, task) for domain in args.domains for task in TASKS[domain] if not args.tasks or task in args.tasks
    ]
    unknown = set(args.tasks or ()) - {task for _, task in pairs}
    if unknown:
        valid = ", ".join(f"{domain}: {' '.join(TASKS[domain])}" for domain in args.domains)
        raise SystemExit(f"error: unknown tasks {sorted(unknown)} for domains {args.domains}; valid tasks: {valid}")
    return pairs


def parse_task_id(task_id: str) -> tuple[str, str]:
    """
    :param task_id: ``domain/task``, e.g. ``walker/stand``
    :return: the (domain, task) pair
    :raises ValueError: for an unknown domain or task
    """
    domain, _, task = task_id.partition("/")
    if task not in TASKS.get(domain, ()):
        valid = " ".join(f"{d}/{t}" for d in DOMAINS for t in TASKS[d])
        raise ValueError(f"{task_id!r} is not a domain/task id; valid ones: {valid}")
    return domain, task


def study_blocks(args: argparse.Namespace) -> dict[str, dict[str, Any]]:
    """
    :return: the blocks of the grid, each its ``arms``, ``tasks`` ((domain, task) pairs) and ``seeds``: ``main``
        (``--arms`` on ``--tasks`` x ``--seeds``) and, with ablation arms, ``ablation`` (those and ``warm``, their
        reference, on ``--ablation-tasks`` x ``--ablation-seeds``)
    """
    blocks = {"main": {"arms": list(args.arms), "tasks": study_tasks(args), "seeds": list(args.seeds)}}
    if args.ablation_arms:
        arms = list(dict.fromkeys([WARM, *args.ablation_arms]))
        blocks["ablation"] = {"arms": arms, "tasks": list(args.ablation_tasks), "seeds": list(args.ablation_seeds)}
    return blocks


def grid_runs(blocks: dict[str, dict[str, Any]]) -> list[tuple[str, str, str, int]]:
    """:return: every (domain, task, arm, seed) of the blocks, once each, in block order"""
    runs = (
        (domain, task, arm, seed)
        for block in blocks.values()
        for domain, task in block["tasks"]
        for seed in block["seeds"]
        for arm in block["arms"]
    )
    return list(dict.fromkeys(runs))


def is_done(
    cache: dict[str, Any], domain: str, task: str, arm: str, seed: int, base: dict[str, Any] | None = None
) -> bool:
    """:return: whether the cache holds the run, made with the arm's current warm start (``base``: ``--warm-start``)"""
    run = cache.get(run_key(domain, task, arm, seed))
    return run is not None and run.get("warm_start") == recorded_warm_start(arm, base)


def run_study(args: argparse.Namespace, runs: list[tuple[str, str, str, int]], folder: Path) -> dict[str, Any]:
    """
    Do every run the cache does not hold yet, under one progress bar counting env steps: first the
    pre-training and the from-scratch runs, then the fine-tuning runs whose pre-trained model exists.

    :return: the cache's runs
    """
    cache_path = folder / "runs.json"
    cache = load_json(cache_path)
    pending = [run for run in runs if not is_done(cache, *run, args.warm_start)]
    to_pretrain = sorted(
        {(d, s) for d, _, arm, s in pending if arm != SCRATCH and not pretrained_path(folder, d, s).exists()}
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
        (domain, task, arm, seed): GridRun(
            run_key(domain, task, arm, seed),
            f"{arm_label(arm)} on {domain} {task}, seed {seed}",
            finetune,
            (domain, task, arm, seed, args, folder),
            args.finetune_steps,
        )
        for domain, task, arm, seed in pending
    }
    scratch = [run for (_, _, arm, _), run in finetuning.items() if arm == SCRATCH]
    total = len(pretraining) * args.pretrain_steps + len(pending) * args.finetune_steps
    backend = {"workers": args.workers, "ray_address": args.ray_address}
    with tqdm(total=total, desc="finetune study", unit="step", unit_scale=True) as progress:
        failed = run_grid([*pretraining.values(), *scratch], cache_path, progress, **backend)
        failed_keys = {run.key for run in failed}
        not_pretrained = {pair for pair, run in pretraining.items() if run.key in failed_keys}
        from_semdice = [((d, s), run) for (d, _, arm, s), run in finetuning.items() if arm != SCRATCH]
        # A fine-tuning run whose pre-training failed fails with it.
        failed += [run for pair, run in from_semdice if pair in not_pretrained]
        ready = [run for pair, run in from_semdice if pair not in not_pretrained]
        failed += run_grid(ready, cache_path, progress, **backend)
    if failed:
        raise SystemExit(failure_message(failed))
    return load_json(cache_path)


def block_curves(cache: dict[str, Any], block: dict[str, Any], arm: str) -> list[np.ndarray]:
    """:return: per task of the block, the arm's evaluation returns, shape (seeds, evaluations)"""
    return [
        np.array([cache[run_key(domain, task, arm, seed)]["returns"] for seed in block["seeds"]])
        for domain, task in block["tasks"]
    ]


def normalised_area(curves: list[np.ndarray]) -> float:
    """
    :param curves: per task, the evaluation returns of each seed, shape (seeds, evaluations)
    :return: the mean over tasks, seeds and the evaluations after step 0 of the return divided by the step-0 return:
        the area under the normalised curve, which a forgetting dip lowers and a gain raises. It compares arms that
        start from the same actor (the step-0 returns are then equal), as the ablations and the warm-start tuning do
    """
    return float(np.concatenate([(returns[:, 1:] / returns[:, :1]).ravel() for returns in curves]).mean())


def summarise_block(cache: dict[str, Any], block: dict[str, Any]) -> dict[str, Any]:
    """
    :return: the block's arms, tasks and seeds; ``per_task``: per task and arm the mean and std (over seeds, ddof 0)
        of the final return and of the return before fine-tuning (``initial``), and the mean ``curve``; ``aggregate``:
        per arm the IQM over tasks x seeds of the final returns and of each evaluation, with their 95 % intervals
    """
    curves = {arm: block_curves(cache, block, arm) for arm in block["arms"]}
    per_task = []
    for index, (domain, task) in enumerate(block["tasks"]):
        row: dict[str, Any] = {"domain": domain, "task": task}
        for arm in block["arms"]:
            returns = curves[arm][index]
            row[arm] = {
                "mean": float(returns[:, -1].mean()),
                "std": float(returns[:, -1].std()),
                "n_seeds": len(returns),
                "initial": {"mean": float(returns[:, 0].mean()), "std": float(returns[:, 0].std())},
                "curve": returns.mean(axis=0).tolist(),
            }
        per_task.append(row)
    first_domain, first_task = block["tasks"][0]
    timesteps = cache[run_key(first_domain, first_task, block["arms"][0], block["seeds"][0])]["timesteps"]
    aggregate = {}
    for arm, scores in curves.items():
        final, final_low, final_high = iqm_with_interval([returns[:, -1] for returns in scores])
        iqm, low, high = iqm_with_interval(scores)
        aggregate[arm] = {
            "final": {"iqm": final, "ci": [final_low, final_high]},
            "normalised_area": normalised_area(scores),
            "curve": {"timesteps": timesteps, "iqm": iqm.tolist(), "low": low.tolist(), "high": high.tolist()},
        }
    tasks = [f"{domain}/{task}" for domain, task in block["tasks"]]
    return {
        "arms": block["arms"],
        "tasks": tasks,
        "seeds": block["seeds"],
        "per_task": per_task,
        "aggregate": aggregate,
    }


def check_goals(main: dict[str, Any]) -> dict[str, Any]:
    """
    The issue's goals for the warm start, on the main block's tasks (only the tasks run count).

    :param main: the main block's summary (:func:`summarise_block`)
    :return: ``no_forgetting_dip`` (per task of ``DIP_TASKS`` the worst ratio of an evaluation's mean return to the
        step-0 mean), ``it_pays`` (per task whether the final mean reaches both the step-0 mean and scratch's
        final mean) and ``iqm_above_scratch`` (the final IQMs' intervals), each with ``passed`` of ``of`` and
        whether it is ``met``; a goal whose arms did not run is ``None``
    """
    arms = main["arms"]
    rows = {f"{row['domain']}/{row['task']}": row for row in main["per_task"]}
    checks: dict[str, Any] = {"no_forgetting_dip": None, "it_pays": None, "iqm_above_scratch": None}
    if WARM not in arms:
        return checks
    dips = {}
    for task in (task for task in DIP_TASKS if task in rows):
        curve, initial = rows[task][WARM]["curve"], rows[task][WARM]["initial"]["mean"]
        worst = int(np.argmin(curve))
        dips[task] = {
            "worst_ratio": curve[worst] / initial if initial > 0 else None,
            "at_step": main["aggregate"][WARM]["curve"]["timesteps"][worst],
            "passed": bool(curve[worst] >= DIP_FLOOR * initial),
        }
    if dips:
        passed = sum(dip["passed"] for dip in dips.values())
        checks["no_forgetting_dip"] = {"tasks": dips, "passed": passed, "of": len(dips), "met": passed == len(dips)}
    if SCRATCH not in arms:
        return checks
    pays = {
        task: {
            "final": row[WARM]["mean"],
            "initial": row[WARM]["initial"]["mean"],
            "scratch_final": row[SCRATCH]["mean"],
            "passed": bool(row[WARM]["mean"] >= max(row[WARM]["initial"]["mean"], row[SCRATCH]["mean"])),
        }
        for task, row in rows.items()
    }
    passed = sum(task["passed"] for task in pays.values())
    required = math.ceil(PAYS_FRACTION * len(pays))
    checks["it_pays"] = {
        "tasks": pays,
        "passed": passed,
        "of": len(pays),
        "required": required,
        "met": passed >= required,
    }
    warm, scratch = main["aggregate"][WARM]["final"], main["aggregate"][SCRATCH]["final"]
    checks["iqm_above_scratch"] = {"warm": warm, "scratch": scratch, "met": bool(warm["ci"][0] > scratch["ci"][1])}
    return checks


def describe_checks(checks: dict[str, Any]) -> str:
    """:return: the goal checks, with their numbers, as lines for the terminal"""
    lines = ["Goals (warm start, main block; only the tasks run count):"]
    dip = checks["no_forgetting_dip"]
    if dip is None:
        lines.append(f"- no forgetting dip: not checked (needs the {WARM} arm on one of {', '.join(DIP_TASKS)})")
    else:
        worst = ", ".join(
            f"{task} {describe_ratio(value['worst_ratio'])} at step {value['at_step']}"
            for task, value in dip["tasks"].items()
        )
        lines.append(
            f"- no forgetting dip (every evaluation >= {DIP_FLOOR} x step 0): {dip['passed']} of {dip['of']} tasks "
            f"[{'met' if dip['met'] else 'missed'}]; worst ratio {worst}"
        )
    pays = checks["it_pays"]
    if pays is None:
        lines.append(f"- it pays: not checked (needs the {WARM} and {SCRATCH} arms)")
        return "\n".join(lines)
    missed = [task for task, value in pays["tasks"].items() if not value["passed"]]
    lines.append(
        f"- it pays (final >= max(step 0, scratch's final)): {pays['passed']} of {pays['of']} tasks "
        f"(goal: 6 of 8, here {pays['required']} of {pays['of']}) [{'met' if pays['met'] else 'missed'}]"
        + (f"; not on {', '.join(missed)}" if missed else "")
    )
    iqm = checks["iqm_above_scratch"]
    lines.append(
        f"- IQM above scratch's, 95 % intervals apart: {WARM} {describe_iqm(iqm['warm'])} vs {SCRATCH} "
        f"{describe_iqm(iqm['scratch'])} [{'met' if iqm['met'] else 'missed'}]"
    )
    return "\n".join(lines)


def describe_ratio(ratio: float | None) -> str:
    """:return: a ratio to the step-0 return, ``n/a`` where that return was not positive"""
    return "n/a" if ratio is None else f"{ratio:.2f}"


def describe_iqm(value: dict[str, Any]) -> str:
    """:return: an IQM with its interval, as ``412.3 [380.1, 440.0]``"""
    return f"{value['iqm']:.1f} [{value['ci'][0]:.1f}, {value['ci'][1]:.1f}]"


def seconds_per_1k_steps(
    args: argparse.Namespace, pretrain_seconds: list[float], runs: list[dict[str, Any]]
) -> dict[str, float]:
    """:return: the mean wall-clock time of 1000 steps of pre-training and of fine-tuning (its evaluations included)"""
    timing = {"finetune": 1000 * float(np.mean([run["seconds"] for run in runs])) / args.finetune_steps}
    if pretrain_seconds:
        timing["pretrain"] = 1000 * float(np.mean(pretrain_seconds)) / args.pretrain_steps
    return timing


def markdown_table(summary: dict[str, Any]) -> str:
    """:return: a block's final returns (mean ± std over seeds) and step-0 means per task, and its IQMs, in markdown"""
    arms = summary["arms"]
    lines = [
        f"| domain | task | {' | '.join(arm_label(arm) for arm in arms)} | step 0: {' / '.join(arms)} |",
        f"|---|---|{'---|' * (len(arms) + 1)}",
    ]
    for row in summary["per_task"]:
        cells = [f"{row[arm]['mean']:.1f} ± {row[arm]['std']:.1f}" for arm in arms]
        initial = " / ".join(f"{row[arm]['initial']['mean']:.1f}" for arm in arms)
        lines.append(f"| {row['domain']} | {row['task']} | {' | '.join(cells)} | {initial} |")
    iqms = [describe_iqm(summary["aggregate"][arm]["final"]) for arm in arms]
    grid = f"{len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds"
    lines.append(f"| IQM [95 % CI] | {grid} | {' | '.join(iqms)} | |")
    areas = [f"{summary['aggregate'][arm]['normalised_area']:.3f}" for arm in arms]
    lines.append(f"| return / step 0, mean after step 0 | | {' | '.join(areas)} | |")
    return "\n".join(lines)


def plot(
    cache: dict[str, Any], blocks: dict[str, dict[str, Any]], summaries: dict[str, Any], args: argparse.Namespace
) -> None:
    """
    Evaluation return against fine-tuning steps: one panel per task (mean ± std over the seeds of each arm
    that ran on it) and one per block (the IQM over tasks x seeds with its 95 % band).
    """
    panels: dict[tuple[str, str], dict[str, list[int]]] = {}
    for block in blocks.values():
        for pair in block["tasks"]:
            for arm in block["arms"]:
                panels.setdefault(pair, {}).setdefault(arm, block["seeds"])
    count = len(panels) + len(summaries)
    columns = min(4, count)
    rows = math.ceil(count / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.8 * columns, 3.0 * rows + 0.6), squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    colours = {arm: f"C{index}" for index, arm in enumerate(ARMS)}
    for ax, ((domain, task), arms) in zip(axes.flat, panels.items()):
        for arm, seeds in arms.items():
            runs = [cache[run_key(domain, task, arm, seed)] for seed in seeds]
            returns = np.array([run["returns"] for run in runs])
            mean, std = returns.mean(axis=0), returns.std(axis=0)
            ax.plot(runs[0]["timesteps"], mean, color=colours[arm], label=arm_label(arm))
            ax.fill_between(runs[0]["timesteps"], mean - std, mean + std, color=colours[arm], alpha=0.15)
        ax.set_title(f"{domain} {task}", fontsize="medium")
    for ax, (name, summary) in zip(axes.flat[len(panels) :], summaries.items()):
        for arm, aggregate in summary["aggregate"].items():
            curve = aggregate["curve"]
            ax.plot(curve["timesteps"], curve["iqm"], color=colours[arm], label=arm_label(arm))
            ax.fill_between(curve["timesteps"], curve["low"], curve["high"], color=colours[arm], alpha=0.15)
        ax.set_title(f"IQM, {name}: {len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds", fontsize="medium")
    for ax in axes.flat[:count]:
        ax.set_xlabel("fine-tuning env steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
    handles = {label: handle for ax in axes.flat[:count] for handle, label in zip(*ax.get_legend_handles_labels())}
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=min(4, len(handles)), fontsize="small")
    episodes = ", ".join(f"{domain} {args.eval_episodes[domain]}" for domain in dict.fromkeys(d for d, _ in panels))
    fig.suptitle(
        f"SAC fine-tuning after {args.pretrain_steps:,} reward-free SEMDICE steps: tasks mean ± std over seeds, "
        f"IQM with a bootstrap {CONFIDENCE:.0%} band\ndeterministic policy, episodes per evaluation: {episodes}",
        fontsize="medium",
    )
    legend_rows = math.ceil(len(handles) / 4)
    fig.tight_layout(rect=(0, 0.05 * legend_rows / rows, 1, 1))
    args.figure.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.figure, dpi=120)
    plt.close(fig)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """:return: the study's configuration"""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--domains", nargs="+", default=["walker", "quadruped"], choices=DOMAINS)
    parser.add_argument("--tasks", nargs="+", help="task names to run (default: every task of each domain)")
    parser.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    parser.add_argument("--arms", nargs="+", default=[SCRATCH, "plain", WARM], choices=ARMS, help="arms on --tasks")
    parser.add_argument(
        "--ablation-arms", nargs="*", default=list(ABLATION_ARMS), choices=ARMS,
        help=f"arms run beside {WARM} on --ablation-tasks x --ablation-seeds (none: no ablation block)",
    )  # fmt: skip
    parser.add_argument(
        "--ablation-tasks", nargs="+", default=["walker/stand", "walker/walk"], metavar="DOMAIN/TASK",
        help="the ablation block's tasks",
    )  # fmt: skip
    parser.add_argument(
        "--ablation-seeds", nargs="+", type=int, default=[100],
        help="the ablation block's seeds: by default a tuning seed, not one of the reported --seeds, as the "
        "ablations choose WarmStart's defaults",
    )  # fmt: skip
    parser.add_argument(
        "--warm-start", default="{}", metavar="JSON",
        help="WarmStart fields that replace its defaults in every warm arm, e.g. '{\"anchor_steps\": 20000}' "
        "(to tune on other seeds than the reported ones; a run made with other fields is redone)",
    )  # fmt: skip
    parser.add_argument("--pretrain-steps", type=int, default=50_000, help="SEMDICE env steps per domain and seed")
    parser.add_argument(
        "--pretrained-dir",
        type=Path,
        default=None,
        help="fine-tune the SEMDICE models saved by scripts/benchmark_urlb.py --save-models instead of pre-training",
    )
    parser.add_argument("--finetune-steps", type=int, default=8000, help="SAC env steps per task and seed")
    parser.add_argument("--net-width", type=int, default=256, help="width of the two hidden layers of every network")
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--learning-starts", type=int, default=1000, help="warm-up steps before a run's updates")
    parser.add_argument("--eval-every", type=int, default=1000, help="env steps between evaluations (and one at 0)")
    parser.add_argument(
        "--eval-episodes", nargs="+", default=[], metavar="DOMAIN=N",
        help=f"episodes per evaluation, per domain (default: {' '.join(f'{d}={n}' for d, n in EVAL_EPISODES.items())})",
    )  # fmt: skip
    parser.add_argument("--device", default="auto", help="torch device")
    parser.add_argument("--out", type=Path, default=Path("benchmarks/finetune_study.json"))
    parser.add_argument("--figure", type=Path, default=Path("benchmarks/finetune_study.png"))
    parser.add_argument("--cache-dir", type=Path, default=Path("logs/finetune_study"), help="models and finished runs")
    parser.add_argument("--workers", type=int, default=1, help="runs at a time, on a local Ray (1: serially, no Ray)")
    parser.add_argument("--ray-address", default=None, help="run on this Ray cluster instead (e.g. auto)")
    args = parser.parse_args(argv)
    if not 0 < args.eval_every <= args.finetune_steps or args.finetune_steps % args.eval_every:
        parser.error("--eval-every must divide --finetune-steps, so that the last evaluation is the final return")
    try:
        args.eval_episodes = parse_eval_episodes(args.eval_episodes)
        args.warm_start = parse_warm_start(args.warm_start)
        args.ablation_tasks = [parse_task_id(task_id) for task_id in dict.fromkeys(args.ablation_tasks)]
        check_backend(args.workers, args.ray_address)
    except ValueError as error:
        parser.error(str(error))
    domains = set(args.domains) | ({domain for domain, _ in args.ablation_tasks} if args.ablation_arms else set())
    missing = sorted(domains - set(args.eval_episodes))
    if missing:
        parser.error(f"--eval-episodes has no entry for {', '.join(missing)}: add e.g. {missing[0]}=10")
    return args


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """
    Run the study (or its missing runs), write the JSON and the figure, print the tables and the goal checks.

    :param argv: command-line arguments (default: ``sys.argv``)
    :return: what was written to ``--out``
    """
    args = parse_args(argv)
    # Nothing here renders; dm-control reads MUJOCO_GL when the first environment is made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    blocks = study_blocks(args)
    grid = grid_runs(blocks)
    pretrained = sorted({(domain, seed) for domain, _, arm, seed in grid if arm != SCRATCH})
    settings = run_settings(args, pretrained)
    fingerprint = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    # Absolute: Ray workers need not share this process's working directory.
    folder = args.cache_dir.resolve() / fingerprint
    folder.mkdir(parents=True, exist_ok=True)
    save_json(folder / "settings.json", settings)
    if args.pretrained_dir is not None:
        adopt_pretrained(args, folder, pretrained)

    cache = run_study(args, grid, folder)
    if args.pretrained_dir is not None:
        settings["pretrained_dir"] = relative_to(args.pretrained_dir, ROOT)
    runs = [cache[run_key(*run)] for run in grid]
    pretrain_keys = [pretrain_key(domain, seed) for domain, seed in pretrained]
    pretrain_seconds = {key: cache[key]["seconds"] for key in pretrain_keys if key in cache}
    summaries = {name: summarise_block(cache, block) for name, block in blocks.items()}
    checks = check_goals(summaries["main"])
    timing = seconds_per_1k_steps(args, list(pretrain_seconds.values()), runs)
    selection = {name: {key: summary[key] for key in ("arms", "tasks", "seeds")} for name, summary in summaries.items()}
    bootstrap = {"resamples": BOOTSTRAP_RESAMPLES, "confidence": CONFIDENCE, "seed": BOOTSTRAP_SEED}
    results = {
        "config": {**settings, "blocks": selection, "device": args.device, "bootstrap": bootstrap},
        "warm_starts": {
            arm: recorded_warm_start(arm, args.warm_start) for arm in dict.fromkeys(a for _, _, a, _ in grid)
        },
        "seconds_per_1k_steps": timing,
        "pretrain_seconds": pretrain_seconds,
        "blocks": summaries,
        "checks": checks,
        "runs": runs,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_json(args.out, results)
    plot(cache, blocks, summaries, args)
    for name, summary in summaries.items():
        print(f"\n{name.capitalize()} block: final evaluation return, mean ± std over seeds")
        print(markdown_table(summary))
    print(f"\n{describe_checks(checks)}")
    print(f"\nWrote {args.out} and {args.figure}")
    print("Wall-clock seconds per 1000 steps: " + ", ".join(f"{name} {value:.1f}" for name, value in timing.items()))
    return results


if __name__ == "__main__":
    main()
