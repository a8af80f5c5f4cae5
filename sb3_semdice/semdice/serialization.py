"""
Reading and writing SEMDICE model zips and replay buffers: writes that never leave half a file, the checks that name
what is wrong with a file or a set of parameters and leave the model as it was, and the conversion of models saved
by earlier layouts. Those held SB3's ``ContinuousCritic`` (one module per Q head, whose weights and
Adam statistics :class:`~sb3_semdice.semdice.policies.EnsembleCritic` loads stacked), or two Q heads by default.
"""

from __future__ import annotations

import copy
import io
import json
import os
import pathlib
import pickle
import zipfile
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from typing import IO, Any, TypeVar, cast

import torch as th
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.save_util import json_to_data, load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, TensorDict

from sb3_semdice.common.errors import InvalidParametersError
from sb3_semdice.common.files import AtomicSave, save_atomically
from sb3_semdice.common.spaces import check_same_spaces
from sb3_semdice.semdice import faults

SelfSEMDICEFiles = TypeVar("SelfSEMDICEFiles", bound="SEMDICEFiles")
# Arguments that SEMDICE saves and no SB3 algorithm has: a zip whose data holds them was saved by SEMDICE, with
# whichever policy class.
_SEMDICE_ONLY_ARGUMENTS = ("knn_k", "alpha")


def _saved_by(data: Any) -> str:
    """
    The algorithm an SB3 zip was saved by: SEMDICE when its ``data`` holds SEMDICE's own arguments, else read from
    the policy's module (``stable_baselines3.sac.policies``: SAC).
    """
    if isinstance(data, dict) and all(name in data for name in _SEMDICE_ONLY_ARGUMENTS):
        return "SEMDICE"
    policy_class = data.get("policy_class") if isinstance(data, dict) else None
    module = policy_class.get("__module__", "") if isinstance(policy_class, dict) else ""
    if module == "stable_baselines3.common.policies":
        return "PPO" if "clip_range" in data else "A2C"
    parts = module.split(".")
    if len(parts) >= 2 and parts[-1] == "policies":
        return "TD3 or DDPG" if parts[-2] == "td3" else parts[-2].upper()
    return f"an algorithm whose policy is defined in {module!r}" if module else "an unknown algorithm"


def check_model_file(path: str | os.PathLike) -> str:
    """
    Refuse, naming the file, a model zip that SB3 would fail to read with an error about something
    else: a missing, truncated or corrupted file, one without ``data`` or ``policy.pth``, or one
    saved by another algorithm.

    :param path: The path as given to ``load`` (SB3 adds ``.zip`` when it is missing).
    :return: The path of the file.
    """
    name = os.fspath(path)
    if not os.path.isfile(name) and os.path.isfile(f"{name}.zip"):
        name = f"{name}.zip"
    if not os.path.isfile(name):
        raise FileNotFoundError(f"No SEMDICE model at {name!r} (nor at {name + '.zip'!r}).")
    try:
        with zipfile.ZipFile(name) as archive:
            missing = [member for member in ("data", "policy.pth") if member not in archive.namelist()]
            if missing:
                raise ValueError(
                    f"{name} is not a whole SB3 model zip: it has no {' and no '.join(missing)}. It is truncated, "
                    "or SEMDICE.save did not write it."
                )
            data = json.loads(archive.read("data"))
    except (zipfile.BadZipFile, zlib.error, EOFError, json.JSONDecodeError, UnicodeDecodeError) as error:
        raise ValueError(
            f"{name} cannot be read as a model zip ({error}): it is truncated or corrupted. Save the model again."
        ) from error
    algorithm = _saved_by(data)
    if not algorithm.startswith("SEMDICE"):
        raise ValueError(
            f"{name} holds a model saved by {algorithm}, not SEMDICE: load it with that algorithm's load()."
        )
    return name


@contextmanager
def unreadable_tensors_named(name: str) -> Iterator[None]:
    """
    Inside the block, raise torch's error for a ``policy.pth`` it cannot unpickle as one naming the model file,
    instead of torch's advice about ``weights_only``, which points the wrong way.

    :param name: How the error names the model file.
    """
    try:
        yield
    except (pickle.UnpicklingError, EOFError) as error:
        raise ValueError(
            f"{name} holds a tensor file that cannot be read ({type(error).__name__}): it is corrupted. "
            "Save the model again."
        ) from None


def replay_buffer_file(path: str | pathlib.Path | io.BufferedIOBase) -> str:
    """
    The file that SB3's ``load_replay_buffer`` reads: ``path``, or ``path`` with ``.pkl`` appended.

    :param path: The path as given to ``load_replay_buffer``, or a file object.
    :return: The file's path, or the file object's repr.
    :raises FileNotFoundError: Where neither file exists (SB3 would name only the path with ``.pkl`` appended).
    """
    if not isinstance(path, (str, pathlib.Path)):
        return repr(path)
    for name in (os.fspath(path), f"{os.fspath(path)}.pkl"):
        if os.path.isfile(name):
            return name
    raise FileNotFoundError(f"No replay buffer at {os.fspath(path)!r} (nor at {os.fspath(path) + '.pkl'!r}).")


@contextmanager
def unreadable_pickle_named(name: str) -> Iterator[None]:
    """
    Inside the block, raise pickle's error for a file cut short or corrupted as one naming the file.

    :param name: How the error names the replay buffer's file.
    """
    try:
        yield
    except (pickle.UnpicklingError, EOFError) as error:
        raise ValueError(
            f"{name} cannot be read as a replay buffer ({type(error).__name__}: {error}): it was cut short or is "
            "corrupted. Save the replay buffer again."
        ) from error


def check_loaded_replay_buffer(model: OffPolicyAlgorithm, path: str | pathlib.Path | io.BufferedIOBase) -> None:
    """
    Refuse a replay buffer just loaded into ``model`` that it cannot learn from: one collected in an env of other
    spaces or with another number of envs, one without the episodes' first observations when ``initial_state="p0"``
    reads them, or one whose observations hold NaN or inf.

    :raises sb3_semdice.common.errors.SpaceMismatchError: For a buffer of other spaces (a ``ValueError``).
    :raises ValueError: For the other buffers it cannot learn from.
    """
    buffer = model.replay_buffer
    assert buffer is not None  # SB3's load_replay_buffer has set it
    check_same_spaces(
        "this model",
        (model.observation_space, model.action_space),
        "the replay buffer",
        (buffer.observation_space, buffer.action_space),
        refused=f"Cannot load the replay buffer in {path} into this model",
        fix="Load a buffer collected in this model's env.",
    )
    if buffer.n_envs != model.n_envs:
        raise ValueError(
            f"{path} holds a replay buffer of {buffer.n_envs} envs, but this model steps {model.n_envs}: load it into "
            f"a model of {buffer.n_envs} envs (or give this one {buffer.n_envs} with set_env)."
        )
    if getattr(model, "initial_state", None) == "p0" and not getattr(buffer, "store_initial_observations", False):
        raise ValueError(
            f"{path} holds a {type(buffer).__name__} without the episodes' first observations, which "
            'initial_state="p0" reads: load it into a model with initial_state="data", or collect it with '
            'initial_state="p0".'
        )
    faults.check_buffer_finite(buffer, path)


def finite_parameters(
    load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | TensorDict, device: Any
) -> dict[str, Any]:
    """
    The parameters that ``set_parameters`` is given, read from their zip where they are in one; refused, naming the
    key, where a tensor (a weight, a running statistic, an optimizer's state) holds NaN or inf.

    :raises InvalidParametersError: For a tensor that holds NaN or inf.
    """
    if isinstance(load_path_or_dict, dict):
        parameters = load_path_or_dict
    else:
        _, parameters, _ = load_from_zip_file(load_path_or_dict, device=device, load_data=False)
    for name, state in parameters.items():
        for key, tensor in _tensors(state, name):
            if tensor.is_floating_point() and not bool(th.isfinite(tensor).all()):
                raise InvalidParametersError(
                    f"The parameters to set hold NaN or inf in {key}: set finite ones (this model was left as it was)."
                )
    return parameters


def _tensors(state: Any, key: str) -> Iterator[tuple[str, th.Tensor]]:
    """Every tensor of a (nested) state dict, with its key path."""
    if th.is_tensor(state):
        yield key, state
    elif isinstance(state, dict):
        for name, value in state.items():
            yield from _tensors(value, f"{key}[{name!r}]")
    elif isinstance(state, (list, tuple)):
        for index, value in enumerate(state):
            yield from _tensors(value, f"{key}[{index}]")


@contextmanager
def restored_on_error(model: OffPolicyAlgorithm, source: Any) -> Iterator[None]:
    """
    Inside the block, a failure to load state dicts into ``model`` (a wrong key or shape) restores every state dict
    that was loaded so far, and is raised as an error that names ``source`` and torch's keys.

    :raises InvalidParametersError: For parameters that do not fit ``model``: a ``RuntimeError`` as torch's and
        SB3's callers expect (SB3's ``load`` then shows its message), and a ``ValueError`` as SB3's own.
    """
    names = model._get_torch_save_params()[0]
    saved = {name: copy.deepcopy(_attribute(model, name).state_dict()) for name in names}
    try:
        yield
    except (RuntimeError, ValueError, KeyError) as error:
        for name, state in saved.items():
            _attribute(model, name).load_state_dict(state)
        where = "the given dict" if isinstance(source, dict) else repr(source)
        raise InvalidParametersError(
            f"The parameters in {where} do not fit this model (it was left as it was): {error}"
        ) from error


def _attribute(model: Any, name: str) -> Any:
    for part in name.split("."):
        model = getattr(model, part)
    return model


class SEMDICEFiles(AtomicSave, OffPolicyAlgorithm):
    """
    SB3's off-policy algorithm with SEMDICE's reading and writing of model zips and replay buffers: a write that
    fails midway leaves the file that was there as it was, and what cannot be read, or does not fit the model, gets
    an error naming the file or the key and leaves the model as it was.
    """

    initial_state: str

    def load_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase, truncate_last_traj: bool = True) -> None:
        """
        SB3's ``load_replay_buffer`` (also after ``del model.replay_buffer``), with an error naming the file when it
        is missing, cut short or corrupted, or holds a buffer this model cannot learn from
        (:func:`check_loaded_replay_buffer`); a file that is refused leaves the model's own buffer in place.
        Arguments as in :meth:`stable_baselines3.common.off_policy_algorithm.OffPolicyAlgorithm.load_replay_buffer`.
        """
        name = replay_buffer_file(path)
        # SB3's tests delete the attribute before loading: then there is no buffer to put back.
        had_buffer = hasattr(self, "replay_buffer")
        previous = self.replay_buffer if had_buffer else None
        try:
            with unreadable_pickle_named(name):
                super().load_replay_buffer(path, truncate_last_traj)
            check_loaded_replay_buffer(self, path)
        except Exception:
            if had_buffer:
                self.replay_buffer = previous
            else:
                vars(self).pop("replay_buffer", None)
            raise

    def save_replay_buffer(self, path: str | pathlib.Path | io.BufferedIOBase) -> None:
        """SB3's ``save_replay_buffer``; a write that fails midway leaves the file that was there as it was."""
        save_atomically(super().save_replay_buffer, path, suffix="pkl")

    @classmethod
    def load(
        cls: type[SelfSEMDICEFiles],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfSEMDICEFiles:
        """
        SB3's ``load``, with a clear error naming the file when it is missing, truncated or corrupted, lacks ``data``
        or ``policy.pth``, was saved by another algorithm (SAC, TD3, PPO, ...), or holds parameters that do not fit
        (:class:`~sb3_semdice.common.errors.InvalidParametersError`, as in ``set_parameters``). A model whose
        ``policy_kwargs`` do not name ``n_critics`` loads with the number of Q heads its weights hold. Arguments as
        in :meth:`stable_baselines3.common.base_class.BaseAlgorithm.load`.
        """
        name = repr(path) if isinstance(path, io.IOBase) else check_model_file(path)
        if "policy_kwargs" not in kwargs:
            source = path if isinstance(path, io.IOBase) else name
            custom_objects = with_saved_head_count(source, custom_objects)
        try:
            with unreadable_tensors_named(name):
                return super().load(path, env, device, custom_objects, print_system_info, force_reset, **kwargs)
        except InvalidParametersError as error:
            # SB3's load hands set_parameters a dict: name the file, and torch's or SB3's own words.
            raise InvalidParametersError(
                f"{name} holds parameters that do not fit the model it describes: {error.__cause__ or error}"
            ) from error

    def set_parameters(
        self, load_path_or_dict: str | TensorDict, exact_match: bool = True, device: th.device | str = "auto"
    ) -> None:
        """
        SB3's ``set_parameters``; wrong keys or shapes, and tensors that hold NaN or inf, get an error naming the key
        and change nothing.
        """
        parameters = finite_parameters(load_path_or_dict, device)
        with restored_on_error(self, load_path_or_dict):
            super().set_parameters(parameters, exact_match, device)


def with_saved_head_count(source: str | io.IOBase, custom_objects: dict[str, Any] | None) -> dict[str, Any] | None:
    """
    ``custom_objects`` plus the saved ``policy_kwargs`` with the number of Q heads that the saved weights hold, when
    those ``policy_kwargs`` do not name it: a model saved while two heads were the default (before one head was
    chosen) then loads with its two heads instead of failing on the weights' shapes.

    :param source: The model zip, a path or a seekable file object (left where it was).
    """
    if custom_objects is not None and "policy_kwargs" in custom_objects:
        return custom_objects
    start = source.tell() if isinstance(source, io.IOBase) else 0
    try:
        # SB3 passes a path or a binary file object (its open_path gives io.BufferedIOBase).
        with zipfile.ZipFile(source if isinstance(source, str) else cast(IO[bytes], source)) as archive:
            policy_kwargs = json_to_data(archive.read("data").decode()).get("policy_kwargs") or {}
            state = th.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu", weights_only=True)
    except (zipfile.BadZipFile, KeyError, ValueError, RuntimeError, pickle.UnpicklingError, EOFError):
        return custom_objects  # SB3's load reports what is wrong with the file
    finally:
        if isinstance(source, io.IOBase):
            source.seek(start)
    stacked = state.get("critic.layers.0.weight")
    n_critics = (
        stacked.shape[0]
        if stacked is not None
        else len({key.split(".")[1] for key in state if key.startswith("critic.qf")})
    )
    if "n_critics" in policy_kwargs or n_critics == 0:
        return custom_objects
    return {**(custom_objects or {}), "policy_kwargs": {**policy_kwargs, "n_critics": n_critics}}


def stack_q_network_state(state_dict: dict[str, Any], prefix: str, n_critics: int, n_layers: int) -> None:
    """
    Rewrite, in place, the keys of SB3's ``ContinuousCritic`` (``qf{i}.{2j}.weight``, [out, in]) in a critic's
    state dict as :class:`~sb3_semdice.semdice.policies.EnsembleCritic`'s (``layers.{j}.weight``, [heads, in, out]);
    a state dict of the ensemble's layout is left as it is.
    """
    if f"{prefix}qf0.0.weight" not in state_dict:
        return
    for position in range(n_layers):
        weights, biases = [], []
        for index in range(n_critics):
            weights.append(state_dict.pop(f"{prefix}qf{index}.{2 * position}.weight").t())
            biases.append(state_dict.pop(f"{prefix}qf{index}.{2 * position}.bias").unsqueeze(0))
        state_dict[f"{prefix}layers.{position}.weight"] = th.stack(weights)
        state_dict[f"{prefix}layers.{position}.bias"] = th.stack(biases)


def ensemble_optimizer_state(
    n_leading: int, n_critics: int, n_layers: int, optimizer: th.optim.Optimizer, state_dict: dict[str, Any]
) -> dict[str, Any]:
    """
    An optimizer state dict saved for SB3 ``ContinuousCritic`` parameters (the extractor's
    ``n_leading`` ones, then per head per layer a weight and a bias) mapped onto
    :class:`~sb3_semdice.semdice.policies.EnsembleCritic`'s (the extractor's, then per layer a stacked weight and
    bias); any other state dict is returned unchanged. The critic optimizer's load-state-dict pre-hook.
    """
    if len(state_dict["param_groups"]) != 1:
        return state_dict
    (group,) = state_dict["param_groups"]
    ids, state = group["params"], state_dict["state"]
    if len(ids) != n_leading + 2 * n_critics * n_layers:
        return state_dict
    # With one head both layouts list the same parameters; only SB3's weights are 2-d.
    first = state.get(ids[n_leading], {})
    if n_critics == 1 and not any(th.is_tensor(value) and value.dim() == 2 for value in first.values()):
        return state_dict
    new_state = {position: state[ids[position]] for position in range(n_leading) if ids[position] in state}
    for position in range(n_layers):
        for kind in (0, 1):  # weight, bias
            members = [
                state.get(ids[n_leading + 2 * (index * n_layers + position) + kind]) for index in range(n_critics)
            ]
            if all(member is not None for member in members):
                new_state[n_leading + 2 * position + kind] = {
                    name: _stack_per_parameter([member[name] for member in members], is_weight=kind == 0)
                    for name in members[0]
                }
    return {"state": new_state, "param_groups": [{**group, "params": list(range(n_leading + 2 * n_layers))}]}


def _stack_per_parameter(values: list[Any], is_weight: bool) -> Any:
    """One optimizer statistic of the heads' layers stacked as the ensemble's; a scalar (Adam's step) is shared."""
    if not th.is_tensor(values[0]) or values[0].dim() == 0:
        return values[0]
    return th.stack([value.t() if is_weight else value.unsqueeze(0) for value in values])
