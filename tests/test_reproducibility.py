"""
The same seed gives the same weights, and fixed runs end with fixed weights: a change that is meant to keep
behaviour must keep these digests.
"""

from __future__ import annotations

import hashlib

import gymnasium as gym
import pytest
import torch as th

import sb3_semdice.envs  # noqa: F401  (registers the urlb/... ids)
from sb3_semdice import SEMDICE
from tests.helpers import TINY, policy_parameters

# Recorded with torch 2.13.0 on a CPU, one thread; other builds may round differently.
DIGESTS = {
    ("Pendulum-v1", 800): "999064de89359cffb0863cb6514ed3a319a93e21ef713526b550d90cf1152d20",
    ("urlb/walker-pretrain-v0", 600): "27e080e1dafb42d200d5ebc8d536606e9c637289325df6a22a98b59d22a8a650",
}


def state_dict_digest(model: SEMDICE) -> str:
    """:return: the SHA-256 of the policy's parameters and buffers, in the order of their sorted names"""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.policy.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()


@pytest.mark.skipif(
    not th.__version__.startswith("2.13.0") or th.get_num_threads() != 1,
    reason="the digests were recorded with torch 2.13.0 on one thread",
)
@pytest.mark.parametrize(("env_id", "steps"), list(DIGESTS))
def test_fixed_runs_end_with_the_recorded_weights(env_id: str, steps: int) -> None:
    model = SEMDICE(
        "MlpPolicy",
        gym.make(env_id),
        learning_starts=200,
        batch_size=64,
        seed=0,
        device="cpu",
        policy_kwargs=dict(net_arch=[64, 64], state_net_arch=[64, 64]),
    )
    model.learn(steps)
    assert state_dict_digest(model) == DIGESTS[env_id, steps]


def test_same_seed_gives_identical_parameters():
    first, second = (SEMDICE("MlpPolicy", "Pendulum-v1", **TINY).learn(128) for _ in range(2))
    assert th.equal(policy_parameters(first), policy_parameters(second))
    other = SEMDICE("MlpPolicy", "Pendulum-v1", **{**TINY, "seed": 1}).learn(128)
    assert not th.equal(policy_parameters(first), policy_parameters(other))
