"""
The tabular study: exact state entropy versus number of collected trajectories on random MDPs.

The paper's tabular experiment: every method starts from the uniform
policy and, for each of ``trajectories`` rounds,

1. collects one episode in the TRUE MDP with its current policy: s0 ~ p0, and after each step the
   episode continues with probability gamma, so that the data's state-action frequencies are an
   unbiased estimate of the behaviour's discounted occupancy (mean length 1 / (1 - gamma));
2. rebuilds the maximum-likelihood MDP from all of its own data (untried (s, a): uniform next state);
3. updates its policy on that estimate — after every trajectory, no schedule;
4. at log-spaced checkpoints, records the EXACT entropy of its policy's discounted state occupancy
   in the TRUE MDP (a linear solve, no sampling error).

SEMDICE uses the MLE MDP and d_D = the data's empirical state-action distribution mixed with
``smoothing`` of the uniform one, so that the support of d_D is closed under the estimated
dynamics (the raw empirical d_D is not: the last next-state of an episode may never have been acted
in) and rarely tried actions keep support. The f-divergence makes SEMDICE conservative about pairs
with little data; with smoothing 0.01 it stalled on one of five harder MDPs (successors 2,
concentration 0.1) by never retrying the actions that lead to a poorly estimated state, which
0.1 avoids. The baselines plan in the same MLE MDP for their
intrinsic rewards. MaxEnt takes one Frank-Wolfe step per trajectory, with its mixture's occupancy
evaluated in the MLE MDP (a model-based density oracle), runs by drawing a component per episode,
and is scored on its mixture's occupancy in the true MDP.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from sb3_semdice.common.files import atomic_write_text
from sb3_semdice.experiments.plotting import pyplot, save_figure
from sb3_semdice.tabular import (
    PolicyMixture,
    TabularMDP,
    count_based,
    empirical_occupancy,
    entropy,
    maxent,
    mle_mdp,
    optimal_sem,
    particle_reward,
    random_mdp,
    semdice,
    state_counts,
    state_occupancy,
    uniform_policy,
)

LABELS = {
    "semdice": "SEMDICE",
    "maxent": "MaxEnt (Frank-Wolfe mixture)",
    "count": "Count-based 1/√N (soft-optimal)",
    "particle": "Particle −log d_D (soft-optimal, APT)",
    "count_greedy": "Count-based, greedy Q",
    "count_softmax": "Count-based, softmax Q",
    "particle_greedy": "Particle, greedy Q",
    "particle_softmax": "Particle, softmax Q",
    "uniform": "Uniform random",
}
MAIN_METHODS = ("semdice", "maxent", "count", "particle", "uniform")
VALUE_BASED_METHODS = ("count_greedy", "count_softmax", "particle_greedy", "particle_softmax")


@dataclass(frozen=True)
class TabularStudyConfig:
    """
    The tabular study's configuration.

    :param seeds: number of random MDPs (seeds 0..n-1)
    :param trajectories: trajectories collected per method
    :param checkpoints: number of log-spaced evaluation points
    :param states: states of the random MDPs
    :param actions: actions of the random MDPs
    :param gamma: discount factor
    :param successors: next states per (s, a) of the random MDP
    :param concentration: Dirichlet concentration of transitions
    :param alpha: SEMDICE regularisation strength
    :param f: SEMDICE's f-divergence
    :param smoothing: uniform mass mixed into SEMDICE's d_D
    :param temperature: soft / softmax baselines' temperature
    :param maxent_smoothing: MaxEnt's entropy smoothing sigma
    :param maxent_step_size: MaxEnt's Frank-Wolfe step (``None``: 2 / (k + 2))
    :param methods: the methods, keys of ``LABELS``
    """

    seeds: int = 5
    trajectories: int = 1000
    checkpoints: int = 25
    states: int = 20
    actions: int = 4
    gamma: float = 0.95
    successors: int = 4
    concentration: float = 1.0
    alpha: float = 1e-3
    f: str = "soft_chisq"
    smoothing: float = 0.1
    temperature: float = 0.1
    maxent_smoothing: float = 1e-3
    maxent_step_size: float | None = None
    methods: list[str] = field(default_factory=lambda: list(LABELS))


class PolicyLearner:
    """
    A method that holds one stationary policy, recomputed from all of its data after each episode.

    :param initial: the policy before any data
    :param make_policy: maps all transitions so far to the new policy
    """

    def __init__(self, initial: np.ndarray, make_policy: Callable[[np.ndarray], np.ndarray]) -> None:
        self.policy = initial
        self.make_policy = make_policy

    def behaviour(self, rng: np.random.Generator) -> np.ndarray:
        return self.policy

    def update(self, transitions: np.ndarray) -> None:
        self.policy = self.make_policy(transitions)

    def occupancy(self, mdp: TabularMDP) -> np.ndarray:
        return state_occupancy(mdp, self.policy)


class MaxEntLearner:
    """
    MaxEnt: one Frank-Wolfe step per episode on the MLE MDP, continuing its mixture; episodes
    are collected by a component drawn from the mixture.

    :param config: study configuration
    """

    def __init__(self, config: TabularStudyConfig) -> None:
        self.config = config
        self.mixture = PolicyMixture(uniform_policy(config.states, config.actions)[None], np.ones(1))

    def behaviour(self, rng: np.random.Generator) -> np.ndarray:
        return self.mixture.sample_policy(rng)

    def update(self, transitions: np.ndarray) -> None:
        config = self.config
        model = mle_mdp(transitions, config.states, config.actions, config.gamma)
        self.mixture = maxent(
            model, 1, mixture=self.mixture, smoothing=config.maxent_smoothing, step_size=config.maxent_step_size
        )

    def occupancy(self, mdp: TabularMDP) -> np.ndarray:
        return self.mixture.state_occupancy(mdp)


def make_learner(method: str, config: TabularStudyConfig) -> PolicyLearner | MaxEntLearner:
    """
    :param method: a key of ``LABELS``
    :param config: study configuration
    :return: the method's learner, starting from the uniform policy
    """
    uniform = uniform_policy(config.states, config.actions)
    if method == "maxent":
        return MaxEntLearner(config)
    if method == "uniform":
        return PolicyLearner(uniform, lambda transitions: uniform)

    def model(transitions: np.ndarray) -> TabularMDP:
        return mle_mdp(transitions, config.states, config.actions, config.gamma)

    if method == "semdice":

        def make_policy(transitions: np.ndarray) -> np.ndarray:
            data = empirical_occupancy(transitions, config.states, config.actions, smoothing=config.smoothing)
            return semdice(model(transitions), data, config.alpha, f=config.f)[0]

        return PolicyLearner(uniform, make_policy)
    reward_policy = count_based if method.startswith("count") else particle_reward
    policy_type = method.partition("_")[2] or "soft"
    return PolicyLearner(
        uniform,
        lambda transitions: reward_policy(
            model(transitions), state_counts(transitions, config.states), policy_type, config.temperature
        ),
    )


def rollout(mdp: TabularMDP, policy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """
    One episode with geometric length: after each step it goes on with probability gamma.

    :return: integer array [L, 4] of rows (s, a, s', t)
    """
    policy_cdf = np.cumsum(policy, axis=1)
    transition_cdf = np.cumsum(mdp.transition, axis=2)
    last_action, last_state = mdp.num_actions - 1, mdp.num_states - 1
    state = min(int(np.searchsorted(np.cumsum(mdp.p0), rng.random(), side="right")), last_state)
    rows = []
    for step in itertools.count():
        action = min(int(np.searchsorted(policy_cdf[state], rng.random(), side="right")), last_action)
        next_state = min(int(np.searchsorted(transition_cdf[state, action], rng.random(), side="right")), last_state)
        rows.append((state, action, next_state, step))
        if rng.random() >= mdp.gamma:
            break
        state = next_state
    return np.array(rows, dtype=np.int64)


def checkpoints(num_trajectories: int, num_points: int) -> np.ndarray:
    """Log-spaced trajectory counts from 1 to ``num_trajectories``, both included."""
    return np.unique(np.round(np.geomspace(1, num_trajectories, num_points)).astype(int))


def run_method(method: str, seed: int, true_mdp: TabularMDP, config: TabularStudyConfig, progress: tqdm) -> list[float]:
    """
    :return: exact state entropy in the true MDP at every checkpoint
    """
    rng = np.random.default_rng([seed, list(LABELS).index(method)])
    learner = make_learner(method, config)
    marks = set(checkpoints(config.trajectories, config.checkpoints).tolist())
    episodes: list[np.ndarray] = []
    curve = []
    for count in range(1, config.trajectories + 1):
        episodes.append(rollout(true_mdp, learner.behaviour(rng), rng))
        learner.update(np.concatenate(episodes))
        if count in marks:
            curve.append(entropy(learner.occupancy(true_mdp)))
        progress.update()
    return curve


def run_study(config: TabularStudyConfig) -> dict[str, Any]:
    """
    :param config: study configuration
    :return: the results: config, checkpoints, per-seed optimum/uniform entropies and curves
    """
    methods = config.methods
    curves: dict[str, list[list[float]]] = {method: [] for method in methods}
    optimum, uniform = [], []
    start = time.perf_counter()
    with tqdm(total=config.seeds * len(methods) * config.trajectories, desc="tabular study", unit="traj") as progress:
        for seed in range(config.seeds):
            true_mdp = random_mdp(
                config.states,
                config.actions,
                config.gamma,
                seed,
                num_successors=config.successors,
                concentration=config.concentration,
            )
            optimum.append(optimal_sem(true_mdp)[1])
            uniform.append(entropy(state_occupancy(true_mdp, uniform_policy(config.states, config.actions))))
            for method in methods:
                progress.set_postfix(seed=seed, method=method)
                curves[method].append(run_method(method, seed, true_mdp, config, progress))
    return {
        "config": asdict(config),
        "checkpoints": checkpoints(config.trajectories, config.checkpoints).tolist(),
        "optimum": optimum,
        "uniform": uniform,
        "curves": curves,
        "runtime_s": time.perf_counter() - start,
    }


_NEAR_OPTIMUM = 0.01  # nats


def _mean_std(values: np.ndarray) -> str:
    return f"{values.mean():.4f} ± {values.std():.4f}"


def _settling_time(curve: np.ndarray, optimum: float, marks: np.ndarray) -> float:
    """The first checkpoint from which the curve stays within _NEAR_OPTIMUM of the optimum (inf: never)."""
    far = np.flatnonzero(optimum - curve > _NEAR_OPTIMUM)
    if len(far) == 0:
        return float(marks[0])
    return float(marks[far[-1] + 1]) if far[-1] + 1 < len(marks) else float("inf")


def summary_table(results: dict[str, Any]) -> str:
    """
    A plain-text table: entropy mean ± std over seeds at a few checkpoints, the remaining gap to
    each seed's optimum at the last one, and the median number of trajectories after which the
    entropy stays within 0.01 nats of the optimum.
    """
    marks = np.array(results["checkpoints"])
    shown = sorted({index for index, mark in enumerate(marks) if mark in (10, 100)} | {len(marks) - 1})
    optimum = np.array(results["optimum"])
    header = ["method"] + [f"H @ {marks[index]} traj." for index in shown]
    header += [f"H* - H @ {marks[-1]}", f"traj. to stay < {_NEAR_OPTIMUM} below H* (median)"]
    rows = []
    for method, curve in results["curves"].items():
        curve = np.array(curve)
        settling = np.median([_settling_time(row, best, marks) for row, best in zip(curve, optimum, strict=True)])
        cells = [_mean_std(curve[:, index]) for index in shown] + [_mean_std(optimum - curve[:, -1])]
        cells.append(f"{settling:.0f}" if np.isfinite(settling) else f"> {marks[-1]}")
        rows.append([LABELS[method], *cells])
    rows.append(["Optimum (exact, cvxpy)"] + [_mean_std(optimum)] * len(shown) + ["0", ""])
    widths = [max(len(row[column]) for row in [header, *rows]) for column in range(len(header))]
    lines = [" | ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)) for row in [header, *rows]]
    lines.insert(1, "-+-".join("-" * width for width in widths))
    return "\n".join(lines)


def write_study(results: dict[str, Any], out_dir: Path) -> None:
    """
    Write the results and their figure.

    :param results: the results of :func:`run_study`
    :param out_dir: the folder of ``tabular_study.json`` and ``tabular_study.png``
    """
    atomic_write_text(out_dir / "tabular_study.json", json.dumps(results, indent=1))
    plot_study(results, out_dir / "tabular_study.png")


def plot_study(results: dict[str, Any], path: Path) -> None:
    """Mean ± std bands over seeds, log x-axis; main methods left, value-based variants right."""
    plt = pyplot()
    marks = np.array(results["checkpoints"])
    optimum = float(np.mean(results["optimum"]))
    candidates = [
        ("SEMDICE vs. baselines", MAIN_METHODS),
        ("Value-based baselines: greedy and softmax", ("semdice", *VALUE_BASED_METHODS)),
    ]
    panels = [(title, [m for m in methods if m in results["curves"]]) for title, methods in candidates]
    panels = [(title, methods) for title, methods in panels if methods]
    figure, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.8), sharey=True, squeeze=False)
    colours = dict(zip(LABELS, plt.get_cmap("tab10").colors, strict=False))
    all_means = []
    for axis, (title, methods) in zip(axes[0], panels, strict=True):
        for method in methods:
            curve = np.array(results["curves"][method])
            mean, std = curve.mean(axis=0), curve.std(axis=0)
            all_means.append(mean)
            axis.plot(marks, mean, label=LABELS[method], color=colours[method], lw=2 if method == "semdice" else 1.4)
            axis.fill_between(marks, mean - std, mean + std, color=colours[method], alpha=0.15)
        axis.axhline(optimum, color="black", ls="--", lw=1.2, label="Optimum (exact)")
        axis.set_xscale("log")
        axis.set_xlabel("trajectories collected")
        axis.set_title(title)
        axis.grid(alpha=0.3, which="both")
        axis.legend(fontsize=8, loc="lower right")
    # Keep the interesting region near the optimum readable when a method starts far below it.
    lowest = min(float(np.min(mean[len(mean) // 3 :])) for mean in all_means)
    axes[0][0].set_ylim(lowest - 0.25 * (optimum - lowest) - 1e-3, optimum + 0.1 * (optimum - lowest) + 1e-3)
    axes[0][0].set_ylabel("exact state entropy of the policy in the true MDP (nats)")
    config = results["config"]
    figure.suptitle(
        f"Random MDPs: S={config['states']}, A={config['actions']}, γ={config['gamma']}, "
        f"{config['seeds']} seeds, SEMDICE α={config['alpha']} ({config['f']})",
        fontsize=10,
    )
    figure.tight_layout()
    save_figure(figure, path, dpi=130)
