"""Z-buffers of the hypothesis scoring must survive degenerate poses (no crash, no pixel)."""

import math

import pytest
import torch

from surfemb_core.pose import scoring
from surfemb_core.pose.scoring import (
    ZPoints,
    keys_to_indices,
    zbuffer,
    zbuffer_indices,
    zbuffer_keys,
    zpoints_indices,
)


@pytest.fixture(params=["kernel", "torch"])
def zbuffer_path(request, monkeypatch):
    """Run a test on the compiled z-buffer loop (when Numba is installed) and on torch's."""
    if request.param == "kernel":
        if scoring.zbuffer_indices_kernel is None:
            pytest.skip("numba not installed")
    else:
        monkeypatch.setattr(scoring, "zbuffer_indices_kernel", None)
    return request.param


@pytest.mark.parametrize("fn", [zbuffer, zbuffer_indices])
def test_degenerate_poses_cover_no_pixel(fn, zbuffer_path):
    g = torch.Generator().manual_seed(0)
    points = torch.rand(500, 3, generator=g) * 50 - 25
    K = torch.tensor([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])
    R = torch.eye(3).repeat(4, 1, 1)
    t = torch.tensor([[0.0, 0, 300], [math.nan, 0, 300], [0, 0, 0], [0, 0, math.inf]])
    R[1, 0, 0] = math.nan
    idx = fn(R, t, points, K, 64, 64)
    idx = idx[0] if isinstance(idx, tuple) else idx
    assert idx.shape == (4, 64 * 64)
    assert (idx[0] >= 0).any()          # the valid pose covers pixels
    assert (idx[1] == -1).all()         # NaN pose: nothing
    assert (idx[3] == -1).all()         # infinitely far: nothing
    assert int(idx.max()) < points.shape[0]
    # camera inside the point cloud: only points in front of it are drawn
    inside = idx[2][idx[2] >= 0]
    assert inside.numel() > 0 and bool((points[inside, 2] > 0).all())
    # the valid pose: every pixel a point projects to is covered, by the nearest of them (up to
    # the depth quantisation of zbuffer_indices), and no other pixel is
    x = points @ R[0].T + t[0]
    uv = x @ K.T
    u = torch.round(uv[:, 0] / uv[:, 2]).long()
    v = torch.round(uv[:, 1] / uv[:, 2]).long()
    inside_img = (u >= 0) & (u < 64) & (v >= 0) & (v < 64)
    pix = (v * 64 + u)[inside_img]
    z = x[inside_img, 2]
    expected = torch.full((64 * 64,), math.inf).scatter_reduce(0, pix, z, "amin")
    hit = idx[0] >= 0
    assert torch.equal(hit, torch.isfinite(expected))
    chosen = x[idx[0][hit], 2]
    assert bool((chosen - expected[hit] <= 2 * 25 * math.sqrt(3) / 32766 + 1e-4).all())


def test_compiled_zbuffer_equals_torch_keys():
    """The fused loop gives the torch path's nearest point per pixel (random poses around
    and partly outside a small image, one pose behind the camera plane)."""
    if scoring.zbuffer_indices_kernel is None:
        pytest.skip("numba not installed")
    g = torch.Generator().manual_seed(3)
    points = torch.rand(3000, 3, generator=g) * 60 - 30
    zp = ZPoints.of(points)
    K = torch.tensor([[120.0, 0.5, 23.5], [0, 118.0, 19.5], [0, 0, 1]])
    b = 40
    ang = torch.randn(b, 3, generator=g)
    R = torch.linalg.matrix_exp(torch.cross(torch.eye(3)[None].expand(b, 3, 3),
                                            ang[:, None, :].expand(b, 3, 3), dim=2))  # fmt: skip
    t = torch.cat([torch.randn(b, 2, generator=g) * 40, 150 + torch.rand(b, 1, generator=g) * 300],
                  dim=1)  # fmt: skip
    R[0], t[0] = torch.eye(3), torch.tensor([0.0, 0.0, 10.0])  # camera inside the points
    fast = zpoints_indices(R, t, zp, K, 40, 48)
    ref = keys_to_indices(zbuffer_keys(R, t, zp, K, 40, 48))
    assert fast.dtype == torch.int32 and fast.shape == ref.shape == (b, 40 * 48)
    assert (ref >= 0).sum() > 1000 and (ref[0] >= 0).sum() > 20
    # float rounding of the projection may move a point across a pixel edge: a handful
    assert float((fast != ref).float().mean()) < 1e-3


def test_compiled_corr_scores_equal_torch(monkeypatch):
    """The fused s_C loop equals the torch gathers: random z-buffers with empty pixels, a
    hypothesis that covers nothing, neighbours outside the image (-inf) at the border."""
    from surfemb_core.pose.scoring import corr_scores, neighbour_table

    if scoring.corr_scores_kernel is None:
        pytest.skip("numba not installed")
    g = torch.Generator().manual_seed(2)
    h, w, e, n = 12, 15, 6, 50
    q = torch.randn(h, w, e, generator=g)
    lse = torch.randn(h, w, generator=g) + 5.0
    keys = torch.cat([torch.randn(n, e, generator=g), torch.ones(n, 1)], dim=1)
    nbr = neighbour_table(q, lse, 3)
    idx = torch.randint(-1, n, (7, h * w), generator=g, dtype=torch.int32)
    idx[3] = -1  # covers no pixel
    fast = corr_scores(idx, keys, nbr)
    monkeypatch.setattr(scoring, "corr_scores_kernel", None)
    ref = corr_scores(idx, keys, nbr)
    assert torch.isneginf(fast[3]) and torch.isneginf(ref[3])
    ok = torch.isfinite(ref)
    # every other hypothesis has a finite score: the -inf neighbours beyond the border are
    # pooled away by the maximum (without this, a comparison of no elements would pass)
    assert int(ok.sum()) == 6 and bool(torch.isfinite(fast[ok]).all())
    assert torch.allclose(fast[ok], ref[ok], rtol=1e-5, atol=1e-5)
