"""The warm start's trial: the downstream task's rewards decide between the pre-trained actor and a fresh one."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC, TD3
from stable_baselines3.common.monitor import Monitor

from sb3_semdice.finetune import WarmStart, make_finetune_model
from sb3_semdice.finetune.trial import ActorTrial
from tests.helpers import MoveRightEnv, constant_prior

EPISODE = 20  # MoveRightEnv's time limit


def trial_model(prior_action: float, algo: str = "sac", starts: int = 2, steps: int = EPISODE, **kwargs):
    return make_finetune_model(
        algo,
        MoveRightEnv(),
        constant_prior(prior_action),
        warm_start=WarmStart(trial_starts=starts, trial_steps=steps),
        learning_starts=10,
        batch_size=16,
        seed=0,
        **kwargs,
    )


def test_the_trial_decides_on_the_mean_return_of_each_actor():
    trial = ActorTrial(starts=2, steps=5, seed=3, n_envs=2)
    assert [trial.start_seed(start) for start in range(2)] == [3, 5] and trial.total_steps == 40
    trial.add_try(0, np.array([1.0, 2.0]))
    trial.add_try(1, np.array([3.0, 0.0]))
    assert not trial.decided
    trial.add_try(0, np.array([1.0, 0.0]))
    trial.add_try(1, np.array([0.0, 0.5]))
    assert trial.decided and trial.mean_returns() == {"pretrained": 1.0, "fresh": 0.875} and trial.keeps_pretrained()


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_a_prior_that_is_good_for_the_task_is_kept(algo):
    model = trial_model(+0.95, algo)
    # The whole trial is the first rollout, and the updates start after it.
    model.learn(4 * EPISODE)
    assert model.num_timesteps == 4 * EPISODE and model._n_updates == 1 and not model.in_trial
    assert model.kept_pretrained is True and model.warm_start is not None
    assert model.trial_returns["pretrained"] > 18 > model.trial_returns["fresh"]
    actions = model.replay_buffer.actions[: 4 * EPISODE, 0, 0]
    np.testing.assert_allclose(actions[:EPISODE], 0.95, atol=1e-5)
    np.testing.assert_allclose(actions[2 * EPISODE : 3 * EPISODE], 0.95, atol=1e-5)
    # Each start state is tried by both actors.
    observations = model.replay_buffer.observations[:, 0, 0]
    assert observations[0] == observations[EPISODE] != observations[2 * EPISODE] == observations[3 * EPISODE]


def test_tries_are_cut_short_and_stored_as_cut():
    model = trial_model(+0.95, starts=1, steps=5)
    model.learn(30)
    buffer = model.replay_buffer
    # Cut, not ended: no try's last step is a terminal transition, and the second try starts where the first did.
    assert buffer.dones[:10, 0].tolist() == [0.0] * 10
    assert buffer.observations[5, 0, 0] == buffer.observations[0, 0, 0]
    np.testing.assert_allclose(buffer.next_observations[4, 0], buffer.observations[4, 0] + 0.05 * 0.95, atol=1e-6)


@pytest.mark.parametrize("algo", ["sac", "td3"])
def test_a_prior_that_is_bad_for_the_task_is_dropped_for_the_models_own_actor(algo):
    algo_class = SAC if algo == "sac" else TD3
    scratch = algo_class("MlpPolicy", MoveRightEnv(), seed=0, policy_kwargs=dict(net_arch=[16]))
    model = trial_model(-0.95, algo)
    model.learn(4 * EPISODE)
    assert model.kept_pretrained is False and model.warm_start is None and model.pretrained_actor is None
    assert model.trial_returns["pretrained"] < -18 < model.trial_returns["fresh"]
    # The actor is the one the same model from scratch starts with, one Adam step (at most the learning rate per
    # weight) after it: the first update comes right after the trial.
    assert model._n_updates == 1
    for key, value in scratch.actor.state_dict().items():
        th.testing.assert_close(model.actor.state_dict()[key], value, atol=1.01 * model.learning_rate, rtol=0)
    if algo == "td3":
        for key, value in scratch.actor.state_dict().items():
            th.testing.assert_close(model.actor_target.state_dict()[key], value)
    np.testing.assert_allclose(model.replay_buffer.actions[:EPISODE, 0, 0], -0.95, atol=1e-5)
    assert not np.allclose(model.replay_buffer.actions[EPISODE : 2 * EPISODE, 0, 0], -0.95, atol=0.1)
    # From there it trains as the algorithm does, and learns to push right.
    middle = np.zeros(1, np.float32)
    before = model.predict(middle, deterministic=True)[0][0]
    model.learn(600, reset_num_timesteps=False)
    assert model.predict(middle, deterministic=True)[0][0] > before + 0.1


def test_the_decision_is_logged_and_the_zip_is_sacs(tmp_path):
    model = trial_model(-0.95)
    model.learn(5 * EPISODE)
    assert model.logger.name_to_value.get("train/kept_pretrained", 0) == 0
    model.save(tmp_path / "model.zip")
    loaded = SAC.load(tmp_path / "model.zip")
    observation = np.array([0.3], np.float32)
    np.testing.assert_allclose(
        loaded.predict(observation, deterministic=True)[0], model.predict(observation, deterministic=True)[0]
    )


def test_learning_for_less_than_the_trial_is_refused():
    with pytest.raises(ValueError, match=r"no room after the warm start.s trial \(up to 80 steps\)"):
        trial_model(0.5).learn(50)


def test_the_trial_needs_a_buffer_that_can_store_cut_tries():
    with pytest.raises(ValueError, match="optimize_memory_usage=False"):
        trial_model(0.5, optimize_memory_usage=True, replay_buffer_kwargs=dict(handle_timeout_termination=False))


def test_a_monitor_that_refuses_early_resets_is_refused_before_the_trial():
    env = Monitor(MoveRightEnv(), allow_early_resets=False)
    model = make_finetune_model(
        "sac", env, constant_prior(0.5), warm_start=WarmStart(trial_starts=1, trial_steps=EPISODE), seed=0
    )
    with pytest.raises(ValueError, match=r"Monitor\(env, allow_early_resets=True\)"):
        model.learn(100)
    assert model.num_timesteps == 0


def test_trial_settings_are_checked():
    with pytest.raises(ValueError, match="trial_starts must be an int >= 0"):
        WarmStart(trial_starts=-1)
    with pytest.raises(ValueError, match="trial_steps must be an int >= 1"):
        WarmStart(trial_starts=1, trial_steps=0)
