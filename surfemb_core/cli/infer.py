"""``surfemb infer``: estimate poses on a BOP split and write a BOP19 results CSV.

Examples::

    # ground-truth visible boxes as the stand-in detector, RGB only
    surfemb infer --dataset data/synth --split test --checkpoint ckpt.pt --gt-boxes \\
        --out out/results.csv
    # BOP default detections, RGB-D
    surfemb infer --dataset data/lmo --split test --checkpoint ckpt.pt \\
        --detections dets.json --depth --out out/results.csv

The run is resumable: run the same command again after an interruption and it continues with
the first unfinished image (``--fresh`` starts over).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True, help="BOP dataset root")
    parser.add_argument("--split", default="test", help="split folder (default: test)")
    parser.add_argument("--checkpoint", required=True,
                        help="project checkpoint (surfemb train / import-checkpoint), or an "
                             "authors' .ckpt (object ids = the sorted ids of the models)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--detections", help="BOP detections JSON (scene_id, image_id, "
                                          "category_id, score, bbox, time)")
    src.add_argument("--gt-boxes", action="store_true",
                     help="stand-in detector: ground-truth visible boxes")
    parser.add_argument("--box-noise", type=float, default=0.0,
                        help="with --gt-boxes: corner noise std, fraction of the box size")
    parser.add_argument("--min-visib", type=float, default=0.1,
                        help="with --gt-boxes: skip instances less visible (default 0.1)")
    parser.add_argument("--depth", action="store_true", help="RGB-D: use the depth images")
    parser.add_argument("--models", default=None, help="models folder (default DATASET/models)")
    parser.add_argument("--out", required=True, help="results CSV to write / resume")
    parser.add_argument("--fresh", action="store_true", help="start over instead of resuming")
    parser.add_argument("--no-tta", action="store_true", help="no rotation TTA")
    parser.add_argument("--crop-res", type=int, default=224,
                        help="crop side, pixels, multiple of 32 (default 224, as trained)")
    parser.add_argument("--device", default=None, help="torch device (default: cuda if "
                                                       "available, else cpu)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the per-image generators")
    parser.add_argument("--surface-samples", type=int, default=75_000,
                        help="even surface samples per object (default 75000)")
    parser.add_argument("--hypotheses", type=int, default=None,
                        help="estimator n_samples (default: EstimatorConfig's)")
    parser.add_argument("--no-refine", action="store_true", help="skip pose refinement")
    parser.add_argument("--max-images", type=int, default=None,
                        help="process at most this many images (in order)")
    parser.add_argument("--scenes", default=None, help="comma-separated scene ids to process")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def load_model_any(path: Path, objects: dict, device: str):
    """(model, normalisation function or None) from a project or an authors' checkpoint."""
    from surfemb_core.errors import CheckpointError
    from surfemb_core.models.checkpoint import load_checkpoint, read_spec

    try:
        spec = read_spec(path)
    except CheckpointError as err:
        from surfemb_core.models.authors import import_authors_checkpoint

        log.info("%s is not a project checkpoint (%s); trying the authors' format", path, err)
        model, _ = import_authors_checkpoint(path, sorted(objects))
        return model.to(device).eval(), None
    ids = {int(d["id"]) for d in spec.get("objects", [])}
    usable = {i: o for i, o in objects.items() if i in ids}
    if not usable:
        raise CheckpointError(f"{path}: none of the dataset's objects {sorted(objects)} is in "
                              f"the checkpoint (ids {sorted(ids)})")
    ck = load_checkpoint(path, usable, map_location=device)
    return ck.model.eval(), ck.normalisation


def run(args: argparse.Namespace) -> int:
    import torch

    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import read_detections_json
    from surfemb_core.errors import SurfEmbError
    from surfemb_core.eval.infer import InferConfig, ObjectSurfaceSource, run_inference
    from surfemb_core.objects import load_bop_models
    from surfemb_core.pose import EstimatorConfig, PoseEstimator

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    root = Path(args.dataset)
    split = BopSplit(root, args.split)
    objects = load_bop_models(Path(args.models) if args.models else root / "models")
    model, normalisation = load_model_any(Path(args.checkpoint), objects, device)
    cfg = InferConfig(res=args.crop_res, tta=not args.no_tta, use_depth=args.depth, seed=args.seed,
                      box_noise=args.box_noise, min_visib_fract=args.min_visib,
                      n_surface_samples=args.surface_samples, device=device)
    est_kwargs = {}
    if args.hypotheses is not None:
        est_kwargs["n_samples"] = args.hypotheses
    if args.no_refine:
        est_kwargs["refine"] = False
    if not args.depth:
        est_kwargs["depth_adjust"] = False
    estimator = PoseEstimator(EstimatorConfig(**est_kwargs), device=device)
    surfaces = ObjectSurfaceSource(model, objects, normalisation, cfg.n_surface_samples)
    detections = read_detections_json(args.detections) if args.detections else None
    if detections is not None:
        images = sorted({(d.scene_id, d.im_id) for d in detections})
    else:
        images = list(split.images())
    if args.scenes:
        keep = {int(s) for s in args.scenes.split(",") if s.strip()}
        images = [k for k in images if k[0] in keep]
    if args.max_images is not None:
        images = images[: args.max_images]
    stats = run_inference(split, model, estimator, surfaces, args.out, detections, cfg,
                          images=images, resume=not args.fresh, progress=not args.no_progress)
    summary = {
        "out": str(args.out), "device": device, "images_done": stats.images_done,
        "images_skipped_resume": stats.images_skipped_resume,
        "images_failed": stats.images_failed, "crops": stats.crops, "poses": stats.poses,
        "estimator_failures": stats.failures, "warnings": len(stats.warnings),
        "mean_time_per_image_s": None if not stats.image_times_s else stats.mean_image_time_s,
        "stage_times_s": {k: round(v, 3) for k, v in stats.stage_times_s.items()},
    }
    print(json.dumps(summary))
    if stats.images_done == 0 and stats.images_skipped_resume == 0:
        # nothing was written: say why in one line and fail (exit 1)
        if stats.image_errors:
            more = len(stats.image_errors) - 1
            why = stats.image_errors[0] + (f" (and {more} more)" if more else "")
            raise SurfEmbError(f"no image succeeded ({stats.images_failed} failed): {why}")
        raise SurfEmbError(f"no image to process in {root / args.split} (check --scenes, "
                           "--max-images and the detections)")
    return 0
