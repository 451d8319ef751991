"""The demo's pictures: an outline contact sheet and an embedding picture of one instance.

Drawn from data the other stages return (a BOP split, results rows, a model); used by
``surfemb_core.demo`` and ``surfemb bag replay``.

- :func:`outline_sheet`: each image with ground-truth (red) and estimated (green) silhouette
  outlines, captions counting the estimates with MSSD < ``OUTLINE_OK_MSSD`` x diameter.
- :func:`embedding_sheet`: crop, mask, query image, keys at the ground-truth pose and the
  correspondence distributions of a few pixels, for the most visible instance.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable

import numpy as np

log = logging.getLogger(__name__)

#: estimates count as "within" on the outline sheet when MSSD < this x diameter
OUTLINE_OK_MSSD = 0.2


def mssd_over_diameter(obj, pose, gts, syms_cache: dict) -> float:
    """Smallest MSSD / diameter of an estimate against GT instances of its object."""
    from surfemb_core.eval.metrics import mssd
    from surfemb_core.eval.symmetry import object_symmetry_transforms

    if not gts:
        return float("inf")
    if obj.obj_id not in syms_cache:
        syms_cache[obj.obj_id] = object_symmetry_transforms(obj)
    pts = np.asarray(obj.mesh.vertices, dtype=np.float64)
    return min(mssd(pose, g.pose, pts, syms_cache[obj.obj_id]) for g in gts) / obj.diameter


def outline_sheet(split, objects: dict, results: Iterable, images: list[tuple[int, int]],
                  renderer, cols: int = 4, thumb_width: int = 400,
                  progress: bool = False) -> np.ndarray:
    """Contact sheet: each image with GT (red) and estimated (green) silhouette outlines.

    Every estimate of the image is drawn (the stand-in detector gives one per visible GT
    instance), and every GT instance of the estimated objects. The caption gives the scene,
    image and how many estimates have MSSD < ``OUTLINE_OK_MSSD`` x diameter.

    Returns:
        (H, W, 3) uint8 RGB sheet.
    """
    from surfemb_core.bop.results import by_image
    from surfemb_core.viz.outlines import contact_sheet, draw_pose_outlines

    per_image = by_image(list(results))
    tiles, captions = [], []
    syms: dict = {}
    it: Iterable = images
    if progress:
        from tqdm import tqdm

        it = tqdm(images, desc="outlines", unit="img")
    for scene_id, im_id in it:
        rgb = split.rgb(scene_id, im_id)
        K = split.camera(scene_id, im_id).K
        gts = [g for g in split.gt(scene_id, im_id) if g.obj_id in objects]
        rows = [r for r in per_image.get((scene_id, im_id), []) if r.obj_id in objects]
        est = [(objects[r.obj_id], r.pose) for r in rows]
        ok = sum(mssd_over_diameter(objects[r.obj_id], r.pose,
                                     [g for g in gts if g.obj_id == r.obj_id], syms)
                 < OUTLINE_OK_MSSD for r in rows)
        tiles.append(draw_pose_outlines(renderer, rgb, K, est,
                                        [(objects[g.obj_id], g.pose) for g in gts]))
        captions.append(f"s{scene_id} im{im_id}: {ok}/{len(rows)} est. MSSD<{OUTLINE_OK_MSSD}d")
    return contact_sheet(tiles, captions, cols=cols, thumb_width=thumb_width)


def embedding_sheet(split, objects: dict, model, normalisation, images, renderer,
                    crop_res: int = 224, tta: bool = True, device: str = "cpu",
                    n_surface_samples: int = 75_000, seed: int = 0,
                    n_pixels: int = 3) -> np.ndarray | None:
    """Embedding picture of the most visible known instance of the first image that has one.

    Panels (``surfemb_core.viz.embeddings.crop_embedding_pictures``): the crop with the query
    pixels marked, the predicted mask probability, the query image, the keys at the
    ground-truth object coordinates, and the correspondence distribution of each query pixel
    on the object.

    Args:
        split: ``BopSplit`` with ground truth and masks.
        objects: obj_id -> ``ObjectModel`` (mm).
        model: ``SurfEmbModel``; normalisation: obj_id -> (center (3,) mm, radius mm).
        images: (scene_id, im_id) pairs, searched in order.
        renderer: ``surfemb_core.render.Renderer``.
        crop_res, tta, device: the query model's crop side (px), TTA and device.
        n_surface_samples: even surface samples of the object for the distributions.
        seed: seed of the choice of query pixels; n_pixels: how many pixels.

    Returns:
        (H, W, 3) uint8 RGB, or None when no instance is visible enough.
    """
    from surfemb_core.viz.embeddings import crop_embedding_pictures

    known = set(int(i) for i in model.obj_ids) & set(objects)
    for scene_id, im_id in images:
        gts, infos = split.gt(scene_id, im_id), split.gt_info(scene_id, im_id)
        cand = [g for g, (gt, info) in enumerate(zip(gts, infos))
                if gt.obj_id in known and info.visib_fract >= 0.5 and info.px_count_visib > 0]
        if not cand:
            continue
        g = max(cand, key=lambda i: infos[i].px_count_visib)
        gt, info = gts[g], infos[g]
        pics = crop_embedding_pictures(
            model, objects[gt.obj_id], normalisation(gt.obj_id), split.rgb(scene_id, im_id),
            split.camera(scene_id, im_id).K, info.bbox_visib_xyxy, gt.pose, renderer,
            res=crop_res, tta=tta, device=device, n_samples=n_surface_samples,
            n_pixels=n_pixels, rng=np.random.default_rng([seed, scene_id, im_id, g]),
            visible_mask=split.mask(scene_id, im_id, g, visib=True))
        if pics is None:
            continue
        log.info("embedding picture: scene %d image %d instance %d (object %d %s)", scene_id,
                 im_id, g, gt.obj_id, objects[gt.obj_id].name)
        return pics.pictures["sheet"]
    return None
