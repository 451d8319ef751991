"""A real rclpy graph around the node, for tests and benchmarks (loopback DDS only).

:class:`NodeGraph` starts, in one rclpy context of its own (``ROS_DOMAIN_ID`` from the
environment; callers set ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` first):

* the :class:`surfemb_ros.node.SurfEmbNode` under test (with a ``pipeline_factory``, e.g. the
  oracle pipeline of ``surfemb_core.pipeline``);
* a driver node that publishes ``image``, ``camera_info``, ``detections`` and ``depth`` and
  subscribes to the node's outputs, ``/diagnostics``, ``/tf`` and ``/rosout``;
* an executor spinning both in a background thread (:func:`spin_guarded`): multi-threaded by
  default, or the console script's (``executor="events"``).

:class:`FrameMessages` renders frames of known objects at known poses with the core's renderer
and turns them into the four input messages.
"""

from __future__ import annotations

import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np

from surfemb_core.geometry.pose import Pose
from surfemb_core.pipeline import FrameInput, synthetic_frame


def check_environment() -> None:
    """Refuse to start rclpy unless discovery stays on this machine."""
    if os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE") != "LOCALHOST":
        raise RuntimeError("set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST (and a ROS_DOMAIN_ID of "
                           "your own) before starting rclpy")


@dataclass
class FrameMessages:
    """The four input messages of one frame (depth may be None) and the frame itself."""

    image: object
    camera_info: object
    detections: object
    depth: object | None
    frame: FrameInput

    def all(self) -> list[tuple[str, object]]:
        out = [("image", self.image), ("camera_info", self.camera_info)]
        if self.depth is not None:
            out.append(("depth", self.depth))
        out.append(("detections", self.detections))
        return out


def frame_messages(
    frame: FrameInput,
    sec: int,
    nanosec: int = 0,
    frame_id: str = "camera_color_optical_frame",
    class_ids: Mapping[int, str] | None = None,
    depth: bool = True,
) -> FrameMessages:
    """The messages of a frame with header stamp (sec, nanosec); depth as 16UC1 mm."""
    from std_msgs.msg import Header

    from surfemb_ros import conversions as conv

    h = Header(frame_id=frame_id)
    h.stamp.sec, h.stamp.nanosec = int(sec), int(nanosec)
    img = conv.numpy_to_image(frame.rgb, "rgb8", h)
    info = conv.K_to_camera_info(frame.K, frame.width, frame.height, h)
    dets = conv.detections2d_to_msg(frame.detections, h, class_ids)
    dmsg = None
    if depth and frame.depth_mm is not None:
        d = np.clip(np.round(np.nan_to_num(frame.depth_mm)), 0, 65535).astype(np.uint16)
        dmsg = conv.numpy_to_image(d, "16UC1", h)
    return FrameMessages(img, info, dets, dmsg, frame)


def render_frame(objects, truth: Mapping[int, Pose], K: np.ndarray, width: int, height: int,
                 sec: int, nanosec: int = 0, **kwargs) -> FrameMessages:
    """Render (core renderer) and wrap one frame of ``objects`` at the ``truth`` poses."""
    frame, _ = synthetic_frame(objects, truth, K, width, height)
    return frame_messages(frame, sec, nanosec, **kwargs)


class OracleFactory:
    """A ``pipeline_factory`` for the node: oracle pipelines sharing one oracle and surfaces.

    The oracle query model and the surfaces are built once (first call); every call returns a
    new ``FramePipeline`` with the settings of the ``PipelineParams`` it gets (as the node's
    configure does), so several nodes / reconfigures cost nothing extra.

    Args:
        truth: obj_id -> true pose(s), or a callable frame -> that mapping (see
            ``OracleQueryModel``); changeable later through ``set_truth``.
        n_surface_samples, n_render_points, **oracle_kwargs: see ``oracle_pipeline``.
    """

    def __init__(self, truth=None, n_surface_samples: int = 1500,
                 n_render_points: int = 15000, **oracle_kwargs):
        self.truth = truth
        self.kw = dict(n_surface_samples=n_surface_samples, n_render_points=n_render_points,
                       **oracle_kwargs)
        self.base = None
        self.built: list = []

    def __call__(self, params):
        from surfemb_core.pipeline import FramePipeline, oracle_pipeline
        from surfemb_core.pose import PoseEstimator

        if self.base is None:
            self.base = oracle_pipeline(params, truth=self.truth, **self.kw)
        b = self.base
        p = FramePipeline(b.query_model, b.surfaces, PoseEstimator(params.estimator,
                                                                   params.device),
                          params.pipeline, b.objects, params.device)
        p.class_map, p.load_errors, p.meshes = dict(b.class_map), dict(b.load_errors), b.meshes
        self.built.append(p)
        return p

    def set_truth(self, truth) -> None:
        self.truth = truth
        if self.base is not None:
            self.base.query_model.set_truth(truth)


class NodeGraph:
    """The node under test, a driver node and an executor thread (see the module docstring).

    Args:
        pipeline_factory: passed to ``SurfEmbNode``.
        parameters: parameter overrides of the node (name -> value).
        node_name: the node's name.
        input_reliable: publish the inputs with reliable QoS (else best effort).
        executor: ``"multi"`` (default: a ``MultiThreadedExecutor`` of ``executor_threads``
            threads), or an executor of the console script (``"events"``, its default, or
            ``"single"``; :func:`surfemb_ros.node.make_executor`).
        executor_threads: threads of the multi-threaded executor.
        record: the outputs to subscribe to (default: all; a benchmark may take only
            ``("detections",)``, as a typical downstream node does).
        raw_outputs: outputs subscribed to as serialised bytes (``raw=True``): ``received``
            then holds the bytes as they arrived (their receipt time before any
            deserialisation) and :meth:`messages` deserialises them.

    Attributes:
        node: the ``SurfEmbNode``.
        received: output name -> list of (receipt ``time.perf_counter()``, message);
            names: detections, poses, markers, overlay, tf, diagnostics, rosout, pose/<name>.
    """

    def __init__(self, pipeline_factory: Callable, parameters: Mapping | None = None,
                 node_name: str = "surfemb_node", input_reliable: bool = True,
                 pose_topics: tuple[str, ...] = (), namespace: str = "",
                 executor_threads: int = 3, record: tuple[str, ...] | None = None,
                 executor: str = "multi", raw_outputs: tuple[str, ...] = ()):
        check_environment()
        import rclpy
        from rclpy.executors import MultiThreadedExecutor
        from rclpy.parameter import Parameter

        from surfemb_ros.node import SurfEmbNode

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=int(os.environ.get("ROS_DOMAIN_ID", "0")))
        overrides = [Parameter(k, value=v) for k, v in (parameters or {}).items()]
        self.ns = namespace.rstrip("/")
        self.node = SurfEmbNode(node_name, pipeline_factory=pipeline_factory,
                                context=self.context, parameter_overrides=overrides,
                                namespace=self.ns or None)
        self.driver = rclpy.create_node(f"{node_name}_test_driver", context=self.context,
                                        namespace=self.ns or None)
        self.received: dict[str, list] = defaultdict(list)
        self._lock = threading.Lock()
        self._arrived = threading.Condition(self._lock)  # notified on every received output
        self.last_publish_s: float = 0.0  # seconds the last publish() call took
        self._raw = frozenset(raw_outputs)
        self._types: dict[str, type] = {}
        self._make_io(f"{self.ns}/{node_name}", input_reliable, pose_topics, record)
        if executor == "multi":
            self.executor = MultiThreadedExecutor(num_threads=executor_threads,
                                                  context=self.context)
        else:
            from surfemb_ros.node import make_executor

            self.executor = make_executor(executor, self.context, self.node.get_logger())
        self.executor.add_node(self.node)
        self.executor.add_node(self.driver)
        self._stop = False
        from surfemb_ros.node import spin_guarded

        self._thread = threading.Thread(
            target=spin_guarded, args=(self.executor, self.node, lambda: self._stop),
            name="node_graph_spin", daemon=True)
        self._thread.start()

    def _make_io(self, name: str, reliable: bool, pose_topics, record=None) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseArray, PoseStamped
        from rcl_interfaces.msg import Log
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import CameraInfo, Image
        from vision_msgs.msg import Detection2DArray, Detection3DArray
        from visualization_msgs.msg import MarkerArray

        rel = ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT
        qin = QoSProfile(depth=10, reliability=rel)
        d = self.driver
        self.pubs = {
            "image": d.create_publisher(Image, "image", qin),
            "camera_info": d.create_publisher(CameraInfo, "camera_info", qin),
            "detections": d.create_publisher(Detection2DArray, "detections", qin),
            "depth": d.create_publisher(Image, "depth", qin),
        }
        qout = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        outs = [("detections", Detection3DArray, f"{name}/detections"),
                ("poses", PoseArray, f"{name}/poses"),
                ("markers", MarkerArray, f"{name}/markers"),
                ("diagnostics", DiagnosticArray, "/diagnostics"),
                ("rosout", Log, "/rosout")]
        outs += [(f"pose/{p}", PoseStamped, f"{name}/pose/{p}") for p in pose_topics]
        try:
            from tf2_msgs.msg import TFMessage

            outs.append(("tf", TFMessage, "/tf"))
        except ImportError:  # pragma: no cover
            pass
        self.subs = []
        if record is not None:
            outs = [o for o in outs if o[0] in record]
        self._recorded = {o[0] for o in outs}
        for key, typ, topic in outs:
            q = qout
            if key == "rosout":
                from rclpy.qos import DurabilityPolicy

                q = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                               durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self._types[key] = typ
            self.subs.append(d.create_subscription(typ, topic, self._keep(key), q,
                                                   raw=key in self._raw))
        self._overlay_sub = None
        self._overlay_topic = f"{name}/debug/overlay"
        self.node_path = name  # fully qualified node name

    def _keep(self, key: str):
        def cb(msg):
            t = time.perf_counter()
            with self._arrived:
                self.received[key].append((t, msg))
                self._arrived.notify_all()
        return cb

    def wait_count(self, key: str, n: int, timeout: float = 30.0) -> bool:
        """Wait until ``n`` messages of output ``key`` arrived (woken by their arrival, no
        polling); False after ``timeout`` seconds."""
        end = time.monotonic() + timeout
        with self._arrived:
            while len(self.received[key]) < n:
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self._arrived.wait(left)
            return True

    def subscribe_overlay(self) -> None:
        """Subscribe to ``~/debug/overlay`` (the node draws it only while someone does)."""
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Image

        self._overlay_sub = self.driver.create_subscription(
            Image, self._overlay_topic, self._keep("overlay"),
            QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def unsubscribe_overlay(self) -> None:
        if self._overlay_sub is not None:
            self.driver.destroy_subscription(self._overlay_sub)
            self._overlay_sub = None

    # ------------------------------------------------------------------ driving
    def wait_for(self, pred: Callable[[], bool], timeout: float = 30.0,
                 poll: float = 0.01) -> bool:
        """Wait until ``pred()`` is true; False after ``timeout`` seconds."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(poll)
        return bool(pred())

    def count(self, key: str) -> int:
        with self._lock:
            return len(self.received[key])

    def messages(self, key: str) -> list:
        """The messages of output ``key`` received so far (raw outputs deserialised)."""
        with self._lock:
            got = [m for _, m in self.received[key]]
        if key in self._raw:
            from rclpy.serialization import deserialize_message

            got = [deserialize_message(m, self._types[key]) for m in got]
        return got

    def wait_connected(self, timeout: float = 20.0) -> bool:
        """Wait until the node subscribes to every input and the node's publishers see the
        driver's subscriptions to their outputs (the node builds an output only when it has a
        subscriber, so a frame published before discovery completes would skip it)."""
        def ok():
            pubs = getattr(self.node, "_pubs", None) or {}
            if pubs.get("detections") is None:
                return False
            watched = [pubs[k] for k in self._recorded if k in pubs and k != "diagnostics"]
            return (all(p.get_subscription_count() > 0 for p in self.pubs.values())
                    and all(p.get_subscription_count() > 0 for p in watched))
        return self.wait_for(ok, timeout)

    def publish(self, msgs: FrameMessages | list[tuple[str, object]]) -> float:
        """Publish a frame's messages (detections last; each a message or its serialised
        bytes); returns ``time.perf_counter()`` before the first ``publish``."""
        items = msgs.all() if isinstance(msgs, FrameMessages) else msgs
        t = time.perf_counter()
        for topic, m in items:
            self.pubs[topic].publish(m)
        self.last_publish_s = time.perf_counter() - t
        return t

    def call(self, srv_type, name: str, request, timeout: float = 20.0):
        """Call a service of the graph and wait for the answer (None on timeout)."""
        cli = self.driver.create_client(srv_type, name)
        try:
            if not cli.wait_for_service(timeout_sec=timeout):
                return None
            fut = cli.call_async(request)
            end = time.monotonic() + timeout
            while not fut.done() and time.monotonic() < end:
                time.sleep(0.01)
            return fut.result() if fut.done() else None
        finally:
            self.driver.destroy_client(cli)

    def change_state(self, transition_id: int | None = None, label: str = "",
                     timeout: float = 120.0):
        """``~/change_state`` through the lifecycle service; returns the response."""
        from lifecycle_msgs.srv import ChangeState

        req = ChangeState.Request()
        if transition_id is not None:
            req.transition.id = int(transition_id)
        req.transition.label = label
        return self.call(ChangeState, f"{self.node_path}/change_state", req, timeout)

    def get_state(self) -> str | None:
        from lifecycle_msgs.srv import GetState

        r = self.call(GetState, f"{self.node_path}/get_state", GetState.Request())
        return None if r is None else r.current_state.label

    def set_parameters(self, values: Mapping) -> list:
        """``~/set_parameters`` through the service; returns the per-parameter results."""
        from rcl_interfaces.srv import SetParameters
        from rclpy.parameter import Parameter

        req = SetParameters.Request(
            parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
        r = self.call(SetParameters, f"{self.node_path}/set_parameters", req)
        return None if r is None else list(r.results)

    def rosout_texts(self) -> list[str]:
        return [m.msg for m in self.messages("rosout")]

    def close(self) -> None:
        import rclpy

        self._stop = True
        self._thread.join(timeout=10)
        self.node._stop_worker()
        self.executor.shutdown(timeout_sec=5)
        self.node.destroy_node()
        self.driver.destroy_node()
        rclpy.try_shutdown(context=self.context)

    def __enter__(self) -> NodeGraph:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
