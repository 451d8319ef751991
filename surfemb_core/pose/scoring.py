"""Hypothesis scoring ``s = s_M / log 2 + s_C / log |S|`` with a point z-buffer (SPEC section 4).

Each hypothesis is "rendered" by projecting a random subset of the surface samples and keeping,
per pixel, the point nearest to the camera (one ``scatter_reduce`` ``amin`` on packed
(depth bits, point index) int64 keys, so the arg-min comes for free). ``s_C`` gathers the dot
products it needs instead of indexing a pixel x point table.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from surfemb_core.pose.kernels import corr_scores_kernel, zbuffer_indices_kernel

_EMPTY = torch.iinfo(torch.int64).max


def _project_to_bordered_buffer(
    R: torch.Tensor, t: torch.Tensor, points: torch.Tensor, K: torch.Tensor, h: int, w: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat index of each projected point in an (h + 2, w + 2) buffer, and its camera z.

    The buffer has a one-pixel border that collects every point outside the image; non-finite
    projections (z = 0, a NaN pose) go to the border too (index 0), which callers discard.

    Returns:
        flat: (B, n) long indices into the bordered buffer; z: (B, n) camera depth, mm.
    """
    n = points.shape[0]
    dt = points.dtype
    P = K.to(dt) @ torch.cat([R.to(dt), t.to(dt)[:, :, None]], dim=2)  # (B, 3, 4)
    ph = torch.cat([points, points.new_ones(n, 1)], dim=1)
    uvw = torch.matmul(P, ph.T)  # (B, 3, n) homogeneous pixels
    z = uvw[:, 2]
    inv = 1.0 / z
    x = (uvw[:, 0] * inv).add_(1.5).floor_().nan_to_num_(0.0, 0.0, 0.0).clamp_(0, w + 1)
    y = (uvw[:, 1] * inv).add_(1.5).floor_().nan_to_num_(0.0, 0.0, 0.0).clamp_(0, h + 1)
    return y.mul_(w + 2).add_(x).long(), z


def zbuffer(
    R: torch.Tensor, t: torch.Tensor, points: torch.Tensor, K: torch.Tensor, h: int, w: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Nearest projected point per pixel, for a batch of poses.

    Points project to the pixel whose centre is nearest (OpenCV convention); points behind
    the camera are ignored. Ties in depth go to the lower point index.

    Args:
        R: (B, 3, 3) rotations object -> camera.
        t: (B, 3) translations, mm.
        points: (n, 3) object points, mm (float32 recommended).
        K: (3, 3) intrinsics of the (h, w) image.
        h, w: image size, pixels.

    Returns:
        idx: (B, h * w) long index of the nearest point, -1 where no point landed.
        depth: (B, h * w) float camera z of that point, mm (inf where empty).
    """
    b = R.shape[0]
    n = points.shape[0]
    dev = points.device
    flat, z = _project_to_bordered_buffer(R, t, points, K, h, w)
    w2, hw2 = w + 2, (h + 2) * (w + 2)
    flat += (torch.arange(b, device=dev) * hw2)[:, None]
    zbits = z.float().contiguous().view(torch.int32)  # positive floats sort as ints
    zbits = torch.where(z > 0, zbits, torch.iinfo(torch.int32).max)
    key = (zbits.long() << 32).add_(torch.arange(n, device=dev))
    buf = torch.full((b * hw2,), _EMPTY, dtype=torch.int64, device=dev)
    buf.scatter_reduce_(0, flat.view(-1), key.view(-1), reduce="amin", include_self=True)
    buf = buf.view(b, h + 2, w2)[:, 1:-1, 1:-1].reshape(b, h * w)
    empty = buf >= (torch.iinfo(torch.int32).max << 32)
    idx = torch.where(empty, -1, buf & 0xFFFFFFFF)
    depth = torch.where(
        empty,
        math.inf,
        (buf >> 32).int().view(torch.float32).float(),
    )
    return idx, depth


# hypotheses per z-buffer pass: the (B, 4, n) products of 25 poses x ~12,000 points stay in
# cache (measured 147 against 172 ms per 1,000 hypotheses with 100 at a time, one thread)
ZBUFFER_CHUNK = 25
_EMPTY32 = torch.iinfo(torch.int32).max
_EMPTY_DEPTH = 32767 << 16  # packed keys at or above this: no point landed


@dataclass(frozen=True)
class ZPoints:
    """Object points prepared for repeated z-buffering (:func:`zbuffer_keys`).

    Attributes:
        homog: (n, 4) points with a 1 appended, mm.
        centre: (3,) their mean, the centre of a sphere that contains them, mm.
        radius: radius of that sphere, mm.
    """

    homog: torch.Tensor
    centre: torch.Tensor
    radius: float

    @classmethod
    def of(cls, points: torch.Tensor) -> ZPoints:
        """From (n, 3) points (float32 recommended)."""
        centre = points.mean(dim=0)
        radius = float((points - centre).norm(dim=1).max()) + 1e-6
        homog = torch.cat([points, points.new_ones(points.shape[0], 1)], dim=1)
        return cls(homog, centre, radius)


def _zbuffer_rows(
    R: torch.Tensor, t: torch.Tensor, zp: ZPoints, K: torch.Tensor, w: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projection rows (B, 4, 4) of :func:`zbuffer_keys` and each pose's nearest depth (B,).

    Rows: ``u + 1.5 z``, ``v + 1.5 z`` (bordered buffer, floor of the nearest centre), ``z``,
    and the depth quantised over the points' bounding sphere, ``(z - lo) * 32766 / d``.
    """
    dt = zp.homog.dtype
    R, t = R.to(dt), t.to(dt)
    lo = R[:, 2] @ zp.centre + t[:, 2] - zp.radius  # (B,) nearest possible depth per pose
    q = 32766.0 / (2 * zp.radius)
    Rt = torch.cat([R, t[:, :, None]], dim=2)  # (B, 3, 4)
    P = K.to(dt) @ Rt
    P = torch.cat([P[:, :2] + 1.5 * P[:, 2:3], P[:, 2:3], q * Rt[:, 2:3]], dim=1)
    P[:, 3, 3] -= q * lo
    return P, lo


def zbuffer_keys(
    R: torch.Tensor, t: torch.Tensor, zp: ZPoints, K: torch.Tensor, h: int, w: int
) -> torch.Tensor:
    """Packed (15-bit depth, 16-bit point index) key of the nearest point per pixel.

    Depth is quantised to 15 bits over the points' bounding sphere of each pose (steps of
    ``diameter / 32766``); the point index takes the low 16 bits (at most 65,536 points).
    Ties within a step go to the lower index. One (B, 4, n) product gives the shifted pixel
    coordinates and the quantised depth, so a point costs about a dozen elementwise
    operations.

    Args:
        R: (B, 3, 3) rotations object -> camera; t: (B, 3) translations, mm.
        zp: the points (:meth:`ZPoints.of`), n <= 65,536.
        K: (3, 3) intrinsics of the (h, w) image.

    Returns:
        (B, h * w) int32 keys; ``>= _EMPTY_DEPTH`` where no point landed (see
        :func:`keys_to_indices`).
    """
    P, lo = _zbuffer_rows(R, t, zp, K, w)
    b = R.shape[0]
    n = zp.homog.shape[0]
    dt = zp.homog.dtype
    dev = zp.homog.device
    w2, hw2 = w + 2, (h + 2) * (w + 2)
    uvzq = torch.matmul(P, zp.homog.T)  # (B, 4, n)
    z = uvzq[:, 2]
    # floor_, not trunc_ (equal on [0, w + 1]): torch's CPU trunc_ is about 10x slower
    x = torch.div(uvzq[:, 0], z).clamp_(0, w + 1).floor_()
    y = torch.div(uvzq[:, 1], z).clamp_(0, h + 1).floor_()
    flat = torch.addcmul(x, y, torch.tensor(float(w2), dtype=dt, device=dev))
    zq = uvzq[:, 3].clamp_(0, 32766)
    behind = lo <= 0  # poses whose bounding sphere reaches the camera plane (rare)
    ok = torch.isfinite(lo)
    if bool(behind.any()) or not bool(ok.all()):  # only then can z be 0 or not finite
        bad = (z <= 0) | ~torch.isfinite(z) | ~ok[:, None]
        zq = torch.where(bad, 32767.0, zq)
        flat = torch.where(bad, 0.0, flat.nan_to_num_(0.0, 0.0, 0.0))  # -> the border
    key = (zq.int() << 16).add_(torch.arange(n, dtype=torch.int32, device=dev))
    buf = torch.full((b, hw2), _EMPTY32, dtype=torch.int32, device=dev)
    buf.scatter_reduce_(1, flat.long(), key, reduce="amin", include_self=True)
    return buf.view(b, h + 2, w2)[:, 1:-1, 1:-1].reshape(b, h * w)


def keys_to_indices(keys: torch.Tensor) -> torch.Tensor:
    """Point index per pixel from :func:`zbuffer_keys` (same shape, int32, -1 where empty)."""
    return torch.where(keys >= _EMPTY_DEPTH, -1, keys & 0xFFFF)


def zpoints_indices(
    R: torch.Tensor, t: torch.Tensor, zp: ZPoints, K: torch.Tensor, h: int, w: int
) -> torch.Tensor:
    """``keys_to_indices(zbuffer_keys(...))``: (B, h * w) int32 nearest point, -1 where none.

    On the CPU with Numba, one fused loop per pose (``kernels.zbuffer_indices_kernel``:
    measured 1.5-2x faster per call than the dozen torch operations per point, setup
    included; docs/python_api.md); otherwise the torch path.
    """
    if zbuffer_indices_kernel is None or zp.homog.device.type != "cpu":
        return keys_to_indices(zbuffer_keys(R, t, zp, K, h, w))
    P, lo = _zbuffer_rows(R, t, zp, K, w)
    out = torch.empty(R.shape[0], h * w, dtype=torch.int32)
    zbuffer_indices_kernel(
        P.contiguous().numpy(), zp.homog.contiguous().numpy(), torch.isfinite(lo).numpy(),
        h, w, out.numpy(),
    )  # fmt: skip
    return out


def zbuffer_indices(
    R: torch.Tensor, t: torch.Tensor, points: torch.Tensor, K: torch.Tensor, h: int, w: int
) -> torch.Tensor:
    """Like :func:`zbuffer` but indices only, with 15-bit depths (faster; see
    :func:`zbuffer_keys`); more than 65,536 points take :func:`zbuffer`.

    Returns:
        idx: (B, h * w) long index of the nearest point, -1 where no point landed.
    """
    if points.shape[0] > 65536:
        return zbuffer(R, t, points, K, h, w)[0]
    return zpoints_indices(R, t, ZPoints.of(points), K, h, w).long()


def neighbour_table(queries: torch.Tensor, lse: torch.Tensor, pool: int) -> torch.Tensor:
    """Augmented queries ``[q_v, -lse_v]`` of the ``pool x pool`` neighbours v of every pixel.

    Args:
        queries: (h, w, E) queries.
        lse: (h, w) softmax normalisers (any value where never needed).
        pool: odd kernel size.

    Returns:
        (h * w, E + 1, pool * pool); neighbours outside the image have ``-lse = -inf``, q = 0.
    """
    h, w, e = queries.shape
    r = pool // 2
    qa = torch.cat([queries, -lse[..., None]], dim=-1).permute(2, 0, 1)  # (E+1, h, w)
    pad = F.pad(qa[None], (r, r, r, r))[0]
    pad[e, :r] = -math.inf
    pad[e, h + r :] = -math.inf
    pad[e, :, :r] = -math.inf
    pad[e, :, w + r :] = -math.inf
    cols = [pad[:, dy : dy + h, dx : dx + w] for dy in range(pool) for dx in range(pool)]
    table = torch.stack(cols, dim=-1).reshape(e + 1, h * w, pool * pool)
    return table.permute(1, 0, 2).contiguous()  # contiguous: the compiled s_C reads it as is


def mask_scores(
    covered: torch.Tensor, log_pos: torch.Tensor, log_neg: torch.Tensor
) -> torch.Tensor:
    """``s_M``: mean over all pixels of the log-probability of the hypothesis mask.

    Args:
        covered: (B, P) bool hypothesis masks.
        log_pos: (P,) max-pooled ``log Pr(object)``.
        log_neg: (P,) max-pooled ``log Pr(background)``.

    Returns:
        (B,) ``s_M`` in nats.
    """
    p = covered.shape[1]
    return (log_neg.sum() + torch.where(covered, log_pos - log_neg, 0.0).sum(dim=1)) / p


def corr_scores(idx: torch.Tensor, keys_score: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
    """``s_C``: mean over covered pixels of the max-pooled ``log p(c_u | q_u)`` (<= 0).

    Args:
        idx: (B, P) nearest point per pixel (-1 empty), P = h * w.
        keys_score: (n, E + 1) ``[k, 1]`` of the z-buffered point subset.
        nbr: (P, E + 1, k2) from :func:`neighbour_table` (normalisers known where covered).

    Returns:
        (B,) ``s_C`` in nats, -inf where a hypothesis covers no pixel.
    """
    if corr_scores_kernel is not None and idx.device.type == "cpu":  # one fused loop
        out = torch.empty(idx.shape[0], dtype=torch.float32)
        corr_scores_kernel(
            idx.to(torch.int32).contiguous().numpy(), keys_score.float().contiguous().numpy(),
            nbr.float().contiguous().numpy(), out.numpy(),
        )  # fmt: skip
        return out
    covered = idx >= 0
    cols = covered.any(dim=0).nonzero()[:, 0]  # pixels covered by any hypothesis
    sel = idx[:, cols].clamp_min(0).T.contiguous()  # (U, B)
    kg = keys_score.index_select(0, sel.view(-1)).view(*sel.shape, -1)  # (U, B, E+1)
    vals = torch.bmm(kg, nbr.index_select(0, cols))  # (U, B, k2) log p of the neighbours
    best = vals.amax(dim=2).clamp_max_(0.0).T  # (B, U) max-pooled log p(c_u | u)
    cov = covered[:, cols]
    cnt = cov.sum(dim=1)
    s_c = torch.where(cov, best, 0.0).sum(dim=1) / cnt.clamp_min(1)
    return torch.where(cnt > 0, s_c, -math.inf)
