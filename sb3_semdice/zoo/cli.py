"""``semdice-zoo {train,enjoy,record_video}``: rl_zoo3's own scripts, with SEMDICE and the URLB ids registered."""

from __future__ import annotations

import argparse
import functools
import os
import runpy
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, NoReturn

import mujoco
import rl_zoo3.enjoy
import rl_zoo3.train
from rl_zoo3.utils import ALGOS

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice.finetune.cli import (
    HYPERPARAMS_FLAG,
    SettingsAction,
    add_prior_data_arguments,
    add_warm_start_arguments,
    prior_data_from_args,
    warm_start_flags,
    warm_start_from_args,
)
from sb3_semdice.finetune.errors import module_file, one_line_mistakes
from sb3_semdice.finetune.hyperparams import (
    ZOO_KEYS,
    check_algorithm_settings,
    check_entry,
    check_n_timesteps,
    entry_key,
    read_entries,
    shipped_conf_file,
    shipped_file,
)
from sb3_semdice.semdice import SEMDICE
from sb3_semdice.zoo.exp_manager import SEMDICEExperimentManager
from sb3_semdice.zoo.registration import ALGO, register

PROG = "semdice-zoo"
USAGE = f"""usage: {PROG} {{train,enjoy,record_video}} [rl_zoo3 arguments]

rl_zoo3's scripts with SEMDICE registered (--algo semdice) and the URLB ids (urlb/<domain>-<task>-v0).
Each takes rl_zoo3's own arguments: `{PROG} train --help` lists them.

  train         rl_zoo3.train; without -conf it reads sb3-semdice's hyperparams/<algo>.yml
                (for other algorithms, when that file lacks the environment: rl_zoo3's own).
                SEMDICE is evaluated (--eval-freq) and tuned (-optimize) by state entropy, not reward.
                Extra flags: --pretrained PATH (a SEMDICE zip: initialise the SAC/TD3/DDPG actor from it)
                             --copy-critic     (with --pretrained: also the Q networks' hidden layers)
                             --no-warm-start   (with --pretrained: the plain hand-off; see --help for the rest)
                             --expansion       (with --pretrained: SAC's policy expansion instead of the warm start)
  enjoy         rl_zoo3.enjoy
  record_video  rl_zoo3.record_video (headless: MUJOCO_GL=egl for the URLB ids)
"""
# The rl_zoo3 scripts that the commands run, whose raise and assert statements check the user's arguments (such as
# a missing log folder): what they refuse is printed as one line, as sb3-semdice's own checks are.
RL_ZOO_SCRIPTS = ("rl_zoo3.train", "rl_zoo3.enjoy", "rl_zoo3.record_video", "rl_zoo3.exp_manager", "rl_zoo3.utils")

TRAIN_FLAGS_HELP = """sb3-semdice's flags (then rl_zoo3's):
  --pretrained PATH  zip of a pre-trained SEMDICE model: the SAC/TD3/DDPG model is initialised from it
  --copy-critic      with --pretrained, also copy the hidden layers of SEMDICE's Q networks
  --no-warm-start    with --pretrained, the plain hand-off; the warm start's flags (--critic-warmup-steps,
                     --anchor, --trial-starts, ...) are those of `python -m sb3_semdice.finetune --help`
  --expansion        with --pretrained and --algo sac, policy expansion instead of the warm start: the critic
                     chooses between the frozen pre-trained actor and a fresh one; load the zip with ExpansionSAC.load
"""


def default_conf_file(algo: str, env_id: str) -> str | None:
    """
    The ``-conf`` file for a run that passed none.

    :param algo: ``--algo``
    :param env_id: ``--env``
    :return: sb3-semdice's ``<algo>.yml`` if it has settings for ``env_id`` (always for SEMDICE, which rl_zoo3
        has no file for), else ``None`` (rl_zoo3's own file)
    :raises SystemExit: for SEMDICE when the file is missing
    """
    if algo == ALGO:
        path = shipped_file(ALGO)
        if not path.is_file():
            raise SystemExit(
                f"error: sb3-semdice's hyperparams/{ALGO}.yml is not installed with this package: pass -conf FILE."
            )
        return str(path)
    shipped = shipped_conf_file(algo, env_id)
    return None if shipped is None else str(shipped)


def with_default_conf(argv: Sequence[str]) -> list[str]:
    """
    :param argv: rl_zoo3 train arguments
    :return: the same, with ``-conf`` of :func:`default_conf_file` first when neither ``-conf`` nor ``--conf-file``
        is given
    """
    if any(arg.startswith(("-conf", "--conf")) for arg in argv):
        return list(argv)
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    # rl_zoo3's defaults.
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    known, _ = parser.parse_known_args(argv)
    conf = default_conf_file(known.algo, known.env)
    return list(argv) if conf is None else ["-conf", conf, *argv]


class _CheckingParser(argparse.ArgumentParser):
    """A parser of some of rl_zoo3's flags, whose errors are a user's mistake (one line), not argparse's exit."""

    def error(self, message: str) -> NoReturn:
        raise ValueError(message)


def check_zoo_flags(argv: Sequence[str]) -> None:
    """
    Refuse, before rl_zoo3 runs, the values of its train flags that it would take silently or fail on with a
    traceback: ``-n`` <= 0 (rl_zoo3 then trains the file's budget), ``--eval-episodes`` <= 0, ``KEY:VALUE`` settings
    it cannot read or that are no argument of the algorithm, a missing or malformed yml ``-conf`` file.

    :param argv: rl_zoo3 train arguments, with the ``-conf`` file
    :raises ValueError: naming the flag and what it takes
    """
    parser = _CheckingParser(add_help=False, allow_abbrev=False)
    parser.add_argument("-n", "--n-timesteps", type=int)
    parser.add_argument("--eval-episodes", type=int)
    parser.add_argument("--algo", default="ppo")
    parser.add_argument("--env", default="CartPole-v1")
    parser.add_argument("-conf", "--conf-file")
    for flags in (("-params", "--hyperparams"), ("--env-kwargs",), ("--eval-env-kwargs",)):
        parser.add_argument(*flags, nargs="+", action=SettingsAction, default={})
    known, _ = parser.parse_known_args(argv)
    if known.n_timesteps is not None and known.n_timesteps < 1:
        raise ValueError(
            f"-n/--n-timesteps must be >= 1, got {known.n_timesteps}: leave it out to train for the hyperparameter "
            "file's n_timesteps."
        )
    if known.eval_episodes is not None and known.eval_episodes < 1:
        raise ValueError(f"--eval-episodes must be >= 1, got {known.eval_episodes}.")
    if "n_timesteps" in known.hyperparams:
        check_n_timesteps(known.hyperparams["n_timesteps"], HYPERPARAMS_FLAG)
    if known.algo in ALGOS:
        settings = {key: value for key, value in known.hyperparams.items() if key not in ZOO_KEYS}
        check_algorithm_settings(ALGOS[known.algo], settings, settings, HYPERPARAMS_FLAG)
    if known.conf_file is not None and known.conf_file.endswith((".yml", ".yaml")):
        _check_conf_file(Path(known.conf_file), known.env)


def _check_conf_file(path: Path, env_id: str) -> None:
    """Refuse a missing yml file, and the entry that applies to ``env_id`` when it is malformed."""
    if not path.is_file():
        raise ValueError(f"-conf {path}: no such file; pass an rl_zoo3-format yml file.")
    entries = read_entries(path)
    key = entry_key(entries, env_id.split(":")[-1])
    if key is not None:
        check_entry(entries, key, path)


@contextmanager
def _patched(owner: Any, name: str, value: Any) -> Iterator[None]:
    original = getattr(owner, name)
    setattr(owner, name, value)
    try:
        yield
    finally:
        setattr(owner, name, original)


@contextmanager
def _script_argv(command: str, argv: Sequence[str]) -> Iterator[None]:
    """rl_zoo3's scripts parse ``sys.argv``; its first entry names the program in their messages."""
    with _patched(sys, "argv", [f"{PROG} {command}", *argv]):
        yield


class _PlaybackSEMDICE(SEMDICE):
    """
    SEMDICE as ``enjoy`` / ``record_video`` load it: with a one-transition replay buffer, which rl_zoo3
    gives only to the off-policy algorithms it lists itself (otherwise loading allocates the full buffer).
    """

    @classmethod
    def load(cls, path: Any, *args: Any, **kwargs: Any) -> SEMDICE:  # type: ignore[override]
        kwargs.setdefault("buffer_size", 1)
        return SEMDICE.load(path, *args, **kwargs)


@contextmanager
def _rendering_advice() -> Iterator[None]:
    """Turn MuJoCo's failure to find an OpenGL backend into advice on ``MUJOCO_GL``."""
    try:
        yield
    except (RuntimeError, mujoco.FatalError) as error:
        if "OpenGL" not in str(error):
            raise
        backend = os.environ.get("MUJOCO_GL", "unset")
        raise ValueError(
            f"Rendering needs an OpenGL backend, and MUJOCO_GL={backend} gives none ({error}). "
            "Set MUJOCO_GL=egl (headless, with a GPU driver) or MUJOCO_GL=osmesa (software); "
            "enjoy also takes --no-render."
        ) from None


@contextmanager
def _playback() -> Iterator[None]:
    """rl_zoo3's algorithm table with :class:`_PlaybackSEMDICE` as SEMDICE."""
    original = ALGOS[ALGO]
    ALGOS[ALGO] = _PlaybackSEMDICE
    try:
        yield
    finally:
        ALGOS[ALGO] = original


def train(argv: Sequence[str]) -> None:
    """
    ``rl_zoo3.train.train`` with :class:`SEMDICEExperimentManager`, sb3-semdice's hyperparameters by default,
    and the ``--pretrained`` / ``--copy-critic`` / warm-start / ``--expansion`` flags.

    :param argv: the arguments after ``train``
    """
    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--pretrained", default=None)
    parser.add_argument("--copy-critic", action="store_true")
    add_warm_start_arguments(parser)
    add_prior_data_arguments(parser)
    ours, rest = parser.parse_known_args(argv)
    prior_buffer, prior_data, copy_actor = prior_data_from_args(ours)
    if ours.pretrained is None:
        if prior_buffer is not None:
            raise ValueError("--prior-buffer hands on a pre-training's data: add the model with --pretrained PATH.")
        if ours.copy_critic:
            raise ValueError("--copy-critic needs --pretrained PATH.")
        if ours.expansion:
            raise ValueError("--expansion needs --pretrained PATH.")
        if ours.no_warm_start or warm_start_flags(ours):
            raise ValueError("the warm-start flags need --pretrained PATH.")
    warm_start = warm_start_from_args(ours)
    if "-h" in rest or "--help" in rest:
        print(TRAIN_FLAGS_HELP)
    else:
        rest = with_default_conf(rest)
        check_zoo_flags(rest)
    # Training never renders; dm-control reads MUJOCO_GL when the first URLB environment is made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    manager = functools.partial(
        SEMDICEExperimentManager, pretrained=ours.pretrained, copy_critic=ours.copy_critic, warm_start=warm_start,
        expansion=ours.expansion, prior_buffer=prior_buffer, prior_data=prior_data, copy_actor=copy_actor,
    )  # fmt: skip
    with _patched(rl_zoo3.train, "ExperimentManager", manager), _script_argv("train", rest):
        rl_zoo3.train.train()


def enjoy(argv: Sequence[str]) -> None:
    """
    ``rl_zoo3.enjoy.enjoy``.

    :param argv: the arguments after ``enjoy``
    """
    if "--no-render" in argv:
        os.environ.setdefault("MUJOCO_GL", "disable")
    elif sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        # Else GLFW aborts the process from C, past any Python error handling.
        raise ValueError(
            "enjoy renders in a window, and this machine has no display (DISPLAY is unset): pass --no-render, "
            "or save a video with record_video and MUJOCO_GL=egl."
        )
    with _playback(), _script_argv("enjoy", argv), _rendering_advice():
        rl_zoo3.enjoy.enjoy()


def record_video(argv: Sequence[str]) -> None:
    """
    ``rl_zoo3.record_video``, a script without a function to call: run as ``__main__``.

    :param argv: the arguments after ``record_video``
    """
    with _playback(), _script_argv("record_video", argv), _rendering_advice():
        runpy.run_module("rl_zoo3.record_video", run_name="__main__")


COMMANDS: dict[str, Callable[[Sequence[str]], None]] = {"train": train, "enjoy": enjoy, "record_video": record_video}


def main(argv: Sequence[str] | None = None) -> None:
    """
    Entry point of ``semdice-zoo`` and ``python -m sb3_semdice.zoo``.

    :param argv: the command line after the program name (default ``sys.argv[1:]``)
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print(USAGE, file=sys.stderr)
        raise SystemExit(2)
    if argv[0] in ("-h", "--help"):
        print(USAGE)
        return
    command, rest = argv[0], argv[1:]
    if command not in COMMANDS:
        raise SystemExit(f"{USAGE}\nerror: unknown command {command!r}; choose one of {', '.join(COMMANDS)}.")
    register()
    # A user's mistake ends in one line, anything else with its traceback.
    with one_line_mistakes(f"{PROG} {command}: ", [module_file(name) for name in RL_ZOO_SCRIPTS]):
        COMMANDS[command](rest)
