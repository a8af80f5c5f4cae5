"""
The data hand-off: a fine-tuned SAC/TD3 model starts with the pre-training's replay data, relabelled with the
downstream task's reward (:func:`~sb3_semdice.common.relabel.relabel`), beside the actor or instead of it.

:func:`prior_replay_buffer` loads and relabels the data; :class:`PriorDataMixin` (a base of the warm-start classes)
mixes it into every batch (:class:`~sb3_semdice.common.prior_buffer.PriorDataReplayBuffer`) and runs the offline
warm-up of :class:`~sb3_semdice.finetune.settings.PriorData` before the first env step.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import Env
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.save_util import load_from_pkl
from stable_baselines3.common.type_aliases import GymEnv
from stable_baselines3.common.utils import configure_logger
from stable_baselines3.common.vec_env import VecEnv

from sb3_semdice.common.prior_buffer import PriorDataReplayBuffer
from sb3_semdice.common.relabel import RewardFn, relabel
from sb3_semdice.finetune.settings import PriorData, WarmStart

#: A pre-training's replay buffer, or the path of the file ``save_replay_buffer`` wrote.
PriorBuffer = ReplayBuffer | str | os.PathLike[str]


def load_prior_buffer(prior_buffer: PriorBuffer) -> ReplayBuffer:
    """
    :param prior_buffer: a replay buffer, or the path of one that ``model.save_replay_buffer`` pickled (the
        ``.pkl`` suffix may be left out)
    :return: the buffer
    :raises ValueError: for a path that holds no file, or no SB3 replay buffer
    """
    if isinstance(prior_buffer, ReplayBuffer):
        return prior_buffer
    if not isinstance(prior_buffer, (str, os.PathLike)):
        raise ValueError(
            f"prior_buffer must be an SB3 ReplayBuffer or the path of a pickled one, not {type(prior_buffer).__name__}."
        )
    path = Path(prior_buffer)
    if not path.exists() and path.with_suffix(".pkl").exists():
        path = path.with_suffix(".pkl")
    if not path.is_file():
        raise ValueError(
            f"No replay buffer at {path}: pass the file that the pre-trained model's save_replay_buffer wrote "
            "(beside the zip)."
        )
    buffer = load_from_pkl(path)
    if not isinstance(buffer, ReplayBuffer):
        raise ValueError(f"{path} holds a {type(buffer).__name__}, not an SB3 replay buffer.")
    return buffer


def env_task_id(env: GymEnv | str) -> str | None:
    """:return: the gymnasium id of the environment (a VecEnv's first), or ``None`` where it has none"""
    if isinstance(env, str):
        return env
    if isinstance(env, VecEnv):
        spec = env.get_attr("spec", indices=[0])[0]
    elif isinstance(env, Env):
        spec = env.spec
    else:
        spec = None
    return None if spec is None else spec.id


def prior_replay_buffer(
    prior_buffer: PriorBuffer,
    env: GymEnv | str,
    task: str | None = None,
    reward_fn: RewardFn | None = None,
    progress_bar: bool = False,
) -> ReplayBuffer:
    """
    The pre-training's data, relabelled for the downstream task.

    :param prior_buffer: the pre-training's replay buffer or its file (:func:`load_prior_buffer`)
    :param env: the downstream environment: a URLB task's id names the reward, unless ``task`` or ``reward_fn``
        does
    :param task: the URLB task whose reward relabels the data (default: ``env``'s id)
    :param reward_fn: relabel with ``reward_fn(observations, actions, next_observations)`` instead (any environment)
    :param progress_bar: show a progress bar while relabelling
    :return: a one-env SB3 ``ReplayBuffer`` of the relabelled transitions
    :raises ValueError: for both ``task`` and ``reward_fn``, or an environment without an id and neither
    """
    if task is not None and reward_fn is not None:
        raise ValueError("Pass task= or reward_fn= to relabel the prior data, not both.")
    buffer = load_prior_buffer(prior_buffer)
    if reward_fn is None and task is None:
        task = env_task_id(env)
        if task is None:
            raise ValueError(
                "The environment has no gymnasium id to relabel the prior data for: pass "
                "task='urlb/<domain>-<task>-v0' or reward_fn=(observations, actions, next_observations)."
            )
    relabelled = relabel(buffer, task=task, reward_fn=reward_fn, progress_bar=progress_bar)
    assert isinstance(relabelled, ReplayBuffer)
    return relabelled


def check_data_hand_off(
    prior_buffer: PriorBuffer | None,
    prior_data: PriorData | None,
    task: str | None,
    reward_fn: RewardFn | None,
    copy_actor: bool,
    warm_start: WarmStart | bool | None,
    expansion: bool | dict[str, Any] | None,
) -> None:
    """
    Refuse :func:`~sb3_semdice.finetune.make_finetune_model`'s data hand-off settings that say nothing without its
    data, or that cannot go together.

    :raises TypeError: for a ``copy_actor`` that is no bool
    :raises ValueError: naming the settings and the fix
    """
    if not isinstance(copy_actor, (bool, np.bool_)):
        raise TypeError(f"copy_actor must be True or False, not {copy_actor!r}.")
    if prior_buffer is None:
        given = [
            name for name, value in (("prior_data", prior_data), ("task", task), ("reward_fn", reward_fn)) if value
        ]
        if given:
            raise ValueError(f"{' and '.join(given)} say how to use prior data: pass prior_buffer=... with them.")
    elif expansion is not None and expansion is not False:
        raise ValueError("Policy expansion does not take prior data yet: drop prior_buffer or expansion.")
    if not copy_actor and (warm_start or (expansion is not None and expansion is not False)):
        raise ValueError(
            "copy_actor=False keeps the model's fresh actor, which a warm start or policy expansion would have to "
            "hold to the pre-trained one: pass warm_start=False with it."
        )


class PriorDataMixin:
    """
    The data hand-off's changes to SB3's off-policy loop: with a ``prior_buffer`` (relabelled transitions, e.g.
    :func:`prior_replay_buffer`'s), the replay buffer becomes a
    :class:`~sb3_semdice.common.prior_buffer.PriorDataReplayBuffer` holding them, and the first ``learn`` runs
    :class:`~sb3_semdice.finetune.settings.PriorData`'s ``offline_updates`` on them before its first env step.
    Without one, nothing changes.

    The prior data is not part of the zip: ``SAC.load`` rebuilds the buffer empty (its class and ``prior_fraction``
    recorded); ``save_replay_buffer`` pickles it with the model's own transitions.
    """

    replay_buffer: Any
    batch_size: int
    verbose: int
    _logger: Any

    def __init__(
        self,
        *args: Any,
        prior_buffer: ReplayBuffer | None = None,
        prior_data: PriorData | None = None,
        **kwargs: Any,
    ) -> None:
        if prior_data is not None and not isinstance(prior_data, PriorData):
            raise TypeError(f"prior_data must be a PriorData or None, not {type(prior_data).__name__}.")
        if prior_buffer is None and prior_data is not None:
            raise ValueError("PriorData says how to use prior data: pass prior_buffer=... with it.")
        self.prior_data = prior_data if prior_data is not None or prior_buffer is None else PriorData()
        self._prior_buffer = prior_buffer
        self._offline_pending = prior_buffer is not None
        if self.prior_data is not None:
            if kwargs.get("replay_buffer_class") not in (None, PriorDataReplayBuffer):
                raise ValueError(
                    "The data hand-off brings its own replay buffer (PriorDataReplayBuffer): drop replay_buffer_class."
                )
            kwargs["replay_buffer_class"] = PriorDataReplayBuffer
            kwargs["replay_buffer_kwargs"] = {
                **(kwargs.get("replay_buffer_kwargs") or {}),
                "prior_fraction": self.prior_data.prior_fraction,
            }
        super().__init__(*args, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        return [*super()._excluded_save_params(), "prior_data", "_prior_buffer", "_offline_pending"]  # type: ignore[misc]

    def _setup_model(self) -> None:
        super()._setup_model()  # type: ignore[misc]
        if self._prior_buffer is not None:
            self.replay_buffer.set_prior(self._prior_buffer)
            # The replay buffer holds it now; the model keeps no second reference to pickle or free.
            self._prior_buffer = None

    def _setup_learn(self, total_timesteps: int, *args: Any, **kwargs: Any) -> tuple[int, BaseCallback]:
        result = super()._setup_learn(total_timesteps, *args, **kwargs)  # type: ignore[misc]
        if self._offline_pending:
            self._offline_pending = False
            assert self.prior_data is not None
            if self.prior_data.offline_updates:
                self.train_offline(self.prior_data.offline_updates)
        return result

    def train_offline(self, gradient_steps: int) -> None:
        """
        Update the model on the prior data alone, without an env step: the offline warm-up, or (called on its own)
        an offline-only run.

        :param gradient_steps: the updates, each on a batch of ``batch_size`` prior transitions
        :raises ValueError: for a model without prior data, or a negative number of updates
        """
        if not isinstance(self.replay_buffer, PriorDataReplayBuffer) or self.replay_buffer.prior_size() == 0:
            raise ValueError("The model holds no prior data: build it with make_finetune_model(..., prior_buffer=...).")
        if gradient_steps < 0:
            raise ValueError(f"gradient_steps must be >= 0, not {gradient_steps}.")
        if getattr(self, "_logger", None) is None:
            # learn() has not configured one yet; it replaces this one when it does.
            self._logger = configure_logger(self.verbose)
        # Only prior data, whatever the model has collected so far.
        self.replay_buffer.prior_only = True
        try:
            self.train(gradient_steps, self.batch_size)  # type: ignore[attr-defined]
        finally:
            self.replay_buffer.prior_only = False


def add_prior_data_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Add the data hand-off's flags to ``parser`` (both command lines share them); :func:`prior_data_from_args` reads
    them back.
    """
    group = parser.add_argument_group("hand-off: the pre-training's data (see sb3_semdice.finetune.PriorData)")
    group.add_argument(
        "--prior-buffer", metavar="PKL",
        help="the pre-training's replay buffer (save_replay_buffer's file), relabelled for --env's task and mixed into "
        "every batch; it must have kept its physics states (store_physics_states=True)",
    )  # fmt: skip
    group.add_argument(
        "--prior-fraction", metavar="F", default="0.5",
        help="the share of each batch from the prior data, or 'pool' for one pool of both (default 0.5)",
    )  # fmt: skip
    group.add_argument(
        "--offline-updates", type=int, default=0, metavar="N", help="updates on the prior data alone first"
    )
    group.add_argument("--fresh-actor", action="store_true", help="keep SAC's own fresh actor (with --no-warm-start)")


def prior_data_from_args(args: argparse.Namespace) -> tuple[str | None, PriorData | None, bool]:
    """
    :param args: parsed with :func:`add_prior_data_arguments`' flags
    :return: the prior buffer's path (``None``: no data hand-off), its :class:`PriorData`, and whether the actor is
        copied
    :raises ValueError: for the data flags without ``--prior-buffer``, or bad values
    """
    if args.prior_buffer is None:
        given = {"--prior-fraction": args.prior_fraction != "0.5", "--offline-updates": args.offline_updates != 0}
        flags = [flag for flag, set_ in given.items() if set_]
        if flags:
            raise ValueError(f"{', '.join(flags)} say how to use prior data: add --prior-buffer PKL.")
        return None, None, not args.fresh_actor
    try:
        fraction = None if args.prior_fraction == "pool" else float(args.prior_fraction)
    except ValueError:
        raise ValueError(f"--prior-fraction takes a number in [0, 1] or 'pool', not {args.prior_fraction!r}.") from None
    return (
        args.prior_buffer,
        PriorData(prior_fraction=fraction, offline_updates=args.offline_updates),
        not args.fresh_actor,
    )
