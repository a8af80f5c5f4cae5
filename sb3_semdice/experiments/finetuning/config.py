"""
The fine-tuning study's arms, configuration and run keys: SAC fine-tuned from a reward-free SEMDICE pre-training
(warm start or not) versus SAC from scratch.

For each domain and seed, SEMDICE is pre-trained on ``urlb/<domain>-pretrain-v0`` (rewards hidden) for
``pretrain_steps``, or the model that ``scripts/benchmark_urlb.py --save-models`` saved is adopted
(``pretrained_dir``). Then SAC is trained on each task for ``finetune_steps`` in each arm, with the same networks,
hyperparameters, seed and budget:

* ``scratch``: SAC from scratch;
* ``plain``: the plain hand-off (``make_finetune_model(..., warm_start=False)``: SEMDICE's actor, SB3's warm-up);
* ``warm``: the warm start with its anchor (``WarmStart``'s defaults until the choice of the default hand-off);
* ``trial``: the warm start after a trial in which the task's rewards decide between the pre-trained actor and SAC's
  own fresh one (``WarmStart``'s ``trial_starts``);
* ``apt`` and ``cic``: the default hand-off from APT's and CIC's models (CIC's with its fine-tuning skill),
  pre-trained with SEMDICE's budget, networks and update rate, or taken from ``pretrained_dir`` beside SEMDICE's
  (``scripts/benchmark_urlb.py --methods semdice apt cic --save-models``): the same hand-off from each pre-training
  method;
* the ablations ``warm-<element>``: the warm start with one element switched off, ``warm+lr-ramp`` with the
  (by default off) actor learning-rate ramp switched on, and ``warm+q-filter`` with its anchor applied only where the
  critic prefers the pre-trained actor's action (``WarmStart``'s ``q_filter``); ``warm-anchor``, the warm start
  without its anchor, is ``WarmStart``'s defaults and so ``make_finetune_model``'s (``DEFAULT_ARM``).

The main block runs ``arms`` on ``tasks`` x ``seeds``; the ablation block runs ``ablation_arms`` beside ``warm``, their
reference, on ``ablation_tasks`` x ``ablation_seeds``: one grid of runs. The deterministic policy is evaluated before
the first step and every ``eval_every`` steps, over ``eval_episodes`` episodes (per domain: quadruped needs more), each
evaluation of a task and seed from the same start states, so that every arm and every point of a curve is measured on
the same ones.

The runs themselves and their cache are in :mod:`sb3_semdice.experiments.finetuning.runs`.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sb3_semdice.envs import DOMAINS, TASKS
from sb3_semdice.experiments.grid import check_backend
from sb3_semdice.finetune import PriorData, WarmStart

SCRATCH = "scratch"
# The arms fine-tuned from SEMDICE: the WarmStart fields that differ from its defaults, or None for the plain hand-off.
HANDOFF_ARMS: dict[str, dict[str, Any] | None] = {
    "plain": None,
    # The warm start with its anchor, the default before the choice of the default hand-off.
    "warm": {"anchor": "mean"},
    "warm-policy-warmup": {"policy_warmup": False},
    "warm-critic-warmup": {"critic_warmup_steps": 0},
    "warm-match-exploration": {"match_exploration": False},
    "warm-anchor": {"anchor": None},
    "warm+lr-ramp": {"actor_lr_ramp_steps": 2000},
    # The anchor only where the downstream critic prefers the pre-trained actor's action to the actor's own.
    "warm+q-filter": {"q_filter": True},
    # The warm start after a trial in which the task's rewards decide between the pre-trained and a fresh actor.
    "trial": {"anchor": "mean", "trial_starts": 8, "trial_steps": 125},
}
# The policy-expansion arms: their ExpansionSAC settings (make_finetune_model's expansion=...).
EXPANSION_ARMS: dict[str, dict[str, Any]] = {
    "expansion": {},
    "expansion+prior-learner": {"learner": "prior"},
}
SEMDICE_METHOD = "semdice"
# The arms fine-tuned from another pre-training method's model through the default hand-off, as the default arm is
# from SEMDICE's: the method whose model each pre-trains (or takes from pretrained_dir).
METHOD_ARMS: dict[str, str] = {"apt": "apt", "cic": "cic"}
METHOD_NAMES = {"apt": "APT", "cic": "CIC"}


@dataclass(frozen=True)
class DataArm:
    """
    An arm of the data hand-off: SAC starts with a pre-training's replay data, relabelled for the task.

    :param method: the pre-training whose data (and, with ``copy_actor``, actor) the arm takes
    :param copy_actor: start from the pre-trained actor, warm-started as the default hand-off does; else SAC's own
        fresh actor, with SB3's uniform warm-up
    :param offline_only: no env step at all: the updates of an online arm, on the prior data alone, evaluated at the
        same points (ExORL's measure of the data itself)
    :param prior_data: ``PriorData`` fields that replace the study's (``DATA_HANDOFF``)
    """

    method: str
    copy_actor: bool = True
    offline_only: bool = False
    prior_data: dict[str, Any] = field(default_factory=dict)


# How the data arms use the prior data: RLPD's symmetric batches, and an offline warm-up before the first env step.
DATA_HANDOFF = PriorData(prior_fraction=0.5, offline_updates=2000)
DATA_ARMS: dict[str, DataArm] = {
    "semdice+data": DataArm(SEMDICE_METHOD),
    "cic+data": DataArm("cic"),
    "apt+data": DataArm("apt"),
    # SEMDICE's data with SAC's own fresh actor, and the data alone with no env step.
    "data": DataArm(SEMDICE_METHOD, copy_actor=False),
    "offline": DataArm(SEMDICE_METHOD, copy_actor=False, offline_only=True),
    # The data hand-off without its offline warm-up, and with batches drawn from one pool.
    "semdice+data-warmup": DataArm(SEMDICE_METHOD, prior_data={"offline_updates": 0}),
    "semdice+data-one-pool": DataArm(SEMDICE_METHOD, prior_data={"prior_fraction": None}),
}
ARMS = (SCRATCH, *HANDOFF_ARMS, *EXPANSION_ARMS, *METHOD_ARMS, *DATA_ARMS)
WARM = "warm"
# How labels name the warm start's elements whose arm names do not read as words.
WARM_ELEMENT_LABELS = {
    "q-filter": "the Q-filter",
    "lr-ramp": "an actor learning-rate ramp",
    "policy-warmup": "policy warm-up",
    "critic-warmup": "critic warm-up",
    "match-exploration": "matched exploration",
}
ABLATION_ARMS = tuple(arm for arm in HANDOFF_ARMS if arm.startswith((f"{WARM}-", f"{WARM}+")))
# The arm that make_finetune_model's defaults build: WarmStart's defaults, chosen by docs/benchmarks/handoff.rst's rule.
DEFAULT_ARM = "warm-anchor"
# Episodes per evaluation, each evaluation from the same start states: sized on a tuning seed by
# scripts/size_eval_episodes.py. Quadruped's returns depend most on the start state (a quarter are upright, and an
# actor that keeps still collects almost every reward from those), so it gets the most.
EVAL_EPISODES = {"walker": 10, "quadruped": 20, "jaco": 20}
# How runs are evaluated, part of every run's settings: each evaluation of a (task, seed) from the same start states.
EVALUATION_PROTOCOL = "deterministic policy, fixed start states per task and seed"
# The settings a run's result depends on; the others only choose which runs to do, or where to write.
RUN_SETTINGS = (
    "pretrain_steps",
    "finetune_steps",
    "net_width",
    "batch_size",
    "learning_starts",
    "train_freq",
    "eval_every",
    "eval_episodes",
    "evaluation",
)


@dataclass(frozen=True)
class FinetuneStudyConfig:
    """
    The fine-tuning study's configuration.

    :param domains: the main block's domains
    :param tasks: the main block's task names (``None``: every task of each domain)
    :param seeds: the main block's seeds
    :param arms: the main block's arms, of ``ARMS``
    :param ablation_arms: the arms run beside ``warm`` in the ablation block (none: no ablation block)
    :param ablation_tasks: the ablation block's (domain, task) pairs
    :param ablation_seeds: the ablation block's seeds: by default a tuning seed, not one of the reported ``seeds``, as
        the ablations choose ``WarmStart``'s defaults
    :param warm_start: ``WarmStart`` fields that replace its defaults in every warm arm
    :param pretrain_steps: env steps of each pre-training (SEMDICE's, and APT's and CIC's for their arms)
    :param pretrained_dir: a folder of pre-trained models (``scripts/benchmark_urlb.py --save-models``) to fine-tune
        instead of pre-training: SEMDICE's, and APT's and CIC's for their arms
    :param finetune_steps: SAC env steps per task and seed
    :param net_width: width of the two hidden layers of every network
    :param batch_size: the batch size of every method
    :param learning_starts: warm-up steps before a run's updates
    :param train_freq: env steps per update while fine-tuning (URLB's fine-tuning updates every 2); pre-training
        updates every step
    :param eval_every: env steps between evaluations (and one at 0); divides ``finetune_steps``
    :param eval_episodes: episodes per evaluation, per domain
    :param evaluation: how runs are evaluated (``EVALUATION_PROTOCOL``; a field so that it is part of the cache key)
    :param device: torch device
    :param cache_dir: where the models and finished runs are cached
    :param workers: runs at a time, on a local Ray (1: serially, no Ray)
    :param ray_address: run on this Ray cluster instead (e.g. ``"auto"``)
    :raises ValueError: for an ``eval_every`` that does not divide ``finetune_steps``, a domain without
        ``eval_episodes``, or workers that cannot run
    """

    domains: list[str] = field(default_factory=lambda: list(DOMAINS))
    tasks: list[str] | None = None
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    arms: list[str] = field(default_factory=lambda: list(dict.fromkeys([SCRATCH, "plain", WARM, DEFAULT_ARM])))
    ablation_arms: list[str] = field(default_factory=lambda: list(ABLATION_ARMS))
    ablation_tasks: list[tuple[str, str]] = field(default_factory=lambda: [("walker", "stand"), ("walker", "walk")])
    ablation_seeds: list[int] = field(default_factory=lambda: [100])
    warm_start: dict[str, Any] = field(default_factory=dict)
    pretrain_steps: int = 50_000
    pretrained_dir: Path | None = None
    finetune_steps: int = 8000
    net_width: int = 256
    batch_size: int = 256
    learning_starts: int = 1000
    train_freq: int = 1
    eval_every: int = 2000
    eval_episodes: dict[str, int] = field(default_factory=lambda: dict(EVAL_EPISODES))
    evaluation: str = EVALUATION_PROTOCOL
    device: str = "auto"
    cache_dir: Path = Path("logs/finetune_study")
    workers: int = 1
    ray_address: str | None = None

    def __post_init__(self) -> None:
        if not 0 < self.eval_every <= self.finetune_steps or self.finetune_steps % self.eval_every:
            raise ValueError(
                "--eval-every must divide --finetune-steps, so that the last evaluation is the final return"
            )
        if self.train_freq < 1:
            raise ValueError(f"--train-freq must be >= 1 (env steps per update), got {self.train_freq}.")
        check_backend(self.workers, self.ray_address)
        ablation_domains = {domain for domain, _ in self.ablation_tasks} if self.ablation_arms else set()
        missing = sorted((set(self.domains) | ablation_domains) - set(self.eval_episodes))
        if missing:
            raise ValueError(f"--eval-episodes has no entry for {', '.join(missing)}: add e.g. {missing[0]}=10")


def add_budget_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Add the flags of the study's budget (the settings a run's result depends on, and the device) to ``parser``,
    with the defaults of :class:`FinetuneStudyConfig`; :func:`budget_from_flags` reads them back.
    """
    defaults = FinetuneStudyConfig()
    add = parser.add_argument
    add("--pretrain-steps", type=int, default=defaults.pretrain_steps, help="SEMDICE env steps per domain and seed")
    add("--finetune-steps", type=int, default=defaults.finetune_steps, help="SAC env steps per task and seed")
    add("--net-width", type=int, default=defaults.net_width, help="width of the two hidden layers of every network")
    add("--batch-size", type=int, default=defaults.batch_size)
    add("--learning-starts", type=int, default=defaults.learning_starts, help="warm-up steps before a run's updates")
    add("--train-freq", type=int, default=defaults.train_freq, help="env steps per fine-tuning update")
    add("--eval-every", type=int, default=defaults.eval_every, help="env steps between evaluations (and one at 0)")
    episodes = " ".join(f"{domain}={count}" for domain, count in EVAL_EPISODES.items())
    add(
        "--eval-episodes", nargs="+", default=[], metavar="DOMAIN=N",
        help=f"episodes per evaluation, per domain (default: {episodes})",
    )  # fmt: skip
    add("--device", default=defaults.device, help="torch device")


def budget_from_flags(args: argparse.Namespace) -> dict[str, Any]:
    """
    :param args: parsed flags of :func:`add_budget_arguments`
    :return: the :class:`FinetuneStudyConfig` fields they give
    :raises ValueError: for a bad ``--eval-episodes`` entry
    """
    fields: tuple[str, ...] = ("pretrain_steps", "finetune_steps", "net_width", "batch_size", "learning_starts")
    fields += ("train_freq", "eval_every", "device")
    return {**{name: getattr(args, name) for name in fields}, "eval_episodes": parse_eval_episodes(args.eval_episodes)}


def arm_label(arm: str) -> str:
    """:return: what the table, the figure and the progress bar call an arm"""
    if arm == SCRATCH:
        return "SAC from scratch"
    if arm == "plain":
        return "plain hand-off"
    if arm == WARM:
        return "warm start"
    if arm == "trial":
        return "warm start after a trial (pre-trained or fresh actor)"
    if arm in EXPANSION_ARMS:
        return "policy expansion" + (" (the learner starts as the prior)" if EXPANSION_ARMS[arm] else "")
    if arm in METHOD_ARMS:
        return f"{METHOD_NAMES[METHOD_ARMS[arm]]}, default hand-off"
    if arm in DATA_ARMS:
        return data_arm_label(arm)
    if arm == DEFAULT_ARM:
        # Named as the other methods' arms are, so that a comparison's legend says which pre-training each line is.
        return "SEMDICE, default hand-off"
    name = arm[len(WARM) + 1 :]
    element = WARM_ELEMENT_LABELS.get(name, name.replace("-", " "))
    return f"warm start without {element}" if arm.startswith(f"{WARM}-") else f"warm start with {element}"


def data_arm_label(arm: str) -> str:
    """:return: what the table, the figure and the progress bar call a data arm"""
    data = DATA_ARMS[arm]
    source = METHOD_NAMES.get(data.method, "SEMDICE")
    if data.offline_only:
        return f"{source} data alone, offline"
    if not data.copy_actor:
        return f"{source} data, fresh actor"
    changed = {"offline_updates": "without offline warm-up", "prior_fraction": "in one pool"}
    return " ".join([f"{source} actor + data", *(changed[name] for name in data.prior_data)])


def arm_prior_data(arm: str) -> PriorData | None:
    """:return: how the arm uses the pre-training's data (``None``: it uses none)"""
    if arm not in DATA_ARMS:
        return None
    return PriorData(**{**asdict(DATA_HANDOFF), **DATA_ARMS[arm].prior_data})


def arm_warm_start(arm: str, base: dict[str, Any] | None = None) -> WarmStart | None:
    """
    :param base: ``WarmStart`` fields that replace its defaults in every warm arm (``--warm-start``)
    :return: the arm's warm start; ``None`` for SAC from scratch, the plain hand-off and the data arms with a fresh
        actor
    """
    if arm in DATA_ARMS:
        return arm_warm_start(DEFAULT_ARM, base) if DATA_ARMS[arm].copy_actor else None
    if arm in METHOD_ARMS:
        return arm_warm_start(DEFAULT_ARM, base)
    overrides = HANDOFF_ARMS.get(arm)
    if overrides is None:
        return None
    if arm in ABLATION_ARMS:
        # An ablation switches one element of the warm arm, its reference, off (or on).
        overrides = {**(HANDOFF_ARMS[WARM] or {}), **overrides}
    return WarmStart(**{**(base or {}), **overrides})


def recorded_warm_start(arm: str, base: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """:return: the arm's warm start as its runs record it (``None``: none), which tells stale cached runs apart"""
    warm_start = arm_warm_start(arm, base)
    return None if warm_start is None else asdict(warm_start)


def recorded_prior_data(arm: str) -> dict[str, Any] | None:
    """:return: how the arm uses the pre-training's data as its runs record it (``None``: none)"""
    prior_data = arm_prior_data(arm)
    return None if prior_data is None else asdict(prior_data)


def parse_warm_start(text: str) -> dict[str, Any]:
    """
    :param text: a JSON object of ``WarmStart`` fields, e.g. ``'{"anchor_steps": 20000}'``
    :return: the fields, checked by building a ``WarmStart`` from them
    :raises ValueError: for text that is not a JSON object, an unknown field or a bad value
    """
    try:
        fields = json.loads(text)
    except json.JSONDecodeError as error:
        raise ValueError(f"--warm-start is not JSON ({error}): pass e.g. '{{\"anchor_steps\": 20000}}'.") from None
    if not isinstance(fields, dict):
        raise ValueError(f"--warm-start must be a JSON object of WarmStart fields, not {text!r}.")
    known = set(WarmStart.__dataclass_fields__)
    unknown = sorted(set(fields) - known)
    if unknown:
        raise ValueError(f"--warm-start has unknown fields {unknown}: WarmStart's are {', '.join(sorted(known))}.")
    WarmStart(**fields)
    return fields


def parse_eval_episodes(items: list[str]) -> dict[str, int]:
    """
    :param items: ``domain=episodes`` entries, e.g. ``["walker=5", "quadruped=10"]``
    :return: the episodes per evaluation of each domain: ``EVAL_EPISODES`` updated with the entries
    :raises ValueError: for an entry that is not ``domain=N`` with a known domain and an int N >= 1, or a domain twice
    """
    given: dict[str, int] = {}
    for item in items:
        domain, separator, count = item.partition("=")
        if not separator or domain not in DOMAINS:
            domains = ", ".join(DOMAINS)
            raise ValueError(f"{item!r} is not domain=episodes with a domain of {domains}: pass e.g. walker=5.")
        if not count.isdigit() or int(count) < 1:
            raise ValueError(f"{item!r}: the episodes must be an int >= 1, e.g. {domain}=5.")
        if domain in given:
            raise ValueError(f"{domain} is given twice ({domain}={given[domain]} and {item}): keep one.")
        given[domain] = int(count)
    return {**EVAL_EPISODES, **given}


def parse_task_id(task_id: str) -> tuple[str, str]:
    """
    :param task_id: ``domain/task``, e.g. ``walker/stand``
    :return: the (domain, task) pair
    :raises ValueError: for an unknown domain or task
    """
    domain, _, task = task_id.partition("/")
    if task not in TASKS.get(domain, ()):
        valid = " ".join(f"{d}/{t}" for d in DOMAINS for t in TASKS[d])
        raise ValueError(f"{task_id!r} is not a domain/task id; valid ones: {valid}")
    return domain, task


def run_key(domain: str, task: str, arm: str, seed: int) -> str:
    """:return: the cache key of one fine-tuning run"""
    return f"{domain}/{task}/{arm}/seed{seed}"


def pretrain_key(domain: str, seed: int, method: str = SEMDICE_METHOD) -> str:
    """:return: the cache key of one pre-training run"""
    run = "pretrain" if method == SEMDICE_METHOD else f"pretrain-{method}"
    return f"{domain}/{run}/seed{seed}"


def arm_method(arm: str) -> str | None:
    """:return: the pre-training method whose model the arm fine-tunes (``None`` for SAC from scratch)"""
    if arm == SCRATCH:
        return None
    if arm in DATA_ARMS:
        return DATA_ARMS[arm].method
    return METHOD_ARMS.get(arm, SEMDICE_METHOD)


def model_name(domain: str, seed: int, method: str = SEMDICE_METHOD) -> str:
    """:return: the name of a model in the cache and in the run settings (SEMDICE's as it has always been)"""
    return f"{domain}_seed{seed}" if method == SEMDICE_METHOD else f"{domain}_{method}_seed{seed}"


def pretrained_path(folder: Path, domain: str, seed: int, method: str = SEMDICE_METHOD) -> Path:
    """:return: where the domain's model pre-trained by ``method`` with this seed is cached"""
    return folder / "pretrained" / f"{model_name(domain, seed, method)}.zip"


def pretrained_buffer_path(model_path: Path) -> Path:
    """:return: where the replay buffer of the pre-trained model saved at ``model_path`` lies: beside it"""
    return model_path.with_name(f"{model_path.stem}_replay_buffer.pkl")


def study_tasks(config: FinetuneStudyConfig) -> list[tuple[str, str]]:
    """:return: the (domain, task) pairs of the main block, in ``TASKS`` order"""
    pairs = [
        (domain, task)
        for domain in config.domains
        for task in TASKS[domain]
        if not config.tasks or task in config.tasks
    ]
    unknown = set(config.tasks or ()) - {task for _, task in pairs}
    if unknown:
        valid = ", ".join(f"{domain}: {' '.join(TASKS[domain])}" for domain in config.domains)
        raise SystemExit(f"error: unknown tasks {sorted(unknown)} for domains {config.domains}; valid tasks: {valid}")
    return pairs


def study_blocks(config: FinetuneStudyConfig) -> dict[str, dict[str, Any]]:
    """
    :return: the blocks of the grid, each its ``arms``, ``tasks`` ((domain, task) pairs) and ``seeds``: ``main``
        (``arms`` on ``tasks`` x ``seeds``) and, with ablation arms, ``ablation`` (those and ``warm``, their
        reference, on ``ablation_tasks`` x ``ablation_seeds``)
    """
    blocks = {"main": {"arms": list(config.arms), "tasks": study_tasks(config), "seeds": list(config.seeds)}}
    if config.ablation_arms:
        arms = list(dict.fromkeys([WARM, *config.ablation_arms]))
        blocks["ablation"] = {"arms": arms, "tasks": list(config.ablation_tasks), "seeds": list(config.ablation_seeds)}
    return blocks


def grid_runs(blocks: dict[str, dict[str, Any]]) -> list[tuple[str, str, str, int]]:
    """:return: every (domain, task, arm, seed) of the blocks, once each, in block order"""
    runs = (
        (domain, task, arm, seed)
        for block in blocks.values()
        for domain, task in block["tasks"]
        for seed in block["seeds"]
        for arm in block["arms"]
    )
    return list(dict.fromkeys(runs))
