"""``python -m sb3_semdice.finetune`` and the warm-start flags (which ``semdice-zoo train`` takes too), and how
sb3-semdice's hyperparameter files are read."""

import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import yaml
from gymnasium import spaces
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

from sb3_semdice.finetune import ExpansionSAC, WarmStart, algorithm_kwargs, main, read_hyperparams
from sb3_semdice.finetune.hyperparams import hyperparams_folder, shipped_conf_file
from tests.helpers import ROOT, SMALL_ARCH, pretrained_semdice


@pytest.fixture(scope="module")
def semdice_zip(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pretrained") / "semdice.zip"
    pretrained_semdice().save(path)
    return path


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
    with pytest.raises(SystemExit, match="--expansion replaces the warm start: drop the warm start's flags"):
        main([*argv, "-f", str(tmp_path), "--expansion", "--anchor", "kl"])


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
        (["--no-warm-start", "--anchor", "kl"], "error: --no-warm-start turns the warm start off: drop --anchor"),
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
    from sb3_semdice.zoo.cli import main as zoo_main

    monkeypatch.chdir(tmp_path)
    zoo_main([
        "train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "80", "-f", "logs", "--eval-freq", "-1", "--seed", "0",
        "--pretrained", str(semdice_zip), "--critic-warmup-steps", "20", "--num-threads", "1",
        "--hyperparams", "learning_starts:50", "batch_size:32", "policy_kwargs:dict(net_arch=[32,32])",
    ])  # fmt: skip
    assert "Warm start: WarmStart(policy_warmup=True, critic_warmup_steps=20," in capsys.readouterr().out
    run_dir = tmp_path / "logs" / "sac" / "Pendulum-v1_1"
    model = SAC.load(run_dir / "Pendulum-v1.zip", buffer_size=1)
    # 30 updates, 20 of them critic-only: the actor moved only in the last 10.
    assert model._n_updates == 30
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["warm_start"] == {**asdict(WarmStart()), "critic_warmup_steps": 20}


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
