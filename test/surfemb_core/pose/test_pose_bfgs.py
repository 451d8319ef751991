"""The refinement's BFGS (``surfemb_core.pose.bfgs``) on problems whose minimum is known."""

from __future__ import annotations

import numpy as np
import pytest

from surfemb_core.pose.bfgs import minimize_bfgs


def _quadratic(A: np.ndarray, b: np.ndarray):
    """0.5 x'Ax - b'x, its gradient, and a call counter."""
    calls = []

    def fun(x):
        calls.append(x.copy())
        return 0.5 * x @ A @ x - b @ x, A @ x - b

    return fun, calls


def _spd(n: int, cond: float, rng) -> np.ndarray:
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    return Q @ np.diag(np.geomspace(1.0, cond, n)) @ Q.T


@pytest.mark.parametrize("seed", range(5))
def test_reaches_the_minimum_of_an_ill_conditioned_quadratic(seed):
    rng = np.random.default_rng(seed)
    A = _spd(6, 1e3, rng)
    b = rng.normal(size=6)
    fun, _ = _quadratic(A, b)
    res = minimize_bfgs(fun, np.zeros(6), max_iter=200, gtol=1e-8, xtol=0.0)
    x_star = np.linalg.solve(A, b)
    assert np.allclose(res.x, x_star, atol=1e-6 * np.abs(x_star).max())
    # float64 resolves the value to ~1e-16: the line search may give up just before gtol
    assert res.message in ("gradient below tolerance", "line search found no decrease")
    # BFGS learns the curvature: a quadratic in 6 dimensions takes a few dozen steps, not
    # the hundreds steepest descent would need at condition 1e3
    assert res.nit < 60
    # the inverse-Hessian estimate is symmetric positive definite and carries the curvature
    # over: from another start it saves most of the iterations
    H = res.hess_inv
    assert np.allclose(H, H.T) and np.linalg.eigvalsh(H).min() > 0
    x1 = rng.normal(size=6)
    cold = minimize_bfgs(fun, x1, max_iter=200, gtol=1e-8, xtol=0.0)
    warm = minimize_bfgs(fun, x1, max_iter=200, gtol=1e-8, xtol=0.0, hess_inv0=H)
    assert warm.nit < 0.6 * cold.nit


def test_rosenbrock():
    def fun(x):
        a, b = x
        f = (1 - a) ** 2 + 100 * (b - a * a) ** 2
        g = np.array([-2 * (1 - a) - 400 * a * (b - a * a), 200 * (b - a * a)])
        return f, g

    res = minimize_bfgs(fun, np.array([-1.2, 1.0]), max_iter=500, gtol=1e-8, xtol=0.0)
    assert np.allclose(res.x, [1.0, 1.0], atol=1e-5)
    assert res.nfev < 2 * res.nit + 20  # most steps accepted at the first trial


def test_the_exact_inverse_hessian_takes_one_newton_step():
    rng = np.random.default_rng(7)
    A = _spd(6, 50.0, rng)
    b = rng.normal(size=6)
    fun, calls = _quadratic(A, b)
    res = minimize_bfgs(
        fun, np.zeros(6), max_iter=50, gtol=1e-9, xtol=0.0, hess_inv0=np.linalg.inv(A)
    )
    assert np.allclose(calls[1], np.linalg.solve(A, b), atol=1e-9)  # the first trial point
    assert res.nit == 1 and res.nfev == 2


def test_never_returns_a_worse_value_and_stops_on_a_kinked_function():
    """Piecewise-linear bumps on a bowl, like a bilinearly interpolated objective: the
    minimiser ends below the start, near the bowl's minimum, by its step tolerance or its
    line search, well before its iteration limit."""
    rng = np.random.default_rng(3)
    c = rng.normal(size=6)
    grid = 0.05

    def fun(x):
        r = x - c
        # bumps: a triangle wave of period `grid` along every axis, 0.2 x its slope
        ph = np.mod(x / grid, 1.0)
        tri = grid * np.minimum(ph, 1 - ph)
        dtri = np.where(ph < 0.5, 1.0, -1.0)
        return 0.5 * r @ r + 0.2 * tri.sum(), r + 0.2 * dtri

    x0 = np.zeros(6)
    f0, _ = fun(x0)
    res = minimize_bfgs(fun, x0, max_iter=500, gtol=1e-12, xtol=1e-4)
    assert res.fun < f0
    # a local minimum: within the reach of the bumps' slope (0.2) of the bowl's minimum
    assert np.abs(res.x - c).max() < 0.2 + grid
    assert res.nit < 500
    assert res.message in ("step below tolerance", "line search found no decrease")


def test_stops_at_float_precision_when_given_a_step_tolerance():
    """A gradient tolerance below what float64 can reach: without a step tolerance the
    minimiser runs to its limit, with one it stops soon after reaching the minimum."""
    rng = np.random.default_rng(0)
    A = _spd(6, 1e3, rng)
    b = rng.normal(size=6)
    fun, _ = _quadratic(A, b)
    res = minimize_bfgs(fun, np.zeros(6), max_iter=500, gtol=1e-14, xtol=1e-6)
    assert np.allclose(res.x, np.linalg.solve(A, b), atol=1e-5)
    assert res.nit < 100 and res.nfev < 300
    assert res.message in ("step below tolerance", "line search found no decrease")


def test_a_stale_inverse_hessian_is_replaced_by_steepest_descent():
    """An initial inverse Hessian pointing uphill along the gradient's direction: the
    minimiser must not stop at the start."""
    A = np.diag([1.0, 2.0, 3.0])
    b = np.array([1.0, -1.0, 2.0])
    fun, _ = _quadratic(A, b)
    # positive definite, but 1e4 x too long along e0: every trial along its direction
    # overshoots until the line search gives up
    H0 = np.diag([1e8, 1e-8, 1e-8])
    res = minimize_bfgs(fun, np.zeros(3), max_iter=200, gtol=1e-8, xtol=0.0, hess_inv0=H0)
    assert np.allclose(res.x, np.linalg.solve(A, b), atol=1e-6)


def test_a_flat_direction_with_overestimated_curvature_is_still_followed():
    """Curvature 1e-3 along e1, 1 along e0, and an initial inverse Hessian of the identity
    (1000 x too short along e1): the expanding line search and the updates walk the flat
    direction to the minimum; a step tolerance that stopped at the first short steps would
    leave it 10 units away."""
    A = np.diag([1.0, 1e-3])
    x_star = np.array([0.0, 10.0])
    fun, _ = _quadratic(A, A @ x_star)
    res = minimize_bfgs(fun, np.zeros(2), max_iter=200, gtol=1e-12, xtol=1e-6, hess_inv0=np.eye(2))
    assert np.abs(res.x - x_star).max() < 1e-3


def test_step_tolerance_stops_early_and_the_first_step_length_is_kept():
    A = np.eye(3)
    b = np.array([100.0, 0.0, 0.0])
    fun, calls = _quadratic(A, b)
    res = minimize_bfgs(fun, np.zeros(3), max_iter=100, gtol=1e-12, xtol=1e-3, first_step=0.5)
    assert np.isclose(np.linalg.norm(calls[1]), 0.5)  # steepest descent, 0.5 long
    assert np.allclose(res.x, b, atol=1e-2)
    assert res.message in ("step below tolerance", "gradient below tolerance")


def test_a_step_too_short_on_a_constant_slope_is_doubled():
    """A Huber ramp, slope -1 up to x = 99, with the identity as inverse Hessian: the
    gradient does not change between steps, so no update can learn a longer step (s.y = 0);
    doubling the accepted step (while the slope stays steep) crosses 100 units in a handful
    of iterations, where unit steps would still be at x = 30 after 30."""

    def fun(x):
        r = x[0] - 100.0
        if abs(r) <= 1.0:
            return 0.5 * r * r, np.array([r])
        return abs(r) - 0.5, np.array([np.sign(r)])

    res = minimize_bfgs(
        fun, np.zeros(1), max_iter=30, gtol=1e-9, xtol=0.0, hess_inv0=np.eye(1), expand=4
    )
    assert abs(res.x[0] - 100.0) < 1.0
    assert res.nit < 15


def test_max_step_keeps_a_huge_inverse_hessian_from_jumping_to_a_far_plateau():
    """A bowl at x = 1 inside |x| < 10 and a lower plateau beyond (as a pose thrown off the
    crop, where every point reads the border): an inverse Hessian 1e6 too large jumps onto
    the plateau unless the step is capped."""

    def fun(x):
        if np.abs(x).max() >= 10.0:
            return -100.0, np.zeros_like(x)
        return 0.5 * float((x - 1.0) @ (x - 1.0)), x - 1.0

    H0 = 1e6 * np.eye(2)
    wild = minimize_bfgs(fun, np.zeros(2), max_iter=50, gtol=1e-9, xtol=0.0, hess_inv0=H0)
    assert np.abs(wild.x).max() >= 10.0  # the premise: uncapped, it lands on the plateau
    res = minimize_bfgs(
        fun, np.zeros(2), max_iter=50, gtol=1e-9, xtol=0.0, hess_inv0=H0, max_step=0.5
    )
    assert np.allclose(res.x, 1.0, atol=1e-6)


def test_max_dist_keeps_every_trial_point_near_the_start():
    """The same plateau with uncapped steps: a ball of radius 5 round the start keeps every
    evaluated point inside it, and the minimiser still finds the bowl's minimum."""
    seen = []

    def fun(x):
        seen.append(x.copy())
        if np.abs(x).max() >= 10.0:
            return -100.0, np.zeros_like(x)
        return 0.5 * float((x - 1.0) @ (x - 1.0)), x - 1.0

    res = minimize_bfgs(
        fun, np.zeros(2), max_iter=50, gtol=1e-9, xtol=0.0, hess_inv0=1e6 * np.eye(2), max_dist=5.0
    )
    assert max(np.linalg.norm(x) for x in seen) <= 5.0
    assert np.allclose(res.x, 1.0, atol=1e-6)
