"""
Hand a pre-trained SEMDICE actor to an ordinary SB3 ``SAC`` or ``TD3`` for a downstream task.

SEMDICE's actor is SB3's own SAC ``Actor``, so the hand-off to SAC is an exact weight copy. TD3's
deterministic actor is one MLP ending in tanh; it receives SEMDICE's mean path (latent network and
mean head), so that its actions equal SEMDICE's deterministic actions tanh(mu(s)). ``DDPG`` is a
``TD3`` in SB3 and is handed off the same way (URLB fine-tunes with DDPG).

Usage::

    python -m sb3_semdice.finetune --pretrained semdice_walker.zip --algo sac --env urlb/walker-walk-v0 -n 100000
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import DDPG, SAC, TD3
from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.logger import configure
from stable_baselines3.common.noise import NormalActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv
from torch import nn

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice.common.buffers import DictDICEReplayBuffer
from sb3_semdice.semdice import SEMDICE

ALGOS: dict[str, type[SAC] | type[TD3]] = {"sac": SAC, "td3": TD3, "ddpg": DDPG}

# Settings that the algorithm, not the policy, passes on: they are fixed by an algorithm argument.
_ALGORITHM_ARGUMENTS = ("use_sde",)


def load_semdice(pretrained: SEMDICE | str | os.PathLike) -> SEMDICE:
    """
    :param pretrained: a SEMDICE instance, or the path of a zip that ``SEMDICE.save`` wrote
        (with or without the ``.zip`` suffix)
    :return: the SEMDICE model; a zip's on the CPU, since the hand-off copies the weights to the model's device
    :raises FileNotFoundError: when there is no such zip
    :raises ValueError: when the zip holds another algorithm's model
    """
    if isinstance(pretrained, SEMDICE):
        return pretrained
    path = Path(pretrained)
    # SB3's load also tries the path with ".zip" appended.
    candidates = [path] if path.suffix == ".zip" else [path, path.with_name(path.name + ".zip")]
    if not any(candidate.is_file() for candidate in candidates):
        raise FileNotFoundError(
            f"No pre-trained SEMDICE model at {' or '.join(map(str, candidates))}: pass the zip that "
            "SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."
        )
    try:
        # The hand-off needs the networks only: a one-transition buffer saves allocating the pre-training one.
        return SEMDICE.load(path, device="cpu", custom_objects={"buffer_size": 1})
    except AttributeError as error:
        raise ValueError(f"{path} could not be loaded as a SEMDICE model; was it saved by SEMDICE.save()?") from error


def resolve_algo(algo: str | type[SAC] | type[TD3]) -> type[SAC] | type[TD3]:
    """
    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or one of those classes (or a subclass)
    :return: the algorithm class
    """
    if isinstance(algo, str):
        if algo.lower() not in ALGOS:
            raise ValueError(f"Unknown algorithm {algo!r}: SEMDICE hands off to one of {', '.join(ALGOS)}.")
        return ALGOS[algo.lower()]
    if not issubclass(algo, (SAC, TD3)):
        raise ValueError(f"SEMDICE hands off to SAC or TD3 (or a subclass), not {algo.__name__}.")
    return algo


def finetune_kwargs(algo: str | type[SAC] | type[TD3], pretrained: SEMDICE | str | os.PathLike) -> dict[str, Any]:
    """
    The constructor arguments that give a SAC/TD3 model the networks of a SEMDICE model,
    so that :func:`init_from_semdice` can copy them.

    :param algo: the algorithm to build (``"sac"``, ``"td3"``, ``"ddpg"`` or the class)
    :param pretrained: a SEMDICE instance or the path of its zip
    :return: ``policy``, ``policy_kwargs``, ``use_sde`` for SAC, and for Dict observations ``replay_buffer_class``
    """
    algo_class = resolve_algo(algo)
    semdice = load_semdice(pretrained)
    policy = semdice.policy
    policy_kwargs = {
        "net_arch": policy.net_arch,
        "activation_fn": policy.activation_fn,
        "features_extractor_class": policy.features_extractor_class,
        "features_extractor_kwargs": policy.features_extractor_kwargs,
        "normalize_images": policy.normalize_images,
        "n_critics": policy.critic_kwargs["n_critics"],
    }
    kwargs: dict[str, Any] = {"policy": "MlpPolicy", "policy_kwargs": policy_kwargs}
    if isinstance(semdice.observation_space, spaces.Dict):
        # SB3's DictReplayBuffer indexes every entry as [batch, env, :], which fails on scalar entries
        # such as dm-control walker's height; SEMDICE's Dict buffer gathers entries of any shape.
        kwargs.update(policy="MultiInputPolicy", replay_buffer_class=DictDICEReplayBuffer)
    if issubclass(algo_class, SAC):
        policy_kwargs.update({key: policy.actor_kwargs[key] for key in ("log_std_init", "use_expln", "clip_mean")})
        kwargs["use_sde"] = semdice.use_sde
    return kwargs


def make_finetune_model(
    algo: str | type[SAC] | type[TD3],
    env: GymEnv | str,
    pretrained: SEMDICE | str | os.PathLike,
    copy_critic: bool = False,
    **kwargs: Any,
) -> SAC | TD3:
    """
    Build a SAC/TD3 model with SEMDICE's architecture (and, for Dict observations, a replay buffer
    that stores scalar entries) and initialise it from SEMDICE.

    :param algo: ``"sac"``, ``"td3"``, ``"ddpg"`` or the class
    :param env: the downstream environment (its spaces must be those SEMDICE was pre-trained on)
    :param pretrained: a SEMDICE instance or the path of its zip
    :param copy_critic: also initialise the Q networks' hidden layers (see :func:`init_from_semdice`)
    :param kwargs: further arguments of the algorithm (``learning_rate``, ``seed``, ``device``, ...);
        entries of ``policy_kwargs`` override the architecture read from SEMDICE, and the hand-off
        refuses those that make the networks differ
    :return: the initialised model
    """
    algo_class = resolve_algo(algo)
    semdice = load_semdice(pretrained)
    matching = finetune_kwargs(algo_class, semdice)
    policy_kwargs = {**matching.pop("policy_kwargs"), **kwargs.pop("policy_kwargs", {})}
    model = algo_class(env=env, **{**matching, **kwargs}, policy_kwargs=policy_kwargs)
    return init_from_semdice(model, semdice, copy_critic=copy_critic)


def init_from_semdice(
    model: SAC | TD3, pretrained: SEMDICE | str | os.PathLike, copy_critic: bool = False
) -> SAC | TD3:
    """
    Initialise a SAC/TD3 model's actor from a pre-trained SEMDICE actor, in place.

    SAC gets SEMDICE's actor exactly (features extractor, latent network, mean and log-std heads);
    TD3's actor and actor target get its mean path. The weights are copied into the model's own
    modules, so the model's optimizers keep optimising them; their Adam moments for the copied
    weights are reset, since they belonged to other weights.

    :param model: a SAC or TD3 (or DDPG) model with SEMDICE's observation space, action space
        and actor architecture (:func:`make_finetune_model` builds one)
    :param pretrained: a SEMDICE instance or the path of its zip
    :param copy_critic: also copy the hidden layers of SEMDICE's Q networks into the model's
        (URLB's ``init_critic``). Their output layers stay fresh: SEMDICE's Q estimates
        mu(s) + gamma nu(s'), which says nothing of the task's return. The critic target is synced.
    :return: the model
    :raises ValueError: when the spaces or the architectures differ, naming the difference and the fix
    """
    if not isinstance(model, (SAC, TD3)):
        raise ValueError(f"SEMDICE hands off to SAC or TD3 (or DDPG), not {type(model).__name__}.")
    semdice = load_semdice(pretrained)
    _check_compatible(model, semdice, copy_critic)
    if isinstance(model, SAC):
        model.actor.load_state_dict(semdice.actor.state_dict())
    else:
        _copy_mean_path(model, semdice)
    _forget_optimizer_state(model.actor.optimizer, model.actor)
    if copy_critic:
        _copy_critic_hidden_layers(model, semdice)
        _forget_optimizer_state(model.critic.optimizer, model.critic)
    return model


def _copy_mean_path(model: TD3, semdice: SEMDICE) -> None:
    """Copy SEMDICE's latent network and mean head into TD3's actor, which applies tanh to their output as SAC does."""
    model.actor.features_extractor.load_state_dict(semdice.actor.features_extractor.state_dict())
    sources = _linear_layers(semdice.actor.latent_pi, semdice.actor.mu)
    for target, source in zip(_linear_layers(model.actor.mu), sources, strict=True):
        target.load_state_dict(source.state_dict())
    model.actor_target.load_state_dict(model.actor.state_dict())


def _copy_critic_hidden_layers(model: SAC | TD3, semdice: SEMDICE) -> None:
    # A features extractor shared with the actor already holds the actor's copy.
    if model.critic.features_extractor is not model.actor.features_extractor:
        model.critic.features_extractor.load_state_dict(semdice.critic.features_extractor.state_dict())
    for target_q, source_q in zip(model.critic.q_networks, semdice.critic.q_networks, strict=True):
        for target, source in zip(_linear_layers(target_q)[:-1], _linear_layers(source_q)[:-1], strict=True):
            target.load_state_dict(source.state_dict())
    model.critic_target.load_state_dict(model.critic.state_dict())


def _linear_layers(*modules: nn.Module) -> list[nn.Linear]:
    return [layer for module in modules for layer in module.modules() if isinstance(layer, nn.Linear)]


def _forget_optimizer_state(optimizer: th.optim.Optimizer, module: nn.Module) -> None:
    for parameter in module.parameters():
        optimizer.state.pop(parameter, None)


def _check_compatible(model: SAC | TD3, semdice: SEMDICE, copy_critic: bool) -> None:
    """Raise one ValueError listing every difference that would make the copy fail or be inexact."""
    name = type(model).__name__
    problems = [
        f"the {kind} spaces differ: SEMDICE was pre-trained with {expected}, the {name} model has {got}. "
        "Fine-tune on a task of the pre-training domain (e.g. urlb/walker-walk-v0 after urlb/walker-pretrain-v0)."
        for kind, expected, got in (
            ("observation", semdice.observation_space, model.observation_space),
            ("action", semdice.action_space, model.action_space),
        )
        if expected != got
    ]
    if isinstance(model, TD3) and semdice.use_sde:
        problems.append(
            f"SEMDICE's actor uses gSDE, whose clipped mean {name}'s actor cannot represent: "
            "fine-tune with SAC(use_sde=True)."
        )
    settings = _settings(model.policy, copy_critic)
    for key, expected in _settings(semdice.policy, copy_critic).items():
        got = settings.get(key, expected)
        if got != expected:
            # net_arch is compared as the layers it builds, but the fix is SEMDICE's own argument.
            value = _describe(semdice.policy.net_arch if key == "net_arch" else expected)
            fix = f"{key}={value}" if key in _ALGORITHM_ARGUMENTS else f"policy_kwargs=dict({key}={value})"
            problems.append(
                f"{key} differs: SEMDICE's is {_describe(expected)}, the {name} model's {_describe(got)}. "
                f"Pass {fix} to {name} (make_finetune_model reads it from the SEMDICE model)."
            )
    if problems:
        raise ValueError("Cannot initialise the model from SEMDICE:\n- " + "\n- ".join(problems))


def _settings(policy: BasePolicy, copy_critic: bool) -> dict[str, Any]:
    """What the copied networks' shapes and outputs depend on, by the constructor argument that sets it."""
    actor_kwargs: dict[str, Any] = policy.actor_kwargs  # type: ignore[attr-defined]
    critic_kwargs: dict[str, Any] = policy.critic_kwargs  # type: ignore[attr-defined]
    settings = {
        "features_extractor_class": policy.features_extractor_class,
        "features_extractor_kwargs": policy.features_extractor_kwargs,
        "normalize_images": policy.normalize_images,
        "net_arch": actor_kwargs["net_arch"],
        "activation_fn": actor_kwargs["activation_fn"],
    }
    if copy_critic:
        settings["net_arch"] = {"pi": actor_kwargs["net_arch"], "qf": critic_kwargs["net_arch"]}
        settings["n_critics"] = critic_kwargs["n_critics"]
    # SAC's stochastic head; TD3's actor has none.
    if "use_sde" in actor_kwargs:
        settings["use_sde"] = actor_kwargs["use_sde"]
        if actor_kwargs["use_sde"]:
            settings.update(use_expln=actor_kwargs["use_expln"], clip_mean=actor_kwargs["clip_mean"])
    return settings


def _describe(value: Any) -> str:
    return value.__name__ if isinstance(value, type) else repr(value)


def parse_args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    """:return: the command line's arguments"""
    parser = argparse.ArgumentParser(
        prog="python -m sb3_semdice.finetune",
        description="Fine-tune SAC/TD3 on a downstream task from a pre-trained SEMDICE model.",
    )
    parser.add_argument("--pretrained", required=True, help="zip of the pre-trained SEMDICE model (SEMDICE.save)")
    parser.add_argument("--algo", default="sac", choices=sorted(ALGOS), help="algorithm to fine-tune with")
    parser.add_argument(
        "--env",
        required=True,
        help="gymnasium id, e.g. urlb/walker-walk-v0; prefix a module to import, e.g. shimmy:dm_control/walker-walk-v0",
    )
    parser.add_argument("-n", "--n-timesteps", type=int, default=100_000, help="fine-tuning env steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--copy-critic", action="store_true", help="also initialise the Q networks' hidden layers")
    parser.add_argument(
        "-f", "--log-folder", help="folder for the evaluations and the final model (default: under logs/finetune)"
    )
    parser.add_argument("--eval-freq", type=int, default=10_000, help="evaluate every N env steps")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument("--action-noise", type=float, default=0.1, help="std of TD3/DDPG's Gaussian exploration noise")
    parser.add_argument("--device", default="auto", help="torch device")
    return parser.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> None:
    """Command-line entry point; see ``python -m sb3_semdice.finetune --help``."""
    args = parse_args(argv)
    # Nothing here renders; dm-control reads MUJOCO_GL when an environment is first made.
    os.environ.setdefault("MUJOCO_GL", "disable")
    try:
        pretrained = load_semdice(args.pretrained)
    except (FileNotFoundError, ValueError) as error:
        raise SystemExit(f"error: {error}") from None
    env_name = args.env.replace("/", "_").replace(":", "_")
    log_folder = Path(args.log_folder or f"logs/finetune/{args.algo}_{env_name}_seed{args.seed}")

    env = make_vec_env(args.env, seed=args.seed)
    eval_env = make_vec_env(args.env, seed=args.seed + 1000)
    algo_kwargs: dict[str, Any] = {"seed": args.seed, "device": args.device}
    if issubclass(ALGOS[args.algo], TD3):
        # SB3's TD3 explores only through its action noise, which is off by default.
        n_actions = env.action_space.shape[-1]
        algo_kwargs["action_noise"] = NormalActionNoise(np.zeros(n_actions), args.action_noise * np.ones(n_actions))
    model = make_finetune_model(args.algo, env, pretrained, copy_critic=args.copy_critic, **algo_kwargs)
    model.set_logger(configure(str(log_folder), ["csv"]))
    eval_callback = EvalCallback(
        eval_env, n_eval_episodes=args.eval_episodes, eval_freq=args.eval_freq, log_path=str(log_folder), verbose=1
    )
    model.learn(args.n_timesteps, callback=eval_callback, progress_bar=True)
    model.save(log_folder / "final_model.zip")

    mean_return, std_return = evaluate_policy(model, eval_env, n_eval_episodes=args.eval_episodes)
    print(f"Saved the fine-tuned {args.algo.upper()} model to {log_folder / 'final_model.zip'}")
    print(f"Final evaluation over {args.eval_episodes} episodes: return {mean_return:.2f} +/- {std_return:.2f}")


if __name__ == "__main__":
    main()
