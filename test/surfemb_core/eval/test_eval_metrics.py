"""BOP pose errors: MSSD, MSPD, ADD, ADD-S, VSD (analytic depth), symmetry sets."""

from __future__ import annotations

import math

import numpy as np
import pytest

from surfemb_core.errors import ShapeError
from surfemb_core.eval.metrics import (
    add,
    adds,
    depth_to_distance,
    mspd,
    mssd,
    symmetric_points,
    vsd_from_depth,
)
from surfemb_core.eval.recall import mspd_thresholds_px, mssd_thresholds_mm
from surfemb_core.eval.symmetry import (
    bop_symmetry_transforms,
    symmetries_from_info,
)
from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import random_rotations, rotation_about_axis

K = np.array([[600.0, 0.0, 320.0], [0.0, 600.0, 240.0], [0.0, 0.0, 1.0]])


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    return random_rotations(1, rng)[0]


@pytest.fixture
def asym_points() -> np.ndarray:
    """An asymmetric point set, mm (about 100 mm across)."""
    rng = np.random.default_rng(0)
    return rng.uniform(-50, 50, size=(500, 3)) * np.array([1.0, 0.6, 0.3])


def test_identity_pose_gives_zero_errors(asym_points):
    rng = np.random.default_rng(1)
    pose = Pose(_random_rotation(rng), np.array([10.0, -20.0, 700.0]))
    syms = np.eye(4)[None]
    assert mssd(pose, pose, asym_points, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(pose, pose, K, asym_points, syms) == pytest.approx(0.0, abs=1e-9)
    assert add(pose, pose, asym_points) == pytest.approx(0.0, abs=1e-9)
    assert adds(pose, pose, asym_points) == pytest.approx(0.0, abs=1e-9)
    depth = np.zeros((48, 64))
    depth[10:30, 20:40] = 700.0
    errs = vsd_from_depth(depth, depth, depth, K, diameter=100.0, taus=[0.05, 0.2, 0.5])
    np.testing.assert_allclose(errs, 0.0)


def test_known_translation_offset(asym_points):
    rng = np.random.default_rng(2)
    gt = Pose(_random_rotation(rng), np.array([0.0, 0.0, 800.0]))
    offset = np.array([3.0, -4.0, 12.0])  # |offset| = 13 mm
    est = Pose(gt.R_cam_obj, gt.t_cam_obj + offset)
    assert mssd(est, gt, asym_points) == pytest.approx(13.0, abs=1e-9)
    assert add(est, gt, asym_points) == pytest.approx(13.0, abs=1e-9)
    # MSPD: a planar object facing the camera at z = 800 moved sideways by 8 mm
    plane = np.c_[rng.uniform(-40, 40, size=(300, 2)), np.zeros(300)]
    gt_p = Pose(np.eye(3), np.array([0.0, 0.0, 800.0]))
    est_p = Pose(np.eye(3), np.array([8.0, 0.0, 800.0]))
    assert mspd(est_p, gt_p, K, plane) == pytest.approx(600.0 * 8.0 / 800.0, abs=1e-9)


def test_discrete_symmetry_gives_zero_mssd():
    # a box symmetric under a 180-degree turn about z
    rng = np.random.default_rng(3)
    box = rng.uniform(-1, 1, size=(400, 3)) * np.array([60.0, 30.0, 20.0])
    box = np.concatenate([box, box * np.array([-1.0, -1.0, 1.0])])  # make it exactly symmetric
    S = np.diag([-1.0, -1.0, 1.0, 1.0])
    syms = bop_symmetry_transforms([S.reshape(-1).tolist()], None)
    assert syms.shape == (2, 4, 4)
    gt = Pose(_random_rotation(rng), np.array([5.0, 5.0, 600.0]))
    est = Pose.from_matrix(gt.as_matrix() @ S)
    assert mssd(est, gt, box, syms) == pytest.approx(0.0, abs=1e-9)
    assert mspd(est, gt, K, box, syms) == pytest.approx(0.0, abs=1e-9)
    assert mssd(est, gt, box, None) > 50.0  # without the symmetry the turn is a big error
    assert adds(est, gt, box) == pytest.approx(0.0, abs=1e-9)


def test_continuous_symmetry_gives_zero_mssd():
    # cylinder of radius 33 mm about z through offset (0, 0, 0)
    phi = np.linspace(0, 2 * np.pi, 97)[:-1]
    ring = np.c_[33 * np.cos(phi), 33 * np.sin(phi), np.zeros_like(phi)]
    cyl = np.concatenate([ring + [0, 0, z] for z in (-50.0, 0.0, 50.0)])
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetries_from_info(info)
    n_steps = math.ceil(math.pi / 0.01)
    assert syms.shape == (n_steps, 4, 4)  # BOP toolkit rule: 315 rotations, identity first
    np.testing.assert_allclose(syms[0], np.eye(4), atol=1e-12)
    gt = Pose(rotation_about_axis(np.array([1.0, 2.0, 0.5]), 0.7), np.array([0, 0, 700.0]))
    # a turn by one of the discretised angles: exactly zero
    T = syms[37]
    est = Pose.from_matrix(gt.as_matrix() @ T)
    assert mssd(est, gt, cyl, syms) == pytest.approx(0.0, abs=1e-9)
    # any turn about the axis: below the discretisation bound (0.01 x diameter of the rim)
    Rz = np.eye(4)
    Rz[:3, :3] = rotation_about_axis(np.array([0, 0, 1.0]), 1.2345)
    est2 = Pose.from_matrix(gt.as_matrix() @ Rz)
    assert mssd(est2, gt, cyl, syms) < 0.01 * 66.0
    assert mssd(est2, gt, cyl, None) > 30.0


def test_continuous_symmetry_with_offset_axis():
    # the axis through (10, 0, 0): the offset must be honoured
    info = {"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [10, 0, 0]}]}
    syms = symmetries_from_info(info)
    p = np.array([[10.0, 0.0, 0.0]])
    moved = symmetric_points(p, syms)  # a point on the axis never moves
    np.testing.assert_allclose(moved[:, 0], np.repeat(p, len(syms), 0), atol=1e-9)


def test_discrete_and_continuous_compose():
    info = {"symmetries_discrete": [np.diag([1.0, -1.0, -1.0, 1.0]).reshape(-1).tolist()],
            "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    syms = symmetries_from_info(info, max_sym_disc_step=0.1)
    assert syms.shape == (2 * math.ceil(math.pi / 0.1), 4, 4)


def test_thresholds_scale_with_diameter_and_width():
    np.testing.assert_allclose(mssd_thresholds_mm(200.0), np.arange(1, 11) * 10.0)
    np.testing.assert_allclose(mspd_thresholds_px(640), np.arange(5, 51, 5))
    np.testing.assert_allclose(mspd_thresholds_px(1280), 2 * np.arange(5, 51, 5))
    np.testing.assert_allclose(mspd_thresholds_px(320), 0.5 * np.arange(5, 51, 5))


def test_depth_to_distance_centre_and_corner():
    depth = np.full((480, 640), 1000.0)
    dist = depth_to_distance(depth, K)
    assert dist[240, 320] == pytest.approx(1000.0)
    x, y = (0 - 320) / 600.0, (0 - 240) / 600.0
    assert dist[0, 0] == pytest.approx(1000.0 * math.sqrt(1 + x * x + y * y))


def test_vsd_known_fractions():
    # GT face 20x20 px at the principal point, 700 mm; the estimate's depth is 10 mm further on
    # the left half and 40 mm further on the right half, and it covers 20 more columns.
    h, w = 480, 640
    depth_gt = np.zeros((h, w))
    depth_gt[230:250, 310:330] = 700.0
    depth_est = np.zeros((h, w))
    depth_est[230:250, 310:320] = 710.0
    depth_est[230:250, 320:330] = 740.0
    depth_est[230:250, 330:350] = 740.0  # outside the GT silhouette: not in the intersection
    depth_test = depth_gt.copy()  # no background: the extra columns count as visible (bop19)
    errs = vsd_from_depth(depth_est, depth_gt, depth_test, K, diameter=100.0,
                          taus=[0.05, 0.2, 0.45])
    union, inter = 20 * 40, 20 * 20
    comp = union - inter
    expected = [(inter + comp) / union, (inter / 2 + comp) / union, comp / union]
    np.testing.assert_allclose(errs, expected)


def test_vsd_occluded_estimate_not_visible():
    # the test surface is an occluder 100 mm in front: the estimate's far pixels are invisible
    h, w = 60, 80
    depth_gt = np.zeros((h, w))
    depth_gt[20:40, 20:40] = 700.0
    depth_test = depth_gt.copy()
    depth_test[20:40, 20:30] = 600.0  # occluder over the left half of the GT
    depth_est = np.zeros((h, w))
    depth_est[20:40, 40:60] = 700.0  # disjoint estimate, behind nothing
    errs = vsd_from_depth(depth_est, depth_gt, depth_test, K, diameter=100.0, taus=[0.1])
    # visible GT = right half (200 px); visible est = 400 px; no intersection
    np.testing.assert_allclose(errs, [1.0])


def test_vsd_empty_union_is_one():
    z = np.zeros((10, 10))
    np.testing.assert_allclose(vsd_from_depth(z, z, z, K, 100.0, taus=[0.1, 0.2]), [1.0, 1.0])


def test_bad_shapes_raise():
    with pytest.raises(ShapeError):
        mssd(Pose.identity(), Pose.identity(), np.zeros((5, 2)))
    with pytest.raises(ShapeError):
        vsd_from_depth(np.zeros((4, 4)), np.zeros((4, 5)), np.zeros((4, 4)), K, 1.0)
