"""Pose estimation over a BOP split: detections + a checkpoint -> a BOP19 results CSV.

For each image of the split (in scene, image order):

1. the detections of the image: a BOP detections JSON, or the stand-in detector
   (:func:`gt_detections`: ground-truth visible boxes, optionally with noise);
2. one crop per detection (``inference_crop`` + ``warp_crop``, 224 px, 1.2 x the box);
3. all crops of the image through the query model in one batch (``infer_queries``, optional
   four-rotation TTA);
4. ``PoseEstimator.estimate_batch`` with each object's surface samples and cached keys (and a
   depth crop in RGB-D mode);
5. the image's rows appended to the CSV (:class:`ResultsLog`: durable, resumable), with the
   image's time = the wall time of steps 2-4 (plus the detector's time when the detections
   JSON gives one), the same on each row as BOP19 wants.

Failures that concern one input never stop the run: a missing or unreadable image, a
detection of an object the checkpoint does not know, a degenerate box: a warning naming it,
and the run goes on. Randomness (box noise, RANSAC) comes from generators seeded by
``(seed, scene_id, im_id)``, so a resumed run produces the same rows as an uninterrupted one.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from surfemb_core.bop.results import Detection, PoseResult, by_image
from surfemb_core.errors import ConfigError, SurfEmbError
from surfemb_core.eval.results_log import ResultsLog
from surfemb_core.geometry.crop import inference_crop, warp_crop

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class InferConfig:
    """Settings of :func:`run_inference`.

    Attributes:
        res: crop side, pixels (224).
        crop_scale: crop side / longer box side (1.2).
        tta: four-rotation test-time augmentation of the query model.
        use_depth: RGB-D mode: pass depth crops to the estimator.
        max_batch: crops per query-model forward.
        n_surface_samples: even surface samples per object (the authors: about 75,000).
        seed: base seed of the per-image generators.
        box_noise: stand-in detector: std of the corner noise, fraction of the box size.
        min_visib_fract: stand-in detector: instances less visible than this get no box
            (BOP19 targets need 0.1).
        device: torch device of the model and estimator.
    """

    res: int = 224
    crop_scale: float = 1.2
    tta: bool = True
    use_depth: bool = False
    max_batch: int = 16
    n_surface_samples: int = 75_000
    seed: int = 0
    box_noise: float = 0.0
    min_visib_fract: float = 0.1
    device: str = "cpu"

    def __post_init__(self) -> None:
        if self.res <= 0 or self.res % 32:
            raise ConfigError(f"res must be a positive multiple of 32, got {self.res}")
        if not self.crop_scale > 0:
            raise ConfigError(f"crop_scale must be > 0, got {self.crop_scale}")
        if self.max_batch < 1:
            raise ConfigError(f"max_batch must be >= 1, got {self.max_batch}")
        if self.n_surface_samples < 4:
            raise ConfigError(f"n_surface_samples must be >= 4, got {self.n_surface_samples}")
        if not 0.0 <= self.box_noise < 1.0:
            raise ConfigError(f"box_noise must be in [0, 1), got {self.box_noise}")


@dataclass
class InferStats:
    """Counts and timings of a run (returned by :func:`run_inference`).

    Attributes:
        images_done: images processed and written in this run.
        images_skipped_resume: images already done by an earlier run (resume).
        images_failed: images skipped because of an error; ``image_errors`` says why.
        crops, poses, failures: crops run, poses written, crops the estimator found no pose for.
        warnings: every warning of the run (image errors included), in order.
        image_errors: one line per failed image.
        image_times_s: seconds per processed image; stage_times_s: seconds per stage, summed.
    """

    images_done: int = 0
    images_skipped_resume: int = 0
    images_failed: int = 0
    crops: int = 0
    poses: int = 0
    failures: int = 0
    warnings: list[str] = field(default_factory=list)
    image_errors: list[str] = field(default_factory=list)
    image_times_s: list[float] = field(default_factory=list)
    stage_times_s: dict[str, float] = field(default_factory=dict)

    def add_stage(self, name: str, seconds: float) -> None:
        self.stage_times_s[name] = self.stage_times_s.get(name, 0.0) + float(seconds)

    @property
    def mean_image_time_s(self) -> float:
        return float(np.mean(self.image_times_s)) if self.image_times_s else float("nan")


def image_generator(seed: int, scene_id: int, im_id: int) -> np.random.Generator:
    """numpy generator of one image (independent of the order images are processed in)."""
    return np.random.default_rng([int(seed), int(scene_id), int(im_id)])


def torch_image_generator(seed: int, scene_id: int, im_id: int,
                          device: str = "cpu") -> torch.Generator:
    """torch generator of one image, seeded from :func:`image_generator`."""
    g = torch.Generator(device=device)
    g.manual_seed(int(image_generator(seed, scene_id, im_id).integers(0, 2**62)))
    return g


def _mask_box_xyxy(mask: np.ndarray) -> np.ndarray | None:
    ys, xs = np.nonzero(mask)
    if xs.size == 0:
        return None
    return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


def gt_detections(split, scene_id: int, im_id: int, rng: np.random.Generator | None = None,
                  noise: float = 0.0, min_visib_fract: float = 0.1) -> list[Detection]:
    """Stand-in detector: the GT visible boxes of an image, optionally noisy.

    The box is ``bbox_visib`` of ``scene_gt_info.json``, or the bounding box of
    ``mask_visib`` when that entry is empty. With ``noise > 0`` every corner moves by
    ``N(0, noise x box width / height)`` drawn from ``rng`` (x1, y1, x2, y2 in that order, one
    instance after the other), and a box is kept at least 2 px wide and high around its centre.

    Args:
        split: a ``BopSplit``.
        scene_id, im_id: the image.
        rng: generator of the noise (required when ``noise > 0``).
        noise: corner noise, fraction of the box size.
        min_visib_fract: skip instances less visible than this.

    Returns:
        Detections with score 1 and no time, in GT order.
    """
    if noise > 0 and rng is None:
        raise ConfigError("gt_detections: noise > 0 needs an explicit rng")
    out = []
    gts, infos = split.gt(scene_id, im_id), split.gt_info(scene_id, im_id)
    for g, (gt, info) in enumerate(zip(gts, infos)):
        if info.visib_fract < min_visib_fract or info.px_count_visib <= 0:
            continue
        x, y, w, h = info.bbox_visib.astype(np.float64)
        box = np.array([x, y, x + w, y + h]) if w > 0 and h > 0 else None
        if box is None:
            try:
                box = _mask_box_xyxy(split.mask(scene_id, im_id, g, visib=True))
            except SurfEmbError as err:
                log.warning("scene %d image %d instance %d: no box (%s)", scene_id, im_id, g, err)
                continue
            if box is None:
                continue
        if noise > 0:
            bw, bh = box[2] - box[0], box[3] - box[1]
            box = box + rng.normal(0.0, noise, 4) * np.array([bw, bh, bw, bh])
            cx, cy = (box[0] + box[2]) / 2, (box[1] + box[3]) / 2
            box = np.array([min(box[0], cx - 1), min(box[1], cy - 1),
                            max(box[2], cx + 1), max(box[3], cy + 1)])
        out.append(Detection(scene_id, im_id, gt.obj_id, 1.0,
                             np.array([box[0], box[1], box[2] - box[0], box[3] - box[1]])))
    return out


@dataclass(frozen=True)
class ObjectSurfaceSource:
    """Builds (and caches) the estimator's ``ObjectSurface`` of each object.

    Attributes:
        model: the SurfEmbModel.
        objects: obj_id -> ObjectModel (mm).
        normalisation: obj_id -> (center (3,) mm, radius mm) of the checkpoint; falls back to
            the object's own bounding sphere.
        n_samples: even surface samples per object.
        cache_dir: surface-sample cache folder (None: the default).
    """

    model: object
    objects: Mapping[int, object]
    normalisation: Callable[[int], tuple[np.ndarray, float]] | None = None
    n_samples: int = 75_000
    cache_dir: str | None = None
    _cache: dict = field(default_factory=dict, compare=False, repr=False)

    def get(self, obj_id: int):
        from surfemb_core.models.inference import object_keys
        from surfemb_core.objects.sampling import even_surface_samples
        from surfemb_core.pose import ObjectSurface

        if obj_id in self._cache:
            return self._cache[obj_id]
        obj = self.objects[obj_id]
        samples = even_surface_samples(obj, n=self.n_samples, cache_dir=self.cache_dir)
        pts = np.asarray(samples.points, dtype=np.float64)
        if self.normalisation is not None:
            center, radius = self.normalisation(obj_id)
            pts_norm = (pts - center) / radius
        else:
            pts_norm = obj.normalize(pts)
        keys = object_keys(self.model, obj_id, pts_norm.astype(np.float32))
        surf = ObjectSurface(points=torch.from_numpy(pts.astype(np.float32)).to(keys.device),
                             normals=torch.from_numpy(
                                 np.asarray(samples.normals, np.float32)).to(keys.device),
                             keys=keys, diameter=float(obj.diameter))
        self._cache[obj_id] = surf
        return surf


def run_inference(split, model, estimator, surfaces: ObjectSurfaceSource, out_csv,
                  detections: Sequence[Detection] | None = None,
                  config: InferConfig = InferConfig(), images: Iterable[tuple[int, int]] | None
                  = None, resume: bool = True, progress: bool = False) -> InferStats:
    """Estimate the poses of every detection of a split and write a BOP19 results CSV.

    Args:
        split: ``BopSplit``.
        model: ``SurfEmbModel`` (eval mode, on ``config.device``).
        estimator: ``surfemb_core.pose.PoseEstimator`` (``estimate_batch`` or ``estimate``).
        surfaces: the per-object surfaces and keys.
        out_csv: results CSV path (appended to and resumed when it exists and ``resume``).
        detections: BOP detections; None: the stand-in GT-box detector.
        config: settings.
        images: (scene_id, im_id) pairs to process (default: every image of the split, or of the
            detections when they are given).
        resume: skip images already in the CSV (see :class:`ResultsLog`).
        progress: tqdm progress bar.

    Returns:
        InferStats.
    """
    stats = InferStats()
    rlog = ResultsLog(out_csv, resume=resume)
    dets_by_image = by_image(detections) if detections is not None else None
    if images is None:
        images = sorted(dets_by_image) if dets_by_image is not None else list(split.images())
    images = list(images)
    known = set(int(i) for i in model.obj_ids) & set(int(i) for i in surfaces.objects)
    warned_unknown: set[int] = set()
    it: Iterable = images
    bar = None
    if progress:
        from tqdm import tqdm

        bar = it = tqdm(images, desc="infer", unit="img")
    for scene_id, im_id in it:
        if rlog.is_done(scene_id, im_id):
            stats.images_skipped_resume += 1
            continue
        try:
            rows = _infer_image(split, model, estimator, surfaces, scene_id, im_id,
                                dets_by_image, config, known, warned_unknown, stats)
        except (SurfEmbError, OSError, cv2.error) as err:
            msg = f"scene {scene_id} image {im_id}: skipped ({err})"
            log.warning(msg)
            stats.warnings.append(msg)
            stats.image_errors.append(msg)
            stats.images_failed += 1
            continue
        rlog.append_image(scene_id, im_id, rows)
        stats.images_done += 1
        if bar is not None and stats.image_times_s:
            bar.set_postfix(s_per_img=f"{stats.mean_image_time_s:.2f}", poses=stats.poses)
    return stats


def _infer_image(split, model, estimator, surfaces, scene_id, im_id, dets_by_image, config,
                 known, warned_unknown, stats) -> list[PoseResult]:
    from surfemb_core.models.inference import infer_queries
    from surfemb_core.pose import CropObservation

    rgb = split.rgb(scene_id, im_id)
    K = split.camera(scene_id, im_id).K
    depth = split.depth(scene_id, im_id) if config.use_depth else None
    if dets_by_image is None:
        rng = image_generator(config.seed, scene_id, im_id)
        dets = gt_detections(split, scene_id, im_id, rng, config.box_noise,
                             config.min_visib_fract)
    else:
        dets = dets_by_image.get((scene_id, im_id), [])
    t0 = time.perf_counter()
    crops, kept = [], []
    for d in dets:
        if d.obj_id not in known:
            msg = (f"scene {scene_id} image {im_id}: detection of unknown object {d.obj_id} "
                   f"ignored (checkpoint objects {sorted(known)})")
            if d.obj_id not in warned_unknown:
                log.warning(msg)
                warned_unknown.add(d.obj_id)
            stats.warnings.append(msg)
            continue
        try:
            crops.append(inference_crop(d.box_xyxy, K, config.res, config.crop_scale))
        except SurfEmbError as err:
            msg = f"scene {scene_id} image {im_id}: detection {d.bbox_xywh.tolist()} " \
                  f"of object {d.obj_id} ignored ({err})"
            log.warning(msg)
            stats.warnings.append(msg)
            continue
        kept.append(d)
    if not kept:
        stats.image_times_s.append(time.perf_counter() - t0)
        return []
    crops_rgb = np.stack([warp_crop(rgb, c) for c in crops])  # (B, res, res, 3) uint8
    t1 = time.perf_counter()
    q = infer_queries(model, crops_rgb, [d.obj_id for d in kept], tta=config.tta,
                      device=config.device, max_batch=config.max_batch)
    t2 = time.perf_counter()
    obs = []
    for i, c in enumerate(crops):
        dcrop = None
        if depth is not None:
            dcrop = torch.from_numpy(warp_crop(depth.astype(np.float32), c, cv2.INTER_NEAREST))
        obs.append(CropObservation(q.mask_logits[i], q.queries[i], c.K_crop, dcrop))
    surfs = [surfaces.get(d.obj_id) for d in kept]
    t3 = time.perf_counter()
    gen = torch_image_generator(config.seed, scene_id, im_id)
    if hasattr(estimator, "estimate_batch"):
        ests = estimator.estimate_batch(obs, surfs, gen)
    else:
        ests = [estimator.estimate(o, s, gen) for o, s in zip(obs, surfs)]
    t4 = time.perf_counter()
    # a detector time is given per image on each detection: count it once
    det_times = {d.time_s for d in dets if d.time_s is not None}
    det_time = max(det_times) if det_times else 0.0
    img_time = (t2 - t0) + (t4 - t3) + det_time  # one-time key computation excluded
    stats.image_times_s.append(img_time)
    stats.add_stage("crop", t1 - t0)
    stats.add_stage("query", t2 - t1)
    stats.add_stage("surfaces", t3 - t2)
    stats.add_stage("estimate", t4 - t3)
    stats.crops += len(kept)
    rows = []
    for d, e in zip(kept, ests):
        if e.pose is None or not np.isfinite(e.score):
            stats.failures += 1
            log.debug("scene %d image %d object %d: no pose (%s)", scene_id, im_id, d.obj_id,
                      e.failure)
            continue
        stats.poses += 1
        rows.append(PoseResult(scene_id, im_id, d.obj_id, float(e.score), e.pose, img_time))
    return rows
