"""Baselines for tabular state-entropy maximisation.

* intrinsic-reward methods: plan in the (estimated) MDP for a state reward built from the data's
  visit counts — count-based exploration, r = 1/sqrt(N(s)), and the particle/density reward of APT,
  r = -log d_D(s), which maximises the entropy of the *buffer* rather than of the policy. Their
  policy is either the soft-optimal (entropy-regularised, the tabular counterpart of the SAC the
  deep baselines use) policy, or a value-based one: greedy or Boltzmann on the optimal Q-values.
* MaxEnt (Hazan et al., 2019): Frank-Wolfe on the state occupancy, which keeps a growing mixture
  of deterministic policies.
"""

from dataclasses import dataclass

import numpy as np
from scipy.special import softmax

from sb3_semdice.tabular.mdp import TabularMDP, policy_from_occupancy, state_occupancies, uniform_policy

POLICY_TYPES = ("soft", "greedy", "softmax")

_PI_TOL = 1e-10
_PI_MAX_ITERATIONS = 1000


def _state_reward(mdp: TabularMDP, reward: np.ndarray) -> np.ndarray:
    reward = np.asarray(reward, dtype=np.float64)
    if reward.shape != (mdp.num_states,):
        raise ValueError(f"reward must have shape [{mdp.num_states}], got {reward.shape}")
    return reward


def _evaluate(mdp: TabularMDP, policy: np.ndarray, reward: np.ndarray, temperature: float) -> np.ndarray:
    """Q of ``policy`` for the state reward plus temperature times the action entropy."""
    with np.errstate(divide="ignore", invalid="ignore"):
        action_entropy = -np.sum(np.where(policy > 0, policy * np.log(policy), 0.0), axis=1)
    state_transition = np.einsum("sa,sat->st", policy, mdp.transition)
    values = np.linalg.solve(
        np.eye(mdp.num_states) - mdp.gamma * state_transition, reward + temperature * action_entropy
    )
    return reward[:, None] + mdp.gamma * mdp.transition @ values


def q_values(mdp: TabularMDP, reward: np.ndarray, temperature: float = 0.0) -> np.ndarray:
    """
    Optimal Q-values of a state reward r(s), received in the state the action is taken in.

    With ``temperature`` = 0 these are the ordinary optimal Q-values, otherwise the soft
    (entropy-regularised) ones, Q(s, a) = r(s) + gamma E[V(s')], V = temperature logsumexp(Q / temperature).
    Solved by (soft) policy iteration with exact evaluation, so the result is exact rather than
    truncated value iteration.

    :param mdp: the MDP to plan in
    :param reward: r [S]
    :param temperature: entropy coefficient, >= 0
    :return: Q [S, A]
    """
    if temperature < 0:
        raise ValueError(f"temperature must be >= 0, got {temperature}")
    reward = _state_reward(mdp, reward)
    policy = uniform_policy(mdp.num_states, mdp.num_actions)
    q = _evaluate(mdp, policy, reward, temperature)
    for _ in range(_PI_MAX_ITERATIONS):
        policy = softmax(q / temperature, axis=1) if temperature > 0 else greedy_policy(q)
        new_q = _evaluate(mdp, policy, reward, temperature)
        if np.max(np.abs(new_q - q)) <= _PI_TOL * max(1.0, float(np.max(np.abs(q)))):
            return new_q
        q = new_q
    raise RuntimeError("policy iteration did not converge")


def greedy_policy(q: np.ndarray) -> np.ndarray:
    """
    :param q: Q [S, A]
    :return: the deterministic argmax policy [S, A] (first action on ties)
    """
    return np.eye(q.shape[1])[np.argmax(q, axis=1)]


def softmax_policy(q: np.ndarray, temperature: float) -> np.ndarray:
    """
    :param q: Q [S, A]
    :param temperature: Boltzmann temperature, > 0
    :return: pi(a|s) ∝ exp(Q(s, a) / temperature)
    """
    if temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    return softmax(q / temperature, axis=1)


def plan(mdp: TabularMDP, reward: np.ndarray, policy_type: str = "soft", temperature: float = 0.05) -> np.ndarray:
    """
    A policy for a state reward. The reward is first rescaled to [0, 1] so that one temperature
    means the same for rewards of different scale (counts vs log-densities).

    :param mdp: the MDP to plan in
    :param reward: r [S]
    :param policy_type: ``"soft"`` (soft-optimal policy of the entropy-regularised problem),
        ``"greedy"`` (argmax of the optimal Q) or ``"softmax"`` (Boltzmann on the optimal Q)
    :param temperature: entropy coefficient (soft) or Boltzmann temperature (softmax); unused by greedy
    :return: policy [S, A]
    """
    if policy_type not in POLICY_TYPES:
        raise ValueError(f"policy_type must be one of {POLICY_TYPES}, got {policy_type!r}")
    reward = _state_reward(mdp, reward)
    spread = float(reward.max() - reward.min())
    reward = (reward - reward.min()) / spread if spread > 0 else np.zeros_like(reward)
    if policy_type == "soft":
        if temperature <= 0:
            raise ValueError(f"temperature must be > 0, got {temperature}")
        return softmax_policy(q_values(mdp, reward, temperature), temperature)
    q = q_values(mdp, reward)
    return greedy_policy(q) if policy_type == "greedy" else softmax_policy(q, temperature)


def state_counts(transitions: np.ndarray, num_states: int) -> np.ndarray:
    """
    :param transitions: integer array [N, 4] of rows (s, a, s', t)
    :param num_states: S
    :return: N(s), the number of transitions taken from each state
    """
    return np.bincount(np.asarray(transitions)[:, 0], minlength=num_states).astype(np.float64)


def count_reward(counts: np.ndarray) -> np.ndarray:
    """
    :param counts: N(s)
    :return: 1 / sqrt(max(N(s), 1)) (unvisited states get the bonus of a single visit)
    """
    return 1.0 / np.sqrt(np.maximum(counts, 1.0))


def density_reward(counts: np.ndarray) -> np.ndarray:
    """
    The tabular particle reward -log d_D(s), with the Laplace estimate
    d_D(s) = (N(s) + 1) / (N + S) so that unvisited states get a finite reward.

    :param counts: N(s)
    :return: -log d_D(s)
    """
    return -np.log((counts + 1.0) / (counts.sum() + len(counts)))


def count_based(
    mdp: TabularMDP, counts: np.ndarray, policy_type: str = "soft", temperature: float = 0.05
) -> np.ndarray:
    """
    Count-based exploration: plan for r(s) = 1 / sqrt(N(s)).

    :param mdp: the (estimated) MDP
    :param counts: N(s) of the data
    :param policy_type: see :func:`plan`
    :param temperature: see :func:`plan`
    :return: policy [S, A]
    """
    return plan(mdp, count_reward(counts), policy_type, temperature)


def particle_reward(
    mdp: TabularMDP, counts: np.ndarray, policy_type: str = "soft", temperature: float = 0.05
) -> np.ndarray:
    """
    The APT analogue: plan for r(s) = -log d_D(s), the density of the data, which maximises the
    entropy of the buffer rather than that of the policy's own occupancy.

    :param mdp: the (estimated) MDP
    :param counts: N(s) of the data
    :param policy_type: see :func:`plan`
    :param temperature: see :func:`plan`
    :return: policy [S, A]
    """
    return plan(mdp, density_reward(counts), policy_type, temperature)


@dataclass
class PolicyMixture:
    """
    A mixture of stationary policies, executed by drawing one component per episode. Its
    occupancy is the weighted mixture of the components' occupancies.

    :param policies: [K, S, A]
    :param weights: [K], summing to 1
    """

    policies: np.ndarray
    weights: np.ndarray

    def state_occupancy(self, mdp: TabularMDP) -> np.ndarray:
        """
        :param mdp: the MDP the mixture runs in
        :return: sum_k weight_k d̄_k [S]
        """
        return self.weights @ state_occupancies(mdp, self.policies)

    def representative_policy(self, mdp: TabularMDP) -> np.ndarray:
        """
        The single Markov policy with the same state-action occupancy as the mixture in ``mdp``
        (occupancies are convex, and pi = d / sum_a d reproduces any occupancy d).

        :param mdp: the MDP the mixture runs in
        :return: policy [S, A]
        """
        occupancies = state_occupancies(mdp, self.policies)[..., None] * self.policies
        return policy_from_occupancy(np.tensordot(self.weights, occupancies, axes=1))

    def sample_policy(self, rng: np.random.Generator) -> np.ndarray:
        """
        :param rng: random generator
        :return: one component, drawn with probability equal to its weight
        """
        return self.policies[rng.choice(len(self.weights), p=self.weights)]


def maxent(
    mdp: TabularMDP,
    num_iterations: int,
    mixture: PolicyMixture | None = None,
    smoothing: float = 1e-3,
    step_size: float | None = None,
) -> PolicyMixture:
    """
    MaxEnt of Hazan et al. (2019): Frank-Wolfe ascent of the smoothed entropy
    H_sigma(d̄) = -sum d̄ log(d̄ + sigma) over the occupancy polytope. Each step solves the MDP for
    the reward grad H_sigma = -log(d̄ + sigma) - d̄ / (d̄ + sigma) at the current mixture, takes
    the deterministic optimal policy (the polytope vertex) and mixes it in with weight eta.

    :param mdp: the (estimated) MDP to plan in and to evaluate the mixture's occupancy in
    :param num_iterations: Frank-Wolfe steps to take
    :param mixture: mixture to continue from (the uniform policy when None)
    :param smoothing: sigma, keeps the reward finite on unvisited states
    :param step_size: eta; None for the classical 2 / (k + 2) at the k-th step
    :return: the new mixture
    """
    if mixture is None:
        mixture = PolicyMixture(uniform_policy(mdp.num_states, mdp.num_actions)[None], np.ones(1))
    policies, weights = mixture.policies, mixture.weights
    for _ in range(num_iterations):
        occupancy = PolicyMixture(policies, weights).state_occupancy(mdp)
        gradient = -np.log(occupancy + smoothing) - occupancy / (occupancy + smoothing)
        vertex = greedy_policy(q_values(mdp, gradient))
        # The mixture starts as one component, so k = len(weights) - 1 steps have been taken.
        eta = step_size if step_size is not None else 2.0 / (len(weights) + 1)
        policies = np.concatenate([policies, vertex[None]])
        weights = np.append((1 - eta) * weights, eta)
    return PolicyMixture(policies, weights)
