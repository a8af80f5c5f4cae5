"""
Reward-free pre-training on URLB: SEMDICE vs APT (SAC on a particle-based intrinsic reward) vs CIC (a skill-conditioned
SAC on APT's reward in a learned embedding) vs the uniform random policy, measured by the state entropy of the policy
along the way.

The evaluation protocol is :func:`sb3_semdice.evaluation.state_entropy`'s: the stochastic policy, ``n_states`` states
of complete episodes whatever the domain's episode length, a k-NN estimate in the fixed per-domain units. It runs at
step 0 and after every 1/``eval_points`` of the budget; the random policy does not change, so it is measured once per
seed and its curve is flat. CIC is measured twice at each evaluation, both times through
:class:`~sb3_semdice.evaluation.SkillPolicy`: as it behaves in pre-training, its skills redrawn at every episode start
and every ``skill_update_freq`` steps (``entropy``, its curve), and with the fixed skill that fine-tuning starts from
(``entropy_finetuning_skill``).

Each run (domain, method, seed) is a task of :mod:`sb3_semdice.experiments.grid`, cached under a key made of its
configuration (:func:`run_key`), so that a cached run is found again as long as nothing it depends on changed.
"""

from __future__ import annotations

import copy
import functools
import hashlib
import json
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import numpy as np
from tqdm import tqdm

from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC
from sb3_semdice.baselines.cic import FINETUNING_SKILL
from sb3_semdice.common.files import atomic_path
from sb3_semdice.envs import urlb_env_id
from sb3_semdice.evaluation import SkillPolicy, state_entropy
from sb3_semdice.experiments.callbacks import TrainStats
from sb3_semdice.experiments.defaults import EVAL_SEED_OFFSET, class_defaults, semdice_defaults
from sb3_semdice.experiments.grid import GridRun, PermanentRunError, load_json
from sb3_semdice.experiments.plotting import pyplot, save_figure
from sb3_semdice.semdice.policies import DEFAULT_NET_ARCH

# The methods of the benchmark; the command runs all of them unless told a subset, so that its default remakes the
# committed table and figure.
METHODS = ("semdice", "apt", "cic", "random")
ALGORITHMS: dict[str, type[SEMDICE] | type[APT] | type[CIC]] = {"semdice": SEMDICE, "apt": APT, "cic": CIC}
# The entropy curves a run measures: every method's, and CIC's with its fine-tuning skill beside it.
ENTROPY_FIGURES = ("entropy", "entropy_finetuning_skill")
# What a run measured, which a run made again for its model must reproduce; its timings may differ.
FIGURES = ("steps", *ENTROPY_FIGURES, "diagnostics")
# Seeds of one (domain, method) in the order they ran: [(seed, run's cached result)].
SeededRuns = dict[tuple[str, str], list[tuple[int, dict[str, Any]]]]


@dataclass(frozen=True)
class PretrainingSettings:
    """
    What every run of the benchmark depends on. Every learning method gets the same network sizes, batch size,
    learning rate, warm-up, update frequency and env-step budget: APT's and CIC's settings are given explicitly (CIC's
    encoders get the same hidden sizes), SEMDICE's are its class defaults, unless ``semdice_kwargs`` replaces them
    (:func:`unmatched_settings` compares them).

    :param steps: env-step budget of each run
    :param eval_points: evaluations after step 0, every ``steps / eval_points`` steps
    :param n_states: states per entropy evaluation
    :param entropy_k: neighbour of the entropy estimator
    :param learning_starts: uniform random warm-up steps
    :param train_freq: env steps per gradient update
    :param semdice_kwargs: SEMDICE keywords that replace its class defaults
    :param net_arch: APT's and CIC's hidden sizes
    :param batch_size: APT's and CIC's batch size
    :param learning_rate: APT's and CIC's learning rate
    :param gamma: APT's and CIC's discount
    :param apt_knn_k: APT's k nearest neighbours
    :param apt_kwargs: further APT / SAC keywords
    :param cic_knn_k: CIC's k nearest neighbours
    :param cic_kwargs: further CIC / SAC keywords (``skill_dim``, ``temperature``, ...)
    :param device: torch device of the models
    :param save_models: folder for each trained model (:func:`model_path`), or ``None``
    """

    steps: int = 50_000
    eval_points: int = 10
    n_states: int = 10_000
    entropy_k: int = 12
    learning_starts: int = 5000
    train_freq: int = 2
    semdice_kwargs: dict[str, Any] = field(default_factory=dict)
    net_arch: list[int] = field(default_factory=lambda: [256, 256])
    batch_size: int = 256
    learning_rate: float = 3e-4
    gamma: float = 0.99
    apt_knn_k: int = 12
    apt_kwargs: dict[str, Any] = field(default_factory=dict)
    cic_knn_k: int = 16
    cic_kwargs: dict[str, Any] = field(default_factory=dict)
    device: str = "cpu"
    save_models: Path | None = None


class PlannedRun(NamedTuple):
    """One (domain, method, seed) run with its configuration and cache key."""

    domain: str
    method: str
    seed: int
    config: dict[str, Any]
    key: str


def unmatched_settings(settings: PretrainingSettings) -> list[str]:
    """
    :return: each network or optimisation setting in which SEMDICE (class defaults + ``semdice_kwargs``) and APT
        differ
    """
    defaults = semdice_defaults()
    semdice, policy = defaults["SEMDICE"], defaults["SEMDICEPolicy"]
    semdice.update(settings.semdice_kwargs)
    policy.update(settings.semdice_kwargs.get("policy_kwargs", {}))
    arch = DEFAULT_NET_ARCH if policy["net_arch"] is None else policy["net_arch"]
    state_arch = DEFAULT_NET_ARCH if policy["state_net_arch"] is None else policy["state_net_arch"]
    pairs = {
        "batch_size": (semdice["batch_size"], settings.batch_size),
        "learning_rate": (semdice["learning_rate"], settings.learning_rate),
        "gamma": (semdice["gamma"], settings.gamma),
        "net_arch": (list(arch), settings.net_arch),
        "state_net_arch": (list(state_arch), settings.net_arch),
    }
    return [
        f"SEMDICE's {name} is {mine!r}, APT's {theirs!r}" for name, (mine, theirs) in pairs.items() if mine != theirs
    ]


def shared_config(settings: PretrainingSettings) -> dict[str, Any]:
    """:return: the settings every run's result depends on"""
    return {
        "steps": settings.steps,
        "eval_points": settings.eval_points,
        "n_states": settings.n_states,
        "entropy_k": settings.entropy_k,
    }


def method_config(settings: PretrainingSettings, method: str) -> dict[str, Any]:
    """:return: the model's keyword arguments (JSON-able); empty for the random policy"""
    if method == "random":
        return {}
    common = {
        "learning_rate": settings.learning_rate,
        "buffer_size": settings.steps,
        "batch_size": settings.batch_size,
        "learning_starts": settings.learning_starts,
        "train_freq": settings.train_freq,
        "gradient_steps": 1,
        "gamma": settings.gamma,
    }
    if method == "semdice":
        # Only the budget: everything else is SEMDICE's class defaults, or what semdice_kwargs replaces.
        budget = ("buffer_size", "learning_starts", "train_freq", "gradient_steps")
        return {**{key: common[key] for key in budget}, **settings.semdice_kwargs}
    if method == "cic":
        # CIC's own settings, its class defaults among them, are explicit: they are part of its runs' keys.
        return {
            **common,
            **class_defaults(CIC),
            "knn_k": settings.cic_knn_k,
            "policy_kwargs": {"net_arch": settings.net_arch, "encoder_net_arch": settings.net_arch},
            **settings.cic_kwargs,
        }
    return {
        **common,
        "knn_k": settings.apt_knn_k,
        "policy_kwargs": {"net_arch": settings.net_arch},
        **settings.apt_kwargs,
    }


def run_config(settings: PretrainingSettings, method: str) -> dict[str, Any]:
    """
    :return: everything a run of ``method`` depends on, SEMDICE's class defaults included (its cache key's
        input)
    """
    config = {**shared_config(settings), "model": method_config(settings, method)}
    if method == "semdice":
        config["class_defaults"] = semdice_defaults(config["model"])
    if method == "cic":
        config["finetuning_skill"] = FINETUNING_SKILL
    return config


def run_key(domain: str, method: str, seed: int, config: dict[str, Any]) -> str:
    """:return: the cache key of one run: its domain, method and seed, and a digest of its configuration"""
    digest = hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:12]
    return f"{domain}/{method}/seed{seed}/{digest}"


def model_path(folder: Path, domain: str, method: str, seed: int) -> Path:
    """:return: where ``save_models`` keeps the model of one run"""
    return folder / f"{domain}_{method}_seed{seed}.zip"


def run_one(
    domain: str,
    method: str,
    seed: int,
    settings: PretrainingSettings,
    config: dict[str, Any],
    progress: tqdm,
    cached: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """
    Pre-train one method on one domain with one seed, evaluating along the way.

    :param config: the run's configuration (:func:`run_config`), recorded with its result
    :param cached: the run's cached result, when it runs again only to make the model that ``settings.save_models``
        lacks: the model is saved only if the run's figures come out the same (:func:`check_same_figures`), and the
        cached result is returned as it was
    :return: the evaluation steps, the entropy at each (:func:`measure_entropy`), the seconds spent learning and
        evaluating, the env steps/s while learning and the means of the training diagnostics between evaluations
    """
    env_id = urlb_env_id(domain, "pretrain")
    eval_seed = EVAL_SEED_OFFSET + seed
    chunk = settings.steps // settings.eval_points
    steps = [i * chunk for i in range(settings.eval_points + 1)]
    measure: dict[str, Any] = dict(n_states=settings.n_states, k=settings.entropy_k, seed=eval_seed)
    eval_seconds = train_seconds = 0.0

    if method == "random":
        start = time.perf_counter()
        entropy = state_entropy("random", env_id, **measure)
        eval_seconds = time.perf_counter() - start
        progress.update(settings.steps)
        return {"config": config, "steps": steps, "entropy": [entropy] * len(steps), "eval_seconds": eval_seconds}

    env = gym.make(env_id)
    eval_env = gym.make(env_id)
    # A copy: SB3 writes into the policy_kwargs it is given (use_sde), which would change the recorded config.
    model = ALGORITHMS[method]("MlpPolicy", env, seed=seed, device=settings.device, **copy.deepcopy(config["model"]))
    train_stats = TrainStats()
    entropies: dict[str, list[float]] = {}
    history = []
    try:
        for i, step in enumerate(steps):
            if i > 0:
                start = time.perf_counter()
                with warnings.catch_warnings():
                    if settings.steps > model.learning_starts:
                        # A chunk may end inside the warm-up; SEMDICE's warning is for a run that never updates.
                        warnings.filterwarnings(
                            "ignore", message="total_timesteps=.*before any update", category=UserWarning
                        )
                    model.learn(chunk, callback=train_stats, reset_num_timesteps=i == 1)
                train_seconds += time.perf_counter() - start
                progress.update(chunk)
                history.append({"step": step, **train_stats.pop()})
            start = time.perf_counter()
            for figure, value in measure_entropy(model, eval_env, measure).items():
                entropies.setdefault(figure, []).append(value)
            eval_seconds += time.perf_counter() - start
            progress.set_postfix_str(f"{domain}/{method}/seed{seed} step {step}: H={entropies['entropy'][-1]:.2f}")
        result = {
            "config": config,
            "steps": steps,
            **entropies,
            "train_seconds": train_seconds,
            "eval_seconds": eval_seconds,
            "steps_per_second": settings.steps / train_seconds,
            "diagnostics": history,
        }
        if cached is not None:
            check_same_figures(f"{domain}/{method}/seed{seed}", cached, result)
        if settings.save_models is not None:
            with atomic_path(model_path(settings.save_models, domain, method, seed), suffix=".zip") as temporary:
                model.save(temporary)
    finally:
        env.close()
        eval_env.close()
    return result if cached is None else cached


def measure_entropy(model: SEMDICE | APT | CIC, env: gym.Env, measure: dict[str, Any]) -> dict[str, float]:
    """
    :param measure: :func:`~sb3_semdice.evaluation.state_entropy`'s settings
    :return: the model's state entropy now, ``entropy``; for CIC as it behaves in pre-training, its skills redrawn,
        and beside it ``entropy_finetuning_skill``, under the skill that fine-tuning fixes
    """
    if not isinstance(model, CIC):
        return {"entropy": state_entropy(model, env, **measure)}
    return {
        "entropy": state_entropy(SkillPolicy(model), env, **measure),
        "entropy_finetuning_skill": state_entropy(SkillPolicy(model, skill=FINETUNING_SKILL), env, **measure),
    }


def check_same_figures(name: str, cached: dict[str, Any], result: dict[str, Any]) -> None:
    """
    Refuse a run made again for its model whose figures (``FIGURES``: its entropy curves and training diagnostics,
    not its timings) differ from its cached result's: its model is not the one those figures were measured on.

    :param name: the run, as the message names it
    :raises PermanentRunError: naming the first figure that differs, and the fix
    """
    # Through JSON, as the cached result went: its tuples are lists, its floats the same floats.
    made = json.loads(json.dumps(result))
    for figure in FIGURES:
        if cached.get(figure) != made.get(figure):
            raise PermanentRunError(
                f"{name} was run again to make its model, and its {figure!r} came out different from the cached "
                f"result's (cached {cached.get(figure)!r}, now {made.get(figure)!r}; another machine or library "
                "version?). Its model was not saved and its cached result is kept: run with rerun (--rerun) to "
                "replace the cached results with new runs and their models."
            )


def plan_runs(
    settings: PretrainingSettings, domains: list[str], methods: list[str], seeds: list[int]
) -> list[PlannedRun]:
    """:return: every (domain, method, seed) run asked for, with its configuration and cache key"""
    plan = []
    for domain in domains:
        for method in methods:
            config = run_config(settings, method)
            for seed in seeds:
                plan.append(PlannedRun(domain, method, seed, config, run_key(domain, method, seed, config)))
    return plan


def needs_model(run: PlannedRun, cache: dict[str, Any], settings: PretrainingSettings) -> bool:
    """
    :param cache: the cached runs, by key
    :return: whether the run is cached but ``settings.save_models`` wants its model and the folder lacks it (the
        cache keeps results, not models, e.g. in a fresh clone)
    """
    if run.key not in cache or settings.save_models is None or run.method == "random":
        return False
    return not model_path(settings.save_models, run.domain, run.method, run.seed).exists()


def needs_run(run: PlannedRun, cache: dict[str, Any], settings: PretrainingSettings, rerun: bool = False) -> bool:
    """
    :param cache: the cached runs, by key
    :param rerun: whether to run again what is cached
    :return: whether the run must be done: it is not cached, ``rerun`` asks for it, or it must make its model
        (:func:`needs_model`)
    """
    return rerun or run.key not in cache or needs_model(run, cache, settings)


def model_remakes(plan: list[PlannedRun], settings: PretrainingSettings, cache: Path) -> list[str]:
    """:return: a line for each cached run that runs again to make its model (:func:`needs_model`), saying why"""
    cached = load_json(cache)
    return [
        f"{run.domain}/{run.method}/seed{run.seed} is cached, but "
        f"{model_path(settings.save_models, run.domain, run.method, run.seed)} is missing: it runs again to make its "
        "model, which is saved only if the run reproduces its cached figures (the cached result is kept either way)."
        for run in plan
        if settings.save_models is not None and needs_model(run, cached, settings)
    ]


def grid_runs(plan: list[PlannedRun], settings: PretrainingSettings, cache: Path, rerun: bool = False) -> list[GridRun]:
    """
    :return: the planned runs that must be done (see :func:`needs_run`), as grid tasks of ``settings.steps`` steps;
        a run that is done only to make its model is handed its cached result (``run_one``'s ``cached``)
    """
    cached = load_json(cache)
    return [
        GridRun(
            run.key,
            f"{run.domain}/{run.method}/seed{run.seed}",
            functools.partial(run_one, cached=cached[run.key])
            if not rerun and needs_model(run, cached, settings)
            else run_one,
            (run.domain, run.method, run.seed, settings, run.config),
            settings.steps,
        )
        for run in plan
        if needs_run(run, cached, settings, rerun)
    ]


def aggregate(runs: SeededRuns) -> dict[str, Any]:
    """
    :return: {domain: {method: {steps, entropy[step][seed], final_entropy[seed], seeds, steps_per_second}}}, and
        for CIC ``entropy_finetuning_skill`` and ``final_entropy_finetuning_skill`` alike
    """
    result: dict[str, Any] = {}
    for (domain, method), seeded in runs.items():
        data: dict[str, Any] = {"steps": seeded[0][1]["steps"]}
        for figure in ENTROPY_FIGURES:
            if figure in seeded[0][1]:
                curves = np.array([run[figure] for _, run in seeded])  # [seed, step]
                data[figure] = curves.T.tolist()
                data[f"final_{figure}"] = curves[:, -1].tolist()
        data["seeds"] = [seed for seed, _ in seeded]
        data["steps_per_second"] = [run.get("steps_per_second") for _, run in seeded]
        result.setdefault(domain, {})[method] = data
    return result


def collect(plan: list[PlannedRun], cache: Path) -> dict[str, Any]:
    """:return: the planned runs' results from the cache, aggregated (:func:`aggregate`)"""
    # Re-read: the grid merged its runs in, beside those of any other process sharing this cache.
    cached = load_json(cache)
    missing = [f"{run.domain}/{run.method}/seed{run.seed}" for run in plan if run.key not in cached]
    if missing:
        raise LookupError(
            f"{cache} lacks the finished runs {', '.join(missing)} (was it moved aside as corrupt, or edited?): "
            "run the benchmark again to redo them."
        )
    runs: SeededRuns = {}
    for run in plan:
        runs.setdefault((run.domain, run.method), []).append((run.seed, cached[run.key]))
    return aggregate(runs)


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
    """
    :return: the final entropy of each method on each domain (mean ± std over seeds; CIC's with its fine-tuning
        skill beside it), and the steps each needs to reach APT's final entropy where every domain ran APT
    """
    with_apt = all("apt" in result[domain] for domain in domains)
    header = " | ".join(methods) + (" | steps to reach APT's final: " + " / ".join(methods) if with_apt else "")
    lines = [f"| domain | {header} |", "|---|" + "---|" * (len(methods) + with_apt)]
    for domain in domains:
        cells = []
        for method in methods:
            data = result[domain][method]
            cell = _mean_and_std(data["final_entropy"])
            if "final_entropy_finetuning_skill" in data:
                cell += f" (fine-tuning skill: {_mean_and_std(data['final_entropy_finetuning_skill'])})"
            cells.append(cell)
        if with_apt:
            reach = [result[domain][method]["steps_to_apt_final"] for method in methods]
            cells.append(" / ".join("never" if steps is None else f"{steps:,}" for steps in reach))
        lines.append(f"| {domain} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _plot_curve(ax: Any, steps: list[int], entropy: list[list[float]], label: str, **style: Any) -> str:
    """Draw one entropy curve (``entropy[step][seed]``), mean ± std over seeds; :return: its colour"""
    values = np.array(entropy)
    mean, std = values.mean(axis=1), values.std(axis=1)
    (line,) = ax.plot(steps, mean, marker="o", markersize=3, label=f"{label} (n={values.shape[1]})", **style)
    ax.fill_between(steps, mean - std, mean + std, alpha=0.2, color=line.get_color())
    return line.get_color()


def _mean_and_std(values: list[float]) -> str:
    return f"{np.mean(values):.2f} ± {np.std(values):.2f}"


def plot_entropy_curves(result: dict[str, Any], domains: list[str], path: Path) -> None:
    """
    Draw the entropy curves to ``path``: mean ± std over seeds, one panel per domain; CIC's with its fine-tuning skill
    dashed, in the colour of its own.
    """
    plt = pyplot()
    fig, axes = plt.subplots(1, len(domains), figsize=(5.5 * len(domains), 4), squeeze=False)
    for ax, domain in zip(axes[0], domains, strict=True):
        for method, data in result[domain].items():
            color = _plot_curve(ax, data["steps"], data["entropy"], method)
            if "entropy_finetuning_skill" in data:
                label = f"{method}, fine-tuning skill"
                _plot_curve(ax, data["steps"], data["entropy_finetuning_skill"], label, color=color, linestyle="--")
        ax.set_title(f"{domain} ({urlb_env_id(domain, 'pretrain')})")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("state entropy of the policy (nats, scaled units)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    save_figure(fig, path, dpi=120)
