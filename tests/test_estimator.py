"""
The deep estimator against exact answers: the tabular dual, the Kozachenko-Leonenko estimate,
the direction of the temperature updates, and the batch corner cases (copies, offsets).
"""

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from torch import nn

from sb3_semdice import SEMDICE
from sb3_semdice.common.buffers import DICEReplayBufferSamples
from sb3_semdice.common.density import (
    knn_distances,
    kozachenko_leonenko_entropy,
    kozachenko_leonenko_log_density,
    weighted_entropy,
)
from sb3_semdice.semdice.dual import LogDensity
from sb3_semdice.tabular import TabularMDP, dual_value, semdice
from tests.helpers import TINY

# A 3-state, 2-action MDP with deterministic transitions, and data whose frequencies are multiples
# of 1/24, so that a batch of 24 transitions holds each (s, a, s') exactly as often as d_D says.
NEXT_STATE = np.array([[1, 2], [2, 0], [0, 1]])
DATA_COUNTS = np.array([[3, 5], [4, 2], [6, 4]])
INITIAL_STATES = [0, 0, 1, 2]  # p0 = (1/2, 1/4, 1/4)
GAMMA = 0.9


class OneHotEnv(gym.Env):
    """Observations are one-hot states of the MDP above; only its spaces matter here."""

    observation_space = spaces.Box(0.0, 1.0, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.eye(3, dtype=np.float32)[0], {}

    def step(self, action):
        return np.eye(3, dtype=np.float32)[1], 0.0, False, False, {}


class TableFunction(nn.Module):
    """A state function given by its table: one-hot observation -> value, shape [B, 1]."""

    def __init__(self, values: np.ndarray):
        super().__init__()
        self.values = nn.Parameter(th.as_tensor(values, dtype=th.float64))

    def forward(self, obs: th.Tensor) -> th.Tensor:
        return (obs @ self.values).unsqueeze(1)


def _mdp() -> TabularMDP:
    transition = np.zeros((3, 2, 3))
    transition[np.arange(3)[:, None], np.arange(2)[None, :], NEXT_STATE] = 1.0
    p0 = np.bincount(INITIAL_STATES, minlength=3) / len(INITIAL_STATES)
    return TabularMDP(transition, p0, GAMMA)


def _batch() -> tuple[DICEReplayBufferSamples, LogDensity]:
    states, actions = np.nonzero(DATA_COUNTS)
    repeats = DATA_COUNTS[states, actions]
    state = np.repeat(states, repeats)
    next_state = np.repeat(NEXT_STATE[states, actions], repeats)
    one_hot = th.eye(3, dtype=th.float64)
    batch = DICEReplayBufferSamples(
        observations=one_hot[state],
        actions=th.zeros(len(state), 1, dtype=th.float64),
        next_observations=one_hot[next_state],
        dones=th.zeros(len(state), 1, dtype=th.float64),
        rewards=th.zeros(len(state), 1, dtype=th.float64),
        initial_observations=one_hot[INITIAL_STATES],
    )
    data_state_distribution = DATA_COUNTS.sum(axis=1) / DATA_COUNTS.sum()
    log_density = th.as_tensor(np.log(data_state_distribution)[state])
    return batch, LogDensity(log_density, th.tensor(3.0), log_density)


def _model_with_tables(f_divergence: str, nu: np.ndarray, mu: np.ndarray) -> SEMDICE:
    model = SEMDICE("MlpPolicy", OneHotEnv(), f_divergence=f_divergence, initial_state="p0", gamma=GAMMA, **TINY)
    model.nu_net, model.mu_net = TableFunction(nu), TableFunction(mu)
    return model


@pytest.mark.parametrize("f_divergence", ["soft_chisq", "chisq", "kl"])
def test_deep_dual_loss_is_the_tabular_dual(f_divergence):
    rng = np.random.default_rng(0)
    batch, density = _batch()
    data_occupancy = DATA_COUNTS / DATA_COUNTS.sum()
    for alpha in (0.3, 2.0):
        for _ in range(3):
            nu, mu = rng.normal(size=3), rng.normal(size=3)
            model = _model_with_tables(f_divergence, nu, mu)
            loss = model._dual_loss(batch, density, th.tensor(alpha, dtype=th.float64), batch.observations)["dual_loss"]
            expected = dual_value(_mdp(), data_occupancy, alpha, nu, mu, f=f_divergence)
            assert loss.item() == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("f_divergence", ["soft_chisq", "chisq", "kl"])
def test_deep_dual_gradient_vanishes_at_the_tabular_optimum(f_divergence):
    batch, density = _batch()
    alpha = 0.5
    _, info = semdice(_mdp(), DATA_COUNTS / DATA_COUNTS.sum(), alpha, f=f_divergence)
    model = _model_with_tables(f_divergence, info["nu"], info["mu"])
    loss = model._dual_loss(batch, density, th.tensor(alpha, dtype=th.float64), batch.observations)["dual_loss"]
    loss.backward()
    assert loss.item() == pytest.approx(info["dual_value"], rel=1e-10)
    np.testing.assert_allclose(model.nu_net.values.grad.numpy(), 0.0, atol=1e-8)
    np.testing.assert_allclose(model.mu_net.values.grad.numpy(), 0.0, atol=1e-8)
    # Away from the optimum it does not: the check above can fail.
    moved = _model_with_tables(f_divergence, info["nu"], info["mu"] + np.array([0.0, 0.1, 0.0]))
    moved._dual_loss(batch, density, th.tensor(alpha, dtype=th.float64), batch.observations)["dual_loss"].backward()
    assert np.abs(moved.mu_net.values.grad.numpy()).max() > 1e-3


def _gaussian_batch(size: int = 256, dim: int = 3, seed: int = 0) -> th.Tensor:
    generator = th.Generator().manual_seed(seed)
    return th.randn(size, dim, generator=generator) * th.tensor([1.0, 3.0, 0.5]) + 0.5


@pytest.mark.parametrize("knn_standardize", [False, True])
def test_dual_state_entropy_is_in_fixed_units(knn_standardize):
    points = _gaussian_batch()

    def entropy_with_uniform_weights(batch: th.Tensor) -> float:
        model = SEMDICE(
            "MlpPolicy",
            "Pendulum-v1",
            knn_standardize=knn_standardize,
            knn_k=6,
            **{**TINY, "batch_size": 256, "learning_starts": 256},
        )
        density = model._log_density(batch)
        return float(weighted_entropy(th.zeros(len(batch)), density.fixed_units_log_density))

    estimate = entropy_with_uniform_weights(points)
    if not knn_standardize:
        assert estimate == pytest.approx(kozachenko_leonenko_entropy(points, k=6), abs=1e-4)
    # The proposal's units grow with the data; these do not: scaling by c adds dim log c.
    assert entropy_with_uniform_weights(10.0 * points) - estimate == pytest.approx(3 * math.log(10.0), abs=1e-3)


def test_weighted_entropy_of_a_reweighted_sample():
    # Half the points carry all the mass: the reweighted distribution is the sample's first half.
    log_density = th.tensor([-1.0, -2.0, -3.0, -4.0], dtype=th.float64)
    log_weights = th.tensor([0.0, 0.0, -math.inf, -math.inf], dtype=th.float64)
    # q = (1/2, 1/2) on points whose p is e^-1, e^-2, with rho = q / p_empirical = 2 there.
    expected = -0.25 * (2 * (math.log(2) - 1.0) + 2 * (math.log(2) - 2.0))
    assert float(weighted_entropy(log_weights, log_density)) == pytest.approx(expected)


def test_copies_in_a_batch_are_not_each_others_neighbours():
    unique = _gaussian_batch(64)
    batch = th.cat([unique, unique[:1].repeat(3, 1)])
    plain = knn_distances(unique, 6)
    with_copies = knn_distances(batch, 6, exclude_duplicates=True)
    for row in (0, 64, 65, 66):
        th.testing.assert_close(with_copies[row], plain[0])
    # Without the exclusion a copy's nearest neighbour is its twin at distance ~0.
    assert float(knn_distances(batch, 6)[0, 0]) < 1e-3
    model = SEMDICE("MlpPolicy", "Pendulum-v1", knn_k=6, knn_standardize=False, **TINY)
    fixed_units = model._log_density(batch).fixed_units_log_density
    expected = kozachenko_leonenko_log_density(plain[:1, -1], 3, 6, len(batch))
    th.testing.assert_close(fixed_units[[0, 64, 65, 66]], expected.expand(4))


def test_knn_distances_are_exact_far_from_the_origin():
    points = _gaussian_batch(128)
    reference = knn_distances(points.double(), 6)
    for offset in (10.0, 100.0, 1000.0):
        th.testing.assert_close(knn_distances(points + offset, 6).double(), reference, atol=2e-4, rtol=1e-4)


def _temperature_step(model: SEMDICE, log_prob: float, f_divergence: float) -> None:
    losses = model._temperature_losses(th.full((8,), log_prob), th.tensor(f_divergence))
    optimizers = [opt for opt in (model.ent_coef_optimizer, model.alpha_optimizer) if opt is not None]
    for optimizer in optimizers:
        optimizer.zero_grad()
    sum(losses.values()).backward()
    for optimizer in optimizers:
        optimizer.step()
    model._clamp_alpha()


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_temperatures_move_in_the_right_direction(direction):
    model = SEMDICE("MlpPolicy", "Pendulum-v1", alpha="auto_0.5", ent_coef="auto_0.5", target_divergence=0.1, **TINY)
    alpha, ent_coef = model._temperatures()
    # direction 1: w strays further than the target divergence allows (alpha must rise), and the
    # policy's entropy -log_prob is below its target (ent_coef must rise); -1: the other way round.
    _temperature_step(model, log_prob=-model.target_entropy + direction, f_divergence=0.1 + 0.4 * direction)
    new_alpha, new_ent_coef = model._temperatures()
    assert np.sign(float(new_alpha) - float(alpha)) == direction
    assert np.sign(float(new_ent_coef) - float(ent_coef)) == direction


def test_alpha_never_falls_below_min_alpha():
    model = SEMDICE("MlpPolicy", "Pendulum-v1", alpha="auto_0.0105", min_alpha=0.01, **TINY)
    model.alpha_optimizer.param_groups[0]["lr"] = 0.1
    for _ in range(20):
        _temperature_step(model, log_prob=0.0, f_divergence=0.0)
    assert float(model._temperatures()[0]) == pytest.approx(0.01)


def test_ent_coef_is_tuned_by_default_and_fixed_at_the_information_projection_weight_on_request():
    tuned = SEMDICE("MlpPolicy", "Pendulum-v1", **TINY)
    assert tuned.ent_coef_optimizer is not None and float(tuned._temperatures()[1]) == 1.0  # "auto" starts at 1
    fixed = SEMDICE("MlpPolicy", "Pendulum-v1", ent_coef=1.0, **TINY)
    assert fixed.ent_coef_optimizer is None and float(fixed._temperatures()[1]) == 1.0
