import math

import pytest
import torch as th

from sb3_semdice.common.divergences import F_DIVERGENCES, get_f_divergence

NAMES = sorted(F_DIVERGENCES)


@pytest.mark.parametrize("name", NAMES)
def test_f_star_plus_is_the_conjugate_over_nonnegative_x(name):
    divergence = get_f_divergence(name)
    x = th.linspace(0, 20, 200_001, dtype=th.float64)
    y = th.linspace(-4, 3, 57, dtype=th.float64)
    brute_force = (x[None, :] * y[:, None] - divergence.f(x)[None, :]).max(dim=1).values
    th.testing.assert_close(divergence.f_star_plus(y), brute_force, atol=1e-6, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_f_prime_inv_inverts_f_prime(name):
    divergence = get_f_divergence(name)
    x = th.linspace(0.05, 5, 101, dtype=th.float64).requires_grad_(True)
    (f_prime,) = th.autograd.grad(divergence.f(x).sum(), x)
    th.testing.assert_close(divergence.f_prime_inv(f_prime), x.detach(), atol=1e-10, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_maximiser_of_conjugate_is_the_ratio(name):
    # d/dy f*_+(y) = argmax_x (xy - f(x)) = relu(f'^-1(y))
    divergence = get_f_divergence(name)
    y = th.linspace(-3, 3, 61, dtype=th.float64).requires_grad_(True)
    (slope,) = th.autograd.grad(divergence.f_star_plus(y).sum(), y)
    th.testing.assert_close(slope, divergence.ratio(y.detach()), atol=1e-9, rtol=0)


@pytest.mark.parametrize("name", NAMES)
def test_log_relu_f_prime_inv_is_stable(name):
    divergence = get_f_divergence(name)
    y = th.linspace(-1e4, 1e4, 10_001, dtype=th.float64).requires_grad_(True)
    values = divergence.log_relu_f_prime_inv(y)
    (grad,) = th.autograd.grad(values.sum(), y)
    assert th.isfinite(values).all() and th.isfinite(grad).all()
    ratio = divergence.ratio(y.detach())
    # KL's ratio is clamped against float32 overflow at exp(50); its log is not.
    safe = (ratio > 1e-3) & (y.detach() < 50)
    th.testing.assert_close(values[safe].detach(), th.log(ratio[safe]))


@pytest.mark.parametrize("name", NAMES)
def test_huge_arguments_keep_gradients_finite(name):
    divergence = get_f_divergence(name)
    y = th.tensor([-1e3, -50.0, 0.0, 50.0, 80.0], dtype=th.float32, requires_grad=True)
    (grad,) = th.autograd.grad(divergence.f_star_plus(y).clamp(max=1e30).sum(), y)
    assert th.isfinite(grad).all()


def test_f_is_zero_at_one_and_convex():
    x = th.linspace(0, 4, 401, dtype=th.float64)
    for divergence in F_DIVERGENCES.values():
        assert abs(float(divergence.f(th.ones((), dtype=th.float64)))) < 1e-12
        values = divergence.f(x)
        assert (values[:-2] + values[2:] - 2 * values[1:-1] >= -1e-12).all()


def test_unknown_divergence_lists_the_valid_ones():
    with pytest.raises(ValueError, match="soft_chisq"):
        get_f_divergence("hellinger")


def test_kl_conjugate_stays_finite_and_convex_in_float32():
    kl = get_f_divergence("kl")
    y = th.tensor([0.0, 10.0, 51.0, 100.0, 200.0], dtype=th.float32, requires_grad=True)
    values = kl.f_star_plus(y)
    (grad,) = th.autograd.grad(values.sum(), y)
    assert th.isfinite(values).all() and th.isfinite(grad).all()
    # Exact below the clamp, the tangent above it, and the slope is the (clamped) ratio throughout.
    th.testing.assert_close(values[:2], th.exp(y[:2].detach() - 1))
    th.testing.assert_close(grad, kl.ratio(y.detach()))
    assert float(values[4] - values[3]) == pytest.approx(100 * math.exp(50), rel=1e-5)
    assert (th.diff(grad) >= 0).all()
