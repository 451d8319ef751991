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

A mask head is often a pixel or two too loose or too tight all round, and a term that trusts
the mask's outline to a pixel then drags the pose nearer or farther (with the mask 2 px off,
the sharp mug's recall fell from 0.99-1.00 to 0.53-0.56). So by default the cost is that of
the distances less the uniform offset that fits them best (``free_offset``,
:func:`best_offset`): what it keeps is the outline's shape. A depth error scales the projected
outline about its centre, which no uniform offset matches unless the outline is a circle; a
shift or a tilt is not an offset either. The offset absorbs the outline points' common bias
(the outermost samples inside the true outline), so the dead zone round it is narrower,
``FREE_DEAD_ZONE_PX`` either side. With it (fifth 2026-12-24 session, 80 crops per condition,
weights 3 in the polish and 0.3 in the exploration rounds) the thin plate rose from 0.85 to
0.95, the symmetric can from 0.90 to 0.99, and the 2 px mask errors kept 1.00
(docs/python_api.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.ndimage
import torch

from surfemb_core.pose.kernels import (
    _newton_in_bracket_py,
    best_offset_kernel,
    outline_sums_kernel,
)
from surfemb_core.pose.silhouette import PerPointTerm, _bilinear

# dead zone of the outline distance, pixels: an outline point up to this far inside the mask's
# outline ...
INSIDE_PX = 1.0
# ... or this far outside it costs nothing
OUTSIDE_PX = 0.5
# half-width of the dead zone round the fitted offset when the offset is free
# (``OutlineTerm.free_offset``), pixels: the offset absorbs the outline points' common bias (the
# outermost samples lie up to a sample spacing inside the true outline), so only their spread
# about it is left to ignore. Measured (fifth 2026-12-24 session, 80 crops each, against the
# asymmetric 1.0 / 0.5 above): the plate 74 -> 76, the can 78 -> 79, the plate's median MSPD
# 0.57 -> 0.39 px; 0 (no dead zone): the plate 76, the can 76
FREE_DEAD_ZONE_PX = 0.25
# scale of the Welsch cost beyond the dead zone, pixels: the pull peaks this far / sqrt(2)
# beyond the dead zone and fades for points several times farther off
REACH_PX = 3.0
# grid step of the free offset's search before Newton's method (best_offset), pixels: finds the
# basin (the cost's widest feature is the 3 px Welsch scale); measured against a 0.005 px grid
# on 300 random sets with outliers: 1 of 300 ends in a local minimum, with the 1.5 px dead zone
# (0 at 0.5 px, three times slower) and with the 0.5 px one
OFFSET_GRID_PX = 1.0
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


def outline_cost(
    x: np.ndarray, inside: float = INSIDE_PX, outside: float = OUTSIDE_PX
) -> tuple[np.ndarray, np.ndarray]:
    """The term's cost of outline points at distances ``x`` (pixels, positive inside) and its
    derivative: 0 in the dead zone ``[-outside, inside]``, ``b^2 (1 - exp(-u^2 / b^2))``
    beyond it."""
    u = np.maximum(x - inside, 0.0) + np.minimum(x + outside, 0.0)
    b2 = REACH_PX**2
    e = np.exp(-(u * u) / b2)
    return b2 * (1.0 - e), 2.0 * u * e


def best_offset(
    x: np.ndarray,
    step: float | None = None,
    use_kernel: bool = True,
    half_width: float = FREE_DEAD_ZONE_PX,
) -> float:
    """The mask offset ``delta`` (pixels) that minimises ``sum outline_cost(x - delta)`` with
    the dead zone ``[-half_width, half_width]``: the outline points' fit to a mask uniformly
    too loose (``delta > 0``) or too tight.

    Because the term's cost is this minimum, its gradient in the pose is that of the cost at
    the fixed minimiser (the envelope theorem): :meth:`OutlineTerm.sums` needs no derivative of
    ``delta``, but the minimiser must be exact, or BFGS's line search sees the cost jump.
    A grid of ``step`` pixels within ``2 REACH_PX`` of the median distance (the Welsch cost of
    points farther off is nearly flat), then Newton's method on the derivative, kept in the
    bracket round the best node by bisection, to machine precision.

    Args:
        x: (n,) outline distances, pixels, positive inside the mask.
        step: grid step, pixels (default ``OFFSET_GRID_PX``).
        use_kernel: run the compiled kernel (``kernels.best_offset_kernel``) where Numba is
            present; False: this NumPy code, its reference.
        half_width: the dead zone's half-width, pixels (``FREE_DEAD_ZONE_PX``).
    """
    if x.size == 0:
        return 0.0
    step = OFFSET_GRID_PX if step is None else step
    if use_kernel and best_offset_kernel is not None:
        return float(best_offset_kernel(
            np.ascontiguousarray(x, dtype=np.float64), half_width, half_width, REACH_PX, step
        ))  # fmt: skip
    med = float(np.median(x))
    lo, hi = med - 2.0 * REACH_PX, med + 2.0 * REACH_PX
    n = max(2, int(np.ceil((hi - lo) / step)) + 1)
    grid = np.linspace(lo, hi, n)
    i = int(np.argmin(
        outline_cost(x[:, None] - grid[None, :], half_width, half_width)[0].sum(axis=0)
    ))  # fmt: skip
    a, b, d = grid[max(i - 1, 0)], grid[min(i + 1, n - 1)], grid[i]
    b2 = REACH_PX**2
    for _ in range(60):
        r = x - d
        u = np.maximum(r - half_width, 0.0) + np.minimum(r + half_width, 0.0)
        e = np.exp(-(u * u) / b2)
        g1 = -float((2.0 * u * e).sum())  # d/d delta of the total cost
        g2 = float((2.0 * e * (1.0 - 2.0 * u * u / b2) * (u != 0)).sum())
        a, b, nd, done = _newton_in_bracket_py(d, g1, g2, a, b)
        if done:
            return float(nd)
        d = nd
    return float(d)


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
        free_offset: the cost is that of the distances less the uniform mask offset that
            minimises it (:func:`best_offset`; ``EstimatorConfig.refine_outline_free_offset``),
            instead of the distances themselves.
    """

    y: np.ndarray
    field: np.ndarray
    weight: float
    n_points: int
    index: np.ndarray | None = None
    free_offset: bool = True

    @property
    def dead_zone(self) -> tuple[float, float]:
        """(inside, outside) extent of the dead zone, pixels: ``INSIDE_PX`` / ``OUTSIDE_PX``
        from the mask's outline, or ``FREE_DEAD_ZONE_PX`` either side of the fitted offset."""
        if self.free_offset:
            return FREE_DEAD_ZONE_PX, FREE_DEAD_ZONE_PX
        return INSIDE_PX, OUTSIDE_PX

    def sums(
        self, X: np.ndarray, K: np.ndarray, use_kernel: bool = True
    ) -> tuple[float, np.ndarray]:
        """Minus the sum of the costs at camera-frame positions ``X`` and its gradient.

        Args:
            X: (n, 3) float64 outline points in the camera frame, mm.
            K: (3, 3) crop intrinsics.
            use_kernel: run the compiled kernel (``kernels.outline_sums_kernel``) where Numba
                is present; False: the NumPy code below, its reference.

        Returns:
            f: ``-sum cost`` (<= 0; it is added to the log-likelihood like the silhouette
                term's log-probabilities).
            gX: (n, 3) float64 ``df / dX``.
        """
        inside, outside = self.dead_zone
        if use_kernel and outline_sums_kernel is not None:
            gX = np.empty((len(X), 3))
            f = outline_sums_kernel(
                np.ascontiguousarray(X, dtype=np.float64), np.asarray(K, dtype=np.float64),
                self.field, bool(self.free_offset), inside, outside, REACH_PX, OFFSET_GRID_PX,
                gX,
            )  # fmt: skip
            return float(f), gX
        iz = 1.0 / np.maximum(X[:, 2], 1e-6)
        ex = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) * iz
        ey = (K[1, 1] * iz) * X[:, 1]
        x, gx, gy = _bilinear(self.field, ex + K[0, 2], ey + K[1, 2])
        if self.free_offset:
            x = x - best_offset(x, use_kernel=False, half_width=inside)
        cost, dcost = outline_cost(x, inside, outside)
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
    free_offset: bool = True,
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
        free_offset: ``OutlineTerm.free_offset``.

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
        free_offset=bool(free_offset),
    )


__all__ = [
    "FREE_DEAD_ZONE_PX", "INSIDE_PX", "OFFSET_GRID_PX", "OUTSIDE_PX", "REACH_PX", "OutlineTerm",
    "best_offset", "outline_cost", "outline_distance", "outline_term",
]  # fmt: skip
