"""surfemb_ros.conversions: Image <-> numpy, CameraInfo, detections, poses in metres."""

from __future__ import annotations

import sys

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs not built (bash scripts/setup.sh)")

from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from surfemb_core.errors import IntrinsicsError  # noqa: E402
from surfemb_core.geometry.pose import Pose  # noqa: E402
from surfemb_core.pipeline import BoxDetection, FrameResult, InstanceResult  # noqa: E402
from surfemb_ros import conversions as cv  # noqa: E402

pytestmark = pytest.mark.ros
RNG = np.random.default_rng(0)


@pytest.mark.parametrize("enc,dtype,ch", [("rgb8", np.uint8, 3), ("bgr8", np.uint8, 3),
                                          ("mono8", np.uint8, 1), ("16UC1", np.uint16, 1),
                                          ("32FC1", np.float32, 1), ("rgba8", np.uint8, 4)])
def test_image_round_trip_is_exact(enc, dtype, ch):
    shape = (7, 5) if ch == 1 else (7, 5, ch)
    a = (RNG.random(shape) * 200).astype(dtype)
    msg = cv.numpy_to_image(a, enc, Header(frame_id="cam"))
    assert (msg.height, msg.width, msg.encoding, msg.header.frame_id) == (7, 5, enc, "cam")
    b, e = cv.image_to_numpy(msg)
    assert e == enc and b.dtype == dtype and np.array_equal(a, b)


def test_image_to_numpy_is_a_read_only_view_of_the_message():
    a = RNG.integers(0, 255, (6, 4, 3), dtype=np.uint8)
    msg = cv.numpy_to_image(a, "rgb8")
    b, _ = cv.image_to_numpy(msg)
    assert np.shares_memory(b, np.frombuffer(msg.data, np.uint8))
    assert not b.flags.writeable


def test_row_padding_through_step_is_skipped_without_a_copy():
    h, w = 3, 4
    padded = np.zeros((h, w * 3 + 5), np.uint8)  # 5 bytes of padding per row
    img = RNG.integers(0, 255, (h, w, 3), dtype=np.uint8)
    padded[:, : w * 3] = img.reshape(h, -1)
    padded[:, w * 3:] = 255
    msg = Image(height=h, width=w, encoding="rgb8", is_bigendian=0, step=w * 3 + 5,
                data=padded.tobytes())
    b, _ = cv.image_to_numpy(msg)
    assert np.array_equal(b, img)
    assert np.shares_memory(b, np.frombuffer(msg.data, np.uint8))
    # the last row may stop right after its pixels (no trailing padding)
    msg.data = padded.tobytes()[:-5]
    assert np.array_equal(cv.image_to_numpy(msg)[0], img)


def test_big_endian_depth_is_swapped():
    d = np.array([[1, 258], [65535, 4096]], np.uint16)
    msg = Image(height=2, width=2, encoding="16UC1", is_bigendian=1, step=4,
                data=d.astype(">u2").tobytes())
    b, _ = cv.image_to_numpy(msg)
    assert np.array_equal(b, d) and b.dtype == np.uint16
    f = np.array([[0.5, np.nan]], np.float32)
    msg = Image(height=1, width=2, encoding="32FC1", is_bigendian=int(sys.byteorder == "little"),
                step=8, data=f.astype(">f4" if sys.byteorder == "little" else "<f4").tobytes())
    mm = cv.depth_to_mm(*cv.image_to_numpy(msg))
    assert mm.tolist() == [[500.0, 0.0]]


@pytest.mark.parametrize("field,value,match", [
    ("encoding", "yuv422", "yuv422"), ("step", 3, "step=3"), ("height", 0, "empty"),
])
def test_bad_images_name_the_field(field, value, match):
    msg = cv.numpy_to_image(np.zeros((4, 4, 3), np.uint8), "rgb8")
    setattr(msg, field, value)
    with pytest.raises(cv.MessageError, match=match):
        cv.image_to_numpy(msg)


def test_truncated_data_is_refused():
    msg = cv.numpy_to_image(np.zeros((4, 4, 3), np.uint8), "rgb8")
    msg.data = bytes(10)
    with pytest.raises(cv.MessageError, match="data has 10 bytes"):
        cv.image_to_numpy(msg)


def test_colour_and_depth_encodings():
    rgb = RNG.integers(0, 255, (3, 2, 3), dtype=np.uint8)
    assert np.array_equal(cv.color_to_rgb(rgb[:, :, ::-1], "bgr8"), rgb)
    mono = rgb[:, :, 0]
    assert np.array_equal(cv.color_to_rgb(mono, "mono8"), np.stack([mono] * 3, axis=2))
    with pytest.raises(cv.MessageError, match="16UC1"):
        cv.color_to_rgb(mono.astype(np.uint16), "16UC1")
    d = np.array([[0.0, 1.25, -1.0, np.inf]], np.float32)
    assert cv.depth_to_mm(d, "32FC1").tolist() == [[0.0, 1250.0, 0.0, 0.0]]
    assert cv.depth_to_mm(np.array([[0, 700]], np.uint16), "16UC1").tolist() == [[0.0, 700.0]]
    with pytest.raises(cv.MessageError):
        cv.depth_to_mm(d, "rgb8")


def test_camera_info_K_and_P():
    K = np.array([[500.0, 0, 320], [0, 510, 240], [0, 0, 1]])
    msg = cv.K_to_camera_info(K, 640, 480)
    assert np.array_equal(cv.camera_info_to_K(msg), K)
    assert np.array_equal(cv.camera_info_to_K(msg, rectified=True), K)
    msg.p = [400.0, 0, 300, 0, 0, 400, 200, 0, 0, 0, 1, 0]
    assert cv.camera_info_to_K(msg, rectified=True)[0, 0] == 400.0
    with pytest.raises(IntrinsicsError, match="all zero"):
        cv.camera_info_to_K(CameraInfo())
    msg.k = [float("nan")] * 9
    with pytest.raises(IntrinsicsError, match="non-finite"):
        cv.camera_info_to_K(msg)


def test_detections2d_round_trip_and_unknown_classes():
    dets = [BoxDetection(1, [10, 20, 50, 60], 0.9, "a"), BoxDetection(3, [0, 0, 8, 4], 0.5, "b")]
    msg = cv.detections2d_to_msg(dets, Header(frame_id="cam"), {1: "mug", 3: "can"})
    got, warns = cv.detections2d_from_msg(msg, {"mug": 1, "can": 3})
    assert not warns
    assert [(d.obj_id, d.box_xyxy.tolist(), d.score, d.det_id) for d in got] == [
        (1, [10.0, 20.0, 50.0, 60.0], 0.9, "a"), (3, [0.0, 0.0, 8.0, 4.0], 0.5, "b")]
    got, warns = cv.detections2d_from_msg(msg, {"mug": 1})
    assert len(got) == 1 and "class_id ['can']" in warns[0]
    msg.detections[0].results = []
    got, warns = cv.detections2d_from_msg(msg, {"mug": 1})
    assert not got and "no results" in warns[0]


def test_pose_in_metres_and_quaternion_round_trip():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [0.3, -1.2, 2.5]).as_matrix()
    p = Pose(R, [12.0, -34.0, 562.5])
    m = cv.pose_to_msg(p)
    assert (m.position.x, m.position.y, m.position.z) == (0.012, -0.034, 0.5625)
    assert m.orientation.w >= 0
    back = cv.msg_to_pose(m)
    np.testing.assert_allclose(back.R_cam_obj, R, atol=1e-12)
    np.testing.assert_allclose(back.t_cam_obj, p.t_cam_obj, atol=1e-9)


def test_quaternions_match_scipy_on_random_and_edge_rotations():
    from scipy.spatial.transform import Rotation

    Rs = list(Rotation.random(200, random_state=3).as_matrix())
    Rs += [np.eye(3), np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])]
    for R in Rs:
        q = cv._quat_xyzw(R)
        ref = Rotation.from_matrix(R).as_quat()
        ref = -ref if ref[3] < 0 else ref
        assert np.allclose(q, ref, atol=1e-9) or (abs(q[3]) < 1e-9 and np.allclose(q, -ref))
        np.testing.assert_allclose(cv._quat_to_matrix(*q), R, atol=1e-9)
    with pytest.raises(cv.MessageError):
        cv._quat_to_matrix(0.0, 0.0, 0.0, 0.0)


def test_covariance_is_converted_to_metres():
    cov = np.diag([4.0, 9.0, 16.0, 0.01, 0.02, 0.03])  # mm^2, rad^2
    cov[0, 3] = cov[3, 0] = 0.5  # mm rad
    c = np.array(cv.covariance_to_msg(cov)).reshape(6, 6)
    np.testing.assert_allclose(np.diag(c), [4e-6, 9e-6, 16e-6, 0.01, 0.02, 0.03])
    assert c[0, 3] == pytest.approx(5e-4)
    assert cv.covariance_to_msg(None) == [0.0] * 36


def test_frame_result_to_detection3d_array_bbox_and_ids():
    import trimesh

    from surfemb_core.objects.model import make_object
    from surfemb_core.pose import PoseEstimate, PoseHypotheses

    obj = make_object(trimesh.creation.box(extents=(20.0, 40.0, 60.0)).apply_translation(
        [5.0, 0, 0]), 7, "box")
    pose = Pose(np.eye(3), [0.0, 0.0, 500.0])
    est = PoseEstimate(pose, 1.5, PoseHypotheses.empty(), True, None, {})
    inst = InstanceResult(BoxDetection(7, [0, 0, 1, 1], 0.8, "in-7"), est, None,
                          ((pose, 1.5), (Pose(np.eye(3), [0.0, 0.0, 600.0]), 0.5)),
                          np.eye(6))
    skipped = InstanceResult(BoxDetection(7, [0, 0, 0, 0], 0.8, "x"), None, "zero")
    res = FrameResult((skipped, inst), {})
    h = Header(frame_id="cam")
    h.stamp.sec = 12
    arr = cv.frame_result_to_detection3d_array(res, h, {7: obj}, {7: "box_cls"})
    assert len(arr.detections) == 1 and arr.header.stamp.sec == 12
    d = arr.detections[0]
    assert d.id == "in-7" and d.header.frame_id == "cam"
    assert [r.hypothesis.class_id for r in d.results] == ["box_cls", "box_cls"]
    assert [r.hypothesis.score for r in d.results] == [1.5, 0.5]
    assert d.results[1].pose.pose.position.z == pytest.approx(0.6)
    assert d.results[0].pose.covariance[0] == pytest.approx(1e-6)
    assert (d.bbox.size.x, d.bbox.size.y, d.bbox.size.z) == pytest.approx((0.02, 0.04, 0.06))
    assert d.bbox.center.position.x == pytest.approx(0.005)
    pa = cv.frame_result_to_pose_array(res, h)
    assert len(pa.poses) == 1 and pa.poses[0].position.z == pytest.approx(0.5)
