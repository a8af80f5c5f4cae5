"""SEMDICE -> SAC/TD3 hand-off: exact copies, clear refusals, training afterwards, the CLI and the study script."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium.wrappers import RescaleAction
from stable_baselines3 import DDPG, PPO, SAC, TD3
from torch import nn

from sb3_semdice import SEMDICE
from sb3_semdice.common.torch_layers import FlattenDictExtractor
from sb3_semdice.finetune import init_from_semdice, load_semdice, main, make_finetune_model

ROOT = Path(__file__).resolve().parents[1]
SMALL_ARCH = [32, 32]
FAST = {"learning_starts": 50, "batch_size": 32}


def small(**extra) -> dict:
    """Fresh policy kwargs each time: SB3 writes into the dict it is given (``use_sde`` for SAC)."""
    return {"net_arch": SMALL_ARCH, **extra}


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    # Tiny networks gain nothing from threads, and on a shared CPU lose much to contention.
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


@pytest.fixture(scope="module")
def semdice() -> SEMDICE:
    # Trained a little, so that its networks are no longer at their initialisation.
    model = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(state_net_arch=[32]), seed=0, **FAST)
    return model.learn(200)


@pytest.fixture(scope="module")
def semdice_zip(semdice, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("pretrained") / "semdice.zip"
    semdice.save(path)
    return path


def _sample(space: gym.Space, n: int = 1000):
    space.seed(0)
    samples = [space.sample() for _ in range(n)]
    if isinstance(space, gym.spaces.Dict):
        return {key: np.stack([sample[key] for sample in samples]) for key in space.spaces}
    return np.stack(samples)


def _deterministic_actions(model, observations) -> np.ndarray:
    return model.predict(observations, deterministic=True)[0]


def _assert_same_sac_actor(model: SAC, semdice: SEMDICE, observations) -> None:
    obs = semdice.policy.obs_to_tensor(observations)[0]
    with th.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
        expected_mean, expected_log_std, _ = semdice.actor.get_action_dist_params(obs)
    th.testing.assert_close(mean, expected_mean, atol=1e-6, rtol=0)
    th.testing.assert_close(log_std, expected_log_std, atol=1e-6, rtol=0)
    np.testing.assert_allclose(
        _deterministic_actions(model, observations), _deterministic_actions(semdice, observations), atol=1e-6, rtol=0
    )


def _assert_same_state(module: nn.Module, other: nn.Module) -> None:
    state, other_state = module.state_dict(), other.state_dict()
    assert state.keys() == other_state.keys()
    for key in state:
        th.testing.assert_close(state[key], other_state[key], atol=0, rtol=0)


def _assert_optimizer_holds(optimizer: th.optim.Optimizer, module: nn.Module) -> None:
    held = {id(parameter) for group in optimizer.param_groups for parameter in group["params"]}
    assert {id(parameter) for parameter in module.parameters()} <= held


@pytest.mark.parametrize("source", ["instance", "zip"])
def test_sac_gets_semdice_actor_exactly(semdice, semdice_zip, source):
    observations = _sample(semdice.observation_space)
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    critic_before = {key: value.clone() for key, value in model.critic.state_dict().items()}
    assert not np.allclose(_deterministic_actions(model, observations), _deterministic_actions(semdice, observations))

    assert init_from_semdice(model, semdice if source == "instance" else semdice_zip) is model

    _assert_same_sac_actor(model, semdice, observations)
    assert model.policy.actor is model.actor
    _assert_optimizer_holds(model.actor.optimizer, model.actor)
    assert model.target_entropy == -1.0
    # Without copy_critic the critic is left as it was.
    for key, value in model.critic.state_dict().items():
        th.testing.assert_close(value, critic_before[key], atol=0, rtol=0)


@pytest.mark.parametrize("algo", [TD3, DDPG])
def test_td3_gets_semdice_mean_path(semdice, algo):
    observations = _sample(semdice.observation_space)
    model = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    assert not np.allclose(_deterministic_actions(model, observations), _deterministic_actions(semdice, observations))

    init_from_semdice(model, semdice)

    np.testing.assert_allclose(
        _deterministic_actions(model, observations), _deterministic_actions(semdice, observations), atol=1e-6, rtol=0
    )
    _assert_same_state(model.actor_target, model.actor)
    _assert_optimizer_holds(model.actor.optimizer, model.actor)


@pytest.mark.parametrize("algo", [SAC, TD3])
def test_copy_critic_copies_hidden_layers_only(semdice, algo):
    model = algo("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1)
    fresh_outputs = [q_net[-1].weight.detach().clone() for q_net in model.critic.q_networks]

    init_from_semdice(model, semdice, copy_critic=True)

    for q_net, source, fresh in zip(model.critic.q_networks, semdice.critic.q_networks, fresh_outputs, strict=True):
        hidden = [i for i, layer in enumerate(q_net) if isinstance(layer, nn.Linear)][:-1]
        assert len(hidden) == 2
        for i in hidden:
            _assert_same_state(q_net[i], source[i])
        th.testing.assert_close(q_net[-1].weight, fresh, atol=0, rtol=0)
        assert not th.allclose(q_net[-1].weight, source[-1].weight)
    _assert_same_state(model.critic_target, model.critic)
    _assert_optimizer_holds(model.critic.optimizer, model.critic)


def _pendulum_with_unit_actions() -> gym.Env:
    return RescaleAction(gym.make("Pendulum-v1"), np.float32(-1.0), np.float32(1.0))


OTHER_CRITIC = {"pi": SMALL_ARCH, "qf": [64]}
MISMATCHES = {
    "observation space": (lambda: SAC("MlpPolicy", "MountainCarContinuous-v0", policy_kwargs=small()), False),
    "action space": (lambda: SAC("MlpPolicy", _pendulum_with_unit_actions(), policy_kwargs=small()), False),
    "TD3's default net_arch": (lambda: TD3("MlpPolicy", "Pendulum-v1"), False),
    "activation": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(activation_fn=nn.Tanh)), False),
    "gSDE": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), use_sde=True), False),
    "critic net_arch": (lambda: SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": OTHER_CRITIC}), True),
}
MESSAGES = {
    "observation space": r"observation spaces differ: SEMDICE was pre-trained with Box\(.*\(3,\).*\(2,\)",
    "action space": r"action spaces differ: SEMDICE was pre-trained with Box\(-2\.0, 2\.0.*Box\(-1\.0, 1\.0",
    "TD3's default net_arch": r"net_arch differs: SEMDICE's is \[32, 32\], the TD3 model's \[400, 300\]\. "
    r"Pass policy_kwargs=dict\(net_arch=\[32, 32\]\)",
    "activation": r"activation_fn differs: SEMDICE's is ReLU, the SAC model's Tanh\. "
    r"Pass policy_kwargs=dict\(activation_fn=ReLU\)",
    "gSDE": r"use_sde differs: SEMDICE's is False, the SAC model's True\. Pass use_sde=False to SAC",
    "critic net_arch": r"net_arch differs: .*'qf': \[32, 32\].*'qf': \[64\]",
}


@pytest.mark.parametrize("mismatch", MISMATCHES)
def test_mismatches_are_refused_clearly(semdice, mismatch):
    make_model, copy_critic = MISMATCHES[mismatch]
    model = make_model()
    with pytest.raises(ValueError, match=MESSAGES[mismatch]):
        init_from_semdice(model, semdice, copy_critic=copy_critic)


def test_critic_architecture_matters_only_with_copy_critic(semdice):
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": OTHER_CRITIC}, seed=1)
    init_from_semdice(model, semdice)
    _assert_same_sac_actor(model, semdice, _sample(semdice.observation_space))


def test_only_sac_and_td3_are_handed_off(semdice):
    with pytest.raises(ValueError, match="SEMDICE hands off to SAC or TD3"):
        init_from_semdice(PPO("MlpPolicy", "Pendulum-v1"), semdice)
    with pytest.raises(ValueError, match="Unknown algorithm 'ppo'"):
        make_finetune_model("ppo", "Pendulum-v1", semdice)
    assert type(make_finetune_model(DDPG, "Pendulum-v1", semdice)) is DDPG


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_training_continues_after_hand_off(semdice, semdice_zip, algo):
    model = make_finetune_model(algo, "Pendulum-v1", semdice_zip, copy_critic=True, seed=0, **FAST)
    assert model.actor.net_arch == SMALL_ARCH
    _assert_optimizer_holds(model.actor.optimizer, model.actor)
    copied = [parameter.detach().clone() for parameter in model.actor.parameters()]

    model.learn(200)

    assert model.num_timesteps == 200
    # The optimizers moved the copied weights: they hold the live parameters.
    assert all(not th.equal(before, after) for before, after in zip(copied, model.actor.parameters()))


def test_hand_off_into_a_trained_model_resets_its_actor_optimizer(semdice):
    model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small(), seed=1, **FAST).learn(100)
    assert model.actor.optimizer.state and model.critic.optimizer.state

    init_from_semdice(model, semdice)

    assert not model.actor.optimizer.state
    assert model.critic.optimizer.state
    _assert_same_sac_actor(model, semdice, _sample(semdice.observation_space))


def test_policy_kwargs_that_break_the_copy_are_refused(semdice):
    with pytest.raises(ValueError, match=r"net_arch differs: SEMDICE's is \[32, 32\], the SAC model's \[64\]"):
        make_finetune_model("sac", "Pendulum-v1", semdice, policy_kwargs={"net_arch": [64]})


def test_missing_or_foreign_zip(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"No pre-trained SEMDICE model at \S*missing or \S*missing\.zip: pass"):
        load_semdice(tmp_path / "missing")
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=small()).save(tmp_path / "sac.zip")
    with pytest.raises(ValueError, match="could not be loaded as a SEMDICE model"):
        load_semdice(tmp_path / "sac.zip")
    with pytest.raises(SystemExit, match="error: No pre-trained SEMDICE model"):
        main(["--pretrained", str(tmp_path / "missing.zip"), "--env", "Pendulum-v1"])


def test_dict_observations(tmp_path):
    import shimmy  # noqa: F401  (registers the dm_control/... ids)

    env = gym.make("dm_control/walker-walk-v0")
    semdice = SEMDICE("MultiInputPolicy", env, policy_kwargs=small(state_net_arch=[32]), seed=0, **FAST).learn(100)
    observations = _sample(env.observation_space)
    # SB3's own Dict extractor flattens each entry with nn.Flatten, which breaks on walker's scalar height.
    message = r"features_extractor_class differs: SEMDICE's is FlattenDictExtractor, the SAC model's CombinedExtractor"
    with pytest.raises(ValueError, match=message):
        init_from_semdice(SAC("MultiInputPolicy", env, policy_kwargs=small()), semdice)

    model = make_finetune_model("sac", env, semdice, seed=1, **FAST)

    assert isinstance(model.actor.features_extractor, FlattenDictExtractor)
    _assert_same_sac_actor(model, semdice, observations)
    model.learn(100)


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


def _load_study():
    spec = importlib.util.spec_from_file_location("finetune_study", ROOT / "scripts" / "finetune_study.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_study_runs_and_resumes(tmp_path, monkeypatch, capsys):
    study = _load_study()
    argv = ["--domains", "walker", "--tasks", "stand", "--seeds", "0", "--pretrain-steps", "200"]
    argv += ["--finetune-steps", "200", "--net-width", "16", "--batch-size", "32", "--learning-starts", "100"]
    argv += ["--eval-points", "1"]
    argv += ["--eval-episodes", "1", "--device", "cpu", "--out", str(tmp_path / "study.json")]
    argv += ["--figure", str(tmp_path / "study.png"), "--cache-dir", str(tmp_path / "cache")]

    results = study.main(argv)

    written = json.loads((tmp_path / "study.json").read_text())
    assert written == json.loads(json.dumps(results))
    assert {(run["init"], run["seed"]) for run in written["runs"]} == {("scratch", 0), ("semdice", 0)}
    for run in written["runs"]:
        assert run["timesteps"] == [0, 200] and len(run["returns"]) == 2
        assert run["final_return"] == run["returns"][-1] >= 0  # walker stand rewards lie in [0, 1]
    assert written["config"]["pretrain_steps"] == 200 and written["config"]["tasks"] == ["walker/stand"]
    assert (tmp_path / "study.png").stat().st_size > 10_000
    table = capsys.readouterr().out
    assert "| domain | task | SAC from scratch | SAC from SEMDICE | before fine-tuning: scratch / semdice |" in table
    assert "| walker | stand |" in table and written["verdict"] in table
    for init in ("scratch", "semdice"):
        initial = next(run["returns"][0] for run in written["runs"] if run["init"] == init)
        assert written["summary"][0][init]["initial"] == {"mean": initial, "std": 0.0}

    # A second call finds every run in the cache and trains nothing.
    def no_training(*args, **kwargs):
        raise AssertionError("a cached run was redone")

    monkeypatch.setattr(study, "pretrain", no_training)
    monkeypatch.setattr(study, "finetune", no_training)
    assert study.main(argv)["runs"] == results["runs"]


def test_study_fine_tunes_models_from_the_pretraining_benchmark(tmp_path, monkeypatch):
    study = _load_study()
    models = tmp_path / "models"
    models.mkdir()
    pretrained = SEMDICE("MlpPolicy", "urlb/walker-pretrain-v0", learning_starts=100, batch_size=32,
                         policy_kwargs=dict(net_arch=[16, 16], state_net_arch=[16, 16]), seed=0)  # fmt: skip
    pretrained.learn(150).save(models / "walker_semdice_seed0.zip")
    argv = ["--domains", "walker", "--tasks", "stand", "--seeds", "0", "--pretrained-dir", str(models)]
    argv += ["--finetune-steps", "150", "--net-width", "16", "--batch-size", "32", "--learning-starts", "100"]
    argv += ["--eval-points", "1", "--eval-episodes", "1", "--device", "cpu", "--out", str(tmp_path / "study.json")]
    argv += ["--figure", str(tmp_path / "study.png"), "--cache-dir", str(tmp_path / "cache")]

    with pytest.raises(SystemExit, match="pass --pretrain-steps 150"):
        study.main(argv)

    def no_pretraining(*args, **kwargs):
        raise AssertionError("the study pre-trained although --pretrained-dir holds the model")

    monkeypatch.setattr(study, "pretrain", no_pretraining)
    results = study.main([*argv, "--pretrain-steps", "150"])
    assert {run["init"] for run in results["runs"]} == {"scratch", "semdice"}
    assert results["config"]["pretrained_dir"] == str(models.resolve())
    with pytest.raises(SystemExit, match="has no walker_semdice_seed1.zip"):
        study.main([*argv, "--pretrain-steps", "150", "--seeds", "1"])


def test_study_verdict_counts_tasks_won_and_lost_beyond_the_seed_spread():
    study = _load_study()

    def row(scratch, semdice):
        return {init: {"mean": mean, "std": std} for init, (mean, std) in {"scratch": scratch, "semdice": semdice}.items()}

    summary = [row((10.0, 2.0), (20.0, 1.0)), row((10.0, 3.0), (9.0, 1.0)), row((30.0, 1.0), (20.0, 2.0))]
    assert study.verdict(summary) == (
        "SAC from SEMDICE ends ahead of SAC from scratch on 1 of 3 tasks "
        "(by more than the larger seed std on 1; behind by more than it on 1)"
    )


def test_fixed_actor_std_is_handed_to_sac_exactly_and_sac_then_learns_it(tmp_path):
    semdice = SEMDICE("MlpPolicy", "Pendulum-v1", policy_kwargs=small(actor_std=0.2), seed=0, **FAST).learn(150)
    semdice.save(tmp_path / "fixed_std.zip")
    model = make_finetune_model("sac", "Pendulum-v1", tmp_path / "fixed_std.zip", seed=0, **FAST)
    observations = _sample(semdice.observation_space)
    _assert_same_sac_actor(model, semdice, observations)
    assert model.actor.log_std.weight.requires_grad
    model.learn(120)
    assert not th.allclose(model.actor.log_std.bias, th.full_like(model.actor.log_std.bias, np.log(0.2)))
