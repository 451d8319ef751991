"""A tiny BOP folder for the training tests, written with the project's renderer and BOP writers.

Each image shows the demo objects at random poses in front of a random-colour background, some
overlapping (so that full and visible silhouettes differ). Deterministic in ``seed``.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"


def write_toy_bop(root: Path, n_scenes: int = 1, n_images: int = 3, size: int = 160,
                  obj_ids=(1, 2, 3), seed: int = 0, split: str = "train_pbr") -> Path:
    """Write ``root/models`` and ``root/<split>/<scene>/...``; returns ``root``."""
    from surfemb_core.bop import io as bop_io
    from surfemb_core.bop.io import InstanceGT, InstanceInfo, SceneCamera
    from surfemb_core.geometry.pose import Pose
    from surfemb_core.geometry.rotations import random_rotations
    from surfemb_core.objects.model import load_bop_models
    from surfemb_core.render.renderer import Renderer
    from surfemb_core.render.scene import Material, SceneObject, SceneSpec

    root = Path(root)
    shutil.copytree(ASSETS, root / "models", dirs_exist_ok=True)
    objects = load_bop_models(root / "models")
    rng = np.random.default_rng(seed)
    renderer = Renderer()
    K = np.array([[260.0, 0, size / 2 - 0.5], [0, 260.0, size / 2 - 0.5], [0, 0, 1]])
    split_dir = root / split
    for scene_id in range(n_scenes):
        sdir = bop_io.scene_dir(split_dir, scene_id)
        cams, gts, infos = {}, {}, {}
        for im_id in range(n_images):
            insts = []
            for k, oid in enumerate(obj_ids):
                obj = objects[oid]
                ang = 2 * np.pi * (k / len(obj_ids)) + rng.uniform(-0.3, 0.3)
                z = rng.uniform(480, 560)
                xy = np.array([np.cos(ang), np.sin(ang)]) * rng.uniform(35, 60)
                R = random_rotations(1, rng)[0]
                t = np.array([xy[0], xy[1], z]) - R @ obj.center
                color = rng.uniform(0.3, 1.0, 3)
                insts.append(SceneObject(obj, Pose(R, t), Material(base_color=color)))
            bg = np.full((size, size, 3), rng.integers(0, 255, 3), np.uint8)
            scene = renderer.render_scene(SceneSpec(objects=insts, background=bg), K, size, size)
            bop_io.write_rgb(bop_io.rgb_path(sdir, im_id, ".png"), scene.rgb)
            cams[im_id] = SceneCamera(K=K, depth_scale=1.0)
            gts[im_id], infos[im_id] = [], []
            for i, inst in enumerate(insts):
                full = renderer.render_object(inst.obj, K, inst.pose, size, size).mask
                visib = scene.visible_mask(i)
                bop_io.write_mask(bop_io.mask_path(sdir, im_id, i, visib=True), visib)
                bop_io.write_mask(bop_io.mask_path(sdir, im_id, i, visib=False), full)
                n_all, n_vis = int(full.sum()), int(visib.sum())
                gts[im_id].append(InstanceGT(obj_id=inst.obj.obj_id, pose=inst.pose))
                infos[im_id].append(InstanceInfo(
                    bbox_obj=_xywh(full), bbox_visib=_xywh(visib), px_count_all=n_all,
                    px_count_valid=n_all, px_count_visib=n_vis,
                    visib_fract=n_vis / n_all if n_all else 0.0))
        bop_io.write_scene_gt(sdir / "scene_gt.json", gts)
        bop_io.write_scene_gt_info(sdir / "scene_gt_info.json", infos)
        bop_io.write_scene_camera(sdir / "scene_camera.json", cams)
    renderer.release()
    return root


def shared_toy_bop(tmp_path_factory) -> Path:
    """The training tests' toy BOP folder (2 scenes of 2 images, 128 px), written once per test
    run and shared, read-only, by every test that takes it (under pytest-xdist by all workers:
    the first to ask writes it under a lock, the others wait for it). It is written in a
    subprocess, so the test process itself creates no GL context (DataLoader workers fork)."""
    import fcntl
    import os
    import subprocess
    import sys

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # the run's folder, above every worker's own
    root, done = base / "toy_bop_2x2_128", base / "toy_bop_2x2_128.done"
    with open(base / "toy_bop_2x2_128.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.is_file():
            shutil.rmtree(root, ignore_errors=True)
            code = ("import sys; sys.path.insert(0, sys.argv[1]); import train_bop_fixture as f; "
                    "f.write_toy_bop(sys.argv[2], n_scenes=2, n_images=2, size=128)")
            here = str(Path(__file__).resolve().parent)
            subprocess.run([sys.executable, "-c", code, here, str(root)], check=True)
            done.write_text("")
    return root


def _xywh(mask: np.ndarray) -> np.ndarray:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return np.array([-1, -1, -1, -1])
    return np.array([xs.min(), ys.min(), xs.max() - xs.min() + 1, ys.max() - ys.min() + 1])
