"""Refinement: maximise the correspondence log-likelihood of the initially visible surface.

Objective (SPEC section 4): the mean over the surface points visible at the initial pose of
``log p(c | q(pi(c))) = q(pi(c)) . k_c - lse(pi(c))``, with the query image and the softmax
denominator image sampled bilinearly at the projections ``pi(c)`` (by default on nodes at every
half pixel, with the object's outline moved half a pixel out: :func:`half_pixel_field`). The
pose is parametrised as a rotation ``omega`` (axis-angle, scaled by the object radius so that
all six parameters are in mm) about the visible points' centroid and a translation offset. The
gradient is analytic (bilinear interpolation x pinhole projection x SO(3) left Jacobian), so
each BFGS step costs a few gathers. ``bfgs.minimize_bfgs`` drives it by default (a
backtracking line search and a step tolerance in pixels), ``scipy.optimize.minimize`` on
request (``EstimatorConfig.refine_optimizer``).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import warnings
from dataclasses import dataclass

import numpy as np
import scipy.optimize
import scipy.special
import torch

from surfemb_core.pose.bfgs import minimize_bfgs
from surfemb_core.pose.distributions import augment_keys, normalisers
from surfemb_core.pose.kernels import refine_sums, visible_points_kernel
from surfemb_core.pose.outline import OutlineTerm, outline_distance, outline_term
from surfemb_core.pose.scoring import zbuffer
from surfemb_core.pose.silhouette import (
    CONTOUR_MIN_LL_OVER_UNIFORM,
    SilhouetteTerm,
    contour_term,
)

logger = logging.getLogger(__name__)

#: the longest trial step of the refinement's BFGS (``optimizer="bfgs"``), in object diameters
#: (theta is in mm, a rotation counted at the radius): from a start 30 px off, a few steps;
#: and a pose cannot be thrown off the crop by one step from an inverse-Hessian estimate
#: gone huge along some direction (measured once in 400 crops of the can with an eroded mask:
#: 26 diameters, where every point read the crop's border and the objective was flat)
MAX_STEP_DIAMETERS = 0.25
#: how far one refinement may take the pose from its start (``optimizer="bfgs"``), in object
#: diameters: it is local, the hypotheses are the global search. Beyond the crop every
#: outline point reads the crop's border, the outline term's fitted offset absorbs that
#: uniform distance, and the objective falls as the pose walks away (measured once in 400
#: crops of the plate with an eroded mask: 6.7 diameters)
MAX_MOVE_DIAMETERS = 1.0

# BFGS's Wolfe line search sometimes gives up near the optimum, where the objective is flat to
# float precision; SciPy then warns and stops or takes its fallback step. The refinement keeps
# the start if the result is worse (``refine_pose``), so the warning says nothing a user can act
# on; it is silenced for this message from SciPy's optimiser only.
warnings.filterwarnings(
    "ignore", message="The line search algorithm did not converge", category=RuntimeWarning,
    module=r"scipy\.optimize\.",
)  # fmt: skip


def _so3_series(w: np.ndarray, a: float, b: float) -> np.ndarray:
    """``I + a [w]_x + b [w]_x^2`` (3, 3), in scalar arithmetic: these small matrices are
    built at every evaluation of the refinement objective, where NumPy's per-call overhead
    on 3 x 3 arrays (norm, skew, two products) cost about 20 us each."""
    x, y, z = float(w[0]), float(w[1]), float(w[2])
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    return np.array(
        [
            [1.0 - b * (yy + zz), b * xy - a * z, b * xz + a * y],
            [b * xy + a * z, 1.0 - b * (xx + zz), b * yz - a * x],
            [b * xz - a * y, b * yz + a * x, 1.0 - b * (xx + yy)],
        ]
    )


def rodrigues(w: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) -> rotation (3, 3): ``I + sin(t)/t W + (1 - cos(t))/t^2 W^2``."""
    th = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    if th < 1e-8:
        return _so3_series(w, 1.0, 0.5)
    return _so3_series(w, math.sin(th) / th, (1 - math.cos(th)) / th**2)


def left_jacobian(w: np.ndarray) -> np.ndarray:
    """SO(3) left Jacobian: d(exp(w) y)/dw = -[exp(w) y]_x J_l(w)."""
    th = math.sqrt(float(w[0]) ** 2 + float(w[1]) ** 2 + float(w[2]) ** 2)
    if th < 1e-6:
        return _so3_series(w, 0.5, 1.0 / 6.0)
    return _so3_series(w, (1 - math.cos(th)) / th**2, (th - math.sin(th)) / th**3)


@dataclass(frozen=True)
class RefineProblem:
    """Fixed data of one refinement (internal).

    Attributes:
        y: (n, 3) float64 visible points in the initial camera frame minus their centroid, mm.
        centroid: (3,) float64 centroid of the visible points, initial camera frame, mm.
        keys: (n, E + 1) float ``[k, 1]`` of the visible points.
        image: (h * w, 4, E + 1) float ``[q, -lse]`` of each node's 2 x 2 block (x, x+1,
            y, y+1 in the order 00, 10, 01, 11) on the node grid below.
        K: (3, 3) float64 intrinsics of the image's nodes: the crop's, or ``diag(2, 2, 1)``
            times them when the image has half-pixel nodes (:func:`half_pixel_field`).
        h, w: the image's node grid (the crop size, or ``2 H - 1`` by ``2 W - 1``).
        scale: rotation parameter scale (object radius, mm).
        outlier: robust objective: each point's likelihood is the mixture
            ``(1 - outlier) p(c | q) + outlier / n_keys`` (0: the plain mean log-likelihood).
            Points whose correspondence is worse than uniform (occluders, confident noise)
            then stop pulling the pose.
        n_keys: |S| of that uniform component.
        nodes_per_pixel: image nodes per crop pixel along each axis (2 with half-pixel nodes,
            :func:`half_pixel_field`): ``K`` divided by it is the crop's.
    """

    y: torch.Tensor
    centroid: torch.Tensor
    keys: torch.Tensor
    image: torch.Tensor
    K: np.ndarray
    h: int
    w: int
    scale: float
    outlier: float = 0.0
    n_keys: int = 1
    nodes_per_pixel: int = 1

    def __post_init__(self) -> None:
        # On the CPU the objective runs on NumPy views of the same memory (the compiled loop
        # below, else NumPy operations): its arrays are a few thousand elements, where torch's
        # per-operation overhead dominated (measured per evaluation, one thread: 2.1 against
        # 1.5 ms at 5,000 points, 1.0 against 0.6 ms at 1,500; compiled 0.51 and 0.19 ms).
        arrays = None
        if self.y.device.type == "cpu":
            arrays = (
                self.y.double().numpy(), self.centroid.double().numpy(),
                self.keys.contiguous().numpy(), self.image.contiguous().numpy(),
            )  # fmt: skip
        object.__setattr__(self, "_np", arrays)
        # the fused per-point loop (kernels.py) where Numba is installed
        kernel = refine_sums if arrays is not None else None
        object.__setattr__(self, "_kernel", kernel)

    def _forward_np(self, theta: np.ndarray):
        """:meth:`_forward` in NumPy (CPU): f (n,), a (n, 3), gX (n, 3) float64 arrays."""
        y, centroid, keys, image = self._np
        R = rodrigues(theta[:3] / self.scale)
        a = y @ R.T
        X = a + (centroid + theta[3:])
        K = self.K
        iz = 1.0 / np.maximum(X[:, 2], 1e-6)
        ex = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) * iz  # px - cx
        ey = (K[1, 1] * iz) * X[:, 1]  # py - cy
        px = ex + K[0, 2]
        py = ey + K[1, 2]
        pxc = np.clip(px, 0, self.w - 1 - 1e-6)
        pyc = np.clip(py, 0, self.h - 1 - 1e-6)
        x0 = np.floor(pxc)
        y0 = np.floor(pyc)
        ax = pxc - x0
        ay = pyc - y0
        i00 = (y0 * self.w + x0).astype(np.intp)
        blk = np.take(image, i00, axis=0)  # (n, 4, E + 1)
        v = np.einsum("nke,ne->nk", blk, keys).astype(np.float64)
        v00, v10, v01, v11 = v.T
        dx, dy = v10 - v00, v01 - v00
        dxy = v11 - v10 - dy
        f = v00 + ax * dx + ay * (dy + ax * dxy)
        dfx = (dx + ay * dxy) * (px == pxc)
        dfy = (dy + ax * dxy) * (py == pyc)
        gX = np.empty_like(a)
        gX[:, 0] = dfx * (K[0, 0] * iz)
        gX[:, 1] = (dfx * K[0, 1] + dfy * K[1, 1]) * iz
        gX[:, 2] = -(dfx * ex + dfy * ey) * iz
        return f, a, gX

    def _forward(self, theta: np.ndarray):
        """Per-point log-likelihood f (n,), rotated offsets a (n, 3), df/dX (n, 3)."""
        om = theta[:3] / self.scale
        dev = self.y.device
        R = torch.from_numpy(rodrigues(om)).to(dev)
        a = self.y @ R.T  # (n, 3) rotated offsets
        X = a + (self.centroid + torch.from_numpy(theta[3:]).to(dev))
        K = self.K
        Z = X[:, 2].clamp_min(1e-6)
        iz = Z.reciprocal()
        ex = (K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) * iz  # px - cx
        ey = (K[1, 1] * iz) * X[:, 1]  # py - cy
        px = ex + K[0, 2]
        py = ey + K[1, 2]
        pxc = px.clamp(0, self.w - 1 - 1e-6)
        pyc = py.clamp(0, self.h - 1 - 1e-6)
        x0 = pxc.floor()
        y0 = pyc.floor()
        ax = pxc - x0
        ay = pyc - y0
        i00 = (y0 * self.w + x0).long()
        blk = torch.index_select(self.image, 0, i00)  # (n, 4, E + 1)
        v = torch.bmm(blk, self.keys[:, :, None])[:, :, 0].double()  # (n, 4)
        v00, v10, v01, v11 = v.unbind(dim=1)
        dx, dy = v10 - v00, v01 - v00
        dxy = v11 - v10 - dy
        f = v00 + ax * dx + ay * (dy + ax * dxy)
        dfx = (dx + ay * dxy) * (px == pxc)
        dfy = (dy + ax * dxy) * (py == pyc)
        gX = torch.stack(
            [
                dfx * (K[0, 0] * iz),
                (dfx * K[0, 1] + dfy * K[1, 1]) * iz,
                -(dfx * ex + dfy * ey) * iz,
            ],
            dim=1,
        )
        return f, a, gX

    def objective(
        self, theta: np.ndarray, R: np.ndarray | None = None, Jt: np.ndarray | None = None
    ) -> tuple[float, np.ndarray]:
        """Negative mean log-likelihood and its gradient w.r.t. the 6 parameters.

        ``R`` = ``rodrigues(theta[:3] / scale)`` and ``Jt`` = ``left_jacobian(theta[:3] /
        scale).T / scale`` may be passed when the caller has them (the CPU path uses them)."""
        if self._np is not None:
            return self._objective_np(theta, R, Jt)
        f, a, gX = self._forward(theta)
        n = f.shape[0]
        if self.outlier > 0:
            lin = f + math.log1p(-self.outlier)
            lout = math.log(self.outlier / self.n_keys)
            wgt = torch.sigmoid(lin - lout)  # d f_robust / d f
            f = torch.logaddexp(lin, torch.full_like(lin, lout))
            gX = gX * wgt[:, None]
        g_t = gX.sum(dim=0).cpu().numpy()
        Mx = (a.T @ gX).cpu().numpy()  # sum_i a_i gX_i^T: its antisymmetric part is the
        g_w = np.array([Mx[1, 2] - Mx[2, 1], Mx[2, 0] - Mx[0, 2], Mx[0, 1] - Mx[1, 0]])
        g_w = left_jacobian(theta[:3] / self.scale).T @ g_w / self.scale  # sum of a_i x gX_i
        value = -float(f.sum()) / n
        grad = -np.concatenate([g_w, g_t]) / n
        return value, grad

    def _objective_np(
        self, theta: np.ndarray, R: np.ndarray | None = None, Jt: np.ndarray | None = None
    ) -> tuple[float, np.ndarray]:
        """:meth:`objective` on the CPU: the compiled kernel, else NumPy."""
        robust = self.outlier > 0
        lin_off = math.log1p(-self.outlier) if robust else 0.0
        lout = math.log(self.outlier / self.n_keys) if robust else 0.0
        if self._kernel is not None:
            y, centroid, keys, image = self._np
            if R is None:
                R = rodrigues(theta[:3] / self.scale)
            fsum, g_t, Mx = self._kernel(
                R, centroid + theta[3:], y, keys, image, np.asarray(self.K, np.float64),
                self.h, self.w, robust, lin_off, lout,
            )  # fmt: skip
            n = y.shape[0]
        else:
            f, a, gX = self._forward_np(theta)
            n = f.shape[0]
            if robust:
                lin = f + lin_off
                wgt = scipy.special.expit(lin - lout)  # d f_robust / d f
                f = np.logaddexp(lin, lout)
                gX = gX * wgt[:, None]
            fsum = float(f.sum())
            g_t = gX.sum(axis=0)
            Mx = a.T @ gX
        g_w = np.array([Mx[1, 2] - Mx[2, 1], Mx[2, 0] - Mx[0, 2], Mx[0, 1] - Mx[1, 0]])
        if Jt is None:
            Jt = left_jacobian(theta[:3] / self.scale).T / self.scale
        g_w = Jt @ g_w
        value = -float(fsum) / n
        grad = -np.concatenate([g_w, g_t]) / n
        return value, grad

    def fisher(self) -> np.ndarray:
        """Empirical Fisher (6, 6) of the per-point log-likelihoods at theta = 0.

        ``mean_i g_i g_i^T`` of the per-point gradients: a cheap curvature estimate that puts
        rotation and translation on a common footing; its inverse seeds BFGS.
        """
        _, a, gX = self._forward(np.zeros(6))
        g_w = torch.linalg.cross(a, gX) / self.scale  # left Jacobian is I at theta = 0
        G = torch.cat([g_w, gX], dim=1).cpu().numpy()
        return G.T @ G / G.shape[0]

    def pose(
        self, theta: np.ndarray, R0: np.ndarray, t0: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Pose (R, t) of parameters ``theta`` given the initial pose (R0, t0)."""
        Rm = rodrigues(theta[:3] / self.scale)
        c = self.centroid.cpu().numpy()
        R = Rm @ R0
        t = Rm @ (t0 - c) + c + theta[3:]
        return R, t


def visible_points(
    R: np.ndarray,
    t: np.ndarray,
    points: torch.Tensor,
    normals: torch.Tensor,
    K: np.ndarray,
    h: int,
    w: int,
    tol: float,
    valid: torch.Tensor | None = None,
) -> torch.Tensor:
    """Indices of the surface samples visible at a pose (point z-buffer at crop resolution).

    A sample is visible when it faces the camera, projects into the image (onto a pixel
    where ``valid`` (H, W) bool is True, when given) and lies within ``tol`` mm of the
    nearest front-facing sample in its 3 x 3 pixel neighbourhood.

    Returns:
        (n_vis,) long indices into ``points``.
    """
    dev = points.device
    if visible_points_kernel is not None and dev.type == "cpu":  # one fused loop (kernels.py)
        out = np.empty(points.shape[0], dtype=np.bool_)
        vmask = (
            np.ones(h * w, dtype=np.bool_) if valid is None
            else valid.reshape(-1).cpu().numpy().astype(np.bool_)
        )  # fmt: skip
        visible_points_kernel(
            np.asarray(R, np.float64), np.asarray(t, np.float64),
            points.float().contiguous().numpy(), normals.float().contiguous().numpy(),
            np.asarray(K, np.float64), h, w, float(tol), vmask, out,
        )  # fmt: skip
        return torch.from_numpy(np.flatnonzero(out))
    Rt = torch.from_numpy(R).to(dev, points.dtype)
    tt = torch.from_numpy(t).to(dev, points.dtype)
    cam = points @ Rt.T + tt
    facing = ((normals @ Rt.T) * cam).sum(dim=1) < 0
    sel = facing.nonzero()[:, 0]
    if sel.numel() == 0:
        return sel
    Kt = torch.from_numpy(K).to(dev)
    _, depth = zbuffer(Rt[None], tt[None], points[sel], Kt, h, w)
    zimg = depth.view(1, 1, h, w)
    zmin = -torch.nn.functional.max_pool2d(-zimg, 3, 1, 1).view(-1)
    c = cam[sel]
    z = c[:, 2].clamp_min(1e-6)
    px = torch.round((K[0, 0] * c[:, 0] + K[0, 1] * c[:, 1]) / z + K[0, 2])
    py = torch.round(K[1, 1] * c[:, 1] / z + K[1, 2])
    inside = (c[:, 2] > 1e-6) & (px >= 0) & (px <= w - 1) & (py >= 0) & (py <= h - 1)
    flat = (py.clamp(0, h - 1) * w + px.clamp(0, w - 1)).long()
    vis = inside & (c[:, 2] <= zmin[flat] + tol)
    if valid is not None:
        vis &= valid.reshape(-1)[flat]
    return sel[vis]


def denominator_image(
    queries: torch.Tensor,
    keys: torch.Tensor,
    box: tuple[int, int, int, int],
    n_keys: int,
    stride: int,
    chunk_pixels: int,
    chunk_keys: int,
) -> torch.Tensor:
    """Softmax denominators per full-resolution pixel, estimated from an even key subset.

    Computed on every ``stride``-th pixel of ``box`` (full-resolution queries there) and
    interpolated bilinearly in between.

    Args:
        queries: (H, W, E) queries.
        keys: (M, E) all keys.
        box: (x0, y0, x1, y1) inclusive pixel box where they are computed; elsewhere the
            box's maximum (a finite penalty) is used.
        n_keys: keys in the subset (every ``M / n_keys``-th key, scaled by ``M / n_keys``).
        stride: pixel stride of the evaluation grid.

    Returns:
        (H, W) float ``lse`` estimates.
    """
    h, w, e = queries.shape
    m = keys.shape[0]
    if n_keys < m:
        sub = torch.linspace(0, m - 1, n_keys, device=keys.device).round().long()
        ks = keys[sub]
        corr = math.log(m / n_keys)
    else:
        ks, corr = keys, 0.0
    x0, y0, x1, y1 = box
    nx = -(-(x1 - x0) // stride) + 1
    ny = -(-(y1 - y0) // stride) + 1
    xs = (x0 + stride * torch.arange(nx, device=queries.device)).clamp_max(w - 1)
    ys = (y0 + stride * torch.arange(ny, device=queries.device)).clamp_max(h - 1)
    q = queries[ys][:, xs].reshape(-1, e)
    lse, _ = normalisers(q, augment_keys(ks), None, chunk_pixels, chunk_keys)
    lse = (lse + corr).view(1, 1, ny, nx)
    if stride > 1:
        full = torch.nn.functional.interpolate(
            lse, size=((ny - 1) * stride + 1, (nx - 1) * stride + 1), mode="bilinear",
            align_corners=True,
        )[0, 0]  # fmt: skip
    else:
        full = lse[0, 0]
    out = torch.full((h, w), float(lse.max()), dtype=queries.dtype, device=queries.device)
    hh = min(full.shape[0], h - y0)
    ww = min(full.shape[1], w - x0)
    out[y0 : y0 + hh, x0 : x0 + ww] = full[:hh, :ww]
    return out


def projection_box(
    px: torch.Tensor, py: torch.Tensor, h: int, w: int
) -> tuple[int, int, int, int]:
    """The crop region the refinement objective can reach: the projections' bounding box plus
    a margin of 10 % of the crop side (at least 4 px), clipped to the crop.

    Args:
        px, py: (N,) projected x and y of the visible surface points, crop pixels.
        h, w: crop height and width, pixels.

    Returns:
        (x0, y0, x1, y1) inclusive pixel bounds.
    """
    margin = max(4, int(0.1 * max(h, w)))
    return (
        int(max(0, math.floor(float(px.min())) - margin)),
        int(max(0, math.floor(float(py.min())) - margin)),
        int(min(w - 1, math.ceil(float(px.max())) + margin)),
        int(min(h - 1, math.ceil(float(py.max())) + margin)),
    )


def refinement_image(
    queries: torch.Tensor,
    keys: torch.Tensor,
    box: tuple[int, int, int, int],
    n_norm_keys: int,
    norm_stride: int,
    chunk_pixels: int,
    chunk_keys: int,
    outline_mask: torch.Tensor | None = None,
) -> torch.Tensor:
    """The per-pixel data of the refinement objective: ``[q, -lse]`` of each 2 x 2 block.

    Computed once per crop and shared by every refinement of that crop.

    Args:
        queries: (H, W, E) full-resolution queries.
        keys: (M, E) all keys.
        box: (x0, y0, x1, y1) inclusive pixel box where the denominators are computed
            (see :func:`denominator_image`).
        n_norm_keys, norm_stride, chunk_pixels, chunk_keys: see ``EstimatorConfig``.
        outline_mask: optional (H, W) bool object mask (mask probability >= 0.5): the image
            then has nodes at every half pixel, with the object's outline half a pixel out
            (:func:`half_pixel_field`, ``EstimatorConfig.refine_half_pixel_outline``).

    Returns:
        (N, 4, E + 1) float, blocks in the order 00, 10, 01, 11 (x, x+1, y, y+1): N = H * W
        nodes at the pixel centres, or (2H - 1) * (2W - 1) at every half pixel with
        ``outline_mask`` (:func:`image_scale` tells which).
    """
    lse = denominator_image(queries, keys, box, n_norm_keys, norm_stride, chunk_pixels, chunk_keys)
    img = torch.cat([queries, -lse[..., None]], dim=-1)  # (H, W, E + 1)
    if outline_mask is not None:
        img = half_pixel_field(img, outline_mask)
    return _blocks(img)


def _blocks(img: torch.Tensor) -> torch.Tensor:
    """(h, w, C) node values -> (h * w, 4, C) the 2 x 2 block of each node (00, 10, 01, 11),
    the last row and column replicated. Filled in place (measured 20 against 27-30 ms for a
    447 x 447 grid with a pad and a stack)."""
    h, w, c = img.shape
    out = img.new_empty((h, w, 4, c))
    out[:, :, 0] = img
    out[:, :-1, 1] = img[:, 1:]
    out[:, -1, 1] = img[:, -1]
    out[:-1, :, 2] = img[1:]
    out[-1, :, 2] = img[-1]
    out[:-1, :-1, 3] = img[1:, 1:]
    out[-1, :-1, 3] = img[-1, 1:]
    out[:-1, -1, 3] = img[1:, -1]
    out[-1, -1, 3] = img[-1, -1]
    return out.reshape(h * w, 4, c)


def half_pixel_field(field: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """The refinement field on nodes at every half pixel, its outline half a pixel out.

    Every node between pixel centres is the bilinear mean of its two or four pixels, except
    where those pixels are both object and background (``mask``): there it is the mean of the
    object pixels alone. Why: a pixel is "object" when its centre is covered, so the object's
    true outline lies anywhere in the pixel beyond the last object pixel, half a pixel out on
    average. With nodes at pixel centres only, a surface point there reads a mix with the
    background query and is pulled inwards, and the refined pose comes out too far (measured
    from the true pose: +0.024 d for a 150 px mug, +0.069 d at 36 px). With this field the
    background begins at the mean position of the outline: +0.003 d and +0.011 d. The field is
    otherwise the same bilinear function, so interior points see no change.

    Args:
        field: (H, W, C) per-pixel values (``[q, -lse]``).
        mask: (H, W) bool object mask.

    Returns:
        (2H - 1, 2W - 1, C): node (2i, 2j) is pixel (i, j); intrinsics map onto it by
        ``diag(2, 2, 1) @ K``.
    """
    h, w, _ = field.shape
    m = mask.to(device=field.device, dtype=field.dtype)

    def nodes(a: torch.Tensor) -> torch.Tensor:  # (h, w, ...) -> (2h - 1, 2w - 1, ...)
        out = a.new_zeros((2 * h - 1, 2 * w - 1) + tuple(a.shape[2:]))
        out[0::2, 0::2] = a
        out[1::2, 0::2] = 0.5 * (a[:-1] + a[1:])
        out[0::2, 1::2] = 0.5 * (a[:, :-1] + a[:, 1:])
        out[1::2, 1::2] = 0.25 * (a[:-1, :-1] + a[1:, :-1] + a[:-1, 1:] + a[1:, 1:])
        return out

    out = nodes(field)
    share = nodes(m)  # the object pixels' share of each node
    mixed = (share > 0) & (share < 1)
    if bool(mixed.any()):
        obj = nodes(field * m[..., None])
        out[mixed] = obj[mixed] / share[mixed][:, None]
    return out


def image_scale(image: torch.Tensor, h: int, w: int) -> int:
    """Nodes per pixel of a :func:`refinement_image` of an (h, w) crop: 1 or 2."""
    n = int(image.shape[0])
    if n == h * w:
        return 1
    if n == (2 * h - 1) * (2 * w - 1):
        return 2
    raise ValueError(f"refinement image of {n} nodes does not fit a {h} x {w} crop")


def _frontal(
    vis: torch.Tensor,
    R: np.ndarray,
    t: np.ndarray,
    points: torch.Tensor,
    normals: torch.Tensor,
    min_cos: float,
) -> torch.Tensor:
    """The visible points seen at least ``min_cos`` head-on (cosine of the angle between the
    normal and the line of sight), or all of them when fewer than a quarter would remain.

    Why: a point near the silhouette projects onto an edge pixel, whose bilinear
    neighbourhood mixes in background queries. Its likelihood is then low at the true pose
    and rises when the projection shrinks inwards, so grazing points bias the optimum
    towards a smaller, farther pose (on noise-free oracle crops of the mug: depth +0.8 to
    3.4 % of the diameter with every visible point, 0.4 to 1.5 % without those below 0.15).

    Args:
        vis: (n,) long indices of visible points.
        R, t: pose, (3, 3) and (3,) mm.
        points, normals: (M, 3) surface samples and unit normals, object frame.
        min_cos: threshold in (0, 1).

    Returns:
        (n',) long indices, a subset of ``vis`` in its order.
    """
    Rt = torch.from_numpy(np.asarray(R)).to(points.device, torch.float64)
    tt = torch.from_numpy(np.asarray(t)).to(points.device, torch.float64)
    cam = points[vis].double() @ Rt.T + tt
    nrm = normals[vis].double() @ Rt.T
    cos = -(cam * nrm).sum(dim=1) / cam.norm(dim=1).clamp_min(1e-9)
    keep = cos >= min_cos
    if 4 * int(keep.sum()) < vis.numel() or int(keep.sum()) < 3:
        return vis
    return vis[keep]


def _trusted(term: SilhouetteTerm | OutlineTerm, prob: RefineProblem, keys: torch.Tensor):
    """``term`` over the contour points whose correspondence log-likelihood at the initial
    pose is above ``log(1 / |S|) + CONTOUR_MIN_LL_OVER_UNIFORM`` (None if none is).

    Args:
        term: the silhouette term; ``term.index`` are rows of ``keys``.
        prob: the refinement's problem (its image, intrinsics and centroid).
        keys: (n, E) keys of the rows ``contour_term`` was given.
    """
    kc = keys[torch.from_numpy(term.index).to(keys.device)]
    sub = dataclasses.replace(
        prob, y=torch.from_numpy(term.y).to(prob.y),
        keys=torch.cat([kc, kc.new_ones(len(kc), 1)], dim=1),
    )  # fmt: skip
    f = sub._forward(np.zeros(6))[0].cpu().numpy()
    return term.subset(f > -math.log(prob.n_keys) + CONTOUR_MIN_LL_OVER_UNIFORM)


def _with_silhouette(
    prob: RefineProblem,
    terms: SilhouetteTerm | OutlineTerm | list,
    K: np.ndarray | None = None,
):
    """``prob.objective`` (negative mean log-likelihood) minus one or more mask terms (the
    silhouette term, the outline term), with its gradient, in the same six parameters. ``K``:
    the crop intrinsics of the terms' masks (default ``prob.K``; they differ when the
    refinement image has half-pixel nodes)."""
    centroid = prob.centroid.double().cpu().numpy()
    K = prob.K if K is None else np.asarray(K, dtype=np.float64)
    terms = terms if isinstance(terms, (list, tuple)) else [terms]

    def objective(theta: np.ndarray) -> tuple[float, np.ndarray]:
        R = rodrigues(theta[:3] / prob.scale)
        J = left_jacobian(theta[:3] / prob.scale).T / prob.scale
        value, grad = prob.objective(theta, R, J)
        for term in terms:
            a = term.y @ R.T
            f, gX = term.sums(a + (centroid + theta[3:]), K)
            Mx = a.T @ gX
            g_w = J @ np.array([Mx[1, 2] - Mx[2, 1], Mx[2, 0] - Mx[0, 2], Mx[0, 1] - Mx[1, 0]])
            c = term.weight / term.n_points
            value = value - c * f
            grad = grad - c * np.concatenate([g_w, gX.sum(axis=0)])
        return value, grad

    return objective


def refine_pose(
    R0: np.ndarray,
    t0: np.ndarray,
    queries: torch.Tensor,
    points: torch.Tensor,
    normals: torch.Tensor,
    keys: torch.Tensor,
    K: np.ndarray,
    diameter: float,
    max_iter: int,
    n_norm_keys: int,
    norm_stride: int,
    max_points: int,
    gtol: float,
    chunk_pixels: int,
    chunk_keys: int,
    method: str = "BFGS",
    precondition: bool = False,
    image: torch.Tensor | None = None,
    valid: torch.Tensor | None = None,
    hess_inv0: np.ndarray | None = None,
    info: dict | None = None,
    outlier: float = 0.0,
    min_cos: float = 0.0,
    mask_logits: torch.Tensor | None = None,
    silhouette: float = 0.0,
    half_pixel_outline: bool = False,
    image_box: tuple[int, int, int, int] | None = None,
    outline: float = 0.0,
    outline_field: np.ndarray | None = None,
    outline_free_offset: bool = True,
    optimizer: str = "bfgs",
    xtol_px: float = 0.01,
) -> tuple[np.ndarray, np.ndarray, float, float] | None:
    """Refine a pose by BFGS on the visible surface's correspondence log-likelihood.

    Args:
        R0, t0: initial pose (3, 3), (3,) mm, float64.
        queries: (H, W, E) full-resolution queries.
        points, normals, keys: (M, 3), (M, 3), (M, E) surface samples.
        K: (3, 3) crop intrinsics.
        diameter: object diameter, mm.
        max_iter, n_norm_keys, norm_stride, max_points, gtol, chunk_pixels, chunk_keys: see
            ``EstimatorConfig`` (``refine_*``, ``chunk_*``).
        method: SciPy method when ``optimizer`` is ``"scipy"`` (BFGS measured faster than
            L-BFGS-B here).
        precondition: seed BFGS's inverse Hessian with the inverse empirical Fisher (measured:
            no fewer iterations on oracle crops, so off by default).
        image: optional precomputed :func:`refinement_image` (shared by the refinements of a
            crop; nodes at pixel centres or at half pixels); by default it is computed around
            the visible points' projections.
        image_box: (x0, y0, x1, y1) inclusive crop pixels that ``image`` covers, when it was
            computed for that window of the crop only (``queries[y0:y1+1, x0:x1+1]``); None:
            the whole crop (also when ``image`` is None). Points projecting outside the
            window read its border.
        valid: optional (H, W) bool; points projecting where it is False are left out.
        hess_inv0: optional (6, 6) initial inverse Hessian for BFGS (for example the final
            one of a previous refinement of the same crop from nearby: the objective is a
            mean, so its curvature does not depend on the number of points).
        info: optional dict, filled with ``hess_inv`` (6, 6), ``nit`` and ``n_points``.
        outlier: weight of the uniform outlier component of the robust objective
            (:class:`RefineProblem`; 0 = the authors' objective). The returned
            log-likelihoods are those of the objective used.
        min_cos: leave out visible points seen more obliquely than this (cosine between the
            normal and the line of sight; ``EstimatorConfig.refine_min_cos``), unless fewer
            than a quarter of the visible points would remain.
        mask_logits: optional (H, W) mask logits of the crop, for the silhouette term.
        silhouette: weight of the silhouette term (``surfemb_core.pose.silhouette``;
            ``EstimatorConfig.refine_silhouette``); 0 or no ``mask_logits``: none. BFGS
            maximises the correspondence log-likelihood plus this term; the returned
            log-likelihoods are the correspondence part alone.
        half_pixel_outline: when ``image`` is None, compute it with half-pixel nodes and the
            outline of ``mask_logits > 0`` (``EstimatorConfig.refine_half_pixel_outline``).
        outline: weight of the outline term (``surfemb_core.pose.outline``;
            ``EstimatorConfig.refine_outline``); 0 or no ``mask_logits``: none. Like the
            silhouette term it is added to what BFGS maximises, and the returned
            log-likelihoods are the correspondence part alone.
        outline_field: optional precomputed ``outline.outline_distance(mask_logits)`` (H, W)
            (shared by the refinements of a crop).
        outline_free_offset: the outline term fits a uniform mask offset
            (``EstimatorConfig.refine_outline_free_offset``).
        optimizer: ``"bfgs"``: :func:`surfemb_core.pose.bfgs.minimize_bfgs`, stopped once
            three steps in a row move the centroid by less than ``xtol_px`` pixels (a
            rotation step is counted at the scale radius, ``diameter / 2``); ``"scipy"``:
            ``scipy.optimize.minimize(method=method)`` to ``gtol`` (the authors').
            ``EstimatorConfig.refine_optimizer``.
        xtol_px: see ``optimizer`` (``EstimatorConfig.refine_xtol_px``).

    The visible surface is selected at ``(R0, t0)``; calling this again from the result
    re-selects it (``EstimatorConfig.refine_explore_rounds``).

    Returns:
        (R, t, ll_before, ll_after) with the mean log-likelihoods in nats, or None when no
        surface point is visible at the initial pose.
    """
    h, w, _ = queries.shape
    vis = visible_points(R0, t0, points, normals, K, h, w, 0.05 * diameter, valid)
    if vis.numel() < 3:
        return None
    if min_cos > 0:
        vis = _frontal(vis, R0, t0, points, normals, min_cos)
    vis_all = vis
    if vis.numel() > max_points:
        vis = vis[torch.linspace(0, vis.numel() - 1, max_points, device=vis.device).long()]
    p = points[vis].double()
    cam = p @ torch.from_numpy(R0).to(p.device).T + torch.from_numpy(t0).to(p.device)
    z = cam[:, 2].clamp_min(1e-6)
    px = (K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / z + K[0, 2]
    py = K[1, 1] * cam[:, 1] / z + K[1, 2]
    # points in raster order of their initial pixels: the per-evaluation gathers from the
    # refinement image then walk it nearly sequentially (measured ~2x faster than sample order)
    order = torch.argsort(py.round() * w + px.round(), stable=True)
    vis, p, cam, px, py = vis[order], p[order], cam[order], px[order], py[order]
    if image is None:
        box = projection_box(px, py, h, w)
        outline_mask = None
        if half_pixel_outline and mask_logits is not None:
            outline_mask = mask_logits.to(queries.device) > 0
        image = refinement_image(
            queries, keys, box, n_norm_keys, norm_stride, chunk_pixels, chunk_keys, outline_mask
        )
        image_box = None  # computed here: the whole crop
    bx0, by0, bx1, by1 = (0, 0, w - 1, h - 1) if image_box is None else image_box
    hb, wb = by1 - by0 + 1, bx1 - bx0 + 1  # the image's window, crop pixels
    sc = image_scale(image, hb, wb)  # the image's nodes per pixel
    Kb = np.array(K, dtype=np.float64)
    Kb[0, 2] -= bx0
    Kb[1, 2] -= by0
    centroid = cam.mean(dim=0)
    kv = keys[vis]
    prob = RefineProblem(
        y=cam - centroid,
        centroid=centroid,
        keys=torch.cat([kv, kv.new_ones(kv.shape[0], 1)], dim=1),
        image=image,
        K=np.diag([float(sc), float(sc), 1.0]) @ Kb,
        h=sc * (hb - 1) + 1,
        w=sc * (wb - 1) + 1,
        scale=0.5 * diameter,
        outlier=float(outlier),
        n_keys=int(keys.shape[0]),
        nodes_per_pixel=sc,
    )
    term = None
    if silhouette > 0 and mask_logits is not None:
        R0t = torch.from_numpy(np.asarray(R0)).to(points.device, torch.float64)
        t0t = torch.from_numpy(np.asarray(t0)).to(points.device, torch.float64)
        term = contour_term(
            points[vis_all].double() @ R0t.T + t0t, normals[vis_all].double() @ R0t.T,
            centroid, K, mask_logits, silhouette, len(vis_all), valid,
        )  # fmt: skip
        if term is not None:
            term = _trusted(term, prob, keys[vis_all])
    terms = [] if term is None else [term]
    if outline > 0 and mask_logits is not None:
        if outline_field is None:
            outline_field = outline_distance(mask_logits)
        R0t = torch.from_numpy(np.asarray(R0)).to(points.device, points.dtype)
        t0t = torch.from_numpy(np.asarray(t0)).to(points.device, points.dtype)
        cam_all = points @ R0t.T + t0t
        front = (((normals @ R0t.T) * cam_all).sum(dim=1) < 0).nonzero()[:, 0]
        oterm = outline_term(
            cam_all[front], centroid, K, outline_field, outline, valid, outline_free_offset
        )
        if oterm is not None:
            oterm = _trusted(oterm, prob, keys[front])
        if oterm is not None:
            terms.append(oterm)
    objective = prob.objective if not terms else _with_silhouette(prob, terms, K)
    theta0 = np.zeros(6)
    f0, _ = prob.objective(theta0)
    g0 = f0 if not terms else objective(theta0)[0]
    options: dict = {"maxiter": max_iter, "gtol": gtol}
    bfgs_like = optimizer == "bfgs" or method == "BFGS"
    if hess_inv0 is not None and bfgs_like:
        Hi = np.asarray(hess_inv0, dtype=np.float64)
        if Hi.shape == (6, 6) and np.all(np.isfinite(Hi)):
            Hi = 0.5 * (Hi + Hi.T)
            if np.linalg.eigvalsh(Hi).min() > 0:
                options["hess_inv0"] = Hi
    elif precondition and bfgs_like:
        F = prob.fisher()
        F = 0.5 * (F + F.T) + 1e-3 * max(float(np.trace(F)) / 6.0, 1e-12) * np.eye(6)
        if np.all(np.isfinite(F)):
            Hi = np.linalg.inv(F)
            Hi = 0.5 * (Hi + Hi.T)
            if np.linalg.eigvalsh(Hi).min() > 0:
                options["hess_inv0"] = Hi
    if optimizer == "bfgs":
        # theta is in mm (rotations scaled by the radius): one mm at the centroid's depth is
        # fx / z pixels; the first steepest-descent step (no curvature estimate yet) is 1 px;
        # no step moves the pose by more than a quarter of the diameter
        px_per_mm = float(K[0, 0]) / max(float(centroid[2]), 1e-6)
        res = minimize_bfgs(
            objective, theta0, max_iter, gtol, xtol_px / px_per_mm, options.get("hess_inv0"),
            first_step=1.0 / px_per_mm, max_step=MAX_STEP_DIAMETERS * diameter,
            max_dist=MAX_MOVE_DIAMETERS * diameter,
        )  # fmt: skip
    elif optimizer == "scipy":
        res = scipy.optimize.minimize(
            objective, theta0, jac=True, method=method, options=options
        )  # fmt: skip
    else:
        raise ValueError(f"refine_pose: optimizer={optimizer!r}, expected 'bfgs' or 'scipy'")
    better = np.isfinite(res.fun) and res.fun <= g0
    theta = res.x if better else theta0
    R, t = prob.pose(theta, R0, t0)
    if not terms:
        f1 = float(res.fun) if better else f0
    else:  # the correspondence part alone
        f1 = prob.objective(theta)[0] if better else f0
    logger.debug("refine: %d points, %d iterations, %d evaluations", len(vis), res.nit, res.nfev)
    if info is not None:
        info.update(hess_inv=getattr(res, "hess_inv", None), nit=int(res.nit), n_points=len(vis))
    return R, t, -f0, -f1
