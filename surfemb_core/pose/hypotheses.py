"""Pose hypotheses: sample 4 correspondences from ``(Pr(u) p(c|u))^gamma``, P3P, prune."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from surfemb_core.pose.config import EstimatorConfig
from surfemb_core.pose.distributions import (
    block_cdf,
    block_lse,
    sample_blocks,
    sample_in_blocks,
)
from surfemb_core.pose.p3p import p4p_select


@dataclass(frozen=True)
class Candidates:
    """Surviving hypotheses in draw order (internal stage boundary).

    Attributes:
        R: (N, 3, 3) float64 rotations object -> camera.
        t: (N, 3) float64 translations, mm.
        n_sampled: correspondence sets drawn.
        n_pruned: rule -> number removed (``span``, ``p3p``, ``depth``, ``facing``).
        n_survived: survivors before the ``max_scored`` cut.
    """

    R: torch.Tensor
    t: torch.Tensor
    n_sampled: int
    n_pruned: dict[str, int]
    n_survived: int


class CorrespondenceSampler:
    """Draws (pixel, surface point) pairs with probability ``∝ (Pr(u) p(c|u))^gamma``.

    The pixel marginal is ``Pr(u)^gamma sum_c p(c|u)^gamma
    = exp(gamma log Pr(u) + lse_gamma(u) - gamma lse(u))``; the point is then drawn from
    ``p(c|u)^gamma`` by block and within the block. Exact, without the pixel x point table.

    Args:
        log_prob_mask: (P,) log mask probability of the candidate pixels.
        queries: (P, E) their queries.
        lse: (P,) softmax normalisers.
        block_log: (P, B) sharpened block log-masses (from ``normalisers``).
        keys_aug: (M_pad, E + 1) augmented keys.
        gamma: sharpening exponent.
    """

    def __init__(
        self,
        log_prob_mask: torch.Tensor,
        queries: torch.Tensor,
        lse: torch.Tensor,
        block_log: torch.Tensor,
        keys_aug: torch.Tensor,
        gamma: float,
    ):
        lse_g = block_lse(block_log)
        logw = gamma * log_prob_mask + lse_g - gamma * lse
        self.pixel_w = torch.softmax(logw.to(torch.float64), dim=0)
        self.flat_cdf = block_cdf(block_log)
        self.n_blocks = block_log.shape[1]
        self.queries = queries
        self.keys_aug = keys_aug
        self.gamma = gamma

    def draw(self, n: int, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Draw ``n`` pairs.

        Returns:
            rows: (n,) long index into the P candidate pixels.
            points: (n,) long surface sample index.
        """
        w = self.pixel_w.to(generator.device)
        rows = torch.multinomial(w, n, replacement=True, generator=generator)
        rows = rows.to(self.queries.device)
        blocks = sample_blocks(self.flat_cdf, self.n_blocks, rows, generator)
        pts = sample_in_blocks(self.queries[rows], self.keys_aug, blocks, self.gamma, generator)
        return rows, pts


@dataclass(frozen=True)
class P3PRequest:
    """Correspondence sets that passed the span rule, ready for P3P (internal stage boundary).

    Attributes:
        bearings: (n, 4, 3) float64 camera-frame bearing vectors.
        obj_pts: (n, 4, 3) float64 object points, mm.
        obj_normals: (n, 4, 3) float64 object normals.
        n_drawn: sets drawn (before the span rule).
        n_span: sets removed by the span rule.
    """

    bearings: torch.Tensor
    obj_pts: torch.Tensor
    obj_normals: torch.Tensor
    n_drawn: int
    n_span: int


def p3p_request(
    pix_xy: torch.Tensor,
    obj_pts: torch.Tensor,
    obj_normals: torch.Tensor,
    K: torch.Tensor,
    side: int,
    cfg: EstimatorConfig,
    span_side: float | None = None,
) -> P3PRequest:
    """The span rule (SPEC section 4) and the bearings of the surviving sets.

    Args: see :func:`make_hypotheses`.
    """
    n = pix_xy.shape[0]
    # Rule 1: the three P3P image points must be spread out.
    d01 = (pix_xy[:, 0] - pix_xy[:, 1]).norm(dim=-1)
    d02 = (pix_xy[:, 0] - pix_xy[:, 2]).norm(dim=-1)
    d12 = (pix_xy[:, 1] - pix_xy[:, 2]).norm(dim=-1)
    span_side = side if span_side is None else span_side
    keep = torch.minimum(torch.minimum(d01, d02), d12) >= cfg.min_span * span_side
    pix_xy, obj_pts, obj_normals = pix_xy[keep], obj_pts[keep], obj_normals[keep]
    homog = torch.cat([pix_xy, torch.ones_like(pix_xy[..., :1])], dim=-1)
    bearings = homog @ torch.linalg.inv(K).T
    return P3PRequest(bearings, obj_pts, obj_normals, n, int(n - keep.sum()))


def prune_solutions(
    req: P3PRequest,
    R: torch.Tensor,
    t: torch.Tensor,
    valid: torch.Tensor,
    K: torch.Tensor,
    side: int,
    diameter: float,
    cfg: EstimatorConfig,
    max_scored: int | None = None,
) -> Candidates:
    """The depth and facing rules on the P3P solutions ``p4p_select(req.bearings,
    req.obj_pts)`` (R (n, 3, 3), t (n, 3), valid (n,)); see :func:`make_hypotheses`."""
    pruned = {"span": req.n_span, "p3p": int((~valid).sum())}
    obj_pts, obj_normals = req.obj_pts, req.obj_normals
    R, t, obj_pts, obj_normals = R[valid], t[valid], obj_pts[valid], obj_normals[valid]
    # Rule 2: plausible depth.
    f = 0.5 * float(K[0, 0] + K[1, 1])
    near, far = cfg.depth_range
    z = t[:, 2]
    keep = (z >= f * diameter / (side * near)) & (z <= f * diameter / (side * far))
    pruned["depth"] = int((~keep).sum())
    R, t, obj_pts, obj_normals = R[keep], t[keep], obj_pts[keep], obj_normals[keep]
    # Rule 3: the three P3P points face the camera.
    if cfg.prune_facing:
        x_cam = (R[:, None] @ obj_pts[:, :3, :, None])[..., 0] + t[:, None]
        n_cam = (R[:, None] @ obj_normals[:, :3, :, None])[..., 0]
        keep = ((x_cam * n_cam).sum(-1) < 0).all(dim=1)
        pruned["facing"] = int((~keep).sum())
        R, t = R[keep], t[keep]
    else:
        pruned["facing"] = 0
    n_survived = int(R.shape[0])
    cap = cfg.max_scored if max_scored is None else max_scored
    return Candidates(R[:cap], t[:cap], req.n_drawn, pruned, n_survived)


def make_hypotheses(
    pix_xy: torch.Tensor,
    obj_pts: torch.Tensor,
    obj_normals: torch.Tensor,
    K: torch.Tensor,
    side: int,
    diameter: float,
    cfg: EstimatorConfig,
    span_side: float | None = None,
    max_scored: int | None = None,
) -> Candidates:
    """P3P (fourth point disambiguates) and the three pruning rules of SPEC section 4.

    :func:`p3p_request`, :func:`surfemb_core.pose.p3p.p4p_select`, :func:`prune_solutions`
    (``PoseEstimator.estimate_batch`` solves the requests of several crops in one call).

    Args:
        pix_xy: (N, 4, 2) float64 image points (downsampled crop pixels).
        obj_pts: (N, 4, 3) float64 object points, mm.
        obj_normals: (N, 4, 3) float64 object normals.
        K: (3, 3) float64 downsampled intrinsics (tensor, same device).
        side: downsampled crop side, pixels (depth rule).
        diameter: object diameter, mm.
        cfg: estimator settings.
        span_side: the length the span rule is relative to (default ``side``; the estimator
            passes the extent of the sampled mask region when ``cfg.span_of_mask``).
        max_scored: keep at most this many survivors (default ``cfg.max_scored``).

    Returns:
        The survivors in draw order, at most ``max_scored``.
    """
    req = p3p_request(pix_xy, obj_pts, obj_normals, K, side, cfg, span_side)
    R, t, valid = p4p_select(req.bearings, req.obj_pts)
    return prune_solutions(req, R, t, valid, K, side, diameter, cfg, max_scored)
