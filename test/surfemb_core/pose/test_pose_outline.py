"""The refinement image's half-pixel outline (``refine.half_pixel_field``): the nodes against
a direct construction, and the depth bias it removes, from the true pose."""

import numpy as np
import pytest
import torch

from surfemb_core.pose.refine import half_pixel_field, image_scale, refinement_image


def _reference(field: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Node (a, b) at pixel (a / 2, b / 2): the mean of the pixels it lies between, of the
    object pixels alone where those are mixed."""
    h, w, c = field.shape
    out = np.zeros((2 * h - 1, 2 * w - 1, c))
    for a in range(2 * h - 1):
        for b in range(2 * w - 1):
            ys = {a // 2, (a + 1) // 2}
            xs = {b // 2, (b + 1) // 2}
            px = [(y, x) for y in ys for x in xs]
            obj = [p for p in px if mask[p]]
            use = obj if 0 < len(obj) < len(px) else px
            out[a, b] = np.mean([field[p] for p in use], axis=0)
    return out


def test_half_pixel_field_matches_a_direct_construction():
    rng = np.random.default_rng(0)
    field = rng.normal(size=(7, 9, 3))
    mask = np.zeros((7, 9), dtype=bool)
    mask[2:6, 1:5] = True
    mask[3, 6] = True  # a lone object pixel
    got = half_pixel_field(torch.from_numpy(field), torch.from_numpy(mask)).numpy()
    np.testing.assert_allclose(got, _reference(field, mask), atol=1e-12)
    # the pixel centres keep their values; away from the outline it is the bilinear field
    np.testing.assert_array_equal(got[0::2, 0::2], field)
    plain = half_pixel_field(torch.from_numpy(field), torch.ones(7, 9, dtype=torch.bool))
    np.testing.assert_allclose(got[:3, 12:], plain.numpy()[:3, 12:])


def test_outline_moves_half_a_pixel_out():
    """1-D profile across an outline (object pixels 0..3, background 4..): sampled bilinearly,
    the plain field starts to fall at the last object pixel, the half-pixel one at 3.5."""
    v = np.array([5.0, 5.0, 5.0, 5.0, -5.0, -5.0])[None, :, None]
    mask = v[..., 0] > 0
    f = half_pixel_field(torch.from_numpy(v), torch.from_numpy(mask)).numpy()[0, :, 0]
    x = np.array([3.0, 3.25, 3.5, 3.75, 4.0])
    half = np.interp(2 * x, np.arange(f.size), f)
    plain = np.interp(x, np.arange(v.shape[1]), v[0, :, 0])
    np.testing.assert_allclose(half, [5.0, 5.0, 5.0, 0.0, -5.0])
    np.testing.assert_allclose(plain, [5.0, 2.5, 0.0, -2.5, -5.0])


def test_image_scale_is_read_from_the_node_count():
    q = torch.randn(6, 8, 4)
    keys = torch.nn.functional.normalize(torch.randn(50, 4), dim=1)
    args = (q, keys, (0, 0, 7, 5), 50, 2, 64, 4096)
    assert image_scale(refinement_image(*args), 6, 8) == 1
    mask = torch.zeros(6, 8, dtype=torch.bool)
    mask[1:5, 2:6] = True
    assert image_scale(refinement_image(*args, outline_mask=mask), 6, 8) == 2
    with pytest.raises(ValueError, match="does not fit"):
        image_scale(torch.zeros(10, 4, 5), 6, 8)


def test_blocks_hold_each_node_and_its_right_and_lower_neighbours():
    """``refine._blocks`` against a pad-and-stack construction (the last row and column
    replicated), bit for bit."""
    from surfemb_core.pose.refine import _blocks

    img = torch.randn(5, 7, 3)
    x = torch.nn.functional.pad(img.permute(2, 0, 1), (0, 1, 0, 1), mode="replicate")
    x = x.permute(1, 2, 0)
    ref = torch.stack([x[:-1, :-1], x[:-1, 1:], x[1:, :-1], x[1:, 1:]], dim=2).reshape(35, 4, 3)
    assert torch.equal(_blocks(img), ref)


@pytest.mark.parametrize("outline", [False, True])
def test_refinement_on_a_window_equals_the_whole_crop(outline):
    """The estimator builds the refinement image for the mask's box only (``image_box``): the
    same denominators and nodes there, so the objective and the refined pose are the whole
    crop's, for points that stay inside the window."""
    from surfemb_core.pose.refine import refine_pose

    g = torch.Generator().manual_seed(4)
    h, w, e = 22, 26, 4
    q = 3.0 * torch.randn(h, w, e, generator=g)
    keys = torch.nn.functional.normalize(torch.randn(400, e, generator=g), dim=1)
    u = torch.rand(400, 2, generator=g, dtype=torch.float64) * 24 - 12  # a 24 mm patch
    points = torch.cat([u, torch.zeros(400, 1, dtype=torch.float64)], dim=1).float()
    normals = torch.tensor([[0.0, 0.0, -1.0]]).expand(400, 3).contiguous()
    K = np.array([[90.0, 0.0, 12.5], [0.0, 90.0, 10.5], [0.0, 0.0, 1.0]])
    R0, t0 = np.eye(3), np.array([0.4, -0.3, 210.0])
    mask = torch.zeros(h, w, dtype=torch.bool)
    mask[5:16, 7:19] = True  # the patch covers about x 7..18, y 5..16
    box = (3, 2, 22, 19)
    x0, y0, x1, y1 = box
    om = mask if outline else None
    whole = refinement_image(q, keys, box, 400, 2, 64, 4096, om)
    win = refinement_image(q[y0 : y1 + 1, x0 : x1 + 1], keys, (0, 0, x1 - x0, y1 - y0), 400, 2,
                           64, 4096, None if om is None else om[y0 : y1 + 1, x0 : x1 + 1])
    assert win.shape[0] < whole.shape[0]
    args = (R0, t0, q, points, normals, keys, K, 30.0)
    # SciPy's BFGS: its trial points stay inside the window on this 22 x 26 crop, where the
    # default optimiser's doubled trial steps read the window's border (outside the premise)
    kw = dict(n_norm_keys=400, norm_stride=2, max_points=400, gtol=1e-6, chunk_pixels=64,
              chunk_keys=4096, outlier=0.1, optimizer="scipy")  # fmt: skip
    a = refine_pose(*args, max_iter=10, image=whole, **kw)
    b = refine_pose(*args, max_iter=10, image=win, image_box=box, **kw)
    assert a is not None and b is not None
    assert b[2] == pytest.approx(a[2], abs=1e-5)  # the objective at the start
    assert b[3] == pytest.approx(a[3], abs=1e-5)  # and after ten BFGS steps
    np.testing.assert_allclose(b[1], a[1], atol=1e-3)  # mm
    np.testing.assert_allclose(b[0], a[0], atol=1e-5)
    assert np.linalg.norm(a[1] - t0) > 0.01  # it moved
    # started beside the window, the points read its border: finite, no read beyond it
    off = refine_pose(R0, t0 + np.array([40.0, 35.0, 0.0]), *args[2:], max_iter=5, image=win,
                      image_box=box, **kw)  # fmt: skip
    assert off is not None and np.isfinite(off[2]) and np.isfinite(off[3])
