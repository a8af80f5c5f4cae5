"""
The rule that chooses the default hand-off among candidate arms, on tuning seeds (docs/benchmarks/data_handoff.rst,
"The rule for the default"), applied to a block's summary
(:func:`~sb3_semdice.experiments.finetuning.results.summarise_block`).
"""

from __future__ import annotations

from typing import Any

from sb3_semdice.experiments.finetuning.config import SCRATCH

# An arm qualifies if its mean final return is at least this share of scratch's on every task.
MARGIN = 0.9


def apply_default_rule(summary: dict[str, Any], candidates: list[str], incumbent: str) -> dict[str, Any]:
    """
    1. An arm qualifies if, on every task, its mean final return over the seeds is at least ``MARGIN`` x SAC from
       scratch's.
    2. Among the qualifying arms, the best has the highest mean over the tasks of its mean final return divided by
       max(scratch's mean final return, the pre-trained actor's mean step-0 return, read from ``incumbent``).
    3. The default becomes the best arm only if it is not ``incumbent`` and its score is above ``incumbent``'s.

    :param summary: the tuning block's summary, holding ``scratch``, ``incumbent`` and every candidate
    :param candidates: the arms to choose from, ``incumbent`` among them
    :param incumbent: today's default arm, whose step-0 return is the pre-trained actor's
    :return: per arm its ``qualifies``, ``score`` and per task ``ratio`` and ``margin_met``; the ``best`` qualifying
        arm (``None`` if none qualifies), and the ``default``: the best arm if it beats ``incumbent``, else
        ``incumbent``
    :raises ValueError: for a summary without scratch, the incumbent or a candidate
    """
    missing = sorted({SCRATCH, incumbent, *candidates} - set(summary["arms"]))
    if missing:
        raise ValueError(f"The tuning block has no runs of {', '.join(missing)}: run them first.")
    arms: dict[str, Any] = {}
    for arm in candidates:
        tasks = {}
        for row in summary["per_task"]:
            scratch, final = row[SCRATCH]["mean"], row[arm]["mean"]
            reference = max(scratch, row[incumbent]["initial"]["mean"])
            tasks[f"{row['domain']} {row['task']}"] = {
                "final": final,
                "scratch": scratch,
                "reference": reference,
                "ratio": final / reference,
                "margin_met": bool(final >= MARGIN * scratch),
            }
        ratios = [task["ratio"] for task in tasks.values()]
        arms[arm] = {
            "tasks": tasks,
            "qualifies": all(task["margin_met"] for task in tasks.values()),
            "score": sum(ratios) / len(ratios),
        }
    qualifying = [arm for arm in candidates if arms[arm]["qualifies"]]
    best = max(qualifying, key=lambda arm: arms[arm]["score"]) if qualifying else None
    beats = best is not None and best != incumbent and arms[best]["score"] > arms[incumbent]["score"]
    return {"arms": arms, "best": best, "incumbent": incumbent, "default": best if beats else incumbent}


def describe_rule_result(result: dict[str, Any]) -> str:
    """:return: the rule's outcome in words: each candidate's score and qualification, and the default"""
    lines = []
    for arm, value in result["arms"].items():
        failed = [task for task, row in value["tasks"].items() if not row["margin_met"]]
        verdict = "qualifies" if value["qualifies"] else f"below {MARGIN} x scratch on {', '.join(failed)}"
        lines.append(f"- {arm}: score {value['score']:.3f}, {verdict}")
    incumbent, default = result["incumbent"], result["default"]
    if default == incumbent:
        lines.append(f"The default stays {incumbent} (best qualifying arm: {result['best']}).")
    else:
        lines.append(f"The default becomes {default}, above {incumbent}.")
    return "\n".join(lines)
