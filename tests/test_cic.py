"""CIC: its buffer against a hand computation, learning without env rewards, the skill schedule, save/load, the
contrastive loss, and the hand-off of its actor with a fixed skill to a plain SAC, at a tiny size."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import SACPolicy
from torch import nn

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice.baselines import CIC, APTReplayBuffer, CICEncoders, CICReplayBuffer, sac_from_cic

SMALL_NETS = {"net_arch": [16, 16], "encoder_net_arch": [16, 16]}
TINY = {"learning_starts": 100, "batch_size": 32, "knn_k": 4, "skill_dim": 8, "policy_kwargs": SMALL_NETS}


class _ChangedReward(gym.RewardWrapper):
    def reward(self, reward):
        return -100.0 * reward + 7.0


def _buffer(n_envs: int = 1) -> CICReplayBuffer:
    obs_space = spaces.Box(-np.inf, np.inf, shape=(3,), dtype=np.float32)
    return CICReplayBuffer(16, obs_space, spaces.Box(-1, 1, (1,)), device="cpu", n_envs=n_envs, skill_dim=2, knn_k=2)


def test_buffer_samples_each_transition_with_its_skill_and_rewards_its_embedding():
    buffer = _buffer(n_envs=2)
    buffer.state_encoder = nn.Linear(3, 2)
    for step in range(8):
        observations = np.array([[step, env, 0.0] for env in range(2)], dtype=np.float32)
        # Each transition's skill names its step and env, so a sample shows whether they stayed together.
        buffer.store_skills(observations[:, :2] / 10)
        # A huge stored reward: it must not reach the sampled batch.
        buffer.add(observations, observations + 1, np.zeros((2, 1)), np.full(2, 1e6), np.zeros(2), [{}, {}])
    samples = buffer.sample(12)
    observations, skills = samples.observations[:, :3], samples.observations[:, 3:]
    th.testing.assert_close(skills, observations[:, :2] / 10)
    th.testing.assert_close(samples.next_observations, th.cat([observations + 1, skills], dim=1))

    apt = APTReplayBuffer(16, spaces.Box(-np.inf, np.inf, (2,)), spaces.Box(-1, 1, (1,)), device="cpu", knn_k=2)
    expected = apt.intrinsic_reward(buffer.state_encoder(observations + 1).detach())
    th.testing.assert_close(samples.rewards, expected)
    assert samples.rewards.shape == (12, 1) and not th.any(samples.rewards > 1e3)

    transitions = buffer.sample_transitions(12)
    th.testing.assert_close(transitions.skills, transitions.observations[:, :2] / 10)
    th.testing.assert_close(transitions.next_observations, transitions.observations + 1)


def test_buffer_pickles_without_the_encoder_and_needs_one_to_sample():
    buffer = _buffer()
    buffer.add(np.zeros((1, 3)), np.ones((1, 3)), np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    buffer.state_encoder = nn.Linear(3, 2)
    assert buffer.__getstate__()["state_encoder"] is None and buffer.state_encoder is not None
    buffer.state_encoder = None
    with pytest.raises(RuntimeError, match="no state encoder"):
        buffer.sample(4)


def test_contrastive_loss_matches_hand_computation():
    th.manual_seed(0)
    encoders = CICEncoders(observation_dim=3, skill_dim=4, net_arch=[8], activation_fn=nn.ReLU)
    observations, next_observations, skills = th.randn(6, 3), th.randn(6, 3), th.rand(6, 4)
    loss = encoders.contrastive_loss(observations, next_observations, skills, temperature=0.5)

    queries = nn.functional.normalize(encoders.skill_net(skills), dim=1).double()
    keys = nn.functional.normalize(encoders.embed_transitions(observations, next_observations), dim=1).double()
    similarity = th.exp(queries @ keys.T / 0.5)
    negatives = similarity.sum(dim=1) - similarity.diagonal()
    expected = -th.log(similarity.diagonal() / negatives).mean()
    th.testing.assert_close(loss.double(), expected)


def test_cic_learns_on_pendulum_and_logs():
    model = CIC("MlpPolicy", "Pendulum-v1", seed=0, **TINY).learn(300)
    assert model.num_timesteps == 300
    assert model.observation_space == gym.make("Pendulum-v1").observation_space
    assert model.actor.latent_pi[0].in_features == 3 + 8  # the actor sees [s; z]
    for key in ("train/cic_loss", "train/intrinsic_reward", "train/knn_distance_rms", "train/actor_loss"):
        assert math.isfinite(model.logger.name_to_value[key]), key
    # Untrained, every skill matches every transition alike: the loss starts near log(batch_size - 1).
    assert model.logger.name_to_value["train/cic_loss"] < math.log(31) + 0.5
    assert model.replay_buffer.last_intrinsic_rewards.shape == (32, 1)
    assert model.replay_buffer.distance_rms.count > 0


def _networks_after_training(algo, env, **kwargs) -> list[th.Tensor]:
    model = algo("MlpPolicy", env, seed=0, **kwargs).learn(300)
    modules = [model.actor] + ([model.encoders] if isinstance(model, CIC) else [])
    return [param.detach().clone() for module in modules for param in module.parameters()]


def test_cic_training_ignores_env_rewards():
    plain = _networks_after_training(CIC, gym.make("Pendulum-v1"), **TINY)
    changed = _networks_after_training(CIC, _ChangedReward(gym.make("Pendulum-v1")), **TINY)
    assert all(th.equal(a, b) for a, b in zip(plain, changed, strict=True))
    # The check can fail: SAC itself, which reads the rewards, trains differently.
    sac_kwargs = {"learning_starts": 100, "batch_size": 32, "policy_kwargs": {"net_arch": [16, 16]}}
    sac_plain = _networks_after_training(SAC, gym.make("Pendulum-v1"), **sac_kwargs)
    sac_changed = _networks_after_training(SAC, _ChangedReward(gym.make("Pendulum-v1")), **sac_kwargs)
    assert not all(th.equal(a, b) for a, b in zip(sac_plain, sac_changed, strict=True))


def test_cic_learns_on_urlb_walker():
    env = gym.make("urlb/walker-pretrain-v0")
    model = CIC("MlpPolicy", env, seed=0, train_freq=2, **TINY).learn(300)
    stored = model.replay_buffer.rewards[: model.replay_buffer.pos]
    assert np.all(stored == 0.0)  # the pre-training env is reward-free ...
    intrinsic = model.replay_buffer.last_intrinsic_rewards
    assert intrinsic.std() > 0 and th.all(intrinsic > 0)  # ... and CIC learns from its own reward
    env.close()


def _skill_changes(skills: np.ndarray) -> list[int]:
    """:return: the steps at which a stored skill differs from the step before's"""
    return (np.flatnonzero(np.any(skills[1:] != skills[:-1], axis=-1)) + 1).tolist()


def test_skills_are_drawn_every_update_freq_steps_and_at_episode_starts():
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0, env_kwargs={"max_episode_steps": 70})
    model = CIC("MlpPolicy", env, seed=0, **{**TINY, "learning_starts": 1000}).learn(400)  # 200 steps of each env
    skills = model.replay_buffer.skills[:200]
    # Each env: 50 steps per skill, and a new one at each episode start (steps 70 and 140), which restarts the count.
    for env_index in range(2):
        assert _skill_changes(skills[:, env_index]) == [50, 70, 120, 140, 190]
    assert not np.any(skills[:, 0] == skills[:, 1])  # the envs draw their own
    assert np.all((skills >= 0) & (skills < 1)) and skills.std() > 0.2  # uniform on [0, 1]: 0.29
    # The current skills are those the envs act under next: the last stored ones, 10 steps into their draw.
    np.testing.assert_array_equal(model.skills, skills[-1])
    np.testing.assert_array_equal(model.skill_steps, [10, 10])


def test_predict_appends_the_current_or_given_skill():
    model = CIC("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    observations = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    given = np.random.default_rng(1).random((5, 8)).astype(np.float32)
    actions, _ = model.predict(observations, deterministic=True, skill=given)
    expected, _ = model.policy.predict(np.concatenate([observations, given], axis=1), deterministic=True)
    np.testing.assert_array_equal(actions, expected)
    current, _ = model.policy.predict(np.concatenate([observations[0], model.skills[0]]), deterministic=True)
    np.testing.assert_array_equal(model.predict(observations[0], deterministic=True)[0], current)
    with pytest.raises(ValueError, match=r"skill must have shape \(8,\) or \(5, 8\)"):
        model.predict(observations, skill=np.zeros(3))


def test_cic_save_load_round_trip(tmp_path):
    model = CIC("MlpPolicy", "Pendulum-v1", seed=0, **{**TINY, "knn_k": 5}).learn(150)
    model.save(tmp_path / "cic")
    loaded = CIC.load(tmp_path / "cic", env=gym.make("Pendulum-v1"))
    observations = np.random.default_rng(0).normal(size=(6, 3)).astype(np.float32)
    np.testing.assert_array_equal(loaded.skills, model.skills)
    np.testing.assert_array_equal(
        loaded.predict(observations, deterministic=True)[0], model.predict(observations, deterministic=True)[0]
    )
    for name, value in model.encoders.state_dict().items():
        assert th.equal(loaded.encoders.state_dict()[name], value), name
    assert loaded.encoders.optimizer.state_dict()["state"]  # the encoders' Adam moments came back too
    assert isinstance(loaded.replay_buffer, CICReplayBuffer) and loaded.replay_buffer.knn_k == 5
    assert loaded.replay_buffer.state_encoder is loaded.encoders.state_net
    loaded.learn(150)


def test_replay_buffer_round_trip_reattaches_the_encoder(tmp_path):
    model = CIC("MlpPolicy", "Pendulum-v1", seed=0, **TINY).learn(150)
    stored_skills = model.replay_buffer.skills[:150].copy()
    model.save_replay_buffer(tmp_path / "buffer")
    model.load_replay_buffer(tmp_path / "buffer")
    assert model.replay_buffer.state_encoder is model.encoders.state_net
    np.testing.assert_array_equal(model.replay_buffer.skills[:150], stored_skills)
    model.learn(50, reset_num_timesteps=False)


@pytest.mark.parametrize("use_sde", [False, True])
def test_sac_from_cic_acts_as_cic_under_the_fixed_skill(use_sde):
    cic = CIC("MlpPolicy", "Pendulum-v1", seed=0, use_sde=use_sde, **TINY).learn(200)
    skill = np.random.default_rng(0).random(8).astype(np.float32)
    sac = sac_from_cic(cic, gym.make("Pendulum-v1"), skill=skill, seed=1, learning_rate=1e-4)
    assert type(sac) is SAC and sac.learning_rate == 1e-4 and sac.use_sde == use_sde
    assert sac.actor.latent_pi[0].in_features == 3
    observations = np.random.default_rng(1).normal(size=(64, 3)).astype(np.float32)
    np.testing.assert_allclose(
        sac.predict(observations, deterministic=True)[0],
        cic.predict(observations, deterministic=True, skill=skill)[0],
        atol=1e-6,
    )
    obs_tensor = th.as_tensor(observations)
    mean, log_std, _ = sac.actor.get_action_dist_params(obs_tensor)
    cic_input = th.cat([obs_tensor, th.as_tensor(skill).expand(64, -1)], dim=1)
    cic_mean, cic_log_std, _ = cic.actor.get_action_dist_params(cic_input)
    th.testing.assert_close(mean, cic_mean, atol=1e-6, rtol=1e-5)
    th.testing.assert_close(log_std, cic_log_std, atol=1e-6, rtol=1e-5)
    # The SAC's actor holds copies: training it leaves CIC's alone.
    cic_weights = [param.clone() for param in cic.actor.parameters()]
    with th.no_grad():
        for param in sac.actor.parameters():
            param.add_(1.0)
    assert all(th.equal(a, b) for a, b in zip(cic_weights, cic.actor.parameters(), strict=True))


def test_sac_from_cic_fixes_the_authors_skill_by_default():
    cic = CIC("MlpPolicy", "Pendulum-v1", seed=0, **TINY)
    sac = sac_from_cic(cic, "Pendulum-v1")
    observations = np.random.default_rng(2).normal(size=(8, 3)).astype(np.float32)
    np.testing.assert_allclose(
        sac.predict(observations, deterministic=True)[0],
        cic.predict(observations, deterministic=True, skill=np.full(8, 0.5))[0],
        atol=1e-6,
    )


def test_sac_from_cic_refuses_what_it_cannot_fold():
    cic = CIC("MlpPolicy", "Pendulum-v1", **TINY)
    with pytest.raises(ValueError, match=r"skill must be a finite float or an array of shape \(8,\)"):
        sac_from_cic(cic, "Pendulum-v1", skill=np.zeros(3))
    with pytest.raises(ValueError, match="skill must be a finite"):
        sac_from_cic(cic, "Pendulum-v1", skill=math.nan)
    with pytest.raises(ValueError, match="net_arch, use_sde are CIC's"):
        sac_from_cic(cic, "Pendulum-v1", use_sde=True, policy_kwargs={"net_arch": [8]})
    with pytest.raises(ValueError, match="observation spaces differ"):
        sac_from_cic(cic, "MountainCarContinuous-v0")
    no_hidden_layer = CIC("MlpPolicy", "Pendulum-v1", **{**TINY, "policy_kwargs": {**SMALL_NETS, "net_arch": []}})
    with pytest.raises(ValueError, match="has none"):
        sac_from_cic(no_hidden_layer, "Pendulum-v1")


class _ScaledFlatten(FlattenExtractor):
    def forward(self, observations: th.Tensor) -> th.Tensor:
        return 2 * super().forward(observations)


def test_sac_from_cic_needs_the_flatten_extractor():
    kwargs = {**TINY, "policy_kwargs": {**SMALL_NETS, "features_extractor_class": _ScaledFlatten}}
    with pytest.raises(ValueError, match="needs SB3's FlattenExtractor"):
        sac_from_cic(CIC("MlpPolicy", "Pendulum-v1", **kwargs), "Pendulum-v1")


@pytest.mark.parametrize(
    ("env", "kwargs", "error", "match"),
    [
        ("CartPole-v1", {}, ValueError, r"continuous \(Box\) action space"),
        ("Pendulum-v1", {"skill_dim": 0}, ValueError, "skill_dim must be >= 1"),
        ("Pendulum-v1", {"skill_dim": 2.0}, TypeError, "skill_dim must be an int"),
        ("Pendulum-v1", {"skill_update_freq": 0}, ValueError, "skill_update_freq must be >= 1"),
        ("Pendulum-v1", {"temperature": 0.0}, ValueError, "temperature must be > 0"),
        ("Pendulum-v1", {"temperature": "0.5"}, TypeError, "temperature must be a float"),
        ("Pendulum-v1", {"batch_size": 16, "knn_k": 16}, ValueError, "exceed knn_k"),
        ("Pendulum-v1", {"n_steps": 3}, ValueError, "1-step"),
        ("Pendulum-v1", {"replay_buffer_class": ReplayBuffer}, ValueError, "CICReplayBuffer"),
        ("Pendulum-v1", {"optimize_memory_usage": True}, ValueError, "optimize_memory_usage"),
        ("Pendulum-v1", {"policy": SACPolicy}, ValueError, "CICPolicy subclass"),
        ("Pendulum-v1", {"policy": "MultiInputPolicy"}, ValueError, "MultiInputPolicy unknown"),
        ("Pendulum-v1", {"policy_kwargs": {"skill_dim": 4}}, ValueError, "Pass skill_dim to CIC itself"),
        ("Pendulum-v1", {"knn_k": 0, "batch_size": 32}, ValueError, "knn_k must be at least 1"),
    ],
)
def test_cic_rejects_bad_settings(env, kwargs, error, match):
    policy = kwargs.pop("policy", "MlpPolicy")
    with pytest.raises(error, match=match):
        CIC(policy, env, **kwargs)


def test_cic_rejects_dict_observations():
    env = gym.make("Pendulum-v1")
    dict_env = gym.wrappers.TransformObservation(
        env, lambda obs: {"state": obs}, spaces.Dict({"state": env.observation_space})
    )
    with pytest.raises(ValueError, match="Box observation space"):
        CIC("MlpPolicy", dict_env)
