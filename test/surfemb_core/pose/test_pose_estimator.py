"""PoseEstimator on synthetic oracle crops (known pose, known key function; no network)."""

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

import surfemb_core
from surfemb_core.errors import ConfigError, IntrinsicsError, RenderError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import rotation_angle
from surfemb_core.objects.model import load_bop_models
from surfemb_core.objects.sampling import even_surface_samples
from surfemb_core.pose import (
    CropObservation,
    EstimatorConfig,
    ObjectSurface,
    PoseEstimator,
    downsample_intrinsics,
)
from surfemb_core.pose.depth import adjust_depth
from surfemb_core.pose.estimator import crop_generators
from surfemb_core.pose.scoring import zbuffer, zbuffer_indices
from surfemb_core.pose.synthetic import (
    axial_key_fn,
    fourier_key_fn,
    make_oracle_crop,
    oracle_surface,
)

ASSETS = Path(surfemb_core.__file__).parent / "assets" / "objects"
FAST = EstimatorConfig(n_samples=2_000, max_scored=200)


def _mssd(est: Pose, gt: Pose, pts: np.ndarray, syms: np.ndarray | None = None) -> float:
    syms = np.eye(4)[None] if syms is None else syms
    q = est.transform(pts)
    best = np.inf
    for S in syms:
        p = gt.transform(pts @ S[:3, :3].T + S[:3, 3])
        best = min(best, float(np.linalg.norm(q - p, axis=1).max()))
    return best


def _mspd(est: Pose, gt: Pose, K: np.ndarray, pts: np.ndarray) -> float:
    def proj(p):
        uv = p @ K.T
        return uv[:, :2] / uv[:, 2:]

    return float(np.linalg.norm(proj(est.transform(pts)) - proj(gt.transform(pts)), axis=1).max())


class _Scene:
    def __init__(self, obj, n, key_fn, cache):
        self.obj = obj
        ss = even_surface_samples(obj, n, cache_dir=cache)
        self.points, self.normals = ss.points, ss.normals
        self.key_fn = key_fn
        self.surface = oracle_surface(ss.points, ss.normals, obj.diameter, key_fn, obj.normalize)
        self.verts = np.asarray(obj.mesh.vertices)
        try:
            from surfemb_core.render.renderer import Renderer

            self._renderer = Renderer()
            self.render(np.array([[300.0, 0, 111.5], [0, 300, 111.5], [0, 0, 1]]),
                        Pose(np.eye(3), np.array([0, 0, 600.0])), 224)  # fmt: skip
        except (ImportError, RenderError):  # no GL here: point z-buffer of the samples
            self._renderer = None

    def render(self, K, pose, res):
        r = self._renderer.render_object(self.obj, K, pose, res, res)
        return r.coords, r.mask, r.depth

    def crop(self, rng, **kw):
        render = self.render if self._renderer is not None else None
        return make_oracle_crop(
            rng, self.points, self.normals, self.obj.diameter, self.key_fn, self.obj.normalize,
            render=render, **kw,
        )  # fmt: skip


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread_module):
    """The test machine is shared: small torch ops on 2 contended threads spin for ages."""


@pytest.fixture(scope="module")
def objects():
    return load_bop_models(ASSETS)


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("samples")


@pytest.fixture(scope="module")
def mug(objects, cache):
    return _Scene(objects[1], 10_000, fourier_key_fn(12, 1.0, seed=0), cache)


@pytest.fixture(scope="module")
def can(objects, cache):
    return _Scene(objects[3], 10_000, axial_key_fn(12, 1.0, seed=0), cache)


def test_oracle_recovery_and_refinement(mug):
    rng = np.random.default_rng(0)
    est = PoseEstimator(FAST)
    ok, mspd_init, mspd_ref = 0, [], []
    for i in range(20):
        c = mug.crop(rng)
        r = est.estimate(c.obs, mug.surface, torch.Generator().manual_seed(i))
        assert r.pose is not None, r.failure
        assert r.refined and r.initial_pose is not None
        ok += _mssd(r.pose, c.pose, mug.verts) < 0.1 * mug.obj.diameter
        mspd_init.append(_mspd(r.initial_pose, c.pose, c.obs.K_crop, mug.verts))
        mspd_ref.append(_mspd(r.pose, c.pose, c.obs.K_crop, mug.verts))
        assert set(r.timings) >= {"normalisers", "sampling", "p3p", "scoring", "refine", "total"}
    assert ok >= 19
    assert np.median(mspd_ref) < np.median(mspd_init)


def test_cylinder_correct_up_to_symmetry(can):
    syms = can.obj.symmetries.transforms(continuous_step_deg=2.0)
    rng = np.random.default_rng(1)
    est = PoseEstimator(FAST)
    ok = 0
    for i in range(5):
        c = can.crop(rng)
        r = est.estimate(c.obs, can.surface, torch.Generator().manual_seed(i))
        assert r.pose is not None, r.failure
        ok += _mssd(r.pose, c.pose, can.verts, syms) < 0.1 * can.obj.diameter
    assert ok >= 4


def test_depth_adjustment_corrects_injected_error(mug):
    rng = np.random.default_rng(2)
    c = mug.crop(rng, band=0.0)
    wrong_t = c.pose.t_cam_obj * 1.1
    q = torch.as_tensor(c.obs.queries)
    t_new = adjust_depth(
        c.pose.R_cam_obj, wrong_t, torch.as_tensor(c.depth),
        torch.sigmoid(torch.as_tensor(c.obs.mask_logits)), q.norm(dim=2),
        torch.as_tensor(mug.points), torch.as_tensor(mug.normals), c.obs.K_crop,
    )  # fmt: skip
    z_true = c.pose.t_cam_obj[2]
    assert abs(wrong_t[2] - z_true) / z_true > 0.09
    assert abs(t_new[2] - z_true) / z_true < 0.01
    assert np.linalg.norm(t_new - c.pose.t_cam_obj) / z_true < 0.01


def test_estimate_with_depth_crop(mug):
    rng = np.random.default_rng(3)
    c = mug.crop(rng)
    obs = CropObservation(c.obs.mask_logits, c.obs.queries, c.obs.K_crop, depth=c.depth)
    r = PoseEstimator(FAST).estimate(obs, mug.surface, torch.Generator().manual_seed(0))
    assert r.pose is not None and r.depth_adjusted
    z = c.pose.t_cam_obj[2]
    assert abs(r.pose.t_cam_obj[2] - z) / z < 0.01
    assert "depth" in r.timings


def test_same_seed_same_hypotheses(mug):
    c = mug.crop(np.random.default_rng(4))
    est = PoseEstimator(EstimatorConfig(n_samples=500, max_scored=100, refine=False))
    a = est.estimate(c.obs, mug.surface, torch.Generator().manual_seed(7))
    b = est.estimate(c.obs, mug.surface, torch.Generator().manual_seed(7))
    d = est.estimate(c.obs, mug.surface, torch.Generator().manual_seed(8))
    assert np.array_equal(a.hypotheses.R_cam_obj, b.hypotheses.R_cam_obj)
    assert np.array_equal(a.hypotheses.t_cam_obj, b.hypotheses.t_cam_obj)
    assert np.array_equal(a.hypotheses.score, b.hypotheses.score, equal_nan=True)
    assert not np.array_equal(a.hypotheses.t_cam_obj, d.hypotheses.t_cam_obj)


def test_scores_are_consistent_and_sorted(mug):
    c = mug.crop(np.random.default_rng(5))
    cfg = EstimatorConfig(n_samples=500, max_scored=100, refine=False, score_all=True)
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    h = r.hypotheses
    assert len(h) == 100 and h.n_sampled == 500 and set(h.n_pruned) == {
        "span", "p3p", "depth", "facing"
    }  # fmt: skip
    fin = np.isfinite(h.score)
    assert np.all(np.diff(h.score[fin]) <= 0)
    expect = h.mask_score / np.log(2) + h.corr_score / np.log(mug.surface.n_points)
    np.testing.assert_allclose(h.score[fin], expect[fin], rtol=1e-5)
    assert np.all(h.corr_score[fin] <= 0) and np.all(h.mask_score <= 0)
    # the bound-pruned default picks the same best hypothesis
    r2 = PoseEstimator(EstimatorConfig(n_samples=500, max_scored=100, refine=False)).estimate(
        c.obs, mug.surface, torch.Generator().manual_seed(0)
    )
    np.testing.assert_allclose(r2.hypotheses.t_cam_obj[0], h.t_cam_obj[0])
    assert r2.score == pytest.approx(r.score)


def test_estimate_batch_matches_sequential(mug, monkeypatch):
    """Batched normalisers, P3P batched across crops in lockstep (one worker) and worker
    threads leave every crop's result bit-identical; the lockstep makes fewer P3P calls."""
    from surfemb_core.pose import estimator as estimator_module

    calls = []
    p4p = estimator_module.p4p_select

    def spy(bearings, points):
        calls.append(int(bearings.shape[0]))
        return p4p(bearings, points)

    monkeypatch.setattr(estimator_module, "p4p_select", spy)
    rng = np.random.default_rng(6)
    crops = [mug.crop(rng) for _ in range(3)]
    # chunks of 100 sets: the stopping rule ends the crops after different numbers of rounds
    cfg = EstimatorConfig(n_samples=1_200, max_scored=100, sampling_chunk=100,
                          refine_max_iter=5, refine_top_k=2)  # fmt: skip
    est = PoseEstimator(cfg)
    gens = crop_generators(torch.Generator().manual_seed(3), 3)
    seq = [est.estimate(c.obs, mug.surface, g) for c, g in zip(crops, gens)]
    rounds = [r.hypotheses.n_sampled // 100 for r in seq]
    assert len(calls) == sum(rounds) and len(set(rounds)) > 1, rounds
    for workers in (1, 2):
        calls.clear()
        bat = PoseEstimator(dataclasses.replace(cfg, batch_workers=workers)).estimate_batch(
            [c.obs for c in crops], [mug.surface] * 3, torch.Generator().manual_seed(3)
        )
        assert len(calls) == (max(rounds) if workers == 1 else sum(rounds))
        for a, b in zip(seq, bat):
            np.testing.assert_array_equal(a.hypotheses.t_cam_obj, b.hypotheses.t_cam_obj)
            np.testing.assert_array_equal(a.hypotheses.score, b.hypotheses.score)
            np.testing.assert_array_equal(a.pose.R_cam_obj, b.pose.R_cam_obj)
            np.testing.assert_array_equal(a.pose.t_cam_obj, b.pose.t_cam_obj)


def test_warm_start_is_cheaper_at_equal_accuracy(mug):
    """Tracking: the previous pose as prior needs far fewer hypotheses for the same result.

    The work is compared by counts (sets drawn, hypotheses scored), not by CPU seconds, which
    move with the machine's load; ``benchmarks`` and the slow pipeline test time it."""
    from surfemb_core.geometry.rotations import axis_angle_to_matrix

    rng = np.random.default_rng(12)
    first = mug.crop(rng)
    cold_cfg = EstimatorConfig(n_samples=3_000, max_scored=300, refine_top_k=1)
    cold, warm = PoseEstimator(cold_cfg), PoseEstimator(
        dataclasses.replace(cold_cfg, prior_n_samples=200, prior_max_scored=20)
    )
    gt = first.pose
    ok_cold = ok_warm = 0
    n_cold, n_warm = [], []
    prev = None
    for i in range(4):
        # the object moves a little between frames (3 degrees, 5 mm)
        dR = axis_angle_to_matrix(rng.normal(size=3) * np.radians(3.0) / np.sqrt(3))
        gt = Pose(dR @ gt.R_cam_obj, gt.t_cam_obj + rng.normal(size=3) * 5.0 / np.sqrt(3))
        c = mug.crop(rng, pose=gt)
        rc = cold.estimate(c.obs, mug.surface, torch.Generator().manual_seed(i))
        rw = warm.estimate(c.obs, mug.surface, torch.Generator().manual_seed(i),
                           prior=prev if prev is not None else rc.pose)  # fmt: skip
        prev = rw.pose
        assert rw.hypotheses.n_prior == 1 and rw.hypotheses.n_sampled <= 200
        ok_cold += _mssd(rc.pose, c.pose, mug.verts) < 0.1 * mug.obj.diameter
        ok_warm += _mssd(rw.pose, c.pose, mug.verts) < 0.1 * mug.obj.diameter
        assert len(rw.hypotheses) <= 21  # the prior and at most prior_max_scored sampled
        n_cold.append(rc.hypotheses.n_sampled)
        n_warm.append(rw.hypotheses.n_sampled)
    assert ok_warm >= ok_cold >= 3
    assert np.median(n_warm) * 5 <= np.median(n_cold)


def test_top_k_refinement_records_candidates(mug):
    c = mug.crop(np.random.default_rng(13))
    cfg = EstimatorConfig(n_samples=1_000, max_scored=200, refine_top_k=3, refine_max_iter=10)
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    assert 1 <= len(r.candidates) <= 3
    idx = [i for i, _, _ in r.candidates]
    assert idx[0] == 0 and idx == sorted(idx) and r.refined_from in idx
    vals = [v for _, _, v in r.candidates]
    assert vals[idx.index(r.refined_from)] == max(vals)


def test_every_refinement_gets_the_outline_term(mug, monkeypatch):
    """The exploration rounds get ``refine_outline_explore`` and the polish ``refine_outline``
    (on by default), with the crop's outline-distance field (one array, shared) and the free
    mask offset; both weights 0 leave the term off and compute no field."""
    import surfemb_core.pose.estimator as estimator_module
    from surfemb_core.pose.outline import outline_distance

    calls, offsets = [], []
    real = estimator_module.refine_pose

    def spy(*args, **kw):
        calls.append((kw.get("outline"), kw.get("outline_field")))
        offsets.append(kw.get("outline_free_offset"))
        return real(*args, **kw)

    monkeypatch.setattr(estimator_module, "refine_pose", spy)
    c = mug.crop(np.random.default_rng(5))
    cfg = dataclasses.replace(FAST, refine_explore_rounds=2)
    assert (cfg.refine_outline, cfg.refine_outline_explore) == (3.0, 0.3)
    assert cfg.refine_outline_free_offset
    PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    assert [w for w, _ in calls] == [cfg.refine_outline_explore] * 2 + [cfg.refine_outline]
    assert offsets == [True] * 3
    fields = [f for _, f in calls]
    assert all(f is fields[0] for f in fields)
    np.testing.assert_array_equal(fields[0], outline_distance(c.obs.mask_logits))
    calls.clear()
    off = dataclasses.replace(FAST, refine_explore_rounds=2, refine_outline=0.0,
                              refine_outline_explore=0.0)  # fmt: skip
    PoseEstimator(off).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    assert calls and all(w == 0.0 and f is None for w, f in calls)


def test_small_object_window(mug):
    """A 36 px mug in a 224 px crop: the authors' rules prune every true pose; the window works.

    MSPD is the measure here: 1 px of a 36 px silhouette is 3 % of the depth (MSSD 0.2 d).
    """
    c = mug.crop(np.random.default_rng(15), span=36 / 224, band=0.0)
    kw = dict(n_samples=2_000, max_scored=200, refine_max_iter=20)
    g = torch.Generator().manual_seed(0)
    r = PoseEstimator(EstimatorConfig(**kw)).estimate(c.obs, mug.surface, g)
    assert r.pose is not None, r.failure
    assert _mspd(r.pose, c.pose, c.obs.K_crop, mug.verts) < 3.0
    a = PoseEstimator(EstimatorConfig.authors(**kw)).estimate(
        c.obs, mug.surface, torch.Generator().manual_seed(0)
    )
    assert a.pose is None or _mspd(a.pose, c.pose, c.obs.K_crop, mug.verts) > 3.0


def test_valid_mask_shape_is_checked(mug):
    c = mug.crop(np.random.default_rng(16))
    with pytest.raises(ShapeError):
        CropObservation(c.obs.mask_logits, c.obs.queries, c.obs.K_crop, valid=np.ones((3, 3)))


def test_prior_type_is_checked(mug):
    c = mug.crop(np.random.default_rng(14))
    with pytest.raises(ShapeError):
        PoseEstimator(FAST).estimate(c.obs, mug.surface, None, prior=[np.eye(4)])


def test_no_pose_outcomes(mug):
    c = mug.crop(np.random.default_rng(7))
    est = PoseEstimator(FAST)
    g = torch.Generator().manual_seed(0)
    q = c.obs.queries.copy()
    q[5, 5, 0] = np.nan
    r = est.estimate(CropObservation(c.obs.mask_logits, q, c.obs.K_crop), mug.surface, g)
    assert r.pose is None and "non-finite" in r.failure and r.score == -np.inf
    bg = np.full_like(c.obs.mask_logits, -20.0)
    r = est.estimate(CropObservation(bg, c.obs.queries, c.obs.K_crop), mug.surface, g)
    assert r.pose is None and "background" in r.failure
    huge = ObjectSurface(mug.surface.points, mug.surface.normals, mug.surface.keys, 1e7)
    r = est.estimate(c.obs, huge, g)  # every hypothesis fails the depth rule
    assert r.pose is None and "survived" in r.failure
    assert r.hypotheses.n_pruned["depth"] > 0 and len(r.hypotheses) == 0
    assert "total" in r.timings


def test_input_errors(mug):
    c = mug.crop(np.random.default_rng(8))
    est = PoseEstimator(FAST)
    with pytest.raises(ShapeError):
        CropObservation(c.obs.mask_logits[:-1], c.obs.queries, c.obs.K_crop)
    with pytest.raises(ShapeError):
        CropObservation(c.obs.mask_logits, c.obs.queries, c.obs.K_crop, depth=np.zeros((3, 3)))
    with pytest.raises(IntrinsicsError):
        CropObservation(c.obs.mask_logits, c.obs.queries, np.zeros((3, 3)))
    with pytest.raises(IntrinsicsError):
        CropObservation(c.obs.mask_logits, c.obs.queries, np.eye(2))
    with pytest.raises(ShapeError):  # E mismatch
        est.estimate(CropObservation(c.obs.mask_logits, c.obs.queries[..., :6], c.obs.K_crop),
                     mug.surface)  # fmt: skip
    with pytest.raises(ShapeError):
        ObjectSurface(mug.points, mug.normals[:-1], mug.surface.keys, 100.0)
    with pytest.raises(ShapeError):
        ObjectSurface(mug.points, mug.normals, mug.surface.keys, -1.0)
    with pytest.raises(ConfigError):
        PoseEstimator(config={"gamma": 1.5})


def test_downsample_intrinsics_maps_pixel_centres():
    K = np.array([[500.0, 0, 111.5], [0, 480, 100.2], [0, 0, 1]])
    Kd = downsample_intrinsics(K, 3)
    X = np.array([[10.0, -20, 700], [-30, 5, 650]])
    uv = X @ K.T
    uv = uv[:, :2] / uv[:, 2:]
    uvd = X @ Kd.T
    uvd = uvd[:, :2] / uvd[:, 2:]
    # full-resolution pixel 3 i + 1 is the centre of pooled pixel i
    np.testing.assert_allclose(uvd, (uv - 1) / 3, atol=1e-9)


def test_zbuffer_matches_naive():
    g = torch.Generator().manual_seed(0)
    pts = torch.randn(300, 3, generator=g) * 30
    R = torch.eye(3)[None].repeat(2, 1, 1)
    R[1] = torch.tensor([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    t = torch.tensor([[0.0, 0, 400], [5, 0, 300]])
    K = torch.tensor([[100.0, 0, 15.5], [0, 100, 15.5], [0, 0, 1]])
    idx, depth = zbuffer(R, t, pts, K, 32, 32)
    for b in range(2):
        cam = pts.double() @ R[b].double().T + t[b].double()
        uv = cam @ K.double().T
        u = torch.floor(uv[:, 0] / uv[:, 2] + 0.5).long()
        v = torch.floor(uv[:, 1] / uv[:, 2] + 0.5).long()
        ref = np.full(32 * 32, -1)
        zref = np.full(32 * 32, np.inf)
        for i in range(300):
            if 0 <= u[i] < 32 and 0 <= v[i] < 32:
                p = int(v[i] * 32 + u[i])
                if cam[i, 2] < zref[p]:
                    zref[p], ref[p] = float(cam[i, 2]), i
        np.testing.assert_array_equal(idx[b].numpy(), ref)
        np.testing.assert_allclose(depth[b].numpy(), zref, rtol=1e-5)
    fast = zbuffer_indices(R, t, pts, K, 32, 32)
    assert float((fast == idx).float().mean()) > 0.999  # ties of 15-bit depth steps aside


def _refine_problem(outlier: float, dtype=torch.float64):
    from surfemb_core.pose.refine import RefineProblem

    g = torch.Generator().manual_seed(0)
    h = w = 40
    e = 4
    img = torch.randn(h * w, 4, e + 1, generator=g, dtype=torch.float64).to(dtype)
    y = torch.randn(50, 3, generator=g, dtype=torch.float64) * 10
    return RefineProblem(
        y=y, centroid=torch.tensor([0.0, 0.0, 400.0], dtype=torch.float64),
        keys=torch.randn(50, e + 1, generator=g, dtype=torch.float64).to(dtype), image=img,
        K=np.array([[200.0, 0, 19.5], [0, 200, 19.5], [0, 0, 1]]), h=h, w=w, scale=30.0,
        outlier=outlier, n_keys=3,
    )  # fmt: skip


def _force_path(prob, path: str) -> None:
    """Select the objective's implementation: the compiled kernel, NumPy, or torch (CUDA's)."""
    if path == "kernel":
        from surfemb_core.pose.kernels import HAVE_NUMBA

        if not HAVE_NUMBA:
            pytest.skip("numba not installed")
        assert prob._kernel is not None
    if path in ("numpy", "torch"):
        object.__setattr__(prob, "_kernel", None)
    if path == "torch":
        object.__setattr__(prob, "_np", None)


@pytest.mark.parametrize("path", ["kernel", "numpy", "torch"])
@pytest.mark.parametrize("outlier", [0.0, 0.1])
def test_refinement_gradient_matches_finite_differences(mug, outlier, path):
    prob = _refine_problem(outlier)
    _force_path(prob, path)
    theta = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 1.0])
    f, grad = prob.objective(theta)
    num = np.zeros(6)
    for k in range(6):
        d = np.zeros(6)
        d[k] = 1e-6
        num[k] = (prob.objective(theta + d)[0] - prob.objective(theta - d)[0]) / 2e-6
    np.testing.assert_allclose(grad, num, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("path", ["kernel", "numpy"])
@pytest.mark.parametrize("outlier", [0.0, 0.1])
def test_refinement_objective_cpu_paths_equal_torch(outlier, path):
    """The CPU objectives (the compiled kernel, NumPy) and the torch one (CUDA's) agree,
    float32 data as in use, at poses that project some points outside the crop (clamped)."""
    prob = _refine_problem(outlier, torch.float32)
    ref = _refine_problem(outlier, torch.float32)
    _force_path(prob, path)
    _force_path(ref, "torch")
    rng = np.random.default_rng(1)
    clamped = 0
    thetas = [rng.normal(size=6) * np.array([0.5, 0.5, 0.5, 2.0, 2.0, 20.0]) for _ in range(5)]
    thetas.append(np.array([0.2, -0.1, 0.3, 70.0, -65.0, 5.0]))  # partly off the crop
    for theta in thetas:
        f_c, g_c = prob.objective(theta)
        f_t, g_t = ref.objective(theta)
        np.testing.assert_allclose(f_c, f_t, rtol=1e-6)
        np.testing.assert_allclose(g_c, g_t, rtol=1e-5, atol=1e-9)
        _, a, _ = ref._forward(theta)
        X = a + ref.centroid + torch.from_numpy(theta[3:])
        px = 200.0 * X[:, 0] / X[:, 2] + 19.5
        py = 200.0 * X[:, 1] / X[:, 2] + 19.5
        clamped += int(((px < 0) | (px > ref.w - 1) | (py < 0) | (py > ref.h - 1)).sum())
    assert clamped > 0  # the clamp's zero gradient is exercised


def test_defaults_full_size(objects):
    """One oracle crop at the default settings with 75,000 surface samples."""
    obj = objects[1]
    scene = _Scene(obj, 75_000, fourier_key_fn(12, 1.0, seed=0), None)
    c = scene.crop(np.random.default_rng(9))
    cfg = EstimatorConfig()
    assert (cfg.gamma, cfg.n_samples, cfg.max_scored, cfg.downsample) == (1.5, 10_000, 1_000, 3)
    r = PoseEstimator(cfg).estimate(c.obs, scene.surface, torch.Generator().manual_seed(0))
    assert r.pose is not None, r.failure
    assert _mssd(r.pose, c.pose, scene.verts) < 0.1 * obj.diameter


def test_sampling_stops_once_enough_hypotheses_survive(mug):
    c = mug.crop(np.random.default_rng(10))
    cfg = EstimatorConfig(n_samples=5_000, max_scored=50, sampling_chunk=200, refine=False,
                          stop_support=0)  # fmt: skip
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    h = r.hypotheses
    assert len(h) == 50 and h.n_survived >= 50
    assert h.n_sampled < 5_000 and h.n_sampled % 200 == 0
    assert sum(h.n_pruned.values()) + h.n_survived == h.n_sampled


def test_num_threads_is_restored(mug):
    c = mug.crop(np.random.default_rng(11))
    before = torch.get_num_threads()
    cfg = EstimatorConfig(n_samples=300, max_scored=50, refine=False, num_threads=2)
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    assert r.pose is not None and torch.get_num_threads() == before


def _basin(h, i: int, cfg: EstimatorConfig, diameter: float) -> int:
    ang = np.degrees(rotation_angle(h.R_cam_obj[i][None], h.R_cam_obj))
    dist = np.linalg.norm(h.t_cam_obj - h.t_cam_obj[i], axis=1)
    same = (ang < cfg.distinct_angle_deg) & (dist < cfg.distinct_translation * diameter)
    return int(same.sum())


def test_adaptive_termination_stops_once_the_best_basin_is_agreed(mug):
    """Sharp crop: drawing stops after a chunk where the best hypothesis has ``stop_support``
    hypotheses in its basin, and the result is what scoring those same draws at once gives."""
    c = mug.crop(np.random.default_rng(21))
    cfg = EstimatorConfig(refine=False, stop_support=10)
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    h = r.hypotheses
    assert r.pose is not None, r.failure
    assert h.n_sampled < cfg.n_samples and h.n_survived < cfg.max_scored
    assert h.n_sampled % cfg.sampling_chunk == 0
    assert _basin(h, 0, cfg, mug.obj.diameter) >= 10
    assert _mssd(r.pose, c.pose, mug.verts) < 0.25 * mug.obj.diameter  # unrefined
    # the same draws without the rule (the scorer's subset is drawn first, so the draws
    # are the same): the same hypotheses and the same best one
    once = dataclasses.replace(cfg, stop_support=0, n_samples=h.n_sampled)
    r0 = PoseEstimator(once).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    h0 = r0.hypotheses
    assert h0.n_sampled == h.n_sampled and len(h0) == len(h)
    np.testing.assert_array_equal(np.sort(h0.t_cam_obj, axis=0), np.sort(h.t_cam_obj, axis=0))
    np.testing.assert_array_equal(h0.R_cam_obj[0], h.R_cam_obj[0])
    assert h0.score[0] == pytest.approx(h.score[0], abs=1e-6)  # s_C batched differently


def test_adaptive_termination_keeps_drawing_without_agreement(mug):
    """Soft crop (flat distributions): hypotheses rarely agree, so every set is drawn."""
    c = mug.crop(np.random.default_rng(22), query_scale=5.0, noise=1.0)
    cfg = EstimatorConfig(refine=False, stop_support=10, n_samples=5_000)
    r = PoseEstimator(cfg).estimate(c.obs, mug.surface, torch.Generator().manual_seed(0))
    h = r.hypotheses
    assert h.n_sampled == cfg.n_samples or h.n_survived >= cfg.max_scored
    assert _basin(h, 0, cfg, mug.obj.diameter) < 10


def test_compiled_visible_points_equal_torch(mug, monkeypatch):
    """The fused visibility loop selects the torch path's samples (the mug's 10,000 samples at
    three poses, one partly outside the crop, one with a validity mask)."""
    import surfemb_core.pose.refine as refine_module
    from surfemb_core.geometry.rotations import random_rotations

    if refine_module.visible_points_kernel is None:
        pytest.skip("numba not installed")
    pts = torch.as_tensor(mug.points, dtype=torch.float32)
    nrm = torch.as_tensor(mug.normals, dtype=torch.float32)
    K = np.array([[300.0, 0.4, 111.5], [0, 298.0, 107.5], [0, 0, 1]])
    valid = torch.ones(224, 224, dtype=torch.bool)
    valid[:, 150:] = False
    rng = np.random.default_rng(4)
    cases = [(np.array([0.0, 0, 600]), None), (np.array([120.0, -40, 500]), None),
             (np.array([10.0, 5, 650]), valid)]  # fmt: skip
    for t, v in cases:
        R = random_rotations(1, rng)[0]
        fast = refine_module.visible_points(R, t, pts, nrm, K, 224, 224, 5.0, v)
        with monkeypatch.context() as m:
            m.setattr(refine_module, "visible_points_kernel", None)
            ref = refine_module.visible_points(R, t, pts, nrm, K, 224, 224, 5.0, v)
        a, b = set(fast.tolist()), set(ref.tolist())
        assert len(b) > 500
        assert len(a ^ b) <= 0.002 * len(b)  # float rounding at pixel edges and the tolerance


def test_refine_min_cos_keeps_exactly_the_frontal_points():
    """``refine_min_cos``'s selection against a per-point loop on a sphere: the visible points
    whose normal is within acos(min_cos) of the line of sight, in their order; every point
    when fewer than a quarter would remain."""
    from surfemb_core.pose.refine import _frontal

    rng = np.random.default_rng(0)
    p = rng.normal(size=(400, 3))
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    pts, nrm = torch.from_numpy(50.0 * n).float(), torch.from_numpy(n).float()
    R, t = np.eye(3), np.array([5.0, -3.0, 400.0])
    vis = torch.from_numpy(np.flatnonzero(n[:, 2] < 0))  # the hemisphere facing the camera
    for min_cos in (0.15, 0.5):
        want = []
        for i in vis.tolist():
            cam = pts[i].double().numpy() @ R.T + t
            cos = -float(np.dot(nrm[i].double().numpy() @ R.T, cam)) / np.linalg.norm(cam)
            if cos >= min_cos:
                want.append(i)
        got = _frontal(vis, R, t, pts, nrm, min_cos).tolist()
        assert got == want and 0 < len(got) < len(vis)
    assert _frontal(vis, R, t, pts, nrm, 0.97).tolist() == vis.tolist()  # 3 to 1/4 left


def test_half_pixel_outline_removes_the_depth_bias_from_the_truth(mug):
    """Refined from the true pose, the plain objective ends too far (its outline points read
    background queries); with the half-pixel outline the mean depth error is near zero."""
    from surfemb_core.pose.refine import refine_pose

    rng = np.random.default_rng(4)
    T = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    S = mug.surface
    dz = {False: [], True: []}
    for _ in range(6):
        c = mug.crop(rng, band=0.0, noise=0.05)
        for half in dz:
            out = refine_pose(
                c.pose.R_cam_obj.copy(), c.pose.t_cam_obj.copy(), T(c.obs.queries), T(S.points),
                T(S.normals), T(S.keys), c.obs.K_crop, S.diameter, 100, 4096, 2, 15_000, 1e-4,
                64, 4096, outlier=0.1, mask_logits=T(c.obs.mask_logits), half_pixel_outline=half,
            )  # fmt: skip
            dz[half].append((out[1][2] - c.pose.t_cam_obj[2]) / S.diameter)
    assert np.mean(dz[False]) > 0.01
    assert abs(np.mean(dz[True])) < 0.5 * np.mean(dz[False])
