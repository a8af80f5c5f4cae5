"""
SEMDICE as a member of SB3's family: what SB3's callers rely on behaves as in SAC (the exceptions they catch, a
replay buffer loaded after ``del model.replay_buffer``, small batches that warn and train), SAC's arguments for what
SEMDICE lacks get an error naming the argument and the reason, the remaining unclear inputs get an error or a warning
naming the argument or the file, and every check that two things share their spaces words it alike.
"""

import errno
import json
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common import save_util
from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file
from tqdm import tqdm

from sb3_semdice import SEMDICE
from sb3_semdice.common.errors import InvalidParametersError, SpaceMismatchError
from sb3_semdice.common.spaces import check_same_spaces, space_differences
from sb3_semdice.evaluation import state_entropy
from sb3_semdice.experiments.grid import GridRun, load_json, run_grid
from sb3_semdice.finetune import WarmStart, make_finetune_model
from tests.helpers import MINIMAL

ENV = "Pendulum-v1"
OTHER_ENV = "MountainCarContinuous-v0"


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    """A trained model's zip and replay buffer, and the folder they are in."""
    folder = tmp_path_factory.mktemp("saved")
    model = SEMDICE("MlpPolicy", ENV, seed=0, **MINIMAL).learn(80)
    model.save(folder / "model.zip")
    model.save_replay_buffer(folder / "buffer.pkl")
    return folder


# SB3's exceptions


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda params: params["policy"].pop("actor.mu.weight"), r"Missing key.*actor\.mu\.weight"),
        (lambda params: params.pop("critic.optimizer"), r"Names of parameters do not match.*critic\.optimizer"),
    ],
    ids=["missing key", "missing module"],
)
def test_set_parameters_with_a_missing_key_raises_what_sb3_callers_catch(edit, message):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    params = SEMDICE("MlpPolicy", ENV, **MINIMAL).get_parameters()
    edit(params)
    # SB3's tests expect RuntimeError (torch's load_state_dict), and SB3 raises ValueError for a missing module.
    with pytest.raises(RuntimeError, match=message) as raised:
        model.set_parameters(params, exact_match=True)
    assert isinstance(raised.value, ValueError) and isinstance(raised.value, InvalidParametersError)


def test_load_shows_the_missing_key_and_the_file_not_a_key_error(saved, tmp_path):
    data, params, variables = load_from_zip_file(saved / "model.zip")
    params["policy"].pop("actor.mu.weight")
    save_to_zip_file(tmp_path / "broken.zip", data=data, params=params, pytorch_variables=variables)
    # SB3's load answers a plain ValueError from set_parameters with KeyError: 'policy.optimizer'.
    message = r"(?s)broken\.zip holds parameters.*Missing key.*actor\.mu\.weight"
    with pytest.raises(InvalidParametersError, match=message):
        SEMDICE.load(tmp_path / "broken.zip")


def test_load_replay_buffer_after_deleting_the_attribute(saved):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    del model.replay_buffer
    with pytest.raises(AttributeError):
        model.replay_buffer  # noqa: B018
    model.load_replay_buffer(saved / "buffer.pkl")
    assert model.replay_buffer.size() == 80


def test_a_refused_replay_buffer_after_deleting_the_attribute_leaves_none(saved, tmp_path):
    raw = (saved / "buffer.pkl").read_bytes()
    (tmp_path / "cut.pkl").write_bytes(raw[: len(raw) // 2])
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    del model.replay_buffer
    with pytest.raises(ValueError, match=r"cut\.pkl cannot be read"):
        model.load_replay_buffer(tmp_path / "cut.pkl")
    assert not hasattr(model, "replay_buffer")


# Small batches


def _neighbour_counts(model: SEMDICE) -> list[int]:
    """Record the k that each update's k-NN density is asked for."""
    counts: list[int] = []
    estimate = model.policy.knn_log_density

    def recording(flat_obs, k, *args):
        counts.append(k)
        return estimate(flat_obs, k, *args)

    model.policy.knn_log_density = recording
    return counts


def test_a_batch_not_above_knn_k_warns_and_trains_with_knn_k_capped():
    with pytest.warns(UserWarning, match=r"batch_size=4 is not above knn_k=6: knn_k is capped at batch_size - 1 = 3"):
        model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "batch_size": 4, "learning_starts": 20})
    counts = _neighbour_counts(model)
    before = model.policy.parameters_to_vector()
    model.learn(40)
    assert model._n_updates == 20 and set(counts) == {3}
    after = model.policy.parameters_to_vector()
    assert np.all(np.isfinite(after)) and not np.array_equal(before, after)
    assert model.knn_k == 6  # the argument as given, saved as given


def test_a_batch_of_one_state_warns_and_trains_on_a_flat_density():
    with pytest.warns(UserWarning, match=r"batch_size=1 is not above knn_k=6: a batch of one state has no neighbour"):
        model = SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "batch_size": 1, "learning_starts": 20})
    counts = _neighbour_counts(model)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no torch warning about the std of one value either
        model.learn(40)
    assert model._n_updates == 20 and counts == []
    assert np.all(np.isfinite(model.policy.parameters_to_vector()))
    assert model.logger.name_to_value["train/log_density_std"] == 0.0


def test_loading_with_a_small_batch_warns(saved):
    with pytest.warns(UserWarning, match="batch_size=3 is not above knn_k=6: knn_k is capped at batch_size - 1 = 2"):
        model = SEMDICE.load(saved / "model.zip", batch_size=3)
    assert model.batch_size == 3


def test_intrinsic_dimension_needs_batches_of_three():
    with pytest.raises(ValueError, match=r'knn_dim="intrinsic" .* batch_size=2 .* set batch_size >= 3'):
        SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "batch_size": 2, "knn_dim": "intrinsic"})


# SAC's arguments for what SEMDICE lacks


@pytest.mark.parametrize("tau", [0.005, 0.0, "0.01", True])
def test_tau_is_refused_because_there_is_no_target_network(tau):
    with pytest.raises(ValueError, match=rf"tau={tau!r} is refused: SEMDICE has no target network"):
        SEMDICE("MlpPolicy", ENV, tau=tau, **MINIMAL)


def test_n_steps_1_is_accepted_and_saved():
    model = SEMDICE("MlpPolicy", ENV, n_steps=1, **MINIMAL)
    assert model.n_steps == 1


@pytest.mark.parametrize("n_steps", [3, 0, 1.0])
def test_other_n_steps_are_refused_naming_the_reason(n_steps):
    with pytest.raises(ValueError, match=rf"n_steps={n_steps!r} is refused: SEMDICE learns from one-step transitions"):
        SEMDICE("MlpPolicy", ENV, n_steps=n_steps, **MINIMAL)


# Unclear or silent inputs


@pytest.mark.parametrize("cut", [0.5, 0.0], ids=["half", "empty"])
def test_a_replay_buffer_cut_short_is_named(saved, tmp_path, cut):
    raw = (saved / "buffer.pkl").read_bytes()
    (tmp_path / "cut.pkl").write_bytes(raw[: int(len(raw) * cut)])
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    previous = model.replay_buffer
    with pytest.raises(ValueError, match=r"cut\.pkl cannot be read as a replay buffer .*cut short or is corrupted"):
        model.load_replay_buffer(tmp_path / "cut.pkl")
    assert model.replay_buffer is previous


def _numpy_result(value: float, progress: tqdm) -> dict[str, object]:
    return {"mean": np.float32(value), "steps": np.int64(3), "curve": np.arange(2.0), "ok": np.bool_(True)}


def test_a_grid_run_returning_numpy_numbers_is_cached(tmp_path):
    cache = tmp_path / "runs.json"
    runs = [GridRun(f"run/{index}", f"run {index}", _numpy_result, (index + 0.5,)) for index in range(2)]
    assert run_grid(runs, cache, tqdm(disable=True)) == []
    assert load_json(cache) == {
        "run/0": {"mean": 0.5, "steps": 3, "curve": [0.0, 1.0], "ok": True},
        "run/1": {"mean": 1.5, "steps": 3, "curve": [0.0, 1.0], "ok": True},
    }
    assert json.loads(cache.read_text())["run/1"]["mean"] == 1.5


def test_optimizer_betas_that_are_not_a_pair_are_named():
    with pytest.raises(TypeError, match=r"policy_kwargs\['optimizer_kwargs'\]\['betas'\] must be a pair .* got 0\.9"):
        SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "policy_kwargs": dict(optimizer_kwargs=dict(betas=0.9))})


def test_warm_start_refuses_a_bool_initial_ent_coef():
    with pytest.raises(ValueError, match="initial_ent_coef must be a finite number > 0, not True"):
        WarmStart(initial_ent_coef=True)


def test_resuming_a_model_loaded_without_its_buffer_warns(saved):
    model = SEMDICE.load(saved / "model.zip", env=gym.make(ENV))
    with pytest.warns(UserWarning, match=r"past learning_starts=64, so the updates start at once.*load_replay_buffer"):
        model.learn(10, reset_num_timesteps=False)


def test_resuming_a_model_loaded_with_its_buffer_does_not_warn(saved):
    model = SEMDICE.load(saved / "model.zip", env=gym.make(ENV))
    model.load_replay_buffer(saved / "buffer.pkl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        model.learn(10, reset_num_timesteps=False)
    assert model.num_timesteps == 90


def test_a_failed_save_replay_buffer_names_the_path_given(tmp_path, monkeypatch):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)

    def refuse(obj, file, *args, **kwargs):
        # As the file system answers for the file being written, which is the temporary one.
        raise OSError(errno.EROFS, "Read-only file system", file.name)

    monkeypatch.setattr(save_util.pickle, "dump", refuse)
    with pytest.raises(OSError, match="Read-only file system") as raised:
        model.save_replay_buffer(tmp_path / "buffer")
    assert raised.value.filename == str(tmp_path / "buffer.pkl")
    assert ".buffer.pkl." not in str(raised.value)
    assert list(tmp_path.iterdir()) == []


# One wording for spaces that do not match


def test_space_differences_name_both_spaces_of_each_kind():
    box, other = spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (2,))
    assert space_differences("A", (box, box), "B", (box, box)) == []
    assert space_differences("A", (box, box), "B", (other, box)) == [
        f"the observation spaces differ (A has {box}, B has {other})"
    ]
    with pytest.raises(SpaceMismatchError, match=r"^Cannot do it: the action spaces differ \(A has .*\)\. Do that\.$"):
        check_same_spaces("A", (box, box), "B", (box, other), refused="Cannot do it", fix="Do that.")


def _load_buffer_of_other_spaces(tmp_path) -> None:
    SEMDICE("MlpPolicy", OTHER_ENV, **MINIMAL).save_replay_buffer(tmp_path / "buffer.pkl")
    SEMDICE("MlpPolicy", ENV, **MINIMAL).load_replay_buffer(tmp_path / "buffer.pkl")


def _evaluate_on_other_spaces(tmp_path) -> None:
    model = SAC("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8]))
    state_entropy(model, OTHER_ENV, n_states=100, scale="none")


def _fine_tune_on_other_spaces(tmp_path) -> None:
    make_finetune_model("sac", OTHER_ENV, SEMDICE("MlpPolicy", ENV, **MINIMAL))


@pytest.mark.parametrize(
    ("check", "first", "second"),
    [
        (_load_buffer_of_other_spaces, "this model", "the replay buffer"),
        (_evaluate_on_other_spaces, "the model", "the environment"),
        (_fine_tune_on_other_spaces, "the pre-trained SEMDICE model", "the SAC model's environment"),
    ],
    ids=["replay buffer", "evaluation", "hand-off"],
)
def test_every_space_check_words_a_mismatch_alike(tmp_path, check, first, second):
    pendulum, mountain_car = (gym.make(name).observation_space for name in (ENV, OTHER_ENV))
    with pytest.raises(ValueError) as raised:
        check(tmp_path)
    assert f"the observation spaces differ ({first} has {pendulum}, {second} has {mountain_car})" in str(raised.value)
