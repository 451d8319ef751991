"""Replaying a bag through the node over DDS gives the same poses as ``--offline`` and as
calling the core (``FramePipeline.process``) directly on the BOP files; the output bag holds
the inputs and the node's outputs; a second run resumes everything and changes nothing."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _rows(path):
    from surfemb_core.bop.results import read_results_csv

    return sorted(read_results_csv(path), key=lambda r: (r.scene_id, r.im_id, r.obj_id,
                                                         -r.score))


def _same(a, b, atol_mm=1e-9):
    assert len(a) == len(b) and len(a) > 0
    for x, y in zip(a, b):
        assert (x.scene_id, x.im_id, x.obj_id) == (y.scene_id, y.im_id, y.obj_id)
        assert x.score == pytest.approx(y.score, rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(x.pose.R_cam_obj, y.pose.R_cam_obj, atol=1e-9)
        np.testing.assert_allclose(x.pose.t_cam_obj, y.pose.t_cam_obj, atol=atol_mm)


def _core_rows(factory, root, split, fast_params):
    """The core directly: BOP files -> FrameInput -> FramePipeline.process (no ROS)."""
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import PoseResult
    from surfemb_core.eval.infer import gt_detections
    from surfemb_core.pipeline import BoxDetection, FrameInput
    from surfemb_ros.bag.backends import load_settings, seed_key

    settings = load_settings(None, fast_params)
    pipe = factory(settings.pipeline_params)
    sp = BopSplit(root, split)
    rows = []
    for i, (s, im) in enumerate(sorted(sp.images())):
        dets = tuple(BoxDetection(d.obj_id, d.box_xyxy, d.score)
                     for d in gt_detections(sp, s, im))
        res = pipe.process(FrameInput(sp.rgb(s, im), sp.camera(s, im).K, None, dets),
                           seed_key(settings.seed, 1_700_000_000 * 10**9 + i * 10**8))
        rows += [PoseResult(s, im, r.detection.obj_id, r.estimate.score, r.pose, 0.0)
                 for r in res.instances if r.ok]
    return sorted(rows, key=lambda r: (r.scene_id, r.im_id, r.obj_id, -r.score))


def test_dds_equals_offline_equals_core(tiny_scenes, tiny_bag, oracle_factory, tmp_path,
                                       fast_params):
    from mcap.reader import make_reader

    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    runs = {}
    for mode in ("dds", "offline"):
        cfg = ReplayConfig(bag=tiny_bag, out=tmp_path / mode, mode=mode, params=fast_params)
        runs[mode] = replay_bag(cfg, pipeline_factory=oracle_factory)
        assert runs[mode].processed == 3 and runs[mode].resumed == 0
    dds, off = _rows(tmp_path / "dds" / "results.csv"), _rows(tmp_path / "offline" /
                                                             "results.csv")
    _same(dds, off, atol_mm=0.0)  # the same bytes through the same code: bit for bit
    _same(dds, _core_rows(oracle_factory, *tiny_scenes, fast_params))
    # the oracle gives good poses: the evaluation against the bag's ground truth sees them
    ev = json.loads((tmp_path / "dds" / "eval.json").read_text())
    ev_off = json.loads((tmp_path / "offline" / "eval.json").read_text())
    for e in (ev, ev_off):
        e.pop("mean_time_per_image_s")  # wall times differ
    assert ev == ev_off
    assert ev["n_targets"] >= 5 and ev["bop19_average_recall_vsd"] is not None  # depth: VSD
    # the evaluation against the bag's ground truth == the core's on the BOP files
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.eval.evaluate import evaluate_results, targets_from_gt
    from surfemb_core.objects.model import load_objects_config
    from surfemb_core.pipeline import default_objects_file

    sp = BopSplit(*tiny_scenes)
    objects = load_objects_config(default_objects_file()).objects
    core = evaluate_results(sp, objects, dds, targets_from_gt(sp)).to_dict()
    assert core["n_targets"] == ev["n_targets"] and core["n_estimates"] == ev["n_estimates"]
    for k in ("bop19_average_recall_mssd", "bop19_average_recall_mspd", "add_s_recall"):
        assert ev[k] == pytest.approx(core[k], abs=1e-12), k
    assert ev["bop19_average_recall_vsd"] == pytest.approx(core["bop19_average_recall_vsd"],
                                                           abs=0.02)
    # the output bag: inputs + the node's outputs, read by the independent reader
    for mode in ("dds", "offline"):
        with open(next((tmp_path / mode / "bag").glob("*.mcap")), "rb") as f:
            summary = make_reader(f).get_summary()
        counts = {summary.channels[c].topic: n
                  for c, n in summary.statistics.channel_message_counts.items()}
        for t in ("/camera/color/image_raw", "/camera/color/camera_info", "/detections",
                  "/ground_truth/detections", "/surfemb_node/detections",
                  "/surfemb_node/poses", "/surfemb_node/markers",
                  "/surfemb_node/debug/overlay", "/tf"):
            assert counts.get(t) == 3, (mode, t, counts)
    # every topic the Foxglove layout shows is in the output bag
    from surfemb_core.demo import foxglove_layout
    from surfemb_ros.bag.io import open_bag

    layout = json.loads(foxglove_layout().read_text())
    named = set()
    for panel in layout["configById"].values():
        named |= {v for k, v in panel.get("imageMode", {}).items() if k.endswith("Topic")}
        named |= set(panel.get("topics", {}))
        named |= {panel[k] for k in ("topicToRender", "topicPath") if k in panel}
    assert "/surfemb_node/debug/overlay" in named and "/surfemb_node/markers" in named
    assert named <= set(open_bag(tmp_path / "dds" / "bag").topics), named
    assert layout["configById"]["3D!scene"]["followTf"] == "camera_color_optical_frame"
    # a second run resumes every frame and leaves the results as they were
    again = replay_bag(ReplayConfig(bag=tiny_bag, out=tmp_path / "dds", mode="offline",
                                    params=fast_params), pipeline_factory=oracle_factory)
    assert again.processed == 0 and again.resumed == 3
    _same(_rows(tmp_path / "dds" / "results.csv"), dds, atol_mm=0.0)


def test_realtime_counts_drops(tiny_bag, oracle_factory, tmp_path, fast_params):
    """--realtime publishes at the recorded rate without waiting (here 50 x the bag's 10 Hz,
    so that the node is slower than the stream on any machine): the node keeps the newest
    frame, the frames it skipped are counted as dropped, and the frames it answered have the
    poses the offline replay gives them."""
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    rt = replay_bag(ReplayConfig(bag=tiny_bag, out=tmp_path / "rt", mode="realtime",
                                 params=fast_params, rate_scale=50.0),
                    pipeline_factory=oracle_factory)
    replay_bag(ReplayConfig(bag=tiny_bag, out=tmp_path / "off", mode="offline",
                                  params=fast_params), pipeline_factory=oracle_factory)
    assert rt.processed == 3 and rt.dropped >= 1 and rt.dropped < 3
    a, b = _rows(tmp_path / "rt" / "results.csv"), _rows(tmp_path / "off" / "results.csv")
    answered = {(r.scene_id, r.im_id) for r in a}
    assert answered and len(answered) <= 3 - rt.dropped
    _same(a, [r for r in b if (r.scene_id, r.im_id) in answered], atol_mm=0.0)
    assert json_dropped(tmp_path / "rt") == rt.dropped


def json_dropped(out):
    return json.loads((out / "replay.json").read_text())["dropped"]
