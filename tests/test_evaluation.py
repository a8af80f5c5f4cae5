"""State-entropy evaluation: the k-NN estimator on known distributions, the rollout protocol, the shipped
per-domain scales and the training callback."""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.logger import configure

import sb3_semdice.envs  # noqa: F401  (registers urlb/...)
from sb3_semdice import SEMDICE
from sb3_semdice.common.density import kozachenko_leonenko_entropy
from sb3_semdice.evaluation import (
    DEFAULT_K,
    EntropyEvalCallback,
    collect_states,
    env_domain,
    load_entropy_scales,
    resolve_scale,
    state_entropy,
)

# Pendulum-v1: 3-D observations, 200-step episodes.
TINY_ENV = "Pendulum-v1"


def _tiny_sac(seed: int = 0) -> SAC:
    return SAC(
        "MlpPolicy", TINY_ENV, learning_starts=50, batch_size=32, policy_kwargs={"net_arch": [16, 16]}, seed=seed
    )


# Sample sizes and tolerances: with N = 5000 and k = 12, the estimator's error over repeated draws was
# measured at ~0.01 (1-D), ~0.05 (3-D) and ~0.1 +/- 0.05 nats (10-D) for mildly anisotropic Gaussians;
# tolerances leave 2-3x. (Its bias grows with anisotropy: stds 0.5..2 in 10-D give ~+0.43.)
@pytest.mark.parametrize(("dim", "tolerance"), [(1, 0.05), (3, 0.12), (10, 0.3)])
def test_kl_estimator_matches_gaussian_entropy(dim, tolerance):
    generator = th.Generator().manual_seed(dim)
    rotation, _ = th.linalg.qr(th.randn(dim, dim, generator=generator, dtype=th.float64))
    stds = th.linspace(0.8, 1.25, dim, dtype=th.float64) * 3.0
    points = (th.randn(5000, dim, generator=generator, dtype=th.float64) * stds) @ rotation.T
    exact = 0.5 * dim * math.log(2 * math.pi * math.e) + float(th.log(stds).sum())
    assert kozachenko_leonenko_entropy(points, k=DEFAULT_K) == pytest.approx(exact, abs=tolerance)


@pytest.mark.parametrize(("dim", "tolerance"), [(1, 0.03), (3, 0.25)])
def test_kl_estimator_matches_uniform_entropy(dim, tolerance):
    generator = th.Generator().manual_seed(100 + dim)
    widths = th.linspace(0.5, 3.0, dim, dtype=th.float64)
    points = th.rand(5000, dim, generator=generator, dtype=th.float64) * widths
    exact = float(th.log(widths).sum())
    assert kozachenko_leonenko_entropy(points, k=DEFAULT_K) == pytest.approx(exact, abs=tolerance)


def test_kl_estimator_uniform_boundary_bias_in_10_dims():
    # A k-NN ball near a face of the box sticks out of the support, so the estimator overestimates a bounded
    # density; in 10-D at N = 5000, k = 12 the bias is ~+1.7 nats (of 6.9). Pin it, so a change shows.
    generator = th.Generator().manual_seed(10)
    points = th.rand(5000, 10, generator=generator, dtype=th.float64) * 2.0
    error = kozachenko_leonenko_entropy(points, k=DEFAULT_K) - 10 * math.log(2.0)
    assert 1.0 < error < 2.5


def test_collect_states_complete_episodes_from_reset():
    env = gym.make(TINY_ENV)
    states = collect_states(None, env, n_states=400, seed=3)
    assert states.shape == (400, 3) and states.dtype == np.float64
    first, _ = gym.make(TINY_ENV).reset(seed=3)
    np.testing.assert_allclose(states[0], first)
    # 300 states need two 200-step episodes; 300 of the 400 are kept.
    assert collect_states(None, env, n_states=300, seed=3).shape == (300, 3)


@pytest.mark.parametrize("policy", ["random", "sac"])
def test_state_entropy_is_deterministic_given_a_seed(policy):
    model = _tiny_sac() if policy == "sac" else None
    kwargs = dict(n_states=300, k=5, scale="none")
    first = state_entropy(model, TINY_ENV, seed=1, **kwargs)
    assert math.isfinite(first)
    assert state_entropy(model, TINY_ENV, seed=1, **kwargs) == first
    assert state_entropy(model, TINY_ENV, seed=2, **kwargs) != first


def test_state_entropy_leaves_global_rng_alone():
    model = _tiny_sac()
    th.manual_seed(0)
    expected = th.rand(3)
    th.manual_seed(0)
    state_entropy(model, TINY_ENV, n_states=200, k=5, scale="none", seed=7)
    assert th.equal(th.rand(3), expected)


def test_scale_shifts_entropy_by_minus_sum_log_scale():
    kwargs = dict(n_states=300, k=5, seed=4)
    raw = state_entropy(None, TINY_ENV, scale="none", **kwargs)
    # An isotropic scale c moves every distance by 1/c: exactly -dim * log c.
    assert state_entropy(None, TINY_ENV, scale=2.5, **kwargs) == pytest.approx(raw - 3 * math.log(2.5), abs=1e-9)
    assert state_entropy(None, TINY_ENV, scale=[2.5] * 3, **kwargs) == pytest.approx(raw - 3 * math.log(2.5), abs=1e-9)
    # A per-dimension scale divides each dimension before the estimate.
    scale = np.array([0.5, 2.0, 4.0])
    states = collect_states(None, TINY_ENV, n_states=300, seed=4)
    expected = kozachenko_leonenko_entropy(th.from_numpy(states / scale), k=5)
    assert state_entropy(None, TINY_ENV, scale=scale, **kwargs) == pytest.approx(expected, abs=1e-9)
    assert state_entropy(None, TINY_ENV, scale=scale, **kwargs) != pytest.approx(raw, abs=0.5)


def test_shipped_scales():
    domains = load_entropy_scales()["domains"]
    for domain, dim in (("walker", 24), ("quadruped", 78)):
        scale = np.array(domains[domain]["scale"])
        assert scale.shape == (dim,) and np.all(scale > 0) and np.all(np.isfinite(scale))
        assert domains[domain]["obs_dim"] == dim
        assert math.isfinite(domains[domain]["random_policy_entropy"]["value"])


def test_domain_lookup_from_env_id():
    assert env_domain("urlb/walker-pretrain-v0") == "walker"
    assert env_domain("urlb/walker-flip-v0") == "walker"
    assert env_domain("dm_control/quadruped-run-v0") == "quadruped"
    assert env_domain(TINY_ENV) is None
    assert env_domain(gym.make(TINY_ENV)) is None
    with pytest.raises(ValueError, match='scale="none"'):
        resolve_scale(None, TINY_ENV, 3)
    with pytest.raises(ValueError, match="dimensions"):
        resolve_scale("walker", "urlb/walker-pretrain-v0", 3)
    with pytest.raises(ValueError, match="> 0"):
        resolve_scale([1.0, 0.0, 1.0], TINY_ENV, 3)


def test_urlb_env_uses_its_domain_scale():
    env = gym.make("urlb/walker-pretrain-v0")
    scale = np.array(load_entropy_scales()["domains"]["walker"]["scale"])
    states = collect_states(None, env, n_states=1000, seed=0)
    expected = kozachenko_leonenko_entropy(th.from_numpy(states / scale), k=DEFAULT_K)
    assert state_entropy(None, env, n_states=1000, seed=0) == pytest.approx(expected, abs=1e-9)
    # The scale is anisotropic (0.16 .. 10), so it is no mere shift of the raw estimate: raw distances are
    # dominated by the joint velocities, and the estimate moves ~25 nats away from raw - sum(log s).
    raw = kozachenko_leonenko_entropy(th.from_numpy(states), k=DEFAULT_K)
    assert abs(expected - (raw - np.log(scale).sum())) > 5.0
    env.close()


def test_callback_logs_state_entropy(tmp_path):
    model = _tiny_sac()
    model.set_logger(configure(str(tmp_path), ["csv"]))
    folder = tmp_path / "eval"
    callback = EntropyEvalCallback(
        env_id=TINY_ENV,
        eval_freq=200,
        n_states=200,
        k=5,
        scale="none",
        best_model_save_path=str(folder),
        log_path=str(folder),
        verbose=0,
    )
    model.learn(400, callback=callback)
    assert callback.timesteps == [200, 400]
    assert all(math.isfinite(value) for value in callback.entropies)
    # As EvalCallback keeps them, for rl_zoo3's enjoy --load-best.
    evaluations = np.load(folder / "evaluations.npz")
    assert evaluations["timesteps"].tolist() == [200, 400]
    assert evaluations["state_entropy"].tolist() == callback.entropies
    assert SAC.load(folder / "best_model.zip", buffer_size=1).num_timesteps == 200 + 200 * int(
        np.argmax(callback.entropies)
    )
    lines = (tmp_path / "progress.csv").read_text().splitlines()
    header = lines[0].split(",")
    column = header.index("eval/state_entropy")
    logged = [float(row.split(",")[column]) for row in lines[1:] if row.split(",")[column]]
    assert logged == pytest.approx(callback.entropies)


def test_callback_defaults_to_training_env_and_semdice():
    model = SEMDICE(
        "MlpPolicy",
        TINY_ENV,
        learning_starts=50,
        batch_size=32,
        policy_kwargs={"net_arch": [16, 16], "state_net_arch": [16]},
        seed=0,
    )
    callback = EntropyEvalCallback(eval_freq=150, n_states=200, k=5, scale="none", verbose=0)
    model.learn(300, callback=callback)
    assert callback.timesteps == [150, 300]
    assert callback.eval_env is None  # made from the training env's id, closed at the end


def test_callback_from_rl_zoo_hyperparams():
    from rl_zoo3.utils import get_callback_list

    kwargs = {"env_id": TINY_ENV, "eval_freq": 100, "n_states": 200, "scale": "none"}
    (callback,) = get_callback_list({"callback": [{"sb3_semdice.evaluation.EntropyEvalCallback": kwargs}]})
    assert isinstance(callback, EntropyEvalCallback) and callback.eval_freq == 100


@pytest.mark.slow
def test_shipped_random_policy_entropy_reproduces():
    for domain in ("walker", "quadruped"):
        entry = load_entropy_scales()["domains"][domain]
        reference = entry["random_policy_entropy"]
        value = state_entropy(
            None, entry["env_id"], n_states=reference["n_states"], k=reference["k"], seed=reference["seed"]
        )
        assert value == pytest.approx(reference["value"], abs=1e-3)


def test_a_buffers_coverage_is_the_entropy_of_its_states():
    from stable_baselines3.common.buffers import ReplayBuffer

    from sb3_semdice.evaluation import buffer_state_entropy

    box = gym.spaces.Box(0, 1, (2,), np.float32)
    buffer = ReplayBuffer(4000, box, gym.spaces.Box(-1, 1, (1,), np.float32), device="cpu")
    rng = np.random.default_rng(0)
    for _ in range(4000):
        state = rng.uniform(0, 1, (1, 2))
        buffer.add(state, state, np.zeros((1, 1)), np.zeros(1), np.zeros(1), [{}])
    # The uniform distribution on the unit square has entropy log(1) = 0; on a square of side 2, log 4.
    assert buffer_state_entropy(buffer, "Pendulum-v1", scale="none") == pytest.approx(0.0, abs=0.1)
    assert buffer_state_entropy(buffer, "Pendulum-v1", scale=[0.5, 0.5]) == pytest.approx(np.log(4), abs=0.1)
    # A draw of fewer states from it estimates the same.
    assert buffer_state_entropy(buffer, "Pendulum-v1", n_states=1000, scale="none") == pytest.approx(0.0, abs=0.2)
    small = ReplayBuffer(5, box, gym.spaces.Box(-1, 1, (1,), np.float32), device="cpu")
    with pytest.raises(ValueError, match="neighbours need more"):
        buffer_state_entropy(small, "Pendulum-v1", scale="none")
