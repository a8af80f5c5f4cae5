"""The tables and figures of a throughput report (:mod:`sb3_semdice.experiments.throughput`'s measurements)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from sb3_semdice.experiments.plotting import pyplot, save_figure
from sb3_semdice.experiments.throughput import ALGORITHMS, ENV_STEP_ARMS, TWIN_Q_HEADS


def _median_and_range(row: dict, unit: str, name: str) -> str:
    low, high = row[f"range_{unit}"][name]
    return f"{row[f'median_{unit}'][name]:.1f} ({low:.1f}-{high:.1f})"


def _ratio_and_range(row: dict, prefix: str = "") -> str:
    per_round = row[f"{prefix}ratio_per_round"]
    return f"{row[f'{prefix}ratio']:.2f} ({min(per_round):.2f}-{max(per_round):.2f})"


def _print_memory(report: dict) -> None:
    print(f"\nReplay memory, {report['config']['memory_buffer_size']} transitions (MiB of arrays; SEMDICE / SB3)")
    print(
        "| env | SB3 ReplayBuffer | SEMDICE empty | SEMDICE, full buffer's episode starts "
        "| store_initial_observations=False |"
    )
    print("|---|---|---|---|---|")
    for row in report["memory"]:
        mib, ratio = {key: value / 2**20 for key, value in row["semdice_bytes"].items()}, row["ratio"]
        print(
            f"| {row['env']} | {row['sb3_bytes'] / 2**20:.1f} | {mib['empty']:.1f} ({ratio['empty']:.4f}) | "
            f"{mib['full']:.1f} ({ratio['full']:.4f}) | {mib['store_initial_observations_false']:.1f} "
            f"({ratio['store_initial_observations_false']:.4f}) |"
        )


def _print_env_steps(report: dict) -> None:
    config = report["config"]
    print(
        f"\n{config['env']}, net [{config['hidden']}, {config['hidden']}], train_freq {config['train_freq']}, "
        f"gradient_steps {config['gradient_steps']}, {config['threads']} torch thread(s), "
        f"{config['rounds']} rounds of {config['steps']} steps (median; per-round range)"
    )
    print(
        "| batch | distinct rows | SAC steps/s | SEMDICE steps/s | SEMDICE/SAC "
        f"| {TWIN_Q_HEADS} steps/s | its ratio to SAC |"
    )
    print("|---|---|---|---|---|---|---|")
    for row in report["results"]:
        print(
            f"| {row['batch_size']} | {row['distinct_fraction']:.0%} | "
            f"{_median_and_range(row, 'steps_per_second', 'SAC')} | "
            f"{_median_and_range(row, 'steps_per_second', 'SEMDICE')} | {_ratio_and_range(row)} | "
            f"{_median_and_range(row, 'steps_per_second', TWIN_Q_HEADS)} | {_ratio_and_range(row, 'twin_q_heads_')} |"
        )


def _print_cost_curve(report: dict) -> None:
    config, curve = report["config"], report["cost_curve"]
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


def _print_breakdown(report: dict) -> None:
    config, rows = report["config"], report["breakdown"]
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


def print_tables(report: dict) -> None:
    """Print a markdown table of each measurement in ``report``: memory, env steps/s, the cost curve, the breakdown."""
    if "memory" in report:
        _print_memory(report)
    if "results" in report:
        _print_env_steps(report)
    if "cost_curve" in report:
        _print_cost_curve(report)
    if "breakdown" in report:
        _print_breakdown(report)


def plot_env_steps(report: dict, path: Path) -> None:
    """Draw the env steps/s of every arm at each batch size to ``path``: medians, per-round ranges, ratios to SAC."""
    plt = pyplot()
    results = report["results"]
    fig, ax = plt.subplots(figsize=(6, 4))
    width = 0.27
    for offset, name in zip((-width, 0.0, width), ENV_STEP_ARMS, strict=True):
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
    save_figure(fig, path, dpi=120)


def plot_cost_curve(report: dict, path: Path) -> None:
    """Draw the updates/s against the batch size and against the observation size to ``path``."""
    plt = pyplot()
    curve, config = report["cost_curve"], report["config"]
    sweeps = (("vs_batch_size", "batch_size", "batch size"), ("vs_observation_size", "obs_size", "observation size"))
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (sweep, x_key, x_label) in zip(axes, sweeps, strict=True):
        rows = curve[sweep]
        xs = [row[x_key] for row in rows]
        for name in ALGORITHMS:
            medians = np.array([row["median_updates_per_second"][name] for row in rows])
            ranges = np.array([row["range_updates_per_second"][name] for row in rows]).reshape(-1, 2)
            ax.errorbar(
                xs, medians, yerr=[medians - ranges[:, 0], ranges[:, 1] - medians], marker="o", capsize=4, label=name
            )
        for x, row in zip(xs, rows, strict=True):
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
    save_figure(fig, path, dpi=120)


def plot_breakdown(report: dict, path: Path) -> None:
    """Draw the milliseconds of each step of SEMDICE's update, stacked, beside SAC's whole update, to ``path``."""
    plt = pyplot()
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
    save_figure(fig, path, dpi=120)
