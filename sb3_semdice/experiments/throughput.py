"""
Throughput of SEMDICE against SB3's SAC, and the memory of their replay buffers.

- :func:`measure_env_steps`: environment steps per second with updates, both algorithms on the same env with the same
  ``net_arch``, batch size, ``train_freq`` and ``gradient_steps``; a third arm times SEMDICE with twin Q heads
  (``TWIN_Q_HEADS``).
- :func:`measure_cost_curve`: updates per second against the batch size and against the observation size, where the
  in-batch k-NN's B^2 * dim term shows, on :class:`GaussianObservationEnv` (no simulator to wait for); each model's
  buffer is filled first, then ``train`` is timed.
- :func:`measure_breakdown`: milliseconds per update in each named step of ``SEMDICE._update`` (``UPDATE_STEPS``,
  timed by wrapping the model's methods), with SAC's whole update beside it.
- :func:`measure_memory`: the bytes of the replay buffers' arrays, SEMDICE's against SB3's ``ReplayBuffer``. Arrays are
  allocated with ``np.zeros`` and never written here, so the OS commits none of them.

The arms are timed in alternating rounds within one process, so that machine load affects both alike; every
measurement keeps each round's rate. Every buffer holds ``prefill_batches`` batches of transitions before timing
starts, and each measurement gives the expected share of distinct rows in a batch (drawn with replacement), since
SEMDICE's k-NN searches once per distinct state.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from tqdm import tqdm

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice import SEMDICE, DICEReplayBuffer
from sb3_semdice.common.buffers import held_nbytes

ALGORITHMS: dict[str, type[SAC] | type[SEMDICE]] = {"SAC": SAC, "SEMDICE": SEMDICE}
# The env-steps measurement also times SEMDICE with SAC's twin Q heads, the default before one head was chosen
# (its Q target never bootstraps on Q), so that the benchmark can say what the second head would cost.
TWIN_Q_HEADS = "SEMDICE n_critics=2"
ENV_STEP_ARMS = (*ALGORITHMS, TWIN_Q_HEADS)
# The steps of SEMDICE._update the breakdown times, by the method that runs each; the optimizer steps are timed apart.
UPDATE_STEPS = {
    "_log_density": "k-NN log-density",
    "_dual_loss": "nu, mu forward and the dual",
    "_q_loss": "Q heads forward and loss",
    "_actor_loss": "actor and frozen Q heads forward",
    "_backward_and_check": "every backward and the finiteness check",
}
OPTIMIZER_STEPS = "optimizer steps"
REST = "sampling and the rest"
# Batches per buffer before timing starts. A batch is drawn with replacement, and from a buffer barely larger than
# itself a third of its rows would be copies; SEMDICE's k-NN searches once per distinct state, so it would look
# cheaper than in a run. Eight batches leave 6 % copies, as a run has early on (fewer later).
PREFILL_BATCHES = 8
# Walker's action size, kept for every observation size so that only the observation size varies.
CURVE_ACTION_SIZE = 6
# dm-control's episode length, which sets how many episode starts a full SEMDICE buffer holds.
EPISODE_LENGTH = 1000
# Tiny sizes, to check that the measurements run: they replace these settings.
QUICK: dict[str, Any] = dict(
    hidden=32,
    batch_sizes=[32],
    steps=20,
    rounds=2,
    curve_batch_sizes=[32, 64],
    curve_obs_sizes=[4, 8],
    curve_batch_obs_size=4,
    curve_obs_batch_size=32,
    curve_updates=2,
    curve_rounds=2,
    memory_buffer_size=10_000,
)


@dataclass(frozen=True)
class ThroughputSettings:
    """
    The sizes of the measurements.

    :param env: env of the env-steps measurement (walker-walk through Shimmy with its observation flattened: SB3's
        own ``CombinedExtractor`` and ``DictReplayBuffer`` both fail on the scalar ``height`` entry of Shimmy's Dict
        observation)
    :param hidden: hidden size of every network of every arm
    :param batch_sizes: batch sizes of the env-steps measurement and of the breakdown
    :param train_freq: env steps per update in the env-steps measurement
    :param gradient_steps: updates per ``train_freq`` in the env-steps measurement
    :param steps: env steps per measured round
    :param rounds: rounds of the env-steps measurement
    :param curve_batch_sizes: batch sizes of the cost curve's batch-size sweep
    :param curve_obs_sizes: observation sizes of the cost curve's observation-size sweep
    :param curve_batch_obs_size: observation size of the batch-size sweep (and of the breakdown)
    :param curve_obs_batch_size: batch size of the observation-size sweep
    :param curve_updates: updates per measured round of the cost curve and the breakdown
    :param curve_rounds: rounds of the cost curve and the breakdown
    :param memory_envs: envs whose buffers the memory measurement sizes
    :param memory_buffer_size: transitions of those buffers
    :param prefill_batches: batches of transitions in each buffer before timing
    :param seed: seed of every model
    :param device: torch device of every model
    """

    env: str = "urlb/walker-walk-v0"
    hidden: int = 256
    batch_sizes: list[int] = field(default_factory=lambda: [256, 1024])
    train_freq: int = 1
    gradient_steps: int = 1
    steps: int = 300
    rounds: int = 3
    curve_batch_sizes: list[int] = field(default_factory=lambda: [256, 512, 1024, 2048, 4096])
    curve_obs_sizes: list[int] = field(default_factory=lambda: [24, 78, 256])
    curve_batch_obs_size: int = 24
    curve_obs_batch_size: int = 256
    curve_updates: int = 20
    curve_rounds: int = 3
    memory_envs: list[str] = field(default_factory=lambda: ["urlb/walker-walk-v0", "urlb/quadruped-walk-v0"])
    memory_buffer_size: int = 1_000_000
    prefill_batches: int = PREFILL_BATCHES
    seed: int = 0
    device: str = "cpu"


class GaussianObservationEnv(gym.Env):
    """
    Standard-normal observations and ``EPISODE_LENGTH``-step episodes: an env that costs next to nothing,
    so that filling a buffer is quick.

    :param obs_size: Observation size.
    :param action_size: Action size.
    """

    def __init__(self, obs_size: int, action_size: int = CURVE_ACTION_SIZE) -> None:
        self.observation_space = spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
        self.action_space = spaces.Box(-1, 1, (action_size,), np.float32)
        self._t = 0

    def _observation(self) -> np.ndarray:
        return self.np_random.standard_normal(self.observation_space.shape, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        """:return: a fresh standard-normal observation and an empty info"""
        super().reset(seed=seed)
        self._t = 0
        return self._observation(), {}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        """:return: a fresh observation, reward 0, never terminated, truncated after ``EPISODE_LENGTH`` steps"""
        self._t += 1
        return self._observation(), 0.0, False, self._t >= EPISODE_LENGTH, {}


def policy_kwargs(name: str, hidden: int) -> dict:
    """The same ``net_arch`` for every network of every arm; ``TWIN_Q_HEADS`` also sets ``n_critics=2``."""
    kwargs: dict = dict(net_arch=[hidden, hidden])
    if name != "SAC":
        kwargs["state_net_arch"] = [hidden, hidden]
    if name == TWIN_Q_HEADS:
        kwargs["n_critics"] = 2
    return kwargs


def expected_distinct_fraction(batch_size: int, transitions: int) -> float:
    """The expected share of distinct transitions in a batch drawn with replacement from ``transitions``."""
    return transitions / batch_size * (1.0 - (1.0 - 1.0 / transitions) ** batch_size)


def build(
    name: str,
    env_id: str,
    hidden: int,
    batch_size: int,
    train_freq: int,
    gradient_steps: int,
    seed: int,
    device: str,
    prefill_batches: int = PREFILL_BATCHES,
) -> OffPolicyAlgorithm:
    """
    One model per arm, its buffer filled with ``prefill_batches`` batches of random-action transitions
    and one update made, so that every measured step updates.
    """
    model = ALGORITHMS.get(name, SEMDICE)(
        "MlpPolicy",
        gym.make(env_id),
        batch_size=batch_size,
        learning_starts=prefill_batches * batch_size,
        train_freq=train_freq,
        gradient_steps=gradient_steps,
        policy_kwargs=policy_kwargs(name, hidden),
        seed=seed,
        device=device,
    )
    model.learn(prefill_batches * batch_size + 1)
    return model


def build_filled(
    name: str,
    obs_size: int,
    hidden: int,
    batch_size: int,
    seed: int,
    device: str,
    prefill_batches: int = PREFILL_BATCHES,
) -> OffPolicyAlgorithm:
    """
    A model whose buffer holds ``prefill_batches * batch_size`` transitions of :class:`GaussianObservationEnv`, after
    one update.

    :param batch_size: The largest batch size the model will be timed at.
    """
    fill_steps = prefill_batches * batch_size
    model = ALGORITHMS[name](
        "MlpPolicy",
        GaussianObservationEnv(obs_size),
        buffer_size=fill_steps,
        batch_size=batch_size,
        learning_starts=fill_steps,
        policy_kwargs=policy_kwargs(name, hidden),
        seed=seed,
        device=device,
    )
    model.learn(fill_steps + 1)
    return model


def steps_per_second(model: OffPolicyAlgorithm, steps: int) -> float:
    """:return: env steps per second of ``model.learn`` over ``steps`` steps"""
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def updates_per_second(model: OffPolicyAlgorithm, batch_size: int, updates: int) -> float:
    """:return: updates per second of ``model.train`` over ``updates`` updates of ``batch_size``"""
    start = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=batch_size)
    return updates / (time.perf_counter() - start)


@contextmanager
def timed_update_steps(model: Any, totals: dict[str, float]) -> Iterator[None]:
    """While open, add the seconds spent in each of ``UPDATE_STEPS`` and in the optimizers' steps to ``totals``."""
    synchronize = th.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    owners = [(model, name, label) for name, label in UPDATE_STEPS.items()]
    owners += [(optimizer, "step", OPTIMIZER_STEPS) for optimizer in model._named_optimizers().values()]

    def timed(method: Callable[..., Any], label: str) -> Callable[..., Any]:
        def call(*args: Any, **kwargs: Any) -> Any:
            synchronize()
            start = time.perf_counter()
            result = method(*args, **kwargs)
            synchronize()
            totals[label] = totals.get(label, 0.0) + time.perf_counter() - start
            return result

        return call

    for owner, name, label in owners:
        setattr(owner, name, timed(getattr(owner, name), label))
    try:
        yield
    finally:
        for owner, name, _ in owners:
            delattr(owner, name)  # the instance attribute shadowed the class's method


def measure_breakdown(settings: ThroughputSettings) -> list[dict]:
    """Milliseconds per update in each step of SEMDICE's update, and SAC's whole update, at each of ``batch_sizes``."""
    rows = []
    updates = settings.curve_updates * settings.curve_rounds
    for batch_size in tqdm(settings.batch_sizes, desc="breakdown"):
        models = {
            name: build_filled(
                name,
                settings.curve_batch_obs_size,
                settings.hidden,
                batch_size,
                settings.seed,
                settings.device,
                settings.prefill_batches,
            )
            for name in ALGORITHMS
        }
        for model in models.values():
            model.train(gradient_steps=1, batch_size=batch_size)  # warm-up at this size
        # Alternating rounds, as in the other measurements: a slow spell of the machine then slows both arms alike.
        elapsed = dict.fromkeys(models, 0.0)
        totals: dict[str, float] = {}
        with timed_update_steps(models["SEMDICE"], totals):
            for _ in range(settings.curve_rounds):
                for name, model in models.items():
                    elapsed[name] += settings.curve_updates / updates_per_second(
                        model, batch_size, settings.curve_updates
                    )
        sac_ms, semdice_ms = (1000 * elapsed[name] / updates for name in ("SAC", "SEMDICE"))
        steps_ms = {label: 1000 * seconds / updates for label, seconds in totals.items()}
        steps_ms[REST] = semdice_ms - sum(steps_ms.values())
        rows.append(
            dict(
                batch_size=batch_size,
                obs_size=settings.curve_batch_obs_size,
                updates=updates,
                distinct_fraction=expected_distinct_fraction(batch_size, settings.prefill_batches * batch_size),
                sac_ms_per_update=sac_ms,
                semdice_ms_per_update=semdice_ms,
                semdice_steps_ms=steps_ms,
            )
        )
    return rows


def _ratios(rates: dict[str, list[float]], name: str) -> tuple[list[float], float]:
    """The arm ``name``'s rate / SAC's: per round, and of the medians."""
    per_round = [rate / sac for rate, sac in zip(rates[name], rates["SAC"], strict=True)]
    return per_round, float(np.median(rates[name]) / np.median(rates["SAC"]))


def compare(rates: dict[str, list[float]], unit: str) -> dict:
    """Per-round rates of every arm: medians, per-round ranges and SEMDICE / SAC ratios (also with twin Q heads, if
    timed)."""
    row = {
        unit: rates,
        f"median_{unit}": {name: float(np.median(values)) for name, values in rates.items()},
        f"range_{unit}": {name: [min(values), max(values)] for name, values in rates.items()},
    }
    row["ratio_per_round"], row["ratio"] = _ratios(rates, "SEMDICE")
    if TWIN_Q_HEADS in rates:
        row["twin_q_heads_ratio_per_round"], row["twin_q_heads_ratio"] = _ratios(rates, TWIN_Q_HEADS)
    return row


def measure_env_steps(settings: ThroughputSettings) -> list[dict]:
    """Env steps/s with updates of every arm of ``ENV_STEP_ARMS``, at each of ``batch_sizes``."""
    results = []
    for batch_size in settings.batch_sizes:
        models = {
            name: build(
                name,
                settings.env,
                settings.hidden,
                batch_size,
                settings.train_freq,
                settings.gradient_steps,
                settings.seed,
                settings.device,
                settings.prefill_batches,
            )
            for name in ENV_STEP_ARMS
        }
        rates: dict[str, list[float]] = {name: [] for name in ENV_STEP_ARMS}
        for _ in tqdm(range(settings.rounds), desc=f"batch {batch_size}"):
            for name, model in models.items():
                rates[name].append(steps_per_second(model, settings.steps))
        distinct = expected_distinct_fraction(batch_size, settings.prefill_batches * batch_size)
        results.append(dict(batch_size=batch_size, distinct_fraction=distinct, **compare(rates, "steps_per_second")))
    return results


def measure_updates(models: dict[str, Any], batch_size: int, settings: ThroughputSettings) -> dict:
    """Updates/s of every model at ``batch_size``, in ``curve_rounds`` alternating rounds."""
    for model in models.values():
        model.train(gradient_steps=1, batch_size=batch_size)  # warm-up at this size
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(settings.curve_rounds):
        for name, model in models.items():
            rates[name].append(updates_per_second(model, batch_size, settings.curve_updates))
    return compare(rates, "updates_per_second")


def measure_cost_curve(settings: ThroughputSettings) -> dict:
    """Updates/s against the batch size at ``curve_batch_obs_size``, and against the observation size at
    ``curve_obs_batch_size``."""
    largest_batch_size = max(*settings.curve_batch_sizes, settings.curve_obs_batch_size)
    transitions = settings.prefill_batches * largest_batch_size
    vs_batch_size, vs_observation_size = [], []
    for obs_size in tqdm(sorted({*settings.curve_obs_sizes, settings.curve_batch_obs_size}), desc="cost curve"):
        models = {
            name: build_filled(
                name,
                obs_size,
                settings.hidden,
                largest_batch_size,
                settings.seed,
                settings.device,
                settings.prefill_batches,
            )
            for name in ALGORITHMS
        }
        if obs_size == settings.curve_batch_obs_size:
            for batch_size in settings.curve_batch_sizes:
                vs_batch_size.append(
                    dict(
                        obs_size=obs_size,
                        batch_size=batch_size,
                        distinct_fraction=expected_distinct_fraction(batch_size, transitions),
                        **measure_updates(models, batch_size, settings),
                    )
                )
        if obs_size in settings.curve_obs_sizes:
            batch_size = settings.curve_obs_batch_size
            vs_observation_size.append(
                dict(
                    obs_size=obs_size,
                    batch_size=batch_size,
                    distinct_fraction=expected_distinct_fraction(batch_size, transitions),
                    **measure_updates(models, batch_size, settings),
                )
            )
    return dict(
        action_size=CURVE_ACTION_SIZE,
        buffer_transitions=transitions,
        updates_per_round=settings.curve_updates,
        rounds=settings.curve_rounds,
        vs_batch_size=vs_batch_size,
        vs_observation_size=vs_observation_size,
    )


def measure_memory(settings: ThroughputSettings) -> list[dict]:
    """Bytes of SB3's and SEMDICE's buffers, empty and with a full buffer's episode starts in SEMDICE's tables."""
    rows = []
    for env_id in settings.memory_envs:
        env = gym.make(env_id)
        size, observation_space, action_space = settings.memory_buffer_size, env.observation_space, env.action_space
        env.close()
        sb3 = held_nbytes(ReplayBuffer(size, observation_space, action_space))
        without_initial = held_nbytes(
            DICEReplayBuffer(size, observation_space, action_space, store_initial_observations=False)
        )
        semdice = DICEReplayBuffer(size, observation_space, action_space)
        empty = held_nbytes(semdice)
        # Its episode table as the buffer's adds would leave it, without writing (committing) the buffer's arrays.
        episodes = size // EPISODE_LENGTH
        for episode in range(episodes):
            semdice._episode_tables[0].append(episode * EPISODE_LENGTH, observation_space.sample(), oldest_held_step=0)
        full = held_nbytes(semdice)
        rows.append(
            dict(
                env=env_id,
                observation_shape=list(observation_space.shape or ()),
                action_shape=list(action_space.shape or ()),
                buffer_size=size,
                episodes_held=episodes,
                sb3_bytes=sb3,
                semdice_bytes=dict(empty=empty, full=full, store_initial_observations_false=without_initial),
                ratio=dict(empty=empty / sb3, full=full / sb3, store_initial_observations_false=without_initial / sb3),
            )
        )
    return rows
