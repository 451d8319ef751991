"""The refinement's SO(3) helpers (``refine.rodrigues``, ``refine.left_jacobian``)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from surfemb_core.pose.refine import left_jacobian, rodrigues


def _skew(v):
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


@pytest.mark.parametrize("scale", [0.0, 1e-9, 1e-7, 1e-3, 0.5, 2.0, 3.1])
def test_rodrigues_is_the_exponential_map(scale):
    rng = np.random.default_rng(int(scale * 1000))
    for _ in range(5):
        w = rng.normal(size=3)
        w = scale * w / np.linalg.norm(w)
        R = rodrigues(w)
        np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-12)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("scale", [0.0, 1e-7, 1e-3, 0.5, 2.0])
def test_left_jacobian_is_the_derivative_of_the_exponential(scale):
    """d(exp(w) y)/dw = -[exp(w) y]_x J_l(w), against central differences."""
    rng = np.random.default_rng(3)
    w = rng.normal(size=3)
    w = scale * w / max(np.linalg.norm(w), 1e-300)
    y = rng.normal(size=3)
    J = left_jacobian(w)
    analytic = -_skew(rodrigues(w) @ y) @ J
    h = 1e-6
    numeric = np.stack(
        [(rodrigues(w + h * e) @ y - rodrigues(w - h * e) @ y) / (2 * h) for e in np.eye(3)],
        axis=1,
    )
    np.testing.assert_allclose(analytic, numeric, atol=1e-8)
