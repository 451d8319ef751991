"""The per-frame path, free of ROS: detections of one frame -> crops -> poses.

One call of :meth:`FramePipeline.process` does, for one colour frame and its 2D detections:

1. **selection**: detections below ``score_threshold``, of unknown objects, with degenerate
   or off-image boxes, beyond ``max_instances_per_class`` (the best-scoring ones of an object
   are kept) or beyond ``max_detections`` are skipped, each with a ``failure`` saying why;
2. **crops**: ``inference_crop`` (``crop_res`` px, ``crop_scale`` x the box) + ``warp_crop``
   of the RGB (and, in RGB-D mode, of the depth with nearest-neighbour sampling);
3. **query**: all crops of the frame through the query model in **one batch**
   (:class:`NetworkQueryModel`: ``infer_queries`` with optional four-rotation TTA);
4. **estimate**: ``PoseEstimator.estimate_batch`` with a generator seeded from the caller's
   ``seed_key`` (e.g. ``(seed, stamp_sec, stamp_nanosec)``), so the same frame gives the same
   poses whichever path runs it (the ROS node, offline bag replay, a direct call);
5. **uncertainty** (when ``surfemb_core.pose.uncertainty`` is installed): the top-k distinct
   hypotheses and the 6x6 pose covariance of every estimate.

Test seam: the query model is anything with the :class:`QueryModel` call signature.
:class:`OracleQueryModel` is such a model for tests and benchmarks: it knows the true poses
of the frame and returns the queries a perfect network would give (keys are a known function
of the object coordinates, see ``surfemb_core.pose.synthetic``), so pose values can be checked
exactly without a trained network. Build its pipeline with :func:`oracle_pipeline`; inject
it into the ROS node through the node's ``pipeline_factory`` argument (docs/node.md).

Example:
    >>> pipe = load_pipeline(PipelineParams())                      # doctest: +SKIP
    >>> res = pipe.process(FrameInput(rgb, K, None, (BoxDetection(1, box, 0.9),)), (0, 12, 0))
    >>> res.instances[0].estimate.pose.t_cam_obj                    # doctest: +SKIP
"""

from __future__ import annotations

import hashlib
import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
import torch

from surfemb_core.errors import ConfigError, ShapeError, SurfEmbError
from surfemb_core.geometry.crop import CropTransform, inference_crop, warp_crop
from surfemb_core.geometry.pose import Pose, check_K
from surfemb_core.models.inference import QueryOutput
from surfemb_core.pose.config import EstimatorConfig
from surfemb_core.pose.estimator import PoseEstimator
from surfemb_core.pose.types import CropObservation, ObjectSurface, PoseEstimate

log = logging.getLogger(__name__)

__all__ = [
    "BoxDetection",
    "FrameInput",
    "FramePipeline",
    "FrameResult",
    "InstanceResult",
    "NetworkQueryModel",
    "OracleQueryModel",
    "PipelineConfig",
    "PipelineParams",
    "QueryModel",
    "frame_generator",
    "load_pipeline",
    "oracle_pipeline",
    "oracle_surfaces",
    "synthetic_frame",
]


# --------------------------------------------------------------------------- data
@dataclass(frozen=True)
class BoxDetection:
    """One 2D detection in a frame.

    Attributes:
        obj_id: object id (after the detector class id -> object mapping).
        box_xyxy: (4,) float64 (x1, y1, x2, y2), pixels of the colour image.
        score: detector score.
        det_id: the input detection's id, carried to the output.
    """

    obj_id: int
    box_xyxy: np.ndarray
    score: float
    det_id: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "obj_id", int(self.obj_id))
        object.__setattr__(
            self, "box_xyxy", np.asarray(self.box_xyxy, dtype=np.float64).reshape(-1)
        )
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "det_id", str(self.det_id))


@dataclass(frozen=True)
class FrameInput:
    """One frame: colour, intrinsics, optional registered depth, detections.

    Attributes:
        rgb: (H, W, 3) uint8 RGB.
        K: (3, 3) float64 OpenCV intrinsics of ``rgb`` (pixel centres at integers).
        depth_mm: optional (H, W) float32 depth registered to ``rgb``, millimetres, 0 = invalid
            (non-finite values are treated as invalid).
        detections: the frame's 2D detections, in the detector's order.
    """

    rgb: np.ndarray
    K: np.ndarray
    depth_mm: np.ndarray | None
    detections: tuple[BoxDetection, ...]

    def __post_init__(self) -> None:
        rgb = np.asarray(self.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ShapeError(
                f"FrameInput.rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}"
            )
        if rgb.shape[0] < 1 or rgb.shape[1] < 1:
            raise ShapeError(f"FrameInput.rgb is empty: {rgb.shape}")
        object.__setattr__(self, "K", check_K(self.K, "FrameInput.K"))
        if self.depth_mm is not None:
            d = np.asarray(self.depth_mm)
            if d.shape != rgb.shape[:2]:
                raise ShapeError(
                    f"FrameInput.depth_mm must be (H, W) = {rgb.shape[:2]}, got {d.shape}"
                )
        object.__setattr__(self, "detections", tuple(self.detections))

    @property
    def height(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def width(self) -> int:
        return int(self.rgb.shape[1])


@dataclass(frozen=True)
class InstanceResult:
    """The outcome for one detection.

    Attributes:
        detection: the input detection.
        estimate: the estimator's answer, or None when the detection was skipped before
            estimation (``failure`` says why). An estimate whose ``pose`` is None also has
            ``failure`` set (the estimator's reason).
        failure: None when a pose was estimated, else a human-readable reason.
        alternatives: top-k distinct pose hypotheses, best first (the items of
            ``surfemb_core.pose.uncertainty.distinct_hypotheses``); () when unavailable.
        covariance: (6, 6) float64 pose covariance, ``[x, y, z (mm), rx, ry, rz (rad)]``
            (see ``surfemb_core.pose.uncertainty.pose_covariance``), or None.
        crop: the crop used (None when skipped before cropping).
    """

    detection: BoxDetection
    estimate: PoseEstimate | None
    failure: str | None
    alternatives: tuple[Any, ...] = ()
    covariance: np.ndarray | None = None
    crop: CropTransform | None = None

    @property
    def ok(self) -> bool:
        return self.estimate is not None and self.estimate.pose is not None

    @property
    def pose(self) -> Pose | None:
        return self.estimate.pose if self.estimate is not None else None


@dataclass(frozen=True)
class FrameResult:
    """The outcome for one frame.

    Attributes:
        instances: one per input detection, in detection order.
        timings: seconds per stage: ``select``, ``crop``, ``query``, ``estimate``,
            ``uncertainty``, ``total`` (wall clock).
    """

    instances: tuple[InstanceResult, ...]
    timings: dict[str, float]

    @property
    def poses(self) -> list[tuple[InstanceResult, Pose]]:
        """(instance, pose) of every estimated instance, in detection order."""
        return [(r, r.pose) for r in self.instances if r.ok]


@dataclass(frozen=True)
class PipelineConfig:
    """Settings of :class:`FramePipeline` (validated).

    Attributes:
        crop_res: crop side, pixels; a positive multiple of 32 for the network (224 trained).
        crop_scale: crop side / longer box side (1.2).
        tta: four-rotation test-time augmentation of the query model.
        use_depth: pass depth crops to the estimator when the frame has depth.
        score_threshold: detections scoring below this are skipped.
        max_instances_per_class: at most this many detections per object (the best scores).
        max_detections: at most this many detections per frame are estimated (best scores).
        max_batch: crops per query-model forward (memory bound; all crops are one call).
        top_k: distinct hypotheses kept per instance (0 disables).
        covariance: estimate the 6x6 pose covariance of each instance.
        warm_start: :meth:`FramePipeline.process` passes the given prior poses to the
            estimator (tracking).
    """

    crop_res: int = 224
    crop_scale: float = 1.2
    tta: bool = False
    use_depth: bool = True
    score_threshold: float = 0.0
    max_instances_per_class: int = 10
    max_detections: int = 32
    max_batch: int = 16
    top_k: int = 3
    covariance: bool = True
    warm_start: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.crop_res, int) or self.crop_res < 32 or self.crop_res % 32:
            raise ConfigError(f"crop_res must be a positive multiple of 32, got {self.crop_res!r}")
        if not (math.isfinite(self.crop_scale) and self.crop_scale > 0):
            raise ConfigError(f"crop_scale must be > 0, got {self.crop_scale!r}")
        if not math.isfinite(self.score_threshold):
            raise ConfigError(f"score_threshold must be finite, got {self.score_threshold!r}")
        for name in ("max_instances_per_class", "max_detections", "max_batch"):
            if getattr(self, name) < 1:
                raise ConfigError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.top_k < 0:
            raise ConfigError(f"top_k must be >= 0, got {self.top_k!r}")


def frame_generator(
    seed_key: Sequence[int], device: str | torch.device = "cpu"
) -> torch.Generator:
    """The torch generator of one frame, seeded from a key of integers.

    ``seed_key`` such as ``(seed, stamp_sec, stamp_nanosec)`` or ``(seed, scene_id, im_id)``
    (the latter equals ``eval.infer.torch_image_generator``). Negative entries are taken
    modulo 2**64.
    """
    key = [int(k) % (1 << 64) for k in seed_key]
    g = torch.Generator(device=device)
    g.manual_seed(int(np.random.default_rng(key).integers(0, 2**62)))
    return g


# --------------------------------------------------------------------------- query models
class QueryModel(Protocol):
    """What the pipeline calls to turn crops into mask logits and queries (the test seam).

    Args:
        crops_rgb: (B, res, res, 3) uint8 RGB crops.
        obj_ids: (B,) object id of each crop.
        crops: the B crop transforms (``K_crop``, ``M``).
        frame: the whole frame the crops come from.

    Returns:
        ``QueryOutput`` with mask logits (B, res, res) and queries (B, res, res, E).
    """

    def __call__(
        self,
        crops_rgb: np.ndarray,
        obj_ids: Sequence[int],
        crops: Sequence[CropTransform],
        frame: FrameInput,
    ) -> QueryOutput: ...


class NetworkQueryModel:
    """The trained network as a :class:`QueryModel` (``infer_queries``, one call per frame).

    Args:
        model: a ``SurfEmbModel`` (eval mode, on ``device``).
        tta: four-rotation test-time augmentation.
        device: inference device.
        max_batch: crops per forward.
    """

    def __init__(self, model, tta: bool = False, device: str = "cpu", max_batch: int = 16):
        self.model = model
        self.tta = bool(tta)
        self.device = device
        self.max_batch = int(max_batch)

    @property
    def obj_ids(self) -> list[int]:
        return [int(i) for i in self.model.obj_ids]

    def __call__(self, crops_rgb, obj_ids, crops, frame) -> QueryOutput:
        from surfemb_core.models.inference import infer_queries

        return infer_queries(self.model, crops_rgb, list(obj_ids), tta=self.tta,
                             device=self.device, max_batch=self.max_batch)


class OracleQueryModel:
    """A perfect "network" for tests: queries are known keys of the true object coordinates.

    For a crop of object ``o`` it takes the true pose of ``o`` in the frame (the instance whose
    projected centre is nearest to the crop centre when there are several), z-buffers
    ``n_render_points`` surface points at the crop's intrinsics (``pose.synthetic.point_render``,
    no OpenGL, so it runs in any thread), and returns mask logits ``+-mask_logit`` from the
    silhouette and queries ``query_scale * key_fn(normalised coords) + noise``. The noise is
    drawn from a generator seeded by the crop itself (object id and crop matrix), so the
    same frame always gets the same queries. A smaller ``query_scale`` gives blurrier
    correspondence distributions.

    Args:
        objects: obj_id -> ``ObjectModel`` (mm).
        truth: obj_id -> true poses (a ``Pose`` or a list of them), or a callable
            ``frame -> that mapping`` (for a stream of different frames).
        key_fn: normalised coordinates (N, 3) -> keys (N, E); default
            ``fourier_key_fn(12)``. :func:`oracle_surfaces` must use the same one.
        n_render_points: surface points z-buffered per object (dense enough for ``crop_res``).
        query_scale, noise, mask_logit: see ``pose.synthetic.make_oracle_crop``.
        seed: base seed of the per-crop noise.
    """

    def __init__(
        self,
        objects: Mapping[int, Any],
        truth: Mapping[int, Pose | Sequence[Pose]] | Callable[[FrameInput], Mapping] | None,
        key_fn: Callable[[np.ndarray], np.ndarray] | None = None,
        n_render_points: int = 30_000,
        query_scale: float = 20.0,
        noise: float = 0.05,
        mask_logit: float = 6.0,
        seed: int = 0,
    ):
        from surfemb_core.objects.sampling import uniform_surface_samples
        from surfemb_core.pose.synthetic import fourier_key_fn

        self.objects = dict(objects)
        self.truth = truth if truth is not None else {}
        self.key_fn = key_fn or fourier_key_fn(12)
        self.query_scale = float(query_scale)
        self.noise = float(noise)
        self.mask_logit = float(mask_logit)
        self.seed = int(seed)
        self._points = {}
        for oid, obj in self.objects.items():
            s = uniform_surface_samples(obj, n_render_points, np.random.default_rng([seed, oid]))
            self._points[oid] = (np.asarray(s.points, np.float64),
                                 np.asarray(s.normals, np.float64))

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.objects)

    def set_truth(self, truth) -> None:
        """Replace the true poses (mapping or callable, see the class docstring)."""
        self.truth = truth

    def _poses(self, frame: FrameInput, obj_id: int) -> list[Pose]:
        t = self.truth(frame) if callable(self.truth) else self.truth
        p = t.get(obj_id) if t is not None else None
        if p is None:
            return []
        return [p] if isinstance(p, Pose) else list(p)

    def __call__(self, crops_rgb, obj_ids, crops, frame) -> QueryOutput:
        from surfemb_core.pose.synthetic import point_render

        B = len(crops)
        res = crops[0].res
        E = self.key_fn(np.zeros((1, 3))).shape[1]
        masks = np.full((B, res, res), -self.mask_logit, np.float32)
        queries = np.zeros((B, res, res, E), np.float32)
        for b, (oid, crop) in enumerate(zip(obj_ids, crops)):
            digest = hashlib.sha256(np.round(crop.M, 9).tobytes()).digest()[:8]
            rng = np.random.default_rng([self.seed, int(oid), int.from_bytes(digest, "little")])
            poses = self._poses(frame, int(oid))
            if poses and int(oid) in self._points:
                pts, nrm = self._points[int(oid)]
                obj = self.objects[int(oid)]
                c = np.array([(res - 1) / 2.0] * 2)
                uv = [_project_point(crop.K_crop, p.R_cam_obj @ obj.center + p.t_cam_obj)
                      for p in poses]
                pose = poses[int(np.argmin([np.linalg.norm(u - c) for u in uv]))]
                img, mask, _ = point_render(pts, nrm, crop.K_crop, pose, res)
                masks[b][mask] = self.mask_logit
                queries[b][mask] = self.query_scale * self.key_fn(obj.normalize(pts[img[mask]]))
            queries[b] += rng.normal(
                0.0, self.noise * self.query_scale / np.sqrt(E), size=(res, res, E)
            ).astype(np.float32)
        return QueryOutput(mask_logits=torch.from_numpy(masks), queries=torch.from_numpy(queries))


def _project_point(K: np.ndarray, x: np.ndarray) -> np.ndarray:
    p = K @ x
    return p[:2] / max(p[2], 1e-9)


def oracle_surfaces(
    objects: Mapping[int, Any],
    key_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    n_samples: int = 2_000,
    cache_dir: str | Path | None = None,
) -> dict[int, ObjectSurface]:
    """The ``ObjectSurface`` of each object for :class:`OracleQueryModel` (same ``key_fn``).

    Surface samples are the even (Poisson-disk, cached) samples of each object.
    """
    from surfemb_core.objects.sampling import even_surface_samples
    from surfemb_core.pose.synthetic import fourier_key_fn

    key_fn = key_fn or fourier_key_fn(12)
    out = {}
    for oid, obj in objects.items():
        s = even_surface_samples(obj, n=n_samples, cache_dir=cache_dir)
        pts = np.asarray(s.points, np.float32)
        out[int(oid)] = ObjectSurface(points=pts, normals=np.asarray(s.normals, np.float32),
                                      keys=key_fn(obj.normalize(pts.astype(np.float64))),
                                      diameter=float(obj.diameter))
    return out


# --------------------------------------------------------------------------- pipeline
class FramePipeline:
    """Crops -> one batched query forward -> ``estimate_batch`` -> per-instance results.

    Args:
        model: a ``SurfEmbModel`` (wrapped in :class:`NetworkQueryModel` with the config's
            TTA / batch settings) or any :class:`QueryModel` (e.g. :class:`OracleQueryModel`).
        surfaces: obj_id -> ``ObjectSurface`` (points mm, normals, keys, diameter) of every
            object the pipeline serves.
        estimator: the ``PoseEstimator``.
        config: pipeline settings.
        objects: optional obj_id -> ``ObjectModel`` (names, meshes; used by the ROS node).
        device: device of the network and estimator ("cpu", "cuda", ...).

    Attributes:
        class_map: detector class id (str) -> obj_id (filled by :func:`load_pipeline`).
        load_errors: object name -> why it is not served (filled by :func:`load_pipeline`).
        meshes: obj_id -> (mesh file, units) (filled by :func:`load_pipeline`).
    """

    def __init__(
        self,
        model,
        surfaces: Mapping[int, ObjectSurface],
        estimator: PoseEstimator,
        config: PipelineConfig | None = None,
        objects: Mapping[int, Any] | None = None,
        device: str = "cpu",
    ):
        self.config = config or PipelineConfig()
        if not isinstance(self.config, PipelineConfig):
            raise ConfigError(f"config must be a PipelineConfig, got {type(self.config)}")
        if isinstance(model, torch.nn.Module):  # the network itself
            model = NetworkQueryModel(model, self.config.tta, device, self.config.max_batch)
        self.query_model = model
        self.surfaces = dict(surfaces)
        self.estimator = estimator
        self.objects = dict(objects or {})
        self.device = device
        self.class_map: dict[str, int] = {}
        self.load_errors: dict[str, str] = {}
        self.meshes: dict[int, tuple[Path, str]] = {}
        self._sym_cache: dict[int, np.ndarray | None] = {}
        ids = set(self.surfaces)
        mids = getattr(model, "obj_ids", None)
        if mids is not None:
            ids &= {int(i) for i in mids}
        self.obj_ids: list[int] = sorted(ids)

    # ------------------------------------------------------------------ selection
    def _select(self, frame: FrameInput) -> tuple[list[int], dict[int, str]]:
        """Indices of the detections to estimate, and the reason of each skipped one."""
        cfg = self.config
        skipped: dict[int, str] = {}
        cand = []
        H, W = frame.height, frame.width
        for i, d in enumerate(frame.detections):
            b = d.box_xyxy
            if d.obj_id not in self.surfaces or d.obj_id not in self.obj_ids:
                skipped[i] = f"unknown object id {d.obj_id} (served: {self.obj_ids})"
            elif not math.isfinite(d.score):
                skipped[i] = f"non-finite score {d.score}"
            elif d.score < cfg.score_threshold:
                skipped[i] = f"score {d.score:.3g} below score_threshold {cfg.score_threshold}"
            elif b.shape != (4,) or not np.all(np.isfinite(b)):
                skipped[i] = f"box {b.tolist()} is not 4 finite numbers"
            elif b[2] - b[0] <= 0 or b[3] - b[1] <= 0:
                skipped[i] = f"box {b.tolist()} has zero or negative size"
            elif min(b[2], W) - max(b[0], 0) <= 0 or min(b[3], H) - max(b[1], 0) <= 0:
                skipped[i] = f"box {b.tolist()} lies outside the {W}x{H} image"
            else:
                cand.append(i)
        # the best-scoring ones per object and per frame (stable: detection order on ties)
        per_obj: dict[int, int] = {}
        kept = []
        for i in sorted(cand, key=lambda i: -frame.detections[i].score):
            oid = frame.detections[i].obj_id
            if per_obj.get(oid, 0) >= cfg.max_instances_per_class:
                skipped[i] = (f"more than max_instances_per_class={cfg.max_instances_per_class} "
                              f"detections of object {oid}")
            elif len(kept) >= cfg.max_detections:
                skipped[i] = f"more than max_detections={cfg.max_detections} in the frame"
            else:
                per_obj[oid] = per_obj.get(oid, 0) + 1
                kept.append(i)
        return sorted(kept), skipped

    # ------------------------------------------------------------------ API
    def process(
        self,
        frame: FrameInput,
        seed_key: Sequence[int],
        priors: Mapping[int, Pose] | None = None,
    ) -> FrameResult:
        """Estimate the pose of every usable detection of one frame.

        Args:
            frame: colour (H, W, 3) uint8, K (3, 3), optional depth (H, W) mm, detections.
            seed_key: integers that seed the frame's generator (e.g. ``(seed, stamp_sec,
                stamp_nanosec)``); the same frame and key give the same poses, bit for bit
                on the same device.
            priors: obj_id -> previous pose (mm) of that object, used as the estimator's warm
                start when ``config.warm_start`` (ignored otherwise, or when the estimator has
                no ``prior`` argument).

        Returns:
            FrameResult with one InstanceResult per detection, in detection order.
        """
        cfg = self.config
        t0 = time.perf_counter()
        timings: dict[str, float] = {}
        kept, skipped = self._select(frame)
        t1 = time.perf_counter()
        timings["select"] = t1 - t0
        crops: list[CropTransform] = []
        keep2 = []
        for i in kept:
            d = frame.detections[i]
            try:
                crops.append(inference_crop(d.box_xyxy, frame.K, cfg.crop_res, cfg.crop_scale))
                keep2.append(i)
            except SurfEmbError as err:
                skipped[i] = f"no crop ({err})"
        kept = keep2
        ests: list[PoseEstimate] = []
        alts: list[tuple] = [() for _ in kept]
        covs: list[np.ndarray | None] = [None for _ in kept]
        if kept:
            crops_rgb = np.stack([warp_crop(frame.rgb, c) for c in crops])  # (B, r, r, 3)
            depth = None
            if cfg.use_depth and frame.depth_mm is not None:
                depth = np.nan_to_num(np.asarray(frame.depth_mm, np.float32), nan=0.0,
                                      posinf=0.0, neginf=0.0)
                depth[depth < 0] = 0.0
            t2 = time.perf_counter()
            timings["crop"] = t2 - t1
            ids = [frame.detections[i].obj_id for i in kept]
            q = self.query_model(crops_rgb, ids, crops, frame)  # one batch
            t3 = time.perf_counter()
            timings["query"] = t3 - t2
            obs = []
            for b, c in enumerate(crops):
                dcrop = None
                if depth is not None:
                    dcrop = torch.from_numpy(warp_crop(depth, c, cv2.INTER_NEAREST))
                obs.append(CropObservation(q.mask_logits[b], q.queries[b], c.K_crop, dcrop))
            surfs = [self.surfaces[o] for o in ids]
            gen = frame_generator(seed_key)
            ests = self._estimate(obs, surfs, gen, ids, priors)
            t4 = time.perf_counter()
            timings["estimate"] = t4 - t3
            alts, covs = self._uncertainty(obs, surfs, ests, ids)
            timings["uncertainty"] = time.perf_counter() - t4
        else:
            timings.update(crop=0.0, query=0.0, estimate=0.0, uncertainty=0.0)
        by_idx = {i: (ests[j], alts[j], covs[j], crops[j]) for j, i in enumerate(kept)}
        out = []
        for i, d in enumerate(frame.detections):
            if i in by_idx:
                e, a, c, cr = by_idx[i]
                out.append(InstanceResult(d, e, e.failure if e.pose is None else None,
                                          tuple(a), c, cr))
            else:
                out.append(InstanceResult(d, None, skipped.get(i, "skipped")))
        timings["total"] = time.perf_counter() - t0
        return FrameResult(instances=tuple(out), timings=timings)

    def _estimate(self, obs, surfs, gen, ids, priors) -> list[PoseEstimate]:
        est = self.estimator
        if self.config.warm_start and priors:
            pri = [priors.get(o) for o in ids]
            try:
                return est.estimate_batch(obs, surfs, gen, priors=pri)
            except TypeError as err:  # an estimator without warm start
                if "prior" not in str(err):
                    raise
                log.debug("estimator has no warm start (%s); estimating cold", err)
        return est.estimate_batch(obs, surfs, gen)

    def _symmetries(self, obj_id: int) -> np.ndarray | None:
        """(S, 4, 4) symmetry transforms (mm) of an object with annotated symmetries, else
        None (then the uncertainty module judges equivalence from the surface and keys)."""
        if obj_id not in self._sym_cache:
            obj = self.objects.get(obj_id)
            syms = getattr(obj, "symmetries", None)
            self._sym_cache[obj_id] = (
                syms.transforms(continuous_step_deg=5.0)
                if syms is not None and syms.is_symmetric else None
            )
        return self._sym_cache[obj_id]

    def _uncertainty(self, obs, surfs, ests, ids):
        cfg = self.config
        alts: list[tuple] = [() for _ in ests]
        covs: list[np.ndarray | None] = [None for _ in ests]
        if cfg.top_k <= 0 and not cfg.covariance:
            return alts, covs
        try:
            from surfemb_core.pose import uncertainty
        except ImportError:
            return alts, covs
        for j, (o, s, e) in enumerate(zip(obs, surfs, ests)):
            if e.pose is None:
                continue
            if cfg.top_k > 0:
                alts[j] = tuple(uncertainty.distinct_hypotheses(
                    e, s, cfg.top_k, symmetries=self._symmetries(ids[j])))
            if cfg.covariance:
                c = uncertainty.pose_covariance(o, s, e, self.estimator.config)
                covs[j] = None if c is None else np.asarray(c, dtype=np.float64).reshape(6, 6)
        return alts, covs


# --------------------------------------------------------------------------- construction
@dataclass(frozen=True)
class PipelineParams:
    """Everything :func:`load_pipeline` needs (the ROS node's parameters map onto this).

    Attributes:
        objects_file: objects YAML (``config/objects_demo.yaml`` format); None: the embedded
            demo objects.
        checkpoint: project checkpoint; None: ``surfemb_core.demo.default_checkpoint()``.
        device: torch device.
        n_surface_samples: even surface samples per object (cached on disk).
        cache_dir: surface-sample cache folder (None: ``$SURFEMB_CACHE`` or ~/.cache/surfemb).
        pipeline: per-frame settings.
        estimator: estimator settings.
    """

    objects_file: str | None = None
    checkpoint: str | None = None
    device: str = "cpu"
    n_surface_samples: int = 75_000
    cache_dir: str | None = None
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)


def default_objects_file() -> Path:
    """The embedded demo objects' YAML, ``config/objects_demo.yaml`` of the source tree.

    (An installed ROS package finds its copy in ``share/surfemb_ros/config``; the node passes
    that path explicitly.)
    """
    return Path(__file__).resolve().parent.parent / "config" / "objects_demo.yaml"


def load_pipeline(params: PipelineParams | None = None) -> FramePipeline:
    """Build the pipeline from an objects YAML and a checkpoint, object by object.

    Each object is loaded (mesh, units, symmetries), checked against the checkpoint (mesh hash,
    normalisation), sampled (cached) and given its keys on its own: one that fails is listed in
    ``pipeline.load_errors`` under its name, with the reason, and the others are served.

    Raises:
        MissingFileError / MalformedFileError: the YAML or the checkpoint cannot be read at all.
        ConfigError: no object could be loaded.
    """
    from surfemb_core.demo import default_checkpoint
    from surfemb_core.eval.infer import ObjectSurfaceSource
    from surfemb_core.models.checkpoint import check_objects, load_checkpoint
    from surfemb_core.objects.model import load_objects_config

    p = params or PipelineParams()
    objects_file = Path(p.objects_file) if p.objects_file else default_objects_file()
    conf = load_objects_config(objects_file)
    errors = dict(conf.errors)
    ckpt_path = Path(p.checkpoint) if p.checkpoint else default_checkpoint()
    ck = load_checkpoint(ckpt_path, None, map_location=p.device)
    model = ck.model
    usable = {}
    for oid, obj in conf.objects.items():
        try:
            check_objects(ck.spec, [obj], ckpt_path)
            usable[oid] = obj
        except SurfEmbError as err:
            errors[obj.name] = str(err)
    src = ObjectSurfaceSource(model, usable, ck.normalisation, p.n_surface_samples, p.cache_dir)
    surfaces = {}
    for oid, obj in usable.items():
        try:
            surfaces[oid] = src.get(oid)
        except (SurfEmbError, RuntimeError, ValueError) as err:
            errors[obj.name] = f"surface samples / keys failed: {err}"
    if not surfaces:
        raise ConfigError(f"{objects_file}: no object could be served: {errors}")
    est = PoseEstimator(p.estimator, device=p.device)
    qm = NetworkQueryModel(model, p.pipeline.tta, p.device, p.pipeline.max_batch)
    pipe = FramePipeline(qm, surfaces, est, p.pipeline, {i: usable[i] for i in surfaces},
                         p.device)
    pipe.class_map = {c: o for c, o in conf.class_ids.items() if o in surfaces}
    pipe.load_errors = errors
    pipe.meshes = {i: conf.meshes[i] for i in surfaces if i in conf.meshes}
    for name, why in errors.items():
        log.warning("object %s not served: %s", name, why)
    return pipe


def oracle_pipeline(
    params: PipelineParams | None = None,
    truth=None,
    n_surface_samples: int = 2_000,
    **oracle_kwargs,
) -> FramePipeline:
    """A pipeline whose query model is :class:`OracleQueryModel` (the test seam).

    Objects, class map and load errors come from ``params.objects_file`` as in
    :func:`load_pipeline`; no checkpoint is read. ``pipeline.query_model.set_truth(...)``
    changes the true poses later.
    """
    from surfemb_core.objects.model import load_objects_config

    p = params or PipelineParams()
    objects_file = Path(p.objects_file) if p.objects_file else default_objects_file()
    conf = load_objects_config(objects_file)
    qm = OracleQueryModel(conf.objects, truth, **oracle_kwargs)
    surfaces = oracle_surfaces(conf.objects, qm.key_fn, n_surface_samples, p.cache_dir)
    est = PoseEstimator(p.estimator, device=p.device)
    pipe = FramePipeline(qm, surfaces, est, p.pipeline, conf.objects, p.device)
    pipe.class_map = dict(conf.class_ids)
    pipe.load_errors = dict(conf.errors)
    pipe.meshes = dict(conf.meshes)
    return pipe


def synthetic_frame(
    objects: Mapping[int, Any],
    truth: Mapping[int, Pose],
    K: np.ndarray,
    width: int,
    height: int,
    score: float = 0.9,
    renderer=None,
) -> tuple[FrameInput, np.ndarray]:
    """Render a frame of known objects at known poses, with their visible boxes as detections.

    For tests and benchmarks (with :class:`OracleQueryModel`): the colour image and depth come
    from the core's OpenGL renderer (``render_scene``), the boxes from each instance's visible
    pixels. Call it in the thread that renders (one GL context per process).

    Args:
        objects: obj_id -> ObjectModel.
        truth: obj_id -> pose (mm) of the objects to draw (one instance each).
        K: (3, 3) intrinsics; width, height: image size, pixels.
        score: the detections' score.

    Returns:
        (FrameInput with ``det_id`` "det<i>" and depth in mm, instance ids (H, W) int32 with
        -1 background and else the index into ``truth``'s order). Objects that are not
        visible get no detection.
    """
    from surfemb_core.render.renderer import SceneObject, SceneSpec, get_renderer

    r = renderer or get_renderer()
    order = list(truth)
    sr = r.render_scene(SceneSpec([SceneObject(objects[i], truth[i]) for i in order]), K,
                        width, height)
    dets = []
    for j, oid in enumerate(order):
        ys, xs = np.nonzero(sr.instance_ids == j)
        if xs.size == 0:
            continue
        box = [float(xs.min()), float(ys.min()), float(xs.max() + 1), float(ys.max() + 1)]
        dets.append(BoxDetection(oid, box, score, f"det{j}"))
    return FrameInput(sr.rgb, K, sr.depth, tuple(dets)), sr.instance_ids


def config_field_names(cls) -> list[str]:
    """Field names of a config dataclass (used by the node to mirror them as parameters)."""
    return [f.name for f in fields(cls)]
