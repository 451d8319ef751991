"""What the correspondence distributions say about the uncertainty of a pose estimate.

Two products, both computed after :meth:`PoseEstimator.estimate` from its ``PoseEstimate``:

**Distinct hypotheses** (:func:`distinct_hypotheses`): the ``k`` best pose hypotheses that are
not the same pose, best first. The first one is the estimate's final (refined) pose, standing
for hypothesis 0, from which it was refined; the others are hypotheses 1, 2, ... in score order
(only hypotheses with a finite score; with ``EstimatorConfig.score_all=False`` hypotheses that
cannot beat the best one are not scored, so the lower ranks are drawn from the scored subset
only). Walking down the list, a hypothesis is merged into the first kept one it is *equivalent*
to, else kept. Two poses ``A`` and ``B`` are equivalent when

* (near-duplicate, always) ``max_i ||A x_i - B x_i|| < merge_distance * d`` over a fixed
  subset ``x_i`` of the surface samples (the MSSD without symmetries, ``d`` the diameter;
  default 0.1 d, BOP's MSSD correctness threshold); or
* (known symmetries given as ``(S, 4, 4)`` transforms) ``min_s max_i ||A x_i - B S_s x_i||
  < merge_distance * d`` (the MSSD of BOP); or
* (no symmetry annotation: judged from the object itself) their *visible surfaces* coincide in
  the camera frame and carry the same keys. Let ``V_A`` be the samples facing the camera at
  ``A`` (``n . x < 0``), ``A V_A`` their camera points. The visible-surface distance is
  ``max(q90_i min_j ||A v_i - B w_j||, q90_j min_i ||B w_j - A v_i||)`` over ``v in V_A``,
  ``w in V_B`` (90th percentiles of the nearest-neighbour distances, so grazing samples at the
  silhouette do not decide), and it must be below ``merge_distance * d``. The key check asks
  the SurfEmb keys of the matched samples to agree: ``mean_i ||k(v_i) - k(w_nn(i))||^2 <
  key_tolerance * E||k_a - k_b||^2`` (the denominator: twice the keys' total variance, the
  mean squared distance of two random samples' keys; default tolerance 0.5). The key model
  gives visually indistinguishable surface points similar keys, so a geometric symmetry that
  the texture breaks (keys differ) is not merged, while one the object's appearance respects
  is, without any annotation.

**Pose covariance** (:func:`pose_covariance`): a 6 x 6 covariance of the final pose in
``[x, y, z (mm), rx, ry, rz (rad)]`` order: the translation ``t_cam_obj`` and a small rotation
about the *camera* axes, ``R = exp([r]_x) R_hat`` (the fixed-axis order of ROS'
``PoseWithCovariance``; the ROS edge converts mm to m). Method ``"hessian"`` (default): the
Laplace approximation of the refinement likelihood plus a model-error term (below),

    Sigma = I^-1 at the final pose,  L = n_eff * mean_i log p(c_i | q(pi(c_i))),

with ``I`` the information ``-d^2 L / d theta^2`` (in its unreliable directions the calibrated
empirical Fisher, below), the refinement objective of :mod:`surfemb_core.pose.refine` (the
samples visible at the final pose, queries and softmax denominators sampled bilinearly),
``theta`` its six parameters (rotation scaled by the object radius, so all six are mm), the
Hessian by central differences of the analytic gradient with a step of ``step_px`` pixels
(``step_px * z / f`` mm; the objective is piecewise bilinear, so this is the curvature
smoothed over about a pixel), and ``n_eff`` the number of distinct crop pixels the visible
samples project to (each pixel's query counted as one observation; the samples are denser
than the pixels).

The Hessian's information ``I_H`` is symmetrised and eigendecomposed, ``I_H = sum_k lambda_k
v_k v_k^T``. Where it is not informative, the *empirical Fisher* (outer product of gradients)
``F = n_eff * mean_i g_i g_i^T`` of the per-sample log-likelihood gradients ``g_i`` stands
in: it is positive semi-definite by construction and, for a correct model at the true pose,
equal to ``I_H`` in expectation. Here it is not (the pixels are neither independent nor
drawn from the model's distributions): ``lambda_k / v_k^T F v_k`` was measured at 0.007 to
0.1 on the sharp and 0.015 to 0.43 on the blurred oracle's crops of the pipeline test, and
about 2 for queries blurred by 2 px. So it is calibrated on the crop itself,
``s = median_k lambda_k / v_k^T F v_k`` over the directions where both are positive (1 when
none is): the Fisher's shape at the Hessian's scale. A direction is kept when
``lambda_k > min_curvature_ratio * s * v_k^T F v_k`` (default 0.1; every ``lambda_k <= 0``
fails it); the others, ``N = [v_k ...]``, take ``s N N^T F N N^T`` (:func:`combined_information`;
``PoseCovariance.n_fallback`` counts them, ``.hessian`` keeps ``I_H``, ``.information`` is
the combination). The Laplace covariance is ``inflation`` times the inverse of that
information (a direction with no information left, the Fisher zero there too, gets
``cap^2``).

Why the fallback: with a sharp oracle and a sparse surface sampling (1,500 samples, as in the
pipeline tests) the likelihood is rugged at the sample spacing and its finite-difference
Hessian is indefinite in its weakest direction. On the pipeline test
(``test_pipeline.py::test_covariance_is_larger_for_a_blurred_oracle``, 3 objects x sharp and
blurred oracle, 64 px crops) it had a negative eigenvalue in 6 of 6 instances at the refined
pose, 4 of 6 at the true pose, 4 of 6 after re-optimising the plain objective to convergence
(BFGS, gtol 1e-6), and in 27 of 30 (instance, ``step_px`` 0.25 to 4) pairs; on the core mug
crops at the true pose in 3 of 8 with 1,500 samples and 0 of 8 with 10,000. (The refined pose
is not the plain objective's optimum either, since the refinement maximises the robust
objective, ``refine_outlier``, over the samples visible where it started, within
``refine_max_iter``; but neither more iterations nor another step removes the negative
directions.) Those directions used to get the cap, 1-2 of the 6 in every pipeline-test
instance; now none is clipped there.

A model-error term is added, ``Sigma_theta += model_std_px^2 Q^-1`` with
``Q = mean_i M_i^T M_i`` and ``M_i`` (2, 6) the Jacobian of visible sample i's projection
(pixels per mm of ``theta``): the covariance of an error that moves the visible surface by
``model_std_px`` pixels RMS in every pose direction (default 0.5 px; 0 gives the plain Laplace
approximation). Its eigenvalues are clipped to ``[floor^2, cap^2]``,
``floor = min_std_px * z / f`` mm and ``cap = max_std_diameters * d`` mm in ``theta`` space
(rotation: ``cap / radius`` rad, 2 rad at the default of one diameter), and it is mapped to
the output order by the exact linearisation of the refinement's parametrisation. Method
``"spread"`` (also the fallback when fewer than ``min_points`` samples are visible or the
Hessian or the Fisher is not finite): the second moment of the ``spread_top`` best scored
hypotheses' offsets from the final pose, ``(t_i - t_hat, log(R_i R_hat^T))``, with the same
floor and cap (the cap alone when there are fewer than two). The result is always finite,
symmetric and positive definite.

Weak points (see docs/python_api.md for the measurements): the pixels are treated as
independent observations and the curvature is local, so the Laplace part alone is optimistic
(on oracle crops with a correct pose the median ``e^T Sigma^-1 e`` was 47 to 7,400 against
5.35 for a calibrated 6-D Gaussian; the model-error term brings it to 0.4 to 13); a pose stuck
in a local optimum of the refinement looks as certain as a converged one (those errors are
what the alternatives show). The fallback directions carry the Fisher's shape at the Hessian's
median scale, an estimate of the curvature, not a measurement of it. Off the optimum the
Laplace approximation has no footing: at poses 1-2 px from the truth on sharp core oracle
crops (mug, 64 and 96 px) the Hessian's lowest eigenvalue went down to -80, and in 14 of 27
such cases with a fallback some diagonal entry of the sharp covariance exceeded the blurred
one's. With the default 0.5 px model-error term the published covariance of small crops is
mostly that term (64 px pipeline crops: 5 to 1,000 x the Laplace part), so it changes little
with the sharpness of the distributions. ``inflation`` scales the Laplace part. The visible
set is fixed at the final pose; after an RGB-D depth adjustment the depth is set by the
sensor, which the RGB likelihood ignores.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from surfemb_core.errors import ConfigError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.pose.config import EstimatorConfig
from surfemb_core.pose.refine import (
    RefineProblem,
    image_scale,
    projection_box,
    refinement_image,
    visible_points,
)
from surfemb_core.pose.types import CropObservation, ObjectSurface, PoseEstimate

__all__ = [
    "PoseAlternative",
    "PoseCovariance",
    "combined_information",
    "distinct_hypotheses",
    "estimate_pose_covariance",
    "pose_covariance",
]


# ---------------------------------------------------------------------------- distinct hypotheses
@dataclass(frozen=True)
class PoseAlternative:
    """One distinct pose hypothesis.

    Attributes:
        pose: the pose, millimetres (for rank 0: the estimate's final, refined pose).
        score: total score ``s_M / log 2 + s_C / log |S|`` of the hypothesis (rank 0: of
            hypothesis 0, before refinement).
        mask_score: its ``s_M``, nats.
        corr_score: its ``s_C``, nats.
        index: index of the hypothesis in ``PoseEstimate.hypotheses``.
        n_merged: hypotheses merged into this one (near-duplicates and equivalent poses)
            among those examined.
        refined: True for the estimate's refined pose (rank 0 of a refined estimate).
    """

    pose: Pose
    score: float
    mask_score: float
    corr_score: float
    index: int
    n_merged: int = 0
    refined: bool = False


def _subset(n: int, m: int) -> np.ndarray:
    if n <= m:
        return np.arange(n)
    return np.linspace(0, n - 1, m).round().astype(np.int64)


def _as_np(x, dtype=np.float64) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy().astype(dtype)
    return np.asarray(x, dtype=dtype)


def _check_syms(symmetries) -> np.ndarray | None:
    if symmetries is None:
        return None
    s = np.asarray(symmetries, dtype=np.float64)
    if s.ndim != 3 or s.shape[1:] != (4, 4) or s.shape[0] == 0 or not np.all(np.isfinite(s)):
        raise ShapeError(f"symmetries must be finite (S, 4, 4) transforms, got shape {s.shape}")
    if not any(np.allclose(S, np.eye(4)) for S in s):
        s = np.concatenate([np.eye(4)[None], s])
    return s


def distinct_hypotheses(
    estimate: PoseEstimate,
    surface: ObjectSurface,
    k: int,
    symmetries: np.ndarray | None = None,
    merge_distance: float = 0.1,
    key_tolerance: float = 0.5,
    n_points: int = 256,
    max_candidates: int = 300,
) -> list[PoseAlternative]:
    """The top-``k`` distinct pose hypotheses of an estimate, best first.

    Near-duplicates and symmetry-equivalent poses are merged (rules in the module docstring).

    Args:
        estimate: the estimator's result (``[]`` is returned when it has no pose).
        surface: the object's surface samples (points mm, normals, keys, diameter mm).
        k: at most this many alternatives (>= 1); fewer when fewer are distinct.
        symmetries: optional (S, 4, 4) symmetry transforms, mm (for example
            ``Symmetries.transforms(continuous_step_deg=5)``); the identity is added when
            missing. None: equivalence judged from the visible surface and its keys.
        merge_distance: equivalence threshold, fraction of the diameter (> 0).
        key_tolerance: key agreement threshold of the annotation-free rule, fraction of the
            mean squared key distance of random sample pairs (> 0).
        n_points: surface samples (an even subset) used for the distances.
        max_candidates: hypotheses examined at most (including the final pose).

    Returns:
        A list of at most ``k`` ``PoseAlternative``, sorted by score (rank 0 is the final pose).

    Raises:
        ConfigError: a threshold or count is out of range.
        ShapeError: ``symmetries`` is not an (S, 4, 4) array.
    """
    if not isinstance(k, int) or isinstance(k, bool) or k < 1:
        raise ConfigError(f"k must be an int >= 1, got {k!r}")
    for name, v in (("merge_distance", merge_distance), ("key_tolerance", key_tolerance)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"{name} must be a positive number, got {v!r}")
    if n_points < 4 or max_candidates < 1:
        raise ConfigError(f"n_points must be >= 4 and max_candidates >= 1, got "
                          f"{n_points}, {max_candidates}")  # fmt: skip
    syms = _check_syms(symmetries)
    if estimate.pose is None:
        return []
    hyps = estimate.hypotheses
    sub = _subset(surface.n_points, n_points)
    pts = _as_np(surface.points)[sub]  # (n, 3) mm
    nrm = _as_np(surface.normals)[sub]
    keys = _as_np(surface.keys)[sub]
    key_ms = 2.0 * float(keys.var(axis=0).sum()) + 1e-12  # E ||k_a - k_b||^2, random pairs
    thr = merge_distance * surface.diameter
    sym_pts = None if syms is None else np.einsum("sij,nj->sni", syms[:, :3, :3], pts) + syms[
        :, None, :3, 3
    ]  # (S, n, 3)

    # candidates: the final pose for hypothesis 0, then hypotheses 1.. with a finite score
    R_list = [estimate.pose.R_cam_obj]
    t_list = [estimate.pose.t_cam_obj]
    idx_list = [0]
    fin = np.nonzero(np.isfinite(hyps.score))[0] if len(hyps) else np.zeros(0, dtype=np.int64)
    fin = fin[fin > 0]
    fin = fin[np.argsort(-hyps.score[fin], kind="stable")][: max_candidates - 1]
    for i in fin:
        R_list.append(hyps.R_cam_obj[i])
        t_list.append(hyps.t_cam_obj[i])
        idx_list.append(int(i))
    R_all = np.asarray(R_list, dtype=np.float64)  # (N, 3, 3)
    t_all = np.asarray(t_list, dtype=np.float64)  # (N, 3)
    cam = np.einsum("bij,nj->bni", R_all, pts) + t_all[:, None]  # (N, n, 3) camera points

    def score_of(j: int) -> tuple[float, float, float]:
        i = idx_list[j]
        if len(hyps) == 0:
            return float(estimate.score), math.nan, math.nan
        return float(hyps.score[i]), float(hyps.mask_score[i]), float(hyps.corr_score[i])

    visible_cache: dict[int, tuple[np.ndarray, np.ndarray, cKDTree]] = {}

    def visible(j: int) -> tuple[np.ndarray, np.ndarray, cKDTree]:
        if j not in visible_cache:
            n_cam = nrm @ R_all[j].T
            v = np.nonzero(np.sum(n_cam * cam[j], axis=1) < 0)[0]
            if v.size == 0:
                v = np.arange(pts.shape[0])
            visible_cache[j] = (cam[j, v], keys[v], cKDTree(cam[j, v]))
        return visible_cache[j]

    def equivalent(a: int, b: int) -> bool:
        if syms is not None:
            # || A x - B S x || in the camera frame, min over symmetries of the max over points
            Bs = np.einsum("ij,snj->sni", R_all[b], sym_pts) + t_all[b]
            return float(np.linalg.norm(Bs - cam[a][None], axis=-1).max(axis=1).min()) < thr
        pa, ka, ta = visible(a)
        pb, kb, tb = visible(b)
        dab, nn_ab = tb.query(pa)
        dba, _ = ta.query(pb)
        if max(np.quantile(dab, 0.9), np.quantile(dba, 0.9)) >= thr:
            return False
        return float(np.mean(np.sum((ka - kb[nn_ab]) ** 2, axis=1))) < key_tolerance * key_ms

    kept: list[int] = []
    merged: list[int] = []
    for j in range(R_all.shape[0]):
        if kept:
            # near-duplicates of a kept pose (vectorised), then the equivalence rule
            dup = np.linalg.norm(cam[kept] - cam[j][None], axis=-1).max(axis=1) < thr
            hit = int(np.argmax(dup)) if dup.any() else -1
            if hit < 0:
                for m, a in enumerate(kept):
                    if equivalent(a, j):
                        hit = m
                        break
            if hit >= 0:
                merged[hit] += 1
                continue
        if len(kept) == k:
            break
        kept.append(j)
        merged.append(0)
    out = []
    for j, n_m in zip(kept, merged):
        s, s_m, s_c = score_of(j)
        out.append(
            PoseAlternative(
                pose=Pose(R_all[j], t_all[j]),
                score=s,
                mask_score=s_m,
                corr_score=s_c,
                index=idx_list[j],
                n_merged=n_m,
                refined=bool(j == 0 and estimate.refined),
            )
        )
    return out


# ---------------------------------------------------------------------------- covariance
@dataclass(frozen=True)
class PoseCovariance:
    """A pose covariance and how it was obtained.

    Attributes:
        covariance: (6, 6) float64 ``[x, y, z (mm), rx, ry, rz (rad)]``: translation of
            ``t_cam_obj`` and a rotation ``R = exp([r]_x) R_hat`` about the camera axes.
        method: ``"hessian"`` or ``"spread"`` (what was used, after any fallback).
        n_points: visible surface samples in the likelihood (hessian), or hypotheses used
            (spread).
        n_eff: observations the total log-likelihood counts (distinct pixels; hessian only).
        n_clipped: eigenvalues moved to the floor or the cap.
        information: (6, 6) float64 information matrix the Laplace part inverts, in the
            refinement's parameters (rotation scaled by the radius, all mm): the symmetrised
            ``-d^2 L / d theta^2`` with its fallback directions replaced by the calibrated
            empirical Fisher (module docstring); None for ``"spread"``.
        reason: why the fallback was used, else None.
        n_fallback: eigen-directions of the Hessian whose information came from the
            calibrated empirical Fisher (curvature not positive, or below
            ``min_curvature_ratio`` of the Fisher's); 0 for ``"spread"``.
        fisher_scale: the calibration ``s`` of the Fisher (median over the Hessian's
            positive directions of ``lambda_k / (v_k^T F v_k)``), None for ``"spread"``.
        hessian: (6, 6) float64 the symmetrised ``-d^2 L / d theta^2`` itself (before the
            fallback), None for ``"spread"``.
    """

    covariance: np.ndarray
    method: str
    n_points: int
    n_eff: int
    n_clipped: int
    information: np.ndarray | None = None
    reason: str | None = None
    n_fallback: int = 0
    fisher_scale: float | None = None
    hessian: np.ndarray | None = None


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def theta_jacobian(t_hat: np.ndarray, centroid: np.ndarray, radius: float) -> np.ndarray:
    """d[x, y, z, rx, ry, rz] / d theta of the refinement parametrisation at theta = 0.

    ``theta = (radius * omega, delta)``; ``R = exp(omega) R_hat``,
    ``t = exp(omega) (t_hat - centroid) + centroid + delta`` (see ``RefineProblem.pose``), so
    ``dt = delta - [t_hat - centroid]_x omega`` and ``dr = omega``.

    Returns:
        (6, 6) float64 ``J`` with ``Sigma_out = J Sigma_theta J^T``.
    """
    J = np.zeros((6, 6))
    J[:3, :3] = -_skew(np.asarray(t_hat) - np.asarray(centroid)) / radius
    J[:3, 3:] = np.eye(3)
    J[3:, :3] = np.eye(3) / radius
    return J


@dataclass(frozen=True)
class _Problem:
    prob: RefineProblem
    n_eff: int
    J: np.ndarray
    floor: float
    cap: float


def _clip_cov(cov_theta: np.ndarray, floor: float, cap: float) -> tuple[np.ndarray, int]:
    c = 0.5 * (cov_theta + cov_theta.T)
    lam, V = np.linalg.eigh(c)
    cl = np.clip(lam, floor**2, cap**2)
    n = int(np.sum(np.abs(cl - lam) > 1e-12 * np.maximum(np.abs(lam), 1e-300)))
    return (V * cl) @ V.T, n


def build_likelihood(
    obs: CropObservation,
    surface: ObjectSurface,
    pose: Pose,
    config: EstimatorConfig | None = None,
    visibility_tol: float = 0.05,
) -> tuple[RefineProblem, int] | None:
    """The refinement objective of :mod:`surfemb_core.pose.refine`, set up at ``pose``.

    The same construction as ``refine_pose`` (visible samples at the pose, their keys, the
    bilinear query and denominator images, on half-pixel nodes with the mask's outline when
    ``config.refine_half_pixel_outline``), so that ``theta = 0`` is ``pose``.

    Args:
        obs: the crop (full-resolution queries, ``K_crop``).
        surface: the object's samples and keys.
        pose: the pose to linearise at, mm.
        config: estimator settings for ``refine_norm_keys``, ``refine_norm_stride``,
            ``refine_max_points``, ``chunk_*`` (default ``EstimatorConfig()``).
        visibility_tol: z-buffer tolerance, fraction of the diameter (as in refinement).

    Returns:
        (problem, n_eff) with ``n_eff`` the distinct pixels the visible samples project to, or
        None when fewer than 3 samples are visible.
    """
    cfg = config or EstimatorConfig()
    queries = torch.as_tensor(_as_np(obs.queries, np.float32))
    points = torch.as_tensor(_as_np(surface.points, np.float32))
    normals = torch.as_tensor(_as_np(surface.normals, np.float32))
    keys = torch.as_tensor(_as_np(surface.keys, np.float32))
    h, w, _ = queries.shape
    K = np.asarray(obs.K_crop, dtype=np.float64)
    R0, t0 = pose.R_cam_obj, pose.t_cam_obj
    vis = visible_points(R0, t0, points, normals, K, h, w, tol=visibility_tol * surface.diameter)
    if vis.numel() < 3:
        return None
    if vis.numel() > cfg.refine_max_points:
        vis = vis[torch.linspace(0, vis.numel() - 1, cfg.refine_max_points).long()]
    p = points[vis].double()
    cam = p @ torch.from_numpy(R0).T + torch.from_numpy(t0)
    z = cam[:, 2].clamp_min(1e-6)
    px = (K[0, 0] * cam[:, 0] + K[0, 1] * cam[:, 1]) / z + K[0, 2]
    py = K[1, 1] * cam[:, 1] / z + K[1, 2]
    n_eff = int(torch.unique(px.round().long() * (h + w + 1) + py.round().long()).numel())
    box = projection_box(px, py, h, w)
    outline = None
    if cfg.refine_half_pixel_outline:
        outline = torch.as_tensor(_as_np(obs.mask_logits, np.float32)) > 0
    image = refinement_image(
        queries, keys, box, cfg.refine_norm_keys, cfg.refine_norm_stride, cfg.chunk_pixels,
        cfg.chunk_keys, outline,
    )  # fmt: skip
    sc = image_scale(image, h, w)
    centroid = cam.mean(dim=0)
    kv = keys[vis]
    prob = RefineProblem(
        y=cam - centroid,
        centroid=centroid,
        keys=torch.cat([kv, kv.new_ones(kv.shape[0], 1)], dim=1),
        image=image,
        K=np.diag([float(sc), float(sc), 1.0]) @ K,
        h=sc * (h - 1) + 1,
        w=sc * (w - 1) + 1,
        scale=0.5 * surface.diameter,
        nodes_per_pixel=sc,
    )
    return prob, n_eff


def image_motion_metric(prob: RefineProblem) -> np.ndarray:
    """Mean squared image motion of the visible samples per unit parameter: (6, 6) px^2 / mm^2.

    ``Q = mean_i M_i^T M_i`` with ``M_i`` (2, 6) the Jacobian of sample i's projection with
    respect to the refinement's parameters ``theta`` at 0 (rotation scaled by the radius).
    ``d^T Q d`` is the mean squared pixel displacement of the visible surface for an offset
    ``d``; ``sigma^2 Q^-1`` is the covariance of an error that moves the surface by ``sigma``
    pixels RMS in every direction of the pose.
    """
    a = prob.y.double().cpu().numpy()  # rotated offsets from the centroid at theta = 0
    X = a + prob.centroid.double().cpu().numpy()
    K = np.diag([1.0 / prob.nodes_per_pixel, 1.0 / prob.nodes_per_pixel, 1.0]) @ prob.K  # crop's
    Z = np.maximum(X[:, 2], 1e-6)
    zero = np.zeros_like(Z)
    gx = np.stack([K[0, 0] / Z, K[0, 1] / Z, -(K[0, 0] * X[:, 0] + K[0, 1] * X[:, 1]) / Z**2], 1)
    gy = np.stack([zero, K[1, 1] / Z, -K[1, 1] * X[:, 1] / Z**2], axis=1)
    Q = np.zeros((6, 6))
    for g in (gx, gy):
        M = np.concatenate([np.cross(a, g) / prob.scale, g], axis=1)  # (n, 6)
        Q += M.T @ M
    return Q / a.shape[0]


def _hessian(prob: RefineProblem, step: float) -> np.ndarray:
    """Central differences of the analytic gradient at theta = 0: (6, 6) of -mean log p."""
    H = np.zeros((6, 6))
    for j in range(6):
        d = np.zeros(6)
        d[j] = step
        H[:, j] = (prob.objective(d)[1] - prob.objective(-d)[1]) / (2 * step)
    return 0.5 * (H + H.T)


def _empirical_fisher(prob: RefineProblem) -> np.ndarray:
    """``mean_i g_i g_i^T`` of the per-sample log-likelihood gradients at theta = 0: (6, 6)."""
    F = prob.fisher()
    return 0.5 * (F + F.T)


def combined_information(
    hessian: np.ndarray, fisher: np.ndarray, min_ratio: float
) -> tuple[np.ndarray, int, float]:
    """The Hessian's information where it is reliable, the calibrated Fisher elsewhere.

    Args:
        hessian: (6, 6) symmetric ``-d^2 L / d theta^2`` (finite differences).
        fisher: (6, 6) symmetric positive semi-definite empirical Fisher (same scale: the
            total over ``n_eff`` observations).
        min_ratio: a Hessian eigen-direction ``v_k`` (eigenvalue ``lambda_k``) is kept when
            ``lambda_k > min_ratio * s * v_k^T F v_k``; the others (every ``lambda_k <= 0``
            among them) take the Fisher restricted to their subspace, times ``s``.

    ``s`` is the median of ``lambda_k / v_k^T F v_k`` over the directions with both positive
    (the crop's own Hessian-to-Fisher ratio), 1 when there is none.

    Returns:
        (information (6, 6) symmetric positive semi-definite, directions replaced, ``s``).
    """
    lam, V = np.linalg.eigh(0.5 * (hessian + hessian.T))
    f = np.einsum("ik,ij,jk->k", V, fisher, V)
    pos = (lam > 0) & (f > 0)
    s = float(np.median(lam[pos] / f[pos])) if pos.any() else 1.0
    keep = lam > min_ratio * s * np.maximum(f, 0.0)
    Vk, N = V[:, keep], V[:, ~keep]
    info = (Vk * lam[keep]) @ Vk.T + s * (N @ (N.T @ fisher @ N) @ N.T)
    return 0.5 * (info + info.T), int(np.sum(~keep)), s


def _spread(
    estimate: PoseEstimate, top: int, J: np.ndarray, floor: float, cap: float
) -> tuple[np.ndarray, int, int]:
    hyps = estimate.hypotheses
    pose = estimate.pose
    fin = np.nonzero(np.isfinite(hyps.score))[0] if len(hyps) else np.zeros(0, dtype=np.int64)
    fin = fin[np.argsort(-hyps.score[fin], kind="stable")][:top]
    Ji = np.linalg.inv(J)
    if fin.size < 2:
        cov_theta = np.eye(6) * cap**2
        n_cl = 6
    else:
        dt = hyps.t_cam_obj[fin] - pose.t_cam_obj
        dr = Rotation.from_matrix(hyps.R_cam_obj[fin] @ pose.R_cam_obj.T).as_rotvec()
        D = np.concatenate([dt, dr], axis=1)  # (n, 6) output-space offsets
        cov_out = D.T @ D / fin.size
        cov_theta, n_cl = _clip_cov(Ji @ cov_out @ Ji.T, floor, cap)
    out = J @ cov_theta @ J.T
    return 0.5 * (out + out.T), int(fin.size), n_cl


def estimate_pose_covariance(
    obs: CropObservation,
    surface: ObjectSurface,
    estimate: PoseEstimate,
    config: EstimatorConfig | None = None,
    method: str = "hessian",
    step_px: float = 1.0,
    min_std_px: float = 0.01,
    max_std_diameters: float = 1.0,
    min_points: int = 20,
    spread_top: int = 20,
    inflation: float = 1.0,
    model_std_px: float = 0.5,
    min_curvature_ratio: float = 0.1,
) -> PoseCovariance:
    """Covariance of the estimate's final pose (method and formulas: module docstring).

    Args:
        obs: the crop the estimate was made from.
        surface: the object's surface samples and keys.
        estimate: a ``PoseEstimate`` with a pose.
        config: the estimator's settings (denominator image and point budget of the
            likelihood; default ``EstimatorConfig()``).
        method: ``"hessian"`` (falls back to ``"spread"`` when unusable) or ``"spread"``.
        step_px: finite-difference step of the Hessian, pixels (> 0).
        min_std_px: standard-deviation floor, pixels at the object's depth (> 0).
        max_std_diameters: standard-deviation cap, object diameters (> floor).
        min_points: fewest visible samples for the Hessian.
        spread_top: best hypotheses used by ``"spread"``.
        inflation: factor on the Hessian covariance (> 0; 1: independent pixels).
        model_std_px: an additive error term ``model_std_px^2 Q^-1`` (``Q`` from
            :func:`image_motion_metric`): the covariance of an error moving the visible
            surface by that many pixels RMS in every pose direction (>= 0; 0: the plain
            Laplace approximation; default 0.5 px, the precision the refinement is meant to
            reach: median MSPD <= 1 px on sharp oracle crops, issue 11).
        min_curvature_ratio: a Hessian eigen-direction whose curvature is not above this
            fraction of the calibrated empirical Fisher's along it takes the Fisher's
            (:func:`combined_information`; >= 0; 0: only directions with ``lambda <= 0``).

    Returns:
        A ``PoseCovariance``; ``covariance`` is (6, 6) float64, finite, symmetric, positive
        definite, ``[x, y, z (mm), rx, ry, rz (rad)]``.

    Raises:
        ConfigError: bad method or parameter.
        ShapeError: the estimate has no pose.
    """
    if method not in ("hessian", "spread"):
        raise ConfigError(f"method must be 'hessian' or 'spread', got {method!r}")
    positive = {"step_px": step_px, "min_std_px": min_std_px,
                "max_std_diameters": max_std_diameters, "inflation": inflation}  # fmt: skip
    for name, v in positive.items():
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise ConfigError(f"{name} must be a positive number, got {v!r}")
    if not (isinstance(model_std_px, (int, float)) and math.isfinite(model_std_px)
            and model_std_px >= 0):  # fmt: skip
        raise ConfigError(f"model_std_px must be a number >= 0, got {model_std_px!r}")
    mcr = min_curvature_ratio
    if not (isinstance(mcr, (int, float)) and math.isfinite(mcr) and mcr >= 0):
        raise ConfigError(f"min_curvature_ratio must be a number >= 0, got {mcr!r}")
    if estimate.pose is None:
        raise ShapeError(f"the estimate has no pose ({estimate.failure}); no covariance")
    pose = estimate.pose
    K = np.asarray(obs.K_crop, dtype=np.float64)
    f = 0.5 * (K[0, 0] + K[1, 1])
    radius = 0.5 * surface.diameter
    # the object's depth: of the surface centre (robust to a few visible points)
    z = float(pose.transform(_as_np(surface.points).mean(axis=0, keepdims=True))[0, 2])
    z = max(z, 1e-6)
    px_mm = z / f
    floor = min_std_px * px_mm
    cap = max_std_diameters * surface.diameter
    if cap <= floor:
        raise ConfigError(f"max_std_diameters={max_std_diameters} is below the floor")
    reason = None
    if method == "hessian":
        built = build_likelihood(obs, surface, pose, config)
        if built is None or built[0].y.shape[0] < min_points:
            reason = f"fewer than {min_points} visible surface samples"
        else:
            prob, n_eff = built
            J = theta_jacobian(pose.t_cam_obj, prob.centroid.cpu().numpy(), radius)
            H = _hessian(prob, step_px * px_mm)
            F = _empirical_fisher(prob)
            if not (np.all(np.isfinite(H)) and np.all(np.isfinite(F))):
                reason = "non-finite Hessian or Fisher"
            else:
                hess = n_eff * H
                info, n_fb, s_f = combined_information(hess, n_eff * F, min_curvature_ratio)
                lam, V = np.linalg.eigh(info)
                c = np.where(lam > 0, inflation / np.where(lam > 0, lam, 1.0), np.inf)
                n_flat = int(np.sum(c > cap**2))
                cov_theta = (V * np.minimum(c, cap**2)) @ V.T  # flat directions: the cap
                if model_std_px > 0:
                    cov_theta = cov_theta + model_std_px**2 * np.linalg.inv(
                        image_motion_metric(prob)
                    )
                cov_theta, n_cl = _clip_cov(cov_theta, floor, cap)
                out = J @ cov_theta @ J.T
                return PoseCovariance(
                    0.5 * (out + out.T), "hessian", int(prob.y.shape[0]), n_eff,
                    max(n_cl, n_flat), info, None, n_fb, s_f, hess,
                )  # fmt: skip
    centroid = pose.t_cam_obj + pose.R_cam_obj @ _as_np(surface.points).mean(axis=0)
    J = theta_jacobian(pose.t_cam_obj, centroid, radius)
    cov, n_used, n_cl = _spread(estimate, spread_top, J, floor, cap)
    return PoseCovariance(cov, "spread", n_used, 0, n_cl, None, reason)


def pose_covariance(
    obs: CropObservation,
    surface: ObjectSurface,
    estimate: PoseEstimate,
    config: EstimatorConfig | None = None,
    **kwargs,
) -> np.ndarray:
    """(6, 6) covariance ``[x, y, z (mm), rx, ry, rz (rad)]`` of the estimate's final pose.

    The matrix of :func:`estimate_pose_covariance` (same arguments).

    Example:
        >>> res = PoseEstimator(cfg).estimate(obs, surface, gen)
        >>> cov = pose_covariance(obs, surface, res, cfg)   # mm^2, rad^2
        >>> cov_ros = cov.copy(); cov_ros[:3] /= 1e3; cov_ros[:, :3] /= 1e3  # m^2 at the ROS edge
    """
    return estimate_pose_covariance(obs, surface, estimate, config, **kwargs).covariance
