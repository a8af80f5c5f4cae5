"""The fine-tuning study's report: its JSON, markdown tables, goal checks in words, and figures."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from sb3_semdice.experiments.finetuning.config import ARMS, METHOD_NAMES, SCRATCH, WARM, arm_label, arm_method, run_key
from sb3_semdice.experiments.finetuning.default_rule import MARGIN
from sb3_semdice.experiments.finetuning.results import WORTH_IT_FACTOR
from sb3_semdice.experiments.grid import save_json
from sb3_semdice.experiments.plotting import pyplot, save_figure


def report_study(results: dict[str, Any], out: Path, figure: Path, rst: Path | None = None) -> None:
    """
    Write the results (:func:`~sb3_semdice.experiments.finetuning.results.run_finetune_study`) to ``out``, their
    figure to ``figure`` and the performance profiles beside it (:func:`profile_path`), and print each block's table,
    the goal checks and the timing.

    :param rst: also write the blocks' tables there, as reST for the docs (:func:`write_rst`)
    """
    save_json(out, results)
    if rst is not None:
        write_rst(results, rst)
    plot_study(results, figure)
    profiles = profile_path(figure)
    plot_profiles(results, profiles)
    for name, summary in results["blocks"].items():
        print(f"\n{name.capitalize()} block: final evaluation return, mean ± std over seeds (expert-normalised mean)")
        print(markdown_table(summary))
    print(f"\n{describe_checks(results['checks'])}")
    for improvement in results["blocks"]["main"]["improvement"]:
        print(describe_improvement(improvement))
    print(f"\nWrote {out}, {figure} and {profiles}" + ("" if rst is None else f", and {rst}"))
    timing = results["seconds_per_1k_steps"]
    print("Wall-clock seconds per 1000 steps: " + ", ".join(f"{name} {value:.1f}" for name, value in timing.items()))


def describe_checks(checks: dict[str, Any]) -> str:
    """:return: the goal checks, with their numbers, as lines for the terminal"""
    default = checks["default_arm"]
    return "\n".join(
        [
            f"Goals (the default arm, {default}, on the main block; only the tasks run count):",
            describe_never_hurts(checks["never_hurts"], default),
            describe_pays(checks["pays"]),
            describe_worth_it(checks["worth_it"], default),
        ]
    )


def describe_met(met: bool) -> str:
    """:return: a check's verdict, as the terminal shows it"""
    return "[met]" if met else "[missed]"


def describe_not_checked(name: str, check: dict[str, Any]) -> str | None:
    """:return: the line of a check that could not be made, ``None`` for one that was"""
    return None if check["met"] is not None else f"- {name}: not checked ({check['not_checked']}, which did not run)"


def describe_never_hurts(check: dict[str, Any], default: str) -> str:
    """:return: the "never hurts" check in words: the tasks it holds on, and the numbers where it does not"""
    skipped = describe_not_checked("never hurts", check)
    if skipped is not None:
        return skipped
    missed = [
        f"{task} ({value['final']:.1f} < {value['scratch_final']:.1f} - {value['scratch_std']:.1f})"
        for task, value in check["tasks"].items()
        if not value["passed"]
    ]
    return (
        f"- never hurts ({default}'s final >= scratch's final - its std over seeds): {check['passed']} of "
        f"{check['of']} tasks {describe_met(check['met'])}" + (f"; not on {', '.join(missed)}" if missed else "")
    )


def describe_pays(check: dict[str, Any]) -> str:
    """:return: the "pays" check in words: how many tasks it holds on, of how many needed, and where it does not"""
    skipped = describe_not_checked("pays", check)
    if skipped is not None:
        return skipped
    missed = [task for task, value in check["tasks"].items() if not value["passed"]]
    return (
        f"- pays (final >= max(step 0, scratch's final)): {check['passed']} of {check['of']} tasks (goal: 3/4 of "
        f"the tasks, here {check['required']} of {check['of']}) {describe_met(check['met'])}"
        + (f"; not on {', '.join(missed)}" if missed else "")
    )


def describe_worth_it(check: dict[str, Any], default: str) -> str:
    """:return: the "worth it" check in words: the IQMs against scratch's, and on its domain against the warm start's"""
    skipped = describe_not_checked("worth it", check)
    if skipped is not None:
        return skipped
    iqm, domain = check["iqm"], check["domain"]
    ratio = "" if iqm["ratio"] is None else f", {iqm['ratio']:.1f}x"
    line = (
        f"- worth it (IQM of the expert-normalised scores >= {WORTH_IT_FACTOR:g} x scratch's, intervals apart): "
        f"{default} {describe_estimate(iqm['arm'], 3)} vs {SCRATCH} {describe_estimate(iqm['scratch'], 3)}{ratio} "
        f"{describe_met(iqm['met'])}; "
    )
    if domain["met"] is None:
        line += f"on {domain['name']} not checked ({domain['not_checked']}, which did not run)"
    else:
        line += (
            f"on {domain['name']} no worse than {WARM} (intervals overlap or better): {default} "
            f"{describe_estimate(domain['arm'], 3)} vs {WARM} {describe_estimate(domain['warm'], 3)} "
            f"{describe_met(domain['met'])}"
        )
    return line + f" -> {describe_met(check['met'])}"


def describe_improvement(improvement: dict[str, Any]) -> str:
    """:return: the probability that one arm improves on another, with its interval"""
    return (
        f"Probability of improvement, P({improvement['arm']} > {improvement['over']}) on the expert-normalised "
        f"scores: {describe_estimate(improvement, 2)}"
    )


def describe_estimate(value: dict[str, Any], digits: int = 1) -> str:
    """:return: an aggregate with its interval, as ``412.3 [380.1, 440.0]``"""
    low, high = value["ci"]
    return f"{value['value']:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def table_rows(summary: dict[str, Any]) -> list[list[str]]:
    """
    :return: a block's table, its header first: the final returns (mean ± std over seeds, and the mean
        expert-normalised score) and step-0 means per task, and its aggregates (the IQMs, the optimality gap and the
        area under the curve over step 0)
    """
    arms = summary["arms"]
    rows = [["domain", "task", *(arm_label(arm) for arm in arms), f"step 0: {' / '.join(arms)}"]]
    for row in summary["per_task"]:
        cells = [
            f"{row[arm]['mean']:.1f} ± {row[arm]['std']:.1f} ({row[arm]['expert_normalized']['mean']:.3f})"
            for arm in arms
        ]
        initial = " / ".join(f"{row[arm]['initial']['mean']:.1f}" for arm in arms)
        rows.append([row["domain"], row["task"], *cells, initial])
    aggregates = [summary["aggregate"][arm] for arm in arms]
    grid = f"{len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds"
    rows.append(["IQM [95 % CI]", grid, *(describe_estimate(value["final"]["iqm"]) for value in aggregates), ""])
    scores = [value["expert_normalized"] for value in aggregates]
    rows.append(["IQM [95 % CI]", "expert-normalised", *(describe_estimate(v["iqm"], 3) for v in scores), ""])
    gaps = [describe_estimate(value["optimality_gap"], 3) for value in scores]
    rows.append(["optimality gap [95 % CI]", "expert-normalised", *gaps, ""])
    areas = ["n/a" if value["normalised_area"] is None else f"{value['normalised_area']:.3f}" for value in aggregates]
    rows.append(["return / step 0, mean after step 0", "", *areas, ""])
    return rows


def markdown_table(summary: dict[str, Any]) -> str:
    """:return: the block's table (:func:`table_rows`) in markdown"""
    header, *rows = table_rows(summary)
    lines = [f"| {' | '.join(header)} |", f"|{'---|' * len(header)}"]
    return "\n".join(lines + [f"| {' | '.join(row)} |" for row in rows])


def rst_table(summary: dict[str, Any]) -> str:
    """:return: the block's table (:func:`table_rows`) as a reST list-table, for the docs to include"""
    lines = [".. list-table::", "   :header-rows: 1", ""]
    for row in table_rows(summary):
        lines += [f"   * - {row[0]}", *(f"     - {cell}" for cell in row[1:])]
    return "\n".join(lines) + "\n"


def write_rst(results: dict[str, Any], path: Path) -> None:
    """Write every block's table (:func:`rst_table`) to ``path``, each under its name, for the docs to include."""
    parts = []
    for name, summary in results["blocks"].items():
        title = f"{name.capitalize()} block: final return, mean ± std over seeds (expert-normalised mean)"
        seeds = ", ".join(str(seed) for seed in summary["seeds"])
        parts.append(f"**{title}**, seeds {seeds}:\n\n{rst_table(summary)}")
    improvements = [describe_improvement(improvement) for improvement in results["blocks"]["main"]["improvement"]]
    if improvements:
        parts.append("\n".join(f"* {line}" for line in improvements) + "\n")
    if results.get("coverage"):
        rows = [f"   * - {model}\n     - {entropy:.1f}" for model, entropy in results["coverage"].items()]
        header = ".. list-table::\n   :header-rows: 1\n\n   * - pre-trained buffer\n     - state entropy (nats)"
        parts.append("**Coverage of the data arms' buffers**:\n\n" + "\n".join([header, *rows]) + "\n")
    if "default_rule" in results:
        parts.append(rule_rst(results["default_rule"]))
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(parts))


def rule_rst(rule: dict[str, Any]) -> str:
    """
    :return: the rule for the default applied
        (:func:`~sb3_semdice.experiments.finetuning.default_rule.apply_default_rule`), as a reST table and a verdict
    """
    tasks = list(next(iter(rule["arms"].values()))["tasks"])
    lines = [".. list-table::", "   :header-rows: 1", "", "   * - arm", *(f"     - {task}" for task in tasks)]
    lines += ["     - score", "     - qualifies"]
    for arm, value in rule["arms"].items():
        lines.append(f"   * - {arm_label(arm)}")
        for task in tasks:
            row = value["tasks"][task]
            mark = "" if row["margin_met"] else f" (below {MARGIN} × scratch)"
            lines.append(f"     - {row['final']:.1f} / {row['reference']:.1f} = {row['ratio']:.2f}{mark}")
        lines += [f"     - {value['score']:.3f}", f"     - {'yes' if value['qualifies'] else 'no'}"]
    verdict = (
        f"The default stays ``{rule['incumbent']}``."
        if rule["default"] == rule["incumbent"]
        else f"The default becomes ``{rule['default']}``."
    )
    return (
        "**The rule for the default**, final return / max(scratch, step 0) per task:\n\n"
        + "\n".join(lines)
        + (f"\n\n{verdict}\n")
    )


def profile_path(figure: Path) -> Path:
    """:return: where the performance profiles go: beside the study's figure, as ``<its stem>_profile<its suffix>``"""
    return figure.with_name(f"{figure.stem}_profile{figure.suffix}")


def arm_colours(results: dict[str, Any]) -> dict[str, str]:
    """
    :return: a colour per arm of the study, the same in every panel and figure of it; distinct for up to ten arms
        (matplotlib's cycle), however many arms the study could choose from
    """
    arms = [arm for arm in ARMS if any(arm in summary["arms"] for summary in results["blocks"].values())]
    return {arm: f"C{index % 10}" for index, arm in enumerate(arms)}


def plot_profiles(results: dict[str, Any], path: Path) -> None:
    """
    One panel per block: each arm's performance profile (rliable's: the fraction of its runs, over tasks x seeds,
    whose expert-normalised final score exceeds each threshold) with its bootstrap band.

    :param results: the study's results, as written to its JSON
    """
    plt = pyplot()
    # rliable's plotting imports pyplot itself: only once pyplot() has chosen the file-only backend.
    from rliable import plot_utils

    summaries = results["blocks"]
    fig, axes = plt.subplots(1, len(summaries), figsize=(5.5 * len(summaries), 4.2), squeeze=False)
    colours = {arm_label(arm): colour for arm, colour in arm_colours(results).items()}
    for ax, (name, summary) in zip(axes[0], summaries.items(), strict=True):
        profiles = {arm_label(arm): profile for arm, profile in summary["profile"]["arms"].items()}
        plot_utils.plot_performance_profiles(
            {label: np.array(profile["fraction"]) for label, profile in profiles.items()},
            np.array(summary["profile"]["thresholds"]),
            performance_profile_cis={
                label: (np.array(profile["low"]), np.array(profile["high"])) for label, profile in profiles.items()
            },
            colors={label: colours[label] for label in profiles},
            ax=ax,
            xlabel="expert-normalised final score τ",
            ylabel="fraction of runs with score > τ",
            labelsize="medium",
            ticklabelsize="small",
        )
        ax.set_title(f"{name}: {len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds", fontsize="medium")
        ax.legend(fontsize="small")
    confidence = results["config"]["bootstrap"]["confidence"]
    fig.suptitle(
        # Two lines: one line is wider than a one-block figure.
        f"Performance profiles: return / URLB's expert return,\nstratified bootstrap {confidence:.0%} bands",
        fontsize="medium",
    )
    fig.tight_layout()
    save_figure(fig, path, dpi=120)


def plot_study(results: dict[str, Any], path: Path) -> None:
    """
    Evaluation return against fine-tuning steps: one panel per task (mean ± std over the seeds of each arm
    that ran on it) and one per block (the IQM over tasks x seeds of the expert-normalised scores, the tables' units,
    with its 95 % band).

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
    colours = arm_colours(results)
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
            curve = aggregate["normalized_curve"]
            ax.plot(curve["timesteps"], curve["iqm"], color=colours[arm], label=arm_label(arm))
            ax.fill_between(curve["timesteps"], curve["low"], curve["high"], color=colours[arm], alpha=0.15)
        ax.set_title(f"IQM, {name}: {len(summary['tasks'])} tasks x {len(summary['seeds'])} seeds", fontsize="medium")
        ax.set_ylabel("expert-normalised score")
    for ax in axes.flat[:count]:
        ax.set_xlabel("fine-tuning env steps")
        ax.grid(alpha=0.3)
    for ax in axes.flat[: len(panels)]:
        ax.set_ylabel("evaluation return")
    handles = {
        label: handle for ax in axes.flat[:count] for handle, label in zip(*ax.get_legend_handles_labels(), strict=True)
    }
    fig.legend(handles.values(), handles.keys(), loc="lower center", ncol=min(4, len(handles)), fontsize="small")
    config = results["config"]
    episodes = ", ".join(
        f"{domain} {config['eval_episodes'][domain]}" for domain in dict.fromkeys(d for d, _ in panels)
    )
    methods = dict.fromkeys(
        METHOD_NAMES.get(method, "SEMDICE")
        for summary in summaries.values()
        for arm in summary["arms"]
        if (method := arm_method(arm))
    )
    fig.suptitle(
        f"SAC fine-tuning after {config['pretrain_steps']:,} reward-free steps of {' / '.join(methods) or 'no'} "
        "pre-training: tasks mean ± std over seeds, "
        f"IQM with a bootstrap {config['bootstrap']['confidence']:.0%} band\n"
        f"deterministic policy, episodes per evaluation: {episodes}",
        fontsize="medium",
    )
    legend_rows = math.ceil(len(handles) / 4)
    fig.tight_layout(rect=(0, 0.05 * legend_rows / rows, 1, 1))
    save_figure(fig, path, dpi=120)
