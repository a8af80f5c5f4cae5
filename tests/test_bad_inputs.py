"""Malformed inputs, as a new user or a careful tester types them: each gets a clear error (its type, and a message
naming the parameter or the file), and runs that would do nothing say so. See issue 15."""

import math
import os
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO, SAC, TD3
from stable_baselines3.common.env_util import make_vec_env

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice import SEMDICE
from sb3_semdice.evaluation import EntropyEvalCallback, state_entropy
from tests.helpers import EpisodeMarkerEnv

ENV = "Pendulum-v1"
TINY = dict(learning_starts=64, batch_size=32, buffer_size=1000, policy_kwargs=dict(net_arch=[8], state_net_arch=[8]))
ZOO = [sys.executable, "-m", "sb3_semdice.zoo"]
WALKER = "urlb/walker-pretrain-v0"


def _policy(**policy_kwargs):
    return dict(policy_kwargs={**TINY["policy_kwargs"], **policy_kwargs})


CONSTRUCTOR_CASES = [
    # item 2: non-finite coefficients
    (dict(alpha=math.inf), ValueError, "alpha must be > 0 and finite"),
    (dict(alpha=math.nan), ValueError, "alpha must be > 0 and finite"),
    (dict(alpha="auto_inf"), ValueError, "alpha='auto_inf' is not understood"),
    (dict(alpha=None), TypeError, "alpha must be a positive float"),
    (dict(alpha=True), TypeError, "alpha must be a positive float"),
    (dict(ent_coef=math.inf), ValueError, "ent_coef must be > 0 and finite"),
    (dict(ent_coef=math.nan), ValueError, "ent_coef must be > 0 and finite"),
    (dict(ent_coef=None), TypeError, "ent_coef must be a positive float"),
    # item 3
    (dict(gamma=0.0), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma=1.5), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma=math.nan), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(gamma="0.99"), ValueError, r"gamma must be in \(0, 1\]"),
    (dict(target_divergence=0.0), ValueError, "target_divergence must be > 0"),
    (dict(target_divergence=-0.1), ValueError, "target_divergence must be > 0"),
    (dict(target_divergence=math.inf), ValueError, "target_divergence must be > 0 and finite"),
    (dict(target_divergence="big"), TypeError, "target_divergence must be a float"),
    (dict(knn_k=2.5), TypeError, "knn_k must be an int"),
    (dict(knn_k=True), TypeError, "knn_k must be an int"),
    (dict(knn_k=0), ValueError, "knn_k must be >= 1"),
    (dict(knn_dim=True), ValueError, "knn_dim must be .* a positive int, got True"),
    (dict(knn_dim=3.0), ValueError, "knn_dim must be .* a positive int, got 3.0"),
    (dict(knn_standardize="yes"), TypeError, "knn_standardize must be a bool"),
    (dict(knn_standardize=1), TypeError, "knn_standardize must be a bool"),
    (dict(target_entropy="high"), ValueError, "target_entropy='high' is not understood"),
    (dict(target_entropy=None), TypeError, "target_entropy must be a finite float or 'auto'"),
    (dict(target_entropy=math.nan), TypeError, "target_entropy must be a finite float or 'auto'"),
    (dict(buffer_size=16), ValueError, "buffer_size=16 is smaller than batch_size=32"),
    (dict(buffer_size=1e6), TypeError, "buffer_size must be an int"),
    (dict(batch_size=32.0), TypeError, "batch_size must be an int"),
    (dict(learning_starts=-1), ValueError, "learning_starts must be >= 0"),
    (_policy(state_net_arch=[]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=[8, "8"]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=8), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(state_net_arch=[8, 0]), TypeError, "state_net_arch must be a non-empty list of positive ints"),
    (_policy(actor_std=-1.0), ValueError, "actor_std must be > 0"),
    (_policy(actor_std="0.2"), TypeError, "actor_std must be a positive float"),
    (_policy(actor_std=math.inf), TypeError, "actor_std must be a positive float"),
    (_policy(n_critics=0), ValueError, "n_critics must be an int >= 1"),
    (_policy(n_critics=1.5), ValueError, "n_critics must be an int >= 1"),
]


@pytest.mark.parametrize(("kwargs", "error", "message"), CONSTRUCTOR_CASES)
def test_constructor_refuses(kwargs, error, message):
    with pytest.raises(error, match=message):
        SEMDICE("MlpPolicy", ENV, **{**TINY, **kwargs})


class _DiscreteActionEnv(EpisodeMarkerEnv):
    def __init__(self, action_space: spaces.Space):
        super().__init__()
        self.action_space = action_space


@pytest.mark.parametrize("action_space", [spaces.Discrete(3), spaces.MultiDiscrete([2, 3])])
@pytest.mark.parametrize("init_setup_model", [True, False])
def test_unsupported_action_spaces_are_refused_in_init(action_space, init_setup_model):
    with pytest.raises(ValueError, match=r"continuous \(Box\) action space.*sb3_semdice.tabular"):
        SEMDICE("MlpPolicy", _DiscreteActionEnv(action_space), _init_setup_model=init_setup_model, **TINY)


def test_small_learning_starts_warns():
    with pytest.warns(UserWarning, match="learning_starts=10 is below batch_size=32"):
        SEMDICE("MlpPolicy", ENV, **{**TINY, "learning_starts": 10})


def test_learn_without_any_update_warns():
    model = SEMDICE("MlpPolicy", ENV, **{**TINY, "learning_starts": 100})
    with pytest.warns(
        UserWarning, match="total_timesteps=50 ends at env step 50, before any update.*learning_starts=100"
    ):
        model.learn(50)
    assert model._n_updates == 0
    # Continued: 50 + 50 steps still stop at learning_starts.
    with pytest.warns(UserWarning, match="ends at env step 100"):
        model.learn(50, reset_num_timesteps=False)


@pytest.fixture(scope="module")
def model_files(tmp_path_factory) -> Path:
    """A SEMDICE zip, the zips of SAC, TD3 and PPO, and broken copies of the SEMDICE zip."""
    folder = tmp_path_factory.mktemp("models")
    SEMDICE("MlpPolicy", ENV, **TINY).save(folder / "semdice.zip")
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


class _ConstantEnv(gym.Env):
    """The same observation at every step."""

    observation_space = spaces.Box(-1, 1, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (dict(k=0), ValueError, "k must be >= 1"),
        (dict(k=2.5), TypeError, "k must be an int"),
        (dict(k=True), TypeError, "k must be an int"),
        (dict(n_states=100.0), TypeError, "n_states must be an int"),
        (dict(n_states=5, k=5), ValueError, "n_states=5 must exceed k=5"),
        (dict(scale="pendulum"), ValueError, "Unknown scale 'pendulum'"),
        (dict(scale=None), ValueError, "No shipped entropy scale for environment 'Pendulum-v1'"),
        (dict(model="randomly"), TypeError, "model must be an SB3 model .*, got 'randomly'"),
        (dict(env=make_vec_env(ENV)), TypeError, "not a VecEnv"),
        (dict(env=3), TypeError, "The environment must be a gymnasium.Env or an environment id, got int"),
    ],
)
def test_state_entropy_refuses(kwargs, error, message):
    with pytest.raises(error, match=message):
        state_entropy(**{"model": None, "env": ENV, "n_states": 100, "k": 3, "scale": "none", **kwargs})


def test_identical_states_get_a_clear_error():
    env = gym.wrappers.TimeLimit(_ConstantEnv(), max_episode_steps=50)
    with pytest.raises(ValueError, match="50 of the 50 states are one and the same, more than k=3"):
        state_entropy(None, env, n_states=50, k=3, scale="none")


def test_state_entropy_leaves_global_random_streams_alone():
    model = SAC("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8]), seed=0)
    np.random.seed(0)
    th.manual_seed(0)
    expected = np.random.rand(3), th.rand(3)
    np.random.seed(0)
    th.manual_seed(0)
    state_entropy(model, ENV, n_states=200, k=3, scale="none", seed=1)
    assert np.array_equal(np.random.rand(3), expected[0]) and th.equal(th.rand(3), expected[1])


def test_state_entropy_from_threads_matches_a_serial_call():
    model = SAC("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8]), seed=0)
    kwargs = dict(n_states=400, k=3, scale="none", seed=0)
    serial = state_entropy(model, ENV, **kwargs)
    start = threading.Barrier(3)
    results = []

    def measure():
        start.wait()
        results.append(state_entropy(model, ENV, **kwargs))

    threads = [threading.Thread(target=measure) for _ in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert results == [serial] * 3


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        # item 7: at construction, not eval_freq steps into training
        (dict(env_id=ENV), ValueError, "No shipped entropy scale for environment 'Pendulum-v1'"),
        (dict(env_id=WALKER, scale="walkers"), ValueError, "Unknown scale 'walkers'"),
        (dict(env_id=WALKER, eval_freq=0), ValueError, "eval_freq must be an int >= 1"),
        (dict(env_id=WALKER, k=0), ValueError, "k must be >= 1"),
        (dict(env_id=WALKER, n_states=10, k=12), ValueError, "n_states=10 must exceed k=12"),
        (dict(eval_env=make_vec_env(ENV), scale="none"), TypeError, "not a VecEnv"),
    ],
)
def test_entropy_callback_refuses_at_construction(kwargs, error, message):
    with pytest.raises(error, match=message):
        EntropyEvalCallback(**kwargs)


def _zoo(*args: str, cwd: Path, **env_vars: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable", **env_vars}
    return subprocess.run([*ZOO, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=180)


def _assert_one_line_error(result: subprocess.CompletedProcess, message: str) -> None:
    assert result.returncode != 0
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    last_line = result.stderr.strip().splitlines()[-1]
    assert last_line.startswith("semdice-zoo ") and message in last_line, result.stderr[-3000:]


@pytest.fixture(scope="module")
def untrained_walker(tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """``semdice-zoo train`` for fewer steps than learning_starts: the folder, and what the command printed."""
    folder = tmp_path_factory.mktemp("zoo")
    result = _zoo(
        "train", "--algo", "semdice", "--env", WALKER, "-n", "50", "-f", "logs", "--eval-freq", "-1", "--num-threads", "1",
        "--hyperparams", "learning_starts:100", "batch_size:32", "buffer_size:1000",
        "policy_kwargs:dict(net_arch=[8],state_net_arch=[8])", cwd=folder,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-3000:]
    return folder, result


def test_zoo_train_without_any_update_warns(untrained_walker):
    _, result = untrained_walker
    assert "total_timesteps=50 ends at env step 50, before any update" in result.stderr
    assert "learning_starts=100" in result.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["train", "--algo", "semdice", "--env", ENV, "-n", "10", "--hyperparams", "gamma:1.5"],
            "gamma must be in (0, 1], got 1.5",
        ),
        (["train", "--algo", "semdice", "--env", "NoSuchEnv-v0", "-n", "10"], "NoSuchEnv-v0 not found"),
        (
            ["train", "--algo", "sac", "--env", ENV, "-n", "10", "--pretrained", "missing.zip"],
            "--pretrained missing.zip: no such file",
        ),
        (
            ["enjoy", "--algo", "semdice", "--env", ENV, "-f", "no_logs", "--no-render"],
            "no_logs/semdice folder was not found",
        ),
    ],
)
def test_zoo_user_errors_are_one_line(tmp_path, args, message):
    _assert_one_line_error(_zoo(*args, cwd=tmp_path), message)


def test_zoo_record_video_without_opengl_advises_mujoco_gl_egl(untrained_walker):
    folder, _ = untrained_walker
    result = _zoo(
        "record_video", "--algo", "semdice", "--env", WALKER, "-f", "logs", "-n", "5", "-o", "videos", cwd=folder
    )
    _assert_one_line_error(result, "MUJOCO_GL=disable gives none")
    assert "Set MUJOCO_GL=egl" in result.stderr


def test_zoo_enjoy_without_a_display_advises_no_render(untrained_walker):
    folder, _ = untrained_walker
    env = {name: value for name, value in os.environ.items() if name not in ("DISPLAY", "WAYLAND_DISPLAY")}
    command = [*ZOO, "enjoy", "--algo", "semdice", "--env", WALKER, "-f", "logs", "-n", "5"]
    result = subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True, timeout=180)
    _assert_one_line_error(result, "pass --no-render")
