"""
Saving and loading: models give the same actions after a round trip, files that cannot be loaded get an error
naming them, replay buffers that a model cannot learn from are refused, and models saved by earlier layouts (SB3's
per-head critic, two Q heads by default) load with their weights and optimizer state.
"""

import copy
import io
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common import save_util
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.save_util import load_from_zip_file, save_to_zip_file

from sb3_semdice import SEMDICE
from sb3_semdice.semdice import SEMDICEPolicy
from tests.helpers import ARCH, FAST, MINIMAL, TINY, policy_parameters

ENV = "Pendulum-v1"


def test_save_load_gives_the_same_actions(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", alpha="auto", ent_coef=0.1, **TINY).learn(128)
    model.save(tmp_path / "semdice.zip")
    loaded = SEMDICE.load(tmp_path / "semdice.zip", device="cpu")
    observations = np.random.default_rng(0).uniform(-1, 1, (50, 3)).astype(np.float32)
    np.testing.assert_array_equal(
        model.predict(observations, deterministic=True)[0], loaded.predict(observations, deterministic=True)[0]
    )
    assert th.equal(policy_parameters(model), policy_parameters(loaded))
    assert loaded.log_alpha.item() == pytest.approx(model.log_alpha.item())
    assert float(loaded.policy.distance_rms.rms) == pytest.approx(float(model.policy.distance_rms.rms))
    loaded.set_env(make_vec_env("Pendulum-v1", n_envs=1))
    loaded.learn(70, reset_num_timesteps=False)


@pytest.fixture(scope="module")
def model_files(tmp_path_factory) -> Path:
    """A SEMDICE zip, the zips of SAC, TD3 and PPO, and broken copies of the SEMDICE zip."""
    folder = tmp_path_factory.mktemp("models")
    SEMDICE("MlpPolicy", ENV, **MINIMAL).save(folder / "semdice.zip")
    # SB3 writes into policy_kwargs: a fresh dict each.
    SAC("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(folder / "sac.zip")
    TD3("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8])).save(folder / "td3.zip")
    PPO("MlpPolicy", ENV, n_steps=64, batch_size=64, policy_kwargs=dict(net_arch=[8])).save(folder / "ppo.zip")
    whole = (folder / "semdice.zip").read_bytes()
    (folder / "truncated.zip").write_bytes(whole[: len(whole) // 2])
    # Flip the bytes of the first member's data: its CRC no longer matches.
    corrupted = bytearray(whole)
    corrupted[100:400] = bytes(b ^ 0xFF for b in corrupted[100:400])
    (folder / "corrupted.zip").write_bytes(bytes(corrupted))
    (folder / "text.zip").write_text("not a zip")
    with zipfile.ZipFile(folder / "semdice.zip") as source:
        members = {name: source.read(name) for name in source.namelist()}
    with zipfile.ZipFile(folder / "no_policy.zip", "w") as target:
        for name, content in members.items():
            if name != "policy.pth":
                target.writestr(name, content)
    with zipfile.ZipFile(folder / "garbage_policy.zip", "w") as target:
        for name, content in members.items():
            target.writestr(name, b"\x80\x04 not a tensor file" if name == "policy.pth" else content)
    return folder


@pytest.mark.parametrize(
    ("file", "error", "message"),
    [
        ("sac.zip", ValueError, "sac.zip holds a model saved by SAC, not SEMDICE"),
        ("td3.zip", ValueError, "td3.zip holds a model saved by TD3 or DDPG, not SEMDICE"),
        ("ppo.zip", ValueError, "ppo.zip holds a model saved by PPO, not SEMDICE"),
        ("truncated.zip", ValueError, "truncated.zip is not a whole SB3 model zip.*truncated"),
        ("corrupted.zip", ValueError, "corrupted.zip cannot be read as a model zip.*corrupted"),
        ("text.zip", ValueError, "text.zip cannot be read as a model zip"),
        ("no_policy.zip", ValueError, "no_policy.zip is not a whole SB3 model zip: it has no policy.pth"),
        ("garbage_policy.zip", ValueError, "garbage_policy.zip holds a tensor file that cannot be read"),
        ("missing.zip", FileNotFoundError, "No SEMDICE model at .*missing.zip"),
    ],
)
def test_load_names_the_file(model_files, file, error, message):
    with pytest.raises(error, match=message) as raised:
        SEMDICE.load(model_files / file)
    # Not torch's advice about weights_only, which points the wrong way.
    assert "weights_only" not in str(raised.value)


def test_load_still_reads_a_good_file(model_files):
    assert isinstance(SEMDICE.load(model_files / "semdice", buffer_size=1), SEMDICE)


def test_buffer_without_first_observations_is_refused_by_p0(tmp_path):
    data_model = SEMDICE("MlpPolicy", "Pendulum-v1", initial_state="data", **TINY)
    data_model.learn(70)
    data_model.save_replay_buffer(tmp_path / "buffer.pkl")
    p0_model = SEMDICE("MlpPolicy", "Pendulum-v1", initial_state="p0", **TINY)
    previous = p0_model.replay_buffer
    with pytest.raises(ValueError, match="without the episodes' first observations"):
        p0_model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert p0_model.replay_buffer is previous


def _old_layout(state: dict[str, th.Tensor], prefix: str = "critic.") -> dict[str, th.Tensor]:
    """A policy state dict as SEMDICE saved it with SB3's ContinuousCritic: ``critic.qf{i}.{2j}.weight`` [out, in]."""
    old = {}
    for key, value in state.items():
        if not key.startswith(f"{prefix}layers."):
            old[key] = value
            continue
        position, kind = key[len(f"{prefix}layers.") :].split(".")
        for index, member in enumerate(value):
            old[f"{prefix}qf{index}.{2 * int(position)}.{kind}"] = (
                member.t().clone() if kind == "weight" else member[0].clone()
            )
    return old


def _old_optimizer_layout(state_dict: dict, n_critics: int, n_layers: int) -> dict:
    """A critic optimizer's state as SB3's ContinuousCritic parameters (per head per layer) had it."""
    state = {}
    for position in range(n_layers):
        for kind in (0, 1):
            for index in range(n_critics):
                stats = state_dict["state"][2 * position + kind]
                state[2 * (index * n_layers + position) + kind] = {
                    name: value if value.dim() == 0 else (value[index].t() if kind == 0 else value[index, 0]).clone()
                    for name, value in stats.items()
                }
    (group,) = state_dict["param_groups"]
    return {"state": state, "param_groups": [{**group, "params": list(range(2 * n_critics * n_layers))}]}


@pytest.mark.parametrize("n_critics", [1, 2])
def test_model_saved_with_sb3_critic_loads(tmp_path, n_critics):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs={**ARCH, "n_critics": n_critics}, **FAST)
    model.learn(50)
    model.save(tmp_path / "new.zip")
    data, params, variables = load_from_zip_file(tmp_path / "new.zip")
    n_layers = len(model.critic.layers)
    params["policy"] = _old_layout(params["policy"])
    params["critic.optimizer"] = _old_optimizer_layout(params["critic.optimizer"], n_critics, n_layers)
    assert "critic.qf0.0.weight" in params["policy"] and "critic.layers.0.weight" not in params["policy"]
    save_to_zip_file(tmp_path / "old.zip", data=data, params=params, pytorch_variables=variables)

    loaded = SEMDICE.load(tmp_path / "old.zip")

    for key, value in model.policy.state_dict().items():
        th.testing.assert_close(loaded.policy.state_dict()[key], value, atol=0, rtol=0, msg=key)
    saved, converted = model.critic.optimizer.state_dict(), loaded.critic.optimizer.state_dict()
    assert converted["param_groups"] == saved["param_groups"]
    assert converted["state"].keys() == saved["state"].keys()
    for index, stats in saved["state"].items():
        for name, value in stats.items():
            th.testing.assert_close(converted["state"][index][name], value, atol=0, rtol=0)
    # A model saved after the change loads as it was.
    assert SEMDICE.load(tmp_path / "new.zip").critic.optimizer.state_dict()["param_groups"] == saved["param_groups"]


@pytest.mark.parametrize("sb3_layout", [False, True])
def test_model_saved_while_two_heads_were_the_default_loads_with_two(tmp_path, sb3_layout):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs={**ARCH, "n_critics": 2}, **FAST).learn(50)
    # Such a model's policy_kwargs never named n_critics: its two heads came from the default of the time.
    del model.policy_kwargs["n_critics"]
    model.save(tmp_path / "saved.zip")
    if sb3_layout:
        data, params, variables = load_from_zip_file(tmp_path / "saved.zip")
        params["policy"] = _old_layout(params["policy"])
        params["critic.optimizer"] = _old_optimizer_layout(params["critic.optimizer"], 2, len(model.critic.layers))
        save_to_zip_file(tmp_path / "saved.zip", data=data, params=params, pytorch_variables=variables)
    with open(tmp_path / "saved.zip", "rb") as file:
        file.seek(0)
        from_file = SEMDICE.load(file)
    for loaded in (SEMDICE.load(tmp_path / "saved.zip"), from_file):
        assert loaded.critic.n_critics == 2 and loaded.policy_kwargs["n_critics"] == 2
        for key, value in model.policy.state_dict().items():
            th.testing.assert_close(loaded.policy.state_dict()[key], value, atol=0, rtol=0, msg=key)
    # policy_kwargs that name the head count are taken as they are.
    assert (
        SEMDICE.load(
            tmp_path / "saved.zip", custom_objects={"policy_kwargs": {**ARCH, "n_critics": 2}}
        ).critic.n_critics
        == 2
    )


class CustomPolicy(SEMDICEPolicy):
    """A user's policy subclass, defined outside the package."""


def test_model_with_a_custom_policy_class_saves_and_loads(tmp_path):
    model = SEMDICE(CustomPolicy, ENV, **MINIMAL)
    model.save(tmp_path / "custom")
    loaded = SEMDICE.load(tmp_path / "custom")
    assert type(loaded.policy) is CustomPolicy
    assert th.equal(policy_parameters(model), policy_parameters(loaded))


def test_save_names_the_file_as_sb3_does_and_writes_file_objects(tmp_path):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    model.save(tmp_path / "model")
    model.save(str(tmp_path / "model.v1"))
    model.save_replay_buffer(tmp_path / "buffer")
    buffer = io.BytesIO()
    model.save(buffer)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["buffer.pkl", "model.v1", "model.zip"]
    buffer.seek(0)
    assert isinstance(SEMDICE.load(buffer), SEMDICE)


def _fail_midway(monkeypatch, module, name: str) -> None:
    """Make the writer ``module.name`` write a few bytes of its file, then fail, as a full disk would."""

    def write_then_fail(obj, file, *args, **kwargs):
        file.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(module, name, write_then_fail)


def test_a_failed_save_leaves_the_previous_model_file_intact(tmp_path, monkeypatch):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    model.save(tmp_path / "model")
    before = (tmp_path / "model.zip").read_bytes()
    _fail_midway(monkeypatch, save_util.th, "save")
    with pytest.raises(OSError, match="No space left"):
        model.save(tmp_path / "model")
    assert (tmp_path / "model.zip").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["model.zip"]
    monkeypatch.undo()
    assert isinstance(SEMDICE.load(tmp_path / "model"), SEMDICE)


def test_a_failed_save_replay_buffer_leaves_the_previous_file_intact(tmp_path, monkeypatch):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL).learn(70)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    before = (tmp_path / "buffer.pkl").read_bytes()
    _fail_midway(monkeypatch, save_util.pickle, "dump")
    with pytest.raises(OSError, match="No space left"):
        model.save_replay_buffer(tmp_path / "buffer.pkl")
    assert (tmp_path / "buffer.pkl").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["buffer.pkl"]


def test_a_save_stopped_by_the_file_size_limit_leaves_the_previous_file_intact(tmp_path):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    model.save(tmp_path / "model.zip")
    before = (tmp_path / "model.zip").read_bytes()
    # A larger network, whose file exceeds the limit that the smaller one's fits in.
    script = (
        "import resource, signal, sys\n"
        "from sb3_semdice import SEMDICE\n"
        "model = SEMDICE('MlpPolicy', 'Pendulum-v1', buffer_size=100, batch_size=32, learning_starts=32,\n"
        "                policy_kwargs=dict(net_arch=[256, 256], state_net_arch=[256, 256]))\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        f"resource.setrlimit(resource.RLIMIT_FSIZE, ({2 * len(before)}, {2 * len(before)}))\n"
        "model.save(sys.argv[1])\n"
    )
    result = subprocess.run([sys.executable, "-c", script, str(tmp_path / "model.zip")], capture_output=True, text=True)
    assert result.returncode != 0 and "File too large" in result.stderr
    assert (tmp_path / "model.zip").read_bytes() == before
    assert sorted(path.name for path in tmp_path.iterdir()) == ["model.zip"]


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda params: params["policy"].pop("actor.mu.weight"), r"Missing key.*actor\.mu\.weight"),
        (lambda params: params["policy"].update({"extra.weight": th.zeros(1)}), r"Unexpected key.*extra\.weight"),
        (
            lambda params: params["policy"].update({"actor.mu.weight": th.zeros(3, 3)}),
            r"size mismatch for actor\.mu\.weight",
        ),
        (
            lambda params: params["policy"]["nu_net.value_net.0.weight"].fill_(float("nan")),
            r"NaN or inf in policy\['nu_net\.value_net\.0\.weight'\]",
        ),
        (lambda params: params.pop("critic.optimizer"), "Names of parameters do not match"),
    ],
    ids=["missing key", "unexpected key", "shape", "nan", "missing optimizer"],
)
def test_set_parameters_names_the_key_and_leaves_the_model_unchanged(edit, message):
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    other = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    params = other.get_parameters()
    edit(params)
    before = copy.deepcopy(model.get_parameters())
    with pytest.raises(ValueError, match=message):
        model.set_parameters(params)
    after = model.get_parameters()
    assert after.keys() == before.keys()
    for key, value in before["policy"].items():
        assert th.equal(after["policy"][key], value), key
    assert after["critic.optimizer"] == before["critic.optimizer"]


def test_set_parameters_from_a_zip_names_the_file(tmp_path):
    SEMDICE("MlpPolicy", ENV, **{**MINIMAL, "policy_kwargs": dict(net_arch=[16], state_net_arch=[8])}).save(
        tmp_path / "wider.zip"
    )
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    before = policy_parameters(model)
    with pytest.raises(ValueError, match=r"(?s)wider\.zip.*do not fit this model.*size mismatch for actor"):
        model.set_parameters(str(tmp_path / "wider.zip"))
    assert th.equal(policy_parameters(model), before)


@pytest.mark.parametrize(
    ("env", "n_envs", "message"),
    [
        (
            "MountainCarContinuous-v0",
            1,
            r"Cannot load the replay buffer in .*buffer\.pkl into this model: the observation spaces differ "
            r"\(this model has Box\(.*\(3,\).*, the replay buffer has Box\(.*\(2,\)",
        ),
        (ENV, 2, r"buffer\.pkl holds a replay buffer of 2 envs, but this model steps 1"),
    ],
)
def test_replay_buffer_of_another_env_is_refused(tmp_path, env, n_envs, message):
    other = SEMDICE("MlpPolicy", make_vec_env(env, n_envs=n_envs), **MINIMAL)
    other.save_replay_buffer(tmp_path / "buffer.pkl")
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    previous = model.replay_buffer
    with pytest.raises(ValueError, match=message):
        model.load_replay_buffer(tmp_path / "buffer.pkl")
    assert model.replay_buffer is previous


def test_a_pickle_that_is_no_replay_buffer_leaves_the_buffer_in_place(tmp_path):
    save_util.save_to_pkl(tmp_path / "not_a_buffer.pkl", {"observations": []})
    model = SEMDICE("MlpPolicy", ENV, **MINIMAL)
    previous = model.replay_buffer
    with pytest.raises(AssertionError, match="must inherit from ReplayBuffer"):
        model.load_replay_buffer(tmp_path / "not_a_buffer.pkl")
    assert model.replay_buffer is previous


def test_loading_a_missing_replay_buffer_names_the_path_as_given(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **MINIMAL)
    with pytest.raises(FileNotFoundError, match=r"No replay buffer at '.*buffer.pkl' \(nor at '.*buffer.pkl.pkl'\)"):
        model.load_replay_buffer(tmp_path / "buffer.pkl")
