"""
URLB's expert returns, and returns as a fraction of them.

URLB (Laskin et al., "URLB: Unsupervised Reinforcement Learning Benchmark", NeurIPS 2021 Datasets and Benchmarks)
reports a fine-tuned agent's return on each task divided by an expert's return on it. Neither the paper nor its code
lists those returns: the benchmark's authors gave them in the issue tracker of its repository, rll-research/
url_benchmark, in the thread "Values used for normalized score calculation"
(https://github.com/rll-research/url_benchmark/issues/1, answer of 2021-11-01), where they also say that a score is
the return divided by the expert's, with no random policy's return subtracted. :func:`expert_normalized` scores a
return so: 1.0 is the expert's return.

The tasks are named as in :data:`sb3_semdice.envs.TASKS`; URLB's ``walker_stand`` is ``("walker", "stand")`` here.
"""

from __future__ import annotations

from typing import TypeVar

import numpy as np

from sb3_semdice.envs import TASKS

# URLB's expert return of each task, per domain.
EXPERT_RETURNS: dict[str, dict[str, float]] = {
    "walker": {"stand": 984.0, "walk": 971.0, "run": 796.0, "flip": 799.0},
    "quadruped": {"stand": 920.0, "walk": 866.0, "run": 888.0, "jump": 888.0},
    "jaco": {
        "reach_top_left": 191.0,
        "reach_top_right": 223.0,
        "reach_bottom_left": 193.0,
        "reach_bottom_right": 203.0,
    },
}

# One return, or an array of them (e.g. each seed's evaluation curve).
Returns = TypeVar("Returns", float, np.ndarray)


def expert_return(domain: str, task: str) -> float:
    """
    :param domain: a URLB domain, one of ``sb3_semdice.envs.DOMAINS``
    :param task: one of the domain's ``TASKS``
    :return: URLB's expert return on the task
    :raises ValueError: for a domain or task that URLB has no expert return for
    """
    if task not in EXPERT_RETURNS.get(domain, {}):
        valid = " ".join(f"{name}/{task_name}" for name, tasks in TASKS.items() for task_name in tasks)
        raise ValueError(f"URLB has no expert return for {domain}/{task}; the tasks with one: {valid}")
    return EXPERT_RETURNS[domain][task]


def expert_normalized(domain: str, task: str, raw_return: Returns) -> Returns:
    """
    :param domain: a URLB domain
    :param task: one of the domain's tasks
    :param raw_return: an episode return on the task, or an array of them
    :return: the return divided by URLB's expert return on the task (1.0: the expert's), as URLB scores
    :raises ValueError: for a domain or task that URLB has no expert return for
    """
    return raw_return / expert_return(domain, task)
