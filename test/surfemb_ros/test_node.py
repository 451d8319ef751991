"""surfemb_node in a real rclpy graph on loopback DDS, with the oracle query model.

Frames are rendered by the core's renderer with the embedded demo objects; the node is built
from the objects YAML through the oracle test seam (``pipeline_factory``), so pose values are
checked exactly against calling the core directly.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs not built (bash scripts/setup.sh)")

from surfemb_core.geometry.pose import Pose  # noqa: E402
from surfemb_core.pipeline import BoxDetection, FrameInput, PipelineParams  # noqa: E402
from surfemb_ros import conversions as conv  # noqa: E402
from surfemb_ros.testing import NodeGraph, OracleFactory, frame_messages  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.usefixtures("one_torch_thread")]

REPO = Path(__file__).resolve().parents[2]
K = np.array([[420.0, 0.0, 128.0], [0.0, 420.0, 96.0], [0.0, 0.0, 1.0]])
W, H = 256, 192

#: small crops, few hypotheses, short refinement: about a second per frame on a shared CPU
FAST_PARAMS = {
    "crop_res": 64,
    "top_k": 2,
    "estimator.n_samples": 400,
    "estimator.max_scored": 80,
    "estimator.sampling_chunk": 200,
    "estimator.refine_max_iter": 8,
    "estimator.min_score_points": 400,
    "estimator.refine_max_points": 1000,
    "estimator.refine_norm_keys": 512,
    "estimator.background_norm_keys": 512,
    "warn_throttle": 0.0,
    "diagnostics_period": 0.0,
    # every test frame has depth; waiting for it keeps the first frame deterministic (without
    # it, a first frame whose detections arrive before its depth image goes out without depth)
    "require_depth": True,
}


def _rot(ax, ay, az):
    from scipy.spatial.transform import Rotation

    return Rotation.from_euler("xyz", [ax, ay, az]).as_matrix()


TRUTH = {
    1: Pose(_rot(0.3, 0.2, 0.1), [-60.0, 5.0, 650.0]),
    3: Pose(_rot(0.5, -0.2, 0.1), [50.0, -20.0, 700.0]),
}


@pytest.fixture(scope="module")
def oracle():
    return OracleFactory(TRUTH)


@pytest.fixture(scope="module")
def frame(oracle):
    """One rendered frame (mug + can) with its visible boxes as detections."""
    from surfemb_core.pipeline import synthetic_frame

    oracle(_params())  # builds the objects
    fr, _ = synthetic_frame(oracle.base.objects, TRUTH, K, W, H)
    assert [d.obj_id for d in fr.detections] == [1, 3]
    return fr


def _params(**over) -> PipelineParams:
    from surfemb_ros import params as P

    vals = dict(FAST_PARAMS, **over)
    pc, ec = P.configs_from_values(vals)
    return PipelineParams(pipeline=pc, estimator=ec)


@pytest.fixture(scope="module")
def graph(oracle):
    """An active node (namespace /t) with a driver; shared by the tests that do not reconfigure.
    Spun by the console script's default executor (rclpy's EventsExecutor)."""
    g = NodeGraph(oracle, FAST_PARAMS, namespace="/t", pose_topics=("mug", "can"),
                  executor="events")
    try:
        assert g.change_state(label="configure").success
        assert g.change_state(label="activate").success
        assert g.wait_connected()
        yield g
    finally:
        g.close()


def _wait_frames(g: NodeGraph, n: int, timeout: float = 60.0) -> None:
    assert g.wait_for(lambda: g.node.counters["frames_received"] >= n and g.node.idle(),
                      timeout), (dict(g.node.counters), dict(g.node.warning_counts))


def _direct(oracle, frame_msgs, sec, nanosec, seed=0, **over):
    """The core called directly on the same inputs (a pipeline of its own)."""
    pipe = oracle(_params(**over))
    depth = np.asarray(frame_msgs.frame.depth_mm)
    d16 = np.clip(np.round(np.nan_to_num(depth)), 0, 65535).astype(np.uint16)
    fr = FrameInput(frame_msgs.frame.rgb, K, d16.astype(np.float32),
                    frame_msgs.frame.detections)
    return pipe.process(fr, (seed, sec, nanosec))


def test_poses_have_the_input_header_and_equal_the_core(graph, oracle, frame):
    msgs = frame_messages(frame, 1234, 567_000, frame_id="cam_optical")
    n0, p0 = graph.count("detections"), graph.count("poses")
    graph.publish(msgs)
    # both topics: DDS delivers them to this subscriber independently, so the detections can
    # arrive before the poses (seen once in CI: the poses list was still empty)
    assert graph.wait_for(
        lambda: graph.count("detections") > n0 and graph.count("poses") > p0, 60
    )
    _wait_frames(graph, graph.node.counters["frames_received"])
    det = graph.messages("detections")[-1]
    poses = graph.messages("poses")[-1]
    for h in (det.header, poses.header):
        assert (h.stamp.sec, h.stamp.nanosec, h.frame_id) == (1234, 567_000, "cam_optical")
    direct = _direct(oracle, msgs, 1234, 567_000)
    ok = [r for r in direct.instances if r.ok]
    assert len(ok) == 2 and len(det.detections) == 2 and len(poses.poses) == 2
    for r, d, p in zip(ok, det.detections, poses.poses):
        want = conv.pose_to_msg(r.pose)
        assert d.results[0].pose.pose == want and p == want  # bit-identical to the core
        assert d.id == r.detection.det_id and d.header.frame_id == "cam_optical"
        assert d.results[0].hypothesis.class_id == str(r.detection.obj_id)
        assert d.results[0].hypothesis.score == r.estimate.score
        assert list(d.results[0].pose.covariance) == conv.covariance_to_msg(r.covariance)
        assert len(d.results) == len(r.alternatives)  # top-k: final pose + other modes
        assert all(a.hypothesis.score >= b.hypothesis.score
                   for a, b in zip(d.results[1:], d.results[2:]))
        # metres, and close to the rendered truth
        t = np.array([want.position.x, want.position.y, want.position.z]) * 1000
        gt = TRUTH[r.detection.obj_id].t_cam_obj
        assert np.linalg.norm(t - gt) < 0.2 * oracle.base.objects[r.detection.obj_id].diameter
        assert d.bbox.size.x > 0.01 and d.bbox.size.x < 0.3  # metres
    # the per-object PoseStamped topics and /tf frames
    assert graph.wait_for(lambda: graph.count("pose/mug") and graph.count("pose/can"), 10)
    assert graph.messages("pose/mug")[-1].pose == conv.pose_to_msg(ok[0].pose)
    assert graph.messages("pose/mug")[-1].header.frame_id == "cam_optical"
    assert graph.wait_for(lambda: graph.count("tf") > 0, 10)
    tf = graph.messages("tf")[-1]
    assert [t.child_frame_id for t in tf.transforms] == ["mug_0", "can_0"]
    assert all(t.header.frame_id == "cam_optical" for t in tf.transforms)
    assert tf.transforms[0].transform.translation.z == pytest.approx(ok[0].pose.t_cam_obj[2]
                                                                     / 1000)
    # markers: cleared, then a mesh and a label per instance
    assert graph.wait_for(lambda: graph.count("markers") > 0, 10)
    mk = graph.messages("markers")[-1].markers
    from visualization_msgs.msg import Marker

    assert mk[0].action == Marker.DELETEALL
    meshes = [m for m in mk if m.type == Marker.MESH_RESOURCE]
    assert len(meshes) == 2 and meshes[0].mesh_resource.startswith("file://")
    assert meshes[0].mesh_resource.endswith("obj_000001.ply") and meshes[0].scale.x == 1e-3
    # diagnostics report the frame
    assert graph.wait_for(lambda: any(
        any(kv.key == "latency_ms" for kv in st.values)
        for m in graph.messages("diagnostics") for st in m.status), 10)


def test_overlay_only_while_subscribed(graph, frame):
    before = graph.node.counters["overlays"]
    graph.publish(frame_messages(frame, 2000, 0))
    _wait_frames(graph, graph.node.counters["frames_received"] + 1)
    assert graph.node.counters["overlays"] == before  # nobody listens: not drawn
    graph.subscribe_overlay()
    try:
        assert graph.wait_for(lambda: graph.node._pubs["overlay"].get_subscription_count() > 0)
        graph.publish(frame_messages(frame, 2001, 0))
        assert graph.wait_for(lambda: graph.count("overlay") > 0, 60)
        img = graph.messages("overlay")[-1]
        assert (img.width, img.height, img.encoding, img.header.stamp.sec) == (W, H, "rgb8",
                                                                               2001)
        arr, _ = conv.image_to_numpy(img)
        assert not np.array_equal(arr, frame.rgb)  # outlines drawn
    finally:
        graph.unsubscribe_overlay()


def test_outputs_are_built_only_for_subscribers_and_diagnostics_run_on_a_timer(oracle, frame):
    """A downstream that takes ~/detections only: the node builds nothing else per frame (no
    poses, pose topics, /tf, markers), ~/detections still equals the core, and /diagnostics
    come from the node's timer at the set period, with or without frames. The downstream takes
    ~/detections as bytes (as benchmarks.node does); they deserialise to the core's poses."""
    params = dict(FAST_PARAMS, diagnostics_period=0.2)
    g = NodeGraph(oracle, params, namespace="/sub", record=("detections", "diagnostics"),
                  raw_outputs=("detections",))
    try:
        assert g.change_state(label="configure").success
        assert g.change_state(label="activate").success
        assert g.wait_connected()
        n0 = g.count("diagnostics")
        time.sleep(1.2)  # no frame: the timer alone publishes (about 6 in 1.2 s)
        assert 3 <= g.count("diagnostics") - n0 <= 9
        msgs = frame_messages(frame, 77, 5)
        g.publish(msgs)
        assert g.wait_count("detections", 1, 60)
        _wait_frames(g, 1)
        c = g.node.counters
        assert c["published_detections"] == 1
        for k in ("published_poses", "published_pose_topics", "published_markers",
                  "overlays"):
            assert c[k] == 0, (k, dict(c))
        # /tf is global: another graph of this test run may listen to it
        tf_subscribed = g.node._pubs["tf"].get_subscription_count() > 0
        assert c["published_tf"] == int(tf_subscribed)
        assert isinstance(g.received["detections"][-1][1], bytes)
        out = g.messages("detections")[-1]
        assert type(out).__name__ == "Detection3DArray" and out.header.stamp.sec == 77
        direct = [r for r in _direct(oracle, msgs, 77, 5).instances if r.ok]
        assert [d.results[0].pose.pose for d in out.detections] == [
            conv.pose_to_msg(r.pose) for r in direct]
        assert g.wait_for(lambda: any(
            kv.key == "published_detections" and kv.value == "1"
            for m in g.messages("diagnostics")[-2:] for st in m.status for kv in st.values), 5)
        # the period is a live parameter: the timer follows it
        assert all(r.successful for r in g.set_parameters({"diagnostics_period": 2.0}))
        time.sleep(0.3)
        n1 = g.count("diagnostics")
        time.sleep(1.0)
        assert g.count("diagnostics") - n1 <= 1
    finally:
        g.close()


def test_newest_frame_wins_under_a_30_hz_stream(graph, frame):
    """30 frames at 30 Hz while a frame takes far longer than 33 ms: the waiting frame is
    replaced by newer ones (counted), and the last frame published is the last one served."""
    c0 = dict(graph.node.counters)
    n_out0 = graph.count("detections")
    msgs = [frame_messages(frame, 3000 + i, 0) for i in range(30)]
    t0 = time.perf_counter()
    for i, m in enumerate(msgs):
        while time.perf_counter() < t0 + i / 30.0:
            time.sleep(0.001)
        graph.publish(m)
    assert graph.wait_for(lambda: graph.node.counters["frames_received"]
                          + graph.node.counters["frames_dropped"]
                          - c0.get("frames_received", 0) - c0.get("frames_dropped", 0) >= 30
                          and graph.node.idle(), 120), dict(graph.node.counters)
    processed = graph.node.counters["frames_processed"] - c0.get("frames_processed", 0)
    dropped = graph.node.counters["frames_dropped"] - c0.get("frames_dropped", 0)
    assert processed + dropped == 30
    assert dropped >= 15 and processed >= 2, (processed, dropped)
    assert graph.wait_for(lambda: graph.count("detections") - n_out0 == processed, 10)
    stamps = [m.header.stamp.sec for m in graph.messages("detections")[n_out0:]]
    assert stamps == sorted(stamps) and stamps[-1] == 3029  # the newest frame was served
    assert graph.wait_for(lambda: any(
        kv.key == "frames_dropped" and int(kv.value) >= dropped
        for m in graph.messages("diagnostics")[-3:] for st in m.status for kv in st.values), 10)


def _bad_inputs(frame: FrameInput):
    """(name, messages builder(sec), expected warning kind, expected text) of each bad input."""
    from vision_msgs.msg import Detection2D, ObjectHypothesisWithPose

    def base(sec):
        return frame_messages(frame, sec, 0)

    def enc(sec):
        m = base(sec)
        m.image.encoding = "yuv422"
        return m

    def size(sec):
        m = base(sec)
        m.camera_info.width, m.camera_info.height = 640, 480
        return m

    def zero_k(sec):
        m = base(sec)
        m.camera_info.k = [0.0] * 9
        return m

    def nan_k(sec):
        m = base(sec)
        m.camera_info.k = [math.nan] * 9
        return m

    def truncated(sec):
        m = base(sec)
        m.image.data = bytes(m.image.data)[:1000]
        return m

    def boxes(sec, dets):
        fr = replace(frame, detections=tuple(dets))
        return frame_messages(fr, sec, 0)

    def outside(sec):
        return boxes(sec, [BoxDetection(1, [400, 300, 450, 350], 0.9, "far")])

    def zero_size(sec):
        return boxes(sec, [BoxDetection(1, [20, 20, 20, 50], 0.9, "flat")])

    def unknown_class(sec):
        m = base(sec)
        m.detections.detections[0].results[0].hypothesis.class_id = "giraffe"
        return m

    def nan_depth(sec):
        m = base(sec)
        d = np.full((H, W), np.nan, np.float32)
        m.depth = conv.numpy_to_image(d, "32FC1", m.image.header)
        return m

    def zero_depth(sec):
        m = base(sec)
        m.depth = conv.numpy_to_image(np.zeros((H, W), np.uint16), "16UC1", m.image.header)
        return m

    def hundred(sec):
        m = boxes(sec, [])
        for i in range(100):
            d = Detection2D(id=f"d{i}")
            d.bbox.center.position.x, d.bbox.center.position.y = 10.0 + i, 10.0
            d.bbox.size_x = d.bbox.size_y = 0.0  # degenerate: cheap to refuse
            h = ObjectHypothesisWithPose()
            h.hypothesis.class_id, h.hypothesis.score = "mug", 0.5
            d.results = [h]
            m.detections.detections.append(d)
        return m

    return [
        ("unknown encoding", enc, "image_encoding", "encoding 'yuv422' refused"),
        ("image / camera_info sizes", size, "camera_info_size", "640x480 differs"),
        ("all-zero K", zero_k, "camera_info", "camera_info.k is all zero"),
        ("non-finite K", nan_k, "camera_info", "non-finite"),
        ("truncated data", truncated, "image", "data has 1000 bytes"),
        ("box outside the image", outside, "no_pose", "outside the 256x192 image"),
        ("zero-size box", zero_size, "no_pose", "zero or negative size"),
        ("unknown class id", unknown_class, "detections_class", "class_id ['giraffe']"),
        ("NaN depth", nan_depth, "depth_invalid", "no valid pixel"),
        ("zero depth", zero_depth, "depth_invalid", "no valid pixel"),
        ("100 detections", hundred, "detections_many", "100 detections in one frame"),
    ]


def test_every_bad_input_warns_and_the_node_keeps_answering(graph, frame):
    """Each bad input of issue 9 produces its warning (topic, field, value) and is skipped;
    after each, a valid frame still gets its poses."""
    sec = 4000
    one = replace(frame, detections=frame.detections[1:])  # the can alone: a cheap valid frame
    for name, build, kind, text in _bad_inputs(frame):
        k0 = graph.node.warning_counts[kind]
        n_log = len(graph.rosout_texts())
        f0 = graph.node.counters["frames_received"]
        graph.publish(build(sec))
        _wait_frames(graph, f0 + 1)
        assert graph.node.warning_counts[kind] > k0, (name, dict(graph.node.warning_counts))
        assert graph.wait_for(lambda t=text, n=n_log: any(
            t in x for x in graph.rosout_texts()[n:]), 10), (name, graph.rosout_texts()[n_log:])
        # still serving: a valid frame right after gets its pose
        # (frames whose depth is unusable are still estimated from colour: they answer too)
        graph.publish(frame_messages(one, sec + 1, 0))
        assert graph.wait_for(lambda s=sec + 1: any(
            m.header.stamp.sec == s for m in graph.messages("detections")[-3:]), 60), name
        last = [m for m in graph.messages("detections") if m.header.stamp.sec == sec + 1][-1]
        assert len(last.detections) == 1, name
        sec += 2


def test_the_executor_parameter(graph):
    """The console script's executor: events by default, an unknown kind refused by name."""
    from rclpy.executors import SingleThreadedExecutor

    from surfemb_core.errors import ConfigError
    from surfemb_ros.node import make_executor

    assert graph.node.get_parameter("executor").value == "events"
    assert type(graph.executor).__name__ == "EventsExecutor"
    ex = make_executor("single", graph.context)
    try:
        assert isinstance(ex, SingleThreadedExecutor)
    finally:
        ex.shutdown()
    with pytest.raises(ConfigError, match="executor: 'multi' is not one of events, single"):
        make_executor("multi", graph.context)
    # stderr without a file descriptor (a notebook, captured output): the EventsExecutor's
    # faulthandler.enable() must not fail (the demo's replay runs with captured output)
    import contextlib
    import io

    with contextlib.redirect_stderr(io.StringIO()):
        ex = make_executor("events", graph.context)
    try:
        assert type(ex).__name__ == "EventsExecutor"
    finally:
        ex.shutdown()


def test_parameter_ranges_and_core_validation(graph):
    res = graph.set_parameters({"estimator.gamma": 1000.0})
    assert res is not None and not res[0].successful
    assert "range" in res[0].reason or "1000" in res[0].reason, res[0].reason
    res = graph.set_parameters({"crop_res": 100})  # not a multiple of 32 (IntegerRange step)
    assert not res[0].successful
    res = graph.set_parameters({"estimator.mask_max_pool": 4})  # in range, but even
    assert not res[0].successful and "must be odd" in res[0].reason
    res = graph.set_parameters({"device": "cuda"})  # needs a reconfigure
    assert not res[0].successful and "read-only" in res[0].reason.lower()
    assert graph.node.get_parameter("estimator.gamma").value == 1.5
    res = graph.set_parameters({"estimator.gamma": 2.0})
    assert res[0].successful
    graph.node._apply_pending()
    assert graph.node.pipeline.estimator.config.gamma == 2.0
    assert graph.set_parameters({"estimator.gamma": 1.5})[0].successful
    graph.node._apply_pending()


@pytest.mark.parametrize("executor", ["events", "multi"])
def test_lifecycle_through_the_services_including_illegal_transitions(oracle, frame, executor):
    """Under the console script's executor (events) and a multi-threaded one."""
    from lifecycle_msgs.msg import Transition

    with NodeGraph(oracle, FAST_PARAMS, namespace=f"/lc_{executor}", executor=executor) as g:
        assert g.get_state() == "unconfigured"
        # illegal by id (activate from unconfigured): refused, the executor keeps serving
        r = g.change_state(Transition.TRANSITION_ACTIVATE)
        assert r is not None and not r.success
        r = g.change_state(label="deactivate")  # illegal by label
        assert r is not None and not r.success
        assert g.get_state() == "unconfigured"
        assert g.change_state(Transition.TRANSITION_CONFIGURE).success
        assert g.get_state() == "inactive" and g.node.pipeline is not None
        assert not g.node._subs  # inactive: no subscriptions yet
        assert g.change_state(Transition.TRANSITION_ACTIVATE).success
        assert g.get_state() == "active" and g.wait_connected()
        g.publish(frame_messages(frame, 10, 0))
        assert g.wait_for(lambda: g.count("detections") == 1, 60)
        assert not g.change_state(Transition.TRANSITION_CONFIGURE).success  # illegal by id
        assert g.change_state(Transition.TRANSITION_DEACTIVATE).success
        assert g.get_state() == "inactive" and not g.node._subs and not g.node._pubs
        g.publish(frame_messages(frame, 11, 0))
        time.sleep(1.0)
        assert g.count("detections") == 1  # inactive: nothing estimated
        assert g.change_state(Transition.TRANSITION_CLEANUP).success
        assert g.get_state() == "unconfigured" and g.node.pipeline is None
        # configure again and serve again
        assert g.change_state(label="configure").success
        assert g.change_state(label="activate").success and g.wait_connected()
        g.publish(frame_messages(frame, 12, 0))
        assert g.wait_for(lambda: g.count("detections") == 2, 60)
        assert g.messages("detections")[-1].header.stamp.sec == 12


def test_one_bad_object_is_reported_by_name_and_the_others_serve(oracle, frame, tmp_path):
    assets = REPO / "surfemb_core" / "assets" / "objects"
    y = tmp_path / "objects.yaml"
    y.write_text("objects:\n"
                 f"  - {{id: 1, name: mug, mesh: {assets / 'obj_000001.ply'}}}\n"
                 "  - {id: 2, name: drill, mesh: missing_drill.ply}\n"
                 f"  - {{id: 3, name: can, mesh: {assets / 'obj_000003.ply'}}}\n")
    f2 = OracleFactory(TRUTH)
    with NodeGraph(f2, dict(FAST_PARAMS, objects_file=str(y)), namespace="/bad") as g:
        assert g.change_state(label="configure").success
        assert sorted(g.node.pipeline.objects) == [1, 3]
        assert g.wait_for(lambda: any("object 'drill' is not served" in t and
                                      "missing_drill.ply" in t for t in g.rosout_texts()), 10)
        assert g.change_state(label="activate").success and g.wait_connected()
        g.publish(frame_messages(frame, 20, 0))
        assert g.wait_for(lambda: g.count("detections") == 1, 60)
        assert len(g.messages("detections")[0].detections) == 2
        diag = [st for m in g.messages("diagnostics") for st in m.status
                if st.name.endswith(": objects")]
        assert diag and diag[-1].values[0].key == "drill"


def test_fuzz_2000_malformed_messages_then_one_valid_frame(graph, oracle, frame):
    """Seeded, bounded fuzz over the four inputs; then a valid frame gets the core's poses."""
    from sensor_msgs.msg import CameraInfo, Image
    from vision_msgs.msg import Detection2D, Detection2DArray, ObjectHypothesisWithPose

    rng = np.random.default_rng(1209)
    encodings = ["rgb8", "bgr8", "mono8", "16UC1", "32FC1", "yuv422", "", "rgba8", "8UC3"]
    weird = [0.0, -1.0, 1e308, -1e308, math.inf, -math.inf, math.nan, 5e9]

    def num():
        return float(rng.choice(weird)) if rng.random() < 0.3 else float(rng.normal(0, 300))

    clock = {"i": 0}

    def header(m):
        # mostly shared, increasing stamps (so that malformed sets do form frames and reach
        # the conversion and the pipeline), sometimes a random one (clock jumps, sync resets)
        if rng.random() < 0.1:
            m.header.stamp.sec = int(rng.integers(0, 1000))
            m.header.stamp.nanosec = int(rng.integers(0, 10**9))
        else:
            m.header.stamp.sec, m.header.stamp.nanosec = 1000 + clock["i"] // 6, 0
        m.header.frame_id = "cam"

    def image():
        m = Image()
        header(m)
        m.height, m.width = int(rng.integers(0, 40)), int(rng.integers(0, 40))
        m.encoding = str(rng.choice(encodings))
        m.is_bigendian = int(rng.integers(0, 2))
        m.step = int(rng.integers(0, 200))
        m.data = rng.integers(0, 256, int(rng.integers(0, 5000)), dtype=np.uint8).tobytes()
        if rng.random() < 0.2:  # a consistent image with a valid-looking layout
            m.height, m.width, m.encoding = 24, 32, "rgb8"
            m.step, m.data = 96, rng.integers(0, 256, 24 * 96, dtype=np.uint8).tobytes()
        return m

    def info():
        m = CameraInfo()
        header(m)
        m.width, m.height = int(rng.integers(0, 100)), int(rng.integers(0, 100))
        m.k = [num() for _ in range(9)]
        if rng.random() < 0.3:
            m.k = [300.0, 0.0, 16.0, 0.0, 300.0, 12.0, 0.0, 0.0, 1.0]
            m.width, m.height = 32, 24
        m.p = [num() for _ in range(12)]
        return m

    def dets():
        m = Detection2DArray()
        header(m)
        for i in range(int(rng.integers(0, 6 if rng.random() < 0.95 else 150))):
            d = Detection2D(id=str(i))
            d.bbox.center.position.x, d.bbox.center.position.y = num(), num()
            d.bbox.size_x, d.bbox.size_y = num(), num()
            for _ in range(int(rng.integers(0, 3))):
                h = ObjectHypothesisWithPose()
                h.hypothesis.class_id = str(rng.choice(["1", "3", "mug", "x", "", "99"]))
                h.hypothesis.score = num()
                d.results.append(h)
            m.detections.append(d)
        return m

    makers = {"image": image, "camera_info": info, "detections": dets, "depth": image}
    f0 = graph.node.counters["frames_received"]
    topics = list(makers)
    for i in range(2000):
        clock["i"] = i
        t = topics[int(rng.integers(0, 4))]
        graph.pubs[t].publish(makers[t]())
        if i % 100 == 99:
            time.sleep(0.05)  # let the DDS queues drain (bounded: depth 10)
    assert graph.wait_for(graph.node.idle, 120)
    time.sleep(0.5)
    assert graph.wait_for(graph.node.idle, 120)
    assert graph._thread.is_alive() and graph.node._worker.is_alive()
    received = sum(graph.node.counters[f"received_{t}"] for t in topics)
    assert received > 1000, dict(graph.node.counters)  # most fuzz messages reached the node
    formed = graph.node.counters["frames_received"] - f0
    # and many formed frames to convert (17 of 2,000 messages formed one in a run beside four
    # busy processes on two cores, when DDS dropped a third of the fuzz: the bound leaves room)
    assert formed >= 10, dict(graph.node.counters)
    # one valid frame: the exact answer of the core
    n_out = graph.count("detections")
    msgs = frame_messages(frame, 5000, 42)
    graph.publish(msgs)
    assert graph.wait_for(lambda: any(m.header.stamp.sec == 5000
                                      for m in graph.messages("detections")[n_out:]), 60)
    out = [m for m in graph.messages("detections")[n_out:] if m.header.stamp.sec == 5000][-1]
    direct = [r for r in _direct(oracle, msgs, 5000, 42).instances if r.ok]
    assert [d.results[0].pose.pose for d in out.detections] == [
        conv.pose_to_msg(r.pose) for r in direct]
