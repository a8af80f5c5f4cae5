"""Policy expansion: the critic keeps a prior that is good for the task and overrules one that is bad."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_semdice import SEMDICE
from sb3_semdice.finetune import finetune_kwargs, make_finetune_model
from sb3_semdice.finetune.expansion import ExpansionSAC, prior_probability
from tests.helpers import MoveRightEnv, constant_prior


def expansion_model(prior: SEMDICE, **kwargs) -> ExpansionSAC:
    return ExpansionSAC(
        env=MoveRightEnv(),
        pretrained=prior,
        learning_starts=100,
        batch_size=64,
        seed=0,
        **{**finetune_kwargs("sac", prior), **kwargs},
    )


def greedy_prior_share(model: ExpansionSAC, states: int = 64) -> float:
    observations = th.linspace(-1, 1, states).unsqueeze(1)
    with th.no_grad():
        prior = model.policy.prior(observations, deterministic=True)
        learner = model.actor(observations, deterministic=True)
        return model.policy.choose_prior(observations, prior, learner, greedy=True).float().mean().item()


def test_prior_probability_is_a_softmax_of_the_two_values():
    q_prior, q_learner = th.tensor([1.0, 3.0, 2.0]), th.tensor([1.0, 1.0, 4.0])
    raw = prior_probability(q_prior, q_learner, inverse_temperature=0.5, normalize=False)
    softmax = th.softmax(0.5 * th.stack([q_prior, q_learner]), dim=0)[0]
    th.testing.assert_close(raw, softmax)
    assert raw[0] == 0.5
    # Normalised, the choice does not depend on the scale of the rewards far from 0.
    big = prior_probability(100 * q_prior, 100 * q_learner, inverse_temperature=2.0)
    bigger = prior_probability(1000 * q_prior, 1000 * q_learner, inverse_temperature=2.0)
    th.testing.assert_close(big, bigger, atol=2e-3, rtol=0)
    assert prior_probability(q_prior, q_learner, 0.0).eq(0.5).all()


@pytest.mark.parametrize(("prior_action", "kept"), [(0.95, True), (-0.95, False)])
def test_a_good_prior_is_kept_and_a_bad_one_overruled(prior_action, kept):
    model = expansion_model(constant_prior(prior_action)).learn(600)
    share = greedy_prior_share(model)
    if kept:
        assert share > 0.9
    else:
        assert share < 0.1
        # The learner has learnt to push right, where the prior pushes left.
        assert model.predict(np.zeros(1, dtype=np.float32), deterministic=True)[0][0] > 0


def test_predict_executes_the_arbitrated_greedy_action_and_survives_save_and_load(tmp_path):
    model = expansion_model(constant_prior(-0.95)).learn(200)
    observations = np.linspace(-1, 1, 16, dtype=np.float32).reshape(-1, 1)
    actions, _ = model.predict(observations, deterministic=True)
    tensor = th.as_tensor(observations)
    with th.no_grad():
        prior = model.policy.prior(tensor, deterministic=True)
        learner = model.actor(tensor, deterministic=True)
        chosen = model.policy.choose_prior(tensor, prior, learner, greedy=True)
    np.testing.assert_allclose(actions, th.where(chosen.unsqueeze(1), prior, learner).numpy(), rtol=0, atol=1e-6)

    model.save(tmp_path / "expansion")
    loaded = ExpansionSAC.load(tmp_path / "expansion")
    np.testing.assert_array_equal(loaded.predict(observations, deterministic=True)[0], actions)
    assert loaded.policy.inverse_temperature == model.policy.inverse_temperature

    sac = model.learner_as_sac()
    sac.save(tmp_path / "learner")
    np.testing.assert_allclose(
        SAC.load(tmp_path / "learner").predict(observations, deterministic=True)[0],
        model.actor(tensor, deterministic=True).detach().numpy(),
        rtol=0,
        atol=1e-6,
    )


def test_the_prior_stays_frozen_and_the_learner_starts_fresh_or_from_the_prior():
    prior = constant_prior(0.5)
    model = expansion_model(prior)
    before = {key: value.clone() for key, value in model.policy.prior.state_dict().items()}
    assert not th.allclose(model.actor.mu.bias, prior.actor.mu.bias)
    model.learn(300)
    for key, value in model.policy.prior.state_dict().items():
        th.testing.assert_close(value, before[key], atol=0, rtol=0)
    copied = expansion_model(prior, learner="prior")
    th.testing.assert_close(copied.actor.mu.bias, prior.actor.mu.bias)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"learner": "warm"}, "learner must be one of"),
        ({"policy_warmup": "yes"}, "policy_warmup must be True or False"),
    ],
)
def test_bad_arguments_are_named(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        expansion_model(constant_prior(0.5), **kwargs)


def test_bad_inverse_temperature_is_named():
    prior = constant_prior(0.5)
    kwargs = finetune_kwargs("sac", prior)
    kwargs["policy_kwargs"]["inverse_temperature"] = -1.0
    with pytest.raises(ValueError, match="inverse_temperature must be a number >= 0"):
        ExpansionSAC(env=MoveRightEnv(), pretrained=prior, **kwargs)


def test_make_finetune_model_builds_policy_expansion_on_request(tmp_path):
    prior = constant_prior(0.5)
    prior.save(tmp_path / "prior")
    model = make_finetune_model(
        "sac", MoveRightEnv(), tmp_path / "prior.zip", expansion={"learner": "prior", "inverse_temperature": 2.0}
    )
    assert isinstance(model, ExpansionSAC) and model.policy.inverse_temperature == 2.0
    th.testing.assert_close(model.policy.prior.mu.bias, prior.actor.mu.bias)
    th.testing.assert_close(model.actor.mu.bias, prior.actor.mu.bias)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        (dict(algo="td3", expansion=True), ValueError, "Policy expansion is built on SAC, not TD3"),
        (dict(expansion=True, copy_critic=True), ValueError, "replaces the warm start and copies no critic"),
        (dict(expansion={"temperature": 1.0}), ValueError, r"Unknown expansion settings \['temperature'\]"),
        (dict(expansion="yes"), TypeError, "expansion must be True, False, None or a dict"),
    ],
)
def test_make_finetune_model_refuses_expansion_it_cannot_build(kwargs, error, match):
    kwargs = {"algo": "sac", **kwargs}
    with pytest.raises(error, match=match):
        make_finetune_model(kwargs.pop("algo"), MoveRightEnv(), constant_prior(0.5), **kwargs)
