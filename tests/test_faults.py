"""
Faults injected into training: the package's own error names the cause and the step, and the
model in memory stays finite, can be saved, and learns on afterwards.
"""

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_semdice import SEMDICE
from tests.helpers import TINY, policy_parameters


class NaNAtStep(gym.Wrapper):
    """Returns a NaN observation at one given env step (counted over the wrapper's life)."""

    def __init__(self, env: gym.Env, nan_step: int):
        super().__init__(env)
        self.nan_step = nan_step
        self.steps = 0

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self.steps += 1
        if self.steps == self.nan_step:
            obs = np.full_like(obs, np.nan)
        return obs, reward, terminated, truncated, info


def _all_finite(model: SEMDICE) -> bool:
    return all(bool(th.isfinite(p).all()) for p in model.policy.parameters())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nan_observation_is_reported_when_collected(seed, tmp_path):
    nan_step = int(np.random.default_rng(seed).integers(10, 150))
    model = SEMDICE("MlpPolicy", NaNAtStep(gym.make("Pendulum-v1"), nan_step), **TINY)
    with pytest.raises(
        FloatingPointError, match=rf"observation from the env of env 0 holds NaN or inf at env step {nan_step}"
    ):
        model.learn(200)
    assert _all_finite(model)
    model.save(tmp_path / "model.zip")
    resumed = SEMDICE.load(tmp_path / "model.zip", env=gym.make("Pendulum-v1"))
    resumed.learn(100)
    assert _all_finite(resumed)


def test_nan_weights_are_refused_before_learning():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    with th.no_grad():
        model.actor.mu.weight[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match=r"actor's weights 'mu.weight' hold NaN"):
        model.learn(100)


@pytest.mark.parametrize("bad_call", [1, 2])
def test_nan_batch_in_a_middle_gradient_step_changes_no_weight(bad_call):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(80)
    sample = model.replay_buffer.sample
    calls = []

    def sample_with_a_nan_batch(*args, **kwargs):
        batch = sample(*args, **kwargs)
        calls.append(1)
        if len(calls) == bad_call + 1:
            batch.observations[3, 1] = float("nan")
        return batch

    model.replay_buffer.sample = sample_with_a_nan_batch
    updates_before = model._n_updates
    with pytest.raises(
        FloatingPointError, match=rf"batch's observations is nan at update {updates_before + bad_call + 1} "
    ):
        model.train(gradient_steps=4, batch_size=32)
    # The good steps before the bad one went through; the bad one changed nothing.
    assert model._n_updates == updates_before + bad_call
    assert _all_finite(model)


def test_nan_in_a_loss_names_the_term_and_the_update_and_changes_no_weight():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(70)
    with th.no_grad():
        model.mu_net.value_net[-1].bias.fill_(float("nan"))
    before = {name: p.detach().clone() for name, p in model.policy.named_parameters()}
    with pytest.raises(FloatingPointError, match=r"dual loss's f-divergence term is nan at update 7 \(env step 70\)"):
        model.train(gradient_steps=1, batch_size=32)
    for name, parameter in model.policy.named_parameters():
        assert th.equal(parameter, before[name]) or th.isnan(before[name]).any(), name
        assert th.isfinite(parameter).all() or name == "mu_net.value_net.5.bias", name


def test_loaded_replay_buffer_with_nan_observations_is_refused(tmp_path):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    model.learn(70)
    model.replay_buffer.observations[5] = np.nan
    model.save_replay_buffer(tmp_path / "buffer.pkl")
    fresh = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    previous = fresh.replay_buffer
    with pytest.raises(ValueError, match=r"buffer.pkl holds NaN or inf observations"):
        fresh.load_replay_buffer(tmp_path / "buffer.pkl")
    assert fresh.replay_buffer is previous


@pytest.mark.parametrize(
    ("rate", "error", "message"),
    [
        (float("nan"), ValueError, "gave nan at progress_remaining=0.6.*must be >= 0 and finite"),
        (float("inf"), ValueError, "gave inf at progress_remaining=0.6"),
        (-1e-3, ValueError, "gave -0.001 at progress_remaining=0.6"),
        ("fast", TypeError, "gave 'fast' at progress_remaining=0.6.*must be a float"),
    ],
)
def test_a_bad_learning_rate_from_the_schedule_changes_no_weight(rate, error, message):
    # A schedule that goes wrong part-way through training (here, once the first learn ends).
    went_wrong = []

    def schedule(progress_remaining: float):
        return rate if went_wrong else 3e-4

    model = SEMDICE("MlpPolicy", "Pendulum-v1", **{**TINY, "learning_rate": schedule})
    model.learn(70)
    went_wrong.append(True)
    model._current_progress_remaining = 0.6
    before = [parameter.detach().clone() for parameter in model.policy.parameters()]
    with pytest.raises(error, match=rf"learning_rate's schedule .*schedule.* {message}"):
        model.train(gradient_steps=1, batch_size=32)
    assert all(th.equal(parameter, old) for parameter, old in zip(model.policy.parameters(), before, strict=True))


def test_a_bad_optimizer_setting_names_the_optimizer_and_changes_no_weight():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY).learn(70)
    model.policy.dual_optimizer.param_groups[0]["eps"] = float("nan")
    before = policy_parameters(model)
    with pytest.raises(ValueError, match=r"nu and mu optimizer's param group\['eps'\] must be finite and >= 0"):
        model.train(gradient_steps=1, batch_size=32)
    assert th.equal(policy_parameters(model), before)
