"""Read and write the files of a BOP dataset (SPEC §6).

This module is the only place in the project that knows BOP's pose naming: ``cam_R_m2c`` /
``cam_t_m2c`` (model to camera, row-major, mm) map to ``Pose(R_cam_obj, t_cam_obj)`` here and
nowhere else. Units are BOP's: millimetres and pixels.

JSON files are written the BOP way (a dict with string integer keys in increasing order, one
entry per line, or a list with one element per line) and atomically (temporary file in the same
folder, fsync, ``os.replace``, fsync of the folder: ``surfemb_core.io``), so that a reader
never sees half a file. Floats are written with
Python's shortest round-trip representation, so write/read round trips are exact.

Every reader raises ``MissingFileError`` (naming the path) for a missing file and
``MalformedFileError`` (naming the file, the field and the offending value) for bad content.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from surfemb_core.errors import (
    DepthRangeError,
    IntrinsicsError,
    MalformedFileError,
    ShapeError,
)
from surfemb_core.geometry.pose import Pose, check_K
from surfemb_core.io import (  # noqa: F401 (atomic writers re-exported)
    atomic_write_bytes,
    atomic_write_text,
    require_file,
)

__all__ = [
    "DEPTH_SCALES",
    "InstanceGT",
    "InstanceInfo",
    "ModelInfo",
    "SceneCamera",
    "atomic_write_bytes",
    "atomic_write_text",
    "choose_depth_scale",
    "depth_path",
    "dump_bop_json",
    "load_json",
    "mask_path",
    "pose_from_bop",
    "pose_to_bop",
    "read_depth",
    "read_mask",
    "read_models_info",
    "read_rgb",
    "read_scene_camera",
    "read_scene_gt",
    "read_scene_gt_info",
    "rgb_path",
    "save_json",
    "scene_dir",
    "write_depth",
    "write_mask",
    "write_models_info",
    "write_rgb",
    "write_scene_camera",
    "write_scene_gt",
    "write_scene_gt_info",
]

PathLike = str | os.PathLike

#: Depth scales (mm per uint16 step) the depth writer tries, smallest first, when none is given.
DEPTH_SCALES = (0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0)


# ---------------------------------------------------------------------------------------------
# Dataclasses
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneCamera:
    """Camera of one image (an entry of ``scene_camera.json``).

    Attributes:
        K: (3, 3) float64 intrinsics, pixels (``cam_K``).
        depth_scale: mm per unit of the uint16 depth image.
        R_w2c: (3, 3) float64 world-to-camera rotation (``cam_R_w2c``), or None.
        t_w2c: (3,) float64 world-to-camera translation, mm (``cam_t_w2c``), or None.
        extra: other fields of the entry (for example ``elev``, ``mode``), kept for round trips.
    """

    K: np.ndarray
    depth_scale: float = 1.0
    R_w2c: np.ndarray | None = None
    t_w2c: np.ndarray | None = None
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", check_K(self.K))
        ds = float(self.depth_scale)
        if not np.isfinite(ds) or ds <= 0:
            raise ShapeError(f"depth_scale must be positive and finite, got {self.depth_scale!r}")
        object.__setattr__(self, "depth_scale", ds)
        if (self.R_w2c is None) != (self.t_w2c is None):
            raise ShapeError("R_w2c and t_w2c must be given together")
        if self.R_w2c is not None:
            pose = Pose(self.R_w2c, self.t_w2c)
            object.__setattr__(self, "R_w2c", pose.R_cam_obj)
            object.__setattr__(self, "t_w2c", pose.t_cam_obj)

    @property
    def world_pose(self) -> Pose | None:
        """The world-to-camera transform as a Pose (``x_cam = R_w2c x_world + t_w2c``)."""
        return None if self.R_w2c is None else Pose(self.R_w2c, self.t_w2c)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, SceneCamera):
            return NotImplemented
        if (self.R_w2c is None) != (other.R_w2c is None):
            return False
        same_w = self.R_w2c is None or (
            np.array_equal(self.R_w2c, other.R_w2c) and np.array_equal(self.t_w2c, other.t_w2c)
        )
        return np.array_equal(self.K, other.K) and self.depth_scale == other.depth_scale and same_w

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class InstanceGT:
    """Ground truth of one object instance (an element of ``scene_gt.json``).

    Attributes:
        obj_id: BOP object id.
        pose: object-to-camera pose (``cam_R_m2c``, ``cam_t_m2c`` in mm).
    """

    obj_id: int
    pose: Pose

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, InstanceGT):
            return NotImplemented
        return (
            self.obj_id == other.obj_id
            and np.array_equal(self.pose.R_cam_obj, other.pose.R_cam_obj)
            and np.array_equal(self.pose.t_cam_obj, other.pose.t_cam_obj)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class InstanceInfo:
    """Visibility information of one instance (an element of ``scene_gt_info.json``).

    Attributes:
        bbox_obj: (4,) int64 [x, y, w, h] pixels of the full silhouette ([-1]*4 when empty).
        bbox_visib: (4,) int64 [x, y, w, h] pixels of the visible part.
        px_count_all: pixels of the full silhouette.
        px_count_valid: silhouette pixels with a valid depth measurement.
        px_count_visib: visible pixels.
        visib_fract: px_count_visib / px_count_all (0 when px_count_all is 0).
    """

    bbox_obj: np.ndarray
    bbox_visib: np.ndarray
    px_count_all: int
    px_count_valid: int
    px_count_visib: int
    visib_fract: float

    def __post_init__(self) -> None:
        for name in ("bbox_obj", "bbox_visib"):
            b = np.asarray(getattr(self, name)).reshape(-1)
            if b.shape != (4,):
                raise ShapeError(f"{name} must have 4 numbers [x, y, w, h], got {b.tolist()}")
            object.__setattr__(self, name, b.astype(np.int64))
        for name in ("px_count_all", "px_count_valid", "px_count_visib"):
            object.__setattr__(self, name, int(getattr(self, name)))
        object.__setattr__(self, "visib_fract", float(self.visib_fract))

    @property
    def bbox_visib_xyxy(self) -> np.ndarray:
        """(4,) float64 visible box as (x1, y1, x2, y2) = (x, y, x + w, y + h)."""
        x, y, w, h = self.bbox_visib.astype(np.float64)
        return np.array((x, y, x + w, y + h))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, InstanceInfo):
            return NotImplemented
        return (
            np.array_equal(self.bbox_obj, other.bbox_obj)
            and np.array_equal(self.bbox_visib, other.bbox_visib)
            and self.px_count_all == other.px_count_all
            and self.px_count_valid == other.px_count_valid
            and self.px_count_visib == other.px_count_visib
            and self.visib_fract == other.visib_fract
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class ModelInfo:
    """One entry of ``models_info.json``.

    Attributes:
        diameter: mm, the largest distance between two model vertices.
        min_xyz: (3,) float64 mm, corner of the axis-aligned bounding box (``min_x/y/z``).
        size_xyz: (3,) float64 mm, extent of the bounding box (``size_x/y/z``).
        symmetries_discrete: (S, 4, 4) float64, translations in mm (row-major in the file).
        symmetries_continuous: list of (axis (3,), offset (3,) mm) float64 pairs.
        extra: other fields, kept for round trips.
    """

    diameter: float
    min_xyz: np.ndarray | None = None
    size_xyz: np.ndarray | None = None
    symmetries_discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    symmetries_continuous: tuple[tuple[np.ndarray, np.ndarray], ...] = ()
    extra: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def as_dict(self) -> dict[str, Any]:
        """The entry as BOP writes it (plain lists, row-major matrices)."""
        d: dict[str, Any] = dict(self.extra)
        d["diameter"] = float(self.diameter)
        for k, arr in (("min", self.min_xyz), ("size", self.size_xyz)):
            if arr is not None:
                for axis, v in zip("xyz", np.asarray(arr, dtype=np.float64).tolist()):
                    d[f"{k}_{axis}"] = v
        if len(self.symmetries_discrete):
            d["symmetries_discrete"] = [
                np.asarray(m, dtype=np.float64).reshape(16).tolist()
                for m in self.symmetries_discrete
            ]
        if self.symmetries_continuous:
            d["symmetries_continuous"] = [
                {
                    "axis": np.asarray(a, dtype=np.float64).tolist(),
                    "offset": np.asarray(o, dtype=np.float64).tolist(),
                }
                for a, o in self.symmetries_continuous
            ]
        return d

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ModelInfo):
            return NotImplemented
        return self.as_dict() == other.as_dict()

    __hash__ = None  # type: ignore[assignment]


# ---------------------------------------------------------------------------------------------
# Paths
# ---------------------------------------------------------------------------------------------


def scene_dir(split_dir: PathLike, scene_id: int) -> Path:
    """``split_dir/{scene_id:06d}``."""
    return Path(split_dir) / f"{int(scene_id):06d}"


def rgb_path(scene_path: PathLike, im_id: int, ext: str = ".png", folder: str = "rgb") -> Path:
    """``scene/rgb/{im_id:06d}{ext}`` (``folder="gray"`` for ITODD)."""
    return Path(scene_path) / folder / f"{int(im_id):06d}{ext}"


def depth_path(scene_path: PathLike, im_id: int) -> Path:
    """``scene/depth/{im_id:06d}.png``."""
    return Path(scene_path) / "depth" / f"{int(im_id):06d}.png"


def mask_path(scene_path: PathLike, im_id: int, gt_idx: int, visib: bool = True) -> Path:
    """``scene/mask_visib/{im_id:06d}_{gt_idx:06d}.png`` (``mask/`` when ``visib`` is False)."""
    folder = "mask_visib" if visib else "mask"
    return Path(scene_path) / folder / f"{int(im_id):06d}_{int(gt_idx):06d}.png"


# ---------------------------------------------------------------------------------------------
# Atomic writes and BOP-style JSON
# ---------------------------------------------------------------------------------------------


def _sort_key(k: Any) -> tuple[int, Any]:
    if isinstance(k, (int, np.integer)):
        return (0, int(k))
    s = str(k)
    return (0, int(s)) if s.lstrip("-").isdigit() else (1, s)


def dump_bop_json(content: Any) -> str:
    """Serialise the BOP way: one dict entry (keys sorted as integers) or list element per line."""

    def enc(v: Any) -> str:
        return json.dumps(v, sort_keys=True, allow_nan=False)

    if isinstance(content, Mapping):
        items = sorted(content.items(), key=lambda kv: _sort_key(kv[0]))
        body = ",\n".join(f"  {json.dumps(str(k))}: {enc(v)}" for k, v in items)
        return "{\n" + body + ("\n" if items else "") + "}\n"
    if isinstance(content, (list, tuple)):
        body = ",\n".join(f"  {enc(v)}" for v in content)
        return "[\n" + body + ("\n" if content else "") + "]\n"
    return enc(content) + "\n"


def save_json(path: PathLike, content: Any) -> Path:
    """Write ``content`` as BOP-style JSON, atomically. Returns the path."""
    return atomic_write_text(path, dump_bop_json(content))


def load_json(path: PathLike) -> Any:
    """Load a JSON file.

    Raises:
        MissingFileError: the file does not exist. NotAFileError: ``path`` is a folder.
        MalformedFileError: the content is not valid JSON (names line and column).
    """
    path = require_file(path, "JSON file")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise MalformedFileError(path, f"not UTF-8 text: {e}") from e
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise MalformedFileError(
            path, f"invalid JSON at line {e.lineno} column {e.colno}: {e.msg}"
        ) from e


def _int_keyed(path: Path, content: Any) -> dict[int, Any]:
    if not isinstance(content, dict):
        raise MalformedFileError(
            path, "expected a JSON object keyed by integer ids", value=type(content).__name__
        )
    out: dict[int, Any] = {}
    for k, v in content.items():
        try:
            out[int(k)] = v
        except ValueError:
            raise MalformedFileError(path, "key is not an integer id", field=k, value=k) from None
    return out


def _numbers(
    path: Path, value: Any, fld: str, n: int | None = None, integer: bool = False
) -> np.ndarray:
    """A list of n finite numbers from a JSON field, else MalformedFileError.

    JSON ``true``/``false`` inside a list read as 1/0 (numpy's rule); strings, nulls and nested
    lists are rejected.
    """
    if not isinstance(value, list):
        raise MalformedFileError(path, "expected a list of numbers", field=fld, value=value)
    if n is not None and len(value) != n:
        raise MalformedFileError(
            path, f"expected {n} numbers, got {len(value)}", field=fld, value=value
        )
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise MalformedFileError(
            path, "expected a list of numbers", field=fld, value=value
        ) from None
    if arr.ndim != 1 or not np.isfinite(arr).all():
        raise MalformedFileError(path, "expected finite numbers", field=fld, value=value)
    if integer:
        if not (arr == np.round(arr)).all():
            raise MalformedFileError(path, "expected integers", field=fld, value=value)
        return arr.astype(np.int64)
    return arr


def _scalar(path: Path, entry: dict, key: str, fld: str, integer: bool = False) -> Any:
    if key not in entry:
        raise MalformedFileError(path, "required field is missing", field=fld)
    v = entry[key]
    t = type(v)
    if t is int or (t is float and math.isfinite(v) and (not integer or v == int(v))):
        return int(v) if integer else float(v)
    kind = "an integer" if integer else "a finite number"
    raise MalformedFileError(path, f"expected {kind}", field=fld, value=v)


def _required(path: Path, entry: Any, key: str, fld: str) -> Any:
    if not isinstance(entry, dict):
        raise MalformedFileError(path, "expected a JSON object", field=fld, value=entry)
    if key not in entry:
        raise MalformedFileError(path, "required field is missing", field=f"{fld}/{key}")
    return entry[key]


def _flt(x: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=np.float64).reshape(-1)]


# ---------------------------------------------------------------------------------------------
# scene_camera.json
# ---------------------------------------------------------------------------------------------

_CAMERA_KEYS = ("cam_K", "depth_scale", "cam_R_w2c", "cam_t_w2c")


def read_scene_camera(path: PathLike) -> dict[int, SceneCamera]:
    """Read ``scene_camera.json``: per image id, the camera.

    Raises:
        MissingFileError, MalformedFileError (for example ``cam_K`` with 8 numbers).
    """
    path = Path(path)
    out: dict[int, SceneCamera] = {}
    for im_id, e in sorted(_int_keyed(path, load_json(path)).items()):
        where = str(im_id)
        K = _numbers(path, _required(path, e, "cam_K", where), f"{where}/cam_K", 9).reshape(3, 3)
        ds = _scalar(path, e, "depth_scale", f"{where}/depth_scale") if "depth_scale" in e else 1.0
        if ds <= 0:
            raise MalformedFileError(
                path, "depth_scale must be positive", field=f"{where}/depth_scale", value=ds
            )
        R = t = None
        if "cam_R_w2c" in e or "cam_t_w2c" in e:
            R = _numbers(
                path, _required(path, e, "cam_R_w2c", where), f"{where}/cam_R_w2c", 9
            ).reshape(3, 3)
            t = _numbers(path, _required(path, e, "cam_t_w2c", where), f"{where}/cam_t_w2c", 3)
        try:
            check_K(K)
        except IntrinsicsError as err:
            raise MalformedFileError(
                path,
                f"not a usable camera matrix ({err})",
                field=f"{where}/cam_K",
                value=e["cam_K"],
            ) from None
        extra = {k: v for k, v in e.items() if k not in _CAMERA_KEYS}
        out[im_id] = SceneCamera(K=K, depth_scale=ds, R_w2c=R, t_w2c=t, extra=extra)
    return out


def write_scene_camera(path: PathLike, cameras: Mapping[int, SceneCamera]) -> Path:
    """Write ``scene_camera.json`` (atomic). Returns the path."""
    content: dict[int, dict[str, Any]] = {}
    for im_id, cam in cameras.items():
        e: dict[str, Any] = dict(cam.extra)
        e["cam_K"] = _flt(cam.K)
        e["depth_scale"] = float(cam.depth_scale)
        if cam.R_w2c is not None:
            e["cam_R_w2c"] = _flt(cam.R_w2c)
            e["cam_t_w2c"] = _flt(cam.t_w2c)
        content[int(im_id)] = e
    return save_json(path, content)


# ---------------------------------------------------------------------------------------------
# scene_gt.json: the only place where cam_R_m2c / cam_t_m2c meet Pose
# ---------------------------------------------------------------------------------------------


def pose_from_bop(cam_R_m2c: Sequence[float], cam_t_m2c: Sequence[float]) -> Pose:
    """BOP ``cam_R_m2c`` (9, row-major) and ``cam_t_m2c`` (3, mm) -> ``Pose``."""
    return Pose(np.asarray(cam_R_m2c, dtype=np.float64).reshape(3, 3), cam_t_m2c)


def pose_to_bop(pose: Pose) -> dict[str, list[float]]:
    """``Pose`` -> ``{"cam_R_m2c": 9 floats row-major, "cam_t_m2c": 3 floats mm}``."""
    return {"cam_R_m2c": _flt(pose.R_cam_obj), "cam_t_m2c": _flt(pose.t_cam_obj)}


def _per_image_lists(path: Path) -> dict[int, list]:
    data = _int_keyed(path, load_json(path))
    for im_id, v in data.items():
        if not isinstance(v, list):
            raise MalformedFileError(
                path, "expected a list of instances", field=str(im_id), value=v
            )
    return dict(sorted(data.items()))


def read_scene_gt(path: PathLike) -> dict[int, list[InstanceGT]]:
    """Read ``scene_gt.json``: per image id, the instances in file order (gt_idx order).

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    out: dict[int, list[InstanceGT]] = {}
    for im_id, insts in _per_image_lists(path).items():
        lst = []
        for i, e in enumerate(insts):
            where = f"{im_id}/{i}"
            R = _numbers(path, _required(path, e, "cam_R_m2c", where), f"{where}/cam_R_m2c", 9)
            t = _numbers(path, _required(path, e, "cam_t_m2c", where), f"{where}/cam_t_m2c", 3)
            _required(path, e, "obj_id", where)
            obj_id = _scalar(path, e, "obj_id", f"{where}/obj_id", integer=True)
            lst.append(InstanceGT(obj_id=obj_id, pose=pose_from_bop(R, t)))
        out[im_id] = lst
    return out


def write_scene_gt(path: PathLike, gt: Mapping[int, Sequence[InstanceGT]]) -> Path:
    """Write ``scene_gt.json`` (atomic). Returns the path."""
    content = {
        int(im_id): [{**pose_to_bop(g.pose), "obj_id": int(g.obj_id)} for g in insts]
        for im_id, insts in gt.items()
    }
    return save_json(path, content)


# ---------------------------------------------------------------------------------------------
# scene_gt_info.json
# ---------------------------------------------------------------------------------------------

_INFO_INT = ("px_count_all", "px_count_valid", "px_count_visib")


def read_scene_gt_info(path: PathLike) -> dict[int, list[InstanceInfo]]:
    """Read ``scene_gt_info.json``: per image id, one InstanceInfo per GT instance.

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    out: dict[int, list[InstanceInfo]] = {}
    for im_id, insts in _per_image_lists(path).items():
        lst = []
        for i, e in enumerate(insts):
            where = f"{im_id}/{i}"
            boxes = {
                k: _numbers(path, _required(path, e, k, where), f"{where}/{k}", 4, integer=True)
                for k in ("bbox_obj", "bbox_visib")
            }
            counts = {}
            for k in _INFO_INT:
                _required(path, e, k, where)
                counts[k] = _scalar(path, e, k, f"{where}/{k}", integer=True)
            _required(path, e, "visib_fract", where)
            vf = _scalar(path, e, "visib_fract", f"{where}/visib_fract")
            lst.append(InstanceInfo(**boxes, **counts, visib_fract=vf))
        out[im_id] = lst
    return out


def write_scene_gt_info(path: PathLike, info: Mapping[int, Sequence[InstanceInfo]]) -> Path:
    """Write ``scene_gt_info.json`` (atomic). Returns the path."""
    content = {
        int(im_id): [
            {
                "bbox_obj": [int(v) for v in x.bbox_obj],
                "bbox_visib": [int(v) for v in x.bbox_visib],
                "px_count_all": int(x.px_count_all),
                "px_count_valid": int(x.px_count_valid),
                "px_count_visib": int(x.px_count_visib),
                "visib_fract": float(x.visib_fract),
            }
            for x in insts
        ]
        for im_id, insts in info.items()
    }
    return save_json(path, content)


# ---------------------------------------------------------------------------------------------
# models_info.json
# ---------------------------------------------------------------------------------------------

_MODEL_KEYS = (
    "diameter",
    "min_x",
    "min_y",
    "min_z",
    "size_x",
    "size_y",
    "size_z",
    "symmetries_discrete",
    "symmetries_continuous",
)


def read_models_info(path: PathLike) -> dict[int, ModelInfo]:
    """Read ``models_info.json``: per object id, its ModelInfo.

    Raises:
        MissingFileError, MalformedFileError (for example a symmetry with 15 numbers).
    """
    path = Path(path)
    out: dict[int, ModelInfo] = {}
    for obj_id, e in sorted(_int_keyed(path, load_json(path)).items()):
        where = str(obj_id)
        _required(path, e, "diameter", where)
        diameter = _scalar(path, e, "diameter", f"{where}/diameter")
        if diameter <= 0:
            raise MalformedFileError(
                path, "diameter must be positive (mm)", field=f"{where}/diameter", value=diameter
            )
        vecs = {}
        for k in ("min", "size"):
            keys = [f"{k}_{a}" for a in "xyz"]
            present = [kk in e for kk in keys]
            if all(present):
                vecs[k] = np.array([_scalar(path, e, kk, f"{where}/{kk}") for kk in keys])
            elif any(present):
                missing = keys[present.index(False)]
                raise MalformedFileError(
                    path, "required field is missing", field=f"{where}/{missing}"
                )
            else:
                vecs[k] = None
        sd = e.get("symmetries_discrete", [])
        if not isinstance(sd, list):
            raise MalformedFileError(
                path, "expected a list", field=f"{where}/symmetries_discrete", value=sd
            )
        disc = (
            np.stack(
                [
                    _numbers(path, m, f"{where}/symmetries_discrete/{j}", 16).reshape(4, 4)
                    for j, m in enumerate(sd)
                ]
            )
            if sd
            else np.zeros((0, 4, 4))
        )
        sc = e.get("symmetries_continuous", [])
        if not isinstance(sc, list):
            raise MalformedFileError(
                path, "expected a list", field=f"{where}/symmetries_continuous", value=sc
            )
        cont = []
        for j, s in enumerate(sc):
            w = f"{where}/symmetries_continuous/{j}"
            axis = _numbers(path, _required(path, s, "axis", w), f"{w}/axis", 3)
            if not np.linalg.norm(axis) > 0:
                raise MalformedFileError(
                    path, "axis must be non-zero", field=f"{w}/axis", value=s["axis"]
                )
            offset = _numbers(path, _required(path, s, "offset", w), f"{w}/offset", 3)
            cont.append((axis, offset))
        extra = {k: v for k, v in e.items() if k not in _MODEL_KEYS}
        out[obj_id] = ModelInfo(
            diameter=diameter,
            min_xyz=vecs["min"],
            size_xyz=vecs["size"],
            symmetries_discrete=disc,
            symmetries_continuous=tuple(cont),
            extra=extra,
        )
    return out


def write_models_info(path: PathLike, infos: Mapping[int, ModelInfo]) -> Path:
    """Write ``models_info.json`` (atomic). Returns the path."""
    return save_json(path, {int(k): v.as_dict() for k, v in infos.items()})


# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------


def _imread(path: Path) -> np.ndarray:
    require_file(path, "image")
    buf = np.fromfile(path, dtype=np.uint8)
    im = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if im is None:
        raise MalformedFileError(path, "cannot decode image")
    return im


def _imwrite(path: Path, im: np.ndarray, params: Sequence[int] = ()) -> Path:
    ext = path.suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        raise ShapeError(f"unsupported image extension {path.suffix!r} for {path}")
    ok, buf = cv2.imencode(ext, im, list(params))
    if not ok:
        raise ShapeError(f"cv2 could not encode an image of shape {im.shape} as {ext}")
    return atomic_write_bytes(path, buf.tobytes())


def read_rgb(path: PathLike) -> np.ndarray:
    """Read a colour or grey image (png, jpg, tif) as (H, W, 3) uint8 RGB.

    Grey images (for example ITODD's ``gray/``) are stacked to 3 channels; an alpha channel is
    dropped; 16-bit images are scaled to 8 bits.

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    im = _imread(path)
    if im.dtype == np.uint16:
        im = np.round(im.astype(np.float64) / 257.0).astype(np.uint8)
    elif im.dtype != np.uint8:
        raise MalformedFileError(path, "expected an 8- or 16-bit image", value=str(im.dtype))
    if im.ndim == 2:
        return np.repeat(im[:, :, None], 3, axis=2)
    if im.shape[2] == 1:
        return np.repeat(im, 3, axis=2)
    if im.shape[2] == 4:
        return cv2.cvtColor(im, cv2.COLOR_BGRA2RGB)
    if im.shape[2] == 3:
        return cv2.cvtColor(im, cv2.COLOR_BGR2RGB)
    raise MalformedFileError(path, "unexpected channel count", value=im.shape)


def write_rgb(path: PathLike, rgb: np.ndarray, jpg_quality: int = 95) -> Path:
    """Write (H, W, 3) uint8 RGB (or (H, W) grey) to png/jpg, atomically. Returns the path."""
    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or not (rgb.ndim == 2 or (rgb.ndim == 3 and rgb.shape[2] == 3)):
        raise ShapeError(f"rgb must be (H, W, 3) or (H, W) uint8, got {rgb.shape} {rgb.dtype}")
    im = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if path.suffix.lower() in (".jpg", ".jpeg"):
        params = [cv2.IMWRITE_JPEG_QUALITY, int(jpg_quality)]
    else:
        params = [cv2.IMWRITE_PNG_COMPRESSION, 3] if path.suffix.lower() == ".png" else []
    return _imwrite(path, im, params)


def read_depth(path: PathLike, depth_scale: float) -> np.ndarray:
    """Read a BOP depth png as (H, W) float32 mm (``uint16 value * depth_scale``; 0 = no data).

    Raises:
        MissingFileError, MalformedFileError (not a 1-channel 16-bit or 8-bit image).
    """
    path = Path(path)
    im = _imread(path)
    if im.ndim != 2 or im.dtype not in (np.uint16, np.uint8):
        raise MalformedFileError(
            path, "depth must be a 1-channel 16-bit png", value=f"{im.shape} {im.dtype}"
        )
    return (im.astype(np.float64) * float(depth_scale)).astype(np.float32)


def choose_depth_scale(depth_mm: np.ndarray, candidates: Sequence[float] = DEPTH_SCALES) -> float:
    """The smallest candidate scale that stores ``depth_mm``'s maximum in uint16.

    Raises:
        DepthRangeError: the depth is too far for every candidate.
    """
    dmax = float(np.max(depth_mm)) if np.size(depth_mm) else 0.0
    for s in candidates:
        if np.round(dmax / s) <= 65535:
            return float(s)
    raise DepthRangeError(
        f"maximal depth {dmax} mm does not fit uint16 with any depth_scale in {list(candidates)}"
    )


def write_depth(path: PathLike, depth_mm: np.ndarray, depth_scale: float | None = None) -> float:
    """Write (H, W) depth in mm as a uint16 png storing ``round(depth / depth_scale)``.

    Args:
        path: output ``.png``.
        depth_mm: (H, W) float depth, mm; 0 means no measurement.
        depth_scale: mm per uint16 step; None picks the smallest of ``DEPTH_SCALES`` that fits.

    Returns:
        The depth_scale used (store it in ``scene_camera.json``).

    Raises:
        DepthRangeError: negative or non-finite depth, or a value over 65535 steps (names the
            file, the maximal depth and the scale).
    """
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ShapeError(f"depth images must be .png, got {path}")
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise ShapeError(f"depth must have shape (H, W), got {d.shape}")
    if not np.all(np.isfinite(d)) or (d.size and d.min() < 0):
        bad = d[~np.isfinite(d) | (d < 0)]
        raise DepthRangeError(
            f"{path}: depth must be finite and >= 0 mm, got value {bad.reshape(-1)[0]}"
        )
    scale = choose_depth_scale(d) if depth_scale is None else float(depth_scale)
    if not np.isfinite(scale) or scale <= 0:
        raise DepthRangeError(f"{path}: depth_scale must be positive, got {depth_scale!r}")
    q = np.round(d / scale)
    if q.size and q.max() > 65535:
        raise DepthRangeError(
            f"{path}: maximal depth {d.max()} mm overflows uint16 with depth_scale {scale} "
            f"(max {65535 * scale} mm)"
        )
    _imwrite(path, q.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    return scale


def read_mask(path: PathLike) -> np.ndarray:
    """Read a BOP mask png (0 / 255) as (H, W) bool.

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    im = _imread(path)
    if im.ndim == 3:
        im = im[:, :, 0]
    return im > 0


def write_mask(path: PathLike, mask: np.ndarray) -> Path:
    """Write an (H, W) bool mask as a 0 / 255 uint8 png, atomically. Returns the path."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ShapeError(f"mask must have shape (H, W), got {m.shape}")
    return _imwrite(Path(path), (m > 0).astype(np.uint8) * 255, [cv2.IMWRITE_PNG_COMPRESSION, 3])
