"""
The f-divergence families SEMDICE regularises with.

For each family we need four small functions of a tensor:

* ``f(x)``: the generator, D_f(d || d_D) = E_{d_D}[f(d / d_D)];
* ``f_prime_inv(y)``: the inverse of its derivative, which gives the closed-form
  correction ratio w* = relu(f_prime_inv(e / alpha));
* ``f_star_plus(y) = max_{x >= 0} x y - f(x)``: the conjugate restricted to x >= 0,
  which is what the dual loss evaluates;
* ``log_relu_f_prime_inv(y) = log relu(f_prime_inv(y))``, written so that it stays
  finite and has useful gradients where the naive composition would not.

Each branch is evaluated on a clamped argument: ``torch.where`` differentiates both
branches, and an ``exp`` that overflows in the discarded branch would turn the
gradient into NaN.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch as th

TensorFn = Callable[[th.Tensor], th.Tensor]

# The chi-square ratio w = y + 1 can be exactly 0; its log is clamped there.
_MIN_RATIO = 1e-6
# KL's ratio exp(y - 1) overflows float32 past y - 1 = 88; a ratio of e^50 ~ 5e21 already means
# "all of the mass here", and sums of a batch of them still fit.
_MAX_KL_EXPONENT = 50.0


@dataclass(frozen=True)
class FDivergence:
    """
    One f-divergence family as the four functions SEMDICE needs.

    :param name: The name used by ``SEMDICE(f_divergence=...)``.
    :param f: The convex generator f(x), x >= 0, with f(1) = 0.
    :param f_prime_inv: The inverse of f'.
    :param f_star_plus: The conjugate of f restricted to x >= 0.
    :param log_relu_f_prime_inv: A numerically stable log(relu(f_prime_inv(y))).
    """

    name: str
    f: TensorFn
    f_prime_inv: TensorFn
    f_star_plus: TensorFn
    log_relu_f_prime_inv: TensorFn

    def ratio(self, y: th.Tensor) -> th.Tensor:
        """The closed-form correction ratio w* = max(0, (f')^-1(y))."""
        return th.relu(self.f_prime_inv(y))


def _soft_chisq_f(x: th.Tensor) -> th.Tensor:
    below = th.xlogy(x, x) - x + 1
    above = 0.5 * (x - 1) ** 2
    return th.where(x < 1, below, above)


def _soft_chisq_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return th.where(y < 0, th.exp(y.clamp(max=0)), y + 1)


def _soft_chisq_f_star_plus(y: th.Tensor) -> th.Tensor:
    return th.where(y < 0, th.expm1(y.clamp(max=0)), 0.5 * y**2 + y)


def _soft_chisq_log_relu_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return th.where(y < 0, y, th.log1p(y.clamp(min=0)))


def _chisq_f(x: th.Tensor) -> th.Tensor:
    return 0.5 * (x - 1) ** 2


def _chisq_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return y + 1


def _chisq_f_star_plus(y: th.Tensor) -> th.Tensor:
    return 0.5 * th.relu(y + 1) ** 2 - 0.5


def _chisq_log_relu_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return th.log((y + 1).clamp(min=_MIN_RATIO))


def _kl_f(x: th.Tensor) -> th.Tensor:
    return th.xlogy(x, x)


def _kl_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return th.exp((y - 1).clamp(max=_MAX_KL_EXPONENT))


def _kl_f_star_plus(y: th.Tensor) -> th.Tensor:
    # Beyond the clamp the conjugate continues along its tangent, so it stays convex, finite in
    # float32 and differentiable with the clamped ratio as its slope.
    exponent = y - 1
    clamped = exponent.clamp(max=_MAX_KL_EXPONENT)
    return th.exp(clamped) * (1 + exponent - clamped)


def _kl_log_relu_f_prime_inv(y: th.Tensor) -> th.Tensor:
    return y - 1


F_DIVERGENCES: dict[str, FDivergence] = {
    "soft_chisq": FDivergence(
        "soft_chisq", _soft_chisq_f, _soft_chisq_f_prime_inv, _soft_chisq_f_star_plus, _soft_chisq_log_relu_f_prime_inv
    ),
    "chisq": FDivergence("chisq", _chisq_f, _chisq_f_prime_inv, _chisq_f_star_plus, _chisq_log_relu_f_prime_inv),
    # For KL the conjugate over x >= 0 equals (f')^-1: both are exp(y - 1), up to the overflow clamp.
    "kl": FDivergence("kl", _kl_f, _kl_f_prime_inv, _kl_f_star_plus, _kl_log_relu_f_prime_inv),
}


def get_f_divergence(name: str) -> FDivergence:
    """
    Look up an f-divergence family by name.

    :param name: One of ``"soft_chisq"``, ``"chisq"``, ``"kl"``.
    :return: The family's functions.
    :raises ValueError: For an unknown name, listing the valid ones.
    """
    if name not in F_DIVERGENCES:
        raise ValueError(f"Unknown f_divergence {name!r}: choose one of {sorted(F_DIVERGENCES)}.")
    return F_DIVERGENCES[name]
