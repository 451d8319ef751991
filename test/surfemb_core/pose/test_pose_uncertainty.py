"""Top-k distinct hypotheses and the pose covariance of ``surfemb_core.pose.uncertainty``."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.ndimage import gaussian_filter
from scipy.spatial.transform import Rotation

import surfemb_core
from surfemb_core.errors import ConfigError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.objects.model import load_bop_models
from surfemb_core.objects.sampling import even_surface_samples
from surfemb_core.pose import (
    CropObservation,
    EstimatorConfig,
    ObjectSurface,
    PoseEstimate,
    PoseEstimator,
    PoseHypotheses,
)
from surfemb_core.pose.synthetic import (
    axial_key_fn,
    fourier_key_fn,
    make_oracle_crop,
    oracle_surface,
)
from surfemb_core.pose.uncertainty import (
    build_likelihood,
    combined_information,
    distinct_hypotheses,
    estimate_pose_covariance,
    pose_covariance,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")

ASSETS = Path(surfemb_core.__file__).parent / "assets" / "objects"


class _Obj:
    """An object, its samples (the default on-disk cache) and oracle keys."""

    def __init__(self, obj, key_fn, n=4_000):
        self.obj = obj
        ss = even_surface_samples(obj, n)
        self.points, self.normals = ss.points, ss.normals
        self.key_fn = key_fn
        self.surface = oracle_surface(ss.points, ss.normals, obj.diameter, key_fn, obj.normalize)

    def crop(self, rng, **kw):
        return make_oracle_crop(
            rng, self.points, self.normals, self.obj.diameter, self.key_fn, self.obj.normalize,
            **kw,
        )  # fmt: skip


@pytest.fixture(scope="module")
def objects():
    return load_bop_models(ASSETS)


@pytest.fixture(scope="module")
def mug(objects):
    return _Obj(objects[1], fourier_key_fn(12, 1.0, seed=0), n=10_000)


@pytest.fixture(scope="module")
def can(objects):
    return _Obj(objects[3], axial_key_fn(12, 1.0, seed=0))


def _estimate_at(pose: Pose, hyps: PoseHypotheses | None = None, score: float = 0.0):
    """A PoseEstimate whose final pose is ``pose`` (to test the uncertainty on its own)."""
    return PoseEstimate(
        pose=pose,
        score=score,
        hypotheses=hyps if hyps is not None else PoseHypotheses.empty(),
        refined=True,
        failure=None,
        timings={},
    )


def _hyps(poses: list[Pose], scores: list[float]) -> PoseHypotheses:
    s = np.asarray(scores, dtype=np.float64)
    return PoseHypotheses(
        R_cam_obj=np.stack([p.R_cam_obj for p in poses]),
        t_cam_obj=np.stack([p.t_cam_obj for p in poses]),
        score=s,
        mask_score=s * 0.5,
        corr_score=s * 0.5,
    )


def _about_axis(pose: Pose, axis: str, deg: float) -> Pose:
    """``pose`` composed with a rotation about the object's own axis (through its origin)."""
    S = Rotation.from_euler(axis, deg, degrees=True).as_matrix()
    return Pose(pose.R_cam_obj @ S, pose.t_cam_obj)


def _blurred(obs: CropObservation, sigma_px: float) -> CropObservation:
    q = gaussian_filter(np.asarray(obs.queries), sigma=(sigma_px, sigma_px, 0))
    return CropObservation(obs.mask_logits, q, obs.K_crop)


def _assert_valid_covariance(cov: np.ndarray) -> None:
    assert cov.shape == (6, 6) and cov.dtype == np.float64
    assert np.all(np.isfinite(cov))
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0


# ------------------------------------------------------------------ covariance
def test_covariance_is_larger_for_a_blurred_oracle(mug):
    c = mug.crop(np.random.default_rng(0), res=96, band=0.0)
    est = _estimate_at(c.pose)
    # the likelihood part alone (no model-error term)
    sharp = estimate_pose_covariance(c.obs, mug.surface, est, model_std_px=0.0)
    blurred = estimate_pose_covariance(_blurred(c.obs, 2.0), mug.surface, est, model_std_px=0.0)
    assert sharp.method == blurred.method == "hessian"
    assert sharp.n_clipped == blurred.n_clipped == 0  # neither floor nor cap decides
    for cov in (sharp.covariance, blurred.covariance):
        _assert_valid_covariance(cov)
    # larger in every coordinate, and in volume
    assert np.all(np.diag(blurred.covariance) > 1.2 * np.diag(sharp.covariance))
    assert np.linalg.slogdet(blurred.covariance)[1] > np.linalg.slogdet(sharp.covariance)[1] + 3
    # a softer distribution (lower query scale) is less certain too
    soft = mug.crop(np.random.default_rng(0), res=96, band=0.0, query_scale=5.0)
    cov_soft = pose_covariance(soft.obs, mug.surface, _estimate_at(soft.pose), model_std_px=0.0)
    assert np.trace(cov_soft[:3, :3]) > np.trace(sharp.covariance[:3, :3])
    assert np.trace(cov_soft[3:, 3:]) > np.trace(sharp.covariance[3:, 3:])
    # with the default model-error term (the same for both: same pose, same visible surface)
    cov_s = pose_covariance(c.obs, mug.surface, est)
    cov_b = pose_covariance(_blurred(c.obs, 2.0), mug.surface, est)
    assert np.linalg.eigvalsh(cov_b - cov_s).min() > -1e-9 * np.abs(cov_s).max()
    assert np.trace(cov_b[:3, :3]) > np.trace(cov_s[:3, :3])
    assert np.trace(cov_b[3:, 3:]) > np.trace(cov_s[3:, 3:])


def test_combined_information_replaces_the_non_positive_directions():
    """The Hessian's eigen-directions with a curvature below ``min_ratio`` of the calibrated
    Fisher's take the Fisher restricted to their subspace, scaled by the crop's own median
    Hessian-to-Fisher ratio; the others keep the Hessian's curvature."""
    V = Rotation.from_euler("xyz", [0.3, -0.5, 0.9]).as_matrix()
    V = np.block([[V, np.zeros((3, 3))], [np.zeros((3, 3)), V.T]])  # an orthonormal basis
    lam = np.array([-2.0, 0.001, 3.0, 5.0, 8.0, 20.0])
    H = (V * lam) @ V.T
    F = 100.0 * np.eye(6) + 10.0 * np.outer(V[:, 0], V[:, 1] + V[:, 0])
    F = 0.5 * (F + F.T)
    info, n_fb, s = combined_information(H, F, 0.1)
    f = np.einsum("ik,ij,jk->k", V, F, V)
    ratios = lam[1:] / f[1:]
    assert s == pytest.approx(np.median(ratios))
    assert n_fb == 2  # the negative one and the one at 0.001 (below 0.1 x s x v^T F v)
    np.testing.assert_allclose(V[:, 2:].T @ info @ V[:, 2:], np.diag(lam[2:]), atol=1e-9)
    N = V[:, :2]
    np.testing.assert_allclose(N.T @ info @ N, s * (N.T @ F @ N), rtol=1e-9)
    np.testing.assert_allclose(V[:, 2:].T @ info @ N, 0.0, atol=1e-9)
    assert np.linalg.eigvalsh(info).min() > 0
    # min_ratio 0: only the non-positive direction falls back
    assert combined_information(H, F, 0.0)[1] == 1
    # a positive definite Hessian is kept as it is
    Hp = (V * np.abs(lam)) @ V.T
    info_p, n_p, _ = combined_information(Hp, F, 0.0)
    assert n_p == 0
    np.testing.assert_allclose(info_p, Hp, atol=1e-9)


def test_covariance_where_the_hessian_is_not_positive_uses_the_fisher(objects, mug):
    """Sparse keys (1,500 samples on the mug, the density of the pipeline tests) under a sharp
    oracle: the softmax denominators ripple at the sample spacing and the finite-difference
    Hessian at the TRUE pose has a negative eigenvalue (measured -5.9 on this crop). Its
    direction takes the calibrated empirical Fisher: nothing at the cap, and the blurred
    oracle (whose Hessian is positive there) is still less certain in every coordinate.
    Without the fallback this direction gets the 1-diameter cap and the sharp covariance is
    the larger one (measured with the fallback disabled: n_clipped 1, largest translation
    variance 4.3e3 mm^2 against 6.9 mm^2 for the blurred oracle)."""
    ss = even_surface_samples(objects[1], 1_500)
    sparse = oracle_surface(ss.points, ss.normals, objects[1].diameter, mug.key_fn,
                            objects[1].normalize)  # fmt: skip
    c = mug.crop(np.random.default_rng(0), res=96, band=0.0)
    est = _estimate_at(c.pose)
    sharp = estimate_pose_covariance(c.obs, sparse, est, model_std_px=0.0)
    blurred = estimate_pose_covariance(_blurred(c.obs, 2.0), sparse, est, model_std_px=0.0)
    lam, V = np.linalg.eigh(sharp.hessian)
    assert lam[0] < 0  # the case this test is about
    assert sharp.method == blurred.method == "hessian"
    assert sharp.n_fallback >= 1 and sharp.fisher_scale > 0
    assert sharp.n_clipped == blurred.n_clipped == 0
    for cov in (sharp.covariance, blurred.covariance):
        _assert_valid_covariance(cov)
    # the negative direction now carries information, more for the sharp oracle
    v = V[:, 0]
    assert v @ sharp.information @ v > 0
    assert v @ blurred.information @ v < v @ sharp.information @ v
    d = objects[1].diameter
    assert np.linalg.eigvalsh(sharp.covariance[:3, :3]).max() < (0.02 * d) ** 2
    assert np.all(np.diag(blurred.covariance) > 1.2 * np.diag(sharp.covariance))
    assert np.linalg.slogdet(blurred.covariance)[1] > np.linalg.slogdet(sharp.covariance)[1] + 3
    # with the default model-error term
    cov_s = pose_covariance(c.obs, sparse, est)
    cov_b = pose_covariance(_blurred(c.obs, 2.0), sparse, est)
    assert np.linalg.eigvalsh(cov_b - cov_s).min() > -1e-6 * np.abs(cov_s).max()
    assert np.trace(cov_b[:3, :3]) > np.trace(cov_s[:3, :3])
    assert np.trace(cov_b[3:, 3:]) > np.trace(cov_s[3:, 3:])


def test_model_error_term_is_pixels_of_image_motion(mug):
    """``Q`` measures mean squared pixel motion; the default covariance contains
    ``0.5^2 Q^-1`` (mapped to the output coordinates)."""
    from surfemb_core.pose.uncertainty import image_motion_metric, theta_jacobian

    c = mug.crop(np.random.default_rng(5), res=96, band=0.0)
    prob, _ = build_likelihood(c.obs, mug.surface, c.pose)
    Q = image_motion_metric(prob)
    px_mm = c.pose.t_cam_obj[2] / c.obs.K_crop[0, 0]
    d = np.array([0, 0, 0, px_mm, 0, 0])  # theta: 1 px-equivalent translation along x
    assert d @ Q @ d == pytest.approx(1.0, rel=0.15)  # every sample moves about 1 px
    # brute force: mean squared displacement of the projections for a small offset
    K = c.obs.K_crop
    X = (prob.y + prob.centroid).numpy()

    def proj(P):
        uv = P @ K.T
        return uv[:, :2] / uv[:, 2:]

    for k in range(6):
        e = np.zeros(6)
        e[k] = 0.01 * px_mm
        R, t = prob.pose(e, c.pose.R_cam_obj, c.pose.t_cam_obj)
        R0, t0 = c.pose.R_cam_obj, c.pose.t_cam_obj
        moved = X @ (R @ R0.T).T + (t - R @ R0.T @ t0)
        msd = np.mean(np.sum((proj(moved) - proj(X)) ** 2, axis=1))
        assert msd == pytest.approx(e @ Q @ e, rel=0.02)
    J = theta_jacobian(c.pose.t_cam_obj, prob.centroid.numpy(), prob.scale)
    cov = pose_covariance(c.obs, mug.surface, _estimate_at(c.pose))
    lower = J @ (0.25 * np.linalg.inv(Q)) @ J.T
    assert np.linalg.eigvalsh(cov - lower).min() > -1e-9 * np.abs(cov).max()


def test_covariance_units_scale_with_the_scene(mug):
    """The same image of an object twice as large and twice as far: mm^2 x 4, rad^2 x 1."""
    c = mug.crop(np.random.default_rng(1), res=96, band=0.0)
    s = mug.surface
    big = ObjectSurface(np.asarray(s.points) * 2, s.normals, s.keys, s.diameter * 2)
    cov1 = pose_covariance(c.obs, s, _estimate_at(c.pose))
    cov2 = pose_covariance(
        c.obs, big, _estimate_at(Pose(c.pose.R_cam_obj, 2 * c.pose.t_cam_obj))
    )
    np.testing.assert_allclose(cov2[:3, :3], 4 * cov1[:3, :3], rtol=2e-3, atol=1e-9)
    np.testing.assert_allclose(cov2[3:, 3:], cov1[3:, 3:], rtol=2e-3, atol=1e-12)
    np.testing.assert_allclose(cov2[:3, 3:], 2 * cov1[:3, 3:], rtol=2e-3, atol=1e-10)


def test_covariance_is_the_inverse_curvature_in_mm_and_camera_radians(mug):
    """Second differences of the total log-likelihood along pose offsets expressed in the
    output coordinates (mm along camera x, rad about the camera axes) equal ``-d^T Sigma^-1 d``.

    On a blurred oracle (queries smooth at the pixel scale, so the log-likelihood is close to
    quadratic over the offsets used; a sharp oracle's curvature is concentrated within a pixel
    of the optimum and the second differences then depend on the step: measured 1.1 to 3.7 x).
    """
    c = mug.crop(np.random.default_rng(2), res=96, band=0.0)
    obs = _blurred(c.obs, 2.0)
    pose = c.pose
    pc = estimate_pose_covariance(obs, mug.surface, _estimate_at(pose), model_std_px=0.0)
    assert pc.n_clipped == 0
    prob, n_eff = build_likelihood(obs, mug.surface, pose)
    cen = prob.centroid.numpy()
    px_mm = pose.t_cam_obj[2] / c.obs.K_crop[0, 0]  # mm per pixel at the object

    def total_ll(d: np.ndarray) -> float:
        R = Rotation.from_rotvec(d[3:]).as_matrix() @ pose.R_cam_obj
        t = pose.t_cam_obj + d[:3]
        theta = np.concatenate([
            prob.scale * d[3:],
            t - Rotation.from_rotvec(d[3:]).as_matrix() @ (pose.t_cam_obj - cen) - cen,
        ])  # fmt: skip
        R_chk, t_chk = prob.pose(theta, pose.R_cam_obj, pose.t_cam_obj)
        np.testing.assert_allclose(R_chk, R, atol=1e-12)
        np.testing.assert_allclose(t_chk, t, atol=1e-9)
        return -n_eff * prob.objective(theta)[0]

    inv = np.linalg.inv(pc.covariance)
    r = 0.5 * mug.obj.diameter
    offsets = [
        np.array([px_mm, 0, 0, 0, 0, 0]),  # 1 px along camera x
        np.array([0, 0, 0, 0, 0, px_mm / r]),  # about camera z, the rim moves ~1 px
        np.array([0, 0, 0, px_mm / r, 0, 0]),  # about camera x
        np.array([0, -0.7 * px_mm, 0, 0.7 * px_mm / r, 0, 0]),  # a coupled direction
        np.array([0, 0, 3 * px_mm, 0, 0, 0]),  # along the optical axis
    ]
    for d in offsets:
        second = total_ll(d) + total_ll(-d) - 2 * total_ll(np.zeros(6))
        assert second == pytest.approx(-(d @ inv @ d), rel=0.1)


def test_covariance_always_finite_symmetric_positive_definite(mug):
    rng = np.random.default_rng(3)
    c = mug.crop(rng, res=96)
    # at a wrong pose: far off, partly outside the crop, rotated
    wrong = Pose(
        Rotation.from_euler("x", 120, degrees=True).as_matrix() @ c.pose.R_cam_obj,
        c.pose.t_cam_obj + np.array([60.0, 0.0, 150.0]),
    )
    for pose in (c.pose, wrong):
        _assert_valid_covariance(pose_covariance(c.obs, mug.surface, _estimate_at(pose)))
    # nothing visible (behind the camera): the spread fallback, here with no hypotheses: the cap
    behind = Pose(c.pose.R_cam_obj, c.pose.t_cam_obj * np.array([1, 1, -1]))
    pc = estimate_pose_covariance(c.obs, mug.surface, _estimate_at(behind))
    assert pc.method == "spread" and pc.reason is not None
    _assert_valid_covariance(pc.covariance)
    cap = mug.obj.diameter
    assert np.trace(pc.covariance[:3, :3]) >= 3 * cap**2 * 0.99
    # a real estimate, both methods
    res = PoseEstimator(EstimatorConfig(n_samples=800, max_scored=100)).estimate(
        c.obs, mug.surface, torch.Generator().manual_seed(0)
    )
    assert res.pose is not None, res.failure
    for method in ("hessian", "spread"):
        pc = estimate_pose_covariance(c.obs, mug.surface, res, method=method)
        assert pc.method == method
        _assert_valid_covariance(pc.covariance)
    with pytest.raises(ShapeError):
        pose_covariance(c.obs, mug.surface, PoseEstimate(None, -math.inf,
                        PoseHypotheses.empty(), False, "no pose", {}))  # fmt: skip
    with pytest.raises(ConfigError):
        pose_covariance(c.obs, mug.surface, res, method="laplace")
    with pytest.raises(ConfigError):
        pose_covariance(c.obs, mug.surface, res, min_std_px=0.0)
    with pytest.raises(ConfigError):
        pose_covariance(c.obs, mug.surface, res, model_std_px=-1.0)
    with pytest.raises(ConfigError):
        pose_covariance(c.obs, mug.surface, res, min_curvature_ratio=-0.1)


# ------------------------------------------------------------------ distinct hypotheses
def test_near_duplicates_are_merged_and_ranks_sorted(mug):
    gt = Pose(np.eye(3), np.array([0.0, 0.0, 600.0]))
    dup = Pose(Rotation.from_euler("z", 1.0, degrees=True).as_matrix(), gt.t_cam_obj + 2.0)
    far = _about_axis(gt, "x", 90.0)
    far_dup = Pose(far.R_cam_obj, far.t_cam_obj + np.array([1.0, 0, 0]))
    other = Pose(np.eye(3), gt.t_cam_obj + np.array([80.0, 0, 0]))
    hyps = _hyps([gt, dup, far, far_dup, other], [-0.5, -0.6, -0.7, -0.8, -0.9])
    refined = Pose(gt.R_cam_obj, gt.t_cam_obj + 0.5)  # the refined pose stands for hypothesis 0
    alts = distinct_hypotheses(_estimate_at(refined, hyps, -0.5), mug.surface, k=5)
    assert [a.index for a in alts] == [0, 2, 4]
    assert [a.n_merged for a in alts] == [1, 1, 0]
    np.testing.assert_allclose(alts[0].pose.t_cam_obj, refined.t_cam_obj)
    assert alts[0].refined and not alts[1].refined
    assert [a.score for a in alts] == sorted([a.score for a in alts], reverse=True)
    assert alts[1].mask_score == pytest.approx(-0.35)
    assert len(distinct_hypotheses(_estimate_at(refined, hyps), mug.surface, k=2)) == 2
    # NaN (unscored) hypotheses are left out
    hyps_nan = _hyps([gt, far], [-0.5, math.nan])
    assert len(distinct_hypotheses(_estimate_at(gt, hyps_nan), mug.surface, k=3)) == 1
    assert distinct_hypotheses(PoseEstimate(None, -math.inf, hyps, False, "x", {}),
                               mug.surface, k=3) == []  # fmt: skip
    with pytest.raises(ConfigError):
        distinct_hypotheses(_estimate_at(gt, hyps), mug.surface, k=0)
    with pytest.raises(ShapeError):
        distinct_hypotheses(_estimate_at(gt, hyps), mug.surface, k=2, symmetries=np.eye(4))


def test_symmetric_poses_merged_without_annotation_when_appearance_agrees(objects, can):
    gt = Pose(Rotation.from_euler("x", 70, degrees=True).as_matrix(), np.array([0, 0, 600.0]))
    spun = _about_axis(gt, "z", 60.0)  # about the can's symmetry axis: same geometry
    tilted = _about_axis(gt, "x", 90.0)  # a different pose
    hyps = _hyps([gt, spun, tilted], [-0.5, -0.6, -0.7])
    est = _estimate_at(gt, hyps)
    # symmetric geometry and axially symmetric keys: the spun pose is the same pose
    alts = distinct_hypotheses(est, can.surface, k=5)
    assert [a.index for a in alts] == [0, 2] and alts[0].n_merged == 1
    # the same with the object's symmetry annotation (BOP MSSD rule)
    syms = can.obj.symmetries.transforms(continuous_step_deg=5.0)
    assert [a.index for a in distinct_hypotheses(est, can.surface, 5, symmetries=syms)] == [0, 2]
    # the can's geometry with asymmetric keys (a printed label): the spin is visible
    labelled = _Obj(objects[3], fourier_key_fn(12, 1.0, seed=0))
    assert [a.index for a in distinct_hypotheses(est, labelled.surface, k=5)] == [0, 1, 2]
    # an asymmetric object: rotating about its z axis is a different pose
    assert [a.index for a in distinct_hypotheses(est, labelled.surface, 5,
                                                 symmetries=np.eye(4)[None])] == [0, 1, 2]


def test_alternatives_of_a_real_estimate_are_pairwise_distinct(can):
    from surfemb_core.eval.metrics import mssd

    rng = np.random.default_rng(4)
    c = can.crop(rng, res=96)
    cfg = EstimatorConfig(n_samples=800, max_scored=100, refine_max_iter=10, score_all=True)
    res = PoseEstimator(cfg).estimate(c.obs, can.surface, torch.Generator().manual_seed(0))
    assert res.pose is not None, res.failure
    syms = can.obj.symmetries.transforms(continuous_step_deg=5.0)
    alts = distinct_hypotheses(res, can.surface, k=4, symmetries=syms)
    assert 1 <= len(alts) <= 4 and alts[0].index == 0
    scores = [a.score for a in alts]
    assert scores == sorted(scores, reverse=True)
    n = can.surface.n_points
    pts = np.asarray(can.surface.points)[np.linspace(0, n - 1, 256).round().astype(int)]
    for i in range(len(alts)):
        for j in range(i):
            d = mssd(alts[i].pose, alts[j].pose, pts, syms)
            assert d >= 0.1 * can.obj.diameter - 1e-6
    free = distinct_hypotheses(res, can.surface, k=4)  # annotation-free rule
    assert 1 <= len(free) <= 4 and free[0].index == 0
