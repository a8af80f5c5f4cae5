"""rl_zoo3 integration, through the command line as a user types it: train, enjoy, record_video,
-optimize by state entropy, a study shared by two workers, and SAC fine-tuning from a SEMDICE zip."""

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import optuna
import pytest
import torch as th
import yaml
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_semdice import SEMDICE
from sb3_semdice.evaluation import state_entropy
from sb3_semdice.finetune.hyperparams import hyperparams_folder
from sb3_semdice.zoo import (
    EntropyTrialEvalCallback,
    convert_semdice_params,
    default_conf_file,
    main,
    sample_semdice_params,
)

ROOT = Path(__file__).resolve().parents[1]
ZOO = [sys.executable, "-m", "sb3_semdice.zoo"]
# Tiny sizes: the paper's 2 M steps, batch 1024 and 256-wide networks would take days here.
TINY = [
    "--num-threads", "1",
    "--hyperparams", "learning_starts:100", "batch_size:32", "buffer_size:1000",
    "policy_kwargs:dict(net_arch=[32,32],state_net_arch=[32,32])",
]  # fmt: skip
WALKER = "urlb/walker-pretrain-v0"
# rl_zoo3's folder and file names replace the "/" of an id.
WALKER_NAME = "urlb-walker-pretrain-v0"


def run(
    *args: str, cwd: Path, timeout: int = 120, command: list[str] = ZOO, **env_vars: str
) -> subprocess.CompletedProcess:
    """Run the command line in ``cwd``; fail with its output unless it succeeds."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable", **env_vars}
    result = subprocess.run([*command, *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert result.returncode == 0, f"{args} failed:\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result


def start(*args: str, cwd: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "disable"}
    return subprocess.Popen(
        [*ZOO, *args], cwd=cwd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def read_report(folder: Path) -> list[dict]:
    """The trials of the CSV report rl_zoo3 writes after -optimize."""
    (report,) = folder.glob("report_*.csv")
    with report.open() as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def pendulum_run(tmp_path_factory) -> Path:
    """A tiny SEMDICE run on Pendulum-v1, with one entropy evaluation; the folder it ran in."""
    folder = tmp_path_factory.mktemp("pendulum")
    command = [shutil.which("semdice-zoo")] if shutil.which("semdice-zoo") else ZOO
    result = run(
        "train", "--algo", "semdice", "--env", "Pendulum-v1", "-n", "300", "-f", "logs", "--seed", "0",
        "--eval-freq", "200", "--eval-episodes", "1", *TINY, cwd=folder, command=command,
    )  # fmt: skip
    (folder / "train.log").write_text(result.stdout)
    return folder


@pytest.fixture(scope="module")
def walker_run(tmp_path_factory) -> Path:
    """A tiny SEMDICE run on URLB walker's pre-training id; the folder it ran in."""
    folder = tmp_path_factory.mktemp("walker")
    run(
        "train",
        "--algo",
        "semdice",
        "--env",
        WALKER,
        "-n",
        "300",
        "-f",
        "logs",
        "--seed",
        "0",
        "--eval-freq",
        "-1",
        *TINY,
        cwd=folder,
    )
    return folder


def test_train_semdice_pendulum(pendulum_run):
    run_dir = pendulum_run / "logs" / "semdice" / "Pendulum-v1_1"
    assert (run_dir / "Pendulum-v1.zip").is_file()
    config = yaml.load((run_dir / "Pendulum-v1" / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    # Read from this project's hyperparams/semdice.yml (rl_zoo3 has none), with the command line's overrides.
    assert Path(args["conf_file"]).resolve() == (ROOT / "hyperparams" / "semdice.yml").resolve()
    assert config["n_timesteps"] == 20000 and config["alpha"] == 0.5
    assert config["batch_size"] == 32 and config["policy_kwargs"]["state_net_arch"] == [32, 32]
    model = SEMDICE.load(run_dir / "Pendulum-v1.zip", buffer_size=1)
    assert model.num_timesteps == 300
    # --eval-freq measured the state entropy, and rl_zoo3's reward evaluation did not run.
    assert "state entropy=" in (pendulum_run / "train.log").read_text()
    assert list(np.load(run_dir / "evaluations.npz")) == ["timesteps", "state_entropy"]


def test_enjoy_load_best_after_eval_freq(pendulum_run):
    # The entropy evaluation kept best_model.zip where rl_zoo3's own evaluation keeps it.
    result = run(
        "enjoy",
        "--algo",
        "semdice",
        "--env",
        "Pendulum-v1",
        "-f",
        "logs",
        "--load-best",
        "--no-render",
        "-n",
        "10",
        cwd=pendulum_run,
    )
    assert "Loading logs/semdice/Pendulum-v1_1/best_model.zip" in result.stdout


def test_train_and_enjoy_urlb_pretraining(walker_run):
    run_dir = walker_run / "logs" / "semdice" / f"{WALKER_NAME}_1"
    assert (run_dir / f"{WALKER_NAME}.zip").is_file()
    config = yaml.load((run_dir / WALKER_NAME / "config.yml").read_text(), Loader=yaml.UnsafeLoader)
    # The paper's budget from hyperparams/semdice.yml, where the command line did not override it.
    assert (
        config["learning_rate"] == 1e-4 and config["train_freq"] == 2 and "f_divergence" not in config
    )  # the class default
    assert config["n_timesteps"] == 2e6

    result = run(
        "enjoy", "--algo", "semdice", "--env", WALKER, "-f", "logs", "--no-render", "-n", "1000", cwd=walker_run
    )
    assert f"Loading logs/semdice/{WALKER_NAME}_1/{WALKER_NAME}.zip" in result.stdout
    # One whole reward-free episode.
    assert "Mean reward: 0.00 +/- 0.00" in result.stdout
    assert "Mean episode length: 1000.00" in result.stdout


def test_optimize_maximises_state_entropy(tmp_path):
    # buffer_size: at least the largest batch the sampler draws, 1024.
    run(
        "train", "--algo", "semdice", "--env", WALKER, "-n", "200", "-f", "logs", "--seed", "0", "--num-threads", "1",
        "-optimize", "--n-trials", "2", "--n-evaluations", "1", "--eval-episodes", "1", "--sampler", "random",
        "--no-optim-plots", "--hyperparams", "learning_starts:100", "buffer_size:1024", cwd=tmp_path, timeout=180,
    )  # fmt: skip
    trials = read_report(tmp_path / "logs" / "semdice")
    assert [trial["state"] for trial in trials] == ["COMPLETE", "COMPLETE"]
    assert {trial["user_attrs_objective"] for trial in trials} == {"state_entropy"}
    # The pre-training id returns reward 0, so a reward objective would be exactly 0; the entropy of
    # 24-D walker states in the shipped units is not.
    values = [float(trial["value"]) for trial in trials]
    assert all(np.isfinite(values)) and all(value != 0.0 for value in values)
    assert len({trial["params_net_width"] + trial["params_learning_rate"] for trial in trials}) == 2


def test_two_workers_share_one_study(tmp_path):
    storage = tmp_path / "study.log"
    workers = [
        start(
            "train",
            "--algo",
            "semdice",
            "--env",
            "Pendulum-v1",
            "-n",
            "200",
            "-f",
            f"worker{seed}",
            "--seed",
            str(seed),
            "--num-threads",
            "1",
            "-optimize",
            "--storage",
            str(storage),
            "--study-name",
            "pendulum",
            "--n-trials",
            "2",
            "--n-evaluations",
            "1",
            "--eval-episodes",
            "1",
            "--no-optim-plots",
            "--hyperparams",
            "learning_starts:100",
            cwd=tmp_path,
        )
        for seed in (1, 2)
    ]
    outputs = [worker.communicate(timeout=240)[0] for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]

    study = optuna.load_study(
        study_name="pendulum",
        storage=optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(str(storage))),
    )
    assert sorted(trial.number for trial in study.trials) == [0, 1, 2, 3]
    assert all(trial.state == optuna.trial.TrialState.COMPLETE for trial in study.trials)
    # Entropies of 200 Pendulum states in raw units; the episode return of these policies is below -100.
    assert all(-50 < trial.value < 20 and trial.user_attrs["objective"] == "state_entropy" for trial in study.trials)
    # Each worker ran its own two trials and saw the other's.
    for output in outputs:
        assert output.count("Trial ") >= 2 and "finished with value" in output
    assert "Number of finished trials:  4" in "".join(outputs)


def test_finetune_sac_from_pretrained_semdice(pendulum_run):
    pretrained = pendulum_run / "logs" / "semdice" / "Pendulum-v1_1" / "Pendulum-v1.zip"
    result = run(
        "train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "100", "-f", "logs", "--seed", "0", "--eval-freq", "-1",
        "--pretrained", str(pretrained), "--copy-critic", "--num-threads", "1",
        # Warm-up past the run: the saved SAC still holds the initial weights.
        "--hyperparams", "learning_starts:1000", "policy_kwargs:dict(net_arch=[32,32])", cwd=pendulum_run,
    )  # fmt: skip
    assert "Initialised the SAC actor from" in result.stdout
    run_dir = pendulum_run / "logs" / "sac" / "Pendulum-v1_1"
    sac = SAC.load(run_dir / "Pendulum-v1.zip", buffer_size=1)
    semdice = SEMDICE.load(pretrained, buffer_size=1)
    for key, value in semdice.actor.state_dict().items():
        assert th.equal(sac.actor.state_dict()[key], value), key
    semdice_head = semdice.critic.q_network_state_dict(0)
    assert th.equal(sac.critic.qf0[0].weight, semdice_head["0.weight"])
    assert not th.equal(sac.critic.qf0[-1].weight, semdice_head[f"{len(sac.critic.qf0) - 1}.weight"])
    args = yaml.load((run_dir / "Pendulum-v1" / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["pretrained"] == str(pretrained) and args["copy_critic"] is True
    # sac.yml's Pendulum-v1 entry, which rl_zoo3's own sac.yml does not have in this shape.
    assert Path(args["conf_file"]).resolve() == (ROOT / "hyperparams" / "sac.yml").resolve()


def test_finetune_refuses_a_different_actor(pendulum_run, tmp_path):
    pretrained = pendulum_run / "logs" / "semdice" / "Pendulum-v1_1" / "Pendulum-v1.zip"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    # sac.yml's Pendulum actor is [64, 64]; the pre-trained one [32, 32].
    command = [
        *ZOO,
        "train",
        "--algo",
        "sac",
        "--env",
        "Pendulum-v1",
        "-n",
        "100",
        "-f",
        "logs",
        "--eval-freq",
        "-1",
        "--pretrained",
        str(pretrained),
    ]
    result = subprocess.run(command, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert result.returncode != 0
    assert "net_arch differs: SEMDICE's is [32, 32], the SAC model's [64, 64]" in result.stderr
    assert not (tmp_path / "logs" / "sac" / "Pendulum-v1_1" / "Pendulum-v1.zip").exists()


@pytest.mark.parametrize("file", ["missing.zip", "sac.zip"])
def test_finetune_refuses_a_file_that_is_no_semdice_model_before_training(tmp_path, monkeypatch, file):
    monkeypatch.chdir(tmp_path)
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8]}).save("sac.zip")
    argv = ["train", "--algo", "sac", "--env", "Pendulum-v1", "-n", "100", "-f", "logs", "--pretrained", file]
    with pytest.raises(SystemExit) as raised:
        main(argv)
    prefix = f"semdice-zoo train: error: --pretrained {file}: "
    # The flag and the file, what is wrong with it, and what to pass instead.
    assert str(raised.value).startswith(prefix)
    detail = str(raised.value).removeprefix(prefix)
    problem = "No SEMDICE model at" if file == "missing.zip" else "holds a model saved by SAC, not SEMDICE"
    assert file in detail and problem in detail
    assert detail.endswith(
        "Fine-tune from the zip that SEMDICE.save() wrote, e.g. the model saved at the end of pre-training."
    )
    assert not (tmp_path / "logs" / "sac").exists()


class _AlwaysPrune(optuna.pruners.BasePruner):
    def prune(self, study, trial) -> bool:
        return True


def test_trial_callback_reports_the_entropy_and_prunes():
    model = SEMDICE(
        "MlpPolicy",
        "Pendulum-v1",
        learning_starts=1000,
        batch_size=32,
        buffer_size=1000,
        seed=0,
        policy_kwargs={"net_arch": [16]},
    )
    study = optuna.create_study(direction="maximize", pruner=_AlwaysPrune())
    trial = study.ask()
    callback = EntropyTrialEvalCallback(
        DummyVecEnv([lambda: gym.make("Pendulum-v1")]), trial, n_eval_episodes=1, eval_freq=10
    )
    model.learn(50, callback=callback)
    # Pruned at the first evaluation, which stopped training.
    assert callback.is_pruned and model.num_timesteps == 10
    expected = state_entropy(model, "Pendulum-v1", n_states=200, scale="none")
    assert callback.last_mean_reward == pytest.approx(expected, abs=1e-9)
    assert study.trials[0].intermediate_values == {1: pytest.approx(expected, abs=1e-9)}


def test_sampler_builds_a_semdice_model():
    params = {
        "one_minus_gamma": 0.01, "batch_size_pow": 6, "learning_rate": 3e-4, "train_freq": 2, "alpha": 0.5,
        "f_divergence": "kl", "knn_k": 12, "knn_standardize": True, "ent_coef": "0.01", "net_width": 64,
    }  # fmt: skip
    trial = optuna.trial.FixedTrial(params)
    hyperparams = sample_semdice_params(trial, n_actions=1, n_envs=1, additional_args={})
    assert hyperparams == convert_semdice_params(params)
    assert (
        hyperparams["batch_size"] == 64
        and hyperparams["gamma"] == pytest.approx(0.99)
        and hyperparams["ent_coef"] == 0.01
    )
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **hyperparams)
    assert model.policy.state_net_arch == [64, 64] and model.knn_k == 12 and model.knn_standardize
    without_the_knob = {key: value for key, value in params.items() if key != "knn_standardize"}
    assert convert_semdice_params(without_the_knob)["knn_standardize"] is False


def test_default_hyperparameter_files():
    assert hyperparams_folder().resolve() == (ROOT / "hyperparams").resolve()
    assert (
        Path(default_conf_file("semdice", "urlb/quadruped-pretrain-v0")).resolve()
        == (ROOT / "hyperparams" / "semdice.yml").resolve()
    )
    assert (
        Path(default_conf_file("td3", "urlb/jaco-reach_bottom_left-v0")).resolve()
        == (ROOT / "hyperparams" / "td3.yml").resolve()
    )
    # Elsewhere rl_zoo3's own files apply.
    assert default_conf_file("sac", "HalfCheetah-v4") is None
    assert default_conf_file("ppo", "CartPole-v1") is None


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_downstream_hyperparameters(algo):
    entries = yaml.safe_load((ROOT / "hyperparams" / f"{algo}.yml").read_text())
    urlb = [key for key in entries if key.startswith("urlb/")]
    assert len(urlb) == 12 and all(gym.spec(key) for key in urlb)
    for key in urlb:
        assert entries[key]["n_timesteps"] == 1e5
        assert entries[key]["policy_kwargs"] == "dict(net_arch=[256, 256], activation_fn=nn.ReLU)"


def test_pretraining_hyperparameters():
    entries = yaml.safe_load((ROOT / "hyperparams" / "semdice.yml").read_text())
    for domain in ("walker", "quadruped", "jaco"):
        entry = entries[f"urlb/{domain}-pretrain-v0"]
        assert gym.spec(f"urlb/{domain}-pretrain-v0")
        assert (entry["learning_rate"], entry["batch_size"]) == (1e-4, 1024)
        assert (entry["train_freq"], entry["gradient_steps"], entry["learning_starts"], entry["n_timesteps"]) == (
            2,
            1,
            5000,
            2e6,
        )
        assert entry["policy_kwargs"] == "dict(net_arch=[256, 256], state_net_arch=[256, 256])"
        # One configuration for every domain: the estimator and actor settings are the class defaults, not the yml's.
        assert not {"alpha", "ent_coef", "knn_standardize", "knn_k", "f_divergence"} & set(entry)


@pytest.mark.slow
def test_record_video(walker_run):
    run(
        "record_video", "--algo", "semdice", "--env", WALKER, "-f", "logs", "-n", "20", "-o", "videos",
        cwd=walker_run, MUJOCO_GL="egl",
    )  # fmt: skip
    assert list((walker_run / "videos").glob("*.mp4"))
