"""The fine-tuning study's report: its JSON, markdown tables, goal checks in words, and figure."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from sb3_semdice.common.aggregate import CONFIDENCE
from sb3_semdice.experiments.finetuning import ARMS, SCRATCH, WARM, arm_label, run_key
from sb3_semdice.experiments.finetuning_results import DIP_FLOOR, DIP_TASKS
from sb3_semdice.experiments.grid import save_json
from sb3_semdice.experiments.plotting import pyplot, save_figure


def report_study(results: dict[str, Any], out: Path, figure: Path) -> None:
    """
    Write the results (:func:`~sb3_semdice.experiments.finetuning_results.run_finetune_study`) to ``out`` and their
    figure to ``figure``, and print each block's table, the goal checks and the timing.
    """
    save_json(out, results)
    plot_study(results, figure)
    for name, summary in results["blocks"].items():
        print(f"\n{name.capitalize()} block: final evaluation return, mean ± std over seeds")
        print(markdown_table(summary))
    print(f"\n{describe_checks(results['checks'])}")
    print(f"\nWrote {out} and {figure}")
    timing = results["seconds_per_1k_steps"]
    print("Wall-clock seconds per 1000 steps: " + ", ".join(f"{name} {value:.1f}" for name, value in timing.items()))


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


def plot_study(results: dict[str, Any], path: Path) -> None:
    """
    Evaluation return against fine-tuning steps: one panel per task (mean ± std over the seeds of each arm
    that ran on it) and one per block (the IQM over tasks x seeds with its 95 % band).

    :param results: the study's results, as written to its JSON
    """
    plt = pyplot()
    summaries = results["blocks"]
    runs = {run_key(run["domain"], run["task"], run["arm"], run["seed"]): run for run in results["runs"]}
    panels: dict[tuple[str, str], dict[str, list[int]]] = {}
    for summary in summaries.values():
        for task_id in summary["tasks"]:
            domain, _, task = task_id.partition("/")
            for arm in summary["arms"]:
                panels.setdefault((domain, task), {}).setdefault(arm, summary["seeds"])
    count = len(panels) + len(summaries)
    columns = min(4, count)
    rows = math.ceil(count / columns)
    fig, axes = plt.subplots(rows, columns, figsize=(3.8 * columns, 3.0 * rows + 0.6), squeeze=False)
    for ax in axes.flat[count:]:
        ax.set_visible(False)
    colours = {arm: f"C{index}" for index, arm in enumerate(ARMS)}
    for ax, ((domain, task), arms) in zip(axes.flat, panels.items(), strict=False):
        for arm, seeds in arms.items():
            seed_runs = [runs[run_key(domain, task, arm, seed)] for seed in seeds]
            returns = np.array([run["returns"] for run in seed_runs])
            mean, std = returns.mean(axis=0), returns.std(axis=0)
            ax.plot(seed_runs[0]["timesteps"], mean, color=colours[arm], label=arm_label(arm))
            ax.fill_between(seed_runs[0]["timesteps"], mean - std, mean + std, color=colours[arm], alpha=0.15)
        ax.set_title(f"{domain} {task}", fontsize="medium")
    for ax, (name, summary) in zip(axes.flat[len(panels) :], summaries.items(), strict=False):
        for arm, aggregate in summary["aggregate"].items():
            curve = aggregate["curve"]
            ax.plot(curve["timesteps"], curve["iqm"], color=colours[arm], label=arm_label(arm))
            ax.fill_between(curve["timesteps"], curve["low"], curve["high"], color=colours[arm], alpha=0.15)
        ax.set_title(f"IQM, {name}: {len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds", fontsize="medium")
    for ax in axes.flat[:count]:
        ax.set_xlabel("fine-tuning env steps")
        ax.set_ylabel("evaluation return")
        ax.grid(alpha=0.3)
    handles = {
        label: handle for ax in axes.flat[:count] for handle, label in zip(*ax.get_legend_handles_labels(), strict=True)
    }
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=min(4, len(handles)), fontsize="small")
    config = results["config"]
    episodes = ", ".join(
        f"{domain} {config['eval_episodes'][domain]}" for domain in dict.fromkeys(d for d, _ in panels)
    )
    fig.suptitle(
        f"SAC fine-tuning after {config['pretrain_steps']:,} reward-free SEMDICE steps: tasks mean ± std over seeds, "
        f"IQM with a bootstrap {CONFIDENCE:.0%} band\ndeterministic policy, episodes per evaluation: {episodes}",
        fontsize="medium",
    )
    legend_rows = math.ceil(len(handles) / 4)
    fig.tight_layout(rect=(0, 0.05 * legend_rows / rows, 1, 1))
    save_figure(fig, path, dpi=120)
