"""Exactness tests of the tabular SEMDICE solver, its references and baselines."""

import itertools
import json

import numpy as np
import pytest

from sb3_semdice.experiments.tabular import LABELS, TabularStudyConfig, run_study, write_study
from sb3_semdice.tabular import (
    PolicyMixture,
    TabularMDP,
    count_based,
    empirical_occupancy,
    entropy,
    f_divergence,
    get_divergence,
    greedy_policy,
    maxent,
    mle_mdp,
    optimal_sem,
    particle_reward,
    plan,
    q_values,
    random_mdp,
    regularized_sem,
    semdice,
    softmax_policy,
    state_action_occupancy,
    state_counts,
    state_occupancy,
    uniform_policy,
)

NUM_STATES, NUM_ACTIONS, GAMMA = 20, 4, 0.95
SEEDS = (0, 1, 2)


def _random_setting(seed: int) -> tuple[TabularMDP, np.ndarray]:
    mdp = random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed)
    return mdp, state_action_occupancy(mdp, uniform_policy(NUM_STATES, NUM_ACTIONS))


def _flow_residual(mdp: TabularMDP, occupancy: np.ndarray) -> float:
    inflow = (1 - mdp.gamma) * mdp.p0 + mdp.gamma * np.einsum("sa,sat->t", occupancy, mdp.transition)
    return float(np.max(np.abs(occupancy.sum(axis=1) - inflow)))


def _fork_mdp(gamma: float = 0.9) -> TabularMDP:
    """State 0 forks into two absorbing states: any deterministic policy reaches only one of them."""
    transition = np.zeros((3, 2, 3))
    transition[0, 0, 1] = transition[0, 1, 2] = 1.0
    transition[1, :, 1] = transition[2, :, 2] = 1.0
    return TabularMDP(transition=transition, p0=np.array([1.0, 0.0, 0.0]), gamma=gamma)


# --------------------------------------------------------------------------- f-divergences


@pytest.mark.parametrize("name", ["soft_chisq", "chisq", "kl"])
def test_f_star_plus_is_the_conjugate_on_the_nonnegative_half_line(name):
    divergence = get_divergence(name)
    x = np.linspace(0.0, 30.0, 300_001)
    y = np.linspace(-3.0, 2.5, 23)
    objective = x[None, :] * y[:, None] - divergence.f(x)[None, :]
    np.testing.assert_allclose(divergence.f_star_plus(y), objective.max(axis=1), atol=1e-7)
    # The maximiser is w*, and it is the derivative of f*_+.
    np.testing.assert_allclose(divergence.w_star(y), x[objective.argmax(axis=1)], atol=2e-4)
    h = 1e-6
    numerical = (divergence.f_star_plus(y + h) - divergence.f_star_plus(y - h)) / (2 * h)
    np.testing.assert_allclose(divergence.w_star(y), numerical, atol=1e-6)
    y_smooth = y[np.abs(y + 1) > 1e-3]  # chi^2's w* has a kink at y = -1
    numerical = (divergence.w_star(y_smooth + h) - divergence.w_star(y_smooth - h)) / (2 * h)
    np.testing.assert_allclose(divergence.w_star_grad(y_smooth), numerical, atol=1e-6)


@pytest.mark.parametrize("name", ["soft_chisq", "chisq", "kl"])
def test_f_prime_inverse_inverts_f_prime(name):
    divergence = get_divergence(name)
    x = np.concatenate([np.geomspace(1e-6, 1.0, 50), np.linspace(1.0, 20.0, 50)])
    np.testing.assert_allclose(divergence.f_prime_inv(divergence.f_prime(x)), x, rtol=1e-10, atol=1e-15)
    y = divergence.f_prime(x)
    np.testing.assert_allclose(divergence.f_prime(divergence.f_prime_inv(y)), y, atol=1e-12)


def test_f_divergence_values_and_errors():
    data = np.array([0.5, 0.5, 0.0])
    assert f_divergence(data, data, "kl") == pytest.approx(0.0)
    assert f_divergence(np.array([1.0, 0.0, 0.0]), data, "chisq") == pytest.approx(0.5)  # ½ (½·1 + ½·1)
    assert f_divergence(np.array([1.0, 0.0, 0.0]), data, "kl") == pytest.approx(np.log(2))
    assert f_divergence(np.array([0.5, 0.0, 0.5]), data, "soft_chisq") == float("inf")
    with pytest.raises(ValueError, match="Unknown f-divergence"):
        get_divergence("hellinger")
    with pytest.raises(ValueError, match="Shape mismatch"):
        f_divergence(np.ones(2) / 2, data, "kl")


# --------------------------------------------------------------------------- MDPs and occupancies


def test_tabular_mdp_validation():
    transition = np.full((2, 1, 2), 0.5)
    TabularMDP(transition=transition, p0=np.array([1.0, 0.0]), gamma=0.9)
    with pytest.raises(ValueError, match=r"shape \[S, A, S\]"):
        TabularMDP(transition=np.full((2, 1, 3), 1 / 3), p0=np.array([1.0, 0.0]), gamma=0.9)
    with pytest.raises(ValueError, match="sum to 1"):
        TabularMDP(transition=np.full((2, 1, 2), 0.4), p0=np.array([1.0, 0.0]), gamma=0.9)
    with pytest.raises(ValueError, match="non-negative"):
        TabularMDP(transition=np.array([[[1.5, -0.5]], [[0.5, 0.5]]]), p0=np.array([1.0, 0.0]), gamma=0.9)
    with pytest.raises(ValueError, match="p0 must have shape"):
        TabularMDP(transition=transition, p0=np.ones(3) / 3, gamma=0.9)
    with pytest.raises(ValueError, match="p0 must be"):
        TabularMDP(transition=transition, p0=np.array([0.7, 0.7]), gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        TabularMDP(transition=transition, p0=np.array([1.0, 0.0]), gamma=1.0)


def test_random_mdp_structure_and_reproducibility():
    mdp = random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed=3, num_successors=4)
    assert mdp.transition.shape == (NUM_STATES, NUM_ACTIONS, NUM_STATES)
    assert np.all((mdp.transition > 0).sum(axis=2) == 4)
    np.testing.assert_allclose(mdp.transition.sum(axis=2), 1.0)
    assert mdp.p0[0] == 1.0
    np.testing.assert_array_equal(mdp.transition, random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed=3).transition)
    assert not np.array_equal(mdp.transition, random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed=4).transition)
    with pytest.raises(ValueError, match="num_successors"):
        random_mdp(3, 2, GAMMA, seed=0, num_successors=4)


def test_occupancy_is_normalised_discounted_and_satisfies_the_flow():
    mdp = random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed=1)
    policy = np.random.default_rng(0).dirichlet(np.ones(NUM_ACTIONS), size=NUM_STATES)
    occupancy = state_action_occupancy(mdp, policy)
    assert occupancy.sum() == pytest.approx(1.0, abs=1e-12)
    assert _flow_residual(mdp, occupancy) < 1e-12
    np.testing.assert_allclose(occupancy.sum(axis=1), state_occupancy(mdp, policy), atol=1e-15)
    # Against the truncated series (1 - gamma) sum_t gamma^t P(s_t = .).
    state_transition = np.einsum("sa,sat->st", policy, mdp.transition)
    marginal, series = mdp.p0.copy(), np.zeros(NUM_STATES)
    for step in range(2000):
        series += (1 - GAMMA) * GAMMA**step * marginal
        marginal = marginal @ state_transition
    np.testing.assert_allclose(state_occupancy(mdp, policy), series, atol=1e-12)
    with pytest.raises(ValueError, match="policy must have shape"):
        state_occupancy(mdp, policy[:, :2])
    with pytest.raises(ValueError, match="sum to 1"):
        state_occupancy(mdp, 2 * policy)


def test_entropy():
    assert entropy(np.array([1.0, 0.0, 0.0])) == 0.0
    assert entropy(np.full(8, 1 / 8)) == pytest.approx(np.log(8))
    assert entropy(np.array([[0.5, 0.0], [0.25, 0.25]])) == pytest.approx(1.5 * np.log(2))
    with pytest.raises(ValueError, match="distribution"):
        entropy(np.array([0.5, 0.6]))
    with pytest.raises(ValueError, match="distribution"):
        entropy(np.array([1.5, -0.5]))


def _sample_transitions(mdp: TabularMDP, num_samples: int, rng: np.random.Generator) -> np.ndarray:
    """(s, a) uniform, s' ~ T, and every 10th row an initial step drawn from p0."""
    states = rng.integers(mdp.num_states, size=num_samples)
    steps = np.where(np.arange(num_samples) % 10 == 0, 0, 1)
    states = np.where(steps == 0, rng.choice(mdp.num_states, size=num_samples, p=mdp.p0), states)
    actions = rng.integers(mdp.num_actions, size=num_samples)
    cumulative = np.cumsum(mdp.transition[states, actions], axis=1)
    next_states = np.minimum((cumulative < rng.random(num_samples)[:, None]).sum(axis=1), mdp.num_states - 1)
    return np.stack([states, actions, next_states, steps], axis=1)


def test_mle_mdp_recovers_the_true_mdp():
    mdp = random_mdp(NUM_STATES, NUM_ACTIONS, GAMMA, seed=2)
    mdp.p0[:] = np.r_[0.5, 0.5, np.zeros(NUM_STATES - 2)]
    transitions = _sample_transitions(mdp, 400_000, np.random.default_rng(0))
    estimate = mle_mdp(transitions, NUM_STATES, NUM_ACTIONS, GAMMA)
    visits = np.bincount(transitions[:, 0] * NUM_ACTIONS + transitions[:, 1]).reshape(NUM_STATES, NUM_ACTIONS)
    standard_error = np.sqrt(mdp.transition * (1 - mdp.transition) / visits[..., None])
    assert np.all(np.abs(estimate.transition - mdp.transition) <= 5 * standard_error)
    assert np.max(np.abs(estimate.p0 - mdp.p0)) < 0.01
    assert estimate.gamma == GAMMA
    # The support is recovered exactly: no mass where the true MDP has none.
    assert np.all(estimate.transition[mdp.transition == 0] == 0)


def test_mle_mdp_unvisited_pairs_and_errors():
    transitions = np.array([[0, 0, 1, 0], [1, 1, 1, 1], [1, 1, 2, 2]])
    uniform = mle_mdp(transitions, 3, 2, 0.9)
    np.testing.assert_allclose(uniform.transition[0, 0], [0, 1, 0])
    np.testing.assert_allclose(uniform.transition[1, 1], [0, 0.5, 0.5])
    np.testing.assert_allclose(uniform.transition[2, 0], np.full(3, 1 / 3))
    np.testing.assert_allclose(uniform.p0, [1, 0, 0])
    self_loop = mle_mdp(transitions, 3, 2, 0.9, unvisited="self_loop")
    np.testing.assert_allclose(self_loop.transition[2, 1], [0, 0, 1])
    np.testing.assert_allclose(self_loop.transition[0, 1], [1, 0, 0])
    with pytest.raises(ValueError, match="t == 0"):
        mle_mdp(transitions[1:], 3, 2, 0.9)
    with pytest.raises(ValueError, match=r"\[N, 4\]"):
        mle_mdp(transitions[:, :3], 3, 2, 0.9)
    with pytest.raises(ValueError, match="column a"):
        mle_mdp(np.array([[0, 2, 1, 0]]), 3, 2, 0.9)
    with pytest.raises(ValueError, match="unvisited"):
        mle_mdp(transitions, 3, 2, 0.9, unvisited="absorbing")


def test_empirical_occupancy():
    transitions = np.array([[0, 0, 1, 0], [1, 1, 1, 1], [1, 1, 2, 2], [2, 0, 0, 3]])
    occupancy = empirical_occupancy(transitions, 3, 2)
    np.testing.assert_allclose(occupancy, [[0.25, 0], [0, 0.5], [0.25, 0]])
    smoothed = empirical_occupancy(transitions, 3, 2, smoothing=0.1)
    np.testing.assert_allclose(smoothed, 0.9 * occupancy + 0.1 / 6)
    with pytest.raises(ValueError, match="smoothing"):
        empirical_occupancy(transitions, 3, 2, smoothing=1.5)


# --------------------------------------------------------------------------- SEMDICE vs the primal


@pytest.mark.parametrize("f", ["chisq", "kl", "soft_chisq"])
@pytest.mark.parametrize("seed", SEEDS)
def test_semdice_dual_matches_the_regularised_primal(f, seed):
    mdp, data = _random_setting(seed)
    policy, info = semdice(mdp, data, alpha=0.1, f=f)
    primal_occupancy, primal_policy = regularized_sem(mdp, data, alpha=0.1, f=f)
    assert info["converged"]
    assert np.max(np.abs(info["occupancy"] - primal_occupancy)) < 1e-4
    np.testing.assert_allclose(policy, primal_policy, atol=1e-3)
    # Strong duality: the dual optimum is the primal objective at the primal solution.
    primal_value = entropy(primal_occupancy.sum(axis=1) / primal_occupancy.sum()) - 0.1 * f_divergence(
        primal_occupancy, data, f
    )
    assert info["dual_value"] == pytest.approx(primal_value, abs=1e-6)


@pytest.mark.parametrize("f", ["soft_chisq", "chisq", "kl"])
def test_normalisation_is_implied_at_the_dual_optimum(f):
    mdp, data = _random_setting(4)
    policy, info = semdice(mdp, data, alpha=0.05, f=f)
    assert info["sum_w_dD"] == pytest.approx(1.0, abs=1e-8)
    np.testing.assert_allclose(info["occupancy"], info["w"] * data)
    assert _flow_residual(mdp, info["occupancy"]) < 1e-8
    # The extracted policy reproduces the dual's occupancy in the MDP.
    np.testing.assert_allclose(state_action_occupancy(mdp, policy), info["occupancy"], atol=1e-8)


@pytest.mark.parametrize("seed", (*SEEDS, 3, 4))
def test_small_alpha_semdice_closes_the_entropy_gap(seed):
    mdp, data = _random_setting(seed)
    uniform_entropy = entropy(state_occupancy(mdp, uniform_policy(NUM_STATES, NUM_ACTIONS)))
    _, optimal_entropy = optimal_sem(mdp)
    policy, info = semdice(mdp, data, alpha=1e-3, f="soft_chisq")
    assert info["converged"]
    semdice_entropy = entropy(state_occupancy(mdp, policy))
    assert optimal_entropy - uniform_entropy > 0.01  # a gap worth closing
    assert semdice_entropy <= optimal_entropy + 1e-9
    assert (semdice_entropy - uniform_entropy) / (optimal_entropy - uniform_entropy) >= 0.98


def test_optimal_sem_beats_random_policies():
    mdp, _ = _random_setting(5)
    policy, optimal_entropy = optimal_sem(mdp)
    assert optimal_entropy == pytest.approx(entropy(state_occupancy(mdp, policy)))
    rng = np.random.default_rng(0)
    for concentration in (0.1, 1.0, 10.0):
        for _ in range(20):
            other = rng.dirichlet(np.full(NUM_ACTIONS, concentration), size=NUM_STATES)
            assert entropy(state_occupancy(mdp, other)) <= optimal_entropy + 1e-9


def test_proposition_3_1_optimal_sem_policy_is_stochastic():
    mdp = _fork_mdp()
    deterministic = [np.eye(2)[list(actions)] for actions in itertools.product(range(2), repeat=mdp.num_states)]
    best_deterministic = max(entropy(state_occupancy(mdp, policy)) for policy in deterministic)
    policy, optimal_entropy = optimal_sem(mdp)
    assert optimal_entropy > best_deterministic + 0.5
    np.testing.assert_allclose(policy[0], [0.5, 0.5], atol=1e-4)
    # SEMDICE finds the stochastic optimum too, from the data of a uniform policy.
    data = state_action_occupancy(mdp, uniform_policy(3, 2))
    semdice_policy, _ = semdice(mdp, data, alpha=1e-4)
    np.testing.assert_allclose(semdice_policy[0], [0.5, 0.5], atol=1e-4)
    assert entropy(state_occupancy(mdp, semdice_policy)) > best_deterministic + 0.5


def test_semdice_with_partial_support_matches_the_primal():
    mdp, _ = _random_setting(6)
    # Data of a policy that never takes the last action: SEMDICE may not take it either.
    behaviour = np.zeros((NUM_STATES, NUM_ACTIONS))
    behaviour[:, :-1] = np.random.default_rng(1).dirichlet(np.ones(NUM_ACTIONS - 1), size=NUM_STATES)
    data = state_action_occupancy(mdp, behaviour)
    policy, info = semdice(mdp, data, alpha=0.1, f="chisq")
    primal_occupancy, _ = regularized_sem(mdp, data, alpha=0.1, f="chisq")
    assert np.all(policy[data.sum(axis=1) > 0, -1] == 0)
    assert np.max(np.abs(info["occupancy"] - primal_occupancy)) < 1e-4


# Clarabel flags its (still accurate to 1e-6) KL solution, whose optimum sits on the d = 0 boundary.
@pytest.mark.filterwarnings("ignore:Solution may be inaccurate")
def test_semdice_drops_data_on_unreachable_states():
    # State 3 is absorbing and unreachable from state 0; the data still holds mass there.
    transition = np.zeros((4, 2, 4))
    transition[:3, 0, :3] = [[0.2, 0.8, 0.0], [0.0, 0.3, 0.7], [0.6, 0.0, 0.4]]
    transition[:3, 1, :3] = [[0.0, 0.5, 0.5], [0.9, 0.1, 0.0], [0.0, 0.0, 1.0]]
    transition[3, :, 3] = 1.0
    mdp = TabularMDP(transition=transition, p0=np.array([1.0, 0, 0, 0]), gamma=0.9)
    data = np.full((4, 2), 1 / 8)
    for f in ("chisq", "kl"):
        _, info = semdice(mdp, data, alpha=0.2, f=f)
        primal_occupancy, _ = regularized_sem(mdp, data, alpha=0.2, f=f)
        assert np.all(info["w"][3] == 0) and np.isinf(info["mu"][3])
        assert info["sum_w_dD"] == pytest.approx(1.0, abs=1e-8)
        assert np.max(np.abs(info["occupancy"] - primal_occupancy)) < 1e-4


def test_semdice_errors():
    mdp, data = _random_setting(0)
    with pytest.raises(ValueError, match="alpha"):
        semdice(mdp, data, alpha=0.0)
    with pytest.raises(ValueError, match="alpha"):
        semdice(mdp, data, alpha=-1.0)
    with pytest.raises(ValueError, match="Unknown f-divergence"):
        semdice(mdp, data, alpha=0.1, f="tv")
    with pytest.raises(ValueError, match="shape"):
        semdice(mdp, data[:, :2] / data[:, :2].sum(), alpha=0.1)
    with pytest.raises(ValueError, match="sum to 1"):
        semdice(mdp, 2 * data, alpha=0.1)
    only_start = np.zeros_like(data)
    only_start[0, 0] = 1.0
    with pytest.raises(ValueError, match="not closed"):
        semdice(mdp, only_start, alpha=0.1)
    no_start = np.zeros_like(data)
    no_start[1:] = 1 / ((NUM_STATES - 1) * NUM_ACTIONS)
    with pytest.raises(ValueError, match="initial state"):
        semdice(mdp, no_start, alpha=0.1)
    with pytest.raises(ValueError, match="alpha"):
        regularized_sem(mdp, data, alpha=0.0)
    with pytest.raises(ValueError, match="Unknown f-divergence"):
        regularized_sem(mdp, data, alpha=0.1, f="tv")


# --------------------------------------------------------------------------- baselines


def test_q_values_satisfy_the_bellman_equations():
    mdp, _ = _random_setting(7)
    reward = np.random.default_rng(0).random(NUM_STATES)
    q = q_values(mdp, reward)
    np.testing.assert_allclose(q, reward[:, None] + GAMMA * mdp.transition @ q.max(axis=1), atol=1e-9)
    temperature = 0.3
    soft_q = q_values(mdp, reward, temperature)
    soft_v = temperature * np.log(np.sum(np.exp(soft_q / temperature), axis=1))
    np.testing.assert_allclose(soft_q, reward[:, None] + GAMMA * mdp.transition @ soft_v, atol=1e-9)
    assert np.all(soft_q >= q - 1e-9)  # the entropy bonus only adds value
    with pytest.raises(ValueError, match="reward must have shape"):
        q_values(mdp, reward[:3])


def test_policy_extraction():
    q = np.array([[1.0, 2.0, 0.0], [0.0, 0.0, -1.0]])
    np.testing.assert_array_equal(greedy_policy(q), [[0, 1, 0], [1, 0, 0]])
    np.testing.assert_allclose(softmax_policy(q, 1.0)[0], np.exp(q[0]) / np.exp(q[0]).sum())
    assert np.max(np.abs(softmax_policy(q, 1e-3) - greedy_policy(q))[0]) < 1e-6
    with pytest.raises(ValueError, match="temperature"):
        softmax_policy(q, 0.0)


def test_intrinsic_reward_baselines_seek_rarely_visited_states():
    # Two actions: 0 stays, 1 switches state; state 1 is the rarely visited one.
    transition = np.zeros((2, 2, 2))
    transition[0, 0, 0] = transition[1, 0, 1] = transition[0, 1, 1] = transition[1, 1, 0] = 1.0
    mdp = TabularMDP(transition=transition, p0=np.array([1.0, 0.0]), gamma=0.9)
    counts = np.array([100.0, 2.0])
    for method in (count_based, particle_reward):
        for policy_type in ("soft", "greedy", "softmax"):
            policy = method(mdp, counts, policy_type, temperature=0.05)
            np.testing.assert_allclose(policy.sum(axis=1), 1.0)
            assert policy[0, 1] > 0.9 and policy[1, 0] > 0.9, (method.__name__, policy_type)
    with pytest.raises(ValueError, match="policy_type"):
        plan(mdp, np.zeros(2), "epsilon_greedy")
    np.testing.assert_array_equal(state_counts(np.array([[0, 1, 1, 0], [1, 0, 1, 1], [1, 1, 0, 2]]), 3), [1, 2, 0])


def test_maxent_mixture_approaches_the_optimum():
    mdp, _ = _random_setting(8)
    _, optimal_entropy = optimal_sem(mdp)
    mixture = maxent(mdp, num_iterations=10)
    early = entropy(mixture.state_occupancy(mdp))
    mixture = maxent(mdp, num_iterations=290, mixture=mixture)
    assert len(mixture.weights) == 301 and mixture.weights.sum() == pytest.approx(1.0)
    late = entropy(mixture.state_occupancy(mdp))
    assert early < late <= optimal_entropy + 1e-9
    assert optimal_entropy - late < 2e-3
    # Every component is deterministic, the mixture is not; one Markov policy reproduces it.
    assert np.all(np.isin(mixture.policies[1:], (0.0, 1.0)))
    representative = mixture.representative_policy(mdp)
    np.testing.assert_allclose(state_occupancy(mdp, representative), mixture.state_occupancy(mdp), atol=1e-10)
    draws = [mixture.sample_policy(np.random.default_rng(seed)) for seed in range(3)]
    assert all(any(np.array_equal(draw, component) for component in mixture.policies) for draw in draws)


def test_policy_mixture_occupancy_is_the_weighted_mixture():
    mdp, _ = _random_setting(9)
    rng = np.random.default_rng(0)
    policies = rng.dirichlet(np.ones(NUM_ACTIONS), size=(3, NUM_STATES))
    weights = np.array([0.2, 0.3, 0.5])
    expected = sum(w * state_occupancy(mdp, policy) for w, policy in zip(weights, policies, strict=True))
    np.testing.assert_allclose(PolicyMixture(policies, weights).state_occupancy(mdp), expected, atol=1e-14)


# --------------------------------------------------------------------------- the study


def test_tabular_study_runs_end_to_end(tmp_path):
    results = run_study(TabularStudyConfig(seeds=2, trajectories=6, checkpoints=3, states=8))
    write_study(results, tmp_path)
    saved = json.loads((tmp_path / "tabular_study.json").read_text())
    assert (tmp_path / "tabular_study.png").stat().st_size > 10_000
    assert saved["checkpoints"] == [1, 2, 6] == results["checkpoints"]
    assert set(saved["curves"]) == set(LABELS)
    for method, curves in saved["curves"].items():
        curves = np.array(curves)
        assert curves.shape == (2, 3), method
        assert np.all(curves <= np.array(saved["optimum"])[:, None] + 1e-9), method
    np.testing.assert_allclose(saved["curves"]["uniform"], np.repeat(np.array(saved["uniform"])[:, None], 3, axis=1))
    assert saved["config"]["states"] == 8
