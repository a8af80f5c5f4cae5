"""
``python -m sb3_semdice.finetune``: fine-tune SAC/TD3/DDPG on a downstream task from a pre-trained SEMDICE model,
with the settings of sb3-semdice's hyperparameter files, and the warm start's flags (which ``semdice-zoo train``
takes too).

Usage::

    python -m sb3_semdice.finetune --pretrained semdice_walker.zip --algo sac --env urlb/walker-walk-v0 -n 100000
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
from rl_zoo3.utils import StoreDict
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecEnv

from sb3_semdice.finetune.handoff import describe_setting, make_finetune_model
from sb3_semdice.finetune.hyperparams import ARCHITECTURE_KEYS, algorithm_kwargs, read_hyperparams
from sb3_semdice.finetune.pretrained import ALGOS, load_semdice
from sb3_semdice.finetune.warm_start import ANCHORS, WarmStart

# What the CLI prints of the model it built: every setting a fine-tuning run depends on, when the algorithm has it.
_PRINTED_SETTINGS = (
    "learning_rate", "buffer_size", "learning_starts", "batch_size", "tau", "gamma", "train_freq", "gradient_steps",
    "ent_coef", "target_entropy", "target_update_interval", "action_noise", "policy_delay", "target_policy_noise",
    "target_noise_clip",
)  # fmt: skip


def add_warm_start_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the warm start's flags (:class:`WarmStart`'s fields; unset ones keep its defaults) to ``parser``."""
    group = parser.add_argument_group("warm start (see sb3_semdice.finetune.WarmStart)")
    group.add_argument(
        "--no-warm-start", action="store_true", help="the plain hand-off: SB3's uniform warm-up and settings"
    )
    group.add_argument("--no-policy-warmup", action="store_true", help="SB3's uniform random warm-up actions")
    group.add_argument("--critic-warmup-steps", type=int, help="first gradient steps that update the critic only")
    group.add_argument("--no-match-exploration", action="store_true", help="SB3's target entropy / action noise")
    group.add_argument("--initial-ent-coef", type=float, help="SAC's entropy coefficient when the updates start")
    group.add_argument(
        "--anchor", choices=[*ANCHORS, "none"], help="penalty for moving away from the pre-trained actor"
    )
    group.add_argument("--anchor-weight", type=float, help="the anchor's weight at the first actor update")
    group.add_argument("--anchor-steps", type=int, help="actor updates over which the anchor's weight decays to 0")
    group.add_argument("--actor-lr-ramp-steps", type=int, help="actor updates over which its learning rate ramps up")


def warm_start_from_args(args: argparse.Namespace) -> WarmStart | None:
    """
    :param args: parsed with :func:`add_warm_start_arguments`' flags
    :return: the warm start they ask for, or ``None`` with ``--no-warm-start``
    :raises ValueError: for element flags beside ``--no-warm-start``, or bad values
    """
    given: dict[str, Any] = {
        name: getattr(args, name)
        for name in (
            "critic_warmup_steps",
            "initial_ent_coef",
            "anchor",
            "anchor_weight",
            "anchor_steps",
            "actor_lr_ramp_steps",
        )
        if getattr(args, name) is not None
    }
    if args.no_policy_warmup:
        given["policy_warmup"] = False
    if args.no_match_exploration:
        given["match_exploration"] = False
    if given.get("anchor") == "none":
        given["anchor"] = None
    if args.no_warm_start:
        if given:
            flags = ", ".join(f"--{name.replace('_', '-')}" for name in given)
            raise ValueError(f"--no-warm-start turns the warm start off: drop {flags}, or --no-warm-start.")
        return None
    return WarmStart(**given)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """:return: the command line's arguments"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_semdice.finetune",
        description="Fine-tune SAC/TD3 on a downstream task from a pre-trained SEMDICE model. The algorithm's "
        "settings come from sb3-semdice's hyperparams/<algo>.yml (or -conf), then --hyperparams; the architecture "
        "from the pre-trained model.",
    )
    parser.add_argument("--pretrained", required=True, help="zip of the pre-trained SEMDICE model (SEMDICE.save)")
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
        "-params", "--hyperparams", nargs="+", action=StoreDict, default={}, metavar="KEY:VALUE",
        help="override the file's settings, rl_zoo3's syntax: learning_rate:1e-4 batch_size:256",
    )  # fmt: skip
    parser.add_argument(
        "-f", "--log-folder", help="folder for the evaluations and the final model (default: under logs/finetune)"
    )
    parser.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every N env steps")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument(
        "--action-noise", type=float, help="std of the Gaussian exploration noise (default: the file's; TD3/DDPG: 0.1)"
    )
    parser.add_argument("--device", default="auto", help="torch device")
    add_warm_start_arguments(parser)
    return parser.parse_args(argv)


def _build(args: argparse.Namespace) -> tuple[SAC | TD3, VecEnv, int]:
    """:return: the model (settings printed), the evaluation env and the number of fine-tuning steps"""
    warm_start = warm_start_from_args(args)
    pretrained = load_semdice(args.pretrained)
    hyperparams, source = read_hyperparams(args.algo, args.env, args.conf_file)
    hyperparams.update(args.hyperparams)
    if args.action_noise is not None:
        hyperparams.update(noise_type=hyperparams.get("noise_type", "normal"), noise_std=args.action_noise)
    elif issubclass(ALGOS[args.algo], TD3) and "noise_type" not in hyperparams:
        # SB3's TD3 explores only through its action noise, which is off by default.
        hyperparams.update(noise_type="normal", noise_std=0.1)
    file_timesteps = int(hyperparams.pop("n_timesteps", 100_000))
    n_timesteps = file_timesteps if args.n_timesteps is None else args.n_timesteps
    env = make_vec_env(args.env, seed=args.seed)
    eval_env = make_vec_env(args.env, seed=args.seed + 1000)
    kwargs = algorithm_kwargs(hyperparams, env.action_space)
    model = make_finetune_model(
        args.algo, env, pretrained, copy_critic=args.copy_critic, warm_start=warm_start,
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
    print(f"  warm start: {warm_start if warm_start is not None else 'off (plain hand-off)'}")
    return model, eval_env, n_timesteps


def _setting(model: SAC | TD3, name: str) -> str:
    value = getattr(model, name)
    if name == "train_freq":
        return f"{value.frequency} {value.unit.value}"
    return repr(value)


def _describe_kwargs(kwargs: dict[str, Any]) -> str:
    return ", ".join(f"{key}={describe_setting(value)}" for key, value in kwargs.items())


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point; see ``python -m sb3_semdice.finetune --help``."""
    args = parse_args(argv)
    # Nothing here renders; dm-control reads MUJOCO_GL when an environment is first made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    try:
        model, eval_env, n_timesteps = _build(args)
    except (FileNotFoundError, ValueError, TypeError, gym.error.Error) as error:
        # A user's mistake (a file, a setting, an env id): one line, no traceback.
        raise SystemExit(f"error: {' '.join(str(error).split())}") from None
    env_name = args.env.replace("/", "_").replace(":", "_")
    log_folder = Path(args.log_folder or f"logs/finetune/{args.algo}_{env_name}_seed{args.seed}")
    model.set_logger(configure(str(log_folder), ["csv"]))
    eval_callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(log_folder), verbose=1
    )
    model.learn(n_timesteps, callback=eval_callback, progress_bar=True)
    model.save(log_folder / "final_model.zip")

    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    print(f"Saved the fine-tuned {args.algo.upper()} model to {log_folder / 'final_model.zip'}")
    print(f"Final evaluation over {args.eval_episodes} episodes: return {mean_return:.2f} +/- {std_return:.2f}")
