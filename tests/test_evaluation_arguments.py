"""The evaluation's malformed arguments get clear errors at once, and its estimates leave the random streams alone."""

import threading

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice.evaluation import EntropyEvalCallback, state_entropy

ENV = "Pendulum-v1"
WALKER = "urlb/walker-pretrain-v0"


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
        # at construction, not eval_freq steps into training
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
