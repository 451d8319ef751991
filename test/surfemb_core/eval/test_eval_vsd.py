"""VSD on rendered depth: a box facing the camera, moved along z by a known distance."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from surfemb_core.eval.vsd import render_depth, vsd
from surfemb_core.geometry.pose import Pose

K = np.array([[600.0, 0.0, 160.0], [0.0, 600.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240


@pytest.fixture(scope="module")
def renderer():
    render = pytest.importorskip("surfemb_core.render")
    r = render.Renderer()
    try:
        r.render_object  # noqa: B018
        yield r
    finally:
        r.release()


@pytest.fixture(scope="module")
def box():
    from surfemb_core.objects import make_object

    return make_object(trimesh.creation.box(extents=(100.0, 100.0, 20.0)), obj_id=1, name="box")


def test_vsd_box_shifted_along_z(renderer, box):
    gt = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    est = Pose(np.eye(3), np.array([0.0, 0.0, 650.0]))  # 50 mm further away
    # the renders vsd() makes (toolkit pixel centres: principal point -0.5 px)
    depth_gt = render_depth(renderer, box, K, gt, W, H)
    depth_est = render_depth(renderer, box, K, est, W, H)
    n_gt, n_est = int((depth_gt > 0).sum()), int((depth_est > 0).sum())
    # the front face (z = t - 10) fills the silhouette: 100 mm at 590 / 600 mm
    assert n_gt == pytest.approx((100 * 600 / 590) ** 2, rel=0.03)
    assert n_est < n_gt
    depth_test = depth_gt.copy()  # the scene is the object alone at its GT pose
    d = box.diameter
    taus = [0.05, 0.3, 0.4, 0.5]  # 50 mm / d = 0.35 (x 1.0 .. 1.02) on the intersection
    errs = vsd(est, gt, depth_test, K, box, renderer, diameter=d, taus=taus)
    # union = GT silhouette, intersection = estimate silhouette
    frac_missing = (n_gt - n_est) / n_gt
    np.testing.assert_allclose(errs, [1.0, 1.0, frac_missing, frac_missing], atol=1e-6)
    # the front faces: 100 mm at 590 and 640 mm; a pixel row or column of rasterisation slack
    assert frac_missing == pytest.approx(1 - (590 / 640) ** 2, abs=0.02)
    # identity -> zero error
    np.testing.assert_allclose(vsd(gt, gt, depth_test, K, box, renderer, d, taus), 0.0)


def test_vsd_far_apart_is_one_without_rendering(box):
    class NoRenderer:
        def render_object(self, *a, **k):
            raise AssertionError("must not render when the spheres do not overlap")

    gt = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    est = Pose(np.eye(3), np.array([900.0, 0.0, 600.0]))
    errs = vsd(est, gt, np.zeros((H, W)), K, box, NoRenderer(), box.diameter, [0.1, 0.2])
    np.testing.assert_allclose(errs, [1.0, 1.0])
