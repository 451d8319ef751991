"""A tiny synthetic BOP split for the evaluation and inference tests (written in seconds).

Three demo objects from ``surfemb_core/assets/objects`` (mug, drill, can), two images of one
scene, 160 x 120 px, rendered with the project's renderer and written with ``surfemb_core.bop``.
"""

from __future__ import annotations

import shutil
from importlib import resources
from pathlib import Path

import numpy as np

from surfemb_core.bop.io import (
    InstanceGT,
    InstanceInfo,
    SceneCamera,
    write_depth,
    write_mask,
    write_rgb,
    write_scene_camera,
    write_scene_gt,
    write_scene_gt_info,
)
from surfemb_core.geometry.pose import Pose

W, H = 160, 120
K = np.array([[150.0, 0.0, 80.0], [0.0, 150.0, 60.0], [0.0, 0.0, 1.0]])


def _rot(axis, angle):
    from surfemb_core.geometry.rotations import rotation_about_axis

    return rotation_about_axis(np.asarray(axis, dtype=np.float64), angle)


#: per image: list of (obj_id, pose)
POSES = {
    0: [(1, Pose(_rot([1, 0, 0], 0.4), np.array([-60.0, 0.0, 700.0]))),
        (3, Pose(_rot([0, 1, 0], 0.3), np.array([70.0, 10.0, 750.0])))],
    1: [(2, Pose(_rot([0, 0, 1], 0.8), np.array([0.0, -10.0, 800.0]))),
        (3, Pose(_rot([1, 0, 0], 1.2), np.array([-80.0, 30.0, 650.0])))],
}


def assets_models_dir() -> Path:
    return Path(str(resources.files("surfemb_core") / "assets" / "objects"))


def make_tiny_split(root: Path, renderer) -> Path:
    """Write ``root/models`` and ``root/test/000001`` (2 images). Returns ``root``."""
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render import SceneObject, SceneSpec

    root = Path(root)
    models = root / "models"
    models.mkdir(parents=True, exist_ok=True)
    for p in assets_models_dir().iterdir():
        if p.suffix in (".ply", ".json"):
            shutil.copy(p, models / p.name)
    objects = load_bop_models(models)
    scene = root / "test" / "000001"
    cams, gts, infos = {}, {}, {}
    for im_id, insts in POSES.items():
        spec = SceneSpec(objects=[SceneObject(objects[o], pose) for o, pose in insts])
        out = renderer.render_scene(spec, K, W, H)
        write_rgb(scene / "rgb" / f"{im_id:06d}.png", out.rgb)
        scale = write_depth(scene / "depth" / f"{im_id:06d}.png", out.depth, 0.1)
        cams[im_id] = SceneCamera(K=K, depth_scale=scale)
        gts[im_id] = [InstanceGT(o, pose) for o, pose in insts]
        infos[im_id] = []
        for g, (o, pose) in enumerate(insts):
            full = renderer.render_object(objects[o], K, pose, W, H).mask
            visib = out.visible_mask(g)
            write_mask(scene / "mask" / f"{im_id:06d}_{g:06d}.png", full)
            write_mask(scene / "mask_visib" / f"{im_id:06d}_{g:06d}.png", visib)
            infos[im_id].append(InstanceInfo(
                bbox_obj=_xywh(full), bbox_visib=_xywh(visib), px_count_all=int(full.sum()),
                px_count_valid=int(full.sum()), px_count_visib=int(visib.sum()),
                visib_fract=float(visib.sum() / max(1, full.sum()))))
    write_scene_camera(scene / "scene_camera.json", cams)
    write_scene_gt(scene / "scene_gt.json", gts)
    write_scene_gt_info(scene / "scene_gt_info.json", infos)
    return root


def _xywh(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return np.array([-1, -1, -1, -1])
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
