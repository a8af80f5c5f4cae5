"""The data hand-off: pre-training data kept with its physics states, relabelled, and mixed into SAC's batches."""

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import DictReplayBuffer, ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env

from sb3_semdice import SEMDICE
from sb3_semdice.baselines import APT, CIC
from sb3_semdice.common.prior_buffer import PriorDataReplayBuffer
from sb3_semdice.common.relabel import urlb_task_rewards
from sb3_semdice.finetune import PriorData, WarmStart, make_finetune_model, prior_replay_buffer

TINY = {"net_arch": [16, 16]}
OBS = spaces.Box(-1, 1, (3,), np.float32)
ACTIONS = spaces.Box(-1, 1, (2,), np.float32)


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    """A tiny SEMDICE pre-training on walker that kept its physics states, saved with its buffer."""
    folder = tmp_path_factory.mktemp("pretrained")
    env = make_vec_env("urlb/walker-pretrain-v0", seed=0)
    model = SEMDICE(
        "MlpPolicy", env, learning_starts=50, buffer_size=300, batch_size=16, seed=0,
        policy_kwargs={**TINY, "state_net_arch": [16, 16]}, replay_buffer_kwargs={"store_physics_states": True},
    )  # fmt: skip
    model.learn(200)
    model.save(folder / "walker.zip")
    model.save_replay_buffer(folder / "walker_replay_buffer.pkl")
    return model, folder


def _buffer(rewards: float, size: int = 100, space=OBS) -> ReplayBuffer:
    buffer = ReplayBuffer(size, space, ACTIONS, device="cpu")
    observation = np.zeros((1, *space.shape))
    for _ in range(size):
        buffer.add(observation, observation, np.zeros((1, 2)), np.array([rewards]), np.zeros(1), [{}])
    return buffer


def _mixed(prior_fraction, own: int = 100) -> PriorDataReplayBuffer:
    mixed = PriorDataReplayBuffer(200, OBS, ACTIONS, device="cpu", prior_fraction=prior_fraction)
    mixed.set_prior(_buffer(rewards=1.0))
    for _ in range(own):
        mixed.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
    return mixed


def test_batches_mix_prior_and_own_transitions_as_asked():
    assert _mixed(0.5).sample(64).rewards.sum().item() == 32
    assert _mixed(0.25).sample(64).rewards.sum().item() == 16
    # One pool: in proportion to what each holds (100 prior, 300 own).
    np.random.seed(0)
    share = np.mean([_mixed(None, own=200).sample(256).rewards.mean().item() for _ in range(20)])
    assert share == pytest.approx(1 / 3, abs=0.03)
    # Before the model has a transition of its own, and in offline updates, all of it is prior data.
    assert _mixed(0.5, own=0).sample(64).rewards.sum().item() == 64
    offline = _mixed(0.5)
    offline.prior_only = True
    assert offline.sample(64).rewards.sum().item() == 64
    assert _mixed(0.0).sample(64).rewards.sum().item() == 0


def test_the_mixed_buffer_refuses_bad_prior_data():
    with pytest.raises(ValueError, match=r"in \[0, 1\]"):
        PriorDataReplayBuffer(10, OBS, ACTIONS, prior_fraction=1.5)
    with pytest.raises(ValueError, match="not a Dict"):
        PriorDataReplayBuffer(10, spaces.Dict({"x": OBS}), ACTIONS)
    mixed = PriorDataReplayBuffer(10, OBS, ACTIONS)
    with pytest.raises(ValueError, match="observation space"):
        mixed.set_prior(_buffer(1.0, space=spaces.Box(-1, 1, (4,), np.float32)))
    with pytest.raises(ValueError, match="no transitions"):
        mixed.set_prior(ReplayBuffer(10, OBS, ACTIONS))
    with pytest.raises(ValueError, match="array observations"):
        mixed.set_prior(DictReplayBuffer(10, spaces.Dict({"x": OBS}), ACTIONS))


def test_pre_training_keeps_physics_states_through_save_and_load_without_changing_training(pretrained, tmp_path):
    model, folder = pretrained
    states = model.replay_buffer.next_physics_states
    assert states.shape == (300, 1, 18) and states.dtype == np.float64
    # Stored at the position of each transition: the state its step left.
    rewards = urlb_task_rewards("urlb/walker-walk-v0", states[:200, 0])
    assert rewards.std() > 0
    loaded = SEMDICE.load(folder / "walker.zip")
    loaded.load_replay_buffer(folder / "walker_replay_buffer.pkl")
    np.testing.assert_array_equal(loaded.replay_buffer.next_physics_states, states)
    # Keeping the states changes no weight.
    env = make_vec_env("urlb/walker-pretrain-v0", seed=0)
    plain = SEMDICE(
        "MlpPolicy", env, learning_starts=50, buffer_size=300, batch_size=16, seed=0,
        policy_kwargs={**TINY, "state_net_arch": [16, 16]},
    )  # fmt: skip
    plain.learn(200)
    for kept, other in zip(model.policy.parameters(), plain.policy.parameters(), strict=True):
        assert th.equal(kept, other)


@pytest.mark.parametrize("algorithm", [APT, CIC])
def test_apt_and_cic_keep_physics_states_too(algorithm):
    env = make_vec_env("urlb/walker-pretrain-v0", seed=0)
    model = algorithm("MlpPolicy", env, learning_starts=20, buffer_size=100, batch_size=32, seed=0,
                      policy_kwargs=TINY, replay_buffer_kwargs={"store_physics_states": True})  # fmt: skip
    model.learn(60)
    relabelled = prior_replay_buffer(model.replay_buffer, "urlb/walker-stand-v0")
    assert relabelled.size() == 60 and relabelled.rewards.std() > 0


def test_the_data_hand_off_starts_sac_with_the_relabelled_data_and_an_offline_warm_up(pretrained, tmp_path):
    model, folder = pretrained
    env = make_vec_env("urlb/walker-walk-v0", seed=1)
    finetuned = make_finetune_model(
        "sac", env, folder / "walker.zip", prior_buffer=folder / "walker_replay_buffer.pkl",
        prior_data=PriorData(prior_fraction=0.5, offline_updates=30), batch_size=16, learning_starts=20, seed=0,
    )  # fmt: skip
    buffer = finetuned.replay_buffer
    assert isinstance(buffer, PriorDataReplayBuffer) and buffer.prior_size() == 200
    expected = urlb_task_rewards("urlb/walker-walk-v0", model.replay_buffer.next_physics_states[:200, 0])
    np.testing.assert_array_equal(buffer.prior.rewards[:, 0], expected)
    # The actor is the pre-trained one until the first update.
    for copied, source in zip(finetuned.actor.parameters(), model.actor.parameters(), strict=True):
        assert th.equal(copied, source)
    finetuned.learn(40)
    # 30 offline updates, then one per env step after learning_starts.
    assert finetuned._n_updates == 30 + 20
    finetuned.save(tmp_path / "finetuned.zip")
    loaded = SAC.load(tmp_path / "finetuned.zip", env=env)
    observation = env.reset()
    np.testing.assert_array_equal(
        loaded.predict(observation, deterministic=True)[0], finetuned.predict(observation, deterministic=True)[0]
    )
    # The zip holds no prior data; the pickled buffer does.
    assert loaded.replay_buffer.prior_size() == 0
    finetuned.save_replay_buffer(tmp_path / "finetuned_buffer.pkl")
    loaded.load_replay_buffer(tmp_path / "finetuned_buffer.pkl")
    assert loaded.replay_buffer.prior_size() == 200


def test_the_data_with_a_fresh_actor_and_offline_only_updates(pretrained):
    model, folder = pretrained
    env = make_vec_env("urlb/walker-stand-v0", seed=1)
    kwargs = {"batch_size": 16, "learning_starts": 20, "seed": 0}
    fresh = make_finetune_model(
        "sac", env, folder / "walker.zip", prior_buffer=model.replay_buffer, warm_start=False, copy_actor=False,
        **kwargs,
    )  # fmt: skip
    scratch = SAC("MlpPolicy", env, policy_kwargs=TINY, **kwargs)
    for own, untrained in zip(fresh.actor.parameters(), scratch.actor.parameters(), strict=True):
        assert th.equal(own, untrained)
    before = [parameter.clone() for parameter in fresh.actor.parameters()]
    fresh.train_offline(5)
    assert fresh._n_updates == 5 and fresh.num_timesteps == 0
    assert any(not th.equal(old, new) for old, new in zip(before, fresh.actor.parameters(), strict=True))
    without_data = make_finetune_model("sac", env, folder / "walker.zip", **kwargs)
    with pytest.raises(ValueError, match="holds no prior data"):
        without_data.train_offline(1)


def test_the_data_hand_off_refuses_settings_that_do_not_go_together(pretrained):
    model, folder = pretrained
    env = make_vec_env("urlb/walker-stand-v0", seed=1)
    path = folder / "walker.zip"
    with pytest.raises(ValueError, match="pass prior_buffer"):
        make_finetune_model("sac", env, path, prior_data=PriorData())
    with pytest.raises(ValueError, match="does not take prior data"):
        make_finetune_model("sac", env, path, prior_buffer=model.replay_buffer, warm_start=None, expansion=True)
    with pytest.raises(ValueError, match="warm_start=False"):
        make_finetune_model("sac", env, path, prior_buffer=model.replay_buffer, copy_actor=False)
    with pytest.raises(ValueError, match="trial"):
        make_finetune_model(
            "sac", env, path, prior_buffer=model.replay_buffer, warm_start=WarmStart(trial_starts=2),
            prior_data=PriorData(offline_updates=10),
        )  # fmt: skip
    with pytest.raises(ValueError, match="No replay buffer"):
        make_finetune_model("sac", env, path, prior_buffer=folder / "missing.pkl")
    with pytest.raises(ValueError, match="pass task="):
        prior_replay_buffer(model.replay_buffer, make_vec_env(lambda: _unnamed_env()))
    with pytest.raises(ValueError, match="prior_fraction"):
        PriorData(prior_fraction=2)
    with pytest.raises(ValueError, match="offline_updates"):
        PriorData(offline_updates=-1)


def _unnamed_env():
    import gymnasium as gym

    env = gym.make("urlb/walker-stand-v0")
    env.unwrapped.spec = None
    return env.unwrapped


def test_both_command_lines_hand_on_the_data(pretrained, tmp_path, monkeypatch, capsys):
    from sb3_semdice.finetune import main
    from sb3_semdice.zoo.cli import main as zoo_main

    _, folder = pretrained
    data = ["--prior-buffer", str(folder / "walker_replay_buffer.pkl"), "--offline-updates", "5"]
    settings = ["learning_starts:20", "batch_size:16", "buffer_size:100", "train_freq:1"]
    main([
        "--pretrained", str(folder / "walker.zip"), "--env", "urlb/walker-walk-v0", "-n", "40", "--eval-freq", "40",
        "--eval-episodes", "1", "-f", str(tmp_path / "cli"), "--hyperparams", *settings, *data,
    ])  # fmt: skip
    assert "data: " in capsys.readouterr().out
    # 5 offline updates, then one per env step after learning_starts.
    assert SAC.load(tmp_path / "cli" / "final_model.zip")._n_updates == 5 + 20
    monkeypatch.chdir(tmp_path)
    zoo_main([
        "train", "--algo", "sac", "--env", "urlb/walker-walk-v0", "-n", "40", "-f", "logs", "--eval-freq", "-1",
        "--seed", "0", "--num-threads", "1", "--pretrained", str(folder / "walker.zip"), "--hyperparams", *settings,
        "policy_kwargs:dict(net_arch=[16,16])", *data,
    ])  # fmt: skip
    run_dir = tmp_path / "logs" / "sac" / "urlb-walker-walk-v0_1"
    assert SAC.load(next(run_dir.glob("*.zip")), buffer_size=1)._n_updates == 5 + 20
    with pytest.raises(SystemExit, match="add --prior-buffer"):
        main(["--pretrained", str(folder / "walker.zip"), "--env", "urlb/walker-walk-v0", "--offline-updates", "3"])
