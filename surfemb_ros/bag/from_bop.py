"""``surfemb bag from-bop``: BOP scenes -> a rosbag2 bag (MCAP) that the node can replay.

One frame per BOP image, stamped ``start_s + i / rate_hz`` (header stamp = log time), on the
topics of a :class:`~surfemb_ros.bag.topics.TopicMap`, all with the header frame id
``topics.frame_id``:

* colour: ``sensor_msgs/Image`` ``rgb8`` (the BOP image as read, RGB);
* camera info: ``K`` of ``scene_camera.json`` (``P = [K | 0]``, no distortion), image size;
* depth (``depth=True``): ``sensor_msgs/Image``, ``16UC1`` millimetres when every depth value
  of the image is a whole number of millimetres, else ``32FC1`` metres (BOP depth x
  ``depth_scale``; 0 = no measurement);
* detections: ``vision_msgs/Detection2DArray``: the ground-truth visible boxes of the
  instances at least ``min_visib`` visible (``surfemb_core.eval.infer.gt_detections``, with
  optional corner noise, score 1), or the detections of a BOP detections JSON; class id
  ``str(obj_id)``, ``id`` ``"<scene>/<image>/<k>"``;
* ground truth (when the split has ``scene_gt.json``): ``vision_msgs/Detection3DArray`` of
  every instance (``surfemb_ros.conversions.ground_truth_to_detection3d_array``): class id
  ``str(obj_id)``, pose in metres, **score = the visible fraction** (``visib_fract`` of
  ``scene_gt_info.json``), ``id`` = the instance's index in ``scene_gt.json``, ``bbox`` the
  mesh's box at the pose.

``metadata.yaml``'s ``custom_data`` records the source and, under ``surfemb.bop_frames``, each
frame's ``[stamp_ns, scene_id, im_id]``, so the replay writes BOP results with the right keys.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from surfemb_core.errors import ConfigError, SurfEmbError
from surfemb_ros.bag.frames import BOP_FRAMES_KEY
from surfemb_ros.bag.io import BagWriter
from surfemb_ros.bag.topics import ROLE_TYPES, TopicMap

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class FromBopConfig:
    """Settings of :func:`bop_to_bag`.

    Attributes:
        dataset: BOP dataset root; split: split folder.
        out: bag folder to create (must not exist).
        detections: BOP detections JSON; None: ground-truth visible boxes.
        depth: add the depth images.
        rate_hz: frame rate of the stamps.
        start_s: stamp of the first frame, seconds since the epoch.
        box_noise: GT boxes: corner noise std, fraction of the box size.
        min_visib: GT boxes: instances less visible than this get no box.
        seed: seed of the box noise (per image, ``(seed, scene_id, im_id)``).
        topics: topic names and frame id.
        images: (scene_id, im_id) pairs to write (None: every image of the split, or of the
            detections file).
        max_images: at most this many images (in order).
    """

    dataset: Path
    split: str
    out: Path
    detections: Path | None = None
    depth: bool = False
    rate_hz: float = 10.0
    start_s: float = 1_700_000_000.0
    box_noise: float = 0.0
    min_visib: float = 0.1
    seed: int = 0
    topics: TopicMap = field(default_factory=TopicMap)
    images: Sequence[tuple[int, int]] | None = None
    max_images: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "dataset", Path(self.dataset))
        object.__setattr__(self, "out", Path(self.out))
        if not (self.rate_hz > 0 and np.isfinite(self.rate_hz)):
            raise ConfigError(f"rate must be > 0 Hz, got {self.rate_hz}")
        if not self.start_s >= 0:
            raise ConfigError(f"start must be >= 0 s, got {self.start_s}")
        if not 0.0 <= self.box_noise < 1.0:
            raise ConfigError(f"box noise must be in [0, 1), got {self.box_noise}")
        if self.max_images is not None and self.max_images < 1:
            raise ConfigError(f"max_images must be >= 1, got {self.max_images}")


@dataclass(frozen=True)
class FromBopSummary:
    """What :func:`bop_to_bag` wrote: the bag, frames, messages per topic, ground truth."""

    out: Path
    frames: int
    counts: dict[str, int]
    has_ground_truth: bool
    depth_encoding: str | None
    seconds: float


def _header(stamp_ns: int, frame_id: str):
    from std_msgs.msg import Header

    h = Header()
    h.stamp.sec = int(stamp_ns // 1_000_000_000)
    h.stamp.nanosec = int(stamp_ns % 1_000_000_000)
    h.frame_id = frame_id
    return h


def depth_message(depth_mm: np.ndarray, header):
    """A BOP depth image (mm) as ``16UC1`` (mm, when exact) or ``32FC1`` (m) ``Image``."""
    from surfemb_ros.conversions import numpy_to_image

    d = np.asarray(depth_mm, dtype=np.float64)
    if np.all(d == np.round(d)) and d.min(initial=0) >= 0 and d.max(initial=0) < 65536:
        return numpy_to_image(d.astype(np.uint16), "16UC1", header)
    return numpy_to_image((d / 1000.0).astype(np.float32), "32FC1", header)


def bop_to_bag(cfg: FromBopConfig, progress: bool = False) -> FromBopSummary:
    """Write BOP scenes as a bag (see the module docstring).

    Raises:
        MissingFileError / MalformedFileError: the dataset, split or detections file.
        ConfigError: bad settings, or no image to write.
        BagError: the output folder exists.
    """
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import by_image, read_detections_json
    from surfemb_core.eval.infer import gt_detections, image_generator
    from surfemb_core.objects import load_bop_models
    from surfemb_core.pipeline import BoxDetection
    from surfemb_ros.conversions import (
        K_to_camera_info,
        detections2d_to_msg,
        ground_truth_to_detection3d_array,
        numpy_to_image,
    )

    t0 = time.perf_counter()
    split = BopSplit(cfg.dataset, cfg.split)
    dets_by_image = None
    if cfg.detections is not None:
        dets_by_image = by_image(read_detections_json(cfg.detections))
    if cfg.images is not None:
        images = [tuple(k) for k in cfg.images]
    elif dets_by_image is not None:
        images = sorted(dets_by_image)
    else:
        images = list(split.images())
    if cfg.max_images is not None:
        images = images[: cfg.max_images]
    if not images:
        raise ConfigError(f"{split}: no images to write")
    objects = {}
    models = cfg.dataset / "models"
    if models.is_dir():
        try:
            objects = load_bop_models(models)
        except SurfEmbError as err:
            log.warning("%s: no meshes for the ground-truth boxes (%s)", models, err)
    topics = cfg.topics.with_depth(cfg.depth)
    has_gt = all(split.has_gt(s) for s in {s for s, _ in images})
    if not has_gt:
        topics = TopicMap(**{**topics.__dict__, "ground_truth": ""})
    period_ns = 1e9 / cfg.rate_hz
    start_ns = int(round(cfg.start_s * 1e9))
    table = [[start_ns + int(round(i * period_ns)), int(s), int(m)]
             for i, (s, m) in enumerate(images)]
    custom = {
        BOP_FRAMES_KEY: json.dumps(table),
        "surfemb.source": f"{cfg.dataset.resolve()} split {cfg.split}",
        "surfemb.detections": (str(cfg.detections) if cfg.detections is not None else
                               f"ground-truth visible boxes (min_visib {cfg.min_visib}, "
                               f"noise {cfg.box_noise}, seed {cfg.seed})"),
        "surfemb.ground_truth_score": "visib_fract",
    }
    qos = {"image": "sensor", "camera_info": "sensor", "depth": "sensor",
           "detections": "reliable", "ground_truth": "reliable"}
    depth_enc = None
    it: Iterable = list(zip(table, images))
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="from-bop", unit="img")
    with BagWriter(cfg.out, custom_data=custom) as w:
        for role, topic in topics.roles().items():
            w.add_topic(topic, ROLE_TYPES[role], qos=qos[role])
        for (stamp, _, _), (scene_id, im_id) in it:
            header = _header(stamp, topics.frame_id)
            rgb = split.rgb(scene_id, im_id)
            h, wd = rgb.shape[:2]
            w.write(topics.image, numpy_to_image(rgb, "rgb8", header), stamp)
            w.write(topics.camera_info,
                    K_to_camera_info(split.camera(scene_id, im_id).K, wd, h, header), stamp)
            if topics.depth:
                dmsg = depth_message(split.depth(scene_id, im_id), header)
                depth_enc = depth_enc or dmsg.encoding
                w.write(topics.depth, dmsg, stamp)
            if dets_by_image is not None:
                dets = dets_by_image.get((scene_id, im_id), [])
            else:
                rng = image_generator(cfg.seed, scene_id, im_id)
                dets = gt_detections(split, scene_id, im_id, rng, cfg.box_noise, cfg.min_visib)
            boxes = [BoxDetection(d.obj_id, d.box_xyxy, d.score, f"{scene_id}/{im_id}/{k}")
                     for k, d in enumerate(dets)]
            w.write(topics.detections, detections2d_to_msg(boxes, header), stamp)
            if topics.ground_truth:
                gts = split.gt(scene_id, im_id)
                infos = split.gt_info(scene_id, im_id)
                items = [(g.obj_id, g.pose, float(i.visib_fract)) for g, i in zip(gts, infos)]
                w.write(topics.ground_truth,
                        ground_truth_to_detection3d_array(items, header, objects), stamp)
            w.flush()  # one MCAP chunk per frame: a killed run leaves whole frames
        counts = dict(w.counts)
    return FromBopSummary(cfg.out, len(images), counts, bool(topics.ground_truth), depth_enc,
                          time.perf_counter() - t0)
