"""
SEMDICE's checks for NaN and inf: in the env's observations as they arrive, in a loaded replay buffer, in the weights
before learning, in the learning rate and the optimizers' settings before each round of updates, and in every
update's batch, losses and gradients before any weight moves. Each error names the term, the network or the env, and
the step, where torch would fail later with a message that names neither, or write NaN into every weight.
"""

from __future__ import annotations

import functools
import io
import math
import operator
import pathlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from torch import nn

from sb3_semdice.common.validation import is_real

# How an error names each of the policy's networks, by attribute.
_NETWORKS = {"actor": "actor", "critic": "Q networks", "nu_net": "nu", "mu_net": "mu"}
# The optimizer settings a step reads that must lie in a range (Adam's, AdamW's), with the range in words; any other
# number among the settings must be finite.
_RANGES: dict[str, tuple[str, Callable[[float], bool]]] = {
    "betas": (" and in [0, 1)", lambda number: 0 <= number < 1),
    "eps": (" and >= 0", lambda number: number >= 0),
    "weight_decay": (" and >= 0", lambda number: number >= 0),
}
# How an error names each checked term of an update.
_TERMS = {
    "observations": "batch's observations",
    "next_observations": "batch's next observations",
    "actions": "batch's actions",
    "initial_observations": "batch's initial observations",
    "initial_state_term": "dual loss's initial-state term",
    "divergence_term": "dual loss's f-divergence term",
    "log_partition_term": "dual loss's log-sum-exp term",
    "dual_loss": "dual loss",
    "q_loss": "Q loss",
    "actor_loss": "actor loss",
    "ent_coef_loss": "entropy coefficient's loss",
    "alpha_loss": "alpha's loss",
}


def check_observation_finite(observation: Any, what: str, step: int, env_index: int | None = None) -> None:
    """
    Raise if an observation (an array or a dict of arrays) holds NaN or inf, naming the env: the
    given ``env_index``, or else the row, one per env.
    """
    arrays = observation.items() if isinstance(observation, dict) else [(None, observation)]
    for key, array in arrays:
        bad = ~np.isfinite(np.asarray(array, dtype=np.float64))
        if not bad.any():
            continue
        if env_index is None:
            env_index = int(np.argwhere(bad.reshape(bad.shape[0], -1))[0, 0]) if bad.ndim else 0
        where = f" (key {key!r})" if key is not None else ""
        raise FloatingPointError(
            f"SEMDICE: {what}{where} of env {env_index} holds NaN or inf at env step {step}: SEMDICE's k-NN density "
            "and networks need finite states. Fix the env, or wrap it (e.g. clip or replace non-finite values)."
        )


def check_transition_finite(new_obs: Any, infos: list[dict[str, Any]], step: int) -> None:
    """Raise if an env step's observations, or the terminal observations of the episodes it ended, hold NaN or inf."""
    check_observation_finite(new_obs, "an observation from the env", step)
    for env_index, info in enumerate(infos):
        if "terminal_observation" in info:
            check_observation_finite(info["terminal_observation"], "a terminal observation", step, env_index)


def check_parameters_finite(policy: nn.Module) -> None:
    """Refuse to learn from weights that are already NaN or infinite, naming the network of SEMDICE's ``policy``."""
    for attribute, name in _NETWORKS.items():
        for parameter_name, parameter in getattr(policy, attribute).named_parameters():
            if not bool(th.isfinite(parameter).all()):
                raise FloatingPointError(
                    f"SEMDICE: the {name}'s weights {parameter_name!r} hold NaN or inf before learning starts: load a "
                    "saved model that is finite, or build a new one."
                )


def check_buffer_finite(buffer: ReplayBuffer, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """Refuse a loaded replay buffer whose held observations hold NaN or inf, naming the file it came from."""
    observations = buffer.observations if isinstance(buffer.observations, dict) else {None: buffer.observations}
    for key, array in observations.items():
        held = array if buffer.full else array[: buffer.pos]
        if not np.isfinite(held).all():
            where = f" (key {key!r})" if key is not None else ""
            raise ValueError(f"{path} holds NaN or inf observations{where}: SEMDICE cannot learn from them.")


@contextmanager
def distribution_validation(enabled: bool) -> Iterator[None]:
    """Set torch.distributions' default argument validation inside the block, and restore it."""
    previous = th.distributions.Distribution._validate_args
    th.distributions.Distribution.set_default_validate_args(enabled)
    try:
        yield
    finally:
        th.distributions.Distribution.set_default_validate_args(previous)


def batch_sums(replay_data: Any, with_initial_observations: bool) -> dict[str, th.Tensor]:
    """Each array of a batch summed: NaN or inf exactly when an entry is (finite sums of sane data do not overflow)."""
    names = ["observations", "next_observations", "actions"] + (
        ["initial_observations"] if with_initial_observations else []
    )
    sums: dict[str, th.Tensor] = {}
    for name in names:
        array = getattr(replay_data, name)
        parts = [value.sum() for value in array.values()] if isinstance(array, dict) else [array.sum()]
        sums[name] = functools.reduce(operator.add, parts)
    return sums


def check_update_finite(
    checked: dict[str, th.Tensor], optimizers: dict[str, th.optim.Optimizer], update: int, env_step: int
) -> None:
    """
    Raise if one of the ``checked`` scalars (an update's batch sums, the dual's parts and the losses, by their
    names in ``_TERMS``) or one of the gradients the ``optimizers`` would step with is NaN or infinite, naming the
    first such term. One host synchronisation checks them all.

    :param update: The update's number, from 1.
    :param env_step: The env steps taken so far.
    """
    gradients = {
        name: [p.grad for group in optimizer.param_groups for p in group["params"] if p.grad is not None]
        for name, optimizer in optimizers.items()
    }
    names = [_TERMS[name] for name in checked]
    names += [f"gradient of the {name}" for name, tensors in gradients.items() for _ in tensors]
    # Each gradient's norm is NaN or inf exactly when one of its entries is; one kernel takes them all.
    norms = th._foreach_norm([tensor for tensors in gradients.values() for tensor in tensors])
    values = th.stack([*checked.values(), *norms]).detach()
    finite = th.isfinite(values)
    if bool(finite.all()):
        return
    index = int((~finite).nonzero()[0, 0])
    raise FloatingPointError(
        f"SEMDICE: the {names[index]} is {float(values[index])} at update {update} (env step {env_step}); this update "
        "changed no weight. Try a lower learning_rate, a larger alpha, a larger knn_shift or the nu/mu gradient "
        "penalties; check the observations for huge values."
    )


def check_learning_rate(schedule: Callable[[float], Any], progress_remaining: float) -> None:
    """
    Refuse a learning rate that is not a finite float >= 0, naming the schedule, the progress and the value: Adam
    would write NaN into every weight in one step, or step uphill. A rate of 0 (a schedule's end, or a warm-up's
    start) is a step that changes nothing.

    :param schedule: The learning rate's schedule (SB3's ``lr_schedule``, or the ``learning_rate`` argument).
    :param progress_remaining: The progress it is read at, from 1 to 0.
    """
    # SB3's FloatSchedule casts the value of the schedule it wraps: read that value itself, before any cast.
    inner = getattr(schedule, "value_schedule", schedule)
    value = inner(progress_remaining)
    where = f"learning_rate's schedule {inner!r} gave {value!r} at progress_remaining={progress_remaining:.6g}"
    if isinstance(value, (str, bytes, bool, np.bool_)) or not _is_number(value):
        raise TypeError(f"{where}: a learning rate must be a float; nothing was updated with it.")
    if not (math.isfinite(float(value)) and float(value) >= 0):
        raise ValueError(
            f"{where}: a learning rate must be >= 0 and finite; nothing was updated with it. Fix the schedule."
        )


def _is_number(value: Any) -> bool:
    try:
        float(value)
    except (TypeError, ValueError):
        return False
    return True


def check_optimizer_hyperparameters(settings: dict[str, Any], where: str) -> None:
    """
    Refuse optimizer settings that a step would read to write NaN or nonsense into the weights: a number (or pair of
    numbers) that is not finite, Adam's ``betas`` outside [0, 1), a negative ``eps`` or ``weight_decay``.

    :param settings: ``optimizer_kwargs``, or one of an optimizer's parameter groups.
    :param where: How the error names them.
    """
    for name, value in settings.items():
        numbers = list(value) if isinstance(value, (tuple, list)) else [value]
        if not (numbers and all(map(is_real, numbers))):
            continue  # flags (foreach, fused, ...), tensors and parameters are no numbers to check here
        requirement, in_range = _RANGES.get(name, ("", lambda number: True))
        if not all(math.isfinite(number) and in_range(number) for number in numbers):
            raise ValueError(f"{where}[{name!r}] must be finite{requirement}, got {value!r}.")


def check_optimizer_settings(
    schedule: Callable[[float], Any], progress_remaining: float, optimizers: dict[str, th.optim.Optimizer]
) -> None:
    """
    Before a round of updates: refuse the learning rate the schedule gives now, and any parameter group setting an
    optimizer step would read (see :func:`check_optimizer_hyperparameters`), naming the optimizer.

    :param optimizers: The optimizers, by what they train.
    """
    check_learning_rate(schedule, progress_remaining)
    for name, optimizer in optimizers.items():
        for group in optimizer.param_groups:
            settings = {key: value for key, value in group.items() if key not in ("params", "lr")}
            check_optimizer_hyperparameters(settings, f"the {name} optimizer's param group")
