"""The two conversions the bag tools added to surfemb_ros.conversions: ground truth -> a
Detection3DArray (score = visible fraction) and a Detection3DArray -> (obj_id, pose mm, score,
id), checked against independent values (metres, quaternion w >= 0, mesh box)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("rclpy")
pytest.importorskip("vision_msgs.msg")


def _pose(seed):
    from scipy.spatial.transform import Rotation

    from surfemb_core.geometry.pose import Pose

    rng = np.random.default_rng(seed)
    return Pose(Rotation.random(random_state=seed).as_matrix(),
                rng.uniform([-100, -100, 400], [100, 100, 900]))


def test_ground_truth_round_trip_and_fields():
    from std_msgs.msg import Header

    from surfemb_core.demo import default_objects_dir
    from surfemb_core.objects import load_bop_models
    from surfemb_ros.conversions import (
        detection3d_array_to_instances,
        ground_truth_to_detection3d_array,
    )

    objects = load_bop_models(default_objects_dir())
    items = [(1, _pose(0), 0.75), (3, _pose(1), 0.05), (1, _pose(2), 1.0)]
    h = Header(frame_id="cam")
    h.stamp.sec, h.stamp.nanosec = 12, 345
    msg = ground_truth_to_detection3d_array(items, h, objects)
    assert msg.header.frame_id == "cam" and len(msg.detections) == 3
    d0 = msg.detections[0]
    assert d0.id == "0" and d0.header.stamp.nanosec == 345
    assert d0.results[0].hypothesis.class_id == "1"
    assert d0.results[0].hypothesis.score == 0.75
    p = d0.results[0].pose.pose
    np.testing.assert_allclose([p.position.x, p.position.y, p.position.z],
                               items[0][1].t_cam_obj / 1000.0, rtol=0, atol=1e-12)
    assert p.orientation.w >= 0
    v = np.asarray(objects[1].mesh.vertices)
    np.testing.assert_allclose([d0.bbox.size.x, d0.bbox.size.y, d0.bbox.size.z],
                               (v.max(0) - v.min(0)) / 1000.0, atol=1e-12)
    back, warns = detection3d_array_to_instances(msg, {"1": 1, "3": 3})
    assert warns == [] and [b[0] for b in back] == [1, 3, 1]
    assert [b[3] for b in back] == ["0", "1", "2"] and [b[2] for b in back] == [0.75, 0.05, 1.0]
    for (_o, pose, _), (_, got, _, _) in zip(items, back):
        np.testing.assert_allclose(got.t_cam_obj, pose.t_cam_obj, atol=1e-9)
        np.testing.assert_allclose(got.R_cam_obj, pose.R_cam_obj, atol=1e-12)
    # unknown class ids and empty results are dropped with a warning naming them
    msg.detections[1].results[0].hypothesis.class_id = "bottle"
    msg.detections[2].results = []
    back, warns = detection3d_array_to_instances(msg, {"1": 1, "3": 3})
    assert len(back) == 1 and len(warns) == 2
    assert "'bottle'" in warns[0] and "no results" in warns[1]
