"""Embedding pictures and correspondence distributions; ``surfemb show`` end to end."""

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from surfemb_core.errors import ShapeError
from surfemb_core.viz.embeddings import (
    dimension_groups,
    embedding_rgb,
    instance_pictures,
    save_png,
    softmax_probs,
    splat_on_object,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"


def test_groups_are_disjoint_and_cover():
    g = dimension_groups(12)
    assert [list(x) for x in g] == [[0, 1, 2, 3], [4, 5, 6, 7], [8, 9, 10, 11]]
    assert sorted(np.concatenate(dimension_groups(7)).tolist()) == list(range(7))
    with pytest.raises(ShapeError):
        dimension_groups(2)


def test_zero_is_grey_and_channels_follow_groups():
    emb = np.zeros((2, 3, 12))
    emb[0, 0, 1] = 2.0       # group 0 -> red up
    emb[0, 1, 10] = -2.0     # group 2 -> blue down
    rgb, scale = embedding_rgb(emb, scale=0.25)
    assert np.allclose(rgb[1], 0.5)                        # zero embedding: grey
    assert np.allclose(rgb[0, 0], [1.0, 0.5, 0.5])
    assert np.allclose(rgb[0, 1], [0.5, 0.5, 0.0])
    mask = np.zeros((2, 3), bool)
    mask[0, 0] = True
    rgb, _ = embedding_rgb(emb, mask, mean=np.full(12, 0.1), scale=0.25)
    assert np.allclose(rgb[~mask], 0.5)                    # outside the mask: grey
    assert np.allclose(rgb[0, 0], 0.5 + 0.25 * np.array([1.6, -0.4, -0.4]))


def test_softmax_probs():
    keys = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]])
    p = softmax_probs(np.array([3.0, 0, 0]), keys)
    assert np.isclose(p.sum(), 1) and p.argmax() == 0
    assert np.allclose(p, np.exp([3, 0, 0]) / np.exp([3, 0, 0]).sum())


def test_splat_respects_depth_test():
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 15.5], [0, 0, 1]])
    depth = np.zeros((32, 32))
    depth[8:24, 8:24] = 100.0                             # a square facing the camera at 100 mm
    front = np.array([[0.0, 0.0, 100.0], [4.0, 0.0, 100.0]])
    behind = np.array([[0.0, 0.0, 160.0]])                # occluded by the square
    pts = np.concatenate([front, behind])
    acc = splat_on_object(np.array([0.25, 0.25, 0.5]), pts, np.eye(3), np.zeros(3), K, depth,
                          blur_px=0)
    assert np.isclose(acc.sum(), 0.5)                     # the hidden sample is dropped
    assert acc[16, 16] == pytest.approx(0.25) and acc[16, 18] == pytest.approx(0.25)


def test_instance_pictures_and_png(tmp_path):
    rng = np.random.default_rng(0)
    H = W = 32
    mask = np.zeros((H, W), bool)
    mask[8:24, 8:24] = True
    depth = np.where(mask, 100.0, 0.0)
    K = np.array([[50.0, 0, 15.5], [0, 50.0, 15.5], [0, 0, 1]])
    pics = instance_pictures(
        rng.integers(0, 255, (H, W, 3), dtype=np.uint8), rng.normal(size=(H, W)),
        rng.normal(size=(H, W, 12)), rng.normal(size=(H, W, 12)) * mask[..., None], mask,
        [(10, 10), (20, 15)], rng.uniform(-5, 5, (200, 3)) * [1, 1, 0] + [0, 0, 100],
        rng.normal(size=(200, 12)), np.eye(3), np.zeros(3), K, depth)
    assert set(pics) == {"crop", "mask", "query", "keys", "dist_0", "dist_1", "sheet"}
    assert pics["sheet"].shape == (H, 6 * W + 5 * 4, 3)
    assert np.all(pics["keys"][~mask] == 128)             # grey background (0.5 -> 128)
    p = save_png(tmp_path / "a" / "sheet.png", pics["sheet"])
    back = cv2.imread(str(p))[..., ::-1]
    assert np.array_equal(back, pics["sheet"])
    with pytest.raises(ShapeError):
        instance_pictures(np.zeros((H, W, 3), np.uint8), np.zeros((H, W)), np.zeros((H, W, 12)),
                          np.zeros((H, W, 12)), mask, [(40, 1)], np.zeros((1, 3)),
                          np.zeros((1, 12)), np.eye(3), np.zeros(3), K, depth)


def _tiny_bop_split(root: Path):
    """One image with the demo mug in front of the camera; GT files written by bop.io."""
    from surfemb_core.bop import io as bio
    from surfemb_core.geometry.pose import Pose
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render.renderer import get_renderer

    models = load_bop_models(ASSETS)
    obj = models[1]
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 5.0 * obj.radius]) - obj.center)
    ren = get_renderer().render_object(obj, K, pose, 160, 120)
    ys, xs = np.nonzero(ren.mask)
    box = np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
    scene = bio.scene_dir(root / "train_pbr", 0)
    n = int(ren.mask.sum())
    bio.write_scene_camera(scene / "scene_camera.json", {0: bio.SceneCamera(K=K)})
    bio.write_scene_gt(scene / "scene_gt.json", {0: [bio.InstanceGT(obj_id=1, pose=pose)]})
    bio.write_scene_gt_info(scene / "scene_gt_info.json", {0: [bio.InstanceInfo(
        bbox_obj=box, bbox_visib=box, px_count_all=n, px_count_valid=n, px_count_visib=n,
        visib_fract=1.0)]})
    rgb = np.repeat(np.where(ren.mask[..., None], 200, 30), 3, -1).astype(np.uint8)
    bio.write_rgb(bio.rgb_path(scene, 0), rgb)
    return models


def test_show_cli_end_to_end(tmp_path):
    pytest.importorskip("moderngl")
    from surfemb_core.cli import main as cli_main
    from surfemb_core.models import SurfEmbModel
    from surfemb_core.models.checkpoint import save_checkpoint

    root = tmp_path / "ds"
    models = _tiny_bop_split(root)
    (root / "models").symlink_to(ASSETS)
    torch.manual_seed(0)
    m = SurfEmbModel([1, 2, 3], width=0.125, mlp_hidden_features=32)
    ck = save_checkpoint(tmp_path / "m.pt", m, objects=models)
    out = tmp_path / "pics"
    rc = cli_main(["show", "--checkpoint", str(ck), "--dataset", str(root), "--scene", "0",
                   "--image", "0", "--out", str(out), "--res", "64", "--n-samples", "1000",
                   "--no-tta", "--pixels", "32,32;30,36"])
    assert rc == 0
    names = sorted(p.name for p in out.glob("*.png"))
    stem = "s000000_i000000_g0_obj000001_"
    assert names == sorted(stem + k + ".png" for k in
                           ("crop", "mask", "query", "keys", "dist_0", "dist_1", "sheet"))
    keys = cv2.imread(str(out / (stem + "keys.png")))
    assert keys.shape == (64, 64, 3)
    assert (np.abs(keys.astype(int) - 128).sum(-1) > 0).sum() > 100   # the object is coloured
    dist = cv2.imread(str(out / (stem + "dist_0.png")))
    assert dist.std() > 1


def test_rendered_keys_use_the_checkpoint_sphere():
    """Rendered coordinates (object's sphere) are re-normalised to the key model's sphere."""
    from surfemb_core.models import SurfEmbModel
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render import ObjectRender
    from surfemb_core.viz.embeddings import rendered_key_image

    obj = load_bop_models(ASSETS)[2]
    torch.manual_seed(0)
    model = SurfEmbModel([2], width=0.125, mlp_hidden_features=32)
    rng = np.random.default_rng(0)
    mask = np.zeros((8, 8), bool)
    mask[2:6, 3:7] = True
    coords = rng.uniform(-0.9, 0.9, (8, 8, 3)).astype(np.float32)
    depth = np.where(mask, 100.0, 0.0).astype(np.float32)
    ren = ObjectRender(coords=coords, mask=mask, depth=depth)
    center, radius = obj.center + np.array([3.0, -2.0, 1.0]), 1.3 * obj.radius
    img = rendered_key_image(model, obj, (center, radius), ren)
    pts_mm = coords[mask].astype(np.float64) * obj.radius + obj.center
    with torch.no_grad():
        ref = model.keys(0, torch.from_numpy(((pts_mm - center) / radius).astype(np.float32)))
    np.testing.assert_allclose(img[mask], ref.numpy(), rtol=1e-5, atol=1e-6)
    assert np.all(img[~mask] == 0)
    # with the object's own sphere the keys differ: the re-normalisation matters
    own = rendered_key_image(model, obj, (obj.center, obj.radius), ren)
    assert np.abs(own[mask] - img[mask]).max() > 1e-3


def test_crop_embedding_pictures_draws_pixels_inside_visible_mask():
    pytest.importorskip("moderngl")
    from surfemb_core.geometry.pose import Pose
    from surfemb_core.models import SurfEmbModel
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render.renderer import get_renderer
    from surfemb_core.viz.embeddings import crop_embedding_pictures

    obj = load_bop_models(ASSETS)[1]
    K = np.array([[300.0, 0, 79.5], [0, 300.0, 59.5], [0, 0, 1]])
    pose = Pose(np.eye(3), np.array([0.0, 0.0, 5.0 * obj.radius]) - obj.center)
    renderer = get_renderer()
    full = renderer.render_object(obj, K, pose, 160, 120).mask
    ys, xs = np.nonzero(full)
    visible = full & (np.arange(160)[None, :] < np.median(xs))      # left half visible
    rgb = np.repeat(np.where(full[..., None], 200, 30), 3, -1).astype(np.uint8)
    torch.manual_seed(0)
    model = SurfEmbModel([1], width=0.125, mlp_hidden_features=32)
    box = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
    out = crop_embedding_pictures(model, obj, (obj.center, obj.radius), rgb, K, box, pose,
                                  renderer, res=64, tta=False, n_samples=500, n_pixels=4,
                                  rng=np.random.default_rng(1), visible_mask=visible)
    assert out is not None and len(out.pixels) == 4
    Minv = np.linalg.inv(out.K_crop @ np.linalg.inv(K))              # crop -> image pixels
    for u, v in out.pixels:
        x, y, _ = Minv @ [u, v, 1.0]
        assert visible[int(round(y)), int(round(x))] or visible[int(y), int(x)]
    assert set(out.pictures) == {"crop", "mask", "query", "keys", "dist_0", "dist_1", "dist_2",
                                 "dist_3", "sheet"}
    assert out.pictures["keys"].shape == (64, 64, 3)
