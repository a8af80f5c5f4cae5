"""Baselines: APT's intrinsic reward against a hand computation, APT learning without env rewards, the
random policy, and the URLB pre-training benchmark (its runs, CIC's among them, and the command end to end) at a tiny
size."""

import inspect
import json
import math
import re
import runpy
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from tqdm import tqdm

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC, APTReplayBuffer, RandomPolicy
from sb3_semdice.experiments import pretraining
from sb3_semdice.experiments.defaults import semdice_defaults
from sb3_semdice.experiments.grid import CorruptJSONError, PermanentRunError, load_json, run_grid, save_json
from sb3_semdice.experiments.pretraining import PretrainingSettings

TINY = {"learning_starts": 100, "batch_size": 32, "knn_k": 4, "policy_kwargs": {"net_arch": [16, 16]}}


def _buffer_with(points: np.ndarray, **kwargs) -> APTReplayBuffer:
    obs_space = spaces.Box(-np.inf, np.inf, shape=points.shape[1:], dtype=np.float32)
    buffer = APTReplayBuffer(16, obs_space, spaces.Box(-1, 1, (1,)), device="cpu", **kwargs)
    for point in points:
        # A huge stored reward: it must not reach the sampled batch.
        buffer.add(point, point + 1, np.zeros(1), np.array([1e6]), np.array([False]), [{}])
    return buffer


def _nearest_by_hand(points: np.ndarray, k: int) -> np.ndarray:
    distances = np.sqrt(((points[:, None, :] - points[None, :, :]) ** 2).sum(-1))
    np.fill_diagonal(distances, np.inf)
    return np.sort(distances, axis=1)[:, :k]


@pytest.mark.parametrize(("knn_avg", "knn_rms"), [(True, True), (True, False), (False, True)])
def test_intrinsic_reward_matches_hand_computation(knn_avg, knn_rms):
    points = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
    buffer = _buffer_with(points, knn_k=2, knn_avg=knn_avg, knn_rms=knn_rms)
    rewards = buffer._get_samples(np.arange(8)).rewards.numpy().ravel()

    nearest = _nearest_by_hand(points.astype(np.float64), 2)
    if not knn_avg:
        nearest = nearest[:, -1:]
    if knn_rms:  # one update of the running RMS from its initial state: the RMS of this batch's distances
        nearest = nearest / np.sqrt((nearest**2).mean())
    expected = np.log(1.0 + nearest.mean(axis=1))
    np.testing.assert_allclose(rewards, expected, rtol=1e-5)
    assert not np.allclose(rewards, 1e6)


def test_standardized_intrinsic_reward_matches_hand_computation():
    points = np.random.default_rng(2).normal(size=(8, 3)) * np.array([1.0, 30.0, 0.1])
    points = points.astype(np.float32)
    rewards = _buffer_with(points, knn_k=2, knn_rms=False, knn_standardize=True).intrinsic_reward(th.as_tensor(points))
    standardized = points.astype(np.float64) / points.astype(np.float64).std(axis=0)
    expected = np.log(1.0 + _nearest_by_hand(standardized, 2).mean(axis=1))
    np.testing.assert_allclose(rewards.numpy().ravel(), expected, rtol=1e-4)


def test_intrinsic_reward_rewards_isolated_states():
    points = np.zeros((8, 2), dtype=np.float32)
    points[:7] = np.random.default_rng(1).normal(scale=0.01, size=(7, 2))
    points[7] = [5.0, 5.0]
    rewards = _buffer_with(points, knn_k=2).intrinsic_reward(th.as_tensor(points)).ravel()
    assert int(rewards.argmax()) == 7


def test_intrinsic_reward_of_identical_states_is_finite():
    # A buffer of one transition: SB3 samples a batch of copies, every distance and the RMS are 0.
    points = np.ones((8, 3), dtype=np.float32)
    rewards = _buffer_with(points, knn_k=2).intrinsic_reward(th.as_tensor(points))
    assert th.equal(rewards, th.zeros(8, 1))


def test_apt_learns_on_pendulum_and_logs():
    model = APT("MlpPolicy", "Pendulum-v1", seed=0, **TINY).learn(300)
    assert model.num_timesteps == 300
    assert isinstance(model.replay_buffer, APTReplayBuffer)
    assert model.replay_buffer.distance_rms.count > 0
    assert math.isfinite(model.logger.name_to_value["train/intrinsic_reward"])
    assert model.replay_buffer.last_intrinsic_rewards.shape == (32, 1)


class _ChangedReward(gym.RewardWrapper):
    def reward(self, reward):
        return -100.0 * reward + 7.0


def _actor_after_training(algo, env, **kwargs) -> list[th.Tensor]:
    model = algo("MlpPolicy", env, seed=0, **kwargs).learn(300)
    return [param.detach().clone() for param in model.actor.parameters()]


def test_apt_training_ignores_env_rewards():
    plain = _actor_after_training(APT, gym.make("Pendulum-v1"), **TINY)
    changed = _actor_after_training(APT, _ChangedReward(gym.make("Pendulum-v1")), **TINY)
    assert all(th.equal(a, b) for a, b in zip(plain, changed, strict=True))
    # The check can fail: SAC itself, which reads the rewards, trains differently.
    sac_kwargs = {key: value for key, value in TINY.items() if key != "knn_k"}
    sac_plain = _actor_after_training(SAC, gym.make("Pendulum-v1"), **sac_kwargs)
    sac_changed = _actor_after_training(SAC, _ChangedReward(gym.make("Pendulum-v1")), **sac_kwargs)
    assert not all(th.equal(a, b) for a, b in zip(sac_plain, sac_changed, strict=True))


def test_apt_learns_on_urlb_walker():
    env = gym.make("urlb/walker-pretrain-v0")
    model = APT("MlpPolicy", env, seed=0, train_freq=2, **TINY).learn(300)
    stored = model.replay_buffer.rewards[: model.replay_buffer.pos]
    assert np.all(stored == 0.0)  # the pre-training env is reward-free ...
    intrinsic = model.replay_buffer.last_intrinsic_rewards
    assert intrinsic.std() > 0 and th.all(intrinsic > 0)  # ... and APT learns from its own reward
    env.close()


def test_apt_save_load(tmp_path):
    model = APT("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY, "knn_k": 5}).learn(150)
    model.save(tmp_path / "apt")
    loaded = APT.load(tmp_path / "apt", env=gym.make("Pendulum-v1"))
    assert isinstance(loaded.replay_buffer, APTReplayBuffer) and loaded.replay_buffer.knn_k == 5
    loaded.learn(150)


def test_apt_rejects_bad_settings():
    with pytest.raises(ValueError, match="exceed knn_k"):
        APT("MlpPolicy", "Pendulum-v1", batch_size=12, knn_k=12)
    with pytest.raises(ValueError, match="1-step"):
        APT("MlpPolicy", "Pendulum-v1", n_steps=3)
    with pytest.raises(ValueError, match="APTReplayBuffer"):
        APT("MlpPolicy", "Pendulum-v1", replay_buffer_class=ReplayBuffer)


def test_random_policy():
    space = spaces.Box(-1, 1, (4,))
    first = [RandomPolicy(space, seed=3).predict(None)[0] for _ in range(2)]
    np.testing.assert_array_equal(first[0], first[1])
    policy = RandomPolicy(space, seed=3)
    actions = np.stack([policy.predict(np.zeros(2))[0] for _ in range(200)])
    assert actions.shape == (200, 4) and np.all(np.abs(actions) <= 1)
    assert np.unique(actions[:, 0]).size == 200 and actions.std(axis=0).min() > 0.4  # uniform on [-1, 1]: 0.58


SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
# SEMDICE's networks at the size the test gives APT with --net-arch.
SMALL_SEMDICE = {"net_arch": [16, 16], "state_net_arch": [16, 16]}


def _command(name: str) -> dict:
    """:return: the functions of the command ``scripts/<name>.py`` (its ``main``, its ``parse_args``), for the tests
    of its command line and outputs"""
    return runpy.run_path(str(SCRIPTS / f"{name}.py"))


def test_unequal_networks_are_found_and_the_command_refuses_them(capsys):
    assert "SEMDICE's net_arch is [256, 256], APT's [16, 16]" in pretraining.unmatched_settings(
        PretrainingSettings(net_arch=[16, 16])
    )
    assert pretraining.unmatched_settings(PretrainingSettings()) == []
    parse_args = _command("benchmark_urlb")["parse_args"]
    with pytest.raises(SystemExit):
        parse_args(["--net-arch", "16", "16"])
    assert "SEMDICE's net_arch is [256, 256], APT's [16, 16]" in capsys.readouterr().err
    # SEMDICE alone has no one to be unequal to.
    assert parse_args(["--net-arch", "16", "16", "--methods", "semdice", "random"]).net_arch == [16, 16]


def test_benchmark_command_end_to_end(tmp_path, monkeypatch, capsys):
    main = _command("benchmark_urlb")["main"]
    output, plot, cache = tmp_path / "out.json", tmp_path / "out.png", tmp_path / "runs.json"
    argv = [
        "--steps", "300", "--eval-points", "1", "--seeds", "0", "--domains", "walker",
        "--n-states", "100", "--net-arch", "16", "16", "--batch-size", "16", "--learning-starts", "100",
        "--semdice-kwargs", json.dumps({"knn_k": 3, "batch_size": 16, "policy_kwargs": SMALL_SEMDICE}),
        "--apt-knn-k", "3", "--cic-knn-k", "3", "--output", str(output), "--plot", str(plot), "--cache", str(cache),
        "--no-progress",
    ]  # fmt: skip
    main([*argv, "--save-models", str(tmp_path / "models")])
    saved = sorted(path.name for path in (tmp_path / "models").iterdir())
    assert saved == ["walker_apt_seed0.zip", "walker_cic_seed0.zip", "walker_semdice_seed0.zip"]
    result = json.loads(output.read_text())
    assert set(result) == {"config", "walker"}
    assert set(result["walker"]) == {"semdice", "apt", "cic", "random"}
    for data in result["walker"].values():
        assert data["steps"] == [0, 300]
        assert len(data["entropy"]) == 2 and all(len(per_seed) == 1 for per_seed in data["entropy"])
        assert data["final_entropy"] == data["entropy"][-1]
        assert all(math.isfinite(value) for value in data["final_entropy"])
    assert result["walker"]["random"]["entropy"][0] == result["walker"]["random"]["entropy"][1]
    assert plot.stat().st_size > 10_000
    assert "| walker |" in capsys.readouterr().out
    runs = json.loads(cache.read_text())
    assert len(runs) == 4
    semdice, apt = (
        next(run["config"] for key, run in runs.items() if f"/{method}/" in key) for method in ("semdice", "apt")
    )
    # SEMDICE gets the budget and what --semdice-kwargs replaces, nothing else: its class defaults do the rest.
    assert set(semdice["model"]) == {
        "buffer_size",
        "learning_starts",
        "train_freq",
        "gradient_steps",
        "knn_k",
        "batch_size",
        "policy_kwargs",
    }
    for shared in ("learning_starts", "train_freq", "buffer_size", "batch_size"):
        assert semdice["model"][shared] == apt["model"][shared]
    assert semdice["model"]["policy_kwargs"]["net_arch"] == apt["model"]["policy_kwargs"]["net_arch"] == [16, 16]
    # The class defaults are part of the configuration, so that changing them does not reuse a cached run.
    assert semdice["class_defaults"]["SEMDICE"]["ent_coef"] == inspect.signature(SEMDICE).parameters["ent_coef"].default
    # SB3 writes use_sde into the policy_kwargs it is given; the recorded settings stay as run.
    assert all("use_sde" not in config["model"]["policy_kwargs"] for config in (semdice, apt))

    # Resume: every run is cached, so nothing is trained again and the result is the same.
    real_run_one = pretraining.run_one

    def fail(*args, **kwargs):
        raise AssertionError("a cached run was run again")

    monkeypatch.setattr(pretraining, "run_one", fail)
    main(argv)
    assert json.loads(output.read_text())["walker"] == result["walker"]

    # The cache keeps results, not models: with --save-models, a cached run whose model is missing runs again to
    # make it, says so, and, having reproduced its figures, saves its model and leaves its cached result as it was.
    model = tmp_path / "models" / "walker_semdice_seed0.zip"
    model.unlink()
    cached_bytes = cache.read_bytes()
    monkeypatch.setattr(pretraining, "run_one", real_run_one)
    main([*argv, "--save-models", str(tmp_path / "models")])
    out = capsys.readouterr().out
    assert "4 runs, 3 cached" in out and f"walker/semdice/seed0 is cached, but {model} is missing" in out
    assert model.exists() and cache.read_bytes() == cached_bytes


def test_a_run_made_again_for_its_model_must_reproduce_its_figures(tmp_path):
    settings = PretrainingSettings(
        steps=100, eval_points=1, n_states=50, net_arch=[16, 16], batch_size=16, learning_starts=50,
        semdice_kwargs={"knn_k": 3, "batch_size": 16, "policy_kwargs": SMALL_SEMDICE}, save_models=tmp_path,
    )  # fmt: skip
    config = pretraining.run_config(settings, "semdice")
    model = pretraining.model_path(tmp_path, "walker", "semdice", 0)
    with tqdm(disable=True) as progress:
        made = pretraining.run_one("walker", "semdice", 0, settings, config, progress)
        model.unlink()
        cached = {**json.loads(json.dumps(made)), "train_seconds": -1.0}
        # Timings differ from run to run; the figures do not, so the cached result stands and the model is saved.
        assert pretraining.run_one("walker", "semdice", 0, settings, config, progress, cached=cached) is cached
        assert model.exists()
        model.unlink()
        cached["entropy"] = [cached["entropy"][0], cached["entropy"][1] + 1.0]
        with pytest.raises(PermanentRunError, match=r"walker/semdice/seed0 was run again .* its 'entropy' came out"):
            pretraining.run_one("walker", "semdice", 0, settings, config, progress, cached=cached)
    assert not model.exists()


@pytest.mark.parametrize("learning_starts, warns", [(150, False), (200, True)])
def test_benchmark_warns_only_of_a_run_that_never_updates(recwarn, learning_starts, warns):
    # Two chunks of 100 steps: the first ends inside the warm-up either way, and only a run whose last
    # step does too is worth SEMDICE's warning.
    settings = PretrainingSettings(
        steps=200, eval_points=2, n_states=50, net_arch=[16, 16], batch_size=16, learning_starts=learning_starts,
        semdice_kwargs={"knn_k": 3, "batch_size": 16, "policy_kwargs": SMALL_SEMDICE},
    )  # fmt: skip
    config = pretraining.run_config(settings, "semdice")
    with tqdm(disable=True) as progress:
        pretraining.run_one("walker", "semdice", 0, settings, config, progress)
    assert any("before any update" in str(warning.message) for warning in recwarn) == warns


def test_benchmark_processes_can_share_one_cache(tmp_path, monkeypatch):
    cache = tmp_path / "runs.json"
    real_run_one = pretraining.run_one

    def run_one_while_another_process_writes(*args, **kwargs):
        save_json(cache, {**load_json(cache), "quadruped/apt/seed0/other": {"entropy": [1.0]}})
        return real_run_one(*args, **kwargs)

    monkeypatch.setattr(pretraining, "run_one", run_one_while_another_process_writes)
    settings = PretrainingSettings(steps=100, eval_points=1, n_states=50)
    plan = pretraining.plan_runs(settings, ["walker"], ["random"], [0])
    with tqdm(disable=True) as progress:
        assert run_grid(pretraining.grid_runs(plan, settings, cache), cache, progress) == []
    keys = set(json.loads(cache.read_text()))
    assert "quadruped/apt/seed0/other" in keys and any(key.startswith("walker/random/seed0/") for key in keys)


def test_ablation_summary_reads_the_settings_from_each_file(tmp_path, capsys):
    main = _command("summarize_ablations")["main"]
    folder = tmp_path / "ablations"
    folder.mkdir()
    curve = {"steps": [0, 50, 100], "entropy": [[10.0], [12.0], [11.0]]}
    config = {
        "domains": ["walker"], "steps": 100, "learning_starts": 40, "alpha": "2.0", "net_arch": [8, 8],
        "semdice_kwargs": {"knn_dim": 3, "policy_kwargs": {"net_arch": [8, 8], "actor_std": 0.2}},
    }  # fmt: skip
    (folder / "walker_named_wrongly.json").write_text(json.dumps({"config": config, "walker": {"semdice": curve}}))
    rows = main(["--folder", str(folder), "--plot", str(tmp_path / "ablations.png")])
    assert rows == [
        {
            "domain": "walker", "method": "semdice", "setting": "actor_std=0.2, alpha=2.0, knn_dim=3", "steps": 100,
            "untrained": 10.0, "final": 11.0, "best": 12.0, "file": str(folder / "walker_named_wrongly.json"),
        }
    ]  # fmt: skip
    assert (
        "| walker | semdice | actor_std=0.2, alpha=2.0, knn_dim=3 | 100 | 11.0 | 12.0 | 10.0 |"
        in capsys.readouterr().out
    )
    assert (tmp_path / "ablations.png").stat().st_size > 5_000


def test_the_benchmark_names_a_corrupt_cache_and_runs_it_lacks(tmp_path):
    settings = PretrainingSettings(steps=100, eval_points=1, n_states=50)
    plan = pretraining.plan_runs(settings, ["walker"], ["random"], [0, 1])
    cache = tmp_path / "runs.json"
    cache.write_text('{"walker/random/seed0/')
    with pytest.raises(CorruptJSONError, match=re.escape(f"{cache} is not valid JSON")):
        pretraining.grid_runs(plan, settings, cache)
    save_json(cache, {plan[0].key: {"steps": [0, 100], "entropy": [1.0, 1.0]}})
    with pytest.raises(LookupError, match=re.escape(f"{cache} lacks the finished runs walker/random/seed1 ")):
        pretraining.collect(plan, cache)


def test_benchmark_runs_cic_measured_as_in_pretraining_and_with_the_fine_tuning_skill(tmp_path, monkeypatch, capsys):
    main = _command("benchmark_urlb")["main"]
    output, cache, models = tmp_path / "out.json", tmp_path / "runs.json", tmp_path / "models"
    argv = [
        "--methods", "cic", "--steps", "300", "--eval-points", "1", "--seeds", "0", "--domains", "walker",
        "--n-states", "100", "--net-arch", "16", "16", "--batch-size", "16", "--learning-starts", "100",
        "--cic-knn-k", "3", "--cic-kwargs", json.dumps({"skill_dim": 4}), "--output", str(output),
        "--plot", str(tmp_path / "out.png"), "--cache", str(cache), "--no-progress",
    ]  # fmt: skip
    main([*argv, "--save-models", str(models)])

    data = json.loads(output.read_text())["walker"]["cic"]
    assert data["steps"] == [0, 300]
    for figure in ("entropy", "entropy_finetuning_skill"):
        assert len(data[figure]) == 2 and all(math.isfinite(value) for (value,) in data[figure])
        assert data[f"final_{figure}"] == data[figure][-1]
    # Redrawn skills visit other states than one fixed skill does.
    assert data["entropy"] != data["entropy_finetuning_skill"]
    assert "(fine-tuning skill: " in capsys.readouterr().out
    model = CIC.load(models / "walker_cic_seed0.zip", buffer_size=1)
    assert model.skill_dim == 4 and model.num_timesteps == 300
    ((key, run),) = json.loads(cache.read_text()).items()
    config = run["config"]
    # CIC's own settings, its class defaults among them, are in its key, and its encoders get the shared sizes.
    assert {"skill_dim": 4, "skill_update_freq": 50, "temperature": 0.5, "knn_k": 3}.items() <= config["model"].items()
    assert config["model"]["policy_kwargs"] == {"net_arch": [16, 16], "encoder_net_arch": [16, 16]}
    assert config["finetuning_skill"] == 0.5
    assert key == pretraining.run_key("walker", "cic", 0, config)

    # Cached like the other methods' runs: nothing runs again.
    def fail(*args, **kwargs):
        raise AssertionError("a cached run was run again")

    monkeypatch.setattr(pretraining, "run_one", fail)
    main(argv)
    assert json.loads(output.read_text())["walker"]["cic"] == data


def test_the_keys_of_semdice_and_apt_runs_are_those_they_were_cached_under():
    settings = PretrainingSettings()
    shared = {"steps": 50_000, "eval_points": 10, "n_states": 10_000, "entropy_k": 12}
    budget = {"buffer_size": 50_000, "learning_starts": 5000, "train_freq": 2, "gradient_steps": 1}
    semdice_model = dict(budget)
    apt_model = {
        "learning_rate": 3e-4, "buffer_size": 50_000, "batch_size": 256, "learning_starts": 5000, "train_freq": 2,
        "gradient_steps": 1, "gamma": 0.99, "knn_k": 12, "policy_kwargs": {"net_arch": [256, 256]},
    }  # fmt: skip
    semdice_config = {**shared, "model": semdice_model, "class_defaults": semdice_defaults(semdice_model)}
    assert pretraining.run_config(settings, "semdice") == semdice_config
    assert pretraining.run_config(settings, "apt") == {**shared, "model": apt_model}
    plan = {run.method: run.key for run in pretraining.plan_runs(settings, ["walker"], ["semdice", "apt"], [0])}
    assert plan["semdice"] == pretraining.run_key("walker", "semdice", 0, semdice_config)
    assert plan["apt"] == "walker/apt/seed0/7f4bf44a7dfd"
