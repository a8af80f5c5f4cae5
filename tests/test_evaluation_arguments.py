"""The evaluation's malformed arguments get clear errors at once, and its estimates leave the random streams alone."""

import random
import threading

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3 import SAC
from stable_baselines3.common.env_util import make_vec_env

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice import evaluation
from sb3_semdice.evaluation import EntropyEvalCallback, collect_states, state_entropy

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


class _EndlessEnv(gym.Env):
    """Random observations, and episodes that never end."""

    observation_space = spaces.Box(-1, 1, (2,), np.float32)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), {}

    def step(self, action):
        return self.np_random.uniform(-1, 1, 2).astype(np.float32), 0.0, False, False, {}


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (dict(max_episode_steps=0), ValueError, "max_episode_steps must be an int >= 1 or None, got 0"),
        (dict(max_episode_steps=10.0), ValueError, "max_episode_steps must be an int >= 1 or None, got 10.0"),
        (dict(seed="1"), TypeError, "seed must be an int or None, got '1'"),
        (dict(seed=True), TypeError, "seed must be an int or None, got True"),
        (dict(deterministic="yes"), TypeError, "deterministic must be a bool, got 'yes'"),
        (dict(scale=-1.0), ValueError, "Every entry of the scale must be > 0 and finite"),
        (dict(scale=[[1.0, 1.0, 1.0]]), ValueError, "scale must be one number or one per observation dimension"),
        (dict(scale={"walker": 1}), TypeError, 'scale must be None, "none", a domain name'),
    ],
)
def test_state_entropy_refuses_rollout_arguments(kwargs, error, message):
    with pytest.raises(error, match=message):
        state_entropy(**{"model": None, "env": ENV, "n_states": 100, "k": 3, "scale": "none", **kwargs})


def test_an_episode_longer_than_max_episode_steps_is_refused():
    with pytest.raises(RuntimeError, match=r"An episode of _EndlessEnv has run 50 steps .*\(max_episode_steps\)"):
        state_entropy(None, _EndlessEnv(), n_states=100, k=3, scale="none", max_episode_steps=50)
    # The bound is per episode: 100 states of 20-step episodes need no more.
    env = gym.wrappers.TimeLimit(_EndlessEnv(), max_episode_steps=20)
    assert np.isfinite(state_entropy(None, env, n_states=100, k=3, scale="none", max_episode_steps=20))


def test_an_environment_without_a_time_limit_gets_the_default_bound(monkeypatch):
    monkeypatch.setattr(evaluation, "DEFAULT_MAX_EPISODE_STEPS", 300)
    with pytest.raises(
        RuntimeError, match=r"has run 300 steps .*DEFAULT_MAX_EPISODE_STEPS.*gymnasium.wrappers.TimeLimit"
    ):
        collect_states(None, _EndlessEnv(), n_states=100)
    # An environment's time limit is its bound, whichever is larger.
    assert evaluation.episode_bound(gym.wrappers.TimeLimit(_EndlessEnv(), 500), None)[0] == 500
    assert evaluation.episode_bound(gym.make(ENV), None) == (200, "the environment's time limit")


def _random_streams() -> tuple:
    return np.random.get_state()[1].copy(), random.getstate(), th.get_rng_state()


@pytest.mark.parametrize("seed", [3, None])
@pytest.mark.parametrize("policy", ["random", "model"])
def test_state_entropy_leaves_every_random_stream_as_it_was(seed, policy):
    env = gym.make(ENV)
    model = (
        SAC("MlpPolicy", env, buffer_size=100, policy_kwargs=dict(net_arch=[8]), seed=0) if policy == "model" else None
    )
    env.action_space.seed(5)
    action_space_state = env.action_space.np_random.bit_generator.state
    before = _random_streams()
    state_entropy(model, env, n_states=200, k=3, scale="none", seed=seed)
    after = _random_streams()
    assert np.array_equal(before[0], after[0]) and before[1] == after[1] and th.equal(before[2], after[2])
    assert env.action_space.np_random.bit_generator.state == action_space_state


def test_entropy_callback_refuses_an_environment_with_other_spaces():
    model = SAC("MlpPolicy", ENV, buffer_size=100, policy_kwargs=dict(net_arch=[8]), seed=0)
    callback = EntropyEvalCallback(eval_env=_EndlessEnv(), eval_freq=10_000, n_states=100, scale="none", verbose=0)
    # At the start of learn, not at the first evaluation 10 000 steps in.
    message = (
        r"environment _EndlessEnv does not fit the model: the observation spaces differ \(the model has .*, "
        r"the environment has Box\(-1.0, 1.0, \(2,\)"
    )
    with pytest.raises(ValueError, match=message):
        model.learn(10, callback=callback)
    assert model.num_timesteps == 0


@pytest.mark.parametrize(
    ("kwargs", "error", "message"),
    [
        (dict(eval_freq=-5), ValueError, "eval_freq must be an int >= 1, got -5"),
        (dict(eval_freq="100"), ValueError, "eval_freq must be an int >= 1, got '100'"),
        (dict(n_states=100.0), TypeError, "n_states must be an int"),
        (dict(k=0), ValueError, "k must be >= 1"),
        (dict(seed=1.5), TypeError, "seed must be an int or None, got 1.5"),
        (dict(env_id=None, eval_env=None, scale=0.0), ValueError, "Every entry of the scale must be > 0"),
        (dict(env_id=None, scale="walkers"), ValueError, "Unknown scale 'walkers'"),
        (dict(env_id=3), TypeError, "env_id must be an environment id"),
        (dict(env_kwargs=["render_mode"]), TypeError, "env_kwargs must be a dict"),
        (dict(env_id=None, eval_env=_EndlessEnv(), env_kwargs={}), ValueError, "env_kwargs are for an environment"),
        (dict(log_path=3), TypeError, "log_path must be a folder"),
        (dict(best_model_save_path=True), TypeError, "best_model_save_path must be a folder"),
        (dict(verbose="1"), TypeError, "verbose must be an int, got '1'"),
        (dict(max_episode_steps=0), ValueError, "max_episode_steps must be an int >= 1 or None"),
    ],
)
def test_entropy_callback_refuses_arguments_at_construction(kwargs, error, message):
    with pytest.raises(error, match=message):
        EntropyEvalCallback(**{"env_id": WALKER, **kwargs})


def test_state_entropy_refuses_an_environment_of_other_spaces_naming_both():
    model = SAC("MlpPolicy", ENV, learning_starts=10, policy_kwargs=dict(net_arch=[8]))
    message = r"The environment MountainCarContinuous-v0 does not fit the model: the observation spaces differ \("
    with pytest.raises(ValueError, match=message):
        state_entropy(model, "MountainCarContinuous-v0", n_states=100, scale="none")
