"""Conversions between ROS 2 messages and the core's numpy / dataclass types (written once).

Every message <-> array conversion of the package lives here: the node, the bag tools and the
tests use these functions, never their own copies.

Units: the core works in millimetres; ROS messages carry metres. The conversion happens here and
nowhere else (``pose_to_msg``, ``covariance_to_msg``, ``frame_result_to_*``).

Images (``sensor_msgs/Image``): :func:`image_to_numpy` returns a **read-only view** of the
message's buffer when no conversion is needed (row padding through ``step`` is handled with a
strided view; a copy is made only to swap bytes when ``is_bigendian`` differs from this machine).
Supported encodings: ``rgb8``, ``bgr8``, ``rgba8``, ``bgra8``, ``mono8``, ``mono16``, ``16UC1``,
``32FC1``. The node accepts ``rgb8``, ``bgr8`` and ``mono8`` colour and ``16UC1`` (mm) or
``32FC1`` (m) depth.

Camera info: ``K`` of ``CameraInfo.k``; with ``rectified=True`` the left 3x3 block of
``CameraInfo.p`` (the intrinsics of the rectified image, which is what ``image_rect`` topics
need). The distortion is not applied: feed rectified images, or images whose distortion is
negligible.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping, Sequence

import numpy as np
from geometry_msgs.msg import (
    Pose,
    PoseArray,
    PoseStamped,
    PoseWithCovariance,
    Transform,
    TransformStamped,
)
from sensor_msgs.msg import CameraInfo, Image
from std_msgs.msg import Header
from vision_msgs.msg import (
    BoundingBox3D,
    Detection2D,
    Detection2DArray,
    Detection3D,
    Detection3DArray,
    ObjectHypothesisWithPose,
)

from surfemb_core.errors import IntrinsicsError, SurfEmbError
from surfemb_core.geometry.pose import Pose as CorePose
from surfemb_core.geometry.pose import check_K
from surfemb_core.pipeline import BoxDetection, FrameResult, InstanceResult

__all__ = [
    "COLOR_ENCODINGS",
    "DEPTH_ENCODINGS",
    "MessageError",
    "K_to_camera_info",
    "camera_info_to_K",
    "color_to_rgb",
    "covariance_to_msg",
    "depth_to_mm",
    "detections2d_from_msg",
    "detection3d_array_to_instances",
    "detections2d_to_msg",
    "frame_result_to_detection3d_array",
    "frame_result_to_detection3d_array_cdr",
    "frame_result_to_pose_array",
    "ground_truth_to_detection3d_array",
    "header_msg",
    "image_to_numpy",
    "msg_to_pose",
    "numpy_to_image",
    "pose_to_msg",
    "pose_to_transform",
]

MM_PER_M = 1000.0

#: encoding -> (numpy dtype (native byte order), channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "8UC1": (np.dtype(np.uint8), 1),
    "8UC3": (np.dtype(np.uint8), 3),
    "mono16": (np.dtype(np.uint16), 1),
    "16UC1": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
}
COLOR_ENCODINGS = ("rgb8", "bgr8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
_LITTLE = sys.byteorder == "little"


class MessageError(SurfEmbError, ValueError):
    """A message cannot be used; the text names the field and the value."""


# --------------------------------------------------------------------------- images
def image_to_numpy(msg: Image) -> tuple[np.ndarray, str]:
    """An ``Image`` as an (H, W) or (H, W, C) array, without copying when possible.

    Args:
        msg: the image; ``step`` (bytes per row) may exceed ``width x channels x itemsize``
            (row padding); ``is_bigendian`` is honoured for multi-byte types.

    Returns:
        (array, encoding): a read-only view of ``msg.data`` (a copy only when bytes must be
        swapped), dtype per the encoding (uint8, uint16 or float32), and the encoding string.

    Raises:
        MessageError: unknown encoding, zero size, ``step`` too small, or ``data`` shorter than
            ``step x height`` (each message names the field and value).
    """
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise MessageError(f"encoding {enc!r} is not supported (supported: {sorted(ENCODINGS)})")
    dtype, ch = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise MessageError(f"image size height={h} width={w} is empty")
    row = w * ch * dtype.itemsize
    if step < row:
        raise MessageError(f"step={step} is less than width x channels x bytes = {row}")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    need = step * (h - 1) + row
    if buf.size < need:
        raise MessageError(
            f"data has {buf.size} bytes, height={h} x step={step} needs at least {need}"
        )
    big = bool(msg.is_bigendian)
    isz = dtype.itemsize
    dt = dtype.newbyteorder(">" if big else "<") if isz > 1 else dtype
    if step % isz == 0:  # zero-copy: a (strided when padded) view of the buffer
        flat = np.frombuffer(msg.data, dtype=dt, count=need // isz)
        arr = np.lib.stride_tricks.as_strided(
            flat, shape=(h, w, ch), strides=(step, ch * isz, isz), writeable=False)
    else:  # odd step for a multi-byte type: gather the rows (copy)
        rows = np.stack([buf[r * step: r * step + row] for r in range(h)])
        arr = rows.view(dt).reshape(h, w, ch)
    if isz > 1 and big == _LITTLE:
        arr = arr.astype(dtype)  # to native byte order (copy)
    if ch == 1:
        arr = arr[:, :, 0]
    return arr, enc


def color_to_rgb(arr: np.ndarray, encoding: str) -> np.ndarray:
    """A colour image array (from :func:`image_to_numpy`) as (H, W, 3) uint8 RGB.

    ``rgb8`` is returned as is (a view), ``bgr8`` / ``bgra8`` / ``rgba8`` reordered, ``mono8``
    replicated to three channels.

    Raises:
        MessageError: an encoding that is not a colour encoding.
    """
    if encoding in ("rgb8", "8UC3"):
        return arr
    if encoding == "bgr8":
        return np.ascontiguousarray(arr[:, :, ::-1])
    if encoding == "rgba8":
        return np.ascontiguousarray(arr[:, :, :3])
    if encoding == "bgra8":
        return np.ascontiguousarray(arr[:, :, 2::-1])
    if encoding in ("mono8", "8UC1"):
        return np.repeat(arr[:, :, None], 3, axis=2)
    raise MessageError(f"encoding {encoding!r} is not a colour encoding (rgb8, bgr8, mono8)")


def depth_to_mm(arr: np.ndarray, encoding: str) -> np.ndarray:
    """A depth image array as (H, W) float32 millimetres, 0 where invalid.

    ``16UC1`` / ``mono16`` are millimetres (0 invalid); ``32FC1`` is metres (NaN, inf, 0 and
    negative values invalid).

    Raises:
        MessageError: an encoding that is not a depth encoding.
    """
    if encoding in ("16UC1", "mono16"):
        return arr.astype(np.float32)
    if encoding == "32FC1":
        mm = arr.astype(np.float32) * np.float32(MM_PER_M)
        mm[~np.isfinite(mm) | (mm < 0)] = 0.0
        return mm
    raise MessageError(f"encoding {encoding!r} is not a depth encoding (16UC1 mm, 32FC1 m)")


def numpy_to_image(array: np.ndarray, encoding: str, header: Header | None = None) -> Image:
    """An (H, W) or (H, W, C) array as an ``Image`` (native byte order, no row padding).

    Raises:
        MessageError: unknown encoding, or an array whose dtype / channels do not fit it.
    """
    if encoding not in ENCODINGS:
        raise MessageError(
            f"encoding {encoding!r} is not supported (supported: {sorted(ENCODINGS)})"
        )
    dtype, ch = ENCODINGS[encoding]
    a = np.asarray(array)
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[2] != ch or a.dtype != dtype:
        raise MessageError(
            f"array {a.shape} {a.dtype} does not fit encoding {encoding} ({ch} x {dtype})"
        )
    msg = Image()
    if header is not None:
        msg.header = header
    msg.height, msg.width = int(a.shape[0]), int(a.shape[1])
    msg.encoding = encoding
    msg.is_bigendian = 0 if _LITTLE else 1
    msg.step = int(a.shape[1] * ch * dtype.itemsize)
    msg.data = np.ascontiguousarray(a).tobytes()
    return msg


def header_msg(header) -> Header:
    """A ``std_msgs/Header`` of a header-like object (``stamp.sec``, ``stamp.nanosec``,
    ``frame_id``, e.g. a :mod:`surfemb_ros.cdr` view); a ``Header`` is returned as is."""
    if isinstance(header, Header):
        return header
    h = Header()
    h.stamp.sec, h.stamp.nanosec = header.stamp.sec, header.stamp.nanosec
    h.frame_id = header.frame_id
    return h


# --------------------------------------------------------------------------- camera
def camera_info_to_K(msg: CameraInfo, rectified: bool = False) -> np.ndarray:
    """(3, 3) float64 intrinsics of a ``CameraInfo``.

    Args:
        msg: the camera info.
        rectified: use ``P[:, :3]`` (the rectified image's intrinsics) instead of ``K``.

    Raises:
        IntrinsicsError: all-zero, non-finite or singular intrinsics (the message says which
            field).
    """
    field = "p" if rectified else "k"
    vals = np.asarray(msg.p if rectified else msg.k, dtype=np.float64)
    if vals.size != (12 if rectified else 9):
        raise IntrinsicsError(f"camera_info.{field} has {vals.size} values")
    K = vals.reshape(3, 4)[:, :3] if rectified else vals.reshape(3, 3)
    if not np.any(K):
        raise IntrinsicsError(f"camera_info.{field} is all zero (uncalibrated camera)")
    return check_K(K, f"camera_info.{field}")


def K_to_camera_info(K: np.ndarray, width: int, height: int,
                     header: Header | None = None) -> CameraInfo:
    """A ``CameraInfo`` of an undistorted pinhole camera (``P = [K | 0]``, ``R = I``)."""
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    msg = CameraInfo()
    if header is not None:
        msg.header = header
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    msg.k = [float(v) for v in K.reshape(-1)]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    P = np.zeros((3, 4))
    P[:, :3] = K
    msg.p = [float(v) for v in P.reshape(-1)]
    return msg


# --------------------------------------------------------------------------- detections
def detections2d_from_msg(
    msg: Detection2DArray, class_map: Mapping[str, int]
) -> tuple[list[BoxDetection], list[str]]:
    """The detections of a ``Detection2DArray`` whose class id names a configured object.

    Each ``Detection2D`` contributes its best-scoring result whose ``class_id`` is in
    ``class_map`` (the box is ``bbox`` as ``center +- size / 2``; the score that result's).
    Detections without results or with only unknown class ids are dropped with a warning.
    Geometric problems (zero size, non-finite, outside the image) are left for the pipeline,
    which skips such boxes with a reason.

    Returns:
        (detections in message order, warnings naming the field and value).
    """
    out: list[BoxDetection] = []
    warnings: list[str] = []
    for i, d in enumerate(msg.detections):
        best = None
        unknown = []
        for r in d.results:
            cid = str(r.hypothesis.class_id)
            if cid not in class_map:
                unknown.append(cid)
                continue
            s = float(r.hypothesis.score)
            if best is None or (math.isfinite(s) and not s <= best[1]):
                best = (cid, s)
        if best is None:
            if not d.results:
                warnings.append(f"detections[{i}] (id {d.id!r}) has no results (class id)")
            else:
                warnings.append(f"detections[{i}].results class_id {unknown[:5]} not in the "
                                f"objects' class ids {sorted(class_map)[:20]}")
            continue
        c = d.bbox.center.position
        sx, sy = float(d.bbox.size_x), float(d.bbox.size_y)
        box = np.array([c.x - sx / 2.0, c.y - sy / 2.0, c.x + sx / 2.0, c.y + sy / 2.0])
        out.append(BoxDetection(class_map[best[0]], box, best[1], str(d.id)))
    return out, warnings


def detections2d_to_msg(
    detections: Sequence[BoxDetection],
    header: Header | None = None,
    class_ids: Mapping[int, str] | None = None,
) -> Detection2DArray:
    """A ``Detection2DArray`` of boxes (class id: ``class_ids[obj_id]`` or ``str(obj_id)``)."""
    arr = Detection2DArray()
    if header is not None:
        arr.header = header
    for d in detections:
        det = Detection2D()
        det.header = arr.header
        det.id = d.det_id
        b = np.asarray(d.box_xyxy, dtype=np.float64)
        det.bbox.center.position.x = float((b[0] + b[2]) / 2.0)
        det.bbox.center.position.y = float((b[1] + b[3]) / 2.0)
        det.bbox.size_x = float(b[2] - b[0])
        det.bbox.size_y = float(b[3] - b[1])
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id = (class_ids or {}).get(d.obj_id, str(d.obj_id))
        h.hypothesis.score = float(d.score)
        det.results = [h]
        arr.detections.append(det)
    return arr


# --------------------------------------------------------------------------- poses
def _quat_xyzw(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method).

    Written out in plain Python floats instead of ``scipy.spatial.transform.Rotation`` or numpy
    calls: at the per-instance rate of the node's outputs the call overhead is what counts, and
    numpy's BLAS-backed ``dot`` / ``norm`` release the GIL, which costs a thread switch whenever
    the executor thread is waiting for it.
    """
    (m00, m01, m02), (m10, m11, m12), (m20, m21, m22) = np.asarray(R, dtype=np.float64).tolist()
    tr = m00 + m11 + m22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        x, y, z, w = (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s, s / 4
    elif m00 > m11 and m00 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 1e-300))
        x, y, z, w = s / 4, (m01 + m10) / s, (m02 + m20) / s, (m21 - m12) / s
    elif m11 > m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 1e-300))
        x, y, z, w = (m01 + m10) / s, s / 4, (m12 + m21) / s, (m02 - m20) / s
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 1e-300))
        x, y, z, w = (m02 + m20) / s, (m12 + m21) / s, s / 4, (m10 - m01) / s
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if w < 0:
        n = -n
    return x / n, y / n, z / n, w / n


def _quat_to_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) rotation of a quaternion (normalised first)."""
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0 or not math.isfinite(n):
        raise MessageError(f"quaternion ({x}, {y}, {z}, {w}) is zero or non-finite")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _pose_floats(pose: CorePose) -> tuple[float, ...]:
    """(x, y, z (m), qx, qy, qz, qw) of a core ``Pose`` (mm): the numbers of every pose field
    this module writes, whether into a message or into CDR bytes."""
    x, y, z, w = _quat_xyzw(pose.R_cam_obj)
    tx, ty, tz = np.asarray(pose.t_cam_obj, dtype=np.float64).tolist()
    return tx / MM_PER_M, ty / MM_PER_M, tz / MM_PER_M, x, y, z, w


def _fill_pose(msg, pose: CorePose):
    """Write a core ``Pose`` (mm) into a ``geometry_msgs/Pose`` or ``Transform`` (metres)."""
    if isinstance(msg, Transform):
        p, o = msg.translation, msg.rotation
    else:
        p, o = msg.position, msg.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = _pose_floats(pose)
    return msg


def pose_to_msg(pose: CorePose) -> Pose:
    """A core ``Pose`` (object -> camera, mm) as a ``geometry_msgs/Pose`` in metres.

    The quaternion has ``w >= 0``.
    """
    return _fill_pose(Pose(), pose)


def msg_to_pose(msg: Pose) -> CorePose:
    """A ``geometry_msgs/Pose`` (metres) as a core ``Pose`` (mm)."""
    o, p = msg.orientation, msg.position
    R = _quat_to_matrix(o.x, o.y, o.z, o.w)
    return CorePose(R, np.array([p.x, p.y, p.z]) * MM_PER_M)


def pose_to_transform(pose: CorePose) -> Transform:
    """A core ``Pose`` (mm) as a ``geometry_msgs/Transform`` (m): parent camera, child object."""
    return _fill_pose(Transform(), pose)


_COV_SCALE = np.array([1 / MM_PER_M] * 3 + [1.0] * 3)
_COV_ROW, _COV_COL = _COV_SCALE[:, None], _COV_SCALE[None, :]


def _covariance_array(cov: np.ndarray | None) -> np.ndarray:
    """(36,) float64 of :func:`covariance_to_msg` (a numpy array, which a ``float64[36]``
    message field takes without a per-element conversion)."""
    if cov is None:
        return np.zeros(36)
    c = np.array(cov, dtype=np.float64).reshape(6, 6)
    c = c * _COV_ROW * _COV_COL
    c = np.where(np.isfinite(c), c, 0.0)
    return c.reshape(-1)


def covariance_to_msg(cov: np.ndarray | None) -> list[float]:
    """A (6, 6) covariance ``[x, y, z (mm), rx, ry, rz (rad)]`` as ROS's 36 row-major values in
    metres and radians (zeros when None)."""
    return _covariance_array(cov).tolist()


def _alt_pose_score(alt) -> tuple[CorePose, float] | None:
    """(pose, score) of one item of ``InstanceResult.alternatives`` (any of the shapes the
    uncertainty module may return: an object with ``pose`` / ``score``, or a pair)."""
    if isinstance(alt, tuple) and len(alt) >= 2:
        pose, score = alt[0], alt[1]
    else:
        pose, score = getattr(alt, "pose", None), getattr(alt, "score", float("nan"))
    if not isinstance(pose, CorePose):
        return None
    return pose, float(score)


_EXTENTS: dict[tuple[int, str], tuple[np.ndarray, np.ndarray]] = {}
_BOX: dict[tuple[int, str], tuple[tuple[float, float, float], tuple[float, float, float]]] = {}


def mesh_extents(obj) -> tuple[np.ndarray, np.ndarray]:
    """(min (3,), max (3,)) of a mesh's vertices, mm, object frame (cached per mesh hash)."""
    key = (int(obj.obj_id), str(getattr(obj, "mesh_hash", id(obj))))
    if key not in _EXTENTS:
        v = np.asarray(obj.mesh.vertices, dtype=np.float64)
        _EXTENTS[key] = (v.min(axis=0), v.max(axis=0))
    return _EXTENTS[key]


def _box_of(obj) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """(centre (mm), size (m)) of a mesh's axis-aligned box, object frame, as floats (cached)."""
    key = (int(obj.obj_id), str(getattr(obj, "mesh_hash", id(obj))))
    if key not in _BOX:
        lo, hi = mesh_extents(obj)
        _BOX[key] = (tuple(((lo + hi) / 2.0).tolist()), tuple(((hi - lo) / MM_PER_M).tolist()))
    return _BOX[key]


def _bbox_floats(obj, pose: CorePose) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """(centre pose as :func:`_pose_floats`, size (m)) of the mesh-aligned box at ``pose``
    (without a mesh: the object's origin and size 0)."""
    if obj is None:
        return _pose_floats(pose), (0.0, 0.0, 0.0)
    (cx, cy, cz), size = _box_of(obj)
    (r0, r1, r2) = np.asarray(pose.R_cam_obj, dtype=np.float64).tolist()
    tx, ty, tz = np.asarray(pose.t_cam_obj, dtype=np.float64).tolist()
    x, y, z, w = _quat_xyzw(pose.R_cam_obj)
    return ((r0[0] * cx + r0[1] * cy + r0[2] * cz + tx) / MM_PER_M,
            (r1[0] * cx + r1[1] * cy + r1[2] * cz + ty) / MM_PER_M,
            (r2[0] * cx + r2[1] * cy + r2[2] * cz + tz) / MM_PER_M, x, y, z, w), size


def _fill_bbox3d(box: BoundingBox3D, obj, pose: CorePose) -> BoundingBox3D:
    """Mesh-aligned bounding box at ``pose``: centre pose and size, metres (written into
    ``box``; only the centre, the object's origin, without a mesh)."""
    c, (sx, sy, sz) = _bbox_floats(obj, pose)
    p, o = box.center.position, box.center.orientation
    p.x, p.y, p.z, o.x, o.y, o.z, o.w = c
    s = box.size
    s.x, s.y, s.z = sx, sy, sz
    return box


def _bbox3d(obj, pose: CorePose) -> BoundingBox3D:
    """Mesh-aligned bounding box at ``pose``: centre pose and size, metres."""
    return _fill_bbox3d(BoundingBox3D(), obj, pose)


def _fill_hypothesis(h: ObjectHypothesisWithPose, class_id: str, score: float,
                     pose: CorePose, cov: np.ndarray | None) -> ObjectHypothesisWithPose:
    hyp = h.hypothesis
    hyp.class_id, hyp.score = class_id, score
    _fill_pose(h.pose.pose, pose)
    h.pose.covariance = _covariance_array(cov)
    return h


def _hypotheses(inst: InstanceResult) -> list[tuple[CorePose, float, np.ndarray | None]]:
    """(pose, score, covariance) of a ``Detection3D``'s results: the final pose with the
    estimator's score and covariance, then the other distinct hypotheses (non-finite scores
    as -1e300) without covariance."""
    out = [(inst.pose, float(inst.estimate.score), inst.covariance)]
    for alt in inst.alternatives[1:]:
        ps = _alt_pose_score(alt)
        if ps is not None:
            out.append((ps[0], ps[1] if math.isfinite(ps[1]) else -1e300, None))
    return out


def instance_to_detection3d(
    inst: InstanceResult, header: Header, objects: Mapping[int, object] | None = None,
    class_ids: Mapping[int, str] | None = None,
) -> Detection3D:
    """One estimated instance as a ``Detection3D``.

    ``results[0]`` is the final (refined) pose with the estimator's score and the covariance;
    ``results[1:]`` are the other distinct hypotheses (``inst.alternatives`` after the first,
    which is the best mode itself), best first, without covariance. ``bbox`` is the mesh's
    axis-aligned box (object frame) at the pose; ``id`` the input detection's id.
    """
    obj_id = inst.detection.obj_id
    cid = (class_ids or {}).get(obj_id, str(obj_id))
    det = Detection3D()
    det.header = header
    det.id = inst.detection.det_id
    det.results = [_fill_hypothesis(ObjectHypothesisWithPose(), cid, score, pose, cov)
                   for pose, score, cov in _hypotheses(inst)]
    _fill_bbox3d(det.bbox, (objects or {}).get(obj_id), inst.pose)
    return det


def frame_result_to_detection3d_array(
    result: FrameResult, header: Header, objects: Mapping[int, object] | None = None,
    class_ids: Mapping[int, str] | None = None,
) -> Detection3DArray:
    """Every estimated instance of a frame as a ``Detection3DArray`` (detection order)."""
    arr = Detection3DArray()
    arr.header = header
    arr.detections = [instance_to_detection3d(r, header, objects, class_ids)
                      for r in result.instances if r.ok]
    return arr


def frame_result_to_detection3d_array_cdr(
    result: FrameResult, header: Header, objects: Mapping[int, object] | None = None,
    class_ids: Mapping[int, str] | None = None,
) -> bytes:
    """:func:`frame_result_to_detection3d_array` serialised (plain CDR, little endian), for
    ``Publisher.publish(bytes)``: the same numbers from the same helpers, without building
    the rclpy message objects (for ten instances with two hypotheses each, several times
    cheaper; ``test_cdr.py`` checks that rclpy deserialises it to the message, field by
    field)."""
    from surfemb_ros.cdr import Writer

    w = Writer()
    oks = [r for r in result.instances if r.ok]
    w.header(header)
    w.uint32(len(oks))
    zeros = _ZERO_COV
    for inst in oks:
        obj_id = inst.detection.obj_id
        cid = (class_ids or {}).get(obj_id, str(obj_id))
        w.header(header)
        hyps = _hypotheses(inst)
        w.uint32(len(hyps))
        for pose, score, cov in hyps:
            w.string(cid)
            w.float64s((score,) + _pose_floats(pose))
            w.float64_array(zeros if cov is None else _covariance_array(cov))
        c, size = _bbox_floats((objects or {}).get(obj_id), inst.pose)
        w.float64s(c + tuple(size))
        w.string(inst.detection.det_id)
    return w.getvalue()


_ZERO_COV = np.zeros(36)


def frame_result_to_pose_array(result: FrameResult, header: Header) -> PoseArray:
    """One pose (metres) per estimated instance, in detection order."""
    return PoseArray(header=header, poses=[pose_to_msg(r.pose) for r in result.instances if r.ok])


def pose_stamped(pose: CorePose, header: Header) -> PoseStamped:
    """A ``PoseStamped`` (metres) with the given header."""
    msg = PoseStamped()
    msg.header = header
    _fill_pose(msg.pose, pose)
    return msg


def transform_stamped(pose: CorePose, header: Header, child_frame_id: str) -> TransformStamped:
    """The object frame ``child_frame_id`` in the camera frame ``header.frame_id`` (metres)."""
    msg = TransformStamped()
    msg.header, msg.child_frame_id = header, child_frame_id
    _fill_pose(msg.transform, pose)
    return msg


# --------------------------------------------------------------------------- ground truth, replay
def ground_truth_to_detection3d_array(
    instances: Sequence[tuple[int, CorePose, float]], header: Header,
    objects: Mapping[int, object] | None = None, class_ids: Mapping[int, str] | None = None,
) -> Detection3DArray:
    """Ground-truth instances ``(obj_id, pose (mm), visib_fract)`` as a ``Detection3DArray``.

    The bag format of ``surfemb bag from-bop``: one ``Detection3D`` per instance, in the
    order given (BOP's ``scene_gt.json`` order); ``id`` is that index; ``results[0]`` has the
    class id (``class_ids[obj_id]`` or ``str(obj_id)``), **score = the visible fraction** and
    the pose in metres (zero covariance); ``bbox`` is the mesh's box at the pose (only its
    centre pose when the object's mesh is not given).
    """
    arr = Detection3DArray()
    arr.header = header
    for k, (obj_id, pose, visib) in enumerate(instances):
        det = Detection3D()
        det.header = header
        det.id = str(k)
        h = ObjectHypothesisWithPose()
        h.hypothesis.class_id = (class_ids or {}).get(int(obj_id), str(int(obj_id)))
        h.hypothesis.score = float(visib)
        h.pose = PoseWithCovariance(pose=pose_to_msg(pose), covariance=[0.0] * 36)
        det.results = [h]
        det.bbox = _bbox3d((objects or {}).get(int(obj_id)), pose)
        arr.detections.append(det)
    return arr


def detection3d_array_to_instances(
    msg: Detection3DArray, class_map: Mapping[str, int]
) -> tuple[list[tuple[int, CorePose, float, str]], list[str]]:
    """``(obj_id, pose (mm), score, id)`` of each ``Detection3D``'s first result.

    The inverse of :func:`frame_result_to_detection3d_array` (the final pose and its score)
    and of :func:`ground_truth_to_detection3d_array` (score = visible fraction). Detections
    with no result or a class id not in ``class_map`` are dropped with a warning.

    Returns:
        (instances in message order, warnings).
    """
    out: list[tuple[int, CorePose, float, str]] = []
    warnings: list[str] = []
    for i, d in enumerate(msg.detections):
        if not d.results:
            warnings.append(f"detections[{i}] (id {d.id!r}) has no results")
            continue
        r = d.results[0]
        cid = str(r.hypothesis.class_id)
        if cid not in class_map:
            warnings.append(f"detections[{i}].results[0].class_id {cid!r} is not a known "
                            f"class id ({sorted(class_map)[:20]})")
            continue
        out.append((class_map[cid], msg_to_pose(r.pose.pose), float(r.hypothesis.score),
                    str(d.id)))
    return out, warnings
