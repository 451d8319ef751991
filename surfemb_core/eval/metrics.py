"""Pose error functions of the BOP benchmark: MSSD, MSPD, VSD, ADD, ADD-S.

The definitions follow the BOP toolkit (``bop_toolkit_lib/pose_error.py`` and
``visibility.py``, BOP19 evaluation) so that numbers computed here can be compared with
published ones; the code is vectorised (numpy) and written for this project.

* **MSSD** (maximum symmetry-aware surface distance, mm): ``min_s max_x || T_e x - T_g S_s x ||``
  over the model vertices ``x`` and the symmetry set ``S`` (identity included).
* **MSPD** (maximum symmetry-aware projection distance, px): the same with projected points.
* **VSD** (visible surface discrepancy): from distance images (distance to the camera centre,
  not z) of the model rendered at both poses and of the test depth image; visibility masks in
  the toolkit's ``"bop19"`` mode (a pixel with missing test depth counts as visible), the
  "step" pixel cost, distances normalised by the object diameter (BOP19), one error per
  misalignment tolerance tau.
* **ADD** (average distance, Hinterstoisser et al.) and **ADD-S** (average distance to the
  nearest model point, a.k.a. ADI), mm.

Symmetry sets come from :mod:`surfemb_core.eval.symmetry` (BOP discretisation of continuous
symmetries). Poses are ``Pose(R_cam_obj, t_cam_obj)`` with millimetre translations.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.spatial import cKDTree

from surfemb_core.errors import ShapeError
from surfemb_core.geometry.pose import Pose, check_K

#: BOP19 VSD visibility tolerance delta, mm (all BOP datasets but ITODD use 15 mm)
VSD_DELTA_MM = 15.0
#: The BOP toolkit's ``np.arange(0.05, 0.51, 0.05)``, value for value: its third and seventh
#: entries are 0.15000000000000002 and 0.35000000000000003, so an error of exactly 0.15 counts
#: as below the threshold 0.15 (``round(0.05 i, 2)`` would not). Used as the VSD taus and the
#: VSD and MSSD correctness thresholds, exactly as ``eval_bop19_pose.py`` does.
BOP19_FRACTIONS = tuple(float(x) for x in np.arange(0.05, 0.51, 0.05))
#: BOP19 VSD misalignment tolerances tau, fractions of the diameter (the toolkit's values)
VSD_TAUS = BOP19_FRACTIONS

# upper bound on the number of float64 elements of one intermediate array (chunking)
_CHUNK_ELEMS = 1 << 22


def _points(pts: np.ndarray, name: str = "pts") -> np.ndarray:
    p = np.asarray(pts, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] == 0:
        raise ShapeError(f"{name} must have shape (N, 3) with N > 0, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ShapeError(f"{name} has non-finite entries")
    return p


def _syms(syms: np.ndarray | None) -> np.ndarray:
    if syms is None:
        return np.eye(4)[None]
    s = np.asarray(syms, dtype=np.float64)
    if s.ndim != 3 or s.shape[1:] != (4, 4) or s.shape[0] == 0:
        raise ShapeError(f"symmetry transforms must have shape (S, 4, 4), got {s.shape}")
    return s


def symmetric_points(pts: np.ndarray, syms: np.ndarray | None) -> np.ndarray:
    """Model points moved by each symmetry transform.

    Args:
        pts: (N, 3) model points, mm, object frame.
        syms: (S, 4, 4) symmetry transforms (identity first), or None for the identity only.

    Returns:
        (S, N, 3) float64: ``S_s x`` for every symmetry ``s`` and point ``x``. Precompute this
        once per object and pass it to :func:`mssd` / :func:`mspd` as ``sym_pts``.
    """
    p = _points(pts)
    s = _syms(syms)
    return np.einsum("sij,nj->sni", s[:, :3, :3], p) + s[:, None, :3, 3]


def _sym_chunks(pts: np.ndarray, syms: np.ndarray | None, sym_pts: np.ndarray | None):
    """Yield (s, N, 3) blocks of symmetric points, a few million numbers at a time."""
    if sym_pts is not None:
        sp = np.asarray(sym_pts, dtype=np.float64)
        if sp.ndim != 3 or sp.shape[1:] != pts.shape:
            raise ShapeError(f"sym_pts must have shape (S, {pts.shape[0]}, 3), got {sp.shape}")
        chunk = max(1, _CHUNK_ELEMS // (3 * pts.shape[0]))
        for i in range(0, sp.shape[0], chunk):
            yield sp[i:i + chunk]
        return
    s = _syms(syms)
    chunk = max(1, _CHUNK_ELEMS // (3 * pts.shape[0]))
    for i in range(0, s.shape[0], chunk):
        yield symmetric_points(pts, s[i:i + chunk])


def mssd(pose_est: Pose, pose_gt: Pose, pts: np.ndarray, syms: np.ndarray | None = None,
         sym_pts: np.ndarray | None = None) -> float:
    """Maximum symmetry-aware surface distance (BOP19), mm.

    ``min over symmetries s of max over vertices x of || T_e x - T_g S_s x ||``.

    Args:
        pose_est: estimated pose (mm).
        pose_gt: ground-truth pose (mm).
        pts: (N, 3) model vertices, mm.
        syms: (S, 4, 4) symmetry transforms incl. the identity (None: no symmetry).
        sym_pts: optional precomputed :func:`symmetric_points` (S, N, 3); overrides ``syms``.

    Returns:
        The error in mm (0 for identical or symmetry-equivalent poses).

    Example:
        >>> pts = np.array([[0.0, 0, 0], [10.0, 0, 0]])
        >>> gt = Pose(np.eye(3), np.array([0.0, 0, 500]))
        >>> mssd(Pose(np.eye(3), np.array([3.0, 4, 500])), gt, pts)
        5.0
    """
    p = _points(pts)
    # Work in the GT object frame: || T_e x - T_g S_s x || = || T_g^-1 T_e x - S_s x ||.
    rel = pose_gt.inverse()
    q = pose_est.transform(p) @ rel.R_cam_obj.T + rel.t_cam_obj  # (N, 3)
    best = np.inf
    for sp in _sym_chunks(p, syms, sym_pts):
        d = np.linalg.norm(sp - q[None], axis=-1)  # (s, N)
        best = min(best, float(d.max(axis=1).min()))
    return best


def mspd(pose_est: Pose, pose_gt: Pose, K: np.ndarray, pts: np.ndarray,
         syms: np.ndarray | None = None, sym_pts: np.ndarray | None = None) -> float:
    """Maximum symmetry-aware projection distance (BOP19), pixels.

    ``min over symmetries s of max over vertices x of || pi(T_e x) - pi(T_g S_s x) ||``.

    Args:
        pose_est: estimated pose (mm).
        pose_gt: ground-truth pose (mm).
        K: (3, 3) intrinsics, pixels.
        pts: (N, 3) model vertices, mm.
        syms: (S, 4, 4) symmetry transforms incl. the identity (None: no symmetry).
        sym_pts: optional precomputed :func:`symmetric_points` (S, N, 3); overrides ``syms``.

    Returns:
        The error in pixels.
    """
    K = check_K(K)
    p = _points(pts)
    proj_est = _project(pose_est.transform(p), K)  # (N, 2)
    R, t = pose_gt.R_cam_obj, pose_gt.t_cam_obj
    best = np.inf
    for sp in _sym_chunks(p, syms, sym_pts):
        cam = sp @ R.T + t  # (s, N, 3)
        d = np.linalg.norm(_project(cam, K) - proj_est[None], axis=-1)
        best = min(best, float(d.max(axis=1).min()))
    return best


def _project(pts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera points -> (..., 2) pixels (no check of z > 0, as the toolkit)."""
    h = pts_cam @ K.T
    return h[..., :2] / h[..., 2:3]


def add(pose_est: Pose, pose_gt: Pose, pts: np.ndarray) -> float:
    """ADD: mean distance between corresponding model points, mm (Hinterstoisser et al.)."""
    p = _points(pts)
    return float(np.linalg.norm(pose_est.transform(p) - pose_gt.transform(p), axis=1).mean())


def adds(pose_est: Pose, pose_gt: Pose, pts: np.ndarray) -> float:
    """ADD-S (ADI): mean distance from each GT-posed point to the nearest estimated one, mm."""
    p = _points(pts)
    tree = cKDTree(pose_est.transform(p))
    d, _ = tree.query(pose_gt.transform(p), k=1)
    return float(np.mean(d))


def rotation_error_deg(pose_est: Pose, pose_gt: Pose) -> float:
    """Angle of ``R_e R_g^T``, degrees."""
    c = 0.5 * (np.trace(pose_est.R_cam_obj @ pose_gt.R_cam_obj.T) - 1.0)
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error_mm(pose_est: Pose, pose_gt: Pose) -> float:
    """``|| t_e - t_g ||``, mm."""
    return float(np.linalg.norm(pose_est.t_cam_obj - pose_gt.t_cam_obj))


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Depth image (z, mm) -> distance image (Euclidean distance to the camera centre, mm).

    Args:
        depth: (H, W) float depth in mm, 0 where unknown.
        K: (3, 3) intrinsics (pixel centres at integer coordinates).

    Returns:
        (H, W) float64 distances, 0 where ``depth`` is 0.
    """
    K = check_K(K)
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2:
        raise ShapeError(f"depth must have shape (H, W), got {d.shape}")
    h, w = d.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / K[0, 0]
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / K[1, 1]
    scale = np.sqrt(xs[None, :] ** 2 + ys[:, None] ** 2 + 1.0)
    return d * scale


def vsd_from_depth(depth_est: np.ndarray, depth_gt: np.ndarray, depth_test: np.ndarray,
                   K: np.ndarray, diameter: float, taus: Sequence[float] = VSD_TAUS,
                   delta: float = VSD_DELTA_MM,
                   normalized_by_diameter: bool = True) -> np.ndarray:
    """Visible surface discrepancy from depth images (BOP19 definition, "step" cost).

    Visibility ("bop19" mode of the toolkit): the model at the GT pose is visible where it is
    rendered and not more than ``delta`` behind the test surface, or where the test depth is
    missing; at the estimated pose likewise, plus wherever it is rendered inside the GT visible
    mask. On the intersection of both masks a pixel is wrong when the two rendered distances
    differ by ``tau`` or more; every pixel of the union outside the intersection is wrong.

    Args:
        depth_est: (H, W) depth (mm) of the model rendered alone at the estimated pose, 0 off it.
        depth_gt: (H, W) depth (mm) of the model rendered alone at the GT pose.
        depth_test: (H, W) test depth image (mm), 0 where missing.
        K: (3, 3) intrinsics used for all three images.
        diameter: object diameter, mm.
        taus: misalignment tolerances (fractions of the diameter when normalised, else mm).
        delta: visibility tolerance, mm (BOP19: 15).
        normalized_by_diameter: divide the pixel distances by the diameter (BOP19: True).

    Returns:
        (T,) float64 errors in [0, 1], one per tau (1 when both visible masks are empty).
    """
    shapes = {np.shape(depth_est), np.shape(depth_gt), np.shape(depth_test)}
    if len(shapes) != 1 or len(next(iter(shapes))) != 2:
        raise ShapeError(f"depth images must share one (H, W) shape, got {sorted(shapes)}")
    taus_arr = np.asarray(taus, dtype=np.float64).reshape(-1)
    dist_test = depth_to_distance(depth_test, K)
    dist_gt = depth_to_distance(depth_gt, K)
    dist_est = depth_to_distance(depth_est, K)
    visib_gt = (dist_gt > 0) & ((dist_gt - dist_test <= delta) | (dist_test == 0))
    visib_est = (dist_est > 0) & ((dist_est - dist_test <= delta) | (dist_test == 0))
    visib_est |= visib_gt & (dist_est > 0)
    inter = visib_gt & visib_est
    union_count = int(np.count_nonzero(visib_gt | visib_est))
    if union_count == 0:
        return np.ones(taus_arr.shape)
    comp_count = union_count - int(np.count_nonzero(inter))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / float(diameter)
    # count of pixels with dist >= tau for every tau at once
    dists.sort()
    wrong = dists.size - np.searchsorted(dists, taus_arr, side="left")
    return (wrong + comp_count) / float(union_count)


def sphere_projections_overlap(radius: float, t_a: np.ndarray, t_b: np.ndarray) -> bool:
    """Whether the images of two spheres of ``radius`` (mm) centred at ``t_a``, ``t_b`` overlap.

    The approximation the BOP toolkit uses to skip VSD for far-apart poses (error 1 then).
    """
    a, b = np.asarray(t_a, np.float64).reshape(3), np.asarray(t_b, np.float64).reshape(3)
    if a[2] == 0 or b[2] == 0:
        return False
    dist = np.linalg.norm(a[:2] / a[2] - b[:2] / b[2])
    return bool(dist < radius * (1.0 / a[2] + 1.0 / b[2]))
