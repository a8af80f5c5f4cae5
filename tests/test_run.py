"""Learning: on each kind of env and VecEnv, with schedules, callbacks, gSDE and every logged diagnostic."""

import contextlib

import gymnasium as gym
import numpy as np
import pytest
import shimmy
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env

from sb3_semdice import SEMDICE
from sb3_semdice.semdice import SEMDICEPolicy
from tests.helpers import TINY, policy_parameters

gym.register_envs(shimmy)


LOGGED = [
    "dual_loss",
    "initial_state_term",
    "divergence_term",
    "log_partition_term",
    "mean_e",
    "mean_w",
    "w_ess",
    "proposal_ess",
    "f_divergence",
    "q_loss",
    "actor_loss",
    "ent_coef",
    "alpha",
    "dual_state_entropy",
    "log_density_std",
    "density_dim",
]


@pytest.mark.parametrize("f_divergence", ["soft_chisq", "chisq", "kl"])
@pytest.mark.parametrize("initial_state", ["data", "p0"])
def test_learns_on_pendulum_and_logs_every_diagnostic(f_divergence, initial_state):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", f_divergence=f_divergence, initial_state=initial_state, **TINY)
    before = policy_parameters(model).clone()
    model.learn(160)
    assert model._n_updates == 160 - TINY["learning_starts"]
    assert not th.equal(before, policy_parameters(model))
    for key in LOGGED:
        value = model.logger.name_to_value[f"train/{key}"]
        assert np.isfinite(value), key
    logged = model.logger.name_to_value
    parts = logged["train/initial_state_term"] + logged["train/divergence_term"] + logged["train/log_partition_term"]
    assert logged["train/dual_loss"] == pytest.approx(parts, rel=1e-4, abs=1e-4)
    for fraction in ("w_ess", "proposal_ess"):
        assert 1 / TINY["batch_size"] - 1e-6 <= logged[f"train/{fraction}"] <= 1.0 + 1e-6


def test_learns_on_shimmy_walker_with_dict_observations():
    env = gym.make("dm_control/walker-walk-v0")
    assert env.observation_space["height"].shape == ()
    model = SEMDICE("MultiInputPolicy", env, **TINY)
    model.learn(96)
    assert model._n_updates > 0
    obs, _ = env.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    assert action.shape == (6,) and env.action_space.contains(action.astype(env.action_space.dtype))


def test_dual_loss_decreases_on_a_fixed_buffer():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", learning_starts=2000, batch_size=256, learning_rate=1e-3, seed=0)
    model.learn(2000)  # fills the buffer with random-action data, no updates yet
    losses = []
    for _ in range(250):
        model.train(gradient_steps=1, batch_size=256)
        losses.append(model.logger.name_to_value["train/dual_loss"])
    first, last = np.mean(losses[:40]), np.mean(losses[-40:])
    assert last < first - 0.03, (first, last)


def test_never_reads_rewards():
    def make(reward_scale):
        env = gym.wrappers.TransformReward(gym.make("Pendulum-v1"), lambda r: reward_scale * r + 7.0)
        model = SEMDICE("MlpPolicy", env, **TINY)
        model.learn(128)
        return model

    original, changed = make(1.0), make(-50.0)
    assert th.equal(policy_parameters(original), policy_parameters(changed))
    rewards_differ = not np.allclose(original.replay_buffer.rewards[:100], changed.replay_buffer.rewards[:100])
    assert rewards_differ


def test_predict_deterministic_and_stochastic():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    obs = np.array([0.3, -0.2, 0.1], dtype=np.float32)
    deterministic = {float(model.predict(obs, deterministic=True)[0][0]) for _ in range(5)}
    stochastic = {float(model.predict(obs, deterministic=False)[0][0]) for _ in range(5)}
    assert len(deterministic) == 1 and len(stochastic) == 5


def test_vec_env_with_several_envs_and_device_auto():
    env = make_vec_env("Pendulum-v1", n_envs=3, seed=0)
    model = SEMDICE("MlpPolicy", env, device="auto", **TINY)
    model.learn(300)
    assert model.num_timesteps == 300
    assert model.device.type == ("cuda" if th.cuda.is_available() else "cpu")
    assert model.replay_buffer.observations.shape[1] == 3


def test_callbacks_progress_bar_and_tensorboard(tmp_path):
    class CountSteps(BaseCallback):
        calls = 0

        def _on_step(self) -> bool:
            CountSteps.calls += 1
            return True

    model = SEMDICE("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path), **TINY)
    model.learn(100, callback=CountSteps(), progress_bar=True, tb_log_name="semdice")
    assert CountSteps.calls == 100
    event_files = list(tmp_path.glob("semdice_1/events.out.tfevents.*"))
    assert event_files and event_files[0].stat().st_size > 0


def test_learning_rate_schedule_and_gradient_penalties():
    model = SEMDICE(
        "MlpPolicy",
        "Pendulum-v1",
        learning_rate=lambda progress: 1e-3 * progress,
        nu_grad_penalty=1.0,
        mu_grad_penalty=1.0,
        grad_penalty_threshold=0.1,
        **TINY,
    )
    model.learn(128)
    assert model.policy.dual_optimizer.param_groups[0]["lr"] < 1e-3 * 0.6
    assert np.isfinite(model.logger.name_to_value["train/dual_loss"])


@pytest.mark.parametrize("gradient_steps, train_freq", [(2, 1), (-1, 4)])
def test_gsde_with_several_gradient_steps_per_call(gradient_steps, train_freq):
    model = SEMDICE(
        "MlpPolicy", "Pendulum-v1", use_sde=True, gradient_steps=gradient_steps, train_freq=train_freq, **TINY
    )
    model.learn(96)
    expected_updates = 2 * (96 - 64) if gradient_steps == 2 else 96 - 64
    assert model._n_updates == expected_updates
    assert all(th.isfinite(p).all() for p in model.policy.parameters())


@pytest.mark.parametrize("domain", ["walker", "quadruped", "jaco"])
def test_learns_on_each_urlb_pretraining_id(domain):
    import sb3_semdice.envs  # noqa: F401

    model = SEMDICE("MlpPolicy", f"urlb/{domain}-pretrain-v0", **TINY)
    model.learn(300)
    assert model._n_updates == 300 - TINY["learning_starts"]
    assert np.isfinite(model.logger.name_to_value["train/dual_loss"])
    assert np.all(model.replay_buffer.rewards[:300] == 0)  # the pre-training ids pay nothing


class SmallPolicy(SEMDICEPolicy):
    """A policy subclass, as SB3 users write them."""


@pytest.mark.parametrize("algorithm", [SAC, SEMDICE])
def test_code_written_for_sac_runs_with_semdice_in_its_place(tmp_path, algorithm):
    # SB3's own tests build SAC with buffers smaller than its batch of 256, and catch AssertionError for spaces.
    policy = SmallPolicy if algorithm is SEMDICE else "MlpPolicy"
    warns = pytest.warns(UserWarning, match="buffer_size=100 is below batch_size=256")
    with warns if algorithm is SEMDICE else contextlib.nullcontext():
        model = algorithm(
            policy, "Pendulum-v1", buffer_size=100, batch_size=256, learning_starts=50, policy_kwargs=dict(net_arch=[8])
        )
    model.learn(80)
    model.save(tmp_path / "model")
    loaded = algorithm.load(tmp_path / "model")
    observation = np.zeros(3, dtype=np.float32)
    assert loaded.predict(observation, deterministic=True)[0].shape == (1,)
    np.testing.assert_array_equal(
        loaded.predict(observation, deterministic=True)[0], model.predict(observation, deterministic=True)[0]
    )
    with pytest.raises(AssertionError):
        algorithm("MlpPolicy", "CartPole-v1")
