"""Tests of crop geometry: K_crop consistency, authors' convention, warping, errors."""

import cv2
import numpy as np
import pytest

from surfemb_core.errors import DegenerateBoxError, IntrinsicsError, ShapeError
from surfemb_core.geometry.crop import (
    CropTransform,
    crop_source_region,
    inference_crop,
    inference_crops,
    training_crop,
    warp_crop,
    warp_crops,
)
from surfemb_core.geometry.pose import project

K = np.array([[572.4114, 0.0, 325.2611], [0.0, 573.57043, 242.04899], [0.0, 0.0, 1.0]])


def _random_points(rng, n=50):
    return np.stack(
        [rng.uniform(-80, 80, n), rng.uniform(-60, 60, n), rng.uniform(400, 1200, n)], axis=1
    )


def _check_consistent(crop, pts):
    uv = project(pts, K)
    via_M = crop.to_crop(uv)
    via_K = project(pts, crop.K_crop)
    np.testing.assert_allclose(via_M, via_K, atol=1e-6, rtol=0)


def test_inference_crop_projection_consistent():
    rng = np.random.default_rng(0)
    crop = inference_crop((100.3, 120.0, 210.7, 190.2), K, res=224, scale=1.2)
    _check_consistent(crop, _random_points(rng))
    assert np.allclose(crop.K_crop, crop.M @ K)


def test_inference_crop_convention():
    box = (100.0, 120.0, 200.0, 180.0)  # centre (150, 150), longer side 100
    crop = inference_crop(box, K, res=224, scale=1.2)
    size = 224 / 100 / 1.2
    # box centre maps to the crop centre res / 2; no rotation; isotropic scale
    np.testing.assert_allclose(crop.to_crop([[150.0, 150.0]]), [[112.0, 112.0]], atol=1e-12)
    np.testing.assert_allclose(crop.M[:2, :2], np.eye(2) * size, atol=1e-12)
    # the longer side spans res / scale crop pixels
    a, b = crop.to_crop([[100.0, 150.0], [200.0, 150.0]])
    assert b[0] - a[0] == pytest.approx(224 / 1.2)
    assert crop.scale == pytest.approx(size)
    np.testing.assert_allclose(crop.to_image(crop.to_crop([[3.0, 4.0]])), [[3.0, 4.0]])


def test_training_crop_projection_consistent_and_covers_mask():
    rng = np.random.default_rng(1)
    mask = np.zeros((480, 640), bool)
    mask[200:260, 300:420] = True
    mask[250:300, 380:400] = True
    pts = _random_points(np.random.default_rng(2))
    for _ in range(20):
        crop = training_crop(mask, K, rng, res=224)
        _check_consistent(crop, pts)
        ys, xs = np.nonzero(mask)
        uv = crop.to_crop(np.stack([xs, ys], 1).astype(float))
        # mask box has side res / 1.2 / (1 +- 5 %) and centre offset <= (res - res / 1.2) / 2
        assert uv.min() > -1.0 and uv.max() < 225.0
        M = crop.M[:2, :2]
        assert np.allclose(M @ M.T, np.eye(2) * crop.scale**2)  # rotation times scale
        assert np.linalg.det(M) > 0


def test_training_crop_no_jitter_matches_formula():
    rng = np.random.default_rng(3)
    mask = np.zeros((100, 100), bool)
    mask[10:31, 40:81] = True  # x 40..80, y 10..30 (pixel centres)
    crop = training_crop(mask, K, rng, res=128, scale=1.0, max_angle=0.0, offset_scale=0.0)
    size = 128 / 40.0
    np.testing.assert_allclose(crop.M[:2, :2], np.eye(2) * size, atol=1e-12)
    np.testing.assert_allclose(crop.to_crop([[60.0, 20.0]]), [[64.0, 64.0]], atol=1e-9)
    np.testing.assert_allclose(crop.to_crop([[40.0, 20.0], [80.0, 20.0]])[:, 0], [0.0, 128.0])


def test_training_crop_rotation_box_is_rotated_mask_box():
    # With a fixed generator we can replay the draws: theta, scale jitter, offset.
    mask = np.zeros((200, 200), bool)
    mask[50:70, 20:180] = True
    crop = training_crop(mask, K, np.random.default_rng(7), res=224)
    rng = np.random.default_rng(7)
    theta = rng.uniform(-np.pi, np.pi)
    jitter = rng.uniform(0.95, 1.05)
    off = rng.uniform(-(224 - 224 / 1.2) / 2, (224 - 224 / 1.2) / 2, 2)
    R = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    ys, xs = np.nonzero(mask)
    rot = np.stack([xs, ys], 1) @ R.T
    lo, hi = rot.min(0), rot.max(0)
    size = 224 / (hi - lo).max() / 1.2 * jitter
    M = np.hstack([R * size, (-(lo + hi) / 2 * size + 112 + off)[:, None]])
    np.testing.assert_allclose(crop.M[:2], M, atol=1e-9)


def test_same_seed_same_crop():
    mask = np.zeros((50, 50), bool)
    mask[10:20, 10:30] = True
    a = training_crop(mask, K, np.random.default_rng(5))
    b = training_crop(mask, K, np.random.default_rng(5))
    assert np.array_equal(a.M, b.M)


def test_warp_crop_pixel_values():
    img = np.zeros((480, 640, 3), np.uint8)
    img[150, 150] = (10, 200, 30)
    img[130, 170] = (255, 0, 0)
    crop = inference_crop((100.0, 100.0, 200.0, 200.0), K, res=100, scale=1.0)  # size 1
    out = warp_crop(img, crop, cv2.INTER_NEAREST)
    assert out.shape == (100, 100, 3) and out.dtype == np.uint8
    # (150, 150) -> (150 - 150) * 1 + 50 = 50
    assert tuple(out[50, 50]) == (10, 200, 30)
    assert tuple(out[30, 70]) == (255, 0, 0)
    # bilinear on a linear ramp is exact at a sub-pixel location
    ramp = np.tile(np.arange(640, dtype=np.float32), (480, 1))
    crop2 = inference_crop((100.0, 100.0, 200.0, 200.0), K, res=50, scale=1.0)  # size 0.5
    out2 = warp_crop(ramp, crop2)
    # crop pixel (u=10) -> image x = (10 - 25) / 0.5 + 150 = 120
    assert out2[20, 10] == pytest.approx(120.0, abs=1e-3)


def test_warp_crop_dtypes_and_batch():
    rng = np.random.default_rng(0)
    mask = np.zeros((120, 160), bool)
    mask[40:80, 50:100] = True
    crop = inference_crop((50.0, 40.0, 100.0, 80.0), K, res=64)
    m = warp_crop(mask, crop, cv2.INTER_NEAREST)
    assert m.dtype == bool and m.shape == (64, 64) and m[32, 32]
    feat = rng.normal(size=(120, 160, 7)).astype(np.float32)
    f = warp_crop(feat, crop)
    assert f.shape == (64, 64, 7)
    for c in range(7):
        np.testing.assert_allclose(f[:, :, c], warp_crop(feat[:, :, c], crop), atol=1e-6)
    crops = inference_crops([[50, 40, 100, 80], [10, 10, 30, 50]], K, res=64)
    batch = warp_crops(feat[:, :, :3], crops)
    assert batch.shape == (2, 64, 64, 3)
    np.testing.assert_array_equal(batch[1], warp_crop(feat[:, :, :3], crops[1]))
    with pytest.raises(ShapeError):
        warp_crop(np.zeros((4, 4), np.int64), crop)


def test_crop_source_region_contains_read_pixels():
    img = np.zeros((480, 640), np.float32)
    mask = np.zeros((480, 640), bool)
    mask[200:260, 300:420] = True
    crop = training_crop(mask, K, np.random.default_rng(0))
    x0, y0, x1, y1 = crop_source_region(crop, img.shape)
    img[y0:y1, x0:x1] = 1.0
    out = warp_crop(img, crop)
    inside = warp_crop(np.ones_like(img), crop)  # 1 wherever the crop reads inside the image
    np.testing.assert_allclose(out, inside, atol=1e-6)
    assert 0 <= x0 < x1 <= 640 and 0 <= y0 < y1 <= 480


def test_degenerate_box_and_bad_K():
    with pytest.raises(DegenerateBoxError, match=r"10\.0, 10\.0, 10\.0, 20\.0"):
        inference_crop((10, 10, 10, 20), K)
    with pytest.raises(DegenerateBoxError, match="non-finite"):
        inference_crop((10, 10, np.nan, 20), K)
    with pytest.raises(DegenerateBoxError):
        inference_crop((10, 10, 5, 20), K)
    with pytest.raises(DegenerateBoxError, match="empty"):
        training_crop(np.zeros((10, 10), bool), K, np.random.default_rng(0))
    one = np.zeros((10, 10), bool)
    one[3, 3] = True
    with pytest.raises(DegenerateBoxError):
        training_crop(one, K, np.random.default_rng(0))
    with pytest.raises(IntrinsicsError):
        inference_crop((0, 0, 10, 10), np.zeros((3, 3)))
    with pytest.raises(IntrinsicsError, match="too large"):  # the determinant overflows
        inference_crop((0, 0, 10, 10), np.diag([1e200, 1e200, 1.0]))
    with pytest.raises(ShapeError):
        CropTransform(M=np.ones((3, 3)), K_crop=np.eye(3), res=10)
