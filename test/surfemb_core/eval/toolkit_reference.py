"""An independent, brute-force write-out of the BOP toolkit's BOP19 pose scoring, for tests.

Written from the toolkit's formulas (``bop_toolkit_lib``: ``misc.get_symmetry_transformations``,
``pose_error.mssd / mspd / vsd``, ``visibility`` in ``bop19`` mode,
``misc.depth_im_to_dist_im_fast``, ``misc.overlapping_sphere_projections``,
``pose_matching.match_poses``, ``eval_calc_errors.py`` / ``eval_calc_scores.py`` /
``eval_bop19_pose.py``), with plain loops and none of the project's code, so that tests can
compare the project's metrics with it. Depth maps are ray cast (Moller-Trumbore) at the
toolkit's pixel centres: pixel (u, v) samples the image point (u + 0.5, v + 0.5) of K.

This is not the official toolkit: its numbers could not be produced in this environment (no
network); ``test_eval_bop_parity.py`` says so too.
"""

from __future__ import annotations

import numpy as np

#: eval_bop19_pose.py: VSD taus and the VSD / MSSD correctness thresholds
BOP19_FRACTIONS = np.arange(0.05, 0.51, 0.05)
#: eval_bop19_pose.py: MSPD correctness thresholds (px at 640 px width)
BOP19_MSPD_TH = np.arange(5, 51, 5)
VSD_DELTA = 15.0


def rotation_matrix(angle: float, direction) -> np.ndarray:
    """``transformations.rotation_matrix(angle, direction)[:3, :3]`` of the toolkit."""
    d = np.asarray(direction, float)[:3]
    d = d / np.sqrt(np.dot(d, d))
    sina, cosa = np.sin(angle), np.cos(angle)
    R = np.diag([cosa, cosa, cosa]) + np.outer(d, d) * (1.0 - cosa)
    d = d * sina
    R += np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    return R


def get_symmetry_transformations(model_info: dict, max_sym_disc_step: float) -> list[dict]:
    """``misc.get_symmetry_transformations``: list of {"R" (3, 3), "t" (3, 1)}."""
    trans_disc = [{"R": np.eye(3), "t": np.zeros((3, 1))}]
    for sym in model_info.get("symmetries_discrete", []):
        m = np.reshape(sym, (4, 4))
        trans_disc.append({"R": m[:3, :3], "t": m[:3, 3].reshape((3, 1))})
    trans_cont = []
    for sym in model_info.get("symmetries_continuous", []):
        axis = np.array(sym["axis"])
        offset = np.array(sym["offset"]).reshape((3, 1))
        n = int(np.ceil(np.pi / max_sym_disc_step))
        step = 2.0 * np.pi / n
        for i in range(0, n):
            R = rotation_matrix(i * step, axis)
            trans_cont.append({"R": R, "t": -R.dot(offset) + offset})
    trans = []
    for td in trans_disc:
        if trans_cont:
            for tc in trans_cont:
                trans.append({"R": tc["R"].dot(td["R"]), "t": tc["R"].dot(td["t"]) + tc["t"]})
        else:
            trans.append(td)
    return trans


def symmetry_array(model_info: dict, max_sym_disc_step: float) -> np.ndarray:
    """The same set as (N, 4, 4) homogeneous matrices."""
    trans = get_symmetry_transformations(model_info, max_sym_disc_step)
    out = np.tile(np.eye(4), (len(trans), 1, 1))
    for k, tr in enumerate(trans):
        out[k, :3, :3], out[k, :3, 3] = tr["R"], tr["t"][:, 0]
    return out


def transform_pts_Rt(pts, R, t):
    return R.dot(pts.T).T + np.reshape(t, (1, 3))


def project_pts(pts, K, R, t):
    P = K.dot(np.hstack((R, np.reshape(t, (3, 1)))))
    ph = P.dot(np.hstack((pts, np.ones((pts.shape[0], 1)))).T)
    ph /= ph[2, :]
    return ph[:2, :].T


def mssd(R_e, t_e, R_g, t_g, pts, syms) -> float:
    pts_e = transform_pts_Rt(pts, R_e, t_e)
    es = []
    for s in syms:
        pts_g = transform_pts_Rt(pts, R_g.dot(s["R"]), R_g.dot(s["t"]).ravel() + t_g)
        es.append(np.linalg.norm(pts_e - pts_g, axis=1).max())
    return min(es)


def mspd(R_e, t_e, R_g, t_g, K, pts, syms) -> float:
    proj_e = project_pts(pts, K, R_e, t_e)
    es = []
    for s in syms:
        proj_g = project_pts(pts, K, R_g.dot(s["R"]), R_g.dot(s["t"]).ravel() + t_g)
        es.append(np.linalg.norm(proj_e - proj_g, axis=1).max())
    return min(es)


def depth_im_to_dist_im_fast(depth, K):
    xs, ys = np.meshgrid(np.arange(depth.shape[1]), np.arange(depth.shape[0]))
    Xs = np.multiply(np.subtract(xs, K[0, 2]), depth) * (1.0 / K[0, 0])
    Ys = np.multiply(np.subtract(ys, K[1, 2]), depth) * (1.0 / K[1, 1])
    return np.sqrt(Xs.astype(np.float64) ** 2 + Ys.astype(np.float64) ** 2
                   + depth.astype(np.float64) ** 2)


def _visib_mask(d_test, d_model, delta):
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return np.logical_and(np.logical_or(d_diff <= delta, d_test == 0), d_model > 0)


def vsd_from_depth(depth_est, depth_gt, depth_test, K, delta, taus, diameter) -> list[float]:
    """``pose_error.vsd`` (bop19 visibility, step cost, normalised by the diameter), given the
    two renders."""
    dist_test = depth_im_to_dist_im_fast(depth_test, K)
    dist_gt = depth_im_to_dist_im_fast(depth_gt, K)
    dist_est = depth_im_to_dist_im_fast(depth_est, K)
    visib_gt = _visib_mask(dist_test, dist_gt, delta)
    visib_est = np.logical_or(_visib_mask(dist_test, dist_est, delta),
                              np.logical_and(visib_gt, dist_est > 0))
    inter = np.logical_and(visib_gt, visib_est)
    union_count = np.logical_or(visib_gt, visib_est).sum()
    comp_count = union_count - inter.sum()
    dists = np.abs(dist_gt[inter] - dist_est[inter]) / diameter
    if union_count == 0:
        return [1.0] * len(taus)
    return [(np.sum(dists >= tau) + comp_count) / float(union_count) for tau in taus]


def overlapping_sphere_projections(radius, p1, p2) -> bool:
    proj1 = (p1 / p1[2])[:2]
    proj2 = (p2 / p2[2])[:2]
    return np.linalg.norm(proj1 - proj2) < radius * (1.0 / p1[2] + 1.0 / p2[2])


def raycast_depth(vertices, faces, R, t, K, width, height, chunk=512) -> np.ndarray:
    """Depth (H, W) float64 mm of a mesh at (R, t), pixel (u, v) sampled at (u + 0.5, v + 0.5)
    of K (the toolkit's renderer convention); 0 where no triangle is hit."""
    V = np.asarray(vertices, float) @ np.asarray(R, float).T + np.asarray(t, float)
    tri = V[np.asarray(faces)]
    v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    us, vs = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    dirs = np.stack([(us - K[0, 2]) / K[0, 0], (vs - K[1, 2]) / K[1, 1], np.ones_like(us)],
                    -1).reshape(-1, 3)
    s = -v0[None]                                       # ray origin (0) minus v0
    q = np.cross(s, e1[None])                           # (1, F, 3)
    out = np.zeros(len(dirs))
    for a in range(0, len(dirs), chunk):
        d = dirs[a:a + chunk, None, :]                  # (N, 1, 3)
        p = np.cross(d, e2[None])                       # (N, F, 3)
        det = (e1[None] * p).sum(-1)
        ok = np.abs(det) > 1e-12
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        u = (s * p).sum(-1) * inv
        v = (d * q).sum(-1) * inv
        tt = (e2[None] * q).sum(-1) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (tt > 0)
        best = np.where(hit, tt, np.inf).min(1)
        out[a:a + chunk] = np.where(np.isfinite(best), best, 0.0)
    return out.reshape(height, width)


def recall_curve(targets, estimates, errors_of, thresholds) -> np.ndarray:
    """BOP19 recall for one error type and one variant (``pose_matching.match_poses`` and
    ``score.calc_localization_scores`` with every GT valid).

    Args:
        targets: list of (scene_id, im_id, obj_id, inst_count).
        estimates: list of dicts {scene_id, im_id, obj_id, score, key}.
        errors_of: function(estimate) -> {gt_id: error} (GT instances of its object).
        thresholds: correctness thresholds.

    Returns:
        (K,) recall per threshold.
    """
    n_gt = sum(t[3] for t in targets)
    tp = np.zeros(len(thresholds))
    for scene_id, im_id, obj_id, inst_count in targets:
        ests = [e for e in estimates
                if (e["scene_id"], e["im_id"], e["obj_id"]) == (scene_id, im_id, obj_id)]
        ests = sorted(ests, key=lambda e: e["score"], reverse=True)[:inst_count]
        for k, th in enumerate(thresholds):
            matched: set = set()
            for e in ests:
                best_gt, best_err = -1, np.inf
                for gt_id, err in errors_of(e).items():
                    if gt_id in matched:
                        continue
                    if err < th and err < best_err:
                        best_gt, best_err = gt_id, err
                if best_gt >= 0:
                    matched.add(best_gt)
                    tp[k] += 1
    return tp / n_gt
