"""An outline term for the refinement: the projected surface's outline on the mask's.

The correspondence objective counts surface points, not pixels: a point whose pixel says
nothing (an occluder's weak queries under a mask that still says "object") scores about a
uniform guess wherever it is, and scores better on any informative pixel that shows a surface
point near its own. For an object whose keys change slowly across a large face, a pose a few
percent too far then wins: it moves those points onto the visible face, and the rest lose
little (measured on the benchmark's thin plate under its noise band: the band's points gain
0.5-2 nats each at the failing estimates; without the band the plate's recall is 0.975 instead
of 0.85). The pixels count once each in the hypothesis score's mask term, but the refinement
had nothing that said the object must still cover the mask.

This term does. At the start of each refinement it takes the front-facing surface points on the
boundary of their own projection (the object's outline at that pose, one point per outline
pixel) and, as they move with the pose, charges each one by its distance ``x`` (pixels) from
the mask's outline, positive inside the mask::

    cost(x) = b^2 (1 - exp(-u^2 / b^2)),  u = max(x - INSIDE_PX, 0) + min(x + OUTSIDE_PX, 0)

with ``b`` = ``REACH_PX``. The dead zone ``[-OUTSIDE_PX, INSIDE_PX]`` is what the pixel grid
and the samples cannot resolve (the outermost surface samples lie up to about a sample spacing
inside the true outline; at the true pose of the benchmark's objects the outline points lie
-0.1 to 1.1 px inside the mask's outline), so within it the correspondences alone decide, and the
term changes nothing at the truth. Beyond it the term pulls the outline back onto the mask's from
either side; the Welsch shape lets it fade for points several pixels off (a mask that covers a
second instance, an occluder the mask leaves out), instead of dragging the pose there.

Outline points whose correspondence at the start is implausible (worse than a tenth of a
uniform guess: an occluder's or confident noise's queries) are left out, as for the silhouette
term (``refine._trusted``): where an occluder hides the outline, the mask's outline is the
occluder's edge, not the object's.

Off by default (``EstimatorConfig.refine_outline`` = ``refine_outline_explore`` = 0): the term
trusts the mask's outline to a pixel. On the benchmark's rendered masks it takes the thin plate
from 0.85 to 0.93 and the symmetric can from 0.90 to 0.99, but with the mask 2 px too loose or
too tight (``benchmarks.estimator`` conditions ``mask_dilated_2px`` / ``mask_eroded_2px``) the
sharp mug falls from 0.90-1.00 to 0.50-0.70 (docs/python_api.md, "fourth session"). Use it
where the mask is exact to a pixel (rendered, or cut from a depth image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage
import torch

from surfemb_core.pose.silhouette import PerPointTerm, _bilinear

# dead zone of the outline distance, pixels: an outline point up to this far inside the mask's
# outline ...
INSIDE_PX = 1.0
# ... or this far outside it costs nothing
OUTSIDE_PX = 0.5
# scale of the Welsch cost beyond the dead zone, pixels: the pull peaks this far / sqrt(2)
# beyond the dead zone and fades for points several times farther off
REACH_PX = 3.0
# the distance of every pixel when the mask has no outline (all object or all background):
# far enough that the cost is flat, finite so that its gradient is 0, not NaN
FAR_PX = 1e6


def outline_distance(logits: torch.Tensor | np.ndarray) -> np.ndarray:
    """Signed distance from the mask's outline, pixels, positive inside the mask.

    A pixel is "object" when its centre is covered (logit > 0), so the outline is taken half a
    pixel beyond the last object pixel centre: an object pixel next to the background is at
    0.5, the background pixel next to it at -0.5.

    Args:
        logits: (H, W) mask logits.

    Returns:
        (H, W) float64 distances (Euclidean, to the nearest pixel centre of the other class,
        minus half a pixel); ``+-FAR_PX`` everywhere when the mask has no outline.
    """
    if isinstance(logits, torch.Tensor):
        logits = logits.detach().cpu().numpy()
    m = np.asarray(logits) > 0
    if not m.any() or m.all():  # no outline: every point equally far (a constant cost)
        return np.where(m, FAR_PX, -FAR_PX)
    d_in = scipy.ndimage.distance_transform_edt(m)
    d_out = scipy.ndimage.distance_transform_edt(~m)
    return np.where(m, d_in - 0.5, 0.5 - d_out)


def outline_cost(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The term's cost of outline points at distances ``x`` (pixels, positive inside) and its
    derivative: 0 in the dead zone, ``b^2 (1 - exp(-u^2 / b^2))`` beyond it."""
    u = np.maximum(x - INSIDE_PX, 0.0) + np.minimum(x + OUTSIDE_PX, 0.0)
    b2 = REACH_PX**2
    e = np.exp(-(u * u) / b2)
    return b2 * (1.0 - e), 2.0 * u * e


@dataclass(frozen=True)
class OutlineTerm(PerPointTerm):
    """Fixed data of the outline term of one refinement.

    Attributes:
        y: (n, 3) float64 outline points in the initial camera frame minus the refinement's
            centroid, mm (the parametrisation of ``RefineProblem.y``).
        field: (H, W) float64 :func:`outline_distance` of the crop's mask, pixels.
        weight: ``EstimatorConfig.refine_outline``: the term is ``weight`` times the sum of
            the costs divided by ``n_points``.
        n_points: the outline points found at the start, trusted or not (so an outline half
            hidden by an occluder weighs half).
        index: (n,) rows of the outline points in the arrays :func:`outline_term` was given.
    """

    y: np.ndarray
    field: np.ndarray
    weight: float
    n_points: int
    index: np.ndarray | None = None

    def sums(self, X: np.ndarray, K: np.ndarray) -> tuple[float, np.ndarray]:
        """Minus the sum of the costs at camera-frame positions ``X`` and its gradient.

        Args:
            X: (n, 3) float64 outline points in the camera frame, mm.
            K: (3, 3) crop intrinsics.

        Returns:
            f: ``-sum cost`` (<= 0; it is added to the log-likelihood like the silhouette
                term's log-probabilities).
            gX: (n, 3) float64 ``df / dX``.
        """
        iz = 1.0 / np.maximum(X[:, 2], 1e-6)
        ex = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) * iz
        ey = (K[1, 1] * iz) * X[:, 1]
        x, gx, gy = _bilinear(self.field, ex + K[0, 2], ey + K[1, 2])
        cost, dcost = outline_cost(x)
        dfx, dfy = -dcost * gx, -dcost * gy
        gX = np.empty_like(X)
        gX[:, 0] = dfx * (K[0, 0] * iz)
        gX[:, 1] = (dfx * K[0, 1] + dfy * K[1, 1]) * iz
        gX[:, 2] = -(dfx * ex + dfy * ey) * iz
        return -float(cost.sum()), gX


def outline_term(
    cam: torch.Tensor,
    centroid: torch.Tensor,
    K: np.ndarray,
    field: np.ndarray,
    weight: float,
    valid: torch.Tensor | None = None,
) -> OutlineTerm | None:
    """The outline term of a refinement, from the front-facing surface points at its start.

    The points' projections are rasterised (nearest pixel), closed by a 5 x 5 square and
    filled, so that gaps between sparse samples (a surface seen at a grazing angle) and holes
    are not taken for outline; the outline pixels are those of that region with a neighbour
    outside it, and each contributes the first point that projects onto it.

    Args:
        cam: (n, 3) front-facing surface points in the initial camera frame, mm (every one,
            occluded or not: their projection's outer boundary is the object's outline).
        centroid: (3,) the refinement's centroid (``RefineProblem.centroid``), mm.
        K: (3, 3) crop intrinsics.
        field: (H, W) :func:`outline_distance` of the crop's mask.
        weight: ``EstimatorConfig.refine_outline``.
        valid: optional (H, W) bool; outline points on pixels where it is False (outside the
            camera image) are left out: the mask says nothing there.

    Returns:
        The term, or None when no outline point lies in the crop.
    """
    c = cam.double().cpu().numpy()
    h, w = field.shape
    z = np.maximum(c[:, 2], 1e-6)
    qx = (K[0, 0] * c[:, 0] + K[0, 1] * c[:, 1]) / z + K[0, 2]
    qy = K[1, 1] * c[:, 1] / z + K[1, 2]
    # one pixel of margin round the crop, so that the crop's border is not an outline
    ix = np.clip(np.round(qx).astype(np.intp), -1, w) + 1
    iy = np.clip(np.round(qy).astype(np.intp), -1, h) + 1
    occ = np.zeros((h + 2, w + 2), dtype=bool)
    occ[iy, ix] = True
    square = np.ones((3, 3), dtype=bool)
    occ = scipy.ndimage.binary_fill_holes(
        scipy.ndimage.binary_closing(occ, np.ones((5, 5), dtype=bool))
    )
    edge = occ & ~scipy.ndimage.binary_erosion(occ, square, border_value=0)
    inside = (ix >= 1) & (ix <= w) & (iy >= 1) & (iy <= h)
    keep = edge[iy, ix] & inside
    if valid is not None:
        v = np.pad(np.asarray(valid.cpu().numpy(), dtype=bool), 1)
        keep &= v[iy, ix]
    sel = np.flatnonzero(keep)
    if sel.size == 0:
        return None
    # one point per outline pixel: the outline counts by its length, not by sample density
    _, first = np.unique(iy[sel] * (w + 2) + ix[sel], return_index=True)
    sel = sel[np.sort(first)]
    return OutlineTerm(
        y=c[sel] - centroid.double().cpu().numpy(),
        field=np.asarray(field, dtype=np.float64),
        weight=float(weight),
        n_points=int(sel.size),
        index=sel,
    )


__all__ = [
    "INSIDE_PX", "OUTSIDE_PX", "REACH_PX", "OutlineTerm", "outline_cost", "outline_distance",
    "outline_term",
]  # fmt: skip
