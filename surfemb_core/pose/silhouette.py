"""A silhouette term for the refinement: the mask on both sides of the projected contour.

The correspondence objective of the refinement (SPEC section 4) pins the pose across the line
of sight far better than along it: the keys change slowly over the surface, so a pose a few
percent too far or too near loses little likelihood, and the points on the silhouette, whose
bilinear footprint mixes in background queries, even favour a smaller, farther pose. On the
estimator benchmark every failing crop of the soft, plate, small, confident-mask and can
conditions was 0.09-0.18 d too far with the rotation about right.

The mask is sharp where the keys are flat: at the silhouette. For each visible point on the
contour of the projected surface (seen obliquely, with nothing of the object projected just
beyond it along its outward image normal ``n``) this term adds

    log sigmoid(m(pi(X) - delta n)) + log sigmoid(-m(pi(X) + delta n))

with ``m`` the mask logits sampled bilinearly, ``delta`` one pixel: just inside the contour the
mask should say "object", just outside "background". A pose too far moves the contour inwards
and the outer sample onto object pixels, a pose too near the inner sample onto background; both
cost. The contour and its normals are chosen at the start of each refinement (like the visible
surface) and move with the pose. A contour point counts only where its correspondence is
plausible at the start (``CONTOUR_MIN_LL_OVER_UNIFORM``, ``refine._trusted``): where an occluder
hides the outline, a trained mask head says "background" over the hidden part, and the term
would pull the pose towards the visible part; the occluder's queries give the hidden contour
points a likelihood far below a uniform guess, so they are left out.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import torch

# a contour point is seen at least this obliquely (cosine of the angle between its normal and
# the line of sight) ...
CONTOUR_MAX_COS = 0.3
# ... and no visible point projects to the pixel this far beyond it along its image normal
CONTOUR_PROBE_PX = 1.0
# the mask is sampled this far inside and outside the contour, pixels
DELTA_PX = 1.0
# a contour point counts only where its correspondence log-likelihood at the start of the
# refinement is at least this much above a uniform guess, log(1 / |S|): queries of an
# occluder or of confident noise are far below it, so the mask is not trusted there
CONTOUR_MIN_LL_OVER_UNIFORM = math.log(0.1)


class PerPointTerm:
    """What the refinement's mask terms share: ``y`` (n, 3) points, ``index`` (n,) rows or
    None, and the per-point fields named in ``PER_POINT``, which :meth:`subset` slices."""

    PER_POINT: ClassVar[tuple[str, ...]] = ("y",)

    @property
    def n(self) -> int:
        return int(self.y.shape[0])

    def subset(self, keep: np.ndarray):
        """The term over the points where ``keep`` (n,) bool is True (None if none is); the
        divisor ``n_points`` is unchanged."""
        keep = np.asarray(keep, dtype=bool)
        if not keep.any():
            return None
        rows = {name: getattr(self, name)[keep] for name in self.PER_POINT}
        if self.index is not None:
            rows["index"] = self.index[keep]
        return dataclasses.replace(self, **rows)


@dataclass(frozen=True)
class SilhouetteTerm(PerPointTerm):
    """Fixed data of the silhouette term of one refinement.

    Attributes:
        y: (n, 3) float64 contour points in the initial camera frame minus the refinement's
            centroid, mm (the same parametrisation as ``RefineProblem.y``).
        normal2d: (n, 2) float64 unit outward image normals of the contour points.
        logits: (H, W) float64 mask logits.
        weight: multiplies the term's sum, which is then divided by ``n_points``, the number of
            visible points the contour was taken from (as the correspondence sum is divided by
            its points: the balance of the two does not depend on ``refine_max_points``).
        n_points: number of visible points at the initial pose.
        index: (n,) rows of the contour points in the arrays :func:`contour_term` was given.
    """

    y: np.ndarray
    normal2d: np.ndarray
    logits: np.ndarray
    weight: float
    n_points: int
    index: np.ndarray | None = None

    PER_POINT = ("y", "normal2d")

    def sums(
        self, X: np.ndarray, K: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """The term's sum over the contour points at camera-frame positions ``X`` and its
        gradient w.r.t. each ``X``.

        Args:
            X: (n, 3) float64 contour points in the camera frame, mm.
            K: (3, 3) crop intrinsics.

        Returns:
            f: sum of ``log sigmoid(m_in) + log sigmoid(-m_out)`` (nats, <= 0).
            gX: (n, 3) float64 ``df / dX``.
        """
        iz = 1.0 / np.maximum(X[:, 2], 1e-6)
        ex = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) * iz
        ey = (K[1, 1] * iz) * X[:, 1]
        px, py = ex + K[0, 2], ey + K[1, 2]
        nx, ny = self.normal2d[:, 0], self.normal2d[:, 1]
        m_in, gx_in, gy_in = _bilinear(self.logits, px - DELTA_PX * nx, py - DELTA_PX * ny)
        m_out, gx_out, gy_out = _bilinear(self.logits, px + DELTA_PX * nx, py + DELTA_PX * ny)
        # log sigmoid(a) = -softplus(-a), with d/da = sigmoid(-a)
        f = -np.logaddexp(0.0, -m_in) - np.logaddexp(0.0, m_out)
        s_in = _sigmoid(-m_in)  # d log sigmoid(m_in) / d m_in
        s_out = _sigmoid(m_out)  # -d log sigmoid(-m_out) / d m_out
        dfx = s_in * gx_in - s_out * gx_out
        dfy = s_in * gy_in - s_out * gy_out
        gX = np.empty_like(X)
        gX[:, 0] = dfx * (K[0, 0] * iz)
        gX[:, 1] = (dfx * K[0, 1] + dfy * K[1, 1]) * iz
        gX[:, 2] = -(dfx * ex + dfy * ey) * iz
        return float(f.sum()), gX


def _sigmoid(a: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * a))


def _bilinear(img: np.ndarray, px: np.ndarray, py: np.ndarray):
    """Bilinear samples of ``img`` (H, W) at (px, py) and their x / y derivatives (zero along
    a coordinate clamped at the border)."""
    h, w = img.shape
    pxc = np.clip(px, 0.0, w - 1 - 1e-6)
    pyc = np.clip(py, 0.0, h - 1 - 1e-6)
    x0 = np.floor(pxc).astype(np.intp)
    y0 = np.floor(pyc).astype(np.intp)
    ax, ay = pxc - x0, pyc - y0
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    v00, v10, v01, v11 = img[y0, x0], img[y0, x1], img[y1, x0], img[y1, x1]
    dx, dy = v10 - v00, v01 - v00
    dxy = v11 - v10 - dy
    val = v00 + ax * dx + ay * (dy + ax * dxy)
    return val, (dx + ay * dxy) * (px == pxc), (dy + ax * dxy) * (py == pyc)


def contour_term(
    cam: torch.Tensor,
    normals_cam: torch.Tensor,
    centroid: torch.Tensor,
    K: np.ndarray,
    logits: torch.Tensor,
    weight: float,
    n_points: int,
    valid: torch.Tensor | None = None,
) -> SilhouetteTerm | None:
    """The silhouette term of a refinement, from its visible points at the initial pose.

    Args:
        cam: (n, 3) visible points in the initial camera frame, mm (all of them, before any
            subsampling: the contour test needs the projected surface).
        normals_cam: (n, 3) their unit normals in the camera frame.
        centroid: (3,) the refinement's centroid (``RefineProblem.centroid``), mm.
        K: (3, 3) crop intrinsics.
        logits: (H, W) mask logits.
        weight: ``EstimatorConfig.refine_silhouette``.
        n_points: the number of visible points ``cam`` holds (the term's divisor).
        valid: optional (H, W) bool; contour points whose outer sample falls where it is
            False (outside the camera image) are left out: the mask says nothing there.

    Returns:
        The term, or None when no contour point is found.
    """
    c = cam.double().cpu().numpy()
    nrm = normals_cam.double().cpu().numpy()
    m = logits.double().cpu().numpy()
    h, w = m.shape
    z = np.maximum(c[:, 2], 1e-6)
    qx = (K[0, 0] * c[:, 0] + K[0, 1] * c[:, 1]) / z + K[0, 2]
    qy = K[1, 1] * c[:, 1] / z + K[1, 2]
    cos = -(c * nrm).sum(axis=1) / np.maximum(np.linalg.norm(c, axis=1), 1e-9)
    n2 = nrm[:, :2] / np.maximum(np.linalg.norm(nrm[:, :2], axis=1, keepdims=True), 1e-9)
    # the projected surface, one pixel of margin round the crop
    occ = np.zeros((h + 2, w + 2), dtype=bool)
    ix = np.clip(np.round(qx).astype(np.intp), -1, w) + 1
    iy = np.clip(np.round(qy).astype(np.intp), -1, h) + 1
    occ[iy, ix] = True
    ox = np.clip(np.round(qx + CONTOUR_PROBE_PX * n2[:, 0]).astype(np.intp), -1, w) + 1
    oy = np.clip(np.round(qy + CONTOUR_PROBE_PX * n2[:, 1]).astype(np.intp), -1, h) + 1
    keep = (cos < CONTOUR_MAX_COS) & ~occ[oy, ox]
    if valid is not None:
        v = np.pad(valid.cpu().numpy().astype(bool), 1)  # outside the crop: not valid
        sx = np.clip(np.round(qx + DELTA_PX * n2[:, 0]).astype(np.intp), -1, w) + 1
        sy = np.clip(np.round(qy + DELTA_PX * n2[:, 1]).astype(np.intp), -1, h) + 1
        keep &= v[sy, sx]
    sel = np.flatnonzero(keep)
    if sel.size == 0:
        return None
    return SilhouetteTerm(
        y=c[sel] - centroid.double().cpu().numpy(),
        normal2d=n2[sel],
        logits=m,
        weight=float(weight),
        n_points=int(n_points),
        index=sel,
    )
