"""
The checks of the arguments of SEMDICE, of its policy and of ``learn``. SEMDICE checks the arguments it builds from
when it builds the model (:func:`check_model_arguments`): a new model's, and a loaded one's, which ``load`` takes from
the file and its keyword overrides; the few that SB3's constructor reads itself are checked before it runs. Each
check names the argument and the fix where torch or SB3 would fail later, deeper, with a message about something
else, or silently learn nothing; the warnings say when a run would learn from mostly repeated transitions, or not at
all.
"""

from __future__ import annotations

import inspect
import math
import os
import warnings
from typing import TYPE_CHECKING, Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common import buffers as sb3_buffers
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor

from sb3_semdice.common.buffers import DICEReplayBuffer, _EpisodeStartTracker
from sb3_semdice.common.divergences import get_f_divergence
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.common.validation import is_int, is_real
from sb3_semdice.semdice import faults

if TYPE_CHECKING:
    from sb3_semdice.semdice.semdice import SEMDICE

INITIAL_STATE_MODES = ("data", "p0")
KNN_DIM_MODES = ("observation", "intrinsic")

# SB3 >= 2.6 ships an n-step buffer; older versions have none to refuse.
_N_STEP_BUFFERS = tuple(cls for cls in (getattr(sb3_buffers, "NStepReplayBuffer", None),) if cls is not None)
_AUTO = "auto_"
TRAIN_FREQ_UNITS = ("step", "episode")
# numpy's seeding takes 32-bit seeds; SB3 seeds numpy, random and torch with the same one.
_MAX_SEED = 2**32 - 1


class UnsupportedSpaceError(ValueError, AssertionError):
    """
    An observation or action space SEMDICE cannot learn in. It is an ``AssertionError`` too, which is what SB3 raises
    for an unsupported space, so that code written against SB3 catches it as before.
    """


def read_coefficient(value: float | str) -> tuple[bool, float]:
    """
    Read a coefficient that :func:`check_coefficients` accepted.

    :param value: A positive float, ``"auto"`` or ``"auto_<initial value>"``.
    :return: Whether it is learned, and its (initial) value.
    """
    if isinstance(value, str):
        return True, 1.0 if value == "auto" else float(value[len(_AUTO) :])
    return False, float(value)


def check_coefficients(
    f_divergence: Any,
    alpha: Any,
    ent_coef: Any,
    gamma: Any,
    target_divergence: Any,
    target_entropy: Any,
    min_alpha: Any,
) -> None:
    """Refuse an unknown f-divergence, and coefficients of the objective that are not finite, positive or "auto"."""
    get_f_divergence(f_divergence)
    _check_coefficient(alpha, "alpha")
    _check_coefficient(ent_coef, "ent_coef")
    if not (is_real(gamma) and 0 < gamma <= 1):
        raise ValueError(f"gamma must be in (0, 1], got {gamma!r}.")
    _check_positive(target_divergence, "target_divergence", fix="the f-divergence that alpha='auto' holds w at")
    _check_target_entropy(target_entropy)
    _check_positive(min_alpha, "min_alpha", fix="the floor of a tuned alpha, e.g. 0.01")


def check_estimators(initial_state: Any, knn_k: Any, knn_standardize: Any, knn_dim: Any) -> None:
    """Refuse unknown estimators of the initial-state term and of the k-NN density."""
    if initial_state not in INITIAL_STATE_MODES:
        raise ValueError(f"initial_state={initial_state!r} is not one of {INITIAL_STATE_MODES}.")
    _check_int(knn_k, "knn_k", minimum=1)
    _check_bool(knn_standardize, "knn_standardize")
    if isinstance(knn_dim, str):
        if knn_dim not in KNN_DIM_MODES:
            raise ValueError(f"knn_dim={knn_dim!r} is not one of {KNN_DIM_MODES} or a positive int.")
        if knn_dim == "intrinsic" and knn_k < 2:
            raise ValueError('knn_dim="intrinsic" estimates the dimension from >= 2 neighbours: set knn_k >= 2.')
    elif not (is_int(knn_dim) and knn_dim > 0):
        raise ValueError(f"knn_dim must be {' or '.join(map(repr, KNN_DIM_MODES))} or a positive int, got {knn_dim!r}.")


def check_batches(batch_size: Any, buffer_size: Any, learning_starts: Any, knn_k: int, knn_dim: int | str) -> None:
    """
    Refuse sizes that are not ints in their range, and batches too small to estimate an intrinsic dimension from; warn,
    as SB3 does for settings it still trains with, where a batch, the k-NN density's particle set, holds ``knn_k``
    states or fewer: each state's density then uses the batch's ``batch_size - 1`` other states.
    """
    _check_int(batch_size, "batch_size", minimum=1)
    _check_int(buffer_size, "buffer_size", minimum=1)
    _check_int(learning_starts, "learning_starts", minimum=0)
    if batch_size > knn_k:
        return
    neighbours = batch_size - 1
    if knn_dim == "intrinsic" and neighbours < 2:
        raise ValueError(
            f'knn_dim="intrinsic" estimates the dimension from >= 2 neighbours in each batch, which '
            f"batch_size={batch_size} does not hold: set batch_size >= 3."
        )
    density = (
        f"knn_k is capped at batch_size - 1 = {neighbours}, the other states of the batch"
        if neighbours
        else "a batch of one state has no neighbour, so its k-NN density is flat and the updates favour no state"
    )
    warnings.warn(
        f"batch_size={batch_size} is not above knn_k={knn_k}: {density}. Raise batch_size above knn_k (or lower "
        "knn_k) for the density knn_k asks for.",
        UserWarning,
        stacklevel=5,  # the caller of SEMDICE(...)
    )


def check_one_step(tau: Any, n_steps: Any) -> None:
    """
    Refuse SAC's arguments for what SEMDICE does not have: a target network (``tau``) and n-step returns
    (``n_steps`` above 1). ``n_steps=1`` is SAC's default, and ``tau=1.0`` a target copied at every update, which is
    what SEMDICE's targets amount to.
    """
    if not (is_real(tau) and tau == 1.0):
        raise ValueError(
            f"tau={tau!r} is refused: SEMDICE has no target network to average. Its Q networks regress to "
            "mu(s) + gamma nu(s'), which the dual's own convex loss trains, so no network bootstraps on a lagged copy "
            "of itself. Leave tau out."
        )
    if not (is_int(n_steps) and n_steps == 1):
        raise ValueError(
            f"n_steps={n_steps!r} is refused: SEMDICE learns from one-step transitions, as its Bellman-flow residual "
            "e = mu(s) + gamma nu(s') - nu(s) needs the next state, and n-step returns would need mu at every state "
            "in between. Use n_steps=1 (SAC's default) or leave it out."
        )


def warn_about_updates(model: SEMDICE) -> None:
    """
    Warn where the batches would mostly repeat the few transitions stored, for the first updates or all of them, and
    where no update would ever run. For a new model, once its arguments passed :func:`check_model_arguments`.
    """
    batch_size, buffer_size, learning_starts = model.batch_size, model.buffer_size, model.learning_starts
    if buffer_size < batch_size:
        # SAC accepts such a buffer too: batches are drawn with replacement.
        warnings.warn(
            f"buffer_size={buffer_size} is below batch_size={batch_size}: every batch repeats stored transitions, "
            f"with at most {buffer_size} distinct states in it. Copies of a state are masked out of its k-NN "
            "neighbours, so the density stays defined, but it is estimated from fewer states. Raise buffer_size "
            "above batch_size for batches of distinct transitions.",
            UserWarning,
            stacklevel=3,  # the caller of SEMDICE(...)
        )
    if learning_starts < batch_size:
        warnings.warn(
            f"learning_starts={learning_starts} is below batch_size={batch_size}: the first updates draw batches of "
            f"{batch_size} from fewer stored transitions, mostly repeats, on which the in-batch k-NN density "
            "degenerates. Set learning_starts >= batch_size.",
            UserWarning,
            stacklevel=3,
        )
    if model.gradient_steps == 0:
        # As in SAC, 0 is accepted: it collects transitions (e.g. a buffer to save) without training.
        warnings.warn(
            "gradient_steps=0: learn() collects transitions but never updates the model. Pass a positive int, or -1 "
            "for as many gradient steps as env steps.",
            UserWarning,
            stacklevel=3,
        )


def check_penalties(nu_grad_penalty: Any, mu_grad_penalty: Any, grad_penalty_threshold: Any) -> None:
    """Refuse gradient penalties that are negative (they would reward steep state functions) or not finite."""
    for value, name in ((nu_grad_penalty, "nu_grad_penalty"), (mu_grad_penalty, "mu_grad_penalty")):
        _check_real(value, name, fix="the weight of a gradient penalty, or 0 to disable it")
        if value < 0:
            raise ValueError(f"{name} must be >= 0 (0 disables the penalty), got {value}.")
    _check_real(
        grad_penalty_threshold, "grad_penalty_threshold", fix="the gradient norm above which the penalties apply"
    )
    if grad_penalty_threshold < 0:
        raise ValueError(
            f"grad_penalty_threshold must be >= 0, got {grad_penalty_threshold}: it is the gradient norm above which "
            "the penalties apply (0 penalises every gradient)."
        )


def check_base_arguments(env: Any, build: bool, policy_kwargs: Any, verbose: Any, device: Any) -> None:
    """
    Refuse the arguments that SB3's constructor reads before SEMDICE can check anything, where it fails unclearly.

    :param build: Whether the constructor builds the model (``_init_setup_model``), which needs the env's spaces.
    """
    if env is None and build:
        raise ValueError(
            "SEMDICE needs an environment to learn from: pass env= a gymnasium env, a VecEnv or a registered env id "
            "(only SEMDICE.load builds a model without one)."
        )
    if not (policy_kwargs is None or isinstance(policy_kwargs, dict)):
        raise TypeError(f"policy_kwargs must be a dict or None, got {policy_kwargs!r}.")
    _check_int(verbose, "verbose", minimum=0)
    if not isinstance(device, (str, th.device)):
        raise TypeError(f"device must be a str or a torch.device, got {device!r}.")
    if device != "auto":
        try:
            th.device(device)
        except RuntimeError:
            raise ValueError(
                f"device={device!r} is not a torch device: pass 'auto', 'cpu', 'cuda', 'cuda:<index>' or another "
                "device type of torch."
            ) from None


def check_model_arguments(model: SEMDICE) -> None:
    """
    Refuse what SEMDICE would build from badly, read from the model's attributes just before it is built: a new
    model's arguments, or a loaded model's saved ones with ``load``'s keyword overrides.
    """
    check_coefficients(
        model.f_divergence,
        model.alpha,
        model.ent_coef,
        model.gamma,
        model.target_divergence,
        model.target_entropy,
        model.min_alpha,
    )
    check_estimators(model.initial_state, model.knn_k, model.knn_standardize, model.knn_dim)
    _check_positive(
        model.knn_shift, "knn_shift", fix="the floor that keeps log r finite for repeated states, e.g. 1e-6"
    )
    check_batches(model.batch_size, model.buffer_size, model.learning_starts, model.knn_k, model.knn_dim)
    check_one_step(model.tau, model.n_steps)
    check_penalties(model.nu_grad_penalty, model.mu_grad_penalty, model.grad_penalty_threshold)
    check_replay_buffer(model.replay_buffer_class, model.replay_buffer_kwargs, model.initial_state)
    check_schedule(model.learning_rate, model.train_freq, model.gradient_steps)
    for name in ("use_sde", "use_sde_at_warmup", "optimize_memory_usage"):
        _check_bool(getattr(model, name), name)
    _check_int(model.sde_sample_freq, "sde_sample_freq", minimum=-1)
    _check_int(model._stats_window_size, "stats_window_size", minimum=1)
    _check_run_settings(model.seed, model.tensorboard_log, model.action_noise)


def check_schedule(learning_rate: Any, train_freq: Any, gradient_steps: Any) -> None:
    """
    Refuse a learning rate that is not a finite float >= 0 (a schedule's, at the start), and bad update frequencies.
    A rate of 0 trains nothing, which is what playback wants: RL Zoo's ``enjoy`` loads with ``learning_rate=0``.
    """
    if callable(learning_rate):
        faults.check_learning_rate(learning_rate, 1.0)
    else:
        if not is_real(learning_rate):
            raise TypeError(
                f"learning_rate must be a float or a schedule of the progress, got {learning_rate!r}: pass a float "
                "such as 3e-4."
            )
        if not (math.isfinite(learning_rate) and learning_rate >= 0):
            raise ValueError(f"learning_rate must be >= 0 and finite, got {learning_rate}: pass a float such as 3e-4.")
    frequency, unit = (
        train_freq if isinstance(train_freq, (tuple, list)) and len(train_freq) == 2 else (train_freq, "step")
    )
    # A loaded model holds SB3's TrainFreq, whose unit is an Enum of these names.
    if not (is_int(frequency) and frequency >= 1 and getattr(unit, "value", unit) in TRAIN_FREQ_UNITS):
        raise ValueError(
            "train_freq must be a positive int or (n, 'step'|'episode') with n >= 1, got "
            f"{train_freq!r}: SEMDICE updates after every n env steps or episodes."
        )
    if not is_int(gradient_steps):
        raise TypeError(f"gradient_steps must be an int, got {gradient_steps!r}.")
    if gradient_steps < -1:
        raise ValueError(
            f"gradient_steps must be >= 1, or -1 for as many gradient steps as env steps, got {gradient_steps}."
        )


def _check_run_settings(seed: Any, tensorboard_log: Any, action_noise: Any) -> None:
    if seed is not None and not (is_int(seed) and 0 <= seed <= _MAX_SEED):
        raise TypeError(f"seed must be None or an int in [0, 2**32 - 1], got {seed!r}.")
    if not (tensorboard_log is None or isinstance(tensorboard_log, (str, os.PathLike))):
        raise TypeError(f"tensorboard_log must be a folder (a str or path) or None, got {tensorboard_log!r}.")
    if not (action_noise is None or isinstance(action_noise, ActionNoise)):
        raise TypeError(
            "action_noise must be None or an ActionNoise (e.g. stable_baselines3.common.noise.NormalActionNoise), "
            f"got {action_noise!r}."
        )


def check_replay_buffer(
    replay_buffer_class: type[ReplayBuffer] | None, replay_buffer_kwargs: dict[str, Any] | None, initial_state: str
) -> None:
    """
    Refuse a replay buffer SEMDICE cannot learn from: one whose next state lies several steps ahead, or, for
    ``initial_state="p0"``, one without the episodes' first observations.
    """
    if replay_buffer_class is not None and issubclass(replay_buffer_class, _N_STEP_BUFFERS):
        raise ValueError(
            f"SEMDICE cannot learn from {replay_buffer_class.__name__}: its next state lies n steps ahead, while "
            "SEMDICE's Bellman-flow residual e = mu(s) + gamma nu(s') - nu(s) needs the next state and would need mu "
            "at every state in between. Use the default DICEReplayBuffer (replay_buffer_class=None)."
        )
    if not (replay_buffer_kwargs is None or isinstance(replay_buffer_kwargs, dict)):
        raise TypeError(f"replay_buffer_kwargs must be a dict or None, got {replay_buffer_kwargs!r}.")
    buffer_class = replay_buffer_class or DICEReplayBuffer
    accepted = _keyword_arguments(buffer_class)
    unknown = sorted(set(replay_buffer_kwargs or {}) - accepted) if accepted is not None else []
    if unknown:
        raise TypeError(
            f"replay_buffer_kwargs {unknown} are not arguments of {buffer_class.__name__}: it takes "
            f"{', '.join(sorted(accepted - {'self'}))}."  # type: ignore[operator]
        )
    if initial_state != "p0":
        return
    if replay_buffer_class is not None and not issubclass(replay_buffer_class, _EpisodeStartTracker):
        raise ValueError(
            f'initial_state="p0" needs the first observation of each episode, which {replay_buffer_class.__name__} '
            'does not store: use DICEReplayBuffer (the default) or initial_state="data".'
        )
    if not (replay_buffer_kwargs or {}).get("store_initial_observations", True):
        raise ValueError(
            'initial_state="p0" reads the episodes\' first observations: do not pass store_initial_observations=False.'
        )


def _keyword_arguments(cls: type) -> set[str] | None:
    """:return: the keyword arguments of ``cls``'s constructor and of the bases its ``**kwargs`` go to (None: any)"""
    names: set[str] = set()
    for base in cls.__mro__:
        if "__init__" not in vars(base):
            continue
        parameters = inspect.signature(vars(base)["__init__"]).parameters.values()
        variadic = (inspect.Parameter.VAR_KEYWORD, inspect.Parameter.VAR_POSITIONAL)
        names |= {parameter.name for parameter in parameters if parameter.kind not in variadic}
        if not any(parameter.kind is inspect.Parameter.VAR_KEYWORD for parameter in parameters):
            return names
    return None


def _check_coefficient(value: Any, name: str) -> None:
    """Refuse anything but a positive float, ``"auto"`` or ``"auto_<initial value>"`` with a positive initial value."""
    if isinstance(value, str):
        if value == "auto":
            return
        if value.startswith(_AUTO):
            try:
                initial = float(value[len(_AUTO) :])
            except ValueError:
                initial = -1.0
            if math.isfinite(initial) and initial > 0:
                return
        raise ValueError(
            f"{name}={value!r} is not understood: pass a positive float, 'auto' or 'auto_<initial value>'."
        )
    if not is_real(value):
        raise TypeError(f"{name} must be a positive float, 'auto' or 'auto_<initial value>', got {value!r}.")
    _check_positive(value, name, fix="pass a positive float, or 'auto' to learn it")


def _check_positive(value: Any, name: str, fix: str) -> None:
    """Refuse anything but a finite real number > 0, with ``fix`` as the advice."""
    if not is_real(value):
        raise TypeError(f"{name} must be a float, got {value!r}: {fix}.")
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be > 0 and finite, got {value}: {fix}.")


def _check_real(value: Any, name: str, fix: str) -> None:
    """Refuse anything but a finite real number, with ``fix`` as the advice."""
    if not is_real(value):
        raise TypeError(f"{name} must be a float, got {value!r}: {fix}.")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value}: {fix}.")


def _check_bool(value: Any, name: str) -> None:
    """Refuse anything but a bool: a string such as "no" would otherwise count as True."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name} must be a bool (True or False), got {value!r}.")


def _check_int(value: Any, name: str, minimum: int) -> None:
    if not is_int(value):
        raise TypeError(f"{name} must be an int, got {value!r}.")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}.")


def _check_target_entropy(target_entropy: Any) -> None:
    if isinstance(target_entropy, str):
        if target_entropy != "auto":
            raise ValueError(f"target_entropy={target_entropy!r} is not understood: pass a float or 'auto' (-dim(A)).")
    elif not (is_real(target_entropy) and math.isfinite(target_entropy)):
        raise TypeError(f"target_entropy must be a finite float or 'auto' (-dim(A)), got {target_entropy!r}.")


def check_action_space(action_space: spaces.Space | None, error: AssertionError) -> None:
    """
    Raise, from SB3's ``error`` for an unsupported action space, one that names the remedy (SB3's own names none)
    when the action space is not a Box.
    """
    if action_space is not None and not isinstance(action_space, spaces.Box):
        raise UnsupportedSpaceError(
            f"SEMDICE needs a continuous (Box) action space, got {action_space}: its actor is a squashed "
            "Gaussian. For finite state and action spaces, solve the problem exactly with sb3_semdice.tabular.semdice."
        ) from error


def _check_net_arch(net_arch: Any) -> None:
    """Refuse a ``net_arch`` that is not SB3's: ``None``, a list of layer sizes, or a dict of lists (``pi``, ``qf``)."""
    layers = net_arch.values() if isinstance(net_arch, dict) else [net_arch]
    valid = net_arch is None or (
        (not isinstance(net_arch, dict) or set(net_arch) <= {"pi", "qf"})
        and all(
            isinstance(sizes, (list, tuple)) and all(is_int(width) and width > 0 for width in sizes) for sizes in layers
        )
    )
    if not valid:
        raise ValueError(
            "net_arch must be a list of positive ints (the hidden layer sizes of the actor and the Q networks) or a "
            f"dict with lists under 'pi' and 'qf', got {net_arch!r}."
        )


def check_policy_arguments(
    observation_space: spaces.Space,
    features_extractor_class: type,
    net_arch: Any,
    state_net_arch: Any,
    n_critics: Any,
    actor_std: Any,
    use_sde: bool,
    optimizer_kwargs: Any,
) -> None:
    """
    Refuse what would otherwise fail deep inside torch, build no network at all, or silently mishandle the
    observations. The arguments are :class:`~sb3_semdice.semdice.policies.SEMDICEPolicy`'s, ``actor_std``
    with ``"auto"`` resolved.
    """
    _check_observation_space(observation_space, features_extractor_class)
    _check_optimizer_kwargs(optimizer_kwargs)
    _check_net_arch(net_arch)
    if state_net_arch is not None and not (
        isinstance(state_net_arch, (list, tuple))
        and len(state_net_arch) > 0
        and all(is_int(width) and width > 0 for width in state_net_arch)
    ):
        raise TypeError(
            "state_net_arch must be a non-empty list of positive ints (the hidden layer sizes of nu and mu), "
            f"got {state_net_arch!r}."
        )
    if not (is_int(n_critics) and n_critics >= 1):
        raise ValueError(f"n_critics must be an int >= 1 (the number of Q networks), got {n_critics!r}.")
    if actor_std is not None and not (is_real(actor_std) and math.isfinite(actor_std)):
        raise TypeError(f"actor_std must be a positive float, None to learn the std, or 'auto', got {actor_std!r}.")
    if actor_std is not None and not actor_std > 0:
        raise ValueError(f"actor_std must be > 0 (or None to learn the std), got {actor_std}.")
    if actor_std is not None and use_sde:
        raise ValueError("actor_std fixes SAC's log-std layer, which gSDE does not have: drop actor_std or use_sde.")


def _check_optimizer_kwargs(optimizer_kwargs: Any) -> None:
    """Refuse optimizer settings that torch would reject with a message about its own arguments, or step with."""
    if optimizer_kwargs is None:
        return
    if not isinstance(optimizer_kwargs, dict):
        raise TypeError(f"policy_kwargs['optimizer_kwargs'] must be a dict or None, got {optimizer_kwargs!r}.")
    if "lr" in optimizer_kwargs:
        raise ValueError(
            "policy_kwargs['optimizer_kwargs'] must not hold 'lr': every optimizer's rate is SEMDICE's "
            f"learning_rate; pass SEMDICE(..., learning_rate={optimizer_kwargs['lr']!r}) instead."
        )
    betas = optimizer_kwargs.get("betas")
    if betas is not None and not (isinstance(betas, (tuple, list)) and len(betas) == 2):
        # torch would index it: "'float' object is not subscriptable".
        raise TypeError(
            f"policy_kwargs['optimizer_kwargs']['betas'] must be a pair of floats in [0, 1), e.g. (0.9, 0.999), "
            f"got {betas!r}."
        )
    faults.check_optimizer_hyperparameters(optimizer_kwargs, "policy_kwargs['optimizer_kwargs']")


def _check_observation_space(observation_space: spaces.Space, features_extractor_class: type) -> None:
    """Refuse observation spaces the chosen policy would silently mishandle."""
    subspaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
    flattens = issubclass(features_extractor_class, (FlattenExtractor, FlattenDictExtractor))
    if flattens and any(is_image_space(subspace, check_channels=False) for subspace in subspaces):
        raise UnsupportedSpaceError(
            f"{features_extractor_class.__name__} flattens the observations, but the observation space "
            f'{observation_space} holds images: the networks would read raw pixels. Use SEMDICE("CnnPolicy", env) '
            'for images, SEMDICE("MultiInputPolicy", env) without a flattening features_extractor_class for a Dict '
            "with images, or state observations (e.g. sb3_semdice.envs or Shimmy's dm_control ids)."
        )
    if isinstance(observation_space, spaces.Dict) and issubclass(features_extractor_class, FlattenExtractor):
        raise UnsupportedSpaceError(
            f"The observation space is a Dict ({list(observation_space.spaces)}): use "
            'SEMDICE("MultiInputPolicy", env), or flatten it with gymnasium.wrappers.FlattenObservation.'
        )


def warn_if_buffer_short(model: SEMDICE) -> None:
    """
    Warn when ``learn(..., reset_num_timesteps=False)`` would update at once from a replay buffer that holds fewer
    transitions than ``learning_starts`` collects first, as a model loaded without its buffer does: its step count is
    past ``learning_starts``, and its fresh buffer near-empty.
    """
    buffer = getattr(model, "replay_buffer", None)
    if buffer is None or model.num_timesteps <= model.learning_starts:
        return
    stored = buffer.size() * buffer.n_envs
    # A buffer smaller than learning_starts cannot hold more than it holds when full.
    if stored < min(model.learning_starts, buffer.buffer_size * buffer.n_envs):
        warnings.warn(
            f"learn(reset_num_timesteps=False) goes on from env step {model.num_timesteps}, past "
            f"learning_starts={model.learning_starts}, so the updates start at once, but the replay buffer holds "
            f"{stored} transitions: the first batches repeat a few states, on which the in-batch k-NN density "
            "degenerates. Load the buffer saved with the model first: model.load_replay_buffer(path).",
            UserWarning,
            stacklevel=3,  # the caller of learn()
        )


def warn_if_no_update(
    total_timesteps: int, reset_num_timesteps: bool, num_timesteps: int, learning_starts: int
) -> None:
    """
    Refuse a ``total_timesteps`` that is not a positive int, and warn when a call to ``learn`` ends before the first
    update, which leaves the policy as it was.
    """
    _check_int(total_timesteps, "total_timesteps", minimum=1)
    last_step = total_timesteps + (0 if reset_num_timesteps else num_timesteps)
    if last_step <= learning_starts:
        warnings.warn(
            f"total_timesteps={total_timesteps} ends at env step {last_step}, before any update: updates start after "
            f"learning_starts={learning_starts} steps, so the policy stays untrained. Raise total_timesteps "
            "or lower learning_starts.",
            UserWarning,
            stacklevel=3,  # the caller of learn()
        )
