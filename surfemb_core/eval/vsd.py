"""VSD with rendered depth: renders the model at both poses and scores against a depth image.

The error itself is :func:`surfemb_core.eval.metrics.vsd_from_depth`; this module adds the
renders (``Renderer.render_object(obj, K, pose, w, h).depth``, mm) and the BOP toolkit's
shortcut: when the image projections of the two bounding spheres do not overlap, VSD is 1 for
every tau without rendering.

Pixel centres: the project's renderer follows OpenCV (pixel ``(u, v)`` is the image point
``(u, v)``), while the toolkit's renderer samples pixel ``(u, v)`` at ``(u + 0.5, v + 0.5)``
of the same ``K``. To render the toolkit's depth maps, the VSD renders (and only they) use the
principal point shifted by ``VSD_RENDER_PP_SHIFT = -0.5`` px (:func:`vsd_render_K`); the
distance images are then computed with the unshifted ``K``, as the toolkit does. With the
shift AR_VSD equals the official figure; without it renders are half a pixel off.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from surfemb_core.errors import ShapeError
from surfemb_core.eval.metrics import (
    VSD_DELTA_MM,
    VSD_TAUS,
    sphere_projections_overlap,
    vsd_from_depth,
)
from surfemb_core.geometry.pose import Pose


class DepthRenderer(Protocol):
    """What VSD needs of ``surfemb_core.render.Renderer``."""

    def render_object(self, obj, K, pose, width, height):  # -> ObjectRender with .depth (H, W)
        ...


#: principal point shift (px) of the VSD renders: the toolkit's pixel-centre convention
VSD_RENDER_PP_SHIFT = -0.5


def vsd_render_K(K: np.ndarray) -> np.ndarray:
    """(3, 3) float64 copy of ``K`` with ``cx``, ``cy`` moved by ``VSD_RENDER_PP_SHIFT`` px.

    Rendering with it through the project's (OpenCV-convention) renderer gives the toolkit's
    depth maps, whose pixel ``(u, v)`` samples the image point ``(u + 0.5, v + 0.5)`` of ``K``.
    """
    K2 = np.array(K, dtype=np.float64, copy=True)
    if K2.shape != (3, 3):
        raise ShapeError(f"K must be (3, 3), got {K2.shape}")
    K2[0, 2] += VSD_RENDER_PP_SHIFT
    K2[1, 2] += VSD_RENDER_PP_SHIFT
    return K2


def render_depth(renderer: DepthRenderer, obj, K: np.ndarray, pose: Pose, width: int,
                 height: int) -> np.ndarray:
    """Depth of ``obj`` alone at ``pose`` as the BOP toolkit renders it for VSD.

    Args:
        renderer: anything with ``render_object(obj, K, pose, width, height).depth``.
        obj: the ``ObjectModel``.
        K: (3, 3) float64 intrinsics of the test image (OpenCV convention); the render uses
            :func:`vsd_render_K` of it.
        pose: model-to-camera pose, mm.
        width, height: image size, px.

    Returns:
        (H, W) float32 depth, mm, 0 off the object.
    """
    depth = np.asarray(renderer.render_object(obj, vsd_render_K(K), pose, int(width),
                                              int(height)).depth)
    if depth.shape != (int(height), int(width)):
        raise ShapeError(f"renderer returned depth of shape {depth.shape}, "
                         f"expected {(int(height), int(width))}")
    return depth


def vsd(pose_est: Pose, pose_gt: Pose, depth_test: np.ndarray, K: np.ndarray, obj,
        renderer: DepthRenderer, diameter: float, taus: Sequence[float] = VSD_TAUS,
        delta: float = VSD_DELTA_MM, normalized_by_diameter: bool = True,
        depth_gt: np.ndarray | None = None) -> np.ndarray:
    """VSD errors (T,) of an estimate against one GT instance (BOP19 definition).

    Both poses are rendered with :func:`render_depth` (the toolkit's pixel centres).

    Args:
        pose_est: estimated pose, mm.
        pose_gt: ground-truth pose, mm.
        depth_test: (H, W) test depth image, mm, 0 where missing.
        K: (3, 3) intrinsics of the test image.
        obj: the ``ObjectModel`` to render.
        renderer: a ``surfemb_core.render.Renderer`` (or anything with ``render_object``).
        diameter: object diameter, mm.
        taus: misalignment tolerances (BOP19: 0.05 .. 0.5 of the diameter).
        delta: visibility tolerance, mm (BOP19: 15).
        normalized_by_diameter: BOP19: True.
        depth_gt: optional precomputed ``render_depth`` of the GT pose (reuse across
            estimates).

    Returns:
        (T,) float64 errors in [0, 1].
    """
    n_tau = len(taus)
    if not sphere_projections_overlap(0.5 * diameter, pose_est.t_cam_obj, pose_gt.t_cam_obj):
        return np.ones(n_tau)
    h, w = np.shape(depth_test)
    if depth_gt is None:
        depth_gt = render_depth(renderer, obj, K, pose_gt, w, h)
    depth_est = render_depth(renderer, obj, K, pose_est, w, h)
    return vsd_from_depth(depth_est, depth_gt, depth_test, K, diameter, taus, delta,
                          normalized_by_diameter)
