"""Reference solutions of SEMDICE's primal programs with a conic solver (cvxpy + Clarabel)."""

import cvxpy as cp
import numpy as np

from sb3_semdice.tabular.mdp import TabularMDP, entropy, policy_from_occupancy, state_occupancy

# Clarabel's defaults (1e-8) leave ~1e-6 errors in the occupancy; the comparisons against the
# dual solver want the primal solution well below the 1e-4 they test.
_CLARABEL_SETTINGS = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 500}


def _flow_residual(mdp: TabularMDP, pair_s: np.ndarray, pair_a: np.ndarray, d: cp.Expression) -> cp.Expression:
    """sum_a d(s', a) - (1 - gamma) p0(s') - gamma sum_{s,a} T(s'|s, a) d(s, a), for every s'."""
    marginal = np.eye(mdp.num_states)[:, pair_s]
    inflow = mdp.gamma * mdp.transition[pair_s, pair_a].T
    return (marginal - inflow) @ d - (1 - mdp.gamma) * mdp.p0


def _solve(problem: cp.Problem) -> None:
    problem.solve(solver=cp.CLARABEL, **_CLARABEL_SETTINGS)
    if problem.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
        raise RuntimeError(f"Clarabel did not solve the program (status: {problem.status})")


def _to_table(mdp: TabularMDP, pair_s: np.ndarray, pair_a: np.ndarray, values: np.ndarray | None) -> np.ndarray:
    if values is None:
        raise RuntimeError("The conic solver returned no solution for the occupancy.")
    table = np.zeros((mdp.num_states, mdp.num_actions))
    table[pair_s, pair_a] = np.maximum(values, 0.0)  # interior-point round-off can be slightly negative
    return table


def optimal_sem(mdp: TabularMDP) -> tuple[np.ndarray, float]:
    """
    The exact, unregularised maximum-state-entropy policy:
    max_d H(sum_a d) subject to the Bellman flow and d >= 0.

    :param mdp: the MDP
    :return: the optimal policy [S, A] and the exact entropy of its state occupancy (recomputed
        from the policy by a linear solve, not taken from the solver)
    """
    pair_s, pair_a = (index.ravel() for index in np.indices((mdp.num_states, mdp.num_actions)))
    d = cp.Variable(len(pair_s), nonneg=True)
    state_marginal = np.eye(mdp.num_states)[:, pair_s] @ d
    problem = cp.Problem(cp.Maximize(cp.sum(cp.entr(state_marginal))), [_flow_residual(mdp, pair_s, pair_a, d) == 0])
    _solve(problem)
    policy = policy_from_occupancy(_to_table(mdp, pair_s, pair_a, d.value))
    return policy, entropy(state_occupancy(mdp, policy))


def _occupancy_and_divergence(data: np.ndarray, f: str) -> tuple[cp.Expression, cp.Expression, list[cp.Constraint]]:
    """
    The occupancy d >= 0 on the supported pairs and sum d_D f(d / d_D), written with perspectives
    of f so that the program is DCP.

    :return: (d, divergence, extra constraints)
    """
    if f not in ("kl", "chisq", "soft_chisq"):
        raise ValueError(f"Unknown f-divergence {f!r}; expected 'chisq', 'kl' or 'soft_chisq'")
    d = cp.Variable(len(data), nonneg=True)
    if f == "kl":
        return d, cp.sum(cp.rel_entr(d, data)), []  # d log(d / d_D): the perspective of x log x
    if f == "chisq":
        return d, 0.5 * cp.sum(cp.multiply(1.0 / data, cp.square(d - data))), []
    # soft-chi^2 is the infimal convolution f(x) = min_{u + v = x, 0 <= u <= 1, v >= 0}
    # (u log u - u + 1) + v^2 / 2 (its KL branch below 1, its chi^2 branch above). Splitting d
    # this way keeps the program smooth; writing f as the equivalent max of the two branches
    # leaves Clarabel stuck ~1e-5 away from the optimum.
    below, excess = cp.Variable(len(data), nonneg=True), cp.Variable(len(data), nonneg=True)
    divergence = cp.sum(cp.rel_entr(below, data) - below + data + 0.5 * cp.multiply(1.0 / data, cp.square(excess)))
    return below + excess, divergence, [below <= data]


def regularized_sem(
    mdp: TabularMDP, data_occupancy: np.ndarray, alpha: float, f: str = "chisq"
) -> tuple[np.ndarray, np.ndarray]:
    """
    The regularised primal max_d H(sum_a d) - alpha D_f(d || d_D) subject to the Bellman flow,
    d >= 0 and d = 0 wherever d_D = 0.

    :param mdp: the MDP
    :param data_occupancy: d_D [S, A], summing to 1
    :param alpha: regularisation strength, > 0
    :param f: ``"chisq"``, ``"kl"`` (f(x) = x log x, so D_f = sum d log(d / d_D); with sum d = 1
        implied by the flow it differs from x log x - x + 1 only by a constant) or ``"soft_chisq"``
    :return: the optimal occupancy d [S, A] and its policy [S, A]
    """
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a positive number, got {alpha}")
    data_occupancy = np.asarray(data_occupancy, dtype=np.float64)
    if data_occupancy.shape != (mdp.num_states, mdp.num_actions):
        raise ValueError(
            f"data_occupancy must have shape {[mdp.num_states, mdp.num_actions]}, got {list(data_occupancy.shape)}"
        )
    if np.any(data_occupancy < 0) or not np.isclose(data_occupancy.sum(), 1.0, atol=1e-6):
        raise ValueError("data_occupancy must be a non-negative distribution summing to 1")
    pair_s, pair_a = np.nonzero(data_occupancy > 0)
    data = data_occupancy[pair_s, pair_a]
    d, divergence, constraints = _occupancy_and_divergence(data, f)
    state_marginal = np.eye(mdp.num_states)[:, pair_s] @ d
    objective = cp.sum(cp.entr(state_marginal)) - alpha * divergence
    problem = cp.Problem(cp.Maximize(objective), [_flow_residual(mdp, pair_s, pair_a, d) == 0, *constraints])
    _solve(problem)
    occupancy = _to_table(mdp, pair_s, pair_a, d.value)
    return occupancy, policy_from_occupancy(occupancy)
