"""
``python -m sb3_semdice.finetune``: fine-tune SAC/TD3/DDPG on a downstream task from a pre-trained SEMDICE model
(or an APT or CIC one), with the settings of sb3-semdice's hyperparameter files, and the hand-off's flags (the warm
start's and ``--expansion``, which ``semdice-zoo train`` takes too).

Usage::

    python -m sb3_semdice.finetune --pretrained semdice_walker.zip --algo sac --env urlb/walker-walk-v0 -n 100000
"""

from __future__ import annotations

import argparse
import importlib
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import torch
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecEnv

from sb3_semdice.common.files import atomic_path
from sb3_semdice.finetune.errors import one_line_mistakes
from sb3_semdice.finetune.handoff import describe_setting, make_finetune_model
from sb3_semdice.finetune.hyperparams import (
    ARCHITECTURE_KEYS,
    algorithm_kwargs,
    check_algorithm_settings,
    check_n_timesteps,
    parse_settings,
    read_hyperparams,
)
from sb3_semdice.finetune.pretrained import ALGOS, load_pretrained
from sb3_semdice.finetune.prior_data import add_prior_data_arguments, prior_data_from_args
from sb3_semdice.finetune.settings import ANCHORS, WarmStart

# What the CLI prints of the model it built: every setting a fine-tuning run depends on, when the algorithm has it.
_PRINTED_SETTINGS = (
    "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq", "gradient_steps",
    "ent_coef", "target_entropy", "target_update_interval", "action_noise", "policy_delay", "target_policy_noise",
    "target_noise_clip",
)  # fmt: skip
# The evaluation env's seed is --seed plus this; both must be numpy seeds, in [0, 2**32).
EVAL_SEED_OFFSET = 1000
HYPERPARAMS_FLAG = "-params/--hyperparams"
# The hand-offs other than the warm start, by their flag's dest: what each does to the warm start.
_HAND_OFFS = {"no_warm_start": "turns the warm start off", "expansion": "replaces the warm start"}
# The warm start's element flags, by their dest: a WarmStart field, or "no_" and a field that the flag switches off.
_ELEMENT_DESTS = (
    "no_policy_warmup", "critic_warmup_steps", "no_match_exploration", "initial_ent_coef", "anchor", "anchor_weight",
    "q_filter", "anchor_steps", "actor_lr_ramp_steps", "trial_starts", "trial_steps",
)  # fmt: skip
# How the CLIs name policy expansion when they print the model they built.
EXPANSION_HAND_OFF = "policy expansion (the critic chooses between the pre-trained actor and a fresh one)"


class SettingsAction(argparse.Action):
    """rl_zoo3's ``KEY:VALUE`` settings (:func:`~sb3_semdice.finetune.hyperparams.parse_settings`), as a dict."""

    def __call__(
        self,
        parser: argparse.ArgumentParser,
        namespace: argparse.Namespace,
        values: Any,
        option_string: str | None = None,
    ) -> None:
        flag = "/".join(self.option_strings)
        setattr(namespace, self.dest, parse_settings(values, flag))


def add_warm_start_arguments(parser: argparse.ArgumentParser) -> None:
    """
    Add the hand-off's flags to ``parser``: the warm start's (:class:`WarmStart`'s fields; unset ones keep its
    defaults), and the two hand-offs that replace it, ``--no-warm-start`` and ``--expansion``.
    """
    group = parser.add_argument_group("hand-off: the warm start (see sb3_semdice.finetune.WarmStart) or another")
    group.add_argument(
        "--no-warm-start", action="store_true", help="the plain hand-off: SB3's uniform warm-up and settings"
    )
    group.add_argument(
        "--expansion",
        action="store_true",
        help="policy expansion instead of the warm start (SAC): the critic chooses between the frozen pre-trained "
        "actor and a fresh one in every state (sb3_semdice.finetune.expansion)",
    )
    group.add_argument("--no-policy-warmup", action="store_true", help="SB3's uniform random warm-up actions")
    group.add_argument("--critic-warmup-steps", type=int, help="first gradient steps that update the critic only")
    group.add_argument("--no-match-exploration", action="store_true", help="SB3's target entropy / action noise")
    group.add_argument("--initial-ent-coef", type=float, help="SAC's entropy coefficient when the updates start")
    group.add_argument(
        "--anchor", choices=[*ANCHORS, "none"], help="penalty for moving away from the pre-trained actor"
    )
    group.add_argument("--anchor-weight", type=float, help="the anchor's weight at the first actor update")
    group.add_argument(
        "--q-filter",
        action="store_true",
        help="apply the anchor only where the critic values the pre-trained actor's action above the actor's own",
    )
    group.add_argument("--anchor-steps", type=int, help="actor updates over which the anchor's weight decays to 0")
    group.add_argument("--actor-lr-ramp-steps", type=int, help="actor updates over which its learning rate ramps up")
    group.add_argument(
        "--trial-starts",
        type=int,
        metavar="N",
        help="before any update, the pre-trained and a fresh actor each act from N start states, and the task's "
        "returns decide which one stays",
    )
    group.add_argument("--trial-steps", type=int, metavar="N", help="env steps of each try of the trial")


def warm_start_flags(args: argparse.Namespace) -> list[str]:
    """
    :param args: parsed with :func:`add_warm_start_arguments`' flags
    :return: the warm start's element flags that ``args`` set (not ``--no-warm-start``, ``--expansion``)
    """
    return [_flag(dest) for dest in _given_elements(args)]


def warm_start_from_args(args: argparse.Namespace) -> WarmStart | None:
    """
    :param args: parsed with :func:`add_warm_start_arguments`' flags
    :return: the warm start they ask for, or ``None`` with ``--no-warm-start`` or ``--expansion``
    :raises ValueError: for element flags beside ``--no-warm-start`` or ``--expansion``, both of these, or bad values
    """
    elements = _given_elements(args)
    hand_offs = [dest for dest in _HAND_OFFS if getattr(args, dest)]
    if len(hand_offs) > 1:
        raise ValueError("--no-warm-start and --expansion are two different hand-offs: pass one of them.")
    if hand_offs:
        (hand_off,) = hand_offs
        if elements:
            flags = ", ".join(_flag(dest) for dest in elements)
            raise ValueError(f"{_flag(hand_off)} {_HAND_OFFS[hand_off]}: drop {flags}, or {_flag(hand_off)}.")
        return None
    fields: dict[str, Any] = {}
    for dest in elements:
        if dest.startswith("no_"):
            fields[dest.removeprefix("no_")] = False
        else:
            value = getattr(args, dest)
            fields[dest] = None if dest == "anchor" and value == "none" else value
    if fields.get("q_filter") and fields.get("anchor", WarmStart.anchor) is None:
        raise ValueError(
            "--q-filter decides where the anchor applies, and this hand-off has none: add --anchor mean, or drop "
            "--q-filter."
        )
    return WarmStart(**fields)


def expansion_problems(algo: str, copy_critic: bool) -> list[str]:
    """
    :param algo: ``--algo``
    :param copy_critic: ``--copy-critic``
    :return: what keeps ``--expansion`` from running beside these flags, naming each flag (none: it runs)
    """
    problems = []
    if algo != "sac":
        problems.append(f"--expansion is built on SAC, not --algo {algo}: pass --algo sac.")
    if copy_critic:
        problems.append("--expansion trains its own critic: drop --copy-critic.")
    return problems


def _given_elements(args: argparse.Namespace) -> list[str]:
    """:return: the dests of the element flags that ``args`` set (a switch's ``False`` and a value's ``None``: unset)"""
    return [dest for dest in _ELEMENT_DESTS if getattr(args, dest) is not None and getattr(args, dest) is not False]


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """:return: the command line's arguments"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_semdice.finetune",
        description="Fine-tune SAC/TD3 on a downstream task from a pre-trained SEMDICE (or APT, CIC) model. "
        "The algorithm's "
        "settings come from sb3-semdice's hyperparams/<algo>.yml (or -conf), then --hyperparams; the architecture "
        "from the pre-trained model.",
    )
    parser.add_argument(
        "--pretrained",
        required=True,
        help="zip of the pre-trained model that SEMDICE.save wrote, or APT's or CIC's (CIC's actor fine-tunes with "
        "the skill 0.5 in every dimension)",
    )
    parser.add_argument("--algo", default="sac", choices=sorted(ALGOS), help="algorithm to fine-tune with")
    parser.add_argument(
        "--env",
        required=True,
        help="gymnasium id, e.g. urlb/walker-walk-v0; prefix a module to import, e.g. shimmy:dm_control/walker-walk-v0",
    )
    parser.add_argument(
        "-n", "--n-timesteps", type=int, help="fine-tuning env steps (default: the file's, else 100000)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--copy-critic", action="store_true", help="also initialise the Q networks' hidden layers")
    parser.add_argument(
        "-conf", "--conf-file", help="rl_zoo3-format yml file (default: sb3-semdice's hyperparams/<algo>.yml)"
    )
    parser.add_argument(
        "-params", "--hyperparams", nargs="+", action=SettingsAction, default={}, metavar="KEY:VALUE",
        help="override the file's settings, rl_zoo3's syntax: learning_rate:1e-4 batch_size:256",
    )  # fmt: skip
    parser.add_argument(
        "-f", "--log-folder", help="folder for the evaluations and the final model (default: under logs/finetune)"
    )
    parser.add_argument(
        "--eval-freq", type=int, default=10_000, help="evaluate every N env steps (the final evaluation always runs)"
    )
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument(
        "--action-noise", type=float, help="std of the Gaussian exploration noise (default: the file's; TD3/DDPG: 0.1)"
    )
    parser.add_argument("--device", default="auto", help="torch device")
    parser.add_argument(
        "--num-threads",
        type=int,
        help="torch's CPU threads (default: torch's, one per core); 1 is fastest for these small networks on a small "
        "or busy CPU",
    )
    add_warm_start_arguments(parser)
    add_prior_data_arguments(parser)
    return parser.parse_args(argv)


def check_args(args: argparse.Namespace) -> None:
    """
    Refuse the flags that no run can take, before anything runs.

    :param args: the parsed command line
    :raises ValueError: naming the flag and what it takes
    """
    counts = {
        "-n/--n-timesteps": args.n_timesteps,
        "--eval-freq": args.eval_freq,
        "--eval-episodes": args.eval_episodes,
        "--num-threads": args.num_threads,
    }
    for flag, value in counts.items():
        if value is not None and value < 1:
            raise ValueError(f"{flag} must be >= 1, got {value}.")
    if not 0 <= args.seed < 2**32 - EVAL_SEED_OFFSET:
        raise ValueError(
            f"--seed must be in [0, 2**32 - {EVAL_SEED_OFFSET}) (the evaluation env's is --seed + {EVAL_SEED_OFFSET}), "
            f"got {args.seed}."
        )
    if args.action_noise is not None and not 0 <= args.action_noise < math.inf:
        raise ValueError(f"--action-noise must be a finite std >= 0, got {args.action_noise}.")
    problems = expansion_problems(args.algo, args.copy_critic) if args.expansion else []
    if problems:
        raise ValueError(" ".join(problems))
    check_env_id(args.env)


def check_env_id(env_id: str) -> None:
    """
    :param env_id: ``--env``, as ``gymnasium.make`` reads it: an optional module to import and ``:``, then the id
    :raises ValueError: naming the flag, when gymnasium has no such environment, or when it has no time limit (the
        evaluations would wait for an episode that may never end)
    """
    module, _, gym_id = env_id.rpartition(":")
    try:
        if module:
            importlib.import_module(module)
        spec = gym.spec(gym_id)
    except (ModuleNotFoundError, gym.error.Error) as error:
        raise ValueError(f"--env {env_id}: {error}") from None
    if spec.max_episode_steps is None:
        raise ValueError(
            f"--env {env_id} has no time limit, so an evaluation episode might never end: register it with "
            "max_episode_steps=..."
        )


def _build(args: argparse.Namespace) -> tuple[SAC | TD3, VecEnv, int]:
    """:return: the model (settings printed), the evaluation env and the number of fine-tuning steps"""
    warm_start = warm_start_from_args(args)
    prior_buffer, prior_data, copy_actor = prior_data_from_args(args)
    pretrained = load_pretrained(args.pretrained)
    hyperparams, source = read_hyperparams(args.algo, args.env, args.conf_file)
    hyperparams.update(args.hyperparams)
    if args.action_noise is not None:
        hyperparams.update(noise_type=hyperparams.get("noise_type", "normal"), noise_std=args.action_noise)
    elif issubclass(ALGOS[args.algo], TD3) and "noise_type" not in hyperparams:
        # SB3's TD3 explores only through its action noise, which is off by default.
        hyperparams.update(noise_type="normal", noise_std=0.1)
    timesteps_source = HYPERPARAMS_FLAG if "n_timesteps" in args.hyperparams else source
    file_timesteps = check_n_timesteps(hyperparams.pop("n_timesteps", 100_000), timesteps_source)
    n_timesteps = file_timesteps if args.n_timesteps is None else args.n_timesteps
    env = make_vec_env(args.env, seed=args.seed)
    eval_env = make_vec_env(args.env, seed=args.seed + EVAL_SEED_OFFSET)
    kwargs = algorithm_kwargs(hyperparams, env.action_space)
    check_algorithm_settings(ALGOS[args.algo], kwargs, args.hyperparams, source)
    model = make_finetune_model(
        args.algo, env, pretrained, copy_critic=args.copy_critic, warm_start=warm_start,
        expansion=args.expansion, prior_buffer=prior_buffer, prior_data=prior_data, copy_actor=copy_actor,
        seed=args.seed, device=args.device, **kwargs,
    )  # fmt: skip
    ignored = [key for key in ARCHITECTURE_KEYS if key in hyperparams]
    print(
        f"Fine-tuning {args.algo.upper()} on {args.env} for {n_timesteps} steps from {args.pretrained}, "
        f"seed {args.seed}"
    )
    print(f"  settings ({source}{', then --hyperparams' if args.hyperparams else ''}; the rest SB3's defaults):")
    print("    " + ", ".join(f"{name}={_setting(model, name)}" for name in _PRINTED_SETTINGS if hasattr(model, name)))
    architecture = {key: model.policy_kwargs[key] for key in ("net_arch", "activation_fn")}
    note = f"; the file's {', '.join(ignored)} ignored" if ignored else ""
    print(f"  architecture (the pre-trained model's{note}): {_describe_kwargs(architecture)}")
    if args.expansion:
        print(f"  hand-off: {EXPANSION_HAND_OFF}")
    else:
        print(f"  warm start: {warm_start if warm_start is not None else 'off (plain hand-off)'}")
    if prior_buffer is not None:
        actor = "the pre-trained actor" if copy_actor else "a fresh actor"
        print(f"  data: {prior_buffer} relabelled for {args.env}, {prior_data}, with {actor}")
    return model, eval_env, n_timesteps


def _setting(model: SAC | TD3, name: str) -> str:
    value = getattr(model, name)
    if name == "train_freq":
        return f"{value.frequency} {value.unit.value}"
    return repr(value)


def _describe_kwargs(kwargs: dict[str, Any]) -> str:
    return ", ".join(f"{key}={describe_setting(value)}" for key, value in kwargs.items())


def warn_if_no_update(n_timesteps: int, learning_starts: int) -> None:
    """
    Warn when the run ends before the model's first update (SB3 updates once ``learning_starts`` steps are past),
    which leaves it as the hand-off made it.

    :param n_timesteps: the run's fine-tuning env steps
    :param learning_starts: the model's ``learning_starts``
    """
    if n_timesteps <= learning_starts:
        warnings.warn(
            f"-n/--n-timesteps {n_timesteps} ends before any update: updates start after "
            f"learning_starts={learning_starts} steps, so the model stays as the hand-off made it. Raise "
            f"-n/--n-timesteps above {learning_starts}, or lower learning_starts with {HYPERPARAMS_FLAG} "
            "learning_starts:N.",
            UserWarning,
            stacklevel=2,
        )


def main(argv: Sequence[str] | None = None) -> None:
    """
    Command-line entry point; see ``python -m sb3_semdice.finetune --help``. A user's mistake (a flag, a file,
    a setting) ends it with one line (:func:`~sb3_semdice.finetune.errors.one_line_mistakes`), anything else with
    its traceback.
    """
    with one_line_mistakes(""):
        _run(parse_args(argv))


def _run(args: argparse.Namespace) -> None:
    """Check the flags, build the model, fine-tune, save and evaluate it."""
    check_args(args)
    # Nothing here renders; dm-control reads MUJOCO_GL when an environment is first made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    if args.num_threads is not None:
        torch.set_num_threads(args.num_threads)
    model, eval_env, n_timesteps = _build(args)
    warn_if_no_update(n_timesteps, model.learning_starts)
    env_name = args.env.replace("/", "_").replace(":", "_")
    log_folder = Path(args.log_folder or f"logs/finetune/{args.algo}_{env_name}_seed{args.seed}")
    model.set_logger(configure(str(log_folder), ["csv"]))
    eval_callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(log_folder), verbose=1
    )
    model.learn(n_timesteps, callback=eval_callback, progress_bar=True)
    # The plain hand-off's model is SB3's own class, which writes its zip in place.
    with atomic_path(log_folder / "final_model.zip", suffix=".zip") as temporary:
        model.save(temporary)

    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    print(f"Saved the fine-tuned {args.algo.upper()} model to {log_folder / 'final_model.zip'}")
    print(f"Final evaluation over {args.eval_episodes} episodes: return {mean_return:.2f} +/- {std_return:.2f}")
