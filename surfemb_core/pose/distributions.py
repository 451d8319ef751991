"""Correspondence distributions ``p(c | u) = softmax_c(q_u . k_c)`` without the full table.

The pixel x point table (74 x 74 x 75,000 at the defaults) is never materialised. The softmax
normaliser of each pixel, and the sharpened block masses needed for sampling, are accumulated
over cache-sized tiles of pixels x keys; sampling is then two-level (pixel, then a block of
``BLOCK`` keys, then a key inside the block), recomputing only the dot products it needs.
"""

from __future__ import annotations

import torch

from surfemb_core.pose.kernels import exp_sums_kernel, sample_in_blocks_kernel

BLOCK = 64  # keys per sampling block
# Logits relative to a pixel's reference are clamped here (in nats; the tiles use it in bits)
# before the exponential: torch's vectorised ``exp`` / ``exp2`` take a scalar slow path
# (measured 40-60x slower) for results below float32's normal range (about e^-88), and
# sharp distributions put most keys there. exp(-58) = 6e-26 per key (x 75,000 keys) is far
# below float32 resolution of a sum that is >= 1, and 1.5 x -58 stays above -88.
EXP_FLOOR = -58.0


def augment_keys(keys: torch.Tensor) -> torch.Tensor:
    """Pad keys to a multiple of ``BLOCK`` and append a bias column.

    Args:
        keys: (M, E) float keys.

    Returns:
        (M_pad, E + 1): ``[k, 0]`` for real keys, ``[0, -1e4]`` for padding, so that with
        augmented queries ``[q, 1]`` a padded key has logit -1e4 (probability 0).
    """
    m, e = keys.shape
    m_pad = -(-m // BLOCK) * BLOCK
    out = keys.new_zeros(m_pad, e + 1)
    out[:m, :e] = keys
    out[m:, e] = -1e4
    return out


REF_STRIDE = 16  # every REF_STRIDE-th key gives each pixel's reference logit

# The tiles work in bits (logits x log2 e) and take ``exp2``: torch's vectorised CPU ``exp2``
# costs about half of ``exp`` (measured 0.62 against 1.07-1.25 ns per float32 on AVX2, and
# less than ``sqrt``); the factor is folded into the queries, so it costs nothing per element.
LOG2E = 1.4426950408889634
_FLOOR_BITS = EXP_FLOOR * LOG2E
_MIN_EXP2 = -126.0  # below, float32 results are denormal (slow arithmetic)
# Above, the compiled tile marks a row for the exact recomputation (h^3 = 2^(3 x) must stay
# finite): a logit more than about 55 nats above the row's reference
_MAX_HALF_BITS = 40.0


def _normalisers_exact(
    q_aug: torch.Tensor, kT: torch.Tensor, gamma: float | None, chunk_keys: int
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Row-by-tile normalisers with a per-tile maximum (the fallback of :func:`normalisers`)."""
    p = q_aug.shape[0]
    m_pad = kT.shape[1]
    n_tiles = -(-m_pad // chunk_keys)
    lse_parts = q_aug.new_empty(p, n_tiles)
    block_log = q_aug.new_empty(p, m_pad // BLOCK) if gamma is not None else None
    for j in range(n_tiles):
        s = q_aug @ kT[:, j * chunk_keys : (j + 1) * chunk_keys]
        mx = s.amax(dim=1, keepdim=True)
        s.sub_(mx).clamp_(min=EXP_FLOOR)
        if block_log is not None:
            eg = (s * gamma).exp_()
            b0 = j * chunk_keys // BLOCK
            bs = eg.view(p, -1, BLOCK).sum(dim=2)
            block_log[:, b0 : b0 + bs.shape[1]] = bs.log_() + gamma * mx
        lse_parts[:, j] = s.exp_().sum(dim=1).log_() + mx[:, 0]
    return torch.logsumexp(lse_parts, dim=1), block_log


def normalisers(
    queries: torch.Tensor,
    keys_aug: torch.Tensor,
    gamma: float | None,
    chunk_pixels: int = 64,
    chunk_keys: int = 4096,
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Per-pixel softmax normalisers, and optionally sharpened block log-masses.

    One pass over tiles of ``chunk_pixels`` pixels x ``chunk_keys`` keys. Each pixel's logits
    are taken relative to a reference logit ``r_u`` (its maximum over every
    ``REF_STRIDE``-th key, computed first at 1/16 of the cost), so that a tile needs one
    ``addmm`` and one ``exp`` per output and no running maximum: ``sum_c exp(x_c - r_u)``
    cannot underflow (the reference key contributes 1) and overflows only when the true
    maximum exceeds ``r_u`` by more than about 50 nats; those rows (never seen on smooth
    keys) are recomputed with a maximum per tile.

    Args:
        queries: (P, E) float queries.
        keys_aug: (M_pad, E + 1) from :func:`augment_keys`.
        gamma: when given, also return the block log-masses of ``exp(gamma q.k)``.
        chunk_pixels: pixels per tile.
        chunk_keys: keys per tile (rounded to a multiple of ``BLOCK``).

    Returns:
        lse: (P,) ``log sum_c exp(q_u . k_c)``.
        block_log: (P, M_pad / BLOCK) ``log sum_{c in block} exp(gamma q_u . k_c)``, or None.
    """
    p = queries.shape[0]
    m_pad = keys_aug.shape[0]
    chunk_keys = max(BLOCK, chunk_keys // BLOCK * BLOCK)
    q_aug = torch.cat([queries, queries.new_ones(p, 1)], dim=1)
    q_bits = q_aug * LOG2E  # logits in bits: 2 ** (x log2 e) = exp(x)
    kT = keys_aug.T.contiguous()
    k_ref = kT[:, ::REF_STRIDE].contiguous()
    total = queries.new_zeros(p)
    ref = queries.new_empty(p)  # bits
    block = queries.new_empty(p, m_pad // BLOCK) if gamma is not None else None
    g_floor = None if gamma is None or gamma * _FLOOR_BITS >= _MIN_EXP2 else _MIN_EXP2
    # gamma in {0.5, 1, 1.5} (1.5 is the default): one exp2 per logit, h = 2^(x/2), then
    # exp(x) = h^2 and exp(gamma x) = h^(2 gamma) by multiplication (measured on a tile of
    # 64 x 4096: 2.0 against 2.7 ns per logit); h^3 >= 2^(1.5 floor) stays a normal float
    half_power = None if gamma is None else {0.5: 1, 1.0: 2, 1.5: 3}.get(float(gamma))
    if half_power is not None:
        q_bits = q_bits * 0.5
    cp, ck = min(chunk_pixels, max(p, 1)), min(chunk_keys, m_pad)
    buf = queries.new_empty(cp * ck)
    buf_g = queries.new_empty(cp, ck) if gamma is not None else None
    # CPU, float32, gamma one of the three: the exponentials and sums of a tile in one
    # compiled pass over it (kernels.exp_sums_kernel; 0.3 ns per logit, where torch's clamp,
    # exp2, products and block sums take 0.5); the matrix product stays torch's. Without
    # gamma torch's three passes are as fast (0.08 s against 0.085 s on a sharp crop).
    fused = (
        exp_sums_kernel is not None
        and queries.device.type == "cpu"
        and queries.dtype == torch.float32
        and half_power is not None
    )
    if fused:
        total_np, block_np = total.numpy(), block.numpy()
    for i in range(0, p, chunk_pixels):
        qq = q_bits[i : i + chunk_pixels]
        n = qq.shape[0]
        r = (qq @ k_ref).amax(dim=1)
        ref[i : i + n] = r
        neg_r = -r[:, None]
        for j in range(0, m_pad, chunk_keys):
            kk = kT[:, j : j + chunk_keys]
            w = kk.shape[1]
            bj = slice(j // BLOCK, (j + w) // BLOCK)
            # (x - r) log2 e [/ 2], in a C-contiguous (n, w) view of the buffer
            s = torch.addmm(neg_r, qq, kk, out=buf[: n * w].view(n, w))
            if fused:
                exp_sums_kernel(s.numpy(), 0.5 * _FLOOR_BITS, _MAX_HALF_BITS, half_power,
                                total_np[i : i + n], block_np[i : i + n], j // BLOCK)  # fmt: skip
                continue
            if half_power is not None:
                h = s.clamp_(min=0.5 * _FLOOR_BITS).exp2_()
                e = torch.mul(h, h, out=buf_g[:n, :w])
                total[i : i + n] += e.sum(dim=1)
                g = h if half_power == 1 else (e if half_power == 2 else h.mul_(e))
                block[i : i + n, bj] = g.view(n, -1, BLOCK).sum(dim=2)
                continue
            s.clamp_(min=_FLOOR_BITS)
            if block is not None:
                eg = torch.mul(s, gamma, out=buf_g[:n, :w])
                if g_floor is not None:
                    eg.clamp_(min=g_floor)
                block[i : i + n, bj] = eg.exp2_().view(n, -1, BLOCK).sum(dim=2)
            total[i : i + n] += s.exp2_().sum(dim=1)
    if half_power is not None:
        ref *= 2.0  # the reference was taken in half bits
    ref /= LOG2E  # nats
    lse = total.log_().add_(ref)
    block_log = None
    bad = ~torch.isfinite(lse)
    if block is not None:
        block_log = block.log_().add_(gamma * ref[:, None])
        bad |= torch.isposinf(block_log).any(dim=1) | torch.isnan(block_log).any(dim=1)
    if bool(bad.any()):  # a reference far below the maximum: exact per-tile maxima
        rows = bad.nonzero()[:, 0]
        lse_b, bl_b = _normalisers_exact(q_aug[rows], kT, gamma, chunk_keys)
        lse[rows] = lse_b
        if block_log is not None:
            block_log[rows] = bl_b
    return lse, block_log


def _rel_block_masses(block_log: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Block masses relative to each row's largest, float32, and that largest (P,).

    Relative log-masses are clamped at -80 before ``exp`` (float32's slow denormal path
    starts near -87); a block that far below the best one weighs at most 1e-35 of it.
    """
    mx = block_log.amax(dim=1)
    return (block_log - mx[:, None]).clamp_(min=-80.0).exp_(), mx


def block_lse(block_log: torch.Tensor) -> torch.Tensor:
    """``logsumexp`` over each row's blocks (P,), float64 (computed in float32)."""
    w, mx = _rel_block_masses(block_log)
    return w.sum(dim=1, dtype=torch.float64).log_() + mx.double()


def block_cdf(block_log: torch.Tensor) -> torch.Tensor:
    """Flattened per-row block CDFs, offset by the row: row r spans (r, r + 1].

    Args:
        block_log: (P, B) block log-masses.

    Returns:
        (P * B,) float64, monotone (for one ``searchsorted`` over all rows).
    """
    p = block_log.shape[0]
    w, _ = _rel_block_masses(block_log)
    cdf = torch.cumsum(w, dim=1, dtype=torch.float64)
    cdf /= cdf[:, -1:].clone()
    cdf += torch.arange(p, device=w.device, dtype=torch.float64)[:, None]
    return cdf.reshape(-1)


def sample_blocks(
    flat_cdf: torch.Tensor, n_blocks: int, rows: torch.Tensor, generator: torch.Generator
) -> torch.Tensor:
    """Draw one block per requested row with probability proportional to its mass.

    Args:
        flat_cdf: (P * B,) from :func:`block_cdf`.
        n_blocks: B.
        rows: (N,) long row (pixel) index of each draw.
        generator: torch generator (any device).

    Returns:
        (N,) long block index per draw.
    """
    nb = n_blocks
    r = torch.rand(
        rows.shape[0], generator=generator, device=generator.device, dtype=torch.float64
    )
    r = r.to(flat_cdf.device)
    target = rows.to(torch.float64) + r.clamp(1e-12, 1 - 1e-12)
    idx = torch.searchsorted(flat_cdf, target)
    idx = torch.minimum(idx, rows * nb + (nb - 1))
    idx = torch.maximum(idx, rows * nb)
    return idx - rows * nb


def sample_in_blocks(
    queries: torch.Tensor,
    keys_aug: torch.Tensor,
    blocks: torch.Tensor,
    gamma: float,
    generator: torch.Generator,
    chunk: int = 8192,
) -> torch.Tensor:
    """Draw a key inside each chosen block with probability proportional to ``exp(gamma q.k)``.

    Args:
        queries: (N, E) the query of each draw.
        keys_aug: (M_pad, E + 1) augmented keys.
        blocks: (N,) long block per draw.
        gamma: sharpening exponent.
        generator: torch generator.

    Returns:
        (N,) long key index per draw (in ``[0, M)``; padded keys have probability 0).

    On the CPU with Numba one fused loop per draw (``kernels.sample_in_blocks_kernel``); the
    torch path (CUDA, or without Numba) draws the same keys up to float rounding at ties.
    """
    n, e = queries.shape
    kb = keys_aug.view(-1, BLOCK, e + 1)
    out = torch.empty(n, dtype=torch.long, device=queries.device)
    u = torch.rand(n, generator=generator, device=generator.device, dtype=torch.float64)
    u = u.to(device=queries.device, dtype=queries.dtype)
    if sample_in_blocks_kernel is not None and queries.device.type == "cpu":
        sample_in_blocks_kernel(
            queries.float().contiguous().numpy(), keys_aug.float().contiguous().numpy(),
            blocks.contiguous().numpy(), float(gamma), u.float().numpy(), out.numpy(),
        )  # fmt: skip
        return out
    for i in range(0, n, chunk):
        q = torch.cat([queries[i : i + chunk], queries.new_ones(min(chunk, n - i), 1)], dim=1)
        s = torch.bmm(kb[blocks[i : i + chunk]], q[:, :, None])[:, :, 0] * gamma  # (n', BLOCK)
        w = s.sub_(s.amax(dim=1, keepdim=True)).clamp_(min=-87.0).exp_()  # no exp slow path
        cdf = torch.cumsum(w, dim=1)
        k = (cdf < u[i : i + chunk, None] * cdf[:, -1:]).sum(dim=1).clamp_max(BLOCK - 1)
        out[i : i + chunk] = blocks[i : i + chunk] * BLOCK + k
    return out
