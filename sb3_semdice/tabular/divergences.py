"""f-divergences for the tabular solvers, in numpy/float64.

The deep algorithm has torch versions in ``sb3_semdice.common.divergences``; the tabular code keeps
its own so that the exact solvers never leave float64 and never import torch.

Each family provides f, f', (f')^{-1}, the conjugate restricted to x >= 0,
f*_+(y) = max_{x >= 0} x y - f(x), and its first two derivatives. The first derivative is the
maximiser w*(y) = max(0, (f')^{-1}(y)) (Danskin), which is what the dual's gradient and the policy
extraction need; the second is needed by the Newton solver.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ArrayFunction = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class FDivergence:
    """
    One f-divergence family D_f(d || d_D) = E_{d_D}[f(d / d_D)].

    :param name: registry name
    :param f: f(x) for x >= 0
    :param f_prime: f'(x) for x > 0
    :param f_prime_inv: (f')^{-1}(y) on the range of f'
    :param f_star_plus: f*_+(y) = max_{x >= 0} x y - f(x)
    :param w_star: the maximiser max(0, (f')^{-1}(y)), i.e. d f*_+ / dy
    :param w_star_grad: d w_star / dy (the second derivative of f*_+)
    """

    name: str
    f: ArrayFunction
    f_prime: ArrayFunction
    f_prime_inv: ArrayFunction
    f_star_plus: ArrayFunction
    w_star: ArrayFunction
    w_star_grad: ArrayFunction


def _xlogx(x: np.ndarray) -> np.ndarray:
    # 0 log 0 = 0, the continuous extension that makes f(0) finite for KL-type families.
    x = np.asarray(x, dtype=np.float64)
    return np.where(x > 0, x * np.log(np.where(x > 0, x, 1.0)), 0.0)


def _soft_chisq_f(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return np.where(x < 1, _xlogx(x) - x + 1, 0.5 * (x - 1) ** 2)


def _soft_chisq_f_prime(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    with np.errstate(divide="ignore"):  # f'(0) = -inf is the correct limit
        return np.where(x < 1, np.log(np.minimum(x, 1.0)), x - 1)


def _soft_chisq_f_prime_inv(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    return np.where(y < 0, np.exp(np.minimum(y, 0.0)), y + 1)


def _soft_chisq_f_star_plus(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    return np.where(y < 0, np.expm1(np.minimum(y, 0.0)), 0.5 * y**2 + y)


def _soft_chisq_w_star_grad(y: np.ndarray) -> np.ndarray:
    y = np.asarray(y, dtype=np.float64)
    return np.where(y < 0, np.exp(np.minimum(y, 0.0)), 1.0)


def _chisq_f(x: np.ndarray) -> np.ndarray:
    return 0.5 * (np.asarray(x, dtype=np.float64) - 1) ** 2


def _chisq_f_prime(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float64) - 1


def _chisq_f_prime_inv(y: np.ndarray) -> np.ndarray:
    return np.asarray(y, dtype=np.float64) + 1


def _chisq_f_star_plus(y: np.ndarray) -> np.ndarray:
    return 0.5 * np.maximum(np.asarray(y, dtype=np.float64) + 1, 0.0) ** 2 - 0.5


def _chisq_w_star(y: np.ndarray) -> np.ndarray:
    return np.maximum(np.asarray(y, dtype=np.float64) + 1, 0.0)


def _chisq_w_star_grad(y: np.ndarray) -> np.ndarray:
    return (np.asarray(y, dtype=np.float64) > -1).astype(np.float64)


def _kl_f_prime(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):  # f'(0) = -inf is the correct limit
        return np.log(np.asarray(x, dtype=np.float64)) + 1


def _kl_exp(y: np.ndarray) -> np.ndarray:
    return np.exp(np.asarray(y, dtype=np.float64) - 1)


DIVERGENCES: dict[str, FDivergence] = {
    "soft_chisq": FDivergence(
        name="soft_chisq",
        f=_soft_chisq_f,
        f_prime=_soft_chisq_f_prime,
        f_prime_inv=_soft_chisq_f_prime_inv,
        f_star_plus=_soft_chisq_f_star_plus,
        # (f')^{-1} is already positive, so the max(0, .) of w* is a no-op.
        w_star=_soft_chisq_f_prime_inv,
        w_star_grad=_soft_chisq_w_star_grad,
    ),
    "chisq": FDivergence(
        name="chisq",
        f=_chisq_f,
        f_prime=_chisq_f_prime,
        f_prime_inv=_chisq_f_prime_inv,
        f_star_plus=_chisq_f_star_plus,
        w_star=_chisq_w_star,
        w_star_grad=_chisq_w_star_grad,
    ),
    "kl": FDivergence(
        name="kl",
        f=_xlogx,
        f_prime=_kl_f_prime,
        f_prime_inv=_kl_exp,
        f_star_plus=_kl_exp,
        w_star=_kl_exp,
        w_star_grad=_kl_exp,
    ),
}


def get_divergence(name: str) -> FDivergence:
    """
    Look up an f-divergence family by name.

    :param name: one of ``"soft_chisq"``, ``"chisq"``, ``"kl"``
    :return: the family
    """
    if name not in DIVERGENCES:
        raise ValueError(f"Unknown f-divergence {name!r}; expected one of {sorted(DIVERGENCES)}")
    return DIVERGENCES[name]


def f_divergence(occupancy: np.ndarray, data_occupancy: np.ndarray, f: str) -> float:
    """
    D_f(d || d_D) = sum_{d_D > 0} d_D f(d / d_D), +inf when d puts mass where d_D has none.

    :param occupancy: d, any shape
    :param data_occupancy: d_D, same shape as ``occupancy``
    :param f: f-divergence name
    :return: the divergence
    """
    divergence = get_divergence(f)
    d = np.asarray(occupancy, dtype=np.float64)
    d_data = np.asarray(data_occupancy, dtype=np.float64)
    if d.shape != d_data.shape:
        raise ValueError(f"Shape mismatch: occupancy {d.shape} vs data_occupancy {d_data.shape}")
    support = d_data > 0
    if np.any(d[~support] > 0):
        return float("inf")
    return float(np.sum(d_data[support] * divergence.f(d[support] / d_data[support])))
