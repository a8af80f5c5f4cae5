from types import SimpleNamespace

import numpy as np
import pytest
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_semdice import SEMDICE, DICEReplayBuffer, DictDICEReplayBuffer
from sb3_semdice.common.buffers import DICEReplayBufferSamples, DictDICEReplayBufferSamples, held_nbytes
from tests.helpers import EpisodeMarkerEnv

# The buffers are filled without updates on purpose.
pytestmark = pytest.mark.filterwarnings("ignore:total_timesteps=.*before any update")


def _collect(env_kwargs, buffer_size=10_000, steps=300, initial_state="p0", **model_kwargs):
    """Fill a SEMDICE model's buffer by SB3's own collection loop (no updates); "p0" keeps the first observations."""
    env = DummyVecEnv([lambda kw=kw: EpisodeMarkerEnv(**kw) for kw in env_kwargs])
    policy = "MultiInputPolicy" if env_kwargs[0].get("dict_observations") else "MlpPolicy"
    model = SEMDICE(
        policy,
        env,
        buffer_size=buffer_size,
        learning_starts=10**9,
        batch_size=16,
        seed=0,
        initial_state=initial_state,
        **model_kwargs,
    )
    model.learn(steps)
    return model


def _stored(model):
    """Every held transition's observation and the first observation of its episode, as [position, env, ...]."""
    buffer = model.replay_buffer
    size = buffer.buffer_size if buffer.full else buffer.pos
    positions = np.arange(size)
    if buffer.optimize_memory_usage and buffer.full:
        positions = np.delete(positions, buffer.pos)  # its observation is the newest next_obs
    grid = np.meshgrid(positions, np.arange(buffer.n_envs), indexing="ij")
    initial = buffer.initial_observations(grid[0].ravel(), grid[1].ravel())
    observations = buffer.observations
    if isinstance(observations, dict):
        observations, initial = observations["marker"], initial["marker"]
    return observations[positions], initial.reshape(len(positions), buffer.n_envs, -1)


def _assert_initial_observations_match(observations, initial):
    # Same env, same episode, t = 0.
    np.testing.assert_array_equal(initial[..., 0], observations[..., 0])
    np.testing.assert_array_equal(initial[..., 1], observations[..., 1])
    np.testing.assert_array_equal(initial[..., 2], 0)


@pytest.mark.parametrize("truncate", [False, True])
def test_two_envs_with_unequal_episode_lengths(truncate):
    model = _collect(
        [dict(env_id=0, episode_length=3, truncate=truncate), dict(env_id=1, episode_length=7, truncate=truncate)]
    )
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
    model = _collect(
        [
            dict(env_id=0, episode_length=4, dict_observations=True),
            dict(env_id=1, episode_length=6, dict_observations=True),
        ]
    )
    assert isinstance(model.replay_buffer, DictDICEReplayBuffer)
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)
    positions = np.arange(model.replay_buffer.pos)
    np.testing.assert_array_equal(model.replay_buffer.initial_observations(positions, positions % 2)["scalar"], 0)
    batch = model.replay_buffer.sample(32)
    assert isinstance(batch, DictDICEReplayBufferSamples)
    assert batch.initial_observations["scalar"].shape == (32,)
    np.testing.assert_array_equal(
        batch.initial_observations["marker"][:, 1].numpy(), batch.observations["marker"][:, 1].numpy()
    )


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


@pytest.mark.parametrize("buffer_size", [10_000, 26])
def test_replay_buffer_survives_save_and_load(tmp_path, buffer_size):
    envs = [dict(env_id=0, episode_length=3), dict(env_id=1, episode_length=5)]
    model = _collect(envs, buffer_size=buffer_size, steps=100)
    assert model.replay_buffer.full == (buffer_size < 100)
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    fresh = _collect(envs, buffer_size=buffer_size, steps=4)
    fresh.load_replay_buffer(tmp_path / "buffer.pkl")
    assert fresh.replay_buffer.pos == model.replay_buffer.pos
    for saved, loaded in zip(_stored(model), _stored(fresh), strict=True):
        np.testing.assert_array_equal(loaded, saved)
    # Collection goes on after loading; an env reset starts new episodes, never continues the saved ones.
    fresh.learn(60)
    observations, initial = _stored(fresh)
    _assert_initial_observations_match(observations, initial)


def test_memory_efficient_variant_with_wrap_around():
    model = _collect(
        [dict(env_id=0, episode_length=4), dict(env_id=1, episode_length=9)],
        buffer_size=26,
        steps=301,
        optimize_memory_usage=True,
        replay_buffer_kwargs=dict(handle_timeout_termination=False),
    )
    buffer = model.replay_buffer
    assert buffer.full and buffer.optimize_memory_usage and not hasattr(buffer, "next_observations")
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)
    batch = buffer.sample(256)
    np.testing.assert_array_equal(batch.initial_observations[:, :2].numpy(), batch.observations[:, :2].numpy())


@pytest.mark.parametrize("optimize_memory_usage", [False, True])
def test_every_held_transition_finds_its_episode_after_every_add(optimize_memory_usage):
    # Episodes of random lengths, some a single step, in a buffer of 7 steps per env: the tables
    # grow, wrap and forget at every phase. Observation [env, episode, t], as EpisodeMarkerEnv's.
    rng = np.random.default_rng(0)
    n_envs = 2
    buffer = DICEReplayBuffer(
        7 * n_envs,
        spaces.Box(-np.inf, np.inf, (3,), np.float32),
        spaces.Box(-1, 1, (1,), np.float32),
        n_envs=n_envs,
        optimize_memory_usage=optimize_memory_usage,
        handle_timeout_termination=False,
    )
    episode, t, length = np.zeros(n_envs), np.zeros(n_envs), rng.integers(1, 6, n_envs)
    for _ in range(200):
        obs = np.stack([np.arange(n_envs), episode, t], axis=1).astype(np.float32)
        done = t + 1 >= length
        buffer.add(obs, obs, np.zeros((n_envs, 1)), np.zeros(n_envs), done, [{}] * n_envs)
        t = np.where(done, 0, t + 1)
        episode += done
        length = np.where(done, rng.integers(1, 6, n_envs), length)
        observations, initial = _stored(SimpleNamespace(replay_buffer=buffer))
        _assert_initial_observations_match(observations, initial)
    assert episode.min() > 40


def test_episode_tables_forget_overwritten_episodes():
    # 301 steps of 3-step episodes is 100 episodes per env; a buffer of 13 steps per env holds at most 6 of them.
    model = _collect([dict(env_id=0, episode_length=3), dict(env_id=1, episode_length=2)], buffer_size=26, steps=301)
    for table in model.replay_buffer._episode_tables:
        assert len(table.start_steps) <= 16


def test_buffer_without_initial_observations_is_sb3s():
    model = _collect([dict(env_id=0, episode_length=3)], steps=50, initial_state="data")
    buffer = model.replay_buffer
    assert buffer.sample(8).initial_observations is None
    sb3_buffer = ReplayBuffer(buffer.buffer_size, buffer.observation_space, buffer.action_space)
    assert held_nbytes(buffer) == held_nbytes(sb3_buffer)
    with pytest.raises(ValueError, match="store_initial_observations=False"):
        buffer.initial_observations(np.arange(3), np.zeros(3, dtype=int))
    with pytest.raises(TypeError, match="store_initial_observations must be a bool"):
        DICEReplayBuffer(10, buffer.observation_space, buffer.action_space, store_initial_observations="yes")
    with pytest.raises(ValueError, match="do not pass store_initial_observations=False"):
        SEMDICE(
            "MlpPolicy", "Pendulum-v1", initial_state="p0", replay_buffer_kwargs=dict(store_initial_observations=False)
        )


@pytest.mark.parametrize("obs_size, action_size", [(24, 6), (78, 12)])  # walker, quadruped
def test_memory_within_one_percent_of_sb3(obs_size, action_size):
    observation_space = spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
    action_space = spaces.Box(-1, 1, (action_size,), np.float32)
    sb3_bytes = held_nbytes(ReplayBuffer(100_000, observation_space, action_space))
    buffer = DICEReplayBuffer(100_000, observation_space, action_space)
    assert sb3_bytes < held_nbytes(buffer) <= 1.01 * sb3_bytes
    # With 1000-step episodes (dm-control's), the full buffer's 100 episode starts still fit.
    table = buffer._episode_tables[0]
    for episode in range(100):
        table.append(1000 * episode, observation_space.sample(), oldest_held_step=0)
    assert held_nbytes(buffer) <= 1.01 * sb3_bytes


def test_buffer_saved_by_the_per_transition_version_gets_a_clear_error(tmp_path):
    buffer = DICEReplayBuffer(10, spaces.Box(-1, 1, (3,)), spaces.Box(-1, 1, (2,)))
    state = dict(vars(buffer), initial_observations=np.zeros((10, 1, 3)))
    with pytest.raises(ValueError, match="earlier sb3-semdice"):
        DICEReplayBuffer.__new__(DICEReplayBuffer).__setstate__(state)


def test_continuing_learn_keeps_the_running_episode():
    model = _collect([dict(env_id=0, episode_length=7)], steps=10)
    model.learn(10, reset_num_timesteps=False)
    observations, initial = _stored(model)
    _assert_initial_observations_match(observations, initial)
