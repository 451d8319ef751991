"""Tiled normalisers against ``torch.logsumexp`` at every sharpness, and their exact fallback."""

import math

import pytest
import torch

from surfemb_core.pose.distributions import (
    BLOCK,
    EXP_FLOOR,
    REF_STRIDE,
    augment_keys,
    normalisers,
)


def _problem(scale: float, p: int = 70, m: int = 3000, e: int = 12, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    q = torch.randn(p, e, generator=g, dtype=torch.float64)
    q = q / q.norm(dim=1, keepdim=True) * scale
    k = torch.randn(m, e, generator=g, dtype=torch.float64)
    k = k / k.norm(dim=1, keepdim=True)
    return q, k


def _reference(q: torch.Tensor, k: torch.Tensor, gamma: float):
    """Plain float64 logsumexp over all keys and over each block of BLOCK keys."""
    logits = q @ k.T  # (P, M)
    m_pad = -(-k.shape[0] // BLOCK) * BLOCK
    padded = torch.full((q.shape[0], m_pad), -math.inf, dtype=q.dtype)
    padded[:, : k.shape[0]] = logits * gamma
    return torch.logsumexp(logits, dim=1), torch.logsumexp(padded.view(q.shape[0], -1, BLOCK), 2)


@pytest.mark.parametrize("gamma", [1.5, 0.5, 1.0, 1.2, 2.0])
@pytest.mark.parametrize("scale", [1.0, 20.0, 80.0, 300.0])
def test_normalisers_match_logsumexp(scale, gamma):
    """lse to float32 precision at any query scale (sharp distributions put most logits far
    below the maximum, where exp is clamped); blocks within 40 nats of the best one exact.
    The tiles take exp2 of logits in bits; gamma 2 also clamps the sharpened logits above
    float32's denormal range."""
    q, k = _problem(scale)
    lse_ref, bl_ref = _reference(q, k, gamma)
    lse, bl = normalisers(q.float(), augment_keys(k.float()), gamma, chunk_pixels=16,
                          chunk_keys=1024)  # fmt: skip
    assert torch.allclose(lse.double(), lse_ref, rtol=0, atol=2e-6 * max(1.0, scale))
    # exact within 40 nats of the best block (within gamma * |EXP_FLOOR| - 15 for a small
    # gamma: below that, keys are clamped)
    window = min(40.0, -gamma * EXP_FLOOR - 15.0)
    near = bl_ref >= bl_ref.amax(dim=1, keepdim=True) - window
    assert torch.allclose(bl.double()[near], bl_ref[near], rtol=0, atol=4e-6 * max(1.0, scale))
    # far blocks stay far: 30 nats below the best block (for a small gamma, where the clamp
    # gamma * EXP_FLOOR lifts them, below the window)
    far = min(30.0, window - 1.0)
    assert bool((bl.double()[~near] <= bl_ref.amax(dim=1, keepdim=True).expand_as(bl)[~near]
                 - far).all())  # fmt: skip
    lse_only, none = normalisers(q.float(), augment_keys(k.float()), None, 16, 1024)
    assert none is None and torch.allclose(lse_only, lse, rtol=0, atol=2e-6 * max(1.0, scale))


@pytest.mark.parametrize("gamma", [None, 0.5, 1.0, 1.5])
@pytest.mark.parametrize("scale", [1.0, 80.0])
def test_compiled_exp_sums_equal_torch(scale, gamma, monkeypatch):
    """The compiled tile pass (polynomial 2^x) gives torch's exp2 values: lse to 1e-6
    relative, the block masses to 2e-6 relative where above the clamp; pixels and keys not
    multiples of the tile (a short last tile of each)."""
    from surfemb_core.pose import distributions as D

    if D.exp_sums_kernel is None:
        pytest.skip("numba not installed")
    q, k = _problem(scale, p=37, m=2500)
    qf, ka = q.float(), augment_keys(k.float())
    lse, bl = normalisers(qf, ka, gamma, chunk_pixels=16, chunk_keys=1024)
    monkeypatch.setattr(D, "exp_sums_kernel", None)
    lse_t, bl_t = normalisers(qf, ka, gamma, chunk_pixels=16, chunk_keys=1024)
    assert torch.allclose(lse, lse_t, rtol=0, atol=1e-6 * max(1.0, scale))
    if gamma is None:
        assert bl is None and bl_t is None
        return
    # relative agreement of the block masses that are not clamped (log-mass above the floor)
    live = bl_t > bl_t.amax(dim=1, keepdim=True) + gamma * EXP_FLOOR + 10
    assert live.any(dim=1).all()
    assert torch.allclose(bl[live], bl_t[live], rtol=0, atol=2e-6 * max(1.0, scale))


def test_normalisers_fall_back_when_the_reference_misses_the_maximum():
    """A key off the reference grid that dominates by more than the float range: the rows it
    overflows are recomputed exactly, the others keep the one-pass values."""
    q, k = _problem(5.0, p=40, m=2000)
    hot = 7  # not a multiple of REF_STRIDE: the reference logit never sees it
    assert hot % REF_STRIDE != 0
    k[hot] = q[3] / q[3].norm() * 30.0  # logit 150 for pixel 3, ~ +-150 for the others
    lse_ref, bl_ref = _reference(q, k, 1.5)
    lse, bl = normalisers(q.float(), augment_keys(k.float()), 1.5, 16, 512)
    assert torch.isfinite(lse).all() and torch.isfinite(bl[3]).all()
    assert abs(float(lse[3]) - float(lse_ref[3])) < 1e-4
    near = bl_ref[3] >= bl_ref[3].max() - 40
    assert torch.allclose(bl[3].double()[near], bl_ref[3][near], atol=1e-4)


def test_block_cdf_and_lse_match_float64():
    """The sampler's block CDFs and block logsumexp (float32 inside) against float64, with
    spreads of hundreds of nats between a row's blocks (sharp distributions)."""
    from surfemb_core.pose.distributions import block_cdf, block_lse

    g = torch.Generator().manual_seed(0)
    bl = torch.randn(50, 300, generator=g) * 60 + torch.randn(50, 1, generator=g) * 1000
    assert torch.allclose(block_lse(bl), torch.logsumexp(bl.double(), dim=1), rtol=0, atol=1e-4)
    w = torch.softmax(bl.double(), dim=1)
    cdf = torch.cumsum(w, dim=1)
    ref = (cdf / cdf[:, -1:] + torch.arange(50, dtype=torch.float64)[:, None]).reshape(-1)
    got = block_cdf(bl)
    assert got.dtype == torch.float64 and float((got - ref).abs().max()) < 1e-6
    assert bool((got[1:] >= got[:-1]).all())


@pytest.mark.parametrize("scale", [1.0, 20.0])
def test_compiled_in_block_sampling_equals_torch(scale, monkeypatch):
    """The fused per-draw loop picks the key torch's batched path picks for the same uniforms
    (up to float rounding at a CDF step), padded keys never."""
    from surfemb_core.pose import distributions as D

    if D.sample_in_blocks_kernel is None:
        pytest.skip("numba not installed")
    q, k = _problem(scale, p=200, m=1000)  # 1000 keys: the last block is partly padding
    ka = augment_keys(k.float())
    g = torch.Generator().manual_seed(5)
    blocks = torch.randint(0, ka.shape[0] // BLOCK, (5000,), generator=g)
    rows = torch.randint(0, q.shape[0], (5000,), generator=g)
    fast = D.sample_in_blocks(q.float()[rows], ka, blocks, 1.5, torch.Generator().manual_seed(1))
    monkeypatch.setattr(D, "sample_in_blocks_kernel", None)
    ref = D.sample_in_blocks(q.float()[rows], ka, blocks, 1.5, torch.Generator().manual_seed(1))
    assert bool((fast // BLOCK == blocks).all()) and int(fast.max()) < k.shape[0]
    assert float((fast != ref).float().mean()) < 2e-3


@pytest.mark.parametrize("power", [0, 1, 2, 3])
def test_exp_sums_kernel_against_numpy(power):
    """The compiled tile pass against float64 NumPy on a tiny tile: the clamp at ``lo``, the
    row sums of ``h^2`` (``h`` for power 0), the block sums of ``h^power``, and ``inf`` for a
    row with a logit above ``hi``."""
    import numpy as np

    from surfemb_core.pose.kernels import exp_sums_kernel

    if exp_sums_kernel is None:
        pytest.skip("numba not installed")
    rng = np.random.default_rng(power)
    s = rng.uniform(-60.0, 8.0, size=(5, 128)).astype(np.float32)
    s[4, 77] = 45.0  # above hi
    s[1, 3] = -128.3  # below lo: unclamped, the exponent bits of 2^n would wrap to -inf
    lo, hi = -41.0, 40.0
    total = np.full(5, 0.5, np.float32)  # accumulated into
    block = np.zeros((5, 3), np.float32)
    exp_sums_kernel(s, lo, hi, power, total, block, 1)
    h = 2.0 ** np.clip(s.astype(np.float64), lo, hi)
    want_total = 0.5 + (h if power == 0 else h * h).sum(axis=1)
    assert np.allclose(total[:4], want_total[:4], rtol=2e-6, atol=0)
    assert np.isposinf(total[4])
    if power > 0:
        want_block = (h**power).reshape(5, 2, 64).sum(axis=2)
        assert np.allclose(block[:, 1:], want_block, rtol=2e-6, atol=0)
        assert (block[:, 0] == 0).all()
