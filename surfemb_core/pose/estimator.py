"""The pose estimator: from one crop's mask logits and queries to a pose (SPEC section 4).

Stages (each timed in ``PoseEstimate.timings``):

1. ``prepare``: checks, ``downsample x`` average pooling of queries and mask logits,
   intrinsics scaled about the pixel-area corner, mask log-probabilities max-pooled.
2. ``normalisers``: per-pixel softmax normalisers and sharpened block masses of the pixels
   whose mask probability is at least ``min_mask_prob`` (tiled; no pixel x point table).
3. ``sampling``: sets of 4 correspondences from ``(Pr(u) p(c|u))^gamma``, ``sampling_chunk``
   sets at a time, until ``max_scored`` survived or ``n_samples`` were drawn.
4. ``p3p``: batched closed-form P3P, the fourth correspondence picks the solution; pruning.
5. ``scoring``: point z-buffer of a surface subset, ``s = s_M / log 2 + s_C / log |S|``.
6. ``refine``: BFGS on the visible surface's correspondence log-likelihood (full resolution):
   the top ``refine_top_k`` distinct hypotheses are refined, the best by ``refine_select``
   (the score re-evaluated at the refined pose) is refined once more with its visible surface
   re-selected and more points.
7. ``depth``: with a depth crop, shift along the viewing ray to match the sensor.

``estimate_batch`` runs the stages per crop but computes the normalisers of all crops that
share a surface in one tiled pass, and may run the per-crop stages in worker threads.
"""

from __future__ import annotations

import contextlib
import logging
import math
import time
from collections.abc import Generator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from surfemb_core.errors import ConfigError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import rotation_angle
from surfemb_core.pose.config import EstimatorConfig
from surfemb_core.pose.depth import adjust_depth
from surfemb_core.pose.distributions import augment_keys, normalisers
from surfemb_core.pose.hypotheses import (
    Candidates,
    CorrespondenceSampler,
    P3PRequest,
    p3p_request,
    prune_solutions,
)
from surfemb_core.pose.kernels import warm_up_kernels
from surfemb_core.pose.outline import outline_distance
from surfemb_core.pose.p3p import p4p_select
from surfemb_core.pose.refine import refine_pose, refinement_image
from surfemb_core.pose.scoring import (
    ZBUFFER_CHUNK,
    ZPoints,
    corr_scores,
    mask_scores,
    neighbour_table,
    zbuffer,
    zpoints_indices,
)
from surfemb_core.pose.types import CropObservation, ObjectSurface, PoseEstimate, PoseHypotheses

logger = logging.getLogger(__name__)


def downsample_intrinsics(K: np.ndarray, factor: int) -> np.ndarray:
    """Intrinsics of an image average-pooled by ``factor`` (scaled about the pixel-area corner).

    Args:
        K: (3, 3) intrinsics, pixel centres at integer coordinates.
        factor: pooling factor.

    Returns:
        (3, 3) float64 intrinsics of the pooled image (its pixel centres at integers).
    """
    K = np.array(K, dtype=np.float64)
    K[:2, 2] += 0.5
    K[:2] /= factor
    K[:2, 2] -= 0.5
    return K


class _Timer:
    """Wall-clock and process-CPU seconds per stage."""

    def __init__(self, device: torch.device):
        self.sync = device.type == "cuda"
        self.t = time.perf_counter()
        self.c = time.process_time()
        self.times: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def lap(self, name: str) -> None:
        if self.sync:
            torch.cuda.synchronize()
        now, cnow = time.perf_counter(), time.process_time()
        self.times[name] = self.times.get(name, 0.0) + now - self.t
        self.cpu[name] = self.cpu.get(name, 0.0) + cnow - self.c
        self.t, self.c = now, cnow

    def finish(self) -> None:
        self.times["total"] = sum(v for k, v in self.times.items() if k != "total")
        self.cpu["total"] = sum(v for k, v in self.cpu.items() if k != "total")

    def add(self, name: str, wall: float, cpu: float) -> None:
        """Book time measured elsewhere (a stage shared by a batch of crops)."""
        self.times[name] = self.times.get(name, 0.0) + wall
        self.cpu[name] = self.cpu.get(name, 0.0) + cpu
        self.t, self.c = time.perf_counter(), time.process_time()


Prior = Pose | Sequence[Pose] | None


def _as_priors(prior: Prior) -> list[Pose]:
    if prior is None:
        return []
    if isinstance(prior, Pose):
        return [prior]
    out = list(prior)
    for p in out:
        if not isinstance(p, Pose):
            raise ShapeError(f"prior must be a Pose or a sequence of Poses, got {type(p)}")
    return out


def crop_generators(generator: torch.Generator | None, n: int) -> list[torch.Generator]:
    """The per-crop generators ``estimate_batch`` derives from one generator.

    ``estimate_batch(obs, surfaces, g)[i]`` equals ``estimate(obs[i], surfaces[i], gens[i])``
    with ``gens = crop_generators(g_copy, len(obs))`` and ``g_copy`` a generator in the same
    state as ``g``: one 63-bit seed per crop is drawn from ``generator`` (on its device).

    Args:
        generator: source generator (None: a CPU generator seeded with 0).
        n: number of crops.

    Returns:
        n fresh generators on the source generator's device.
    """
    if generator is None:
        generator = torch.Generator().manual_seed(0)
    seeds = torch.randint(
        0, 2**63 - 1, (n,), generator=generator, device=generator.device, dtype=torch.int64
    ).tolist()
    return [torch.Generator(device=generator.device).manual_seed(int(s)) for s in seeds]


@dataclass
class _Prepared:
    """One crop after ``prepare`` (internal)."""

    obs: CropObservation
    surface: ObjectSurface
    timer: _Timer
    mask: torch.Tensor  # (H, W) logits
    queries: torch.Tensor  # (H, W, E)
    q_ds: torch.Tensor  # (h, w, E)
    h: int
    w: int
    K_ds: np.ndarray
    depth_side: float  # crop side in working pixels (the depth rule's s)
    log_pos: torch.Tensor  # (h, w)
    log_pos_mp: torch.Tensor
    log_neg_mp: torch.Tensor
    prob: torch.Tensor  # (h * w,)
    cand: torch.Tensor  # (P,) long candidate pixels
    points: torch.Tensor
    normals: torch.Tensor
    keys: torch.Tensor
    hsub: torch.Tensor | None  # hypothesis key subset (indices) or None
    keys_aug: torch.Tensor  # augmented hypothesis keys
    lse_corr: float  # log(M / m) of the subset


class _Scorer:
    """Scores poses of one crop: ``s = s_M / log 2 + s_C / log |S|`` (internal)."""

    def __init__(
        self,
        est: PoseEstimator,
        pc: _Prepared,
        lse: torch.Tensor,
        generator,
        corr_ub: torch.Tensor | None = None,
    ):
        cfg = est.config
        self.cfg = cfg
        M = pc.points.shape[0]
        self.M = M
        self.pc = pc
        self.lse = lse
        area = float(pc.prob.sum())
        n_dec = int(
            min(M, max(cfg.min_score_points, math.ceil(cfg.score_points_per_pixel * 2 * area)))
        )
        dev = pc.points.device
        # with a hypothesis key subset the scoring points are drawn from it, so that the
        # sampling blocks (over the subset) bound every scoring key (_corr_upper_bounds)
        pool = M if pc.hsub is None else pc.hsub.numel()
        n_dec = min(n_dec, pool)
        if n_dec < pool:
            sub = torch.randperm(pool, generator=generator, device=generator.device)[:n_dec]
            sub = sub.to(dev)
        else:
            sub = torch.arange(pool, device=dev)
        if pc.hsub is not None:
            sub = pc.hsub[sub]
        self.pts_dec = pc.points[sub]
        self.keys_score = torch.cat([pc.keys[sub], pc.keys.new_ones(n_dec, 1)], dim=1)
        self.K_ds_f = torch.from_numpy(pc.K_ds).to(dev).float()
        self.zpoints = ZPoints.of(self.pts_dec) if n_dec <= 65536 else None
        if cfg.exact_background_normalisers or cfg.background_norm_keys >= M:
            self.keys_bg, self.bg_corr = augment_keys(pc.keys), 0.0
        else:
            bsub = torch.linspace(0, M - 1, cfg.background_norm_keys, device=dev).round().long()
            self.keys_bg = augment_keys(pc.keys[bsub])
            self.bg_corr = math.log(M / cfg.background_norm_keys)
        self.q_flat = pc.q_ds.reshape(-1, pc.q_ds.shape[2])
        self.nbr = None
        self.corr_ub = None if corr_ub is None else corr_ub.view(-1)

    def zbuffers(
        self, R: torch.Tensor, t: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Z-buffers of poses (B, 3, 3), (B, 3) and their ``s_M``, a cache-sized chunk at a time.

        Returns:
            idx: (B, h * w) int32 nearest point per pixel (-1 empty); s_m: (B,) nats;
            covered: (B,) bool, the pose covers at least one pixel; c_ub: (B,) upper bound of
            ``s_C`` (the mean of the per-pixel bounds over the covered pixels; 0 without them).
        """
        pc = self.pc
        nh = R.shape[0]
        idx = torch.empty(nh, pc.h * pc.w, dtype=torch.int32, device=R.device)
        s_m = torch.empty(nh, device=R.device)
        c_ub = torch.zeros(nh, device=R.device)
        covered = torch.empty(nh, dtype=torch.bool, device=R.device)
        log_pos = pc.log_pos_mp.reshape(-1)
        log_neg = pc.log_neg_mp.reshape(-1)
        for i in range(0, nh, ZBUFFER_CHUNK):
            j = min(nh, i + ZBUFFER_CHUNK)
            if self.zpoints is None:  # more than 65,536 scoring points: 32-bit depths
                part = zbuffer(R[i:j], t[i:j], self.pts_dec, self.K_ds_f, pc.h, pc.w)[0].int()
            else:
                part = zpoints_indices(R[i:j], t[i:j], self.zpoints, self.K_ds_f, pc.h, pc.w)
            idx[i:j] = part
            cov = part >= 0
            s_m[i:j] = mask_scores(cov, log_pos, log_neg)
            cnt = cov.sum(dim=1)
            covered[i:j] = cnt > 0
            if self.corr_ub is not None:
                c_ub[i:j] = (cov.float() @ self.corr_ub) / cnt.clamp_min(1)
        return idx, s_m, covered, c_ub

    def corr(self, idx: torch.Tensor) -> torch.Tensor:
        """``s_C`` of the hypotheses with z-buffers ``idx`` (B, h * w)."""
        pc, cfg = self.pc, self.cfg
        pool = cfg.mask_max_pool
        cov = (idx >= 0).any(dim=0).view(1, 1, pc.h, pc.w).float()
        if pool > 1:
            cov = F.max_pool2d(cov, pool, 1, pool // 2)
        need = ((cov.view(-1) > 0) & torch.isnan(self.lse)).nonzero()[:, 0]
        if need.numel() > 0 or self.nbr is None:
            if need.numel() > 0:
                # background pixels (mask probability < min_mask_prob): estimated from an
                # even key subset unless exact_background_normalisers
                self.lse[need], _ = normalisers(
                    self.q_flat[need], self.keys_bg, None, cfg.chunk_pixels, cfg.chunk_keys
                )
                self.lse[need] += self.bg_corr
            self.nbr = neighbour_table(
                pc.q_ds, torch.nan_to_num(self.lse, nan=0.0).view(pc.h, pc.w), pool
            )
        return corr_scores(idx, self.keys_score, self.nbr)

    def total(self, s_m: torch.Tensor, s_c: torch.Tensor) -> torch.Tensor:
        return s_m / math.log(2.0) + s_c / math.log(self.M)

    def rescore(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """Total scores (B,) float64 of poses (B, 3, 3), (B, 3) (every one scored)."""
        dev = self.pc.points.device
        Rt = torch.as_tensor(R, device=dev).float()
        tt = torch.as_tensor(t, device=dev).float()
        idx, s_m, covered, _ = self.zbuffers(Rt, tt)
        tot = self.total(s_m, self.corr(idx)).double()
        return torch.where(covered, tot, -math.inf).cpu().numpy()


# hypotheses of highest bound given s_C after each sampling chunk for the stopping rule
_STOP_CHECK_SCORED = 20


class _Pool:
    """The hypotheses of one crop as they are drawn: z-buffers, ``s_M``, bounds, ``s_C``.

    Hypotheses are added a sampling chunk at a time (:meth:`add`); :meth:`score` computes
    ``s_C`` of the pending ones in order of their upper bound until none can beat the best
    total (all of them with ``score_all``), so the best hypothesis is the same whether they
    arrive at once or in chunks (internal).
    """

    def __init__(self, scorer: _Scorer, capacity: int, cfg: EstimatorConfig, device):
        self.scorer = scorer
        self.cfg = cfg
        p = scorer.pc.h * scorer.pc.w
        self.idx = torch.empty(capacity, p, dtype=torch.int32, device=device)
        self.s_m = torch.empty(capacity, device=device)
        self.bound = torch.empty(capacity, device=device)
        self.s_c = torch.full((capacity,), math.nan, device=device)
        self.covered = torch.empty(capacity, dtype=torch.bool, device=device)
        self.R: list[torch.Tensor] = []  # float64 chunks
        self.t: list[torch.Tensor] = []
        self.n = 0
        self.best = -math.inf

    def add(self, R: torch.Tensor, t: torch.Tensor) -> None:
        """Z-buffer (k, 3, 3), (k, 3) float64 poses and append them."""
        k = R.shape[0]
        if k == 0:
            return
        a, b = self.n, self.n + k
        idx, s_m, cov, c_ub = self.scorer.zbuffers(R.float(), t.float())
        self.idx[a:b] = idx
        self.s_m[a:b] = s_m
        self.covered[a:b] = cov
        # upper bound of the total: s_C is at most the mean of its pixels' bounds (<= 0)
        bound = self.scorer.total(s_m, c_ub)
        self.bound[a:b] = torch.where(cov, bound, -math.inf)
        self.R.append(R)
        self.t.append(t)
        self.n = b

    def score(self, limit: int | None = None) -> None:
        """``s_C`` of the pending hypotheses that could still beat the best total.

        Args:
            limit: at most this many, those of highest bound (the best so far for the
                stopping rule, at a bounded cost); None: all that could win.
        """
        n, hb = self.n, self.cfg.hypothesis_batch
        pending = torch.isnan(self.s_c[:n]).nonzero()[:, 0]
        if pending.numel() == 0:
            return
        order = pending[torch.argsort(self.bound[pending], descending=True, stable=True)]
        if limit is not None:
            order, hb = order[:limit], limit
        for i in range(0, order.numel(), hb):
            sel = order[i : i + hb]
            if not self.cfg.score_all and float(self.bound[sel[0]]) <= self.best:
                break  # no later hypothesis can beat the best total score
            self.s_c[sel] = self.scorer.corr(self.idx[sel])
            tot = self.scorer.total(self.s_m[sel], self.s_c[sel])
            self.best = max(self.best, float(tot.max()))

    def support(self, diameter: float) -> int:
        """Hypotheses in the basin of the best scored one (``distinct_*`` of the config)."""
        tot = self.scorer.total(self.s_m[: self.n], self.s_c[: self.n])
        tot = torch.where(self.covered[: self.n], tot, -math.inf).nan_to_num(nan=-math.inf)
        i = int(torch.argmax(tot))
        if not math.isfinite(float(tot[i])):
            return 0
        R, t = torch.cat(self.R), torch.cat(self.t)
        cos = ((R[i][None] * R).sum(dim=(1, 2)) - 1.0) / 2.0
        same = (cos >= math.cos(math.radians(self.cfg.distinct_angle_deg))) & (
            (t - t[i]).norm(dim=1) < self.cfg.distinct_translation * diameter
        )
        return int(same.sum())


def _corr_upper_bounds(
    pc: _Prepared, lse_c: torch.Tensor, block_log: torch.Tensor, cfg: EstimatorConfig
) -> torch.Tensor:
    """Per-pixel upper bound (h, w) of the max-pooled ``log p(c_u | u)`` that ``s_C`` averages.

    No key's sharpened mass ``exp(gamma q.k)`` exceeds that of its block, so
    ``max_c q.k <= max_B block_log / gamma`` (nats; at most ``log(64) / gamma`` too high) and
    ``log p(c | u) <= max_B block_log / gamma - lse``; then max-pooled like the scores. Pixels
    without normalisers (outside the sampled region) get 0, the trivial bound. When the
    blocks cover a key subset only (``hypothesis_keys``), the scoring points are drawn from
    that subset (:class:`_Scorer`) and the normalisers are the subset's plus ``lse_corr``.
    """
    ub = torch.zeros(pc.h * pc.w, device=lse_c.device)
    # 1e-3 nats of margin for float32 rounding between this and the scoring's dot products
    ub[pc.cand] = (
        block_log.amax(dim=1) / cfg.gamma - (lse_c + pc.lse_corr) + 1e-3
    ).clamp_max_(0.0)
    ub = ub.view(1, 1, pc.h, pc.w)
    pool = cfg.mask_max_pool
    if pool > 1:
        ub = F.max_pool2d(ub, pool, 1, pool // 2)
    return ub.view(pc.h, pc.w)


def distinct_top(
    hyps: PoseHypotheses, k: int, angle_deg: float, translation: float
) -> list[int]:
    """Indices of the best ``k`` hypotheses that are pairwise distinct (greedy, best first).

    Two hypotheses are the same when their rotations differ by less than ``angle_deg`` and
    their translations by less than ``translation`` (mm). Only finite scores are considered.
    """
    # scored hypotheses come first (best first): stop at the first non-finite score
    fin = np.isfinite(hyps.score)
    n = len(fin) if fin.all() else int(np.argmin(fin))
    alive = np.ones(n, dtype=bool)
    keep: list[int] = []
    R, t = hyps.R_cam_obj[:n], hyps.t_cam_obj[:n]
    while len(keep) < k and alive.any():
        i = int(np.flatnonzero(alive)[0])
        keep.append(i)
        ang = np.degrees(rotation_angle(R[i][None], R))
        same = (ang < angle_deg) & (np.linalg.norm(t - t[i], axis=1) < translation)
        alive &= ~same
        alive[i] = False
    return keep


class PoseEstimator:
    """SurfEmb pose estimation from correspondence distributions.

    Args:
        config: estimator settings (validated).
        device: torch device for all tensor work (``"cpu"``, ``"cuda"``, ...).

    Example:
        >>> est = PoseEstimator(EstimatorConfig(), device="cpu")
        >>> res = est.estimate(obs, surface, torch.Generator().manual_seed(0))
        >>> res.pose.R_cam_obj, res.pose.t_cam_obj  # or res.failure when res.pose is None
        >>> res = est.estimate(obs_next, surface, gen, prior=res.pose)  # warm start (tracking)
    """

    def __init__(self, config: EstimatorConfig | None = None, device: str | torch.device = "cpu"):
        if config is None:
            config = EstimatorConfig()
        if not isinstance(config, EstimatorConfig):
            raise ConfigError(f"config must be an EstimatorConfig, got {type(config)}")
        self.config = config
        self.device = torch.device(device)
        if self.device.type == "cpu":
            warm_up_kernels()  # compile / load the CPU loops now, not in the first frame

    # ------------------------------------------------------------------ helpers
    def _tensor(self, x, dtype=torch.float32) -> torch.Tensor:
        if isinstance(x, torch.Tensor):
            return x.detach().to(self.device, dtype)
        return torch.as_tensor(np.asarray(x), dtype=dtype, device=self.device)

    def _fail(
        self, reason: str, timer: _Timer, hyps: PoseHypotheses | None = None
    ) -> PoseEstimate:
        timer.lap("fail")
        timer.finish()
        return PoseEstimate(
            pose=None,
            score=-math.inf,
            hypotheses=hyps if hyps is not None else PoseHypotheses.empty(),
            refined=False,
            failure=reason,
            timings=timer.times,
            cpu_timings=timer.cpu,
        )

    @contextlib.contextmanager
    def _threads(self):
        """Run with ``config.num_threads`` torch intra-op threads (restored afterwards)."""
        n = self.config.num_threads
        before = torch.get_num_threads()
        if n > 0 and n != before:
            torch.set_num_threads(n)
            try:
                yield
            finally:
                torch.set_num_threads(before)
        else:
            yield

    # ------------------------------------------------------------------ API
    def estimate(
        self,
        obs: CropObservation,
        surface: ObjectSurface,
        generator: torch.Generator | None = None,
        prior: Prior = None,
    ) -> PoseEstimate:
        """Estimate the pose of one object in one crop.

        Args:
            obs: the crop's mask logits (H, W), queries (H, W, E), ``K_crop`` and optional
                depth (H, W) mm.
            surface: the object's surface samples (M, 3) mm, normals, keys (M, E), diameter.
            generator: torch generator for all random draws (any device; None means a CPU
                generator seeded with 0). The same seed gives the same hypotheses, bit for bit,
                on the same device.
            prior: warm start: a ``Pose`` (or a sequence of them) in the camera frame, e.g.
                the previous frame's estimate. The prior poses join the hypotheses (unpruned)
                and at most ``prior_n_samples`` sets are drawn and ``prior_max_scored``
                sampled hypotheses scored beside them, so tracking costs less; a prior that
                no longer fits simply loses to the sampled hypotheses.

        Returns:
            A ``PoseEstimate``; ``pose`` is None and ``failure`` says why when the input has
            non-finite values, no pixel is likely object, or no hypothesis survives.

        Raises:
            ShapeError: the query and key dimensions differ, the crop is smaller than the
                downsampling factor, or ``prior`` is not a Pose / sequence of Poses.
        """
        priors = _as_priors(prior)
        with self._threads():
            pc = self._prepare(obs, surface)
            if isinstance(pc, PoseEstimate):
                return pc
            lse_c, block_log = normalisers(
                pc.q_ds.reshape(-1, pc.q_ds.shape[2])[pc.cand], pc.keys_aug, self.config.gamma,
                self.config.chunk_pixels, self.config.chunk_keys,
            )  # fmt: skip
            pc.timer.lap("normalisers")
            return self._finish(pc, lse_c, block_log, generator, priors)

    def estimate_batch(
        self,
        observations: Sequence[CropObservation],
        surfaces: Sequence[ObjectSurface],
        generator: torch.Generator | None = None,
        priors: Sequence[Prior] | None = None,
    ) -> list[PoseEstimate]:
        """Estimate poses for several crops (for example all detections of a frame).

        The softmax normalisers of all crops that share a surface object are computed in one
        tiled pass (each crop's pixels start a new tile, so every crop's values are those of
        :meth:`estimate`). With ``config.batch_workers`` = 1 the crops then run in lockstep
        and each round of sampling chunks is solved by one batched P3P call over all crops
        still sampling; with more workers the other stages run per crop in worker threads.
        Scoring and refinement stay per crop (their images differ in size and intrinsics).
        Each result equals ``estimate(observations[i], surfaces[i],
        crop_generators(generator, n)[i], priors[i])`` bit for bit (on CPU; tested).

        Args:
            observations: one observation per crop.
            surfaces: the object surface of each crop (same length).
            generator: source of the per-crop generators (:func:`crop_generators`): one
                seed per crop is drawn from it, whatever the number of workers.
            priors: optional warm-start prior per crop (a ``Pose``, a sequence of poses, or
                None), same length.

        Returns:
            One ``PoseEstimate`` per crop, in order.
        """
        n = len(observations)
        if len(surfaces) != n:
            raise ShapeError(f"{n} observations but {len(surfaces)} surfaces")
        if priors is None:
            priors = [None] * n
        if len(priors) != n:
            raise ShapeError(f"{n} observations but {len(priors)} priors")
        plist = [_as_priors(p) for p in priors]
        gens = crop_generators(generator, n)
        cfg = self.config
        with self._threads():
            preps = [self._prepare(o, s) for o, s in zip(observations, surfaces)]
            # one normaliser pass per surface: each crop's rows padded to whole tiles
            groups: dict[int, list[int]] = {}
            for i, pc in enumerate(preps):
                if isinstance(pc, _Prepared):
                    groups.setdefault(id(pc.surface), []).append(i)
            norms: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
            for members in groups.values():
                t0, c0 = time.perf_counter(), time.process_time()
                parts, spans, row = [], [], 0
                for i in members:
                    pc = preps[i]
                    q = pc.q_ds.reshape(-1, pc.q_ds.shape[2])[pc.cand]
                    pad = -q.shape[0] % cfg.chunk_pixels
                    parts += [q, q.new_zeros(pad, q.shape[1])]
                    spans.append((row, q.shape[0]))
                    row += q.shape[0] + pad
                ka = preps[members[0]].keys_aug
                lse_all, bl_all = normalisers(
                    torch.cat(parts), ka, cfg.gamma, cfg.chunk_pixels, cfg.chunk_keys
                )
                if self.device.type == "cuda":
                    torch.cuda.synchronize()
                wall = (time.perf_counter() - t0) / len(members)
                cpu = (time.process_time() - c0) / len(members)
                for i, (r0, m) in zip(members, spans):
                    norms[i] = (lse_all[r0 : r0 + m], bl_all[r0 : r0 + m])
                    preps[i].timer.add("normalisers", wall, cpu)

            def finish(i: int) -> PoseEstimate:
                pc = preps[i]
                if not isinstance(pc, _Prepared):
                    return pc
                if cfg.num_threads > 0:
                    torch.set_num_threads(cfg.num_threads)  # OpenMP count is per thread
                return self._finish(pc, *norms[i], gens[i], plist[i])

            if cfg.batch_workers > 1 and n > 1:
                with ThreadPoolExecutor(min(cfg.batch_workers, n)) as pool:
                    return list(pool.map(finish, range(n)))
            # one thread: the crops in lockstep, P3P batched across them
            ok = [i for i in range(n) if isinstance(preps[i], _Prepared)]
            done = self._finish_lockstep(
                [preps[i] for i in ok], [norms[i] for i in ok], [gens[i] for i in ok],
                [plist[i] for i in ok],
            )  # fmt: skip
            results: list[PoseEstimate] = list(preps)  # failures stay as they are
            for i, r in zip(ok, done):
                results[i] = r
            return results

    # ------------------------------------------------------------------ stages
    def _prepare(self, obs: CropObservation, surface: ObjectSurface) -> _Prepared | PoseEstimate:
        cfg = self.config
        timer = _Timer(self.device)
        if not isinstance(obs, CropObservation) or not isinstance(surface, ObjectSurface):
            raise ShapeError("estimate takes a CropObservation and an ObjectSurface")
        E = int(obs.queries.shape[2])
        if E != surface.emb_dim:
            raise ShapeError(
                f"query dimension {E} does not match the key dimension {surface.emb_dim}"
            )
        s = cfg.downsample
        if obs.height < s or obs.width < s:
            raise ShapeError(
                f"crop {obs.height}x{obs.width} is smaller than the downsampling factor {s}"
            )
        mask = self._tensor(obs.mask_logits)
        queries = self._tensor(obs.queries)
        if not bool(torch.isfinite(queries).all()):
            return self._fail("non-finite values in the query image", timer)
        if not bool(torch.isfinite(mask).all()):
            return self._fail("non-finite values in the mask logits", timer)
        points = self._tensor(surface.points)
        normals = self._tensor(surface.normals)
        keys = self._tensor(surface.keys)
        M = points.shape[0]

        # -- prepare: (window), downsample, pooled mask log-probabilities
        H, W = obs.height, obs.width
        K_work = np.array(obs.K_crop, dtype=np.float64)
        valid = None if obs.valid is None else self._tensor(obs.valid)
        if valid is not None:  # outside the image: never object
            mask = torch.where(valid > 0.5, mask, torch.full_like(mask, -30.0))
        q_work, m_work, v_work = queries, mask, valid
        depth_ref = float(max(H, W))
        if cfg.small_object_window:
            fg = (torch.sigmoid(mask) >= max(cfg.min_mask_prob, 1e-30)).nonzero()
            target = math.ceil(max(H, W) / s)  # working side at the default factor
            if fg.shape[0] > 0:
                ext = int((fg.max(dim=0).values - fg.min(dim=0).values).max()) + 1
                side = max(target, math.ceil(1.5 * ext))
                # the depth rule's reference side: the mask region as a detector box would be
                depth_ref = min(depth_ref, 1.5 * ext)
                if side * 1.0 < max(H, W) / 1.5:  # small object: a window at a finer factor
                    s = max(1, min(s, round(side / target)))
                    side = s * target  # the working image keeps the default side
                    cy, cx = fg.float().mean(dim=0).tolist()
                    y0 = int(min(max(0, round(cy - side / 2)), max(0, H - side)))
                    x0 = int(min(max(0, round(cx - side / 2)), max(0, W - side)))
                    q_work = queries[y0 : y0 + side, x0 : x0 + side]
                    m_work = mask[y0 : y0 + side, x0 : x0 + side]
                    if valid is not None:
                        v_work = valid[y0 : y0 + side, x0 : x0 + side]
                    K_work[0, 2] -= x0
                    K_work[1, 2] -= y0
        if s > 1:
            q_ds = F.avg_pool2d(q_work.permute(2, 0, 1)[None], s)[0].permute(1, 2, 0)
            m_ds = F.avg_pool2d(m_work[None, None], s)[0, 0]
        else:
            q_ds, m_ds = q_work, m_work
        q_ds = q_ds.contiguous()
        h, w = m_ds.shape
        pool = cfg.mask_max_pool
        log_pos = F.logsigmoid(m_ds)
        log_neg = F.logsigmoid(-m_ds)
        if pool > 1:
            log_pos_mp = F.max_pool2d(log_pos[None], pool, 1, pool // 2)[0]
            log_neg_mp = F.max_pool2d(log_neg[None], pool, 1, pool // 2)[0]
        else:
            log_pos_mp, log_neg_mp = log_pos, log_neg
        if v_work is not None:  # pixels mostly outside the image do not enter s_M
            v_ds = F.avg_pool2d(v_work[None, None], s)[0, 0] if s > 1 else v_work
            log_pos_mp = torch.where(v_ds >= 0.5, log_pos_mp, 0.0)
            log_neg_mp = torch.where(v_ds >= 0.5, log_neg_mp, 0.0)
        prob = torch.sigmoid(m_ds).reshape(-1)
        cand = (prob >= max(cfg.min_mask_prob, 1e-30)).nonzero()[:, 0]
        if cand.numel() == 0:
            timer.lap("prepare")
            return self._fail(
                f"no pixel has mask probability >= {cfg.min_mask_prob} (all background)", timer
            )
        m = cfg.hypothesis_keys
        if 0 < m < M:
            hsub = torch.linspace(0, M - 1, m, device=points.device).round().long()
            keys_aug = augment_keys(keys[hsub])
            lse_corr = math.log(M / m)
        else:
            hsub, keys_aug, lse_corr = None, augment_keys(keys), 0.0
        timer.lap("prepare")
        return _Prepared(
            obs, surface, timer, mask, queries, q_ds, h, w,
            downsample_intrinsics(K_work, s), depth_ref / s, log_pos, log_pos_mp, log_neg_mp,
            prob, cand,
            points, normals, keys, hsub, keys_aug, lse_corr,
        )  # fmt: skip

    def _finish(
        self,
        pc: _Prepared,
        lse_c: torch.Tensor,
        block_log: torch.Tensor,
        generator: torch.Generator | None,
        priors: list[Pose],
    ) -> PoseEstimate:
        """The stages after the normalisers for one crop, P3P solved here."""
        steps = self._finish_steps(pc, lse_c, block_log, generator, priors)
        try:
            req = next(steps)
            while True:
                req = steps.send(p4p_select(req.bearings, req.obj_pts))
        except StopIteration as done:
            return done.value

    def _finish_lockstep(
        self,
        preps: list[_Prepared],
        norms: list[tuple[torch.Tensor, torch.Tensor]],
        generators: list[torch.Generator],
        priors: list[list[Pose]],
    ) -> list[PoseEstimate]:
        """:meth:`_finish` of several crops in lockstep: each round's P3P requests of all
        crops still sampling are solved in one batched call (one set of kernels instead of
        one per crop); every crop's result equals its own :meth:`_finish` (P3P is row-wise).
        The shared P3P time is booked to the crops in proportion to their sets."""
        steps = [
            self._finish_steps(pc, *nm, g, pr)
            for pc, nm, g, pr in zip(preps, norms, generators, priors)
        ]
        out: list[PoseEstimate | None] = [None] * len(steps)
        pending: dict[int, P3PRequest] = {}

        def advance(i: int, value) -> None:
            try:
                pending[i] = steps[i].send(value)
            except StopIteration as done:
                out[i] = done.value

        for i in range(len(steps)):
            advance(i, None)
        while pending:
            ids = list(pending)
            reqs = [pending.pop(i) for i in ids]
            sizes = [int(r.bearings.shape[0]) for r in reqs]
            t0, c0 = time.perf_counter(), time.process_time()
            R, t, valid = p4p_select(
                torch.cat([r.bearings for r in reqs]), torch.cat([r.obj_pts for r in reqs])
            )
            if self.device.type == "cuda":
                torch.cuda.synchronize()
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            total = max(1, sum(sizes))
            parts = zip(R.split(sizes), t.split(sizes), valid.split(sizes))
            for i, n, sol in zip(ids, sizes, parts):
                preps[i].timer.add("p3p", wall * n / total, cpu * n / total)
                advance(i, sol)
        return out  # type: ignore[return-value]

    def _finish_steps(
        self,
        pc: _Prepared,
        lse_c: torch.Tensor,
        block_log: torch.Tensor,
        generator: torch.Generator | None,
        priors: list[Pose],
    ) -> Generator[P3PRequest, tuple[torch.Tensor, torch.Tensor, torch.Tensor], PoseEstimate]:
        """:meth:`_finish` as a generator: yields each sampling chunk's P3P request, takes
        ``p4p_select``'s (R, t, valid) of it, returns the estimate."""
        cfg = self.config
        timer = pc.timer
        dev = self.device
        if generator is None:
            generator = torch.Generator().manual_seed(0)
        h, w, cand = pc.h, pc.w, pc.cand
        E = pc.q_ds.shape[2]
        q_flat = pc.q_ds.reshape(-1, E)
        lse = torch.full((h * w,), math.nan, device=dev)
        lse[cand] = lse_c + pc.lse_corr
        surface = pc.surface
        diameter = surface.diameter
        pts_h = pc.points if pc.hsub is None else pc.points[pc.hsub]
        nrm_h = pc.normals if pc.hsub is None else pc.normals[pc.hsub]

        # -- sampling + P3P + pruning, in chunks until max_scored hypotheses survive
        n_samples, max_scored = cfg.n_samples, cfg.max_scored
        if priors:
            n_samples = min(n_samples, cfg.prior_n_samples)
            max_scored = min(max_scored, cfg.prior_max_scored)
        K_ds_t = torch.from_numpy(pc.K_ds).to(dev)
        chunk = n_samples if cfg.sampling_chunk == 0 else cfg.sampling_chunk
        n_pruned = {"span": 0, "p3p": 0, "depth": 0, "facing": 0}
        drawn = survived = 0
        span_side = float(max(h, w))
        if cfg.span_of_mask:
            xs, ys = cand % w, cand // w
            ext = max(int(xs.max() - xs.min()) + 1, int(ys.max() - ys.min()) + 1)
            span_side = min(span_side, float(ext))
        sampler = CorrespondenceSampler(
            pc.log_pos.reshape(-1)[cand], q_flat[cand], lse_c, block_log, pc.keys_aug, cfg.gamma
        )
        timer.lap("sampling")
        # the scorer draws its point subset before the correspondences, so the draws do not
        # depend on when hypotheses are scored (stop_support)
        pool = _Pool(
            _Scorer(self, pc, lse, generator, _corr_upper_bounds(pc, lse_c, block_log, cfg)),
            max_scored + len(priors), cfg, dev,
        )  # fmt: skip
        if priors:
            pool.add(
                torch.as_tensor(np.stack([q.R_cam_obj for q in priors]), device=dev),
                torch.as_tensor(np.stack([q.t_cam_obj for q in priors]), device=dev),
            )
        timer.lap("scoring")
        pending: list[tuple[torch.Tensor, torch.Tensor]] = []
        while drawn < n_samples and survived < max_scored:
            k = min(chunk, n_samples - drawn)
            rows, pts = sampler.draw(4 * k, generator)
            pix = cand[rows]
            xy = torch.stack([pix % w, pix // w], dim=1).double().view(k, 4, 2)
            obj_pts = pts_h[pts].double().view(k, 4, 3)
            obj_nrm = nrm_h[pts].double().view(k, 4, 3)
            timer.lap("sampling")
            req = p3p_request(xy, obj_pts, obj_nrm, K_ds_t, pc.depth_side, cfg, span_side)
            timer.lap("p3p")
            R_s, t_s, valid_s = yield req  # P3P by the driver (estimate_batch: all crops)
            part = prune_solutions(
                req, R_s, t_s, valid_s, K_ds_t, pc.depth_side, diameter, cfg,
                max_scored - survived,
            )  # fmt: skip
            pending.append((part.R, part.t))
            for name, v in part.n_pruned.items():
                n_pruned[name] += v
            drawn += k
            survived += part.n_survived
            timer.lap("p3p")
            more = drawn < n_samples and survived < max_scored
            if cfg.stop_support > 0 and more and part.R.shape[0] > 0:
                # adaptive termination: score what was drawn; stop once the best hypothesis
                # has stop_support hypotheses in its basin
                for R_, t_ in pending:
                    pool.add(R_, t_)
                pending = []
                pool.score(limit=_STOP_CHECK_SCORED)
                stop = pool.support(diameter) >= cfg.stop_support
                timer.lap("scoring")
                if stop:
                    break
        if pool.n + sum(int(R_.shape[0]) for R_, _ in pending) == 0:
            return self._fail(
                "no pose hypothesis survived pruning "
                + ", ".join(f"{k}: -{v}" for k, v in n_pruned.items()),
                timer,
                PoseHypotheses.empty(drawn, n_pruned),
            )

        # -- scoring
        for R_, t_ in pending:
            pool.add(R_, t_)
        pool.score()
        nh = pool.n
        s_m, s_c = pool.s_m[:nh], pool.s_c[:nh]
        bound, covered = pool.bound[:nh], pool.covered[:nh]
        cands = Candidates(torch.cat(pool.R), torch.cat(pool.t), drawn, n_pruned, survived)
        scorer = pool.scorer
        score = scorer.total(s_m, s_c).double()
        score = torch.where(covered, score, -math.inf)
        # scored hypotheses first (by score), then the unscored ones by their bound
        key = torch.where(torch.isnan(score), bound.double() - 1e6, score)
        order = torch.argsort(key, descending=True, stable=True)
        hyps = PoseHypotheses(
            R_cam_obj=cands.R[order].cpu().numpy(),
            t_cam_obj=cands.t[order].cpu().numpy(),
            score=score[order].cpu().numpy(),
            mask_score=s_m.double()[order].cpu().numpy(),
            corr_score=s_c.double()[order].cpu().numpy(),
            n_sampled=cands.n_sampled,
            n_pruned=cands.n_pruned,
            n_survived=cands.n_survived,
            n_prior=len(priors),
        )
        timer.lap("scoring")
        if not np.isfinite(hyps.score[0]):
            return self._fail("no pose hypothesis projects into the crop", timer, hyps)
        initial = hyps.pose(0)

        # -- refinement: top distinct hypotheses, the best after refinement polished
        R, t = hyps.R_cam_obj[0].copy(), hyps.t_cam_obj[0].copy()
        refined = False
        ll = None
        chosen = 0
        cand_out: list[tuple[int, Pose, float]] = []
        if cfg.refine and cfg.refine_max_iter > 0:
            R, t, ll, refined, chosen, cand_out = self._refine(pc, hyps, scorer)
        timer.lap("refine")

        # -- depth
        depth_adjusted = False
        obs = pc.obs
        if obs.depth is not None and cfg.depth_adjust:
            depth = self._tensor(obs.depth)
            t_new = adjust_depth(
                R, t, depth, torch.sigmoid(pc.mask), pc.queries.norm(dim=2), pc.points,
                pc.normals, obs.K_crop, cfg.depth_keep, cfg.depth_iterations,
            )  # fmt: skip
            if t_new is not None and np.all(np.isfinite(t_new)):
                t = t_new
                depth_adjusted = True
            timer.lap("depth")
        timer.finish()
        return PoseEstimate(
            pose=Pose(R, t),
            score=float(hyps.score[0]),
            hypotheses=hyps,
            refined=refined,
            failure=None,
            timings=timer.times,
            cpu_timings=timer.cpu,
            initial_pose=initial,
            depth_adjusted=depth_adjusted,
            refine_log_likelihood=ll,
            refined_from=chosen,
            candidates=tuple(cand_out),
        )

    def _refine(self, pc: _Prepared, hyps: PoseHypotheses, scorer: _Scorer):
        """Refine the top distinct hypotheses, keep the best, polish it (see the config)."""
        cfg = self.config
        obs, queries = pc.obs, pc.queries
        H, W = obs.height, obs.width
        diameter = pc.surface.diameter
        valid = None if obs.valid is None else self._tensor(obs.valid) > 0.5
        # one denominator image for every refinement of this crop: around the mask region
        full = torch.sigmoid(pc.mask) >= max(cfg.min_mask_prob, 1e-30)
        ys, xs = full.nonzero(as_tuple=True)
        margin = max(4, int(0.1 * max(H, W)))
        if xs.numel() > 0:
            box = (
                max(0, int(xs.min()) - margin), max(0, int(ys.min()) - margin),
                min(W - 1, int(xs.max()) + margin), min(H - 1, int(ys.max()) + margin),
            )  # fmt: skip
        else:
            box = (0, 0, W - 1, H - 1)
        # the image covers that box only (points beyond it read its border): 4 x 13 floats
        # per node, so on the half-pixel grid a whole 224 px crop's image is 42 MB, the box of
        # a 150 px object's 27 MB. Measured (2026-12-24, 10 crops of seeds 0 / 1 and 30 of
        # seeds 2 / 3): median_total_s 0.37 / 0.39 -> 0.34 / 0.34 s; recall +1 crop net of
        # 1,040 (the endpoints of BFGS move with float rounding, so single crops change)
        x0, y0, x1, y1 = box
        window = (slice(y0, y1 + 1), slice(x0, x1 + 1))
        image = refinement_image(
            queries[window], pc.keys, (0, 0, x1 - x0, y1 - y0), cfg.refine_norm_keys,
            cfg.refine_norm_stride, cfg.chunk_pixels, cfg.chunk_keys,
            outline_mask=(pc.mask > 0)[window] if cfg.refine_half_pixel_outline else None,
        )  # fmt: skip

        # the outline term's distance field, shared by the refinements of this crop
        use = max(cfg.refine_outline, cfg.refine_outline_explore) > 0
        field = outline_distance(pc.mask) if use else None

        def run(R, t, n_points, max_iter, outline, hess=None, info=None):
            out = refine_pose(
                R, t, queries, pc.points, pc.normals, pc.keys, obs.K_crop, diameter,
                max_iter, cfg.refine_norm_keys, cfg.refine_norm_stride, n_points,
                cfg.refine_gtol, cfg.chunk_pixels, cfg.chunk_keys, image=image, valid=valid,
                hess_inv0=hess, info=info, outlier=cfg.refine_outlier,
                min_cos=cfg.refine_min_cos, mask_logits=pc.mask,
                silhouette=cfg.refine_silhouette,
                half_pixel_outline=cfg.refine_half_pixel_outline, image_box=box,
                outline=outline, outline_field=field,
                outline_free_offset=cfg.refine_outline_free_offset,
                optimizer=cfg.refine_optimizer, xtol_px=cfg.refine_xtol_px,
            )  # fmt: skip
            if out is None or not (np.all(np.isfinite(out[0])) and np.all(np.isfinite(out[1]))):
                return None
            return out

        R, t = hyps.R_cam_obj[0].copy(), hyps.t_cam_obj[0].copy()
        chosen, ll0 = 0, None
        cand_out: list[tuple[int, Pose, float]] = []
        if cfg.refine_top_k > 1 or cfg.refine_explore_rounds > 0:
            top = distinct_top(
                hyps, cfg.refine_top_k, cfg.distinct_angle_deg,
                cfg.distinct_translation * diameter,
            )  # fmt: skip
            poses, lls, firsts, hess = [], [], [], []
            for i in top:
                Ri, ti = hyps.R_cam_obj[i].copy(), hyps.t_cam_obj[i].copy()
                ll_i, first, info = -math.inf, None, {}
                for _ in range(cfg.refine_explore_rounds):
                    out = run(Ri, ti, cfg.refine_explore_points, cfg.refine_explore_iter,
                              cfg.refine_outline_explore, info.get("hess_inv"), info)  # fmt: skip
                    if out is None:
                        break
                    Ri, ti, a, ll_i = out
                    first = a if first is None else first
                poses.append((Ri, ti))
                lls.append(ll_i)
                firsts.append(first)
                hess.append(info.get("hess_inv"))
            if len(top) == 1:  # rounds of the best hypothesis alone: nothing to select
                vals = np.zeros(1)
            elif cfg.refine_select == "score":
                vals = scorer.rescore(np.stack([p[0] for p in poses]),
                                      np.stack([p[1] for p in poses]))  # fmt: skip
            else:
                vals = np.asarray(lls, dtype=np.float64)
            if len(top) > 1:
                cand_out = [(i, Pose(*p), float(v)) for i, p, v in zip(top, poses, vals)]
            j = int(np.argmax(np.where(np.isfinite(vals), vals, -np.inf)))
            chosen = top[j]
            R, t = poses[j]
            ll0 = firsts[j]
            h0 = hess[j]
        else:
            h0 = None
        # polish: the visible surface re-selected at the refined pose, more points; BFGS
        # starts from the exploration's curvature estimate
        out = run(R, t, cfg.refine_max_points, cfg.refine_max_iter, cfg.refine_outline, h0)
        if out is None:
            if ll0 is None:
                return R, t, None, False, chosen, cand_out
            return R, t, None, True, chosen, cand_out
        R, t, a, b = out
        return R, t, (a if ll0 is None else ll0, b), True, chosen, cand_out
