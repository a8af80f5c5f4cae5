"""
Throughput of SEMDICE against SB3's SAC, and the memory of their replay buffers.

Four measurements (``--measure``, all by default):

- ``env-steps``: environment steps per second with updates. Both algorithms run on the same env,
  walker-walk through Shimmy with its observation flattened (``urlb/walker-walk-v0``: SB3's own
  ``CombinedExtractor`` and ``DictReplayBuffer`` both fail on the scalar ``height`` entry of
  Shimmy's Dict observation), with the same actor/critic ``net_arch``, batch size, ``train_freq``
  and ``gradient_steps``. A third arm times SEMDICE with twin Q heads (``n_critics=2``, SAC's count).
- ``cost-curve``: updates per second against the batch size (observation size 24, walker's) and
  against the observation size (batch 256), where the in-batch k-NN's B^2 * dim term shows. The
  env draws Gaussian observations (no simulator to wait for) and 6-dimensional actions; each
  model's buffer is filled first, then ``train`` is timed.
- ``breakdown``: where SEMDICE's update spends its time at each ``--batch-sizes``, on the cost curve's
  Gaussian env: milliseconds per update in each named step of ``SEMDICE._update`` (timed by wrapping the
  model's methods), with SAC's whole update beside it.
- ``memory``: the bytes of the replay buffers' arrays for ``--memory-buffer-size`` transitions
  of walker and quadruped, SEMDICE's against SB3's ``ReplayBuffer``. Arrays are allocated with
  ``np.zeros`` and never written here, so the OS commits none of them.

The arms are timed in alternating rounds within one process, so that machine load affects
both alike; every table gives the median and the per-round range. Every buffer holds
``--prefill-batches`` batches of transitions before timing starts, and each table gives the
expected share of distinct rows in a batch (drawn with replacement), since SEMDICE's k-NN
searches once per distinct state.

    python scripts/bench_throughput.py --threads 1 --rounds 15 --steps 200 --curve-rounds 5   # the README's figures
    python scripts/bench_throughput.py --quick   # tiny sizes, written to the temp folder: does it run?
    # URLB scale on a GPU: both at hidden 256, then SAC's URLB size [1024, 1024] beside it
    python scripts/bench_throughput.py --device cuda --measure env-steps cost-curve breakdown --batch-sizes 1024 --out benchmarks/throughput_gpu.json
    python scripts/bench_throughput.py --device cuda --measure env-steps --batch-sizes 1024 --hidden 1024 --out benchmarks/throughput_gpu_1024.json

On a GPU each timed call ends in a host synchronisation (an env step reads the action; ``train`` reads its
logged means), so the wall clock holds the kernels' time.

Writes ``benchmarks/throughput.json``, ``benchmarks/throughput.png`` (env steps/s),
``benchmarks/throughput_curve.png`` (the cost curve) and ``benchmarks/throughput_breakdown.png``, and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "disable")

import gymnasium as gym
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from tqdm import tqdm

import sb3_semdice.envs  # noqa: F401
from sb3_semdice import SEMDICE, DICEReplayBuffer
from sb3_semdice.common.buffers import held_nbytes

ALGORITHMS = {"SAC": SAC, "SEMDICE": SEMDICE}
# The env-steps measurement also times SEMDICE with SAC's twin Q heads, the default before one head was chosen
# (its Q target never bootstraps on Q), so the README can say what the second head would cost.
TWIN_Q_HEADS = "SEMDICE n_critics=2"
ENV_STEP_ARMS = (*ALGORITHMS, TWIN_Q_HEADS)
MEASUREMENTS = ("env-steps", "cost-curve", "breakdown", "memory")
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
QUICK = dict(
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

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._t = 0
        return self._observation(), {}

    def step(self, action):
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
):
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
):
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


def steps_per_second(model, steps: int) -> float:
    start = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def updates_per_second(model, batch_size: int, updates: int) -> float:
    start = time.perf_counter()
    model.train(gradient_steps=updates, batch_size=batch_size)
    return updates / (time.perf_counter() - start)


@contextmanager
def timed_update_steps(model, totals: dict[str, float]):
    """While open, add the seconds spent in each of ``UPDATE_STEPS`` and in the optimizers' steps to ``totals``."""
    synchronize = th.cuda.synchronize if model.device.type == "cuda" else (lambda: None)
    owners = [(model, name, label) for name, label in UPDATE_STEPS.items()]
    owners += [(optimizer, "step", OPTIMIZER_STEPS) for optimizer in model._named_optimizers().values()]

    def timed(method, label):
        def call(*args, **kwargs):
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


def measure_breakdown(args: argparse.Namespace) -> list[dict]:
    """Milliseconds per update in each step of SEMDICE's update, and SAC's whole update, at each of ``--batch-sizes``."""
    rows = []
    updates = args.curve_updates * args.curve_rounds
    for batch_size in tqdm(args.batch_sizes, desc="breakdown"):
        models = {
            name: build_filled(
                name, args.curve_batch_obs_size, args.hidden, batch_size, args.seed, args.device, args.prefill_batches
            )
            for name in ALGORITHMS
        }
        for model in models.values():
            model.train(gradient_steps=1, batch_size=batch_size)  # warm-up at this size
        # Alternating rounds, as in the other measurements: a slow spell of the machine then slows both arms alike.
        elapsed = dict.fromkeys(models, 0.0)
        totals: dict[str, float] = {}
        with timed_update_steps(models["SEMDICE"], totals):
            for _ in range(args.curve_rounds):
                for name, model in models.items():
                    elapsed[name] += args.curve_updates / updates_per_second(model, batch_size, args.curve_updates)
        sac_ms, semdice_ms = (1000 * elapsed[name] / updates for name in ("SAC", "SEMDICE"))
        steps_ms = {label: 1000 * seconds / updates for label, seconds in totals.items()}
        steps_ms[REST] = semdice_ms - sum(steps_ms.values())
        rows.append(
            dict(
                batch_size=batch_size,
                obs_size=args.curve_batch_obs_size,
                updates=updates,
                distinct_fraction=expected_distinct_fraction(batch_size, args.prefill_batches * batch_size),
                sac_ms_per_update=sac_ms,
                semdice_ms_per_update=semdice_ms,
                semdice_steps_ms=steps_ms,
            )
        )
    return rows


def _ratios(rates: dict[str, list[float]], name: str) -> tuple[list[float], float]:
    """The arm ``name``'s rate / SAC's: per round, and of the medians."""
    per_round = [rate / sac for rate, sac in zip(rates[name], rates["SAC"])]
    return per_round, float(np.median(rates[name]) / np.median(rates["SAC"]))


def compare(rates: dict[str, list[float]], unit: str) -> dict:
    """Per-round rates of every arm: medians, per-round ranges and SEMDICE / SAC ratios (also with twin Q heads, if timed)."""
    row = {
        unit: rates,
        f"median_{unit}": {name: float(np.median(values)) for name, values in rates.items()},
        f"range_{unit}": {name: [min(values), max(values)] for name, values in rates.items()},
    }
    row["ratio_per_round"], row["ratio"] = _ratios(rates, "SEMDICE")
    if TWIN_Q_HEADS in rates:
        row["twin_q_heads_ratio_per_round"], row["twin_q_heads_ratio"] = _ratios(rates, TWIN_Q_HEADS)
    return row


def measure_env_steps(args: argparse.Namespace) -> list[dict]:
    results = []
    for batch_size in args.batch_sizes:
        models = {
            name: build(
                name,
                args.env,
                args.hidden,
                batch_size,
                args.train_freq,
                args.gradient_steps,
                args.seed,
                args.device,
                args.prefill_batches,
            )
            for name in ENV_STEP_ARMS
        }
        rates: dict[str, list[float]] = {name: [] for name in ENV_STEP_ARMS}
        for _ in tqdm(range(args.rounds), desc=f"batch {batch_size}"):
            for name, model in models.items():
                rates[name].append(steps_per_second(model, args.steps))
        distinct = expected_distinct_fraction(batch_size, args.prefill_batches * batch_size)
        results.append(dict(batch_size=batch_size, distinct_fraction=distinct, **compare(rates, "steps_per_second")))
    return results


def measure_updates(models: dict[str, Any], batch_size: int, args: argparse.Namespace) -> dict:
    for model in models.values():
        model.train(gradient_steps=1, batch_size=batch_size)  # warm-up at this size
    rates: dict[str, list[float]] = {name: [] for name in models}
    for _ in range(args.curve_rounds):
        for name, model in models.items():
            rates[name].append(updates_per_second(model, batch_size, args.curve_updates))
    return compare(rates, "updates_per_second")


def measure_cost_curve(args: argparse.Namespace) -> dict:
    """Updates/s against the batch size at ``curve_batch_obs_size``, and against the observation size at ``curve_obs_batch_size``."""
    largest_batch_size = max(*args.curve_batch_sizes, args.curve_obs_batch_size)
    transitions = args.prefill_batches * largest_batch_size
    vs_batch_size, vs_observation_size = [], []
    for obs_size in tqdm(sorted({*args.curve_obs_sizes, args.curve_batch_obs_size}), desc="cost curve"):
        models = {
            name: build_filled(
                name, obs_size, args.hidden, largest_batch_size, args.seed, args.device, args.prefill_batches
            )
            for name in ALGORITHMS
        }
        if obs_size == args.curve_batch_obs_size:
            for batch_size in args.curve_batch_sizes:
                vs_batch_size.append(
                    dict(
                        obs_size=obs_size,
                        batch_size=batch_size,
                        distinct_fraction=expected_distinct_fraction(batch_size, transitions),
                        **measure_updates(models, batch_size, args),
                    )
                )
        if obs_size in args.curve_obs_sizes:
            batch_size = args.curve_obs_batch_size
            vs_observation_size.append(
                dict(
                    obs_size=obs_size,
                    batch_size=batch_size,
                    distinct_fraction=expected_distinct_fraction(batch_size, transitions),
                    **measure_updates(models, batch_size, args),
                )
            )
    return dict(
        action_size=CURVE_ACTION_SIZE,
        buffer_transitions=transitions,
        updates_per_round=args.curve_updates,
        rounds=args.curve_rounds,
        vs_batch_size=vs_batch_size,
        vs_observation_size=vs_observation_size,
    )


def measure_memory(args: argparse.Namespace) -> list[dict]:
    """Bytes of SB3's and SEMDICE's buffers, empty and with a full buffer's episode starts in SEMDICE's tables."""
    rows = []
    for env_id in args.memory_envs:
        env = gym.make(env_id)
        size, observation_space, action_space = args.memory_buffer_size, env.observation_space, env.action_space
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
                observation_shape=list(observation_space.shape),
                action_shape=list(action_space.shape),
                buffer_size=size,
                episodes_held=episodes,
                sb3_bytes=sb3,
                semdice_bytes=dict(empty=empty, full=full, store_initial_observations_false=without_initial),
                ratio=dict(empty=empty / sb3, full=full / sb3, store_initial_observations_false=without_initial / sb3),
            )
        )
    return rows


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--measure", nargs="+", choices=MEASUREMENTS, default=list(MEASUREMENTS))
    parser.add_argument("--env", default="urlb/walker-walk-v0")
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[256, 1024])
    parser.add_argument("--train-freq", type=int, default=1)
    parser.add_argument("--gradient-steps", type=int, default=1)
    parser.add_argument("--steps", type=int, default=300, help="env steps per measured round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--curve-batch-sizes", type=int, nargs="+", default=[256, 512, 1024, 2048, 4096])
    parser.add_argument("--curve-obs-sizes", type=int, nargs="+", default=[24, 78, 256])
    parser.add_argument("--curve-batch-obs-size", type=int, default=24, help="observation size of the batch-size sweep")
    parser.add_argument(
        "--curve-obs-batch-size", type=int, default=256, help="batch size of the observation-size sweep"
    )
    parser.add_argument("--curve-updates", type=int, default=20, help="updates per measured round")
    parser.add_argument("--curve-rounds", type=int, default=3)
    parser.add_argument("--memory-envs", nargs="+", default=["urlb/walker-walk-v0", "urlb/quadruped-walk-v0"])
    parser.add_argument("--memory-buffer-size", type=int, default=1_000_000)
    parser.add_argument(
        "--prefill-batches",
        type=int,
        default=PREFILL_BATCHES,
        help="batches of transitions in each buffer before timing (default: %(default)s)",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"tiny sizes, to check that the script runs; sets {sorted(QUICK)}"
    )
    parser.add_argument("--threads", type=int, default=th.get_num_threads())
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="torch device of every model, e.g. cuda (default: cpu)")
    parser.add_argument(
        "--out", type=Path, help="default: benchmarks/throughput.json; with --quick, in the temp folder"
    )
    args = parser.parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    if args.out is None:
        args.out = (
            Path(tempfile.gettempdir(), "throughput_quick.json") if args.quick else Path("benchmarks/throughput.json")
        )
    th.set_num_threads(args.threads)
    if th.device(args.device).type == "cuda" and not th.cuda.is_available():
        parser.error(f"--device {args.device}: this torch sees no CUDA device; drop --device or run where one is.")

    report: dict = dict(
        config=dict(
            vars(args),
            out=str(args.out),
            torch=th.__version__,
            machine=platform.processor() or platform.machine(),
            accelerator=th.cuda.get_device_name(args.device) if th.device(args.device).type == "cuda" else None,
        ),
    )
    if "memory" in args.measure:
        report["memory"] = measure_memory(args)
    if "env-steps" in args.measure:
        report["results"] = measure_env_steps(args)
    if "cost-curve" in args.measure:
        report["cost_curve"] = measure_cost_curve(args)
    if "breakdown" in args.measure:
        report["breakdown"] = measure_breakdown(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print_tables(report)
    if "results" in report:
        plot(report, args.out.with_suffix(".png"))
    if "cost_curve" in report:
        plot_cost_curve(report, args.out.with_name(f"{args.out.stem}_curve.png"))
    if "breakdown" in report:
        plot_breakdown(report, args.out.with_name(f"{args.out.stem}_breakdown.png"))
    return report


def _median_and_range(row: dict, unit: str, name: str) -> str:
    low, high = row[f"range_{unit}"][name]
    return f"{row[f'median_{unit}'][name]:.1f} ({low:.1f}-{high:.1f})"


def _ratio_and_range(row: dict, prefix: str = "") -> str:
    per_round = row[f"{prefix}ratio_per_round"]
    return f"{row[f'{prefix}ratio']:.2f} ({min(per_round):.2f}-{max(per_round):.2f})"


def print_tables(report: dict) -> None:
    config = report["config"]
    if "memory" in report:
        print(f"\nReplay memory, {config['memory_buffer_size']} transitions (MiB of arrays; SEMDICE / SB3)")
        print(
            "| env | SB3 ReplayBuffer | SEMDICE empty | SEMDICE, full buffer's episode starts | store_initial_observations=False |"
        )
        print("|---|---|---|---|---|")
        for row in report["memory"]:
            mib, ratio = {key: value / 2**20 for key, value in row["semdice_bytes"].items()}, row["ratio"]
            print(
                f"| {row['env']} | {row['sb3_bytes'] / 2**20:.1f} | {mib['empty']:.1f} ({ratio['empty']:.4f}) | "
                f"{mib['full']:.1f} ({ratio['full']:.4f}) | {mib['store_initial_observations_false']:.1f} "
                f"({ratio['store_initial_observations_false']:.4f}) |"
            )
    if "results" in report:
        print(
            f"\n{config['env']}, net [{config['hidden']}, {config['hidden']}], train_freq {config['train_freq']}, "
            f"gradient_steps {config['gradient_steps']}, {config['threads']} torch thread(s), "
            f"{config['rounds']} rounds of {config['steps']} steps (median; per-round range)"
        )
        print(
            f"| batch | distinct rows | SAC steps/s | SEMDICE steps/s | SEMDICE/SAC | {TWIN_Q_HEADS} steps/s | its ratio to SAC |"
        )
        print("|---|---|---|---|---|---|---|")
        for row in report["results"]:
            print(
                f"| {row['batch_size']} | {row['distinct_fraction']:.0%} | {_median_and_range(row, 'steps_per_second', 'SAC')} | "
                f"{_median_and_range(row, 'steps_per_second', 'SEMDICE')} | {_ratio_and_range(row)} | "
                f"{_median_and_range(row, 'steps_per_second', TWIN_Q_HEADS)} | {_ratio_and_range(row, 'twin_q_heads_')} |"
            )
    if "cost_curve" in report:
        curve = report["cost_curve"]
        print(
            f"\nUpdates/s, net [{config['hidden']}, {config['hidden']}], action size {curve['action_size']}, "
            f"{config['threads']} torch thread(s), {curve['rounds']} rounds of {curve['updates_per_round']} updates "
            "(median; per-round range)"
        )
        print("| batch | obs size | distinct rows | SAC updates/s | SEMDICE updates/s | SEMDICE/SAC |")
        print("|---|---|---|---|---|---|")
        for row in curve["vs_batch_size"] + curve["vs_observation_size"]:
            print(
                f"| {row['batch_size']} | {row['obs_size']} | {row['distinct_fraction']:.0%} | "
                f"{_median_and_range(row, 'updates_per_second', 'SAC')} | "
                f"{_median_and_range(row, 'updates_per_second', 'SEMDICE')} | {_ratio_and_range(row)} |"
            )

    if "breakdown" in report:
        rows = report["breakdown"]
        print(
            f"\nms per update, net [{config['hidden']}, {config['hidden']}], obs size {rows[0]['obs_size']}, "
            f"{config['threads']} torch thread(s), {rows[0]['updates']} updates"
        )
        print("| step | " + " | ".join(f"batch {row['batch_size']}" for row in rows) + " |")
        print("|---|" + "---|" * len(rows))
        for label in rows[0]["semdice_steps_ms"]:
            print(f"| {label} | " + " | ".join(f"{row['semdice_steps_ms'][label]:.2f}" for row in rows) + " |")
        print("| **SEMDICE update** | " + " | ".join(f"**{row['semdice_ms_per_update']:.2f}**" for row in rows) + " |")
        print("| SAC update | " + " | ".join(f"{row['sac_ms_per_update']:.2f}" for row in rows) + " |")


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend, imported only when a figure is drawn."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot(report: dict, path: Path) -> None:
    plt = _pyplot()

    results = report["results"]
    fig, ax = plt.subplots(figsize=(6, 4))
    width = 0.27
    for offset, name in zip((-width, 0.0, width), ENV_STEP_ARMS):
        positions = np.arange(len(results)) + offset
        values = [row["steps_per_second"][name] for row in results]
        ax.bar(
            positions,
            [np.median(v) for v in values],
            width,
            label=name,
            yerr=[[np.median(v) - min(v) for v in values], [max(v) - np.median(v) for v in values]],
            capsize=4,
        )
    for index, row in enumerate(results):
        top = max(max(values) for values in row["steps_per_second"].values())
        ax.text(index, top * 1.05, f"ratios {row['ratio']:.2f} / {row['twin_q_heads_ratio']:.2f}", ha="center")
    ax.set_xticks(np.arange(len(results)), [f"batch {row['batch_size']}" for row in results])
    config = report["config"]
    ax.set_ylabel("env steps / s (with updates)")
    ax.set_title(
        f"{config['env']}, hidden {config['hidden']}, {config['threads']} thread(s); "
        "ratios to SAC: SEMDICE / twin Q heads",
        fontsize=9,
    )
    ax.legend(loc="upper right")
    ax.margins(y=0.15)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_cost_curve(report: dict, path: Path) -> None:
    plt = _pyplot()

    curve, config = report["cost_curve"], report["config"]
    sweeps = (("vs_batch_size", "batch_size", "batch size"), ("vs_observation_size", "obs_size", "observation size"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (sweep, x_key, x_label) in zip(axes, sweeps):
        rows = curve[sweep]
        xs = [row[x_key] for row in rows]
        for name in ALGORITHMS:
            medians = np.array([row["median_updates_per_second"][name] for row in rows])
            ranges = np.array([row["range_updates_per_second"][name] for row in rows]).reshape(-1, 2)
            ax.errorbar(
                xs, medians, yerr=[medians - ranges[:, 0], ranges[:, 1] - medians], marker="o", capsize=4, label=name
            )
        for x, row in zip(xs, rows):
            ax.annotate(
                f"{row['ratio']:.2f}",
                (x, row["median_updates_per_second"]["SEMDICE"]),
                textcoords="offset points",
                xytext=(0, -14),
                ha="center",
                fontsize=8,
            )
        fixed = f"observation size {rows[0]['obs_size']}" if x_key == "batch_size" else f"batch {rows[0]['batch_size']}"
        ax.set(
            xscale="log",
            yscale="log",
            xlabel=x_label,
            ylabel="updates / s",
            title=f"{fixed} (SEMDICE/SAC under its points)",
        )
        ax.set_xticks(xs, [str(x) for x in xs], minor=False)
        ax.set_xticks([], minor=True)
        ax.legend()
    fig.suptitle(
        f"hidden {config['hidden']}, action size {curve['action_size']}, {config['threads']} thread(s); "
        "bars: per-round range"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_breakdown(report: dict, path: Path) -> None:
    plt = _pyplot()

    rows, config = report["breakdown"], report["config"]
    fig, ax = plt.subplots(figsize=(7, 4))
    positions = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for label in rows[0]["semdice_steps_ms"]:
        values = np.array([row["semdice_steps_ms"][label] for row in rows])
        ax.bar(positions - 0.2, values, 0.4, bottom=bottom, label=label)
        bottom += values
    ax.bar(positions + 0.2, [row["sac_ms_per_update"] for row in rows], 0.4, color="grey", label="SAC (whole update)")
    ax.set_xticks(positions, [f"batch {row['batch_size']}" for row in rows])
    ax.set(
        ylabel="ms per update",
        title=f"SEMDICE's update by step (left) vs SAC's (right); hidden {config['hidden']}, "
        f"{config['threads']} thread(s)",
    )
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
