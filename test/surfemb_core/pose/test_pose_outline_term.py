"""The refinement's outline term: its distance field, cost, gradient, the outline points it picks,
and its pull on a pose whose correspondences say nothing about depth."""

import numpy as np
import pytest
import torch

from surfemb_core.pose.outline import (
    FREE_DEAD_ZONE_PX,
    INSIDE_PX,
    OUTSIDE_PX,
    OutlineTerm,
    best_offset,
    outline_cost,
    outline_distance,
    outline_term,
)

F, C, H = 300.0, 31.5, 64  # focal, principal point, crop size (pixels)
K = np.array([[F, 0.0, C], [0.0, F, C], [0.0, 0.0, 1.0]])


def _disk_logits(radius_px: float, h: int = H, c: float = C) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:h].astype(np.float64)
    return np.where(np.hypot(xx - c, yy - c) <= radius_px, 6.0, -6.0)


def test_outline_distance_matches_brute_force():
    """Every pixel: the distance to the nearest pixel centre of the other class, minus half a
    pixel, positive inside the mask."""
    rng = np.random.default_rng(0)
    m = rng.random((9, 11)) < 0.4
    d = outline_distance(np.where(m, 1.0, -1.0))
    ys, xs = np.mgrid[0:9, 0:11]
    for y in range(9):
        for x in range(11):
            other = m != m[y, x]
            r = np.hypot(ys[other] - y, xs[other] - x).min() - 0.5
            assert d[y, x] == pytest.approx(r if m[y, x] else -r)


def test_outline_cost_is_zero_in_the_dead_zone_and_grows_on_both_sides():
    x = np.array([-OUTSIDE_PX, 0.0, INSIDE_PX, INSIDE_PX + 1, INSIDE_PX + 2, -OUTSIDE_PX - 1])
    cost, dcost = outline_cost(x)
    np.testing.assert_array_equal(cost[:3], 0.0)
    assert 0 < cost[3] < cost[4] and dcost[3] > 0 and dcost[4] > 0  # inside: pull outwards
    assert cost[5] == pytest.approx(cost[3]) and dcost[5] == pytest.approx(-dcost[3])
    # it saturates: far off, the pull fades
    far = outline_cost(np.array([INSIDE_PX + 3.0, INSIDE_PX + 30.0]))[1]
    assert far[1] < 1e-6 * far[0]


def test_best_offset_minimises_the_cost_against_a_fine_grid():
    """Brute force: no offset on a 0.001 px grid over +-15 px costs less; a uniform shift of
    the distances shifts the offset by as much."""
    rng = np.random.default_rng(4)
    grid = np.linspace(-15.0, 15.0, 30_001)
    for _ in range(40):
        x = np.concatenate([
            rng.normal(rng.uniform(-3, 3), rng.uniform(0.2, 2.0), rng.integers(5, 300)),
            rng.normal(8.0, 2.0, rng.integers(0, 40)),  # a part of the outline far off
        ])  # fmt: skip
        d = best_offset(x)
        hw = FREE_DEAD_ZONE_PX
        best = outline_cost(x[:, None] - grid[None, :], hw, hw)[0].sum(axis=0).min()
        assert outline_cost(x - d, hw, hw)[0].sum() <= best + 1e-9
    x = rng.normal(0.0, 0.5, 200)
    assert best_offset(x + 2.0) == pytest.approx(best_offset(x) + 2.0, abs=1e-9)
    assert best_offset(np.zeros(0)) == 0.0


def test_the_compiled_kernels_match_the_numpy_references():
    """``best_offset`` and ``OutlineTerm.sums`` (with and without the free offset, points
    inside, outside and beyond the crop, whose clamped coordinate has no derivative)."""
    from surfemb_core.pose import kernels

    if kernels.best_offset_kernel is None:
        pytest.skip("no Numba: the NumPy references run")
    rng = np.random.default_rng(5)
    for n in (1, 2, 7, 300):
        x = np.concatenate([rng.normal(rng.uniform(-3, 3), 1.0, n), rng.normal(9.0, 2.0, n // 8)])
        assert best_offset(x) == pytest.approx(best_offset(x, use_kernel=False), abs=1e-9)
    field = outline_distance(_disk_logits(15.0))
    a = rng.uniform(0, 2 * np.pi, 200)
    r = 15.0 * 400.0 / F * rng.uniform(0.5, 3.0, 200)  # some beyond the 64 px crop
    X = np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(380.0, 420.0, 200)], axis=1)
    for free in (False, True):
        term = OutlineTerm(np.zeros_like(X), field, 1.0, len(X), free_offset=free)
        f, gX = term.sums(X, K)
        f_ref, gX_ref = term.sums(X, K, use_kernel=False)
        assert f == pytest.approx(f_ref, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(gX, gX_ref, rtol=1e-9, atol=1e-12)
        assert np.any(gX_ref != 0.0) and np.any(np.all(gX_ref == 0.0, axis=1))


@pytest.mark.parametrize("free_offset", [False, True])
def test_outline_gradient_matches_finite_differences(free_offset):
    """With the free offset the cost is a minimum over the offset, and its gradient is taken
    at the fixed minimiser (the envelope theorem): the finite differences re-minimise."""
    rng = np.random.default_rng(1)
    a = np.linspace(0, 2 * np.pi, 40, endpoint=False)
    r = 15.0 * 400.0 / F * rng.uniform(0.7, 1.2, size=40)  # 2-5 px inside to 3 px outside
    X = np.stack([r * np.cos(a), r * np.sin(a), np.full(40, 400.0)], axis=1)
    term = OutlineTerm(np.zeros_like(X), outline_distance(_disk_logits(15.0)), 1.0, len(X),
                       free_offset=free_offset)  # fmt: skip
    f, gX = term.sums(X, K)
    assert f < 0
    num = np.zeros_like(X)
    for i in range(len(X)):
        for k in range(3):
            d = np.zeros_like(X)
            d[i, k] = 1e-6
            num[i, k] = (term.sums(X + d, K)[0] - term.sums(X - d, K)[0]) / 2e-6
    np.testing.assert_allclose(gX, num, rtol=1e-4, atol=1e-6)


def _sphere(r_mm: float, z: float, n: int = 60_000, seed: int = 2):
    """Samples of a sphere at depth z, its front-facing half, and the projected rim (px)."""
    v = np.random.default_rng(seed).normal(size=(n, 3))
    nrm = v / np.linalg.norm(v, axis=1, keepdims=True)
    P = r_mm * nrm + np.array([0.0, 0.0, z])
    front = (nrm * P).sum(axis=1) < 0
    return P, nrm, front, F * r_mm / np.sqrt(z**2 - r_mm**2)


def test_outline_term_picks_one_point_per_rim_pixel():
    P, _, front, rim_px = _sphere(30.0, 400.0)
    field = outline_distance(_disk_logits(rim_px))
    term = outline_term(torch.from_numpy(P[front]), torch.zeros(3), K, field, 1.0)
    assert term is not None and term.n > 50
    px = F * term.y[:, 0] / term.y[:, 2] + C
    py = F * term.y[:, 1] / term.y[:, 2] + C
    r = np.hypot(px - C, py - C)
    assert np.all(np.abs(r - rim_px) < 1.5), (r.min(), r.max(), rim_px)
    pix = np.round(py).astype(int) * H + np.round(px).astype(int)
    assert len(np.unique(pix)) == term.n  # one point per outline pixel
    # at the true pose the outline lies in the dead zone of the term that trusts the mask: 0;
    # with the free offset the points' spread about it costs little (0.01 px^2 per point)
    trusting = OutlineTerm(term.y, term.field, 1.0, term.n_points, free_offset=False)
    assert trusting.sums(term.y, K)[0] == 0.0
    assert -0.05 * term.n < term.sums(term.y, K)[0] <= 0.0
    # points outside the camera image (valid False) are left out
    valid = torch.ones(H, H, dtype=torch.bool)
    valid[:, 32:] = False
    half = outline_term(torch.from_numpy(P[front]), torch.zeros(3), K, field, 1.0, valid)
    assert half is not None and np.all(F * half.y[:, 0] / half.y[:, 2] + C < 32)


@pytest.mark.parametrize("scale", [1.12, 0.9])
def test_outline_term_pulls_the_depth_back_when_the_correspondences_cannot(scale):
    """A sphere whose keys are all equal: every pose scores the same likelihood, so without the
    term the refinement stays where it starts, 12 % too far or 10 % too near. With the term
    trusting the mask it moves the outline back into its dead zone, which bounds the remaining
    depth error (a pixel of outline motion is ``z / rim_px`` of depth). With the free mask
    offset it cannot: a circle scaled is a circle offset (the limit of that default)."""
    from surfemb_core.pose.refine import refine_pose

    z, r_mm, h, c = 400.0, 30.0, 96, 47.5
    Kc = np.array([[F, 0.0, c], [0.0, F, c], [0.0, 0.0, 1.0]])
    v = np.random.default_rng(3).normal(size=(40_000, 3))
    nrm = v / np.linalg.norm(v, axis=1, keepdims=True)
    pts = torch.from_numpy(r_mm * nrm).float()  # object frame: centred on the origin
    nrm_t = torch.from_numpy(nrm).float()
    keys = torch.zeros(len(pts), 4)
    keys[:, 0] = 1.0
    queries = torch.zeros(h, h, 4)
    rim_px = F * r_mm / np.sqrt(z**2 - r_mm**2)
    logits = torch.from_numpy(_disk_logits(rim_px, h, c)).float()
    t0 = np.array([0.0, 0.0, z * scale])

    def refine(weight, free=False):
        out = refine_pose(
            np.eye(3), t0.copy(), queries, pts, nrm_t, keys, Kc, 2 * r_mm, 100, 1024, 2,
            5_000, 1e-6, 64, 1024, mask_logits=logits, outline=weight, outline_free_offset=free,
        )  # fmt: skip
        return out[1][2]

    assert refine(0.0) == pytest.approx(z * scale)
    assert refine(1.0, free=True) == pytest.approx(z * scale, rel=1e-2)
    z1 = refine(1.0)
    px_per_depth = rim_px / z  # outline motion (px) per mm of depth, about
    err_px = (z1 - z) * px_per_depth  # > 0: too far, the outline inside the mask's
    assert -OUTSIDE_PX - 0.6 < err_px < INSIDE_PX + 0.6, (z1, err_px)
    assert abs(z1 - z) < 0.3 * abs(z * scale - z)


@pytest.mark.parametrize("offset_px", [2.0, -2.0])
def test_the_free_offset_ignores_a_mask_uniformly_too_loose_or_too_tight(offset_px):
    """An elongated ellipsoid whose keys are all equal, its mask dilated or eroded by 2 px.
    Trusting the mask, the term drags the pose more than 10 % nearer (dilated) or farther
    from the truth; with the free offset it stays at the truth, and still pulls a start 5 px
    to the side back onto the mask (a shift is not a uniform offset)."""
    from surfemb_core.pose.refine import refine_pose

    z, axes, h = 400.0, np.array([60.0, 12.0, 12.0]), 128
    c = (h - 1) / 2
    Kc = np.array([[F, 0.0, c], [0.0, F, c], [0.0, 0.0, 1.0]])
    v = np.random.default_rng(3).normal(size=(60_000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    nrm = v / axes
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = torch.from_numpy(v * axes).float()
    keys = torch.zeros(len(pts), 4)
    keys[:, 0] = 1.0
    # the silhouette of the ellipsoid on the optical axis: an ellipse, semi-axes in pixels
    sx, sy = F * axes[:2] / np.sqrt(z**2 - axes[2] ** 2)
    yy, xx = np.mgrid[0:h, 0:h].astype(np.float64)
    exact = np.where(((xx - c) / sx) ** 2 + ((yy - c) / sy) ** 2 <= 1.0, 6.0, -6.0)
    logits = torch.from_numpy(
        np.where(outline_distance(exact) > -offset_px, 6.0, -6.0)
    ).float()  # fmt: skip

    def refine(t0, free):
        _, t, _, _ = refine_pose(
            np.eye(3), np.asarray(t0, dtype=np.float64), torch.zeros(h, h, 4), pts,
            torch.from_numpy(nrm).float(), keys, Kc, 120.0, 100, 1024, 2, 5_000, 1e-6, 64,
            1024, mask_logits=logits, outline=1.0, outline_free_offset=free,
        )  # fmt: skip
        return F * t[0] / t[2], F * t[1] / t[2], t[2] / z  # image offset (px), depth ratio

    trusted = refine([0.0, 0.0, z], False)
    assert abs(trusted[2] - 1.0) > 0.1 and np.sign(1.0 - trusted[2]) == np.sign(offset_px)
    for t0 in ([0.0, 0.0, z], [5.0 * z / F, -3.0 * z / F, z]):
        px, py, depth = refine(t0, True)
        assert abs(px) < 0.6 and abs(py) < 0.6 and abs(depth - 1.0) < 0.03, (t0, px, py, depth)


def test_a_mask_without_outline_gives_a_flat_term():
    """All object or all background: a finite field, a constant cost and a zero gradient (not
    NaN), so a crop filled by the object cannot break BFGS."""
    X = np.array([[0.0, 0.0, 400.0], [5.0, -3.0, 410.0]])
    for logits in (np.full((H, H), 6.0), np.full((H, H), -6.0)):
        field = outline_distance(logits)
        assert np.all(np.isfinite(field))
        f, gX = OutlineTerm(np.zeros_like(X), field, 1.0, 2).sums(X, K)
        assert np.isfinite(f)
        np.testing.assert_array_equal(gX, 0.0)
