"""Training crops: deterministic, ground truth aligned with the data, filtering and splits."""

from __future__ import annotations

import math
import pickle
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from surfemb_core.data.training import (
    CropConfig,
    EpochSampler,
    ImageRef,
    TrainingCrops,
    collate_samples,
    index_instances,
    list_images,
    open_splits,
    split_images,
    upright_camera,
)
from surfemb_core.errors import ConfigError
from surfemb_core.geometry.pose import Pose

FIXTURES = Path(__file__).resolve().parents[1] / "train"


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    sys.path.insert(0, str(FIXTURES))
    from train_bop_fixture import shared_toy_bop  # the training tests' tiny BOP folder

    root = shared_toy_bop(tmp_path_factory)  # 2 scenes x 2 images, written once per run
    from surfemb_core.objects.model import load_bop_models

    splits = open_splits([root], "train_pbr")
    return root, splits, load_bop_models(root / "models")


def _dataset(toy, **cfg):
    _, splits, objects = toy
    config = CropConfig(**{"res": 64, "n_pos": 50, "n_neg": 40, "min_px_visib": 200, **cfg})
    inst = index_instances(splits, list_images(splits), list(objects), config)
    return TrainingCrops(splits, objects, list(objects), inst, config, seed=3)


def test_samples_are_deterministic_per_epoch_index_and_rank(toy):
    ds = _dataset(toy)
    a, b, c = ds[(0, 2)], ds[(0, 2)], ds[(1, 2)]
    assert a.image.shape == (64, 64, 3) and a.image.dtype == np.uint8
    assert a.mask.shape == (64, 64) and a.mask.dtype == bool
    assert a.pos_yx.shape == (50, 2) and a.pos_coords.shape == (50, 3)
    assert a.neg_coords.shape == (40, 3) and a.neg_coords.dtype == np.float32
    for name in ("image", "mask", "pos_yx", "pos_coords", "neg_coords"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.image, c.image)
    other_rank = TrainingCrops(ds.splits, ds.objects, ds.obj_ids, ds.instances, ds.config,
                               seed=3, rank=1)
    assert not np.array_equal(other_rank[(0, 2)].image, a.image)
    assert ds[2].obj_idx == ds.obj_ids.index(ds.instances[2].obj_id)
    # Picklable for spawned workers, without any renderer.
    clone = pickle.loads(pickle.dumps(ds))
    assert clone._renderer is None and np.array_equal(clone[(0, 2)].image, a.image)


def test_ground_truth_matches_the_data_set_masks_and_image(toy):
    _, splits, _ = toy
    ds = _dataset(toy, augment=False)
    ious = []
    for index in range(len(ds)):
        s = ds[(0, index)]
        ref = ds.instances[index]
        K = splits[0].camera(ref.scene_id, ref.im_id).K
        M = s.K_crop @ np.linalg.inv(K)  # the crop's affine map
        full = splits[0].mask(ref.scene_id, ref.im_id, ref.gt_idx, visib=False)
        warped = cv2.warpAffine(full.astype(np.float32), M[:2], (64, 64),
                                flags=cv2.INTER_LINEAR) > 0.5
        # Compare where the crop sees the image (the render also covers parts beyond it).
        inside = cv2.warpAffine(np.ones_like(full, np.float32), M[:2], (64, 64),
                                flags=cv2.INTER_LINEAR) > 0.999
        mask = s.mask & inside
        warped &= inside
        iou = (warped & mask).sum() / (warped | mask).sum()
        ious.append(iou)
        cy, cx = (np.argwhere(warped).mean(0) - np.argwhere(mask).mean(0))
        assert abs(cy) < 0.5 and abs(cx) < 0.5, (index, cy, cx)  # no shift, no flip
        # The crop's image is the warped source image (no augmentation).
        rgb = splits[0].rgb(ref.scene_id, ref.im_id)
        assert s.mask[tuple(s.pos_yx.T)].all()
        assert np.abs(s.pos_coords).max() <= 1.01 and np.abs(s.neg_coords).max() <= 1.01
        src = cv2.warpAffine(rgb, M[:2], (64, 64), flags=cv2.INTER_LINEAR)
        inner = cv2.erode(s.mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        assert np.abs(src[inner].astype(int) - s.image[inner]).mean() < 40
    print(np.round(ious, 3))
    assert min(ious) > 0.8 and np.mean(ious) > 0.9


def test_positives_repeat_when_the_silhouette_is_small(toy):
    ds = _dataset(toy, n_pos=5000, augment=False)
    s = ds[(0, 0)]
    assert s.pos_yx.shape == (5000, 2) and s.mask.sum() < 5000
    assert s.mask[tuple(s.pos_yx.T)].all()
    few = _dataset(toy, n_pos=50, augment=False)[(0, 0)]
    assert len(np.unique(few.pos_yx, axis=0)) == 50  # without replacement when enough


def test_visibility_filter(toy):
    _, splits, objects = toy
    images = list_images(splits)
    infos = [i for im in images for i in splits[0].gt_info(im.scene_id, im.im_id)]
    n_all = len(index_instances(splits, images, list(objects),
                                CropConfig(min_px_visib=0, min_visib_fract=0.0)))
    assert n_all == len(infos)
    thr = sorted(i.px_count_visib for i in infos)[len(infos) // 2]
    kept = index_instances(splits, images, list(objects),
                           CropConfig(min_px_visib=thr, min_visib_fract=0.0))
    assert len(kept) == sum(i.px_count_visib >= thr for i in infos)
    frac = sorted(i.visib_fract for i in infos)[len(infos) // 2]
    kept = index_instances(splits, images, list(objects),
                           CropConfig(min_px_visib=0, min_visib_fract=frac))
    assert len(kept) == sum(i.visib_fract >= frac for i in infos)
    only_2 = index_instances(splits, images, [2], CropConfig(min_px_visib=0))
    assert {i.obj_id for i in only_2} == {2}


def test_split_images_holds_out_scenes_or_a_fraction():
    images = [ImageRef(0, s, i) for s in range(3) for i in range(10)]
    train, val = split_images(images, val_scenes=[1])
    assert {i.scene_id for i in val} == {1} and 1 not in {i.scene_id for i in train}
    train, val = split_images(images, val_fraction=0.1, seed=0)
    assert len(val) == 3 and len(train) == 27 and not set(train) & set(val)
    assert split_images(images, val_fraction=0.1, seed=0) == (train, val)
    assert split_images(images)[1] == []
    with pytest.raises(ConfigError):
        split_images(images, val_scenes=[7])
    with pytest.raises(ConfigError):
        split_images(images, val_scenes=[0, 1, 2])


def test_upright_camera_projects_like_the_rotated_crop():
    rng = np.random.default_rng(0)
    K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])
    th = 2.1
    M = np.array([[0.4 * math.cos(th), -0.4 * math.sin(th), 30],
                  [0.4 * math.sin(th), 0.4 * math.cos(th), -20], [0, 0, 1]])
    K_crop = M @ K
    pose = Pose(np.eye(3), np.array([10.0, -5.0, 600.0]))
    K_up, pose_up = upright_camera(K_crop, pose)
    assert K_up[0, 0] > 0 and K_up[1, 1] > 0 and K_up[1, 0] == 0 and K_up[2].tolist() == [0, 0, 1]
    pts = rng.normal(size=(20, 3)) * 50
    a = (K_crop @ pose.transform(pts).T).T
    b = (K_up @ pose_up.transform(pts).T).T
    np.testing.assert_allclose(a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:], atol=1e-9)
    np.testing.assert_allclose(a[:, 2], b[:, 2], atol=1e-9)


def test_epoch_sampler_shards_and_skips():
    import itertools

    streams = [list(itertools.islice(iter(EpochSampler(10, rank=r, world_size=2, seed=1)), 10))
               for r in range(2)]
    epoch0 = [k for s in streams for k in s[:5]]
    assert all(e == 0 for e, _ in epoch0) and sorted(i for _, i in epoch0) == list(range(10))
    assert all(e == 1 for e, _ in streams[0][5:])
    full = list(itertools.islice(iter(EpochSampler(10, seed=1)), 25))
    skipped = list(itertools.islice(iter(EpochSampler(10, seed=1, start_epoch=1, skip=3)), 12))
    assert skipped == full[13:25]


def test_collate_makes_a_batch(toy):
    ds = _dataset(toy)
    batch = collate_samples([ds[(0, 0)], ds[(0, 1)]])
    assert tuple(batch.images.shape) == (2, 64, 64, 3)
    assert tuple(batch.pos_yx.shape) == (2, 50, 2) and batch.obj_idx.tolist() == [
        ds[0].obj_idx, ds[1].obj_idx]
    assert len(batch.to("cpu")) == 2
