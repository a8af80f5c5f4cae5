"""
SEMDICE's dual loss on a batch, as a pure function of the state functions' values, and what its terms say about the
correction ratio w (:func:`dual_diagnostics`).

SEMDICE's dual,

    L(nu, mu) = (1 - gamma) E_p0[nu(s0)] + alpha E_D[f*_+(e / alpha)] + log sum_s exp(-mu(s)),
    e(s, a, s') = mu(s) + gamma (1 - done) nu(s') - nu(s),

is estimated from transitions of the data: the expectation over D is the batch mean, and the sum
over the state space is an importance-sampled integral with the data as proposal,
log sum_s exp(-mu(s)) ~ logsumexp_i(-mu(s_i) - log d_D(s_i)) - log B. On a finite MDP with
deterministic transitions, a batch holding each (s, a, s') with the data's frequency and the exact
log d_D gives the tabular dual exactly (tests/test_estimator.py checks it).

The optional gradient penalties on nu and mu (:func:`gradient_penalty`) are added to this loss.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch as th
from torch import nn
from torch.nn import functional as F

from sb3_semdice.common.density import effective_sample_fraction, weighted_entropy
from sb3_semdice.common.divergences import FDivergence


class LogDensity(NamedTuple):
    """
    The data's k-NN log-density at each batch state, in the two forms SEMDICE uses.

    :param log_density: The dual's proposal, -m log(r / running RMS + shift) with m the density
        exponent: only differences between states matter, so its units are arbitrary.
    :param dim: The exponent m.
    :param fixed_units_log_density: The Kozachenko-Leonenko log-density in the observation's own
        units, so that entropies computed from it see how far the data spread.
    """

    log_density: th.Tensor
    dim: th.Tensor
    fixed_units_log_density: th.Tensor


def dual_terms(
    nu: th.Tensor,
    next_nu: th.Tensor,
    mu: th.Tensor,
    not_done: th.Tensor,
    log_density: th.Tensor,
    alpha: th.Tensor | float,
    gamma: float,
    divergence: FDivergence,
    initial_nu: th.Tensor | None = None,
) -> dict[str, th.Tensor]:
    """
    The batch estimate of SEMDICE's dual loss and its parts.

    :param nu: nu(s_i), shape [B].
    :param next_nu: nu(s'_i), shape [B].
    :param mu: mu(s_i), shape [B].
    :param not_done: 1 - done_i, shape [B]: nu is 0 past a terminal state.
    :param log_density: log d_D(s_i), up to a constant, shape [B].
    :param alpha: The f-divergence's weight, > 0.
    :param gamma: The discount.
    :param divergence: The f-divergence family.
    :param initial_nu: nu at the first states of the batch's episodes ("p0" mode), shape [B']; ``None``
        estimates (1 - gamma) E_p0[nu] as mean_i nu(s_i) - gamma nu(s'_i), which holds when the
        data are stationary (the authors' default).
    :return: ``dual_loss`` and its ``initial_state_term``, ``divergence_term`` and
        ``log_partition_term``; ``e``; ``log_weights`` (-mu - log d_D, the proposal's log-weights);
        ``nu``, ``mu`` and ``discounted_next_nu``, which the Q target and the actor reuse.
    """
    discounted_next_nu = gamma * not_done * next_nu
    e = mu + discounted_next_nu - nu
    if initial_nu is None:
        initial_state_term = (nu - discounted_next_nu).mean()
    else:
        initial_state_term = (1.0 - gamma) * initial_nu.mean()
    divergence_term = alpha * divergence.f_star_plus(e / alpha).mean()
    log_weights = -mu - log_density
    log_partition_term = th.logsumexp(log_weights, dim=0) - math.log(log_weights.shape[0])
    return {
        "dual_loss": initial_state_term + divergence_term + log_partition_term,
        "initial_state_term": initial_state_term,
        "divergence_term": divergence_term,
        "log_partition_term": log_partition_term,
        "e": e,
        "log_weights": log_weights,
        "nu": nu,
        "mu": mu,
        "discounted_next_nu": discounted_next_nu,
    }


@th.no_grad()
def dual_diagnostics(
    terms: dict[str, th.Tensor], alpha: th.Tensor | float, divergence: FDivergence, fixed_units_log_density: th.Tensor
) -> dict[str, th.Tensor]:
    """
    What the dual's terms say about the correction ratio w = relu(f'^-1(e / alpha)) and the proposal.

    :param terms: :func:`dual_terms`'s result.
    :param alpha: The f-divergence's weight it was computed with.
    :param divergence: The f-divergence family it was computed with.
    :param fixed_units_log_density: The data's log-density in the observation's own units (see :class:`LogDensity`).
    :return: ``mean_e``, ``mean_w``, ``f_divergence`` (E_D[f(w)], which a tuned alpha holds at its target), the
        effective sample fractions ``w_ess`` of w and ``proposal_ess`` of the proposal's weights, and
        ``dual_state_entropy``, the entropy of the data reweighted by the proposal's weights.
    """
    scaled_e = terms["e"] / alpha
    log_w = divergence.log_relu_f_prime_inv(scaled_e)
    w = divergence.ratio(scaled_e)
    return {
        "mean_e": terms["e"].mean(),
        "mean_w": w.mean(),
        "f_divergence": divergence.f(w).mean(),
        "w_ess": effective_sample_fraction(log_w),
        "proposal_ess": effective_sample_fraction(terms["log_weights"]),
        "dual_state_entropy": weighted_entropy(terms["log_weights"], fixed_units_log_density),
    }


def gradient_penalty(value_net: nn.Module, features: th.Tensor, threshold: float) -> th.Tensor:
    """
    mean relu(||grad_x f(x)|| - threshold)^2 at random interpolations between batch features,
    which keeps nu and mu Lipschitz between the states the batch happens to contain.

    :param value_net: The state function's network on features, f.
    :param features: The batch's features, [B, features_dim].
    :param threshold: The gradient norm above which the penalty applies.
    """
    shuffled = features[th.randperm(features.shape[0], device=features.device)]
    mix = th.rand(features.shape[0], 1, device=features.device)
    points = (mix * features + (1 - mix) * shuffled).detach().requires_grad_(True)
    values = value_net(points)
    (gradients,) = th.autograd.grad(values.sum(), points, create_graph=True)
    return F.relu(gradients.norm(dim=1) - threshold).pow(2).mean()
