"""Tabular SEMDICE: the exact solution of SEMDICE's dual on a finite MDP.

The dual

    L(nu, mu) = (1 - gamma) E_{p0}[nu] + alpha E_{d_D}[f*_+(e / alpha)] + log sum_s exp(-mu(s)),
    e(s, a)   = mu(s) + gamma sum_s' T(s'|s, a) nu(s') - nu(s),

is smooth and convex. Its gradient is the primal residual (flow violation for nu, marginalisation
violation for mu), so a damped Newton method with an Armijo line search drives both to round-off.
Two facts shape the solver:

* L is invariant under (nu + c / (1 - gamma), mu + c) (the normalisation sum d = 1 is implied by
  the flow, not imposed), so mu is pinned to 0 at one state to make the Hessian non-singular.
* for small alpha the curvature scales like 1 / alpha and Newton's region of fast convergence
  shrinks, so the solve follows a continuation path alpha = 1, 1/10, ... warm-starting each stage.
"""

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import logsumexp, softmax

from sb3_semdice.tabular.divergences import FDivergence, get_divergence
from sb3_semdice.tabular.mdp import TabularMDP, policy_from_occupancy

_CONTINUATION_START = 1.0
_CONTINUATION_RATIO = 10.0
_STAGE_TOL = 1e-6
_ARMIJO = 1e-4
_VALUE_NOISE = 1e-13


@dataclass
class _DualProblem:
    """The dual restricted to the states the data can hold mass on."""

    states: np.ndarray  # [n] indices into the MDP's states
    pair_index: tuple[np.ndarray, np.ndarray]  # (s, a) indices of each supported pair in [S, A]
    data: np.ndarray  # [m] d_D on the supported pairs
    p0: np.ndarray  # [n]
    gamma: float
    jacobian: np.ndarray  # [m, 2n - 1]: e = jacobian @ x, x = (nu, mu without the pinned entry)


def _reachable_support(mdp: TabularMDP, data_occupancy: np.ndarray) -> np.ndarray:
    """States reachable from p0 using only the actions the data takes; errors if the data leaks."""
    supported_states = data_occupancy.sum(axis=1) > 0
    if np.any(mdp.p0[~supported_states] > 0):
        raise ValueError("data_occupancy has no mass on some initial state (p0 > 0), so no occupancy is feasible")
    reachable = mdp.p0 > 0
    frontier = reachable.copy()
    while frontier.any():
        taken = ((data_occupancy > 0) & frontier[:, None]).astype(np.float64)
        successors = np.einsum("sa,sat->t", taken, mdp.transition) > 0
        frontier = successors & ~reachable
        reachable |= successors
    if np.any(reachable & ~supported_states):
        raise ValueError(
            "data_occupancy is not closed under the MDP: some supported (s, a) leads to a state where "
            "data_occupancy has no mass. Use a d_D whose support is closed (e.g. smooth it)."
        )
    return np.flatnonzero(reachable)


def _build_problem(mdp: TabularMDP, data_occupancy: np.ndarray) -> _DualProblem:
    states = _reachable_support(mdp, data_occupancy)
    num_local = len(states)
    # Mass the data puts on states that cannot be reached is infeasible for every d, so those
    # pairs drop out exactly (their w is 0).
    pair_s, pair_a = np.nonzero(data_occupancy[states] > 0)
    pair_index = (states[pair_s], pair_a)
    gamma = mdp.gamma
    nu_block = gamma * mdp.transition[pair_index][:, states] - np.eye(num_local)[pair_s]
    mu_block = np.eye(num_local)[pair_s][:, 1:]
    return _DualProblem(
        states=states,
        pair_index=pair_index,
        data=data_occupancy[pair_index],
        p0=mdp.p0[states],
        gamma=gamma,
        jacobian=np.hstack([nu_block, mu_block]),
    )


def _mu(problem: _DualProblem, x: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], x[len(problem.states) :]])


def _dual_value(problem: _DualProblem, divergence: FDivergence, alpha: float, x: np.ndarray) -> float:
    nu = x[: len(problem.states)]
    with np.errstate(over="ignore"):
        value = (
            (1 - problem.gamma) * problem.p0 @ nu
            + alpha * problem.data @ divergence.f_star_plus(problem.jacobian @ x / alpha)
            + logsumexp(-_mu(problem, x))
        )
    return float(value) if np.isfinite(value) else float("inf")


def _gradient_hessian(
    problem: _DualProblem, divergence: FDivergence, alpha: float, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    num_local = len(problem.states)
    y = problem.jacobian @ x / alpha
    w = divergence.w_star(y)
    state_mass = softmax(-_mu(problem, x))
    gradient = problem.jacobian.T @ (problem.data * w)
    gradient[:num_local] += (1 - problem.gamma) * problem.p0
    gradient[num_local:] -= state_mass[1:]
    curvature = problem.data * divergence.w_star_grad(y) / alpha
    hessian = problem.jacobian.T @ (curvature[:, None] * problem.jacobian)
    free_mass = state_mass[1:]
    hessian[num_local:, num_local:] += np.diag(free_mass) - np.outer(free_mass, free_mass)
    return gradient, hessian, w


def _newton_direction(hessian: np.ndarray, gradient: np.ndarray) -> np.ndarray:
    # Levenberg damping only when needed: chi^2's curvature vanishes where w = 0, and very negative
    # e under soft-chi^2/KL makes it tiny, so H can be singular to working precision.
    damping = 0.0
    scale = max(float(np.max(np.abs(np.diag(hessian)))), 1e-300)
    while True:
        try:
            factor = np.linalg.cholesky(hessian + damping * np.eye(len(gradient)))
            return -np.linalg.solve(factor.T, np.linalg.solve(factor, gradient))
        except np.linalg.LinAlgError:
            damping = max(10 * damping, 1e-12 * scale)


def _minimise(
    problem: _DualProblem, divergence: FDivergence, alpha: float, x: np.ndarray, tol: float, max_iterations: int
) -> tuple[np.ndarray, int, float]:
    """Damped Newton with backtracking; returns (x, iterations, max-abs gradient)."""
    value = _dual_value(problem, divergence, alpha, x)
    gradient, hessian, _ = _gradient_hessian(problem, divergence, alpha, x)
    for iteration in range(max_iterations):
        residual = float(np.max(np.abs(gradient)))
        if residual <= tol:
            return x, iteration, residual
        direction = _newton_direction(hessian, gradient)
        slope = float(gradient @ direction)
        if -slope < _VALUE_NOISE * (1.0 + abs(value)):
            # The decrease Newton predicts (-slope / 2) is below what float64 resolves in L, so
            # the line search cannot judge steps; there Newton converges quadratically and the
            # full step is kept as long as it shrinks the residual.
            candidate = x + direction
            candidate_gradient, candidate_hessian, _ = _gradient_hessian(problem, divergence, alpha, candidate)
            if np.max(np.abs(candidate_gradient)) >= residual:
                return x, iteration, residual
            x, gradient, hessian = candidate, candidate_gradient, candidate_hessian
            value = _dual_value(problem, divergence, alpha, x)
            continue
        step = 1.0
        while step > 1e-12:
            candidate = x + step * direction
            candidate_value = _dual_value(problem, divergence, alpha, candidate)
            if candidate_value <= value + _ARMIJO * step * slope:
                break
            step *= 0.5
        else:
            return x, iteration, residual
        x, value = candidate, candidate_value
        gradient, hessian, _ = _gradient_hessian(problem, divergence, alpha, x)
    return x, max_iterations, float(np.max(np.abs(gradient)))


def _continuation_path(alpha: float) -> np.ndarray:
    if alpha >= _CONTINUATION_START:
        return np.array([alpha])
    num_stages = int(np.ceil(np.log(_CONTINUATION_START / alpha) / np.log(_CONTINUATION_RATIO)))
    return np.geomspace(_CONTINUATION_START, alpha, num_stages + 1)


def _check_inputs(mdp: TabularMDP, data_occupancy: np.ndarray, alpha: float) -> np.ndarray:
    if not (np.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a positive number, got {alpha}")
    data_occupancy = np.asarray(data_occupancy, dtype=np.float64)
    expected = (mdp.num_states, mdp.num_actions)
    if data_occupancy.shape != expected:
        raise ValueError(f"data_occupancy must have shape {list(expected)}, got {list(data_occupancy.shape)}")
    if not np.all(np.isfinite(data_occupancy)) or np.any(data_occupancy < 0):
        raise ValueError("data_occupancy must be finite and non-negative")
    if not np.isclose(data_occupancy.sum(), 1.0, atol=1e-6):
        raise ValueError(f"data_occupancy must sum to 1, got {data_occupancy.sum():.6g}")
    return data_occupancy


def dual_value(
    mdp: TabularMDP, data_occupancy: np.ndarray, alpha: float, nu: np.ndarray, mu: np.ndarray, f: str = "soft_chisq"
) -> float:
    """
    The dual L(nu, mu) at given state functions (the module docstring's formula).

    :param mdp: the MDP
    :param data_occupancy: d_D, a state-action distribution [S, A]
    :param alpha: strength of the f-divergence regulariser, > 0
    :param nu: nu(s), shape [S]
    :param mu: mu(s), shape [S]
    :param f: ``"soft_chisq"``, ``"chisq"`` or ``"kl"``
    :return: the value; only the states the data can hold enter it, as in :func:`semdice`
    """
    divergence = get_divergence(f)
    problem = _build_problem(mdp, _check_inputs(mdp, data_occupancy, alpha))
    # L is invariant under (nu + c / (1 - gamma), mu + c): shift to the solver's pin mu = 0 at its first state.
    shift = -float(mu[problem.states[0]])
    nu_local = np.asarray(nu, dtype=np.float64)[problem.states] + shift / (1 - mdp.gamma)
    mu_local = np.asarray(mu, dtype=np.float64)[problem.states] + shift
    return _dual_value(problem, divergence, alpha, np.concatenate([nu_local, mu_local[1:]]))


def semdice(
    mdp: TabularMDP,
    data_occupancy: np.ndarray,
    alpha: float,
    f: str = "soft_chisq",
    tol: float = 1e-10,
    max_iterations: int = 500,
) -> tuple[np.ndarray, dict[str, Any]]:
    """
    Solve SEMDICE's dual exactly and extract its policy pi(a|s) ∝ w*(s, a) d_D(s, a).

    Entries with d_D = 0 carry no mass; data mass on states unreachable from p0 through the data's
    own actions is infeasible for every occupancy and is dropped. The support of d_D must be closed
    under the dynamics (every successor of a supported pair is a supported state), otherwise a
    ValueError is raised: the optimum would then need w = 0 on supported pairs, which soft-chi^2
    and KL only reach at infinite dual variables.

    :param mdp: the (true or estimated) MDP
    :param data_occupancy: d_D, a state-action distribution [S, A]
    :param alpha: strength of the f-divergence regulariser, > 0
    :param f: ``"soft_chisq"``, ``"chisq"`` or ``"kl"``
    :param tol: max-abs dual gradient (= primal flow and marginalisation residual) at termination
    :param max_iterations: Newton iterations per continuation stage
    :return: the policy [S, A] and an info dict with ``dual_value``, ``sum_w_dD`` (= sum w d_D,
        1 at the optimum), ``iterations`` (Newton, all stages), ``converged``, ``residual``,
        ``nu`` and ``mu`` ([S]; nan and +inf on states the data cannot hold; defined up to the
        shift (nu + c / (1 - gamma), mu + c), fixed here by mu = 0 at the first supported state),
        ``w`` and ``occupancy`` (= w d_D), both [S, A]
    """
    divergence = get_divergence(f)
    data_occupancy = _check_inputs(mdp, data_occupancy, alpha)
    problem = _build_problem(mdp, data_occupancy)
    x = np.zeros(problem.jacobian.shape[1])
    total_iterations = 0
    path = _continuation_path(alpha)
    for stage_alpha in path:
        stage_tol = tol if stage_alpha == path[-1] else max(tol, _STAGE_TOL)
        x, iterations, residual = _minimise(problem, divergence, stage_alpha, x, stage_tol, max_iterations)
        total_iterations += iterations
    _, _, w_pairs = _gradient_hessian(problem, divergence, alpha, x)

    w = np.zeros_like(data_occupancy)
    w[problem.pair_index] = w_pairs
    occupancy = w * data_occupancy
    num_local = len(problem.states)
    nu = np.full(mdp.num_states, np.nan)
    nu[problem.states] = x[:num_local]
    mu = np.full(mdp.num_states, np.inf)
    mu[problem.states] = _mu(problem, x)
    info = {
        "dual_value": _dual_value(problem, divergence, alpha, x),
        "sum_w_dD": float(occupancy.sum()),
        "iterations": total_iterations,
        "converged": residual <= tol,
        "residual": residual,
        "nu": nu,
        "mu": mu,
        "w": w,
        "occupancy": occupancy,
    }
    return policy_from_occupancy(occupancy), info
