"""``surfemb show-results``: estimated (green) and ground-truth (red) outlines, a PNG sheet.

Example::

    surfemb show-results --results out/results.csv --dataset data/synth --split test \\
        --out out/sheet.png --max-images 12

For each image of the results (in order, at most ``--max-images``) the objects are rendered at
the estimated poses (the ``--top`` best-scoring estimates per object) and at the GT poses of
the same objects, and the silhouette outlines are drawn on the image. Captions give the scene,
image and, per estimate, its object id and MSSD / diameter against the closest GT instance.
"""

from __future__ import annotations

import argparse
import logging
from collections import defaultdict
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--results", required=True, help="BOP19 results CSV")
    parser.add_argument("--dataset", required=True, help="BOP dataset root")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--models", default=None, help="models folder (default DATASET/models)")
    parser.add_argument("--out", required=True, help="output PNG")
    parser.add_argument("--max-images", type=int, default=12, help="images on the sheet")
    parser.add_argument("--cols", type=int, default=4, help="images per row")
    parser.add_argument("--thumb-width", type=int, default=400, help="tile width, pixels")
    parser.add_argument("--top", type=int, default=1,
                        help="estimates per object and image (highest scores), 0 = all")
    parser.add_argument("--no-gt", action="store_true", help="do not draw the ground truth")


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import by_image, read_results_csv
    from surfemb_core.errors import SurfEmbError
    from surfemb_core.eval.metrics import mssd
    from surfemb_core.eval.symmetry import object_symmetry_transforms
    from surfemb_core.io import save_png
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render import Renderer
    from surfemb_core.viz.outlines import contact_sheet, draw_pose_outlines

    root = Path(args.dataset)
    split = BopSplit(root, args.split)
    objects = load_bop_models(Path(args.models) if args.models else root / "models")
    results = read_results_csv(args.results)
    per_image = by_image(results)
    renderer = Renderer()
    tiles, captions = [], []
    syms_cache: dict[int, np.ndarray] = {}
    for (scene_id, im_id), rows in list(per_image.items())[: max(0, args.max_images)]:
        try:
            rgb = split.rgb(scene_id, im_id)
            K = split.camera(scene_id, im_id).K
            gts = [] if args.no_gt else split.gt(scene_id, im_id)
        except SurfEmbError as err:
            log.warning("scene %d image %d skipped: %s", scene_id, im_id, err)
            continue
        by_obj = defaultdict(list)
        for r in rows:
            if r.obj_id not in objects:
                log.warning("scene %d image %d: unknown object %d skipped", scene_id, im_id,
                            r.obj_id)
                continue
            by_obj[r.obj_id].append(r)
        est, notes = [], []
        for obj_id, rs in sorted(by_obj.items()):
            rs = sorted(rs, key=lambda r: r.score, reverse=True)
            for r in rs[: args.top] if args.top > 0 else rs:
                obj = objects[obj_id]
                est.append((obj, r.pose))
                same = [g for g in gts if g.obj_id == obj_id]
                if same:
                    if obj_id not in syms_cache:
                        syms_cache[obj_id] = object_symmetry_transforms(obj)
                    pts = np.asarray(obj.mesh.vertices, dtype=np.float64)
                    e = min(mssd(r.pose, g.pose, pts, syms_cache[obj_id]) for g in same)
                    notes.append(f"{obj_id}:{e / obj.diameter:.2f}")
        gt_pairs = [(objects[g.obj_id], g.pose) for g in gts
                    if g.obj_id in by_obj and g.obj_id in objects]
        tiles.append(draw_pose_outlines(renderer, rgb, K, est, gt_pairs))
        note = " ".join(notes[:4]) + (f" +{len(notes) - 4}" if len(notes) > 4 else "")
        captions.append(f"s{scene_id} im{im_id}" + (f"  mssd/d {note}" if note else ""))
    if not tiles:
        log.error("no image could be drawn")
        return 1
    sheet = contact_sheet(tiles, captions, args.cols, args.thumb_width)
    save_png(args.out, sheet)
    print(f"wrote {args.out} ({len(tiles)} images; green: estimates, red: ground truth)")
    return 0
