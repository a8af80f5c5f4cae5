"""Finite-MDP SEMDICE: the exact dual solver, the exact optimum and baselines."""

from sb3_semdice.tabular.baselines import (
    PolicyMixture,
    count_based,
    greedy_policy,
    maxent,
    particle_reward,
    plan,
    q_values,
    softmax_policy,
    state_counts,
)
from sb3_semdice.tabular.convex import optimal_sem, regularized_sem
from sb3_semdice.tabular.divergences import FDivergence, f_divergence, get_divergence
from sb3_semdice.tabular.mdp import (
    TabularMDP,
    empirical_occupancy,
    entropy,
    mle_mdp,
    policy_from_occupancy,
    random_mdp,
    state_action_occupancy,
    state_occupancy,
    uniform_policy,
)
from sb3_semdice.tabular.semdice import dual_value, semdice

__all__ = [
    "FDivergence",
    "PolicyMixture",
    "TabularMDP",
    "count_based",
    "dual_value",
    "empirical_occupancy",
    "entropy",
    "f_divergence",
    "get_divergence",
    "greedy_policy",
    "maxent",
    "mle_mdp",
    "optimal_sem",
    "particle_reward",
    "plan",
    "policy_from_occupancy",
    "q_values",
    "random_mdp",
    "regularized_sem",
    "semdice",
    "softmax_policy",
    "state_action_occupancy",
    "state_counts",
    "state_occupancy",
    "uniform_policy",
]
