"""``python -m sb3_semdice.finetune`` and the hand-off's flags (the warm start's and ``--expansion``, which
``semdice-zoo train`` takes too), and how sb3-semdice's hyperparameter files are read."""

import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from sb3_semdice import SEMDICE
from sb3_semdice.finetune import ExpansionSAC, WarmStart, algorithm_kwargs, cli, main, read_hyperparams
from sb3_semdice.finetune.hyperparams import hyperparams_folder, shipped_conf_file
from sb3_semdice.zoo.cli import main as zoo_main
from sb3_semdice.zoo.exp_manager import SEMDICEExperimentManager
from tests.helpers import ROOT, SMALL_ARCH, pretrained_semdice

# A tiny zoo fine-tuning run on Pendulum-v1, with the pre-trained model's architecture: 30 updates in 80 steps.
ZOO_FINETUNE = [
    "train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "80", "-f", "logs", "--eval-freq", "-1", "--seed", "0",
    "--num-threads", "1",
    "--hyperparams", "learning_starts:50", "batch_size:32", "policy_kwargs:dict(net_arch=[32,32])",
]  # fmt: skip


@pytest.fixture(scope="module")
def semdice_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pretrained") / "semdice.zip"
    pretrained_semdice().save(path)
    return path


def record(monkeypatch, owner: Any, name: str, keep: Callable[[Any], Any]) -> list:
    """
    :return: a list that gets ``keep`` of each result of ``owner.name`` (as it returns it, before training can change
        the model)
    """
    original = getattr(owner, name)
    kept = []

    def recording(*args, **kwargs):
        result = original(*args, **kwargs)
        kept.append(keep(result))
        return result

    monkeypatch.setattr(owner, name, recording)
    return kept


def test_cli_end_to_end(semdice_zip, tmp_path):
    log_folder = tmp_path / "logs"
    command = [sys.executable, "-m", "sb3_semdice.finetune", "--pretrained", str(semdice_zip), "--algo", "sac"]
    command += ["--env", "Pendulum-v1", "-n", "200", "--eval-freq", "100", "--eval-episodes", "1"]
    command += ["-f", str(log_folder), "--device", "cpu", "--copy-critic"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
    result = subprocess.run(command, capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)

    assert result.returncode == 0, result.stderr
    assert "Final evaluation over 1 episodes: return -" in result.stdout
    evaluations = np.load(log_folder / "evaluations.npz")
    np.testing.assert_array_equal(evaluations["timesteps"], [100, 200])
    assert (log_folder / "progress.csv").exists()
    model = SAC.load(log_folder / "final_model.zip")
    assert model.num_timesteps == 200 and model.actor.net_arch == SMALL_ARCH


def test_cli_td3_explores_with_action_noise(semdice_zip, tmp_path, capsys):
    argv = ["--pretrained", str(semdice_zip), "--algo", "td3", "--env", "Pendulum-v1", "-n", "200"]
    main([*argv, "--eval-freq", "200", "--eval-episodes", "1", "--action-noise", "0.3", "-f", str(tmp_path)])

    assert "Final evaluation over 1 episodes" in capsys.readouterr().out
    model = TD3.load(tmp_path / "final_model.zip")
    assert model.num_timesteps == 200 and model.actor.net_arch == SMALL_ARCH
    np.testing.assert_allclose(model.action_noise._sigma, [0.3])


def test_cli_fine_tunes_by_policy_expansion_on_request(semdice_zip, tmp_path, capsys):
    argv = ["--pretrained", str(semdice_zip), "--env", "Pendulum-v1", "-n", "200", "--eval-freq", "200"]
    main([*argv, "--eval-episodes", "1", "-f", str(tmp_path), "--expansion"])

    assert "hand-off: policy expansion" in capsys.readouterr().out
    model = ExpansionSAC.load(tmp_path / "final_model.zip")
    assert model.num_timesteps == 200 and model.actor.net_arch == SMALL_ARCH
    with pytest.raises(SystemExit, match="--expansion replaces the warm start: drop --anchor, or --expansion"):
        main([*argv, "-f", str(tmp_path), "--expansion", "--anchor", "kl"])
    with pytest.raises(SystemExit, match="--no-warm-start and --expansion are two different hand-offs"):
        main([*argv, "-f", str(tmp_path), "--expansion", "--no-warm-start"])


def test_cli_warm_start_flags_reach_the_model(semdice_zip, tmp_path, monkeypatch):
    warm_starts = record(monkeypatch, cli, "make_finetune_model", lambda model: model.warm_start)
    argv = ["--pretrained", str(semdice_zip), "--env", "Pendulum-v1", "-n", "40", "--eval-freq", "40"]
    argv += ["--eval-episodes", "1", "-params", "learning_starts:50", "batch_size:32"]
    main([*argv, "-f", str(tmp_path / "defaults")])
    main([*argv, "-f", str(tmp_path / "trial"), "--trial-starts", "2", "--trial-steps", "10", "--anchor", "none"])
    main([*argv, "-f", str(tmp_path / "filtered"), "--anchor", "mean", "--q-filter"])
    # Without flags, WarmStart's own defaults, as make_finetune_model's.
    assert warm_starts == [
        WarmStart(),
        WarmStart(trial_starts=2, trial_steps=10, anchor=None),
        WarmStart(anchor="mean", q_filter=True),
    ]


def test_cli_prints_the_settings_of_the_hyperparameter_file(semdice_zip, tmp_path, capsys):
    argv = ["--pretrained", str(semdice_zip), "--algo", "td3", "--env", "Pendulum-v1", "-n", "60", "--eval-freq", "60"]
    argv += [
        "--eval-episodes",
        "1",
        "-f",
        str(tmp_path),
        "-params",
        "learning_starts:50",
        "batch_size:32",
        "--no-warm-start",
    ]
    main(argv)
    out = capsys.readouterr().out
    assert "settings (td3.yml's 'Pendulum-v1' entry, then --hyperparams; the rest SB3's defaults):" in out
    # td3.yml's learning rate, gamma and noise; the flags' learning_starts and batch size.
    assert "learning_rate=0.001" in out and "gamma=0.98" in out and "sigma=[0.1]" in out
    assert "learning_starts=50, batch_size=32" in out
    assert "architecture (the pre-trained model's; the file's policy, policy_kwargs ignored): net_arch=[32, 32]" in out
    assert "warm start: off (plain hand-off)" in out


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--anchor-weight", "-1"], "error: WarmStart anchor_weight must be a finite number >= 0, not -1.0."),
        (["--trial-starts", "-1"], "error: WarmStart trial_starts must be an int >= 0, not -1."),
        (["--q-filter"], "error: --q-filter decides where the anchor applies, and this hand-off has none"),
        (["--anchor", "none", "--q-filter"], "error: --q-filter decides where the anchor applies, and this hand-off"),
        (
            ["--no-warm-start", "--anchor", "kl", "--no-policy-warmup"],
            "error: --no-warm-start turns the warm start off: drop --no-policy-warmup, --anchor, or --no-warm-start.",
        ),
        (
            ["--expansion", "--algo", "td3", "--copy-critic"],
            "error: --expansion is built on SAC, not --algo td3: pass --algo sac. --expansion trains its own critic: "
            "drop --copy-critic.",
        ),
        (
            ["-params", "unknown_setting:1"],
            "error: SAC has no argument unknown_setting (from -params/--hyperparams): remove it, or check its spelling",
        ),
        (["-conf", "missing.yml"], "error: No hyperparameter file missing.yml"),
    ],
)
def test_cli_user_errors_are_one_line(semdice_zip, flags, message):
    command = [sys.executable, "-m", "sb3_semdice.finetune", "--pretrained", str(semdice_zip), "--env", "Pendulum-v1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
    result = subprocess.run([*command, *flags], capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert result.returncode == 1
    assert result.stderr.strip().splitlines() == [result.stderr.strip()] and result.stderr.startswith(message)


def test_zoo_train_warm_starts_from_the_pretrained_model(semdice_zip, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    zoo_main([*ZOO_FINETUNE, "--pretrained", str(semdice_zip), "--critic-warmup-steps", "20"])
    assert "Warm start: WarmStart(policy_warmup=True, critic_warmup_steps=20," in capsys.readouterr().out
    run_dir = tmp_path / "logs" / "sac" / "Pendulum-v1_1"
    model = SAC.load(run_dir / "Pendulum-v1.zip", buffer_size=1)
    # 30 updates, 20 of them critic-only: the actor moved only in the last 10.
    assert model._n_updates == 30
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["warm_start"] == {**asdict(WarmStart()), "critic_warmup_steps": 20}


def test_zoo_train_warm_start_flags_reach_the_model(semdice_zip, tmp_path, monkeypatch):
    warm_starts = record(
        monkeypatch, SEMDICEExperimentManager, "setup_experiment", lambda results: results[0].warm_start
    )
    monkeypatch.chdir(tmp_path)
    zoo_main([*ZOO_FINETUNE, "--pretrained", str(semdice_zip)])
    zoo_main([*ZOO_FINETUNE, "--pretrained", str(semdice_zip), "--trial-starts", "1", "--trial-steps", "10"])
    # Without flags, WarmStart's own defaults, as make_finetune_model's.
    assert warm_starts == [WarmStart(), WarmStart(trial_starts=1, trial_steps=10)]
    args = yaml.load((tmp_path / "logs/sac/Pendulum-v1_2/Pendulum-v1/args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["warm_start"] == asdict(WarmStart(trial_starts=1, trial_steps=10)) and args["expansion"] is False


def test_zoo_train_fine_tunes_by_policy_expansion(semdice_zip, tmp_path, monkeypatch, capsys):
    models = record(monkeypatch, SEMDICEExperimentManager, "setup_experiment", lambda results: results[0])
    monkeypatch.chdir(tmp_path)
    zoo_main([*ZOO_FINETUNE, "--pretrained", str(semdice_zip), "--expansion"])

    assert f"Hand-off from {semdice_zip}: policy expansion (the critic chooses" in capsys.readouterr().out
    (trained,) = models
    run_dir = tmp_path / "logs" / "sac" / "Pendulum-v1_1"
    loaded = ExpansionSAC.load(run_dir / "Pendulum-v1.zip", buffer_size=1)
    assert loaded.num_timesteps == 80 and loaded._n_updates == 30
    semdice = SEMDICE.load(semdice_zip, buffer_size=1)
    for key, value in semdice.actor.state_dict().items():
        assert th.equal(loaded.policy.prior.state_dict()[key], value), key
    trained.observation_space.seed(0)
    observations = np.stack([trained.observation_space.sample() for _ in range(32)])
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], trained.predict(observations, deterministic=True)[0]
    )
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["expansion"] is True and args["warm_start"] is None


def test_the_shipped_files_are_found_where_they_apply():
    assert hyperparams_folder().resolve() == (ROOT / "hyperparams").resolve()
    assert shipped_conf_file("td3", "urlb/walker-walk-v0").resolve() == (ROOT / "hyperparams" / "td3.yml").resolve()
    # No entry for the environment and no default one; no file for the algorithm.
    assert shipped_conf_file("sac", "HalfCheetah-v4") is None
    assert shipped_conf_file("ppo", "CartPole-v1") is None


def test_read_hyperparams_names_where_the_settings_came_from(tmp_path):
    entries = yaml.safe_load((ROOT / "hyperparams" / "td3.yml").read_text())
    assert read_hyperparams("td3", "Pendulum-v1") == (entries["Pendulum-v1"], "td3.yml's 'Pendulum-v1' entry")
    # A module to import before the id is no part of the id.
    assert read_hyperparams("td3", "gymnasium:Pendulum-v1") == read_hyperparams("td3", "Pendulum-v1")
    assert read_hyperparams("sac", "HalfCheetah-v4") == ({}, "sac.yml has no 'HalfCheetah-v4' entry, so SB3's defaults")
    assert read_hyperparams("ddpg", "Pendulum-v1") == ({}, "no ddpg.yml here, so SB3's defaults")
    conf_file = tmp_path / "mine.yml"
    conf_file.write_text("default:\n  learning_rate: 0.01\n")
    assert read_hyperparams("sac", "Pendulum-v1", conf_file) == ({"learning_rate": 0.01}, "mine.yml's 'default' entry")
    with pytest.raises(FileNotFoundError, match=r"No hyperparameter file \S*missing\.yml: pass -conf"):
        read_hyperparams("sac", "Pendulum-v1", tmp_path / "missing.yml")


def test_algorithm_kwargs_turn_an_entry_into_the_algorithms_arguments():
    box = spaces.Box(-1, 1, (2,))
    entry = {"policy": "MlpPolicy", "policy_kwargs": "dict(net_arch=[8])", "train_freq": [1, "episode"], "tau": 0.01}
    kwargs = algorithm_kwargs({**entry, "noise_type": "normal", "noise_std": 0.3}, box)
    noise = kwargs.pop("action_noise")
    assert kwargs == {"train_freq": (1, "episode"), "tau": 0.01}
    assert isinstance(noise, NormalActionNoise)
    np.testing.assert_allclose(noise._sigma, [0.3, 0.3])
    noise = algorithm_kwargs({"noise_type": "ornstein-uhlenbeck"}, box)["action_noise"]
    assert isinstance(noise, OrnsteinUhlenbeckActionNoise)
    np.testing.assert_allclose(noise._sigma, [0.1, 0.1])
    with pytest.raises(ValueError, match="n_envs, normalize configure rl_zoo3's experiment manager"):
        algorithm_kwargs({"normalize": True, "n_envs": 4}, box)
    with pytest.raises(ValueError, match="noise_type must be one of normal, ornstein-uhlenbeck, not 'uniform'"):
        algorithm_kwargs({"noise_type": "uniform"}, box)
    with pytest.raises(ValueError, match="noise_type adds noise to continuous actions"):
        algorithm_kwargs({"noise_type": "normal"}, spaces.Discrete(3))


def test_cli_sets_the_threads_and_warns_when_too_short_to_update(semdice_zip, tmp_path, monkeypatch):
    threads: list[int] = []
    monkeypatch.setattr(cli.torch, "set_num_threads", threads.append)
    argv = ["--pretrained", str(semdice_zip), "--env", "Pendulum-v1", "--eval-freq", "100", "--eval-episodes", "1"]
    with pytest.warns(UserWarning, match=r"-n/--n-timesteps 50 ends before any update: .*learning_starts=100 steps"):
        main([*argv, "-n", "50", "--num-threads", "1", "-f", str(tmp_path)])
    assert threads == [1]
    assert SAC.load(tmp_path / "final_model.zip").num_timesteps == 50
    with pytest.raises(SystemExit, match="--num-threads must be >= 1, got 0"):
        main([*argv, "--num-threads", "0", "-f", str(tmp_path)])
