"""surfemb_core.pipeline: the ROS-free per-frame path (oracle query model, rendered frames)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from surfemb_core.geometry.pose import Pose
from surfemb_core.pipeline import (
    BoxDetection,
    FrameInput,
    PipelineConfig,
    PipelineParams,
    frame_generator,
    oracle_pipeline,
    synthetic_frame,
)
from surfemb_core.pose import EstimatorConfig

pytestmark = pytest.mark.usefixtures("one_torch_thread")

REPO = Path(__file__).resolve().parents[2]
K = np.array([[420.0, 0.0, 160.0], [0.0, 420.0, 120.0], [0.0, 0.0, 1.0]])
W, H = 320, 240

#: a cheap estimator setting for tests: few hypotheses, short refinement
CHEAP = replace(EstimatorConfig.fast(), n_samples=600, max_scored=120, sampling_chunk=300,
                refine_max_iter=15, min_score_points=500, refine_max_points=1500,
                refine_norm_keys=512, background_norm_keys=512)


def _rot(ax, ay, az):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [ax, ay, az]).as_matrix()


TRUTH = {
    1: Pose(_rot(0.3, 0.2, 0.1), [-70.0, 0.0, 650.0]),
    2: Pose(_rot(1.3, 0.2, 0.4), [70.0, 20.0, 750.0]),
    3: Pose(_rot(0.5, -0.2, 0.1), [0.0, -60.0, 700.0]),
}


@pytest.fixture(scope="module")
def pipe():
    torch.set_num_threads(1)
    params = PipelineParams(pipeline=PipelineConfig(crop_res=64, top_k=3, covariance=True),
                            estimator=CHEAP)
    return oracle_pipeline(params, truth=TRUTH, n_surface_samples=1500, n_render_points=15000)


@pytest.fixture(scope="module")
def frame(pipe):
    fr, _ = synthetic_frame(pipe.objects, TRUTH, K, W, H)
    return fr


def mssd_over_diameter(obj, pose: Pose, gt: Pose) -> float:
    """BOP's symmetry-aware MSSD, as a fraction of the object diameter."""
    from surfemb_core.eval.metrics import mssd
    from surfemb_core.eval.symmetry import object_symmetry_transforms

    pts = np.asarray(obj.mesh.vertices, dtype=np.float64)[::8]
    return mssd(pose, gt, pts, object_symmetry_transforms(obj, 0.05)) / obj.diameter


def test_oracle_recovers_rendered_poses(pipe, frame):
    """Three rendered objects, oracle queries: every pose has MSSD < 0.1 diameter (BOP)."""
    assert [d.obj_id for d in frame.detections] == [1, 2, 3]
    res = pipe.process(frame, (0, 1, 2))
    assert [r.detection.det_id for r in res.instances] == ["det0", "det1", "det2"]
    for r in res.instances:
        assert r.ok, r.failure
        err = mssd_over_diameter(pipe.objects[r.detection.obj_id], r.pose,
                                 TRUTH[r.detection.obj_id])
        assert err < 0.1, (r.detection.obj_id, err)
        # uncertainty products: alternatives best first (the first is the final pose), 6x6 cov
        assert 1 <= len(r.alternatives) <= 3
        np.testing.assert_allclose(r.alternatives[0].pose.t_cam_obj, r.pose.t_cam_obj)
        assert r.covariance.shape == (6, 6)
        assert np.all(np.linalg.eigvalsh(r.covariance) > 0)
    for k in ("select", "crop", "query", "estimate", "uncertainty", "total"):
        assert res.timings[k] >= 0


def test_same_seed_key_same_poses_other_key_other_hypotheses(pipe, frame):
    a = pipe.process(frame, (5, 10, 20))
    b = pipe.process(frame, (5, 10, 20))
    c = pipe.process(frame, (5, 10, 21))
    for x, y, z in zip(a.instances, b.instances, c.instances):
        assert np.array_equal(x.pose.R_cam_obj, y.pose.R_cam_obj)
        assert np.array_equal(x.pose.t_cam_obj, y.pose.t_cam_obj)
        assert np.array_equal(x.covariance, y.covariance)
        assert not np.array_equal(x.estimate.hypotheses.t_cam_obj[:5],
                                  z.estimate.hypotheses.t_cam_obj[:5])


def test_frame_generator_matches_eval_image_generator():
    from surfemb_core.eval.infer import torch_image_generator

    a = torch.rand(5, generator=frame_generator((3, 4, 5)))
    b = torch.rand(5, generator=torch_image_generator(3, 4, 5))
    assert torch.equal(a, b)
    # negative keys (a ROS stamp can be negative) are accepted
    torch.rand(1, generator=frame_generator((0, -1, 5)))


def test_all_crops_of_a_frame_go_through_the_query_model_in_one_call(pipe, frame):
    calls = []
    inner = pipe.query_model

    def counting(crops_rgb, obj_ids, crops, fr):
        calls.append((crops_rgb.shape, list(obj_ids)))
        return inner(crops_rgb, obj_ids, crops, fr)

    pipe.query_model = counting
    try:
        fr = replace(frame, detections=frame.detections * 2)  # 6 detections
        res = pipe.process(fr, (0,))
    finally:
        pipe.query_model = inner
    assert calls == [((6, 64, 64, 3), [1, 2, 3, 1, 2, 3])]
    assert len(res.instances) == 6


def test_skipped_detections_say_why(pipe, frame):
    good = frame.detections[0]
    dets = (
        BoxDetection(99, good.box_xyxy, 0.9, "unknown"),
        BoxDetection(1, [10, 10, 10, 40], 0.9, "zero"),
        BoxDetection(1, [-100, -100, -50, -50], 0.9, "outside"),
        BoxDetection(1, [np.nan, 0, 10, 10], 0.9, "nan"),
        BoxDetection(1, good.box_xyxy, -1.0, "low"),
        good,
    )
    cfg = replace(pipe.config, score_threshold=0.0, max_instances_per_class=1)
    old = pipe.config
    pipe.config = cfg
    try:
        res = pipe.process(replace(frame, detections=dets + (good,)), (0,))
    finally:
        pipe.config = old
    why = {r.detection.det_id + str(i): r.failure for i, r in enumerate(res.instances)}
    assert "unknown object id 99" in why["unknown0"]
    assert "zero or negative size" in why["zero1"]
    assert "outside the 320x240 image" in why["outside2"]
    assert "not 4 finite numbers" in why["nan3"]
    assert "below score_threshold" in why["low4"]
    assert why["det05"] is None  # the first of the two equal-score duplicates is kept
    assert "max_instances_per_class=1" in why["det06"]


def test_frame_input_checks():
    from surfemb_core.errors import IntrinsicsError, ShapeError

    rgb = np.zeros((4, 5, 3), np.uint8)
    with pytest.raises(IntrinsicsError):
        FrameInput(rgb, np.zeros((3, 3)), None, ())
    with pytest.raises(ShapeError, match="depth_mm"):
        FrameInput(rgb, K, np.zeros((4, 6), np.float32), ())
    with pytest.raises(ShapeError, match="uint8"):
        FrameInput(rgb.astype(np.float32), K, None, ())


def test_pipeline_config_ranges():
    from surfemb_core.errors import ConfigError

    for bad in (dict(crop_res=100), dict(max_detections=0), dict(top_k=-1),
                dict(crop_scale=0.0)):
        with pytest.raises(ConfigError):
            PipelineConfig(**bad)


def test_objects_config_one_bad_object_is_reported_and_the_others_load(tmp_path):
    from surfemb_core.objects.model import load_objects_config, load_objects_yaml

    assets = REPO / "surfemb_core" / "assets" / "objects"
    y = tmp_path / "objects.yaml"
    y.write_text(
        "objects:\n"
        f"  - {{id: 1, name: mug, mesh: {assets / 'obj_000001.ply'}, class_ids: [cup, 41]}}\n"
        "  - {id: 2, name: broken, mesh: /nonexistent/mesh.ply}\n"
        f"  - {{id: 3, name: can, mesh: {assets / 'obj_000003.ply'}, units: furlongs}}\n"
        f"  - {{id: 4, name: can2, mesh: {assets / 'obj_000003.ply'}}}\n")
    conf = load_objects_config(y)
    assert sorted(conf.objects) == [1, 4]
    assert conf.class_ids == {"cup": 1, "41": 1, "4": 4, "can2": 4}
    assert set(conf.errors) == {"broken", "can"}
    assert "/nonexistent/mesh.ply" in conf.errors["broken"]
    assert "furlongs" in conf.errors["can"]
    with pytest.raises(Exception, match="nonexistent"):
        load_objects_yaml(y)  # the strict loader still raises at the first bad object


def test_demo_objects_yaml_has_class_ids():
    from surfemb_core.objects.model import load_objects_config

    conf = load_objects_config(REPO / "config" / "objects_demo.yaml")
    assert not conf.errors
    assert {conf.class_ids[str(i)] for i in (1, 2, 3)} == {1, 2, 3}


def test_load_pipeline_with_the_embedded_checkpoint(tmp_path, frame):
    """The real network path: embedded checkpoint + demo objects, one detection, one batch."""
    from surfemb_core.pipeline import load_pipeline

    params = PipelineParams(n_surface_samples=1000, cache_dir=str(tmp_path),
                            pipeline=PipelineConfig(crop_res=64, top_k=0, covariance=False),
                            estimator=replace(CHEAP, refine=False))
    p = load_pipeline(params)
    assert p.obj_ids == [1, 2, 3] and not p.load_errors
    assert p.class_map["mug"] == 1
    res = p.process(replace(frame, detections=frame.detections[:1]), (0,))
    assert len(res.instances) == 1 and res.timings["query"] > 0
    r = res.instances[0]
    assert r.estimate is not None  # a pose or the estimator's reason; no exception


def test_covariance_is_larger_for_a_blurred_oracle(frame, monkeypatch):
    """End to end through the pipeline: flatter correspondence distributions (a blurred
    oracle: queries 4x smaller, so each pixel's distribution over the surface is wider) give
    a larger likelihood covariance (rotation: for every instance; translation: summed over
    the instances), with no direction at the cap.

    The published covariance is the Laplace part plus the model-error term (0.5 px of image
    motion), which on these 64 px crops is 5-1000x the Laplace part and about the same for
    both oracles; so the published one is checked to be the default of
    ``estimate_pose_covariance`` on the pipeline's own crop and refined estimate (captured from
    its call) and far below the cap, and the Laplace part (``model_std_px=0``) of the same
    inputs is compared. Measured 2026-12-18: with the Laplace eigenvalues ``lambda <= 0`` at
    the cap (before the Fisher fallback), 1-2 of 6 directions at the cap in every instance
    (sharp 1, 2, 1; blurred 1, 1, 2); now none clipped, those 1-2 directions from the
    calibrated Fisher, Laplace trace ratios blurred / sharp 3.6, 8.4, 18.9 (translation) and
    9.8, 4.5, 10.2 (rotation).

    Run with both refinement images. The translation contrast is checked on the authors'
    nodes at pixel centres only: with the half-pixel outline (the default since 2026-12-24)
    the mask's outline, the same in both oracles, sets most of the depth curvature, and the
    summed translation traces came out alike (sharp 4.1, blurred 3.5; rotation ratios 3.2, 8.5,
    3.6)."""
    from surfemb_core.pose import uncertainty

    calls = []
    inner = uncertainty.pose_covariance

    def spy(obs, surface, estimate, config=None, **kwargs):
        calls.append((obs, surface, estimate, config, kwargs))
        return inner(obs, surface, estimate, config, **kwargs)

    monkeypatch.setattr(uncertainty, "pose_covariance", spy)
    for half_pixel in (False, True):
        _covariance_contrast(frame, calls, half_pixel)


def _covariance_contrast(frame, calls, half_pixel: bool) -> None:
    from surfemb_core.pose import uncertainty

    cfg = PipelineConfig(crop_res=64, top_k=0, covariance=True)
    # one refinement (no exploration rounds): the covariance is compared at comparable poses;
    # without the outline term (on by default since the fifth 2026-12-24 session), so that both
    # oracles' poses are the optimum of the correspondence likelihood whose curvature the
    # covariance is (with it one instance's rotation trace came out 1.2x as large for the
    # blurred oracle, not more than twice)
    est = replace(CHEAP, refine_explore_rounds=0, refine_half_pixel_outline=half_pixel,
                  refine_outline=0.0, refine_outline_explore=0.0)  # fmt: skip
    params = PipelineParams(pipeline=cfg, estimator=est)
    kw = dict(truth=TRUTH, n_surface_samples=1500, n_render_points=15000)
    runs = []
    for qs in (20.0, 5.0):  # sharp, blurred
        res = oracle_pipeline(params, query_scale=qs, **kw).process(frame, (0,))
        assert len(calls) == len(res.instances) == 3
        laplace = []
        for r, (obs, surface, est, config, kwargs) in zip(res.instances, calls):
            assert r.ok and est is r.estimate and not kwargs
            full = uncertainty.estimate_pose_covariance(obs, surface, est, config)
            np.testing.assert_array_equal(r.covariance, full.covariance)
            assert full.method == "hessian" and full.n_clipped == 0
            assert np.linalg.eigvalsh(r.covariance).min() > 0
            assert np.linalg.eigvalsh(r.covariance[:3, :3]).max() < (0.3 * surface.diameter) ** 2
            lap = uncertainty.estimate_pose_covariance(obs, surface, est, config, model_std_px=0.0)
            assert lap.n_clipped == 0
            laplace.append(lap.covariance)
        runs.append(laplace)
        calls.clear()
    for s, b in zip(*runs):
        assert np.trace(b[3:, 3:]) > 2 * np.trace(s[3:, 3:])
    if half_pixel:
        return
    # translation (mostly depth, weakly constrained on 64 px crops) in aggregate: per
    # instance its trace moves up to 10x with the exact refined pose (measured 2026-12-19 on
    # these crops after estimator changes: sharp 2.96, 0.28, 2.25 against blurred 9.05, 2.05,
    # 0.82; sums 5.5 against 11.9), the rotation part consistently (ratios 3.6-14)
    assert sum(np.trace(b[:3, :3]) for b in runs[1]) > 1.5 * sum(
        np.trace(s[:3, :3]) for s in runs[0]
    )


def _warm_cold(pipe):
    """Frame 2 of a track, estimated cold and warm (priors: the frame-1 poses)."""
    import inspect

    from surfemb_core.pose import PoseEstimator

    if "priors" not in inspect.signature(PoseEstimator.estimate_batch).parameters:
        pytest.skip("PoseEstimator.estimate_batch has no priors= argument yet (issue 11)")
    # frame 2: the objects moved a little since frame 1
    moved = {i: Pose(p.R_cam_obj @ _rot(0.03, -0.02, 0.02), p.t_cam_obj + [4.0, -3.0, 6.0])
             for i, p in TRUTH.items()}
    fr2, _ = synthetic_frame(pipe.objects, moved, K, W, H)
    # enough hypotheses that sampling and scoring matter (the prior caps them at
    # prior_n_samples / prior_max_scored)
    est_cfg = replace(CHEAP, n_samples=3000, max_scored=300, sampling_chunk=1000)
    old = (pipe.config, pipe.estimator, pipe.query_model.truth)
    pipe.query_model.set_truth(moved)
    pipe.estimator = PoseEstimator(est_cfg)
    try:
        cold = [pipe.process(fr2, (0, s)) for s in range(2)]
        pipe.config = replace(old[0], warm_start=True, top_k=0, covariance=False)
        warm = [pipe.process(fr2, (0, s), priors=dict(TRUTH)) for s in range(2)]
    finally:
        pipe.config, pipe.estimator = old[0], old[1]
        pipe.query_model.set_truth(old[2])
    err = {n: max(mssd_over_diameter(pipe.objects[i.detection.obj_id], i.pose,
                                     moved[i.detection.obj_id])
                  for r in rs for i in r.instances) for n, rs in (("cold", cold), ("warm", warm))}
    return cold, warm, err, est_cfg


@pytest.fixture(scope="module")
def warm_cold(pipe):
    return _warm_cold(pipe)


@pytest.mark.slow
def test_warm_start_reaches_the_estimator_at_equal_accuracy(warm_cold):
    cold, warm, err, cfg = warm_cold
    assert err["warm"] < max(0.1, err["cold"] + 0.02), err
    for r in warm:  # the prior capped the scored hypotheses (1 prior + prior_max_scored)
        assert all(len(i.estimate.hypotheses) <= cfg.prior_max_scored + 1 for i in r.instances)
    for r in cold:
        assert any(len(i.estimate.hypotheses) > cfg.prior_max_scored + 1 for i in r.instances)


@pytest.mark.slow
def test_warm_start_cuts_the_estimator_time(warm_cold):
    """The pipeline's estimator CPU time per frame (the estimates' own ``cpu_timings``, summed
    over the frame's crops; CPU, not wall time, which on a shared machine measures the load)
    is at least 20 % lower with the previous poses as priors (accuracy: the test above).

    Measured 2026-12-18 23:28 UTC (load 3-4, 1 torch thread), prior_n_samples 300 /
    prior_max_scored 50: cold 0.86 / 0.65 s, warm 0.55 / 0.30 s CPU (-36 / -54 %); with the
    earlier 1,000 / 100 the saving had shrunk to 6-27 % as the cold path got cheaper."""
    cold, warm, _, _ = warm_cold

    def cpu(r):
        return sum(i.estimate.cpu_timings["total"] for i in r.instances)

    t_cold = np.median([cpu(r) for r in cold])
    t_warm = np.median([cpu(r) for r in warm])
    assert t_warm < 0.8 * t_cold, (t_warm, t_cold)
