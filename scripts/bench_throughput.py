r"""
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

    python scripts/bench_throughput.py --threads 1 --rounds 15 --steps 200 --curve-rounds 5   # the published figures
    python scripts/bench_throughput.py --quick   # tiny sizes, written to the temp folder: does it run?
    # URLB scale on a GPU: both at hidden 256, then SAC's URLB size [1024, 1024] beside it
    python scripts/bench_throughput.py --device cuda --measure env-steps cost-curve breakdown --batch-sizes 1024 \
        --out benchmarks/throughput_gpu.json
    python scripts/bench_throughput.py --device cuda --measure env-steps --batch-sizes 1024 --hidden 1024 \
        --out benchmarks/throughput_gpu_1024.json

On a GPU each timed call ends in a host synchronisation (an env step reads the action; ``train`` reads its
logged means), so the wall clock holds the kernels' time.

Writes ``benchmarks/throughput.json``, ``benchmarks/throughput.png`` (env steps/s),
``benchmarks/throughput_curve.png`` (the cost curve) and ``benchmarks/throughput_breakdown.png``, and prints the tables.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "disable")

import torch as th

from sb3_semdice.common.files import atomic_write_text
from sb3_semdice.experiments.throughput import (
    QUICK,
    ThroughputSettings,
    measure_breakdown,
    measure_cost_curve,
    measure_env_steps,
    measure_memory,
)
from sb3_semdice.experiments.throughput_report import plot_breakdown, plot_cost_curve, plot_env_steps, print_tables

MEASUREMENTS = ("env-steps", "cost-curve", "breakdown", "memory")
DEFAULTS = ThroughputSettings()


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--measure", nargs="+", choices=MEASUREMENTS, default=list(MEASUREMENTS))
    parser.add_argument("--env", default=DEFAULTS.env)
    parser.add_argument("--hidden", type=int, default=DEFAULTS.hidden)
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=DEFAULTS.batch_sizes)
    parser.add_argument("--train-freq", type=int, default=DEFAULTS.train_freq)
    parser.add_argument("--gradient-steps", type=int, default=DEFAULTS.gradient_steps)
    parser.add_argument("--steps", type=int, default=DEFAULTS.steps, help="env steps per measured round")
    parser.add_argument("--rounds", type=int, default=DEFAULTS.rounds)
    parser.add_argument("--curve-batch-sizes", type=int, nargs="+", default=DEFAULTS.curve_batch_sizes)
    parser.add_argument("--curve-obs-sizes", type=int, nargs="+", default=DEFAULTS.curve_obs_sizes)
    parser.add_argument(
        "--curve-batch-obs-size",
        type=int,
        default=DEFAULTS.curve_batch_obs_size,
        help="observation size of the batch-size sweep",
    )
    parser.add_argument(
        "--curve-obs-batch-size",
        type=int,
        default=DEFAULTS.curve_obs_batch_size,
        help="batch size of the observation-size sweep",
    )
    parser.add_argument("--curve-updates", type=int, default=DEFAULTS.curve_updates, help="updates per measured round")
    parser.add_argument("--curve-rounds", type=int, default=DEFAULTS.curve_rounds)
    parser.add_argument("--memory-envs", nargs="+", default=DEFAULTS.memory_envs)
    parser.add_argument("--memory-buffer-size", type=int, default=DEFAULTS.memory_buffer_size)
    parser.add_argument(
        "--prefill-batches",
        type=int,
        default=DEFAULTS.prefill_batches,
        help="batches of transitions in each buffer before timing (default: %(default)s)",
    )
    parser.add_argument(
        "--quick", action="store_true", help=f"tiny sizes, to check that the script runs; sets {sorted(QUICK)}"
    )
    parser.add_argument("--threads", type=int, default=th.get_num_threads())
    parser.add_argument("--seed", type=int, default=DEFAULTS.seed)
    parser.add_argument(
        "--device", default=DEFAULTS.device, help="torch device of every model, e.g. cuda (default: cpu)"
    )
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
    if th.device(args.device).type == "cuda" and not th.cuda.is_available():
        parser.error(f"--device {args.device}: this torch sees no CUDA device; drop --device or run where one is.")
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    th.set_num_threads(args.threads)
    settings = ThroughputSettings(**{field.name: getattr(args, field.name) for field in dataclasses.fields(DEFAULTS)})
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
        report["memory"] = measure_memory(settings)
    if "env-steps" in args.measure:
        report["results"] = measure_env_steps(settings)
    if "cost-curve" in args.measure:
        report["cost_curve"] = measure_cost_curve(settings)
    if "breakdown" in args.measure:
        report["breakdown"] = measure_breakdown(settings)
    atomic_write_text(args.out, json.dumps(report, indent=2))
    print_tables(report)
    if "results" in report:
        plot_env_steps(report, args.out.with_suffix(".png"))
    if "cost_curve" in report:
        plot_cost_curve(report, args.out.with_name(f"{args.out.stem}_curve.png"))
    if "breakdown" in report:
        plot_breakdown(report, args.out.with_name(f"{args.out.stem}_breakdown.png"))
    return report


if __name__ == "__main__":
    main()
