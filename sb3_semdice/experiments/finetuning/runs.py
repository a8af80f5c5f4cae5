"""
The fine-tuning study's runs (:mod:`sb3_semdice.experiments.finetuning.config`): SEMDICE's pre-training or the
adoption of its saved models, and the fine-tuning runs of every arm, on the grid runner.

Finished runs are cached in ``<cache_dir>/<fingerprint>/`` (the pre-trained zips and ``runs.json``), where the
fingerprint hashes the settings that a run's result depends on (:func:`run_settings`): a re-run skips them, so an
interrupted study resumes, and more seeds, tasks or arms add to the same cache. A warm-start run records its
``WarmStart``; when ``WarmStart``'s defaults change, the runs made with the old ones are redone. Every run is a task
of :mod:`sb3_semdice.experiments.grid`: serial with one worker, on a local Ray with more, on a Ray cluster with a
``ray_address`` (whose nodes must share the cache folder: fine-tuning reads the pre-trained zips).
"""

from __future__ import annotations

import copy
import hashlib
import json
import shutil
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecEnv
from tqdm import tqdm

from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC
from sb3_semdice.common.files import atomic_path
from sb3_semdice.envs import urlb_env_id
from sb3_semdice.experiments.callbacks import FixedStartsEvaluation, evaluate_from_fixed_starts
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET, semdice_defaults
from sb3_semdice.experiments.finetuning.config import (
    DATA_ARMS,
    EXPANSION_ARMS,
    METHOD_ARMS,
    METHOD_NAMES,
    RUN_SETTINGS,
    SCRATCH,
    SEMDICE_METHOD,
    FinetuneStudyConfig,
    arm_label,
    arm_method,
    arm_prior_data,
    arm_warm_start,
    model_name,
    pretrain_key,
    pretrained_buffer_path,
    pretrained_path,
    recorded_prior_data,
    recorded_warm_start,
    run_key,
)
from sb3_semdice.experiments.grid import GridRun, failure_message, load_json, run_grid
from sb3_semdice.experiments.pretraining import ALGORITHMS, PretrainingSettings, method_config
from sb3_semdice.finetune import WarmStart, make_finetune_model
from sb3_semdice.semdice.policies import DEFAULT_NET_ARCH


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


def common_kwargs(config: FinetuneStudyConfig, steps: int, seed: int) -> dict[str, Any]:
    """The algorithm arguments that pre-training, fine-tuning and the scratch baseline share."""
    return {
        "batch_size": config.batch_size,
        "learning_starts": config.learning_starts,
        # A buffer for the whole run, and no larger, so that no memory goes unused.
        "buffer_size": min(steps, 1_000_000),
        "seed": seed,
        "device": config.device,
    }


def network_kwargs(config: FinetuneStudyConfig) -> dict[str, Any]:
    """The actor and critic of every method; SEMDICE's nu and mu get the same hidden layers."""
    return {"net_arch": [config.net_width, config.net_width]}


def baseline_config(config: FinetuneStudyConfig, method: str) -> dict[str, Any]:
    """
    :param method: ``"apt"`` or ``"cic"``
    :return: the method's keyword arguments when the study pre-trains it: the URLB benchmark's settings of the
        method (:func:`~sb3_semdice.experiments.pretraining.method_config`) with the study's budget, networks, batch
        size and warm-up, and SEMDICE's update rate, so that every pre-training method gets the same
    """
    settings = PretrainingSettings(
        steps=config.pretrain_steps,
        learning_starts=config.learning_starts,
        train_freq=semdice_defaults()["SEMDICE"]["train_freq"],
        net_arch=network_kwargs(config)["net_arch"],
        batch_size=config.batch_size,
    )
    return method_config(settings, method)


def pretrain(
    domain: str, seed: int, config: FinetuneStudyConfig, path: Path, method: str, progress: tqdm
) -> dict[str, float]:
    """
    Pre-train SEMDICE (or, for their arms, APT or CIC: :func:`baseline_config`) reward-free on the domain and save it,
    its replay buffer (with each transition's physics state, for the data hand-off) beside it
    (:func:`~sb3_semdice.experiments.finetuning.config.pretrained_buffer_path`). Keeping the states changes no weight.

    :return: the wall-clock ``seconds`` it took
    """
    start = time.perf_counter()
    env = make_vec_env(urlb_env_id(domain, "pretrain"), seed=seed)
    keep_states: dict[str, Any] = {"replay_buffer_kwargs": {"store_physics_states": True}}
    model: SEMDICE | APT | CIC
    if method == SEMDICE_METHOD:
        policy_kwargs = {**network_kwargs(config), "state_net_arch": network_kwargs(config)["net_arch"]}
        kwargs = common_kwargs(config, config.pretrain_steps, seed)
        model = SEMDICE("MlpPolicy", env, policy_kwargs=policy_kwargs, **kwargs, **keep_states)
    else:
        # A copy: SB3 writes into the policy_kwargs it is given.
        kwargs = copy.deepcopy(baseline_config(config, method))
        model = ALGORITHMS[method]("MlpPolicy", env, seed=seed, device=config.device, **kwargs, **keep_states)
    model.learn(config.pretrain_steps, callback=ProgressCallback(progress))
    # The buffer first: a model that exists is one whose pre-training is complete.
    with atomic_path(pretrained_buffer_path(path), suffix=".pkl") as temporary:
        model.save_replay_buffer(temporary)
    with atomic_path(path, suffix=".zip") as temporary:
        model.save(temporary)
    env.close()
    return {"seconds": time.perf_counter() - start}


# A model the grid fine-tunes: its domain, seed and pre-training method.
Pretrained = tuple[str, int, str]


def pretrained_source(pretrained_dir: Path, domain: str, seed: int, method: str = SEMDICE_METHOD) -> Path:
    """:return: ``pretrained_dir``'s model of ``domain``, ``seed`` and ``method``, which must exist"""
    source = pretrained_dir / f"{domain}_{method}_seed{seed}.zip"
    if not source.exists():
        drop = "--pretrained-dir" if method == SEMDICE_METHOD else f"the {method} arm"
        fix = f"pre-train it or drop {drop}"
        raise SystemExit(
            f"error: --pretrained-dir has no {source.name}; {fix} (scripts/benchmark_urlb.py --methods {method} "
            "--save-models makes it)."
        )
    return source


def run_settings(config: FinetuneStudyConfig, pretrained: list[Pretrained]) -> dict[str, Any]:
    """
    What every run's result depends on, hashed into the cache folder's name. Besides the budget, that is each
    adopted model's content, or (when the study pre-trains) SEMDICE's class defaults and APT's and CIC's settings
    (:func:`baseline_config`): a re-made model or a changed default must not reuse the runs of the old one. The
    folder the models lie in is not part of it, so models moved elsewhere keep their runs. As every adopted model is
    part of it, arms that fine-tune APT's and CIC's adopted models are best run together with SEMDICE's, in one cache
    folder.

    :param pretrained: the (domain, seed, method) triples whose model the grid fine-tunes
    """
    settings: dict[str, Any] = {name: getattr(config, name) for name in RUN_SETTINGS}
    models = config.pretrained_dir
    if models is None:
        settings["semdice_defaults"] = semdice_defaults()
        settings["baseline_pretraining"] = {method: baseline_config(config, method) for method in METHOD_ARMS.values()}
        return settings
    settings["pretrained_models"] = {
        model_name(*model): hashlib.sha1(pretrained_source(models, *model).read_bytes()).hexdigest()[:12]
        for model in pretrained
    }
    return settings


def cache_folder(config: FinetuneStudyConfig, settings: dict[str, Any]) -> Path:
    """:return: the cache folder of the runs made with ``settings`` (:func:`run_settings`), named by their hash"""
    fingerprint = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:12]
    # Absolute: Ray workers need not share this process's working directory.
    return config.cache_dir.resolve() / fingerprint


def adopt_pretrained(config: FinetuneStudyConfig, folder: Path, needed: list[Pretrained]) -> None:
    """
    Put the models of ``pretrained_dir`` (``scripts/benchmark_urlb.py --save-models``'s
    ``<domain>_<method>_seed<seed>.zip``) where the study looks for its pre-trained models, so that
    nothing is pre-trained again.

    :param folder: the study's cache folder (:func:`cache_folder`)
    :param needed: the (domain, seed, method) triples whose model the grid fine-tunes
    :raises ValueError: for a configuration without ``pretrained_dir``
    """
    if config.pretrained_dir is None:
        raise ValueError("the configuration has no pretrained_dir to adopt models from.")
    for domain, seed, method in needed:
        source = pretrained_source(config.pretrained_dir, domain, seed, method)
        data = load_from_zip_file(source, device="cpu", load_data=True)[0]
        if data is None:
            raise SystemExit(f"error: {source} holds no model data: pass a zip that SEMDICE.save wrote.")
        steps = int(data["num_timesteps"])
        if steps != config.pretrain_steps:
            raise SystemExit(
                f"error: {source} was pre-trained for {steps} steps, not --pretrain-steps {config.pretrain_steps}: "
                f"pass --pretrain-steps {steps}."
            )
        # The fine-tuned arms take the pre-trained networks: scratch must get the same ones to be comparable.
        # A model built with SEMDICE's default networks saved no net_arch: SACPolicy's default (as APT's and CIC's).
        net_arch = data["policy_kwargs"].get("net_arch") or list(DEFAULT_NET_ARCH)
        if net_arch != network_kwargs(config)["net_arch"]:
            raise SystemExit(
                f"error: {source} has hidden layers {net_arch}, not --net-width {config.net_width}'s "
                f"{network_kwargs(config)['net_arch']}: pass the --net-width it was pre-trained with."
            )
        # The data arms' buffer first, where the pre-training saved one: the study takes a model that is there for a
        # finished one, whole or not at all.
        buffer, target = pretrained_buffer_path(source), pretrained_path(folder, domain, seed, method)
        if buffer.exists():
            with atomic_path(pretrained_buffer_path(target), suffix=".pkl") as temporary:
                shutil.copyfile(buffer, temporary)
        with atomic_path(target, suffix=".zip") as temporary:
            shutil.copyfile(source, temporary)


def finetune(
    domain: str, task: str, arm: str, seed: int, config: FinetuneStudyConfig, folder: Path, progress: tqdm
) -> dict[str, Any]:
    """
    Train SAC on one task in one arm, with an evaluation curve.

    :param arm: one of ``ARMS``
    :param folder: the cache folder, holding the pre-trained models
    :return: the run's evaluation curve (``timesteps``, mean ``returns``), ``final_return``, ``seconds``, and
        the ``warm_start`` it ran with
    """
    start = time.perf_counter()
    env_id = urlb_env_id(domain, task)
    env = make_vec_env(env_id, seed=seed)
    eval_env = make_vec_env(env_id, seed=seed + EVAL_SEED_OFFSET)
    kwargs = {**common_kwargs(config, config.finetune_steps, seed), "train_freq": config.train_freq}
    model: OffPolicyAlgorithm
    if arm == SCRATCH:
        model = SAC("MlpPolicy", env, policy_kwargs=network_kwargs(config), **kwargs)
    elif arm in DATA_ARMS:
        path = pretrained_path(folder, domain, seed, DATA_ARMS[arm].method)
        model = make_finetune_model(
            "sac", env, path, warm_start=arm_warm_start(arm, config.warm_start) or False,
            prior_buffer=pretrained_buffer_path(path), prior_data=arm_prior_data(arm),
            copy_actor=DATA_ARMS[arm].copy_actor, **kwargs,
        )  # fmt: skip
    elif arm in EXPANSION_ARMS:
        path = pretrained_path(folder, domain, seed)
        model = make_finetune_model("sac", env, path, expansion=EXPANSION_ARMS[arm], **kwargs)
    else:
        path = pretrained_path(folder, domain, seed, arm_method(arm) or SEMDICE_METHOD)
        model = make_finetune_model("sac", env, path, warm_start=arm_warm_start(arm, config.warm_start), **kwargs)

    episodes = config.eval_episodes[domain]
    eval_seed = seed + EVAL_SEED_OFFSET
    initial_return = evaluate_from_fixed_starts(model, eval_env, episodes, eval_seed)
    if arm in DATA_ARMS and DATA_ARMS[arm].offline_only:
        timesteps, later_returns = train_offline_only(model, config, eval_env, episodes, eval_seed, progress)
    else:
        evaluations = FixedStartsEvaluation(eval_env, episodes, config.eval_every, eval_seed)
        model.learn(config.finetune_steps, callback=[evaluations, ProgressCallback(progress)])
        timesteps, later_returns = evaluations.timesteps, evaluations.returns
    env.close()
    eval_env.close()
    returns = [initial_return, *later_returns]
    seconds = time.perf_counter() - start
    progress.write(f"{domain} {task}, {arm_label(arm)}, seed {seed}: final return {returns[-1]:.1f} ({seconds:.0f} s)")
    return {
        "domain": domain,
        "task": task,
        "arm": arm,
        "seed": seed,
        "warm_start": recorded_warm_start(arm, config.warm_start),
        "prior_data": recorded_prior_data(arm),
        "timesteps": [0, *timesteps],
        "returns": returns,
        "final_return": returns[-1],
        "seconds": seconds,
        # What a warm start's trial decided (None without one).
        "kept_pretrained": getattr(model, "kept_pretrained", None),
        "trial_returns": getattr(model, "trial_returns", None),
    }


def train_offline_only(
    model: OffPolicyAlgorithm, config: FinetuneStudyConfig, eval_env: VecEnv, episodes: int, seed: int, progress: tqdm
) -> tuple[list[int], list[float]]:
    """
    The offline-only arm: at each evaluation point ``t`` the model has had the updates that an online arm has had by
    env step ``t`` (its offline warm-up, then one per ``train_freq`` steps after ``learning_starts``), all on the
    prior data, and no env step.

    :return: the evaluation points (in the online arms' env steps) and the returns there
    """
    prior_data = getattr(model, "prior_data", None)
    offline_updates = 0 if prior_data is None else prior_data.offline_updates
    timesteps = list(range(config.eval_every, config.finetune_steps + 1, config.eval_every))
    returns, done = [], 0
    for step in timesteps:
        due = offline_updates + max(0, step - config.learning_starts) // config.train_freq
        model.train_offline(due - done)  # type: ignore[attr-defined]
        done = due
        returns.append(evaluate_from_fixed_starts(model, eval_env, episodes, seed))
        progress.update(config.eval_every)
    return timesteps, returns


def is_done(
    cache: dict[str, Any], domain: str, task: str, arm: str, seed: int, base: dict[str, Any] | None = None
) -> bool:
    """:return: whether the cache holds the run, made with the arm's current warm start (``base``: ``--warm-start``)"""
    run = cache.get(run_key(domain, task, arm, seed))
    if run is None:
        return False
    if run.get("prior_data") != recorded_prior_data(arm):
        return False
    recorded, current = run.get("warm_start"), recorded_warm_start(arm, base)
    if recorded is None or current is None:
        return recorded == current
    # A field that WarmStart gained after the run was made takes its default, which does what the run did.
    return {**asdict(WarmStart()), **recorded} == current


def run_study(config: FinetuneStudyConfig, runs: list[tuple[str, str, str, int]], folder: Path) -> dict[str, Any]:
    """
    Do every run the cache does not hold yet, under one progress bar counting env steps: the pre-training first,
    then the from-scratch runs, and each fine-tuning run as soon as its pre-trained model exists (it fails, unrun,
    with that model's pre-training).

    :return: the cache's runs
    """
    cache_path = folder / "runs.json"
    cache = load_json(cache_path)
    pending = [run for run in runs if not is_done(cache, *run, config.warm_start)]
    models = {(d, s, method) for d, _, arm, s in pending if (method := arm_method(arm))}
    pretraining = {
        (domain, seed, method): GridRun(
            pretrain_key(domain, seed, method),
            f"pre-training {METHOD_NAMES.get(method, 'SEMDICE')} on {domain}, seed {seed}",
            pretrain,
            (domain, seed, config, pretrained_path(folder, domain, seed, method), method),
            config.pretrain_steps,
        )
        for domain, seed, method in sorted(models)
        if not pretrained_path(folder, domain, seed, method).exists()
    }

    def finetuning(domain: str, task: str, arm: str, seed: int) -> GridRun:
        method = arm_method(arm)
        model = None if method is None else pretraining.get((domain, seed, method))
        return GridRun(
            run_key(domain, task, arm, seed),
            f"{arm_label(arm)} on {domain} {task}, seed {seed}",
            finetune,
            (domain, task, arm, seed, config, folder),
            config.finetune_steps,
            after=() if model is None else (model.key,),
        )

    # The from-scratch runs need no model: they keep the workers busy while the last models are pre-trained.
    ordered = sorted(pending, key=lambda run: run[2] != SCRATCH)
    grid = [*pretraining.values(), *(finetuning(*run) for run in ordered)]
    total = len(pretraining) * config.pretrain_steps + len(pending) * config.finetune_steps
    with tqdm(total=total, desc="finetune study", unit="step", unit_scale=True) as progress:
        failed = run_grid(grid, cache_path, progress, config.workers, config.ray_address)
    if failed:
        raise SystemExit(failure_message(failed))
    return load_json(cache_path)
