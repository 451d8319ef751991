"""The node's CDR reader (surfemb_ros/cdr.py) against rclpy's own deserialisation.

Seeded random messages of the four input types (the fuzz test's kinds of values: NaN, inf,
empty and odd strings, empty and long sequences, padded rows, both byte orders of the image
flag) are serialised by rclpy; the reader's views must carry exactly the fields rclpy
deserialises, and every conversion the node applies must give the same result on both.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs not built (bash scripts/setup.sh)")

from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from sensor_msgs.msg import CameraInfo, Image  # noqa: E402
from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose  # noqa: E402

from surfemb_core.errors import SurfEmbError  # noqa: E402
from surfemb_ros import cdr  # noqa: E402
from surfemb_ros import conversions as conv  # noqa: E402

WEIRD = [0.0, -0.0, -1.0, 1e308, -1e308, math.inf, -math.inf, math.nan, 5e9, 1e-310]
STRINGS = ["", "1", "mug", "power_drill", "ü-ñ ∑", "x" * 300, "cam/optical frame"]


def _same(a: float, b: float) -> bool:
    return (math.isnan(a) and math.isnan(b)) or (a == b and math.copysign(1, a) ==
                                                 math.copysign(1, b))


def _num(rng) -> float:
    return float(rng.choice(WEIRD)) if rng.random() < 0.3 else float(rng.normal(0, 300))


def _header(rng, m) -> None:
    m.header.stamp.sec = int(rng.integers(-2**31, 2**31))
    m.header.stamp.nanosec = int(rng.integers(0, 2**32))
    m.header.frame_id = str(rng.choice(STRINGS))


def _image(rng) -> Image:
    m = Image()
    _header(rng, m)
    m.height, m.width = int(rng.integers(0, 50)), int(rng.integers(0, 50))
    m.encoding = str(rng.choice(["rgb8", "bgr8", "mono8", "16UC1", "32FC1", "", "yuv422"]))
    m.is_bigendian = int(rng.integers(0, 2))
    m.step = int(rng.integers(0, 300))
    m.data = rng.integers(0, 256, int(rng.integers(0, 6000)), dtype=np.uint8).tobytes()
    return m


def _info(rng) -> CameraInfo:
    m = CameraInfo()
    _header(rng, m)
    m.height, m.width = int(rng.integers(0, 2**32)), int(rng.integers(0, 2**32))
    m.distortion_model = str(rng.choice(STRINGS))
    m.d = [_num(rng) for _ in range(int(rng.integers(0, 15)))]
    m.k = [_num(rng) for _ in range(9)]
    m.r = [_num(rng) for _ in range(9)]
    m.p = [_num(rng) for _ in range(12)]
    m.binning_x, m.binning_y = int(rng.integers(0, 5)), int(rng.integers(0, 5))
    m.roi.do_rectify = bool(rng.integers(0, 2))
    return m


def _dets(rng) -> Detection2DArray:
    m = Detection2DArray()
    _header(rng, m)
    for i in range(int(rng.integers(0, 8 if rng.random() < 0.9 else 120))):
        d = Detection2D(id=str(rng.choice(STRINGS)) if rng.random() < 0.5 else str(i))
        _header(rng, d)
        d.bbox.center.position.x, d.bbox.center.position.y = _num(rng), _num(rng)
        d.bbox.center.theta = _num(rng)
        d.bbox.size_x, d.bbox.size_y = _num(rng), _num(rng)
        for _ in range(int(rng.integers(0, 4))):
            h = ObjectHypothesisWithPose()
            h.hypothesis.class_id = str(rng.choice(STRINGS))
            h.hypothesis.score = _num(rng)
            h.pose.pose.position.x = _num(rng)
            h.pose.covariance = np.array([_num(rng) for _ in range(36)])
            d.results.append(h)
        m.detections.append(d)
    return m


def _check_header(v, m) -> None:
    assert (v.stamp.sec, v.stamp.nanosec, v.frame_id) == (
        m.stamp.sec, m.stamp.nanosec, m.frame_id)


@pytest.mark.parametrize("seed", range(3))
def test_views_equal_rclpy_deserialisation(seed):
    rng = np.random.default_rng(seed)
    for _ in range(150):
        m = _image(rng)
        b = serialize_message(m)
        v, ref = cdr.read_input("image", b, Image), deserialize_message(b, Image)
        assert isinstance(v, cdr.ImageView)
        _check_header(v.header, ref.header)
        assert (v.height, v.width, v.encoding, v.is_bigendian, v.step) == (
            ref.height, ref.width, ref.encoding, ref.is_bigendian, ref.step)
        assert bytes(v.data) == bytes(ref.data)
        try:
            want = conv.image_to_numpy(ref)
        except conv.MessageError as err:
            with pytest.raises(conv.MessageError, match=str(err)[:20]):
                conv.image_to_numpy(v)
        else:
            got = conv.image_to_numpy(v)
            assert got[1] == want[1] and got[0].dtype == want[0].dtype
            np.testing.assert_array_equal(got[0], want[0])

        m = _info(rng)
        b = serialize_message(m)
        v, ref = cdr.read_input("camera_info", b, CameraInfo), deserialize_message(b, CameraInfo)
        assert isinstance(v, cdr.CameraInfoView)
        _check_header(v.header, ref.header)
        assert (v.height, v.width, v.distortion_model) == (ref.height, ref.width,
                                                           ref.distortion_model)
        for f in ("d", "k", "r", "p"):
            a, r = np.asarray(getattr(v, f)), np.asarray(getattr(ref, f))
            assert a.dtype == np.float64 and a.shape == r.shape, f
            assert a.tobytes() == r.tobytes(), f  # bit for bit, NaN and -0.0 included
        for rect in (False, True):
            try:
                want = conv.camera_info_to_K(ref, rect)
            except SurfEmbError as err:
                with pytest.raises(type(err)):
                    conv.camera_info_to_K(v, rect)
            else:
                np.testing.assert_array_equal(conv.camera_info_to_K(v, rect), want)

        m = _dets(rng)
        b = serialize_message(m)
        v = cdr.read_input("detections", b, Detection2DArray)
        ref = deserialize_message(b, Detection2DArray)
        assert isinstance(v, cdr.Detection2DArrayView)
        _check_header(v.header, ref.header)
        assert len(v.detections) == len(ref.detections)
        for a, r in zip(v.detections, ref.detections):
            _check_header(a.header, r.header)
            assert a.id == r.id and len(a.results) == len(r.results)
            for x, y in zip(a.results, r.results):
                assert x.hypothesis.class_id == y.hypothesis.class_id
                assert _same(x.hypothesis.score, y.hypothesis.score)
            for get in (lambda d: d.bbox.center.position.x, lambda d: d.bbox.center.position.y,
                        lambda d: d.bbox.center.theta, lambda d: d.bbox.size_x,
                        lambda d: d.bbox.size_y):
                assert _same(get(a), get(r))
        cmap = {"1": 1, "mug": 1, "power_drill": 2}
        got, gw = conv.detections2d_from_msg(v, cmap)
        want, ww = conv.detections2d_from_msg(ref, cmap)
        assert gw == ww
        assert [(d.obj_id, d.box_xyxy.tobytes(), np.float64(d.score).tobytes(), d.det_id)
                for d in got] == [(d.obj_id, d.box_xyxy.tobytes(),
                                   np.float64(d.score).tobytes(), d.det_id) for d in want]


def test_image_view_is_zero_copy():
    m = Image(height=2, width=3, encoding="rgb8", step=9, data=bytes(range(18)))
    b = serialize_message(m)
    v = cdr.read_image(b)
    arr, _ = conv.image_to_numpy(v)
    assert not arr.flags.writeable
    assert np.shares_memory(arr, np.frombuffer(b, np.uint8))  # a view of the received bytes


KINDS = {"image": (_image, Image, cdr.read_image, cdr.ImageView),
         "camera_info": (_info, CameraInfo, cdr.read_camera_info, cdr.CameraInfoView),
         "detections": (_dets, Detection2DArray, cdr.read_detections, cdr.Detection2DArrayView)}


@pytest.mark.parametrize("kind", list(KINDS))
def test_truncated_or_foreign_bytes_are_refused(kind):
    make, typ, read, view = KINDS[kind]
    m = make(np.random.default_rng(7))
    if kind == "detections" and not m.detections:
        m.detections.append(Detection2D())
    b = serialize_message(m)
    for cut in sorted({3, 4, 8, 12, len(b) // 2, len(b) - 30}):
        with pytest.raises(cdr.CdrError):
            read(b[:cut])
    xcdr2 = b"\x00\x07" + b[2:]
    with pytest.raises(cdr.CdrError, match="encapsulation"):
        read(xcdr2)  # XCDR2 is not read by the fast reader ...
    assert isinstance(cdr.read_input(kind, b, typ), view)
    with pytest.raises(RuntimeError):  # ... then rclpy decides (RMWError): 3 bytes are no message
        cdr.read_input(kind, b[:3], typ)


def test_big_endian_cdr_is_read():
    """A big-endian encapsulation (00 00) of a message reads to the same view."""
    import struct

    m = Detection2DArray()
    m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id = 7, 9, "cam"
    d = Detection2D(id="a")
    d.bbox.center.position.x, d.bbox.size_x = 12.5, 3.0
    h = ObjectHypothesisWithPose()
    h.hypothesis.class_id, h.hypothesis.score = "mug", 0.75
    d.results.append(h)
    m.detections.append(d)
    le = memoryview(serialize_message(m))[4:]
    # every multi-byte field of that message (offset, format), in the order CDR lays them out
    fields, o = [], 0

    def take(fmt, align):
        nonlocal o
        o += -o % align
        fields.append((o, fmt))
        o += struct.calcsize(fmt)
        return struct.unpack_from("<" + fmt, le, fields[-1][0])[0]

    def string():
        nonlocal o
        n = take("I", 4)  # (not "o += take(...)": that adds to the offset before the call)
        o += n

    take("i", 4), take("I", 4), string()  # header
    take("I", 4)  # one detection
    take("i", 4), take("I", 4), string()  # its header
    take("I", 4)  # one result
    string()
    for _ in range(1 + 7 + 36 + 5):  # score, pose, covariance, bbox
        take("d", 8)
    string()  # id
    be = bytearray(le)
    for off, f in fields:
        be[off:off + struct.calcsize(f)] = struct.pack(">" + f, *struct.unpack_from("<" + f,
                                                                                     le, off))
    v = cdr.read_detections(b"\x00\x00\x00\x00" + bytes(be))
    assert (v.header.stamp.sec, v.header.stamp.nanosec, v.header.frame_id) == (7, 9, "cam")
    a = v.detections[0]
    assert (a.id, a.bbox.center.position.x, a.bbox.size_x) == ("a", 12.5, 3.0)
    assert (a.results[0].hypothesis.class_id, a.results[0].hypothesis.score) == ("mug", 0.75)


def test_header_msg_makes_a_ros_header_of_a_view():
    from std_msgs.msg import Header

    h = conv.header_msg(cdr.HeaderView(cdr.Stamp(3, 4), "cam"))
    assert isinstance(h, Header) and (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (3, 4, "cam")
    assert conv.header_msg(h) is h


def _instances(rng, n: int, with_mesh_objects):
    """Synthetic estimated instances (poses, scores, covariances incl. inf / NaN, top-k
    alternatives incl. a non-finite score), plus one without a pose."""
    from types import SimpleNamespace

    from scipy.spatial.transform import Rotation

    from surfemb_core.geometry.pose import Pose
    from surfemb_core.pipeline import BoxDetection, InstanceResult

    def pose():
        return Pose(Rotation.random(random_state=int(rng.integers(1 << 30))).as_matrix(),
                    rng.normal(0, 300, 3))

    out = []
    for i in range(n):
        cov = rng.normal(size=(6, 6))
        cov = cov @ cov.T
        if i % 3 == 1:
            cov[0, 0] = np.inf
            cov[2, 4] = np.nan
        alts = ((pose(), 1.0), (pose(), float(rng.normal())), (pose(), -np.inf))[: i % 4]
        oid = int(rng.choice(sorted(with_mesh_objects) + [77]))  # 77: no mesh
        out.append(InstanceResult(
            BoxDetection(oid, [1.0, 2.0, 30.0, 40.0], 0.9, f"d{i}" if i % 2 else ""),
            SimpleNamespace(pose=pose(), score=float(rng.normal())), None, alts,
            None if i % 5 == 4 else cov))
    out.insert(1, InstanceResult(BoxDetection(1, [0.0, 0.0, 5.0, 5.0], 0.5, "x"), None,
                                 "skipped"))
    return tuple(out)


@pytest.mark.parametrize("n", [0, 1, 10])
def test_detection3d_array_cdr_deserialises_to_the_message(n):
    """The node publishes ~/detections as bytes written by the CDR writer: rclpy reads them
    back to exactly the message the conversion builds (every field, bit for bit)."""
    from std_msgs.msg import Header
    from vision_msgs.msg import Detection3DArray

    from surfemb_core.objects.model import load_objects_config
    from surfemb_core.pipeline import FrameResult, default_objects_file

    objects = load_objects_config(default_objects_file()).objects
    rng = np.random.default_rng(n)
    res = FrameResult(_instances(rng, n, objects), {})
    for frame_id in ("cam_optical", ""):
        h = Header(frame_id=frame_id)
        h.stamp.sec, h.stamp.nanosec = -5, 4_000_000_001 % 2**32
        cids = {1: "mug", 3: "can"}
        want = conv.frame_result_to_detection3d_array(res, h, objects, cids)
        got = deserialize_message(conv.frame_result_to_detection3d_array_cdr(res, h, objects,
                                                                             cids),
                                  Detection3DArray)
        assert len(got.detections) == n
        assert got == want
        for a, b in zip(got.detections, want.detections):  # spelled out (== on arrays)
            assert a.id == b.id and a.bbox == b.bbox and len(a.results) == len(b.results)
            for x, y in zip(a.results, b.results):
                assert x.pose.pose == y.pose.pose and x.hypothesis == y.hypothesis
                assert np.asarray(x.pose.covariance).tobytes() == np.asarray(
                    y.pose.covariance).tobytes()
