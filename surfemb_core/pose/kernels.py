"""Compiled CPU kernels (Numba) for the estimator's per-element loops.

Eight loops: the refinement objective (:func:`refine_sums`), the refinement's visible surface
(``visible_points_kernel``), the scoring z-buffers (``zbuffer_indices_kernel``), ``s_C``
(``corr_scores_kernel``), the in-block key draws (``sample_in_blocks_kernel``), the
exponential sums of the softmax normalisers (``exp_sums_kernel``), and the outline term's sums
(``outline_sums_kernel``) with its free mask offset (``best_offset_kernel``). In torch or
NumPy each is a dozen or more array operations per element, each a pass over memory plus a
fixed call overhead; fused, each element is touched once. The torch / NumPy implementations
they replace stay beside their callers: they are the references the tests hold the kernels
to, the fallback without Numba, and the path of CUDA tensors.

Kernels are compiled on first use and cached on disk (``cache=True``: next to this file, or
under ``NUMBA_CACHE_DIR`` where that is not writable); :func:`warm_up_kernels` does it when a
CPU ``PoseEstimator`` is built. The environment variable ``SURFEMB_NO_NUMBA`` (any value)
turns every kernel off, as does an installation without Numba.
"""

from __future__ import annotations

import math
import os

import numpy as np

numba = None
HAVE_NUMBA = False
if not os.environ.get("SURFEMB_NO_NUMBA"):  # set (to anything) to force the torch/NumPy paths
    try:  # pragma: no cover - exercised by whichever branch the environment has
        import numba

        HAVE_NUMBA = True
    except ImportError:  # pragma: no cover
        numba = None


def _compile(fn, fastmath: bool = False):
    """``fn`` compiled by Numba (disk-cached, releasing the GIL), or None without Numba.

    ``fastmath`` lets LLVM reassociate float sums (vectorised reductions); only for kernels
    whose inputs are finite and whose sums need no particular order.
    """
    if not HAVE_NUMBA:
        return None
    return numba.njit(cache=True, nogil=True, fastmath=fastmath)(fn)


def _refine_sums_py(
    R: np.ndarray,
    tvec: np.ndarray,
    y: np.ndarray,
    keys: np.ndarray,
    image: np.ndarray,
    K: np.ndarray,
    h: int,
    w: int,
    robust: bool,
    lin_off: float,
    lout: float,
) -> tuple[float, np.ndarray, np.ndarray]:
    """Sums of the refinement objective over the points (compiled by Numba when present).

    Per point i: ``X_i = R y_i + tvec`` in the camera frame (mm), its pinhole projection
    (clamped to the crop), the bilinear interpolation of ``image`` (the 2 x 2 neighbourhood of
    augmented queries ``[q, -lse]`` per pixel) dotted with the point's augmented key: ``f_i``
    = log p(c_i | q(pi(X_i))) (nats), and ``df_i / dX_i`` (zero along a clamped coordinate).
    With ``robust`` the point's value is ``logaddexp(f_i + lin_off, lout)`` and its gradient
    is scaled by ``sigmoid(f_i + lin_off - lout)`` (the outlier mixture of ``RefineProblem``).

    Args:
        R: (3, 3) float64 rotation of the offsets.
        tvec: (3,) float64 centroid + translation, mm.
        y: (n, 3) float64 offsets of the points from their centroid, mm.
        keys: (n, E + 1) float32 augmented keys ``[k, 1]``.
        image: (h * w, 4, E + 1) float32 refinement image (``refine.refinement_image``).
        K: (3, 3) float64 crop intrinsics.
        h, w: crop size, pixels.
        robust, lin_off, lout: the outlier mixture (``log(1 - outlier)``,
            ``log(outlier / |S|)``).

    Returns:
        fsum: sum of the per-point values (nats).
        g_t: (3,) float64 sum of ``dF_i / dX_i``.
        Mx: (3, 3) float64 ``sum_i a_i (dF_i / dX_i)^T`` with ``a_i = R y_i``.
    """
    n = y.shape[0]
    e1 = keys.shape[1]
    k00, k01, k02 = K[0, 0], K[0, 1], K[0, 2]
    k11, k12 = K[1, 1], K[1, 2]
    xmax = w - 1 - 1e-6
    ymax = h - 1 - 1e-6
    fsum = 0.0
    g_t = np.zeros(3)
    Mx = np.zeros((3, 3))
    for i in range(n):
        a0 = R[0, 0] * y[i, 0] + R[0, 1] * y[i, 1] + R[0, 2] * y[i, 2]
        a1 = R[1, 0] * y[i, 0] + R[1, 1] * y[i, 1] + R[1, 2] * y[i, 2]
        a2 = R[2, 0] * y[i, 0] + R[2, 1] * y[i, 1] + R[2, 2] * y[i, 2]
        X0 = a0 + tvec[0]
        X1 = a1 + tvec[1]
        X2 = a2 + tvec[2]
        iz = 1.0 / max(X2, 1e-6)
        ex = (k00 * X0 + k01 * X1) * iz
        ey = (k11 * iz) * X1
        px = ex + k02
        py = ey + k12
        pxc = min(max(px, 0.0), xmax)
        pyc = min(max(py, 0.0), ymax)
        x0 = math.floor(pxc)
        y0 = math.floor(pyc)
        ax = pxc - x0
        ay = pyc - y0
        i00 = int(y0) * w + int(x0)
        v00 = 0.0
        v10 = 0.0
        v01 = 0.0
        v11 = 0.0
        for e in range(e1):
            kv = keys[i, e]
            v00 += image[i00, 0, e] * kv
            v10 += image[i00, 1, e] * kv
            v01 += image[i00, 2, e] * kv
            v11 += image[i00, 3, e] * kv
        dx = v10 - v00
        dy = v01 - v00
        dxy = v11 - v10 - dy
        f = v00 + ax * dx + ay * (dy + ax * dxy)
        dfx = (dx + ay * dxy) if px == pxc else 0.0
        dfy = (dy + ax * dxy) if py == pyc else 0.0
        g0 = dfx * (k00 * iz)
        g1 = (dfx * k01 + dfy * k11) * iz
        g2 = -(dfx * ex + dfy * ey) * iz
        if robust:
            lin = f + lin_off
            d = lin - lout
            if d >= 0.0:
                wgt = 1.0 / (1.0 + math.exp(-d))
                f = lin + math.log1p(math.exp(-d))
            else:
                ed = math.exp(d)
                wgt = ed / (1.0 + ed)
                f = lout + math.log1p(ed)
            g0 *= wgt
            g1 *= wgt
            g2 *= wgt
        fsum += f
        g_t[0] += g0
        g_t[1] += g1
        g_t[2] += g2
        Mx[0, 0] += a0 * g0
        Mx[0, 1] += a0 * g1
        Mx[0, 2] += a0 * g2
        Mx[1, 0] += a1 * g0
        Mx[1, 1] += a1 * g1
        Mx[1, 2] += a1 * g2
        Mx[2, 0] += a2 * g0
        Mx[2, 1] += a2 * g1
        Mx[2, 2] += a2 * g2
    return fsum, g_t, Mx


refine_sums = _compile(_refine_sums_py)


EMPTY32 = np.int32(np.iinfo(np.int32).max)
EMPTY_DEPTH = np.int32(32767 << 16)


def _zbuffer_indices_py(
    P: np.ndarray, homog: np.ndarray, ok: np.ndarray, h: int, w: int, out: np.ndarray
) -> None:
    """Nearest point per pixel of B poses, the loop of ``scoring.zbuffer_keys`` fused.

    Per pose b and point i: ``(u', v', z, zq) = P[b] @ homog[i]`` with ``u' = u + 1.5 z``
    (pixel centres at integers, a one-pixel border), pixel ``floor(u' / z)``, ``floor(v' /
    z)`` clamped to the bordered buffer, and the packed key ``(zq << 16) + i`` (15-bit depth
    clamped to [0, 32766], 16-bit index): the smallest key per pixel wins, so the nearest point
    and among equal depth steps the lower index. A point behind the camera plane lands nowhere;
    a pose with a non-finite row or marked not ``ok`` covers no pixel.

    Args:
        P: (B, 4, 4) float32 projection rows (see ``zbuffer_keys``).
        homog: (n, 4) float32 homogeneous points (last column 1), n <= 65,536.
        ok: (B,) bool, the pose's depth bound is finite.
        h, w: image size, pixels.
        out: (B, h * w) int32, filled with the point index per pixel, -1 where none landed.
    """
    b_n = P.shape[0]
    n = homog.shape[0]
    w2 = w + 2
    buf = np.empty((h + 2) * w2, np.int32)
    zero, one = np.float32(0.0), np.float32(1.0)
    umax, vmax, zmax = np.float32(w + 1), np.float32(h + 1), np.float32(32766.0)
    for b in range(b_n):
        good = ok[b]
        for r in range(4):
            for c in range(4):
                good = good and math.isfinite(P[b, r, c])
        if not good:
            out[b, :] = -1
            continue
        buf[:] = EMPTY32
        p00, p01, p02, p03 = P[b, 0, 0], P[b, 0, 1], P[b, 0, 2], P[b, 0, 3]
        p10, p11, p12, p13 = P[b, 1, 0], P[b, 1, 1], P[b, 1, 2], P[b, 1, 3]
        p20, p21, p22, p23 = P[b, 2, 0], P[b, 2, 1], P[b, 2, 2], P[b, 2, 3]
        p30, p31, p32, p33 = P[b, 3, 0], P[b, 3, 1], P[b, 3, 2], P[b, 3, 3]
        for i in range(n):
            x0, x1, x2 = homog[i, 0], homog[i, 1], homog[i, 2]
            z = p20 * x0 + p21 * x1 + p22 * x2 + p23
            if not z > zero:  # behind the camera plane
                continue
            iz = one / z
            u = min(max((p00 * x0 + p01 * x1 + p02 * x2 + p03) * iz, zero), umax)
            v = min(max((p10 * x0 + p11 * x1 + p12 * x2 + p13) * iz, zero), vmax)
            zq = min(max(p30 * x0 + p31 * x1 + p32 * x2 + p33, zero), zmax)
            key = (np.int32(zq) << 16) + np.int32(i)
            f = np.int32(v) * w2 + np.int32(u)  # truncation = floor on [0, w + 1]
            buf[f] = min(key, buf[f])  # branch-free: measured 2x faster than a test
        for y in range(h):
            row = (y + 1) * w2 + 1
            for x in range(w):
                k = buf[row + x]
                out[b, y * w + x] = -1 if k >= EMPTY_DEPTH else (k & 0xFFFF)


zbuffer_indices_kernel = _compile(_zbuffer_indices_py)


def _sample_in_blocks_py(
    queries: np.ndarray,
    keys_aug: np.ndarray,
    blocks: np.ndarray,
    gamma: float,
    u: np.ndarray,
    out: np.ndarray,
) -> None:
    """One key per draw inside its block of 64, ``P(key) ~ exp(gamma q.k)`` (inverse CDF).

    The loop of ``distributions.sample_in_blocks`` fused: per draw the block's 64 augmented
    dot products (the bias column gives padded keys -1e4, probability 0), their sharpened
    weights relative to the block maximum (clamped at e^-87: no float32 denormals), the
    cumulative sum, and the number of partial sums below ``u * total``.

    Args:
        queries: (N, E) float32 query of each draw.
        keys_aug: (M_pad, E + 1) float32 augmented keys.
        blocks: (N,) int64 block per draw.
        gamma: sharpening exponent.
        u: (N,) float32 uniforms in [0, 1).
        out: (N,) int64, filled with the key index per draw.
    """
    n, e = queries.shape
    s = np.empty(64, np.float32)
    for i in range(n):
        base = blocks[i] * 64
        mx = np.float32(-np.inf)
        for j in range(64):
            a = keys_aug[base + j, e]
            for d in range(e):
                a += keys_aug[base + j, d] * queries[i, d]
            a *= gamma
            s[j] = a
            mx = max(mx, a)
        c = np.float32(0.0)
        for j in range(64):
            c += math.exp(max(s[j] - mx, np.float32(-87.0)))
            s[j] = c
        thr = u[i] * c
        k = 0
        for j in range(64):
            k += s[j] < thr
        out[i] = base + min(k, 63)


sample_in_blocks_kernel = _compile(_sample_in_blocks_py)


# 2^f on [-1/2, 1/2]: degree-5 polynomial fitted to the relative error (Lawson's iterations);
# max relative error 7.5e-8 in exact arithmetic, 2.4e-7 in float32 Horner (torch's exp2: ~1e-7)
_P2 = (
    1.0000000716554325, 0.6931469670620418, 0.2402211972007473,
    0.05550713276094454, 0.009675541540085195, 0.001327647173699889,
)  # fmt: skip


def _exp_sums_py(
    s: np.ndarray,
    lo: float,
    hi: float,
    power: int,
    total: np.ndarray,
    block: np.ndarray,
    b0: int,
) -> None:
    """The exponential sums of one normaliser tile (``distributions.normalisers``), fused.

    Per logit ``x`` (in bits, or half bits when ``power`` > 0) clamped to ``[lo, hi]``:
    ``h = 2^x`` by range reduction (``x = n + f``, ``|f| <= 1/2``: a polynomial for ``2^f``
    and the exponent bits for ``2^n``). ``power`` 0: ``total += sum h``. ``power`` 1, 2, 3:
    ``total += sum h^2`` and each block of 64 keys gets ``sum h^power`` (``exp(x)`` and
    ``exp(gamma x)`` for gamma 0.5, 1, 1.5 from one exponential). A row with a logit above
    ``hi`` gets ``total = inf`` (the caller recomputes it exactly).

    Args:
        s: (n, w) float32 C-contiguous logits relative to each row's reference, ``w`` a
            multiple of 64.
        lo, hi: clamp, bits; ``2^lo`` (``2^(3 lo)`` for power 3) must be a normal float32
            and ``hi + 127 < 255``.
        power: 0 (no block masses) or 1..3.
        total: (n,) float32, accumulated into.
        block: (n, B) float32; columns ``b0 .. b0 + w / 64`` are written (power > 0).
        b0: first block column of the tile.
    """
    n_rows, w = s.shape
    nb = w // 64
    c0, c1, c2 = np.float32(_P2[0]), np.float32(_P2[1]), np.float32(_P2[2])
    c3, c4, c5 = np.float32(_P2[3]), np.float32(_P2[4]), np.float32(_P2[5])
    lo32, hi32 = np.float32(lo), np.float32(hi)
    half = np.float32(0.5)
    poly = np.empty(64, np.float32)
    ebits = np.empty(64, np.int32)
    scale = ebits.view(np.float32)  # 2^n, built in the exponent bits
    for i in range(n_rows):
        acc = 0.0
        over = 0
        for b in range(nb):
            j0 = b * 64
            for k in range(64):
                x = s[i, j0 + k]
                over += x > hi32  # a count, not a running maximum: this loop vectorises
                x = min(max(x, lo32), hi32)
                nn = np.floor(x + half)
                f = x - nn
                poly[k] = ((((c5 * f + c4) * f + c3) * f + c2) * f + c1) * f + c0
                ebits[k] = (np.int32(nn) + 127) << 23
            te = np.float32(0.0)
            tg = np.float32(0.0)
            # one loop per power (a branch inside the loop measured 3x slower)
            if power == 0:
                for k in range(64):
                    te += poly[k] * scale[k]
            elif power == 3:
                for k in range(64):
                    h = poly[k] * scale[k]
                    e2 = h * h
                    te += e2
                    tg += e2 * h
            elif power == 2:
                for k in range(64):
                    h = poly[k] * scale[k]
                    e2 = h * h
                    te += e2
                    tg += e2
            else:
                for k in range(64):
                    h = poly[k] * scale[k]
                    te += h * h
                    tg += h
            if power > 0:
                block[i, b0 + b] = tg
            acc += te
        total[i] = np.inf if over > 0 else total[i] + acc


exp_sums_kernel = _compile(_exp_sums_py, fastmath=True)


def _visible_points_py(
    R: np.ndarray,
    t: np.ndarray,
    points: np.ndarray,
    normals: np.ndarray,
    K: np.ndarray,
    h: int,
    w: int,
    tol: float,
    valid: np.ndarray,
    out: np.ndarray,
) -> None:
    """The loop of ``refine.visible_points`` fused: front-facing samples, their depth z-buffer
    at crop resolution, its 3 x 3 minimum, and the samples within ``tol`` of it.

    Args:
        R: (3, 3) float64 rotation; t: (3,) float64 translation, mm.
        points, normals: (M, 3) float32 surface samples and unit normals.
        K: (3, 3) float64 crop intrinsics; h, w: crop size, pixels.
        tol: depth tolerance, mm.
        valid: (h * w) bool pixels that may hold a visible sample (all True when unused).
        out: (M,) bool, set True for each visible sample.
    """
    m = points.shape[0]
    k00, k01, k02, k11, k12 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    depth = np.full(h * w, np.inf)
    cz = np.empty(m)
    pix = np.full(m, -1, np.int64)  # nearest pixel of each facing sample in front, or -1
    for i in range(m):
        out[i] = False
        p0, p1, p2 = points[i, 0], points[i, 1], points[i, 2]
        c0 = R[0, 0] * p0 + R[0, 1] * p1 + R[0, 2] * p2 + t[0]
        c1 = R[1, 0] * p0 + R[1, 1] * p1 + R[1, 2] * p2 + t[1]
        c2 = R[2, 0] * p0 + R[2, 1] * p1 + R[2, 2] * p2 + t[2]
        n0, n1, n2 = normals[i, 0], normals[i, 1], normals[i, 2]
        f = (
            (R[0, 0] * n0 + R[0, 1] * n1 + R[0, 2] * n2) * c0
            + (R[1, 0] * n0 + R[1, 1] * n1 + R[1, 2] * n2) * c1
            + (R[2, 0] * n0 + R[2, 1] * n1 + R[2, 2] * n2) * c2
        )
        if not (f < 0.0 and c2 > 1e-6):
            continue
        u = (k00 * c0 + k01 * c1) / c2 + k02
        v = k11 * c1 / c2 + k12
        x = math.floor(u + 0.5)
        y = math.floor(v + 0.5)
        if not (0 <= x <= w - 1 and 0 <= y <= h - 1):
            continue
        q = int(y) * w + int(x)
        pix[i] = q
        cz[i] = c2
        if c2 < depth[q]:
            depth[q] = c2
    zmin = np.full(h * w, np.inf)
    for y in range(h):
        for x in range(w):
            z = depth[y * w + x]
            if z == np.inf:
                continue
            for yy in range(max(0, y - 1), min(h, y + 2)):
                for xx in range(max(0, x - 1), min(w, x + 2)):
                    if z < zmin[yy * w + xx]:
                        zmin[yy * w + xx] = z
    for i in range(m):
        q = pix[i]
        if q >= 0 and valid[q] and cz[i] <= zmin[q] + tol:
            out[i] = True


visible_points_kernel = _compile(_visible_points_py)


def _corr_scores_py(
    idx: np.ndarray, keys_score: np.ndarray, nbr: np.ndarray, out: np.ndarray
) -> None:
    """``s_C`` per hypothesis, the gathers of ``scoring.corr_scores`` fused.

    For each hypothesis b and pixel u its z-buffer covers (``idx[b, u] >= 0``): the largest
    over the ``k2`` neighbours v of ``[k, 1] . [q_v, -lse_v]`` (a log-probability; -inf
    outside the image), clamped at 0; ``out[b]`` is their mean, -inf with no covered pixel.

    Args:
        idx: (B, P) int32 nearest scoring point per pixel, -1 where empty.
        keys_score: (n, E + 1) float32 augmented keys of the scoring points.
        nbr: (P, E + 1, k2) float32 neighbour table (``scoring.neighbour_table``).
        out: (B,) float32, filled with s_C in nats.
    """
    b_n, p_n = idx.shape
    e1 = keys_score.shape[1]
    k2 = nbr.shape[2]
    for b in range(b_n):
        acc = 0.0
        cnt = 0
        for u in range(p_n):
            i = idx[b, u]
            if i < 0:
                continue
            best = -np.inf
            for j in range(k2):
                d = np.float32(0.0)
                for e in range(e1):
                    d += keys_score[i, e] * nbr[u, e, j]
                if d > best:
                    best = d
            acc += min(best, 0.0)
            cnt += 1
        out[b] = acc / cnt if cnt > 0 else -np.inf


corr_scores_kernel = _compile(_corr_scores_py)


def _newton_in_bracket_py(
    d: float, g1: float, g2: float, a: float, b: float
) -> tuple[float, float, float, bool]:
    """One step of a minimisation in one variable by Newton's method kept in a bracket
    (``best_offset``'s, shared by the kernel and its NumPy reference): the bracket ``[a, b]``
    shrunk to the side of the minimum that the derivative ``g1`` at ``d`` points to, then the
    Newton step ``-g1 / g2``, or the bisection where the curvature ``g2`` is not positive or the
    step leaves the bracket. Returns ``(a, b, next d, converged)``."""
    if g1 > 0:
        b = d
    else:
        a = d
    nd = d - g1 / g2 if g2 > 0 else 0.5 * (a + b)
    if not a < nd < b:
        nd = 0.5 * (a + b)
    return a, b, nd, abs(nd - d) <= 1e-12 * max(1.0, abs(d)) or b - a <= 1e-12


_newton_kernel = _compile(_newton_in_bracket_py)
# what _best_offset_py calls: compiled where Numba is, so that it compiles with it
_newton_in_bracket = _newton_kernel if _newton_kernel is not None else _newton_in_bracket_py


def _best_offset_py(
    x: np.ndarray, inside: float, outside: float, reach: float, step: float
) -> float:
    """The outline term's free mask offset (``outline.best_offset``, its NumPy reference): the
    ``delta`` minimising ``sum cost(x - delta)`` of the dead-zone Welsch cost, by a grid of
    ``step`` pixels within ``2 reach`` of the median, then Newton's method kept in the
    bracket round the best node by bisection. A grid node per pass over ``x``, no arrays."""
    n = x.shape[0]
    if n == 0:
        return 0.0
    med = float(np.median(x))
    lo, hi = med - 2.0 * reach, med + 2.0 * reach
    m = max(2, int(math.ceil((hi - lo) / step)) + 1)
    b2 = reach * reach
    best, ib = math.inf, 0
    for j in range(m):
        d = lo + (hi - lo) * j / (m - 1)
        s = 0.0
        for i in range(n):
            r = x[i] - d
            u = max(r - inside, 0.0) + min(r + outside, 0.0)
            s += b2 * (1.0 - math.exp(-u * u / b2))
        if s < best:
            best, ib = s, j
    a = lo + (hi - lo) * max(ib - 1, 0) / (m - 1)
    b = lo + (hi - lo) * min(ib + 1, m - 1) / (m - 1)
    d = lo + (hi - lo) * ib / (m - 1)
    for _ in range(60):
        g1, g2 = 0.0, 0.0
        for i in range(n):
            r = x[i] - d
            u = max(r - inside, 0.0) + min(r + outside, 0.0)
            if u != 0.0:
                e = math.exp(-u * u / b2)
                g1 -= 2.0 * u * e
                g2 += 2.0 * e * (1.0 - 2.0 * u * u / b2)
        a, b, nd, done = _newton_in_bracket(d, g1, g2, a, b)
        if done:
            return nd
        d = nd
    return d


best_offset_kernel = _compile(_best_offset_py)
# what the outline kernel calls: compiled where Numba is, so that it compiles with it
_best_offset_call = best_offset_kernel if best_offset_kernel is not None else _best_offset_py


def _outline_sums_py(
    X: np.ndarray,
    K: np.ndarray,
    field: np.ndarray,
    free_offset: bool,
    inside: float,
    outside: float,
    reach: float,
    step: float,
    gX: np.ndarray,
) -> float:
    """The outline term's sums (``outline.OutlineTerm.sums``, its NumPy reference): minus the
    summed dead-zone Welsch cost of the points ``X`` (n, 3, camera frame, mm) at their
    bilinear distance in ``field`` (H, W), less the fitted mask offset when ``free_offset``;
    writes ``d f / d X`` into ``gX`` (n, 3) and returns ``f``. The bilinear sample is the
    silhouette term's (``silhouette._bilinear``: clamped to the image, no derivative along a
    clamped coordinate)."""
    n = X.shape[0]
    h, w = field.shape
    x = np.empty(n)
    gx = np.empty(n)
    gy = np.empty(n)
    ex = np.empty(n)
    ey = np.empty(n)
    iz = np.empty(n)
    for i in range(n):
        z = max(X[i, 2], 1e-6)
        iz[i] = 1.0 / z
        ex[i] = (K[0, 0] * X[i, 0] + K[0, 1] * X[i, 1]) * iz[i]
        ey[i] = (K[1, 1] * iz[i]) * X[i, 1]
        px = ex[i] + K[0, 2]
        py = ey[i] + K[1, 2]
        pxc = min(max(px, 0.0), w - 1 - 1e-6)
        pyc = min(max(py, 0.0), h - 1 - 1e-6)
        x0 = int(math.floor(pxc))
        y0 = int(math.floor(pyc))
        ax = pxc - x0
        ay = pyc - y0
        x1 = min(x0 + 1, w - 1)
        y1 = min(y0 + 1, h - 1)
        v00 = field[y0, x0]
        dx = field[y0, x1] - v00
        dy = field[y1, x0] - v00
        dxy = field[y1, x1] - field[y0, x1] - dy
        x[i] = v00 + ax * dx + ay * (dy + ax * dxy)
        gx[i] = (dx + ay * dxy) if px == pxc else 0.0
        gy[i] = (dy + ax * dxy) if py == pyc else 0.0
    d = _best_offset_call(x, inside, outside, reach, step) if free_offset else 0.0
    b2 = reach * reach
    f = 0.0
    for i in range(n):
        r = x[i] - d
        u = max(r - inside, 0.0) + min(r + outside, 0.0)
        e = math.exp(-u * u / b2)
        f -= b2 * (1.0 - e)
        dc = 2.0 * u * e
        dfx = -dc * gx[i]
        dfy = -dc * gy[i]
        gX[i, 0] = dfx * (K[0, 0] * iz[i])
        gX[i, 1] = (dfx * K[0, 1] + dfy * K[1, 1]) * iz[i]
        gX[i, 2] = -(dfx * ex[i] + dfy * ey[i]) * iz[i]
    return f


outline_sums_kernel = _compile(_outline_sums_py)


_warm = False


def warm_up_kernels() -> None:
    """Compile (or load from the disk cache) every kernel once per process, on tiny inputs.

    ``PoseEstimator`` calls it when built for the CPU, so that a node pays the compilation
    (about 3.5 s on first use after installation, 0.3-0.4 s from the disk cache) at configure
    time rather than in its first frame. A no-op without Numba and after the first call.
    """
    global _warm
    if _warm or not HAVE_NUMBA:
        return
    f32, e = np.float32, 13
    refine_sums(
        np.eye(3), np.array([0.0, 0.0, 10.0]), np.zeros((2, 3)), np.zeros((2, e), f32),
        np.zeros((4, 4, e), f32), np.eye(3), 2, 2, True, -0.1, -10.0,
    )  # fmt: skip
    zbuffer_indices_kernel(
        np.zeros((1, 4, 4), f32), np.ones((3, 4), f32), np.ones(1, np.bool_), 4, 4,
        np.zeros((1, 16), np.int32),
    )  # fmt: skip
    sample_in_blocks_kernel(
        np.zeros((2, e - 1), f32), np.zeros((64, e), f32), np.zeros(2, np.int64), 1.5,
        np.zeros(2, f32), np.zeros(2, np.int64),
    )  # fmt: skip
    visible_points_kernel(
        np.eye(3), np.array([0.0, 0.0, 10.0]), np.zeros((2, 3), f32), np.ones((2, 3), f32),
        np.eye(3), 2, 2, 1.0, np.ones(4, np.bool_), np.zeros(2, np.bool_),
    )  # fmt: skip
    corr_scores_kernel(
        np.zeros((1, 4), np.int32), np.zeros((2, e), f32), np.zeros((4, e, 9), f32),
        np.zeros(1, f32),
    )  # fmt: skip
    exp_sums_kernel(np.zeros((1, 64), f32), -40.0, 40.0, 3, np.zeros(1, f32),
                    np.zeros((1, 1), f32), 0)  # fmt: skip
    best_offset_kernel(np.zeros(2), 1.0, 0.5, 3.0, 0.5)
    outline_sums_kernel(np.ones((2, 3)), np.eye(3), np.zeros((4, 4)), True, 1.0, 0.5, 3.0, 0.5,
                        np.zeros((2, 3)))  # fmt: skip
    _warm = True
