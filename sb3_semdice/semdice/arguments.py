"""
The checks of the arguments of SEMDICE, of its policy and of ``learn``. Each runs once, as early as its argument can
be read, and names the argument and the fix where torch or SB3 would fail later, deeper, with a message about
something else; the warnings say when a run would learn from mostly repeated transitions, or not at all.
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from gymnasium import spaces
from stable_baselines3.common import buffers as sb3_buffers
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import is_image_space
from stable_baselines3.common.torch_layers import FlattenExtractor

from sb3_semdice.common.buffers import _EpisodeStartTracker
from sb3_semdice.common.divergences import get_f_divergence
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.common.validation import is_int, is_real

INITIAL_STATE_MODES = ("data", "p0")
KNN_DIM_MODES = ("observation", "intrinsic")

# SB3 >= 2.6 ships an n-step buffer; older versions have none to refuse.
_N_STEP_BUFFERS = tuple(cls for cls in (getattr(sb3_buffers, "NStepReplayBuffer", None),) if cls is not None)
_AUTO = "auto_"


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
    if not isinstance(knn_standardize, (bool, np.bool_)):
        raise TypeError(f"knn_standardize must be a bool, got {knn_standardize!r}.")
    if isinstance(knn_dim, str):
        if knn_dim not in KNN_DIM_MODES:
            raise ValueError(f"knn_dim={knn_dim!r} is not one of {KNN_DIM_MODES} or a positive int.")
        if knn_dim == "intrinsic" and knn_k < 2:
            raise ValueError('knn_dim="intrinsic" estimates the dimension from >= 2 neighbours: set knn_k >= 2.')
    elif not (is_int(knn_dim) and knn_dim > 0):
        raise ValueError(f"knn_dim must be {' or '.join(map(repr, KNN_DIM_MODES))} or a positive int, got {knn_dim!r}.")


def check_batches(batch_size: Any, buffer_size: Any, learning_starts: Any, knn_k: int) -> None:
    """
    Refuse batches too small for the k-NN density, whose particle set each batch is, and buffers smaller than a
    batch; warn where the first batches would mostly repeat the few transitions stored.
    """
    _check_int(batch_size, "batch_size", minimum=1)
    _check_int(buffer_size, "buffer_size", minimum=1)
    _check_int(learning_starts, "learning_starts", minimum=0)
    if batch_size <= knn_k:
        raise ValueError(
            f"batch_size={batch_size} must exceed knn_k={knn_k}: the k-NN density of each batch state needs "
            "knn_k other states in the batch. Raise batch_size or lower knn_k."
        )
    if buffer_size < batch_size:
        raise ValueError(
            f"buffer_size={buffer_size} is smaller than batch_size={batch_size}: every batch would repeat stored "
            "transitions. Raise buffer_size or lower batch_size."
        )
    if learning_starts < batch_size:
        warnings.warn(
            f"learning_starts={learning_starts} is below batch_size={batch_size}: the first updates draw batches of "
            f"{batch_size} from fewer stored transitions, mostly repeats, on which the in-batch k-NN density "
            "degenerates. Set learning_starts >= batch_size.",
            UserWarning,
            stacklevel=3,  # the caller of SEMDICE(...)
        )


def check_penalties(nu_grad_penalty: Any, mu_grad_penalty: Any) -> None:
    """Refuse negative gradient penalties, which would reward steep state functions."""
    if min(nu_grad_penalty, mu_grad_penalty) < 0:
        raise ValueError("nu_grad_penalty and mu_grad_penalty must be >= 0.")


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
        raise ValueError(
            f"SEMDICE needs a continuous (Box) action space, got {action_space}: its actor is a squashed "
            "Gaussian. For finite state and action spaces, solve the problem exactly with sb3_semdice.tabular.semdice."
        ) from error


def check_policy_arguments(
    observation_space: spaces.Space,
    features_extractor_class: type,
    state_net_arch: Any,
    n_critics: Any,
    actor_std: Any,
    use_sde: bool,
) -> None:
    """
    Refuse what would otherwise fail deep inside torch, build no network at all, or silently mishandle the
    observations. The arguments are :class:`~sb3_semdice.semdice.policies.SEMDICEPolicy`'s, ``actor_std``
    with ``"auto"`` resolved.
    """
    _check_observation_space(observation_space, features_extractor_class)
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


def _check_observation_space(observation_space: spaces.Space, features_extractor_class: type) -> None:
    """Refuse observation spaces the chosen policy would silently mishandle."""
    subspaces = observation_space.spaces.values() if isinstance(observation_space, spaces.Dict) else [observation_space]
    flattens = issubclass(features_extractor_class, (FlattenExtractor, FlattenDictExtractor))
    if flattens and any(is_image_space(subspace, check_channels=False) for subspace in subspaces):
        raise ValueError(
            f"SEMDICE's policies are state-based, but the observation space {observation_space} holds images: "
            "the k-NN state density and the MLPs would run on raw pixels. Use state observations "
            "(e.g. sb3_semdice.envs or Shimmy's dm_control ids), or pass "
            "policy_kwargs=dict(features_extractor_class=...) with an image encoder of your own."
        )
    if isinstance(observation_space, spaces.Dict) and issubclass(features_extractor_class, FlattenExtractor):
        raise ValueError(
            f"The observation space is a Dict ({list(observation_space.spaces)}): use "
            'SEMDICE("MultiInputPolicy", env), or flatten it with gymnasium.wrappers.FlattenObservation.'
        )


def warn_if_no_update(
    total_timesteps: int, reset_num_timesteps: bool, num_timesteps: int, learning_starts: int
) -> None:
    """Warn when a call to ``learn`` ends before the first update, which leaves the policy as it was."""
    last_step = total_timesteps + (0 if reset_num_timesteps else num_timesteps)
    if last_step <= learning_starts:
        warnings.warn(
            f"total_timesteps={total_timesteps} ends at env step {last_step}, before any update: updates start after "
            f"learning_starts={learning_starts} steps, so the policy stays untrained. Raise total_timesteps "
            "or lower learning_starts.",
            UserWarning,
            stacklevel=3,  # the caller of learn()
        )
