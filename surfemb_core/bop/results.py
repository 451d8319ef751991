"""BOP results: pose results CSV (BOP19), detections JSON (BOP 2022+) and test targets.

Results CSV (SPEC §6)::

    scene_id,im_id,obj_id,score,R,t,time
    1,3,5,0.87,0.1 0.2 ... (9 numbers, row-major),10.5 -3.25 800.0 (mm),1.234

Numbers are written as the BOP toolkit writes them: integers as ``%d``, floats with Python's
``str`` (the shortest representation that reads back to the same float64), the 9 numbers of R
and the 3 of t separated by single spaces. ``time`` is the run time of the whole image in
seconds and must be the same on every row of one image (``-1`` when unknown). Rows are written
in the order given.
"""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surfemb_core.bop.io import (
    atomic_write_text,
    load_json,
    pose_from_bop,
    pose_to_bop,
    save_json,
)
from surfemb_core.errors import MalformedFileError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.io import require_file

__all__ = [
    "RESULTS_HEADER",
    "Detection",
    "PoseResult",
    "TestTarget",
    "by_image",
    "format_results_csv",
    "read_detections_json",
    "read_results_csv",
    "read_test_targets",
    "write_detections_json",
    "write_results_csv",
    "write_test_targets",
]

RESULTS_HEADER = "scene_id,im_id,obj_id,score,R,t,time"

PathLike = str | os.PathLike


@dataclass(frozen=True)
class PoseResult:
    """One pose estimate (a row of a BOP19 results CSV).

    Attributes:
        scene_id: BOP scene id.
        im_id: BOP image id.
        obj_id: BOP object id.
        score: confidence, higher is better.
        pose: object-to-camera pose, mm.
        time_s: run time of the whole image, seconds (same for all rows of an image); -1 unknown.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    pose: Pose
    time_s: float = -1.0

    def __post_init__(self) -> None:
        for k in ("scene_id", "im_id", "obj_id"):
            object.__setattr__(self, k, int(getattr(self, k)))
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "time_s", float(self.time_s))
        if not math.isfinite(self.score) or not math.isfinite(self.time_s):
            raise ShapeError(f"score and time must be finite, got {self.score}, {self.time_s}")
        if not (
            np.all(np.isfinite(self.pose.R_cam_obj)) and np.all(np.isfinite(self.pose.t_cam_obj))
        ):
            raise ShapeError(
                f"pose of scene {self.scene_id} image {self.im_id} obj {self.obj_id} is not finite"
            )

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PoseResult):
            return NotImplemented
        return (
            (self.scene_id, self.im_id, self.obj_id, self.score, self.time_s)
            == (other.scene_id, other.im_id, other.obj_id, other.score, other.time_s)
            and np.array_equal(self.pose.R_cam_obj, other.pose.R_cam_obj)
            and np.array_equal(self.pose.t_cam_obj, other.pose.t_cam_obj)
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class Detection:
    """One 2D detection (an element of a BOP 2022+ detections JSON).

    Attributes:
        scene_id: BOP scene id.
        im_id: BOP image id (``image_id`` in the file).
        obj_id: BOP object id (``category_id`` in the file).
        score: detector confidence.
        bbox_xywh: (4,) float64 [x, y, w, h], pixels.
        time_s: detector run time of the image, seconds, or None when absent.
    """

    scene_id: int
    im_id: int
    obj_id: int
    score: float
    bbox_xywh: np.ndarray
    time_s: float | None = None

    def __post_init__(self) -> None:
        for k in ("scene_id", "im_id", "obj_id"):
            object.__setattr__(self, k, int(getattr(self, k)))
        object.__setattr__(self, "score", float(self.score))
        b = np.asarray(self.bbox_xywh, dtype=np.float64).reshape(-1)
        if b.shape != (4,):
            raise ShapeError(f"bbox must have 4 numbers [x, y, w, h], got {b.tolist()}")
        object.__setattr__(self, "bbox_xywh", b)
        if self.time_s is not None:
            object.__setattr__(self, "time_s", float(self.time_s))

    @property
    def box_xyxy(self) -> np.ndarray:
        """(4,) float64 (x1, y1, x2, y2) = (x, y, x + w, y + h), pixels."""
        x, y, w, h = self.bbox_xywh
        return np.array((x, y, x + w, y + h))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Detection):
            return NotImplemented
        return (self.scene_id, self.im_id, self.obj_id, self.score, self.time_s) == (
            other.scene_id,
            other.im_id,
            other.obj_id,
            other.score,
            other.time_s,
        ) and np.array_equal(self.bbox_xywh, other.bbox_xywh)

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True)
class TestTarget:
    """One entry of ``test_targets_bop19.json``: how many instances of an object to estimate.

    Attributes:
        scene_id: BOP scene id.
        im_id: BOP image id.
        obj_id: BOP object id.
        inst_count: number of instances of the object in the image.
    """

    __test__ = False  # not a pytest test class

    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def by_image(items: Iterable) -> dict[tuple[int, int], list]:
    """Group results, detections or targets by (scene_id, im_id), keeping their order."""
    out: dict[tuple[int, int], list] = defaultdict(list)
    for x in items:
        out[(x.scene_id, x.im_id)].append(x)
    return dict(out)


# ---------------------------------------------------------------------------------------------
# Results CSV
# ---------------------------------------------------------------------------------------------


def _num(x: float) -> str:
    return str(float(x))


def format_results_csv(results: Sequence[PoseResult], path: PathLike = "<results>") -> str:
    """The BOP19 CSV text of ``results`` (header first, one row per result, rows in order).

    ``path`` only names the file in error messages.

    Raises:
        MalformedFileError: rows of one image carry different times (field ``time``).
    """
    times: dict[tuple[int, int], float] = {}
    lines = [RESULTS_HEADER]
    for r in results:
        key = (r.scene_id, r.im_id)
        if key in times and times[key] != r.time_s:
            raise MalformedFileError(
                path,
                f"rows of scene {key[0]} image {key[1]} have different times "
                f"({times[key]} and {r.time_s}); BOP19 needs one time per image",
                field="time",
                value=r.time_s,
            )
        times.setdefault(key, r.time_s)
        bop = pose_to_bop(r.pose)
        lines.append(
            f"{r.scene_id:d},{r.im_id:d},{r.obj_id:d},{_num(r.score)},"
            f"{' '.join(map(_num, bop['cam_R_m2c']))},{' '.join(map(_num, bop['cam_t_m2c']))},"
            f"{_num(r.time_s)}"
        )
    return "\n".join(lines) + "\n"


def write_results_csv(path: PathLike, results: Sequence[PoseResult]) -> Path:
    """Write a BOP19 results CSV atomically. Returns the path.

    Raises:
        MalformedFileError: inconsistent per-image times (names the output file).
    """
    path = Path(path)
    return atomic_write_text(path, format_results_csv(results, path))


def read_results_csv(path: PathLike) -> list[PoseResult]:
    """Read a BOP19 results CSV (the header line is optional, as in the BOP toolkit).

    Raises:
        MissingFileError: no such file. NotAFileError: ``path`` is a folder.
        MalformedFileError: a row without 7 fields, R without 9 numbers, ... (names the line).
    """
    path = require_file(path, "results CSV file")
    out: list[PoseResult] = []
    with open(path, encoding="utf-8") as f:
        for line_no, raw in enumerate(f, start=1):
            line = raw.strip()
            if not line or (line_no == 1 and line.replace(" ", "") == RESULTS_HEADER):
                continue
            fields = line.split(",")
            where = f"line {line_no}"
            if len(fields) != 7:
                raise MalformedFileError(
                    path,
                    f"expected 7 comma-separated fields, got {len(fields)}",
                    field=where,
                    value=line,
                )
            try:
                scene_id, im_id, obj_id = (int(x) for x in fields[:3])
            except ValueError:
                raise MalformedFileError(
                    path,
                    "scene_id, im_id and obj_id must be integers",
                    field=where,
                    value=",".join(fields[:3]),
                ) from None
            nums = {}
            for name, text, n in (
                ("score", fields[3], 1),
                ("R", fields[4], 9),
                ("t", fields[5], 3),
                ("time", fields[6], 1),
            ):
                try:
                    vals = [float(x) for x in text.split()]
                except ValueError:
                    vals = []
                if len(vals) != n or not all(math.isfinite(v) for v in vals):
                    raise MalformedFileError(
                        path,
                        f"expected {n} finite number(s)",
                        field=f"{where}/{name}",
                        value=text,
                    )
                nums[name] = vals
            out.append(
                PoseResult(
                    scene_id,
                    im_id,
                    obj_id,
                    nums["score"][0],
                    pose_from_bop(nums["R"], nums["t"]),
                    nums["time"][0],
                )
            )
    return out


# ---------------------------------------------------------------------------------------------
# Detections JSON and test targets
# ---------------------------------------------------------------------------------------------


def _list_of_dicts(path: Path) -> list[dict]:
    data = load_json(path)
    if not isinstance(data, list):
        raise MalformedFileError(path, "expected a JSON list", value=type(data).__name__)
    for i, e in enumerate(data):
        if not isinstance(e, dict):
            raise MalformedFileError(path, "expected a JSON object", field=str(i), value=e)
    return data


def _get(path: Path, e: dict, key: str, where: str, kind: type) -> object:
    if key not in e:
        raise MalformedFileError(path, "required field is missing", field=f"{where}/{key}")
    v = e[key]
    ok = isinstance(v, (int, float)) and not isinstance(v, bool)
    if kind is int:
        ok = ok and float(v) == int(v)
    if not ok or not math.isfinite(float(v)):
        raise MalformedFileError(
            path, f"expected a finite {kind.__name__}", field=f"{where}/{key}", value=v
        )
    return kind(v)


def read_detections_json(path: PathLike) -> list[Detection]:
    """Read a BOP detections JSON: list of {scene_id, image_id, category_id, score, bbox, time}.

    Extra fields (for example ``segmentation``) are ignored.

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    out = []
    for i, e in enumerate(_list_of_dicts(path)):
        w = str(i)
        bbox = e.get("bbox")
        if (
            not isinstance(bbox, list)
            or len(bbox) != 4
            or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in bbox)
            or not all(math.isfinite(float(x)) for x in bbox)
        ):
            raise MalformedFileError(
                path, "expected 4 finite numbers [x, y, w, h]", field=f"{w}/bbox", value=bbox
            )
        t = _get(path, e, "time", w, float) if e.get("time") is not None else None
        out.append(
            Detection(
                scene_id=_get(path, e, "scene_id", w, int),
                im_id=_get(path, e, "image_id", w, int),
                obj_id=_get(path, e, "category_id", w, int),
                score=_get(path, e, "score", w, float),
                bbox_xywh=np.asarray(bbox, dtype=np.float64),
                time_s=t,
            )
        )
    return out


def write_detections_json(path: PathLike, detections: Sequence[Detection]) -> Path:
    """Write a BOP detections JSON atomically (one detection per line). Returns the path."""
    content = []
    for d in detections:
        e = {
            "scene_id": d.scene_id,
            "image_id": d.im_id,
            "category_id": d.obj_id,
            "score": d.score,
            "bbox": [float(x) for x in d.bbox_xywh],
        }
        if d.time_s is not None:
            e["time"] = d.time_s
        content.append(e)
    return save_json(path, content)


def read_test_targets(path: PathLike) -> list[TestTarget]:
    """Read ``test_targets_bop19.json``: list of {scene_id, im_id, obj_id, inst_count}.

    Raises:
        MissingFileError, MalformedFileError.
    """
    path = Path(path)
    out = []
    for i, e in enumerate(_list_of_dicts(path)):
        w = str(i)
        tgt = TestTarget(
            *(_get(path, e, k, w, int) for k in ("scene_id", "im_id", "obj_id", "inst_count"))
        )
        if tgt.inst_count < 1:
            raise MalformedFileError(
                path, "inst_count must be >= 1", field=f"{w}/inst_count", value=tgt.inst_count
            )
        out.append(tgt)
    return out


def write_test_targets(path: PathLike, targets: Sequence[TestTarget]) -> Path:
    """Write ``test_targets_bop19.json`` atomically. Returns the path."""
    content = [
        {"im_id": t.im_id, "inst_count": t.inst_count, "obj_id": t.obj_id, "scene_id": t.scene_id}
        for t in targets
    ]
    return save_json(path, content)
