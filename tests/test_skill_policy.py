"""CIC's state entropy: the evaluation rollouts redraw its skills as pre-training does, or hold the fine-tuning
skill."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_semdice.baselines import CIC, sac_from_cic
from sb3_semdice.evaluation import SkillPolicy, collect_states, state_entropy

SKILL_DIM = 4
EPISODE = 70


@pytest.fixture(scope="module")
def cic() -> CIC:
    policy_kwargs = {"net_arch": [16, 16], "encoder_net_arch": [16]}
    return CIC("MlpPolicy", "Pendulum-v1", skill_dim=SKILL_DIM, batch_size=32, policy_kwargs=policy_kwargs, seed=0)


def _short_pendulum() -> gym.Env:
    return gym.make("Pendulum-v1", max_episode_steps=EPISODE)


def _skills_acted_under(cic: CIC, monkeypatch, policy: SkillPolicy, n_states: int) -> np.ndarray:
    """:return: the skill of each action of a rollout of ``policy``, shape [n_states, skill_dim]"""
    skills = []
    predict = CIC.predict

    def recording(self, observation, state=None, episode_start=None, deterministic=False, skill=None):
        skills.append(np.array(skill))
        return predict(self, observation, state, episode_start, deterministic, skill)

    monkeypatch.setattr(CIC, "predict", recording)
    collect_states(policy, _short_pendulum(), n_states=n_states, seed=0)
    return np.stack(skills)


def test_skills_are_redrawn_as_in_pretraining(cic, monkeypatch):
    skills = _skills_acted_under(cic, monkeypatch, SkillPolicy(cic), n_states=2 * EPISODE)
    changes = (np.flatnonzero(np.any(skills[1:] != skills[:-1], axis=-1)) + 1).tolist()
    # 50 steps per skill (CIC's skill_update_freq), and a new one at each episode start, which restarts the count.
    assert changes == [50, EPISODE, EPISODE + 50]
    assert np.all((skills >= 0) & (skills < 1))


def test_a_fixed_skill_holds_for_the_whole_rollout(cic, monkeypatch):
    skills = _skills_acted_under(cic, monkeypatch, SkillPolicy(cic, skill=0.5), n_states=2 * EPISODE)
    np.testing.assert_array_equal(skills, np.full((2 * EPISODE, SKILL_DIM), 0.5))


def test_a_seeded_measurement_repeats_and_leaves_the_callers_generators_alone(cic):
    torch_state, numpy_state = th.random.get_rng_state(), np.random.get_state()
    measure = dict(n_states=2 * EPISODE, k=3, scale="none", seed=1)
    first = state_entropy(SkillPolicy(cic), _short_pendulum(), **measure)
    assert state_entropy(SkillPolicy(cic), _short_pendulum(), **measure) == first
    assert state_entropy(SkillPolicy(cic), _short_pendulum(), **{**measure, "seed": 2}) != first
    assert th.equal(th.random.get_rng_state(), torch_state)
    assert all(np.array_equal(now, before) for now, before in zip(np.random.get_state(), numpy_state, strict=True))


def test_the_fine_tuning_skill_visits_the_states_of_the_actor_fine_tuning_starts_from(cic):
    sac: SAC = sac_from_cic(cic, "Pendulum-v1")
    states = [
        collect_states(policy, _short_pendulum(), n_states=EPISODE, deterministic=True)
        for policy in (SkillPolicy(cic, skill=0.5), sac)
    ]
    np.testing.assert_allclose(states[0], states[1], atol=1e-4, rtol=0)


def test_skill_policy_is_for_cic():
    with pytest.raises(TypeError, match="SkillPolicy acts for a CIC model, not SAC"):
        SkillPolicy(SAC("MlpPolicy", "Pendulum-v1"))
