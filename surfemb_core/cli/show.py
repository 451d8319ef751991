"""``surfemb show``: PNGs of query/key embeddings and correspondence distributions.

Example::

    surfemb show --checkpoint run/model.pt --dataset data/synth --split train_pbr \\
        --scene 0 --image 0 --out pictures/

For every ground-truth instance of the image whose object the checkpoint knows (and that is at
least 10 % visible), the crop around its visible box is run through the query model, and these
pictures are written to ``--out`` (``s<scene>_i<image>_g<gt index>_obj<id>_<name>.png``):
``crop`` (with the chosen pixels marked), ``mask`` (predicted mask probability), ``query``
(query image), ``keys`` (keys of the ground-truth object coordinates), ``dist_<k>`` (the
correspondence distribution of pixel k drawn on the object at its ground-truth pose) and
``sheet`` (all of them side by side).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from surfemb_core.errors import ConfigError

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, required=True, help="project checkpoint")
    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder")
    parser.add_argument("--split", default="train_pbr", help="split folder (default train_pbr)")
    parser.add_argument("--scene", type=int, default=0)
    parser.add_argument("--image", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    parser.add_argument("--objects", type=Path, default=None,
                        help="objects YAML or models folder (default DATASET/models)")
    parser.add_argument("--instances", default=None,
                        help="comma-separated ground-truth indices (default: all)")
    parser.add_argument("--pixels", default=None,
                        help="query pixels 'u,v;u,v' in crop coordinates (default: 3 random "
                             "pixels of the silhouette)")
    parser.add_argument("--n-pixels", type=int, default=3)
    parser.add_argument("--res", type=int, default=224, help="crop side, pixels")
    parser.add_argument("--n-samples", type=int, default=20_000,
                        help="even surface samples for the distributions (default 20000)")
    parser.add_argument("--no-tta", action="store_true", help="no rotation ensemble")
    parser.add_argument("--min-visib", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu")


def parse_pixels(text: str) -> list[tuple[int, int]]:
    """'u,v;u,v' -> [(u, v), ...]."""
    try:
        pts = [tuple(int(x) for x in p.split(",")) for p in text.split(";") if p.strip()]
    except ValueError:
        raise ConfigError(f"--pixels must look like '10,20;30,40', got {text!r}") from None
    if not pts or any(len(p) != 2 for p in pts):
        raise ConfigError(f"--pixels must look like '10,20;30,40', got {text!r}")
    return pts


def run(args: argparse.Namespace) -> int:
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.io import save_png
    from surfemb_core.models.checkpoint import check_objects, load_checkpoint
    from surfemb_core.objects import load_objects
    from surfemb_core.render.renderer import get_renderer
    from surfemb_core.viz.embeddings import crop_embedding_pictures

    objects = load_objects(args.objects or args.dataset / "models")
    ck = load_checkpoint(args.checkpoint, map_location=args.device)
    known = {o.obj_id for o in ck.objects}
    check_objects(ck.spec, [o for i, o in objects.items() if i in known], args.checkpoint)
    pixels = parse_pixels(args.pixels) if args.pixels else None
    split = BopSplit(args.dataset, args.split)
    rgb = split.rgb(args.scene, args.image)
    K = split.camera(args.scene, args.image).K
    gts = split.gt(args.scene, args.image)
    infos = split.gt_info(args.scene, args.image)
    chosen = (range(len(gts)) if args.instances is None
              else [int(x) for x in args.instances.split(",")])
    rng = np.random.default_rng(args.seed)
    renderer = get_renderer()
    written = []
    for g in chosen:
        if not 0 <= g < len(gts):
            raise ConfigError(f"--instances: no ground-truth instance {g} (image has {len(gts)})")
        gt, info = gts[g], infos[g]
        if gt.obj_id not in known or gt.obj_id not in objects:
            log.info("instance %d: object %d not in the checkpoint, skipped", g, gt.obj_id)
            continue
        x, y, w, h = (int(v) for v in info.bbox_visib)
        if w <= 0 or h <= 0 or info.visib_fract < args.min_visib:
            log.info("instance %d: visible fraction %.2f, skipped", g, info.visib_fract)
            continue
        obj = objects[gt.obj_id]
        pics = crop_embedding_pictures(
            ck.model, obj, _normalisation(ck, obj), rgb, K, (x, y, x + w, y + h), gt.pose,
            renderer, res=args.res, tta=not args.no_tta, device=args.device,
            n_samples=args.n_samples, pixels=pixels, n_pixels=args.n_pixels, rng=rng)
        if pics is None:
            log.info("instance %d: the object is not visible in its crop, skipped", g)
            continue
        stem = f"s{args.scene:06d}_i{args.image:06d}_g{g}_obj{gt.obj_id:06d}"
        for name, img in pics.pictures.items():
            written.append(save_png(args.out / f"{stem}_{name}.png", img))
        print(f"instance {g} (object {gt.obj_id}, {obj.name}): pixels {pics.pixels} -> "
              f"{args.out / (stem + '_sheet.png')}")
    if not written:
        log.warning("no instance of scene %d image %d could be drawn", args.scene, args.image)
        return 1
    return 0


def _normalisation(ck, obj) -> tuple[np.ndarray, float]:
    """The checkpoint's (center mm, radius mm) for ``obj``; the object's own sphere when the
    checkpoint stores none (older files)."""
    from surfemb_core.errors import CheckpointError

    try:
        return ck.normalisation(obj.obj_id)
    except CheckpointError:
        return np.asarray(obj.center, np.float64), float(obj.radius)
