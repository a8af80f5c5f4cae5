"""Finite discounted MDPs: construction, maximum-likelihood estimation and exact occupancies."""

from dataclasses import dataclass

import numpy as np

_ATOL = 1e-8


@dataclass
class TabularMDP:
    """
    A finite discounted MDP without reward (state-entropy maximisation needs none).

    :param transition: T[s, a, s'] = P(s' | s, a), shape [S, A, S], rows summing to 1
    :param p0: initial-state distribution, shape [S]
    :param gamma: discount factor in [0, 1)
    """

    transition: np.ndarray
    p0: np.ndarray
    gamma: float

    def __post_init__(self) -> None:
        self.transition = np.asarray(self.transition, dtype=np.float64)
        self.p0 = np.asarray(self.p0, dtype=np.float64)
        self.gamma = float(self.gamma)
        transition, p0 = self.transition, self.p0
        if transition.ndim != 3 or transition.shape[0] != transition.shape[2]:
            raise ValueError(f"transition must have shape [S, A, S], got {transition.shape}")
        if p0.shape != (transition.shape[0],):
            raise ValueError(f"p0 must have shape [{transition.shape[0]}], got {p0.shape}")
        if not np.all(np.isfinite(transition)) or np.any(transition < 0):
            raise ValueError("transition must be finite and non-negative")
        if not np.allclose(transition.sum(axis=2), 1.0, atol=_ATOL):
            raise ValueError("transition[s, a, :] must sum to 1 for every (s, a)")
        _check_distribution(p0, "p0")
        if not 0.0 <= self.gamma < 1.0:
            raise ValueError(f"gamma must be in [0, 1), got {self.gamma}")

    @property
    def num_states(self) -> int:
        return self.transition.shape[0]

    @property
    def num_actions(self) -> int:
        return self.transition.shape[1]


def _check_distribution(p: np.ndarray, name: str) -> None:
    # -1e-12 tolerates the round-off of linear solves on states that cannot be reached.
    if not np.all(np.isfinite(p)) or np.any(p < -1e-12) or not np.isclose(p.sum(), 1.0, atol=1e-6):
        raise ValueError(f"{name} must be a non-negative distribution summing to 1 (sum={p.sum():.6g})")


def random_mdp(
    num_states: int,
    num_actions: int,
    gamma: float,
    seed: int,
    num_successors: int = 4,
    concentration: float = 1.0,
) -> TabularMDP:
    """
    A sparse random MDP: each (s, a) moves to ``num_successors`` distinct states drawn uniformly,
    with Dirichlet(``concentration``) weights; every episode starts in state 0.

    :param num_states: S
    :param num_actions: A
    :param gamma: discount factor
    :param seed: seed of the generator
    :param num_successors: number of next states with non-zero probability per (s, a)
    :param concentration: Dirichlet concentration of the successor weights
    :return: the MDP
    """
    if not 1 <= num_successors <= num_states:
        raise ValueError(f"num_successors must be in [1, {num_states}], got {num_successors}")
    rng = np.random.default_rng(seed)
    transition = np.zeros((num_states, num_actions, num_states))
    for state in range(num_states):
        for action in range(num_actions):
            successors = rng.choice(num_states, size=num_successors, replace=False)
            transition[state, action, successors] = rng.dirichlet(np.full(num_successors, concentration))
    p0 = np.zeros(num_states)
    p0[0] = 1.0
    return TabularMDP(transition=transition, p0=p0, gamma=gamma)


def _check_transitions(transitions: np.ndarray, num_states: int, num_actions: int) -> np.ndarray:
    transitions = np.asarray(transitions)
    if transitions.ndim != 2 or transitions.shape[1] != 4:
        raise ValueError(f"transitions must have shape [N, 4] with columns (s, a, s', t), got {transitions.shape}")
    if not np.issubdtype(transitions.dtype, np.integer):
        raise ValueError(f"transitions must be integers, got dtype {transitions.dtype}")
    states, actions, next_states, steps = transitions.T
    columns = (("s", states, num_states), ("a", actions, num_actions), ("s'", next_states, num_states))
    for name, column, upper in columns:
        if np.any((column < 0) | (column >= upper)):
            raise ValueError(f"column {name} of transitions must lie in [0, {upper})")
    if np.any(steps < 0):
        raise ValueError("column t of transitions must be non-negative")
    return transitions


def mle_mdp(
    transitions: np.ndarray,
    num_states: int,
    num_actions: int,
    gamma: float,
    unvisited: str = "uniform",
) -> TabularMDP:
    """
    The maximum-likelihood MDP of sampled transitions.

    Pairs (s, a) absent from the data get either a uniform next-state distribution
    (``"uniform"``, the default: an untried action may lead anywhere, which keeps every method on
    the estimated model curious about it) or a self-loop (``"self_loop"``: the model only ever
    predicts states already seen). p0 is the empirical distribution of the states with t == 0.

    :param transitions: integer array [N, 4] of rows (s, a, s', t), t the step within the episode
    :param num_states: S
    :param num_actions: A
    :param gamma: discount factor of the returned MDP
    :param unvisited: ``"uniform"`` or ``"self_loop"``
    :return: the estimated MDP
    """
    if unvisited not in ("uniform", "self_loop"):
        raise ValueError(f"unvisited must be 'uniform' or 'self_loop', got {unvisited!r}")
    states, actions, next_states, steps = _check_transitions(transitions, num_states, num_actions).T
    if not np.any(steps == 0):
        raise ValueError("transitions contain no initial step (t == 0), so p0 cannot be estimated")
    flat = (states * num_actions + actions) * num_states + next_states
    counts = np.bincount(flat, minlength=num_states * num_actions * num_states).astype(np.float64)
    counts = counts.reshape(num_states, num_actions, num_states)
    visits = counts.sum(axis=2, keepdims=True)
    if unvisited == "uniform":
        default = np.full((num_states, num_actions, num_states), 1.0 / num_states)
    else:
        default = np.broadcast_to(np.eye(num_states)[:, None, :], counts.shape)
    transition = np.where(visits > 0, counts / np.maximum(visits, 1.0), default)
    p0 = np.bincount(states[steps == 0], minlength=num_states).astype(np.float64)
    return TabularMDP(transition=transition, p0=p0 / p0.sum(), gamma=gamma)


def empirical_occupancy(
    transitions: np.ndarray,
    num_states: int,
    num_actions: int,
    smoothing: float = 0.0,
) -> np.ndarray:
    """
    The data's state-action distribution d_D(s, a) = N(s, a) / N, optionally mixed with the
    uniform distribution: (1 - smoothing) d_D + smoothing / (S A).

    :param transitions: integer array [N, 4] of rows (s, a, s', t)
    :param num_states: S
    :param num_actions: A
    :param smoothing: weight of the uniform distribution in [0, 1]
    :return: [S, A] distribution
    """
    if not 0.0 <= smoothing <= 1.0:
        raise ValueError(f"smoothing must be in [0, 1], got {smoothing}")
    states, actions, _, _ = _check_transitions(transitions, num_states, num_actions).T
    if len(states) == 0:
        raise ValueError("transitions is empty")
    counts = np.bincount(states * num_actions + actions, minlength=num_states * num_actions)
    occupancy = counts.reshape(num_states, num_actions) / len(states)
    return (1.0 - smoothing) * occupancy + smoothing / (num_states * num_actions)


def uniform_policy(num_states: int, num_actions: int) -> np.ndarray:
    """
    :param num_states: S
    :param num_actions: A
    :return: the uniformly random policy [S, A]
    """
    return np.full((num_states, num_actions), 1.0 / num_actions)


def policy_from_occupancy(occupancy: np.ndarray) -> np.ndarray:
    """
    pi(a|s) = d(s, a) / sum_a d(s, a); uniform in states without mass (their choice cannot
    change the occupancy, since the policy never reaches them).

    :param occupancy: [S, A] non-negative array
    :return: policy [S, A]
    """
    occupancy = np.asarray(occupancy, dtype=np.float64)
    mass = occupancy.sum(axis=1, keepdims=True)
    uniform = np.full_like(occupancy, 1.0 / occupancy.shape[1])
    return np.where(mass > 0, occupancy / np.where(mass > 0, mass, 1.0), uniform)


def _check_policies(mdp: TabularMDP, policies: np.ndarray) -> np.ndarray:
    policies = np.asarray(policies, dtype=np.float64)
    if policies.shape[-2:] != (mdp.num_states, mdp.num_actions):
        raise ValueError(f"policy must have shape [{mdp.num_states}, {mdp.num_actions}], got {policies.shape[-2:]}")
    if np.any(policies < 0) or not np.allclose(policies.sum(axis=-1), 1.0, atol=1e-6):
        raise ValueError("policy rows must be non-negative and sum to 1")
    return policies


def state_occupancies(mdp: TabularMDP, policies: np.ndarray) -> np.ndarray:
    """
    Discounted state occupancies of a stack of policies, by one batched linear solve of
    d = (1 - gamma) p0 + gamma P_pi^T d.

    :param mdp: the MDP
    :param policies: [..., S, A]
    :return: [..., S], each summing to 1
    """
    policies = _check_policies(mdp, policies)
    state_transition = np.einsum("...sa,sat->...st", policies, mdp.transition)
    system = np.eye(mdp.num_states) - mdp.gamma * np.swapaxes(state_transition, -1, -2)
    rhs = np.broadcast_to((1.0 - mdp.gamma) * mdp.p0, policies.shape[:-1])
    return np.linalg.solve(system, rhs[..., None])[..., 0]


def state_occupancy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """
    d̄_pi(s) = (1 - gamma) sum_t gamma^t P(s_t = s), exact.

    :param mdp: the MDP
    :param policy: [S, A]
    :return: [S], summing to 1
    """
    return state_occupancies(mdp, policy)


def state_action_occupancy(mdp: TabularMDP, policy: np.ndarray) -> np.ndarray:
    """
    d_pi(s, a) = d̄_pi(s) pi(a|s), exact and normalised (the (1 - gamma) factor is included).

    :param mdp: the MDP
    :param policy: [S, A]
    :return: [S, A], summing to 1
    """
    policy = _check_policies(mdp, policy)
    return state_occupancy(mdp, policy)[:, None] * policy


def entropy(distribution: np.ndarray) -> float:
    """
    Shannon entropy in nats, with 0 log 0 = 0.

    :param distribution: probabilities of any shape, summing to 1
    :return: the entropy
    """
    p = np.asarray(distribution, dtype=np.float64).ravel()
    _check_distribution(p, "distribution")
    positive = p[p > 0]  # also drops round-off negatives
    return float(-np.sum(positive * np.log(positive)))
