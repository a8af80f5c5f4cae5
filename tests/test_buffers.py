import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_semdice import SEMDICE, DICEReplayBuffer, DictDICEReplayBuffer
from sb3_semdice.common.buffers import DICEReplayBufferSamples, DictDICEReplayBufferSamples
from tests.helpers import EpisodeMarkerEnv


def _collect(env_kwargs, buffer_size=10_000, steps=300, **model_kwargs):
    """Fill a SEMDICE model's buffer by SB3's own collection loop (no updates)."""
    env = DummyVecEnv([lambda kw=kw: EpisodeMarkerEnv(**kw) for kw in env_kwargs])
    policy = "MultiInputPolicy" if env_kwargs[0].get("dict_observations") else "MlpPolicy"
    model = SEMDICE(policy, env, buffer_size=buffer_size, learning_starts=10**9, batch_size=16, seed=0, **model_kwargs)
    model.learn(steps)
    return model


def _stored(model):
    buffer = model.replay_buffer
    size = buffer.buffer_size if buffer.full else buffer.pos
    observations, initial = buffer.observations, buffer.initial_observations
    if isinstance(observations, dict):
        observations, initial = observations["marker"], initial["marker"]
    return observations[:size], initial[:size]


def _assert_initial_observations_match(observations, initial):
    # Same env, same episode, t = 0.
    np.testing.assert_array_equal(initial[..., 0], observations[..., 0])
    np.testing.assert_array_equal(initial[..., 1], observations[..., 1])
    np.testing.assert_array_equal(initial[..., 2], 0)


@pytest.mark.parametrize("truncate", [False, True])
def test_two_envs_with_unequal_episode_lengths(truncate):
    model = _collect([dict(env_id=0, episode_length=3, truncate=truncate), dict(env_id=1, episode_length=7, truncate=truncate)])
    observations, initial = _stored(model)
    assert observations[..., 1].max() > 10  # many episodes seen
    _assert_initial_observations_match(observations, initial)
    # The two envs were filed separately.
    np.testing.assert_array_equal(initial[:, 1, 0], 1)


def test_buffer_wrap_around_keeps_each_transition_with_its_episode():
    model = _collect([dict(env_id=0, episode_length=4), dict(env_id=1, episode_length=9)], buffer_size=26, steps=301)
    assert model.replay_buffer.full
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)


def test_dict_observations_with_scalar_entries():
    model = _collect([dict(env_id=0, episode_length=4, dict_observations=True), dict(env_id=1, episode_length=6, dict_observations=True)])
    assert isinstance(model.replay_buffer, DictDICEReplayBuffer)
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)
    np.testing.assert_array_equal(model.replay_buffer.initial_observations["scalar"][: model.replay_buffer.pos], 0)
    batch = model.replay_buffer.sample(32)
    assert isinstance(batch, DictDICEReplayBufferSamples)
    assert batch.initial_observations["scalar"].shape == (32,)
    np.testing.assert_array_equal(batch.initial_observations["marker"][:, 1].numpy(), batch.observations["marker"][:, 1].numpy())


def test_samples_carry_initial_observations_and_mask_only_terminations():
    model = _collect([dict(env_id=0, episode_length=3, truncate=True), dict(env_id=1, episode_length=5, truncate=True)])
    assert isinstance(model.replay_buffer, DICEReplayBuffer)
    batch = model.replay_buffer.sample(256)
    assert isinstance(batch, DICEReplayBufferSamples)
    np.testing.assert_array_equal(batch.initial_observations[:, :2].numpy(), batch.observations[:, :2].numpy())
    np.testing.assert_array_equal(batch.initial_observations[:, 2].numpy(), 0)
    assert float(batch.dones.sum()) == 0  # time-limit truncations are not terminations
    terminated = _collect([dict(env_id=0, episode_length=3)]).replay_buffer.sample(256)
    assert float(terminated.dones.sum()) > 0
    ends = terminated.next_observations[:, 2] == 3
    np.testing.assert_array_equal(terminated.dones.flatten().numpy(), ends.float().numpy())


def test_replay_buffer_survives_save_and_load(tmp_path):
    model = _collect([dict(env_id=0, episode_length=3), dict(env_id=1, episode_length=5)], steps=100)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    fresh = _collect([dict(env_id=0, episode_length=3), dict(env_id=1, episode_length=5)], steps=4)
    fresh.load_replay_buffer(tmp_path / "buffer.pkl")
    assert fresh.replay_buffer.pos == model.replay_buffer.pos
    np.testing.assert_array_equal(fresh.replay_buffer.initial_observations, model.replay_buffer.initial_observations)
    # Collection goes on after loading; an env reset starts new episodes, never continues the saved ones.
    fresh.learn(60)
    observations, initial = _stored(fresh)
    _assert_initial_observations_match(observations[-30:], initial[-30:])


def test_continuing_learn_keeps_the_running_episode():
    model = _collect([dict(env_id=0, episode_length=7)], steps=10)
    model.learn(10, reset_num_timesteps=False)
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)
