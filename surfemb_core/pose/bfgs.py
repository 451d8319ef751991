"""BFGS with a backtracking line search and a step tolerance, for the pose refinement.

The refinement's objective is a mean over thousands of points of bilinearly interpolated
log-likelihoods: smooth on the scale of a pixel, but with a kink wherever a point crosses a
node of the interpolation grid. SciPy's BFGS asks for the strong Wolfe conditions, and near
the optimum its line search keeps failing on those kinks: it spent two to three evaluations
per iteration, and every polish measured (14 crops, 2026-12-25) ended with "desired error
not necessarily achieved" after its fallback search. Nor has the refinement any use for a
gradient below a tolerance: what matters is that the pose has stopped moving.

This minimiser
- takes the quasi-Newton step and backtracks on the sufficient-decrease (Armijo) condition
  alone: one evaluation per iteration when the full step is accepted, as it mostly is once
  the inverse Hessian has been learnt;
- doubles an accepted full step while the slope along it stays steep (the curvature half of
  the Wolfe conditions fails) and the value keeps falling: a flat direction whose curvature
  is overestimated (the depth of a symmetric can) is walked in a few evaluations;
- updates the inverse Hessian only where the curvature condition ``s . y > 0`` holds;
- on a failed line search forgets the inverse Hessian and tries steepest descent once more;
- never tries a step longer than ``max_step``, nor a point farther than ``max_dist`` from
  the start;
- stops when ``patience`` quasi-Newton steps in a row are shorter than ``xtol`` (the
  refinement sets it from a fraction of a pixel) or a backtracked steepest-descent step is,
  when the gradient's largest component is below ``gtol``, when steepest descent cannot
  decrease the value, or at ``max_iter`` iterations.

Measured against SciPy's BFGS in the refinement (``EstimatorConfig.refine_optimizer``):
``EstimatorConfig`` documents the figures.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

ARMIJO_C1 = 1e-4  # sufficient-decrease constant (Nocedal & Wright's usual value)
WOLFE_C2 = 0.9  # a step is too short while the slope along it is below 0.9 x the initial one
MIN_STEP = 1e-6  # the line search gives up below this fraction of the quasi-Newton step
MAX_BACKTRACKS = 20


@dataclass
class BFGSResult:
    """What :func:`minimize_bfgs` returns (the names of SciPy's ``OptimizeResult``).

    Attributes:
        x: (n,) the parameters it stopped at (never worse than the start).
        fun: the objective there.
        jac: (n,) its gradient there.
        hess_inv: (n, n) the final inverse-Hessian estimate (symmetric positive definite).
        nit: iterations (accepted steps).
        nfev: objective evaluations, the start's included.
        message: why it stopped.
    """

    x: np.ndarray
    fun: float
    jac: np.ndarray
    hess_inv: np.ndarray
    nit: int
    nfev: int
    message: str


def minimize_bfgs(
    fun: Callable[[np.ndarray], tuple[float, np.ndarray]],
    x0: np.ndarray,
    max_iter: int,
    gtol: float,
    xtol: float,
    hess_inv0: np.ndarray | None = None,
    first_step: float = 1.0,
    patience: int = 3,
    expand: int = 4,
    max_step: float = math.inf,
    max_dist: float = math.inf,
) -> BFGSResult:
    """Minimise ``fun`` (value and gradient) from ``x0`` by BFGS.

    Args:
        fun: x (n,) -> (value, gradient (n,)).
        x0: (n,) start.
        max_iter: iteration limit.
        gtol: stop when the gradient's largest absolute component is below this.
        xtol: stop after ``patience`` accepted quasi-Newton steps in a row whose Euclidean
            norm is below this, or after a steepest-descent step the line search shortened
            to below this (0: never).
        hess_inv0: optional (n, n) symmetric positive definite initial inverse Hessian;
            without it the identity, rescaled at the first update by ``s.y / y.y``
            (Nocedal & Wright, eq. 6.20).
        first_step: the length of a steepest-descent trial step (the first one without
            ``hess_inv0``, or after a failed line search); such a step is not held to
            ``xtol``.
        patience: see ``xtol``.
        expand: the most doublings of an accepted full step (0: none).
        max_step: no trial step is longer than this (Euclidean norm): a quasi-Newton step
            is cut to it before the line search, and a doubling that would pass it is not
            tried. The refinement sets it from the object's size: an estimate of the
            inverse Hessian that is huge along some direction (a tiny ``s . y``) must not
            throw the pose off the crop, where every point reads the crop's border and the
            objective is flat.
        max_dist: no trial point lies farther than this from ``x0`` (Euclidean norm): one
            that would counts as a failed trial, and the line search backtracks. The
            refinement is local (the hypotheses are the global search); a pose that walks
            off the crop, where the outline term's distances all read the crop's border and
            its fitted offset absorbs them, must not be followed there.

    Returns:
        :class:`BFGSResult`.
    """
    x0 = np.asarray(x0, dtype=np.float64)
    x = x0.copy()
    n = x.shape[0]
    eye = np.eye(n)
    f, g = fun(x)
    f, g = float(f), np.asarray(g, dtype=np.float64)
    nfev = 1
    H = eye.copy() if hess_inv0 is None else np.array(hess_inv0, dtype=np.float64)
    learnt = hess_inv0 is not None  # False: H is the identity, not yet scaled
    nit = short = 0
    message = "iteration limit reached"
    while nit < max_iter:
        if not np.all(np.isfinite(g)):
            message = "gradient not finite"
            break
        if np.abs(g).max() < gtol:
            message = "gradient below tolerance"
            break
        p = -H @ g
        if not float(g @ p) < 0:  # not a descent direction: steepest descent
            H, learnt = eye.copy(), False
            p = -g
        steepest = not learnt
        if steepest:
            p = p * (first_step / max(float(np.linalg.norm(p)), 1e-300))
        p_norm = float(np.linalg.norm(p))
        if p_norm > max_step:
            p = p * (max_step / p_norm)
            p_norm = max_step
        slope = float(g @ p)
        alpha, accepted = 1.0, False
        for _ in range(MAX_BACKTRACKS):
            x_new = x + alpha * p
            if float(np.linalg.norm(x_new - x0)) > max_dist:
                f_new, g_new = math.inf, g  # beyond the ball: a failed trial, not evaluated
            else:
                f_new, g_new = fun(x_new)
                nfev += 1
            if np.isfinite(f_new) and f_new <= f + ARMIJO_C1 * alpha * slope:
                accepted = True
                break
            # minimiser of the quadratic through f, the slope and f_new, kept in [0.1, 0.5] x
            if np.isfinite(f_new):
                curv = 2.0 * (f_new - f - alpha * slope)
                a_q = -slope * alpha * alpha / curv if curv > 0 else 0.5 * alpha
            else:
                a_q = 0.1 * alpha
            alpha = min(max(a_q, 0.1 * alpha), 0.5 * alpha)
            if alpha < MIN_STEP:
                break
        if not accepted:
            if steepest:
                message = "line search found no decrease"
                break
            # the quasi-Newton direction failed (a stale estimate, for example past a
            # kink): forget it and try steepest descent before giving up
            H, learnt = eye.copy(), False
            continue
        g_new = np.asarray(g_new, dtype=np.float64)
        if alpha == 1.0:
            for _ in range(expand):  # the full step was too short: double it
                if not float(g_new @ p) < WOLFE_C2 * slope or 2.0 * alpha * p_norm > max_step:
                    break
                x2 = x + 2.0 * alpha * p
                if float(np.linalg.norm(x2 - x0)) > max_dist:
                    break
                f2, g2 = fun(x2)
                nfev += 1
                if not (np.isfinite(f2) and f2 < f_new):
                    break
                alpha, x_new, f_new, g_new = 2.0 * alpha, x2, f2, np.asarray(g2, np.float64)
        s = x_new - x
        y = g_new - g
        x, f, g = x_new, float(f_new), g_new
        nit += 1
        sy = float(s @ y)
        if sy > 1e-12 * float(np.linalg.norm(s) * np.linalg.norm(y)):  # curvature condition
            if not learnt:
                H, learnt = (sy / float(y @ y)) * eye, True
            rho = 1.0 / sy
            Hy = H @ y
            H = H - rho * (np.outer(s, Hy) + np.outer(Hy, s))
            H += (rho * rho * float(y @ Hy) + rho) * np.outer(s, s)
        step = float(np.linalg.norm(s))
        if steepest and alpha < 1.0 and step < xtol:
            message = "step below tolerance"  # steepest descent itself barely moves
            break
        if step >= xtol:
            short = 0
        elif not steepest:
            short += 1
        if short >= patience:
            message = "step below tolerance"
            break
    return BFGSResult(x=x, fun=f, jac=g, hess_inv=H, nit=nit, nfev=nfev, message=message)
