"""Visual outputs: mesh markers (``~/markers``) and the debug overlay image (``~/debug/overlay``).

Markers: a ``DELETEALL`` first (the previous frame's markers disappear), then per estimated
instance a ``MESH_RESOURCE`` marker (``file://`` URI of the object's mesh, scaled from the
file's units to metres) and a ``TEXT_VIEW_FACING`` label (name and score) above it.

Overlay: the colour image with each estimated object's silhouette outline (its mesh triangles
projected and filled with OpenCV, no OpenGL), its name and score; skipped detections' boxes in
grey. The node draws it only while ``~/debug/overlay`` has a subscriber.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Vector3
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

from surfemb_core.pipeline import FrameResult
from surfemb_ros.conversions import pose_to_msg

_SCALE_TO_M = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}
#: RGB colours of the objects, cycled by obj_id
PALETTE = ((0, 200, 83), (41, 121, 255), (255, 145, 0), (213, 0, 249), (0, 184, 212),
           (255, 214, 0))


@functools.lru_cache(maxsize=256)
def _uri(path: str) -> str:
    return Path(path).resolve().as_uri()


def colour(obj_id: int) -> tuple[int, int, int]:
    return PALETTE[int(obj_id) % len(PALETTE)]


def markers(
    result: FrameResult,
    header: Header,
    names: Mapping[int, str],
    meshes: Mapping[int, tuple[Path, str]],
    ns: str = "surfemb",
) -> MarkerArray:
    """The ``MarkerArray`` of one frame (see the module docstring)."""
    arr = MarkerArray()
    clear = Marker(header=header, ns=ns, action=Marker.DELETEALL)
    arr.markers.append(clear)
    k = 0
    for inst in result.instances:
        if not inst.ok:
            continue
        oid = inst.detection.obj_id
        r, g, b = (c / 255.0 for c in colour(oid))
        pose = pose_to_msg(inst.pose)
        m = Marker(header=header, ns=ns, id=k, action=Marker.ADD, pose=pose,
                   lifetime=Duration(sec=0))
        mesh = meshes.get(oid)
        if mesh is not None:
            m.type = Marker.MESH_RESOURCE
            m.mesh_resource = _uri(str(mesh[0]))
            s = _SCALE_TO_M.get(mesh[1], 1e-3)
            m.scale = Vector3(x=s, y=s, z=s)
        else:
            m.type = Marker.SPHERE
            m.scale = Vector3(x=0.02, y=0.02, z=0.02)
        m.color = ColorRGBA(r=r, g=g, b=b, a=0.8)
        arr.markers.append(m)
        t = Marker(header=header, ns=ns + "_labels", id=k, action=Marker.ADD,
                   type=Marker.TEXT_VIEW_FACING, pose=pose)
        t.pose.position.y -= 0.05  # above the object in an optical frame (y down)
        t.scale.z = 0.03
        t.color = ColorRGBA(r=1.0, g=1.0, b=1.0, a=1.0)
        t.text = f"{names.get(oid, str(oid))} {inst.estimate.score:.2f}"
        arr.markers.append(t)
        k += 1
    return arr


def outline(obj, pose, K: np.ndarray, shape: tuple[int, int]) -> list[np.ndarray]:
    """Silhouette contours (OpenCV format) of a mesh at a pose in an image of ``shape`` (H, W).

    The mesh's triangles in front of the camera are projected and filled; the contours of the
    filled mask are returned.
    """
    v = np.asarray(obj.mesh.vertices, dtype=np.float64)
    f = np.asarray(obj.mesh.faces)
    cam = v @ pose.R_cam_obj.T + pose.t_cam_obj
    z = cam[:, 2]
    ok = np.all(z[f] > 1e-3, axis=1)
    if not ok.any():
        return []
    uv = cam[:, :2] / np.maximum(z[:, None], 1e-3) * np.diag(K)[:2] + K[:2, 2]
    lim = 4.0 * max(shape)
    uv = np.clip(uv, -lim, lim)
    tri = np.round(uv[f[ok]] * 4).astype(np.int32)  # 2 bits of sub-pixel precision
    mask = np.zeros(shape, np.uint8)
    cv2.fillPoly(mask, list(tri), 255, lineType=cv2.LINE_8, shift=2)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    return list(contours)


def overlay(
    rgb: np.ndarray,
    K: np.ndarray,
    result: FrameResult,
    objects: Mapping[int, object],
    names: Mapping[int, str],
) -> np.ndarray:
    """(H, W, 3) uint8 RGB: the frame with outlines, names and scores (a new array)."""
    img = np.ascontiguousarray(rgb).copy()
    H, W = img.shape[:2]
    for inst in result.instances:
        b = inst.detection.box_xyxy
        if not inst.ok:
            if b.shape == (4,) and np.all(np.isfinite(b)) and np.all(np.abs(b) < 1e5):
                cv2.rectangle(img, (int(b[0]), int(b[1])), (int(b[2]), int(b[3])),
                              (128, 128, 128), 1)
            continue
        oid = inst.detection.obj_id
        col = colour(oid)
        obj = objects.get(oid)
        if obj is not None:
            cs = outline(obj, inst.pose, K, (H, W))
            cv2.drawContours(img, cs, -1, col, 2, lineType=cv2.LINE_AA)
        label = f"{names.get(oid, str(oid))} {inst.estimate.score:.2f}"
        x = int(np.clip(b[0], 0, W - 1))
        y = int(np.clip(b[1] - 4, 10, H - 1))
        cv2.putText(img, label, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.4, col, 1, cv2.LINE_AA)
    return img
