"""The refinement's silhouette term: gradient, its two-sidedness, and the contour it picks."""

import numpy as np
import pytest
import torch

from surfemb_core.pose.silhouette import DELTA_PX, SilhouetteTerm, contour_term

F, C, H = 300.0, 31.5, 64  # focal, principal point, crop size (pixels)
K = np.array([[F, 0.0, C], [0.0, F, C], [0.0, 0.0, 1.0]])


def _disk_logits(radius_px: float, scale: float = 6.0) -> np.ndarray:
    """Mask logits of a disk centred on the principal point: +-scale with a 1-pixel ramp."""
    yy, xx = np.mgrid[0:H, 0:H].astype(np.float64)
    r = np.hypot(xx - C, yy - C)
    return np.clip((radius_px - r) * scale, -scale, scale)


def _ring(radius_mm: float, z: float, n: int = 64):
    """Points on a circle of radius ``radius_mm`` at depth z (the rim of a sphere seen
    head-on) and their outward image normals."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    X = np.stack([radius_mm * np.cos(a), radius_mm * np.sin(a), np.full(n, z)], axis=1)
    return X, np.stack([np.cos(a), np.sin(a)], axis=1)


def test_silhouette_gradient_matches_finite_differences():
    rng = np.random.default_rng(0)
    X, n2 = _ring(20.0, 400.0)
    X = X + rng.normal(0, 0.3, size=X.shape)  # off the rim by up to ~1 px
    term = SilhouetteTerm(np.zeros_like(X), n2, _disk_logits(15.0), 1.0, len(X))
    f, gX = term.sums(X, K)
    num = np.zeros_like(X)
    for i in range(len(X)):
        for k in range(3):
            d = np.zeros_like(X)
            d[i, k] = 1e-6
            num[i, k] = (term.sums(X + d, K)[0] - term.sums(X - d, K)[0]) / 2e-6
    np.testing.assert_allclose(gX, num, rtol=1e-4, atol=1e-6)
    assert f < 0


def test_silhouette_term_peaks_at_the_true_contour_from_both_sides():
    """Rim points of a disk of 15 px: the term is highest at the true depth and lower when
    the contour is projected 3 % too small (too far) or 3 % too large (too near)."""
    z = 400.0
    radius_mm = 15.0 * z / F
    X, n2 = _ring(radius_mm, z)
    term = SilhouetteTerm(np.zeros_like(X), n2, _disk_logits(15.0), 1.0, len(X))
    at = {s: term.sums(X * np.array([1.0, 1.0, s]), K)[0] for s in (0.97, 1.0, 1.03)}
    assert at[1.0] > at[0.97] + 1.0 and at[1.0] > at[1.03] + 1.0
    # the samples sit DELTA_PX inside and outside the contour
    assert DELTA_PX == 1.0


def test_contour_term_picks_the_rim_of_a_sphere():
    """Visible points of a sphere and an oblique crease inside its outline: the contour points
    are the ones projecting onto the rim (within 1.5 px of its radius); none of the crease."""
    rng = np.random.default_rng(1)
    v = rng.normal(size=(60_000, 3))
    n = v / np.linalg.norm(v, axis=1, keepdims=True)
    r_mm, z = 30.0, 400.0
    P = r_mm * n + np.array([0.0, 0.0, z])
    vis = (n * P).sum(axis=1) < 0  # facing the camera
    P, n = P[vis], n[vis]
    # a crease inside the outline: oblique points whose image normal points at more surface
    a = np.linspace(0, 2 * np.pi, 300, endpoint=False)
    crease = np.stack([0.5 * r_mm * np.cos(a), 0.5 * r_mm * np.sin(a), np.full(300, z - r_mm)], 1)
    cn = np.stack([np.cos(a), np.sin(a), np.full(300, -0.2)], axis=1)
    cn /= np.linalg.norm(cn, axis=1, keepdims=True)
    P, n = np.concatenate([P, crease]), np.concatenate([n, cn])
    rim_px = F * r_mm / np.sqrt(z**2 - r_mm**2)  # the projected outline of the sphere
    logits = torch.from_numpy(_disk_logits(rim_px))
    term = contour_term(torch.from_numpy(P), torch.from_numpy(n), torch.zeros(3), K, logits,
                        1.0, len(P))  # fmt: skip
    assert term is not None and term.n > 100
    X = term.y
    px = F * X[:, 0] / X[:, 2] + C
    py = F * X[:, 1] / X[:, 2] + C
    r = np.hypot(px - C, py - C)
    assert np.all(np.abs(r - rim_px) < 1.5), (r.min(), r.max(), rim_px)
    # outward normals: along the radius
    radial = np.stack([px - C, py - C], axis=1) / r[:, None]
    assert np.all((term.normal2d * radial).sum(axis=1) > 0.9)


def _random_problem():
    """A small refinement problem with a random image and keys (float64)."""
    from surfemb_core.pose.refine import RefineProblem

    g = torch.Generator().manual_seed(0)
    e = 4
    return RefineProblem(
        y=torch.randn(50, 3, generator=g, dtype=torch.float64) * 10,
        centroid=torch.tensor([0.0, 0.0, 400.0], dtype=torch.float64),
        keys=torch.randn(50, e + 1, generator=g, dtype=torch.float64),
        image=torch.randn(H * H, 4, e + 1, generator=g, dtype=torch.float64), K=K, h=H, w=H,
        scale=30.0, outlier=0.1, n_keys=3,
    )  # fmt: skip


THETA = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 3.0])


def _assert_gradient_matches_central_differences(objective, theta=THETA) -> None:
    _, grad = objective(theta)
    num = np.zeros(6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        num[k] = (objective(theta + d)[0] - objective(theta - d)[0]) / 2e-6
    np.testing.assert_allclose(grad, num, rtol=1e-4, atol=1e-7)


def test_refinement_objective_with_silhouette_matches_finite_differences():
    """The refinement's objective plus the silhouette term (``refine._with_silhouette``): its
    gradient in the six pose parameters against central differences."""
    from surfemb_core.pose.refine import _with_silhouette

    prob = _random_problem()
    X, n2 = _ring(15.0 * 400.0 / F, 400.0, n=40)
    term = SilhouetteTerm(X - np.array([0.0, 0.0, 400.0]), n2, _disk_logits(15.0), 2.0, 50)
    objective = _with_silhouette(prob, term)
    # the term (<= 0) is subtracted from a log-likelihood
    assert objective(THETA)[0] > prob.objective(THETA)[0]
    _assert_gradient_matches_central_differences(objective)


def test_refinement_objective_with_both_mask_terms_matches_finite_differences():
    """``refine._with_silhouette`` with the silhouette and the outline term together: each
    term adds its own part (the objective is the sum of the three), and the gradient matches
    central differences."""
    from surfemb_core.pose.outline import OutlineTerm, outline_distance
    from surfemb_core.pose.refine import _with_silhouette

    prob = _random_problem()
    X, n2 = _ring(15.0 * 400.0 / F, 400.0, n=40)
    y = X - np.array([0.0, 0.0, 400.0])
    sil = SilhouetteTerm(y, n2, _disk_logits(15.0), 2.0, 50)
    mask13 = np.where(_disk_logits(13.0) > 0, 6.0, -6.0)  # the ring lies 2 px outside it
    # trusting the mask (a free offset would absorb a ring uniformly 2 px out)
    out = OutlineTerm(y, outline_distance(mask13), 3.0, 40, free_offset=False)
    both = _with_silhouette(prob, [sil, out])
    f0 = prob.objective(THETA)[0]
    f_sil = _with_silhouette(prob, sil)(THETA)[0]
    f_out = _with_silhouette(prob, out)(THETA)[0]
    assert f_out > f0  # beyond the outline term's dead zone: it costs
    assert both(THETA)[0] == pytest.approx(f0 + (f_sil - f0) + (f_out - f0))
    _assert_gradient_matches_central_differences(both)


def test_contour_points_over_untrusted_correspondences_are_left_out():
    """``refine._trusted``: a contour point counts only where its correspondence at the start
    is no worse than a tenth of a uniform guess. Left of the principal point the queries give
    the keys exactly the uniform likelihood, right of it 20 nats less (an occluder's or
    confident noise's); the term keeps exactly the left half of a ring."""
    from surfemb_core.pose.refine import RefineProblem, _trusted

    e, n_keys, n = 4, 1000, 64
    X, n2 = _ring(15.0 * 400.0 / F, 400.0, n=n)
    centroid = np.array([0.0, 0.0, 400.0])
    keys = torch.zeros(n, e, dtype=torch.float64)
    keys[:, 0] = 1.0
    # [q, -lse] per pixel: q = 0, so that q.k - lse = -lse
    field = torch.zeros(H, H, e + 1, dtype=torch.float64)
    field[:, :, e] = -np.log(n_keys)
    field[:, 32:, e] -= 20.0
    blocks = torch.stack([field.reshape(-1, e + 1)] * 4, dim=1)  # constant 2 x 2 blocks
    prob = RefineProblem(
        y=torch.zeros(3, 3, dtype=torch.float64), centroid=torch.from_numpy(centroid),
        keys=torch.ones(3, e + 1, dtype=torch.float64), image=blocks, K=K, h=H, w=H,
        scale=30.0, outlier=0.1, n_keys=n_keys,
    )  # fmt: skip
    term = SilhouetteTerm(X - centroid, n2, _disk_logits(15.0), 1.0, n, index=np.arange(n))
    kept = _trusted(term, prob, keys)
    assert kept is not None
    left = np.flatnonzero(n2[:, 0] < -0.2)
    right = np.flatnonzero(n2[:, 0] > 0.2)
    assert set(left) <= set(kept.index.tolist())
    assert not set(right) & set(kept.index.tolist())
    np.testing.assert_array_equal(kept.y, term.y[kept.index])
    np.testing.assert_array_equal(kept.normal2d, term.normal2d[kept.index])
    assert kept.n_points == n
