"""The SurfEmb pose estimation node (``rclpy.lifecycle.LifecycleNode``).

Topics (inputs relative, so they can be remapped; outputs in the node's private namespace):

* in: ``image`` (``sensor_msgs/Image`` rgb8, bgr8 or mono8), ``camera_info``
  (``sensor_msgs/CameraInfo``), ``detections`` (``vision_msgs/Detection2DArray``), optional
  ``depth`` (``sensor_msgs/Image`` 16UC1 mm or 32FC1 m, registered to ``image``);
* out: ``~/detections`` (``vision_msgs/Detection3DArray``), ``~/poses``
  (``geometry_msgs/PoseArray``), ``~/pose/<object name>`` (``geometry_msgs/PoseStamped``),
  ``~/markers`` (``visualization_msgs/MarkerArray``), ``~/debug/overlay`` (``Image``), ``/tf``
  (``tf2_msgs/TFMessage``), ``/diagnostics`` (every ``diagnostics_period`` seconds, a timer).
  Each output is built only while it has a subscriber (``get_subscription_count``).

Every output carries the colour image's header (stamp, optical frame) and metres.

Lifecycle (``lifecycle_msgs`` services ``~/change_state``, ``~/get_state``, ...):

* ``configure``: read the parameters, load and check the objects YAML object by object (one
  bad object is reported by name, the others serve), the checkpoint, surface samples (cached)
  and keys. FAILURE (back to unconfigured) when nothing can be served.
* ``activate``: create the publishers and subscriptions, start the inference thread.
* ``deactivate``: destroy them, stop the thread (a frame in progress finishes first).
* ``cleanup``: release the pipeline (model, keys; GPU memory with it).
* ``shutdown``: deactivate and clean up from any state.

An illegal transition requested **by id** is refused (``success: false``) with a warning
instead of raising ``RCLError`` inside the service (ros2/rclpy#1209), and :func:`spin_guarded`
keeps the executor alive should anything else raise it.

Threads: the inputs are subscribed **raw** (serialised bytes, read into light views by
:mod:`surfemb_ros.cdr`, falling back to rclpy's deserialisation); their callbacks only queue
messages into the approximate-time synchroniser and hand a matched frame to the inference
thread through a condition variable; at most one frame waits (the newest wins, replaced
frames are counted as ``frames_dropped``). All crops of a frame go through the query model in
one batch (``surfemb_core.pipeline``).

Test seam: ``SurfEmbNode(pipeline_factory=f)`` builds the pipeline with ``f(PipelineParams)``
instead of :func:`surfemb_core.pipeline.load_pipeline` (e.g. ``oracle_pipeline`` with known
true poses), so tests check exact pose values without a trained network.
"""

from __future__ import annotations

import contextlib
import gc
import re
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from typing import NamedTuple

import rclpy
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from sensor_msgs.msg import CameraInfo, Image
from vision_msgs.msg import Detection2DArray, Detection3DArray

from surfemb_core.errors import ConfigError, SurfEmbError
from surfemb_core.pipeline import FrameInput, FramePipeline, PipelineParams, load_pipeline
from surfemb_core.pose.estimator import PoseEstimator
from surfemb_ros import cdr
from surfemb_ros import conversions as conv
from surfemb_ros import params as P
from surfemb_ros.diagnostics import node_diagnostics
from surfemb_ros.sync import ApproximateTimeSync, SyncedFrame

try:  # built from interfaces/tf2_msgs by scripts/setup.sh, or from a ROS install
    from tf2_msgs.msg import TFMessage
except ImportError:  # pragma: no cover - depends on the installation
    TFMessage = None

#: input topic -> message type (the node subscribes to the serialised messages)
INPUT_TYPES = {"image": Image, "camera_info": CameraInfo, "detections": Detection2DArray,
               "depth": Image}

_TOPIC_SAFE = re.compile(r"[^A-Za-z0-9_]")


class FrameTiming(NamedTuple):
    """Timing of one served frame (``SurfEmbNode.latencies``).

    Attributes:
        stamp_ns: the colour image's header stamp, ns.
        latency_s: last input message handed to the inference thread (``t_in``) -> every
            output published, seconds.
        core_s: ``FramePipeline.process``'s own ``timings["total"]``, seconds.
        stages: seconds per node stage: ``handoff`` (``t_in`` -> the inference thread takes
            the frame), ``convert`` (messages -> ``FrameInput``), ``core`` (the call of
            ``process`` as the node sees it), ``outputs`` (every output built and published),
            ``detections_out`` (end of ``core`` -> ``~/detections`` handed to the middleware);
            and CPU seconds of the node's own code (``time.thread_time``, so waiting for the
            CPU or the GIL is not in them; rclpy's executor and the middleware are not either):
            ``cpu_inputs`` (the frame's input callbacks: reading the bytes, synchronising),
            ``cpu_convert``, ``cpu_core`` (the pipeline, this thread only),
            ``cpu_detections_out``, ``cpu_outputs``.
        t_in: ``time.perf_counter()`` when the frame's last message was handed over (in the
            subscription callback, after synchronisation).
        t_detections: ``time.perf_counter()`` when ``publish`` of ``~/detections`` returned
            (None when it was not published).
    """

    stamp_ns: int
    latency_s: float
    core_s: float
    stages: dict
    t_in: float
    t_detections: float | None


def topic_name(name: str) -> str:
    """An object name as a ROS topic / frame token (letters, digits, underscores)."""
    s = _TOPIC_SAFE.sub("_", name)
    return s if s and not s[0].isdigit() else f"obj_{s}"


class SurfEmbNode(LifecycleNode):
    """SurfEmb 6D pose estimation as a lifecycle node (see the module docstring).

    Args:
        node_name: the node's name (default ``surfemb_node``; ``-r __node:=...`` overrides).
        pipeline_factory: ``PipelineParams -> FramePipeline``; default ``load_pipeline``. The
            test seam: an oracle pipeline gives exact poses without a trained network.
        **kwargs: passed to ``LifecycleNode`` (``context``, ``namespace``,
            ``parameter_overrides``, ...).

    Attributes:
        counters: frames received / processed / dropped, messages received per input
            (``received_<topic>``) and published per output (``published_<output>``),
            warnings, errors.
        warning_counts: warning kind -> how often it happened (also logged, throttled).
        last_result: the last frame's ``FrameResult`` (None before the first).
        last_latency_s: the last frame's latency, last message in -> outputs published.
        latencies: :class:`FrameTiming` of the last 10,000 served frames (about 1 KB each).
    """

    def __init__(
        self,
        node_name: str = "surfemb_node",
        *,
        pipeline_factory: Callable[[PipelineParams], FramePipeline] | None = None,
        **kwargs,
    ):
        super().__init__(node_name, **kwargs)
        self._factory = pipeline_factory or load_pipeline
        self.specs = P.declare_all(self)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self._guard_change_state()
        self.pipeline: FramePipeline | None = None
        self.counters: Counter = Counter()
        self.warning_counts: Counter = Counter()
        self._warn_last: dict[str, float] = {}
        self._warn_suppressed: Counter = Counter()
        self.last_result = None
        self.last_latency_s: float | None = None
        self.last_overhead: dict[str, float] = {}
        self.latencies: deque = deque(maxlen=10_000)  # about 1 KB each
        self._last_failures: dict[str, str] = {}
        self._diag_timer = None
        self._names: dict[int, str] = {}
        self._frame_names: dict[int, str] = {}
        self._last_poses: dict[int, tuple[int, object]] = {}
        self._pending: tuple | None = None
        self._subs: list = []
        self._pubs: dict[str, object] = {}
        self._pose_pubs: dict[int, object] = {}
        self._cond = threading.Condition()
        self._slot: tuple[SyncedFrame, float, float] | None = None
        self._in_cpu = 0.0  # CPU seconds of input callbacks since the last hand-over
        self._stop = False
        self._busy = False
        self._worker: threading.Thread | None = None
        self._inputs_group = MutuallyExclusiveCallbackGroup()
        self.sync = ApproximateTimeSync(self._p("sync_slop"), self._p("sync_queue_size"),
                                        self._p("require_depth"))
        self._state = "unconfigured"

    # ------------------------------------------------------------------ helpers
    def _p(self, name: str):
        return self.get_parameter(name).value

    def _values(self) -> dict:
        return {s.name: self._p(s.name) for s in self.specs}

    def _warn(self, kind: str, text: str) -> None:
        """A warning, throttled per kind (``warn_throttle`` seconds), counted always."""
        self.warning_counts[kind] += 1
        self.counters["warnings"] += 1
        now = time.monotonic()
        if now - self._warn_last.get(kind, -1e18) >= self._p("warn_throttle"):
            n = self._warn_suppressed.pop(kind, 0)
            extra = f" ({n} more like this suppressed)" if n else ""
            self.get_logger().warning(text + extra)
            self._warn_last[kind] = now
        else:
            self._warn_suppressed[kind] += 1

    def _guard_change_state(self) -> None:
        """Refuse illegal transitions requested by id cleanly (ros2/rclpy#1209)."""
        srv = getattr(self, "_service_change_state", None)
        if srv is None:
            return
        inner = srv.callback

        def guarded(req, resp):
            if not req.transition.label:
                ids = {t[0] for t in self._state_machine.available_transitions}
                if req.transition.id not in ids:
                    cur = self._state_machine.current_state[1]
                    self.get_logger().warning(
                        f"change_state: transition id {req.transition.id} is not available "
                        f"in state '{cur}' (available: {sorted(ids)}); refused")
                    resp.success = False
                    return resp
            try:
                return inner(req, resp)
            except Exception as err:  # RCLError and whatever a callback raises
                self.get_logger().error(f"change_state failed: {type(err).__name__}: {err}")
                resp.success = False
                return resp

        srv.callback = guarded

    # ------------------------------------------------------------------ parameters
    def _on_set_parameters(self, changes) -> SetParametersResult:
        values = self._values()
        for p in changes:
            values[p.name] = p.value
        try:
            pc, ec = P.configs_from_values(values)
        except (ConfigError, TypeError, ValueError) as err:
            return SetParametersResult(successful=False, reason=str(err))
        names = {p.name for p in changes}
        if "sync_slop" in names:
            self.sync.slop = float(values["sync_slop"])
        if "require_depth" in names:
            self.sync.require_depth = bool(values["require_depth"])
        if "diagnostics_period" in names and self._pubs:
            self._restart_diagnostics_timer(float(values["diagnostics_period"]))
        if self.pipeline is not None and names & {s.name for s in self.specs
                                                  if s.group != "node"}:
            self._pending = (pc, ec)  # applied by the inference thread between frames
        return SetParametersResult(successful=True)

    def pipeline_params(self) -> PipelineParams:
        """The parameters as the core's ``PipelineParams``."""
        pc, ec = P.configs_from_values(self._values())
        return PipelineParams(
            objects_file=self._p("objects_file") or None,
            checkpoint=self._p("checkpoint") or None,
            device=self._p("device"),
            n_surface_samples=self._p("n_surface_samples"),
            cache_dir=self._p("cache_dir") or None,
            pipeline=pc,
            estimator=ec,
        )

    # ------------------------------------------------------------------ lifecycle
    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        t = time.perf_counter()
        try:
            params = self.pipeline_params()
            self.pipeline = self._factory(params)
        except (SurfEmbError, OSError, RuntimeError, ValueError) as err:
            self.get_logger().error(f"configure failed: {type(err).__name__}: {err}")
            self.pipeline = None
            return TransitionCallbackReturn.FAILURE
        for name, why in self.pipeline.load_errors.items():
            self.get_logger().warning(f"object '{name}' is not served: {why}")
        names = [o.name for o in self.pipeline.objects.values()]
        self.get_logger().info(
            f"configured in {time.perf_counter() - t:.1f} s: serving {names} on "
            f"{params.device}; class ids {sorted(self.pipeline.class_map)}")
        self._names = {oid: o.name for oid, o in self.pipeline.objects.items()}
        self._frame_names = {oid: topic_name(n) for oid, n in self._names.items()}
        self._class_of: dict[int, str] = {}
        for cid, oid in self.pipeline.class_map.items():
            self._class_of.setdefault(oid, cid)
        self._state = "inactive"
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        if self.pipeline is None:
            return TransitionCallbackReturn.FAILURE
        self._create_io()
        self.sync.clear()
        self._stop = False
        self._worker = threading.Thread(target=self._work, name="surfemb_inference",
                                        daemon=True)
        self._worker.start()
        self._state = "active"
        self.get_logger().info("active: subscribed to image, camera_info, detections, depth")
        self._publish_diagnostics(force=True)
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._stop_worker()
        self._destroy_io()
        self.sync.clear()
        self._state = "inactive"
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._release()
        self._state = "unconfigured"
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown("finalized")
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._teardown("unconfigured")
        return TransitionCallbackReturn.SUCCESS

    def _teardown(self, next_state: str) -> None:
        """Stop the worker, drop subscriptions and publishers, free the pipeline (GPU too)."""
        self._stop_worker()
        self._destroy_io()
        self._release()
        self._state = next_state

    def _release(self) -> None:
        dev = getattr(self.pipeline, "device", "cpu")
        self.pipeline = None
        self._last_poses.clear()
        self.last_result = None
        gc.collect()
        if str(dev).startswith("cuda"):
            import torch

            torch.cuda.empty_cache()

    # ------------------------------------------------------------------ I/O
    def _create_io(self) -> None:
        if self._p("qos_reliable"):
            qos = QoSProfile(depth=self._p("qos_depth"), reliability=ReliabilityPolicy.RELIABLE,
                             history=HistoryPolicy.KEEP_LAST)
        else:
            qos = replace_depth(qos_profile_sensor_data, self._p("qos_depth"))
        g = self._inputs_group
        # raw: the serialised bytes, read by surfemb_ros.cdr (rclpy's field-by-field Python
        # message objects cost more than everything else the node does per frame)
        self._subs = [
            self.create_subscription(typ, topic, self._input_callback(topic), qos,
                                     callback_group=g, raw=True)
            for topic, typ in INPUT_TYPES.items()
        ]
        out = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        from geometry_msgs.msg import PoseArray, PoseStamped
        from visualization_msgs.msg import MarkerArray

        self._pubs = {
            "detections": self.create_publisher(Detection3DArray, "~/detections", out),
            "poses": self.create_publisher(PoseArray, "~/poses", out),
        }
        if self._p("publish_markers"):
            self._pubs["markers"] = self.create_publisher(MarkerArray, "~/markers", out)
        if self._p("publish_overlay"):
            self._pubs["overlay"] = self.create_publisher(Image, "~/debug/overlay", out)
        if self._p("publish_tf"):
            if TFMessage is None:
                self.get_logger().warning("tf2_msgs is not importable: no object frames on /tf"
                                          " (bash scripts/setup.sh builds it)")
            else:
                self._pubs["tf"] = self.create_publisher(
                    TFMessage, "/tf", QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                                 durability=DurabilityPolicy.VOLATILE))
        if self._p("publish_diagnostics"):
            from diagnostic_msgs.msg import DiagnosticArray

            self._pubs["diagnostics"] = self.create_publisher(DiagnosticArray, "/diagnostics",
                                                              out)
        self._restart_diagnostics_timer(self._p("diagnostics_period"))
        self._pose_pubs = {}
        if self._p("publish_pose_topics"):
            for oid, obj in self.pipeline.objects.items():
                self._pose_pubs[oid] = self.create_publisher(
                    PoseStamped, f"~/pose/{topic_name(obj.name)}", out)

    def _destroy_io(self) -> None:
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        for s in self._subs:
            self.destroy_subscription(s)
        for p in list(self._pubs.values()) + list(self._pose_pubs.values()):
            self.destroy_publisher(p)
        self._subs, self._pubs, self._pose_pubs = [], {}, {}

    # ------------------------------------------------------------------ inputs
    def _input_callback(self, topic: str) -> Callable:
        def cb(msg) -> None:
            self._on_msg(topic, msg)
        return cb

    def _on_msg(self, topic: str, msg) -> None:
        """One input message: serialised bytes (the node's raw subscriptions) or a message.

        The callback's CPU time accumulates until a frame is handed over (``cpu_inputs``)."""
        c0 = time.thread_time()
        try:
            self._on_msg_inner(topic, msg, c0)
        finally:
            self._in_cpu += time.thread_time() - c0

    def _on_msg_inner(self, topic: str, msg, c0: float) -> None:
        self.counters[f"received_{topic}"] += 1
        try:
            msg = cdr.read_input(topic, msg, INPUT_TYPES[topic])
        except Exception as err:  # bytes that are no message of the topic's type
            self._warn(f"decode_{topic}", f"{topic}: message not readable "
                                          f"({type(err).__name__}: {str(err)[:200]})")
            return
        try:
            frame = self.sync.add(topic, msg)
        except Exception as err:  # a header the synchroniser cannot read
            self._warn(f"sync_{topic}", f"{topic}: message not usable by the synchroniser "
                                        f"({type(err).__name__}: {err})")
            return
        if frame is None:
            return
        with self._cond:
            if self._slot is not None:
                self.counters["frames_dropped"] += 1  # the newest frame wins
            t_in = time.perf_counter()
            so_far = time.thread_time() - c0  # this callback's CPU so far: this frame's;
            cpu_in, self._in_cpu = self._in_cpu + so_far, -so_far  # the rest: the next one's
            self._slot = (frame, t_in, cpu_in)
            self._cond.notify()

    def idle(self) -> bool:
        """No frame waiting and none in progress."""
        with self._cond:
            return self._slot is None and not self._busy

    # ------------------------------------------------------------------ inference thread
    def _stop_worker(self) -> None:
        with self._cond:
            self._stop = True
            self._slot = None
            self._cond.notify_all()
        if self._worker is not None:
            self._worker.join(timeout=60.0)
            self._worker = None

    def _work(self) -> None:
        while True:
            with self._cond:
                while self._slot is None and not self._stop:
                    self._cond.wait()
                if self._stop:
                    return
                frame, t_in, cpu_in = self._slot
                self._slot = None
                self._busy = True
            try:
                self._apply_pending()
                self._process(frame, t_in, time.perf_counter(), cpu_in)
            except Exception as err:  # never let one frame end the thread
                self.counters["errors"] += 1
                self._warn("error", f"frame {frame.stamp_ns} failed: {type(err).__name__}: "
                                    f"{str(err)[:300]}")
            finally:
                with self._cond:
                    self._busy = False

    def _apply_pending(self) -> None:
        pend, self._pending = self._pending, None
        if pend is None or self.pipeline is None:
            return
        pc, ec = pend
        self.pipeline.config = pc
        if ec != self.pipeline.estimator.config:
            self.pipeline.estimator = PoseEstimator(ec, device=self.pipeline.device)

    def _frame_input(self, f: SyncedFrame) -> FrameInput | None:
        """Convert a synchronised set of messages; warn and return None when unusable."""
        pipe = self.pipeline
        enc = str(f.image.encoding)
        if enc not in conv.COLOR_ENCODINGS:
            self._warn("image_encoding", f"image: encoding '{enc}' refused (the node takes "
                                         f"{', '.join(conv.COLOR_ENCODINGS)}); frame skipped")
            return None
        try:
            arr, enc = conv.image_to_numpy(f.image)
        except conv.MessageError as err:
            self._warn("image", f"image: {err}; frame skipped")
            return None
        rgb = conv.color_to_rgb(arr, enc)
        H, W = rgb.shape[:2]
        info = f.camera_info
        try:
            K = conv.camera_info_to_K(info, rectified=self._p("rectified"))
        except SurfEmbError as err:
            self._warn("camera_info", f"camera_info: {err}; frame skipped")
            return None
        if (info.width or info.height) and (info.width, info.height) != (W, H):
            self._warn("camera_info_size", f"camera_info: width x height {info.width}x"
                                           f"{info.height} differs from the image's {W}x{H}; "
                                           "frame skipped")
            return None
        depth = None
        if f.depth is not None and pipe.config.use_depth:
            try:
                darr, denc = conv.image_to_numpy(f.depth)
                if denc not in conv.DEPTH_ENCODINGS:
                    raise conv.MessageError(f"encoding '{denc}' refused (16UC1 mm or 32FC1 m)")
                depth = conv.depth_to_mm(darr, denc)
                if depth.shape != (H, W):
                    raise conv.MessageError(f"size {depth.shape[1]}x{depth.shape[0]} differs "
                                            f"from the image's {W}x{H}")
                if not depth.any():
                    self._warn("depth_invalid", "depth: no valid pixel (all 0, NaN or inf); "
                                                "estimating from colour only")
                    depth = None
            except conv.MessageError as err:
                self._warn("depth", f"depth: {err}; estimating from colour only")
                depth = None
        dets, warns = conv.detections2d_from_msg(f.detections, pipe.class_map)
        for w in warns:
            self._warn("detections_class", f"detections: {w}")
        n = len(f.detections.detections)
        if n > pipe.config.max_detections:
            self._warn("detections_many", f"detections: {n} detections in one frame; only the "
                                          f"best max_detections={pipe.config.max_detections} "
                                          "are estimated")
        try:
            return FrameInput(rgb, K, depth, tuple(dets))
        except SurfEmbError as err:
            self._warn("frame", f"frame: {err}; skipped")
            return None

    def _priors(self, stamp: int) -> dict | None:
        if not self.pipeline.config.warm_start:
            return None
        max_age = int(self._p("warm_start_max_age") * 1e9)
        return {oid: pose for oid, (t, pose) in self._last_poses.items()
                if 0 <= stamp - t <= max_age}

    def _process(self, f: SyncedFrame, t_in: float, t_start: float | None = None,
                 cpu_in: float = 0.0) -> None:
        pipe = self.pipeline
        if pipe is None:
            return
        t_start = time.perf_counter() if t_start is None else t_start
        c_start = time.thread_time()
        frame = self._frame_input(f)
        self.counters["frames_received"] += 1
        if frame is None:
            self.counters["frames_skipped"] += 1
            return
        header = conv.header_msg(f.image.header)
        st = header.stamp
        t_conv, c_conv = time.perf_counter(), time.thread_time()
        res = pipe.process(frame, (self._p("seed"), st.sec, st.nanosec), self._priors(f.stamp_ns))
        t_core, c_core = time.perf_counter(), time.thread_time()
        names = self._names
        failures = {}
        best: dict[int, object] = {}  # obj_id -> its best-scoring instance
        for inst in res.instances:
            if inst.failure is not None:
                d = inst.detection
                label = f"{names.get(d.obj_id, d.obj_id)} ({d.det_id or 'no id'})"
                failures[label] = inst.failure
                self._warn("no_pose", f"detections: detection '{d.det_id}' of "
                                      f"{names.get(d.obj_id, d.obj_id)}: {inst.failure}")
            elif inst.ok:
                oid = inst.detection.obj_id
                if oid not in best or inst.estimate.score > best[oid].estimate.score:
                    best[oid] = inst
        t_det, c_det = self._publish(res, header, frame, best)
        t_end, c_end = time.perf_counter(), time.thread_time()
        latency = t_end - t_in
        self.last_overhead = {
            "handoff": t_start - t_in, "convert": t_conv - t_start, "core": t_core - t_conv,
            "outputs": t_end - t_core,
            "detections_out": (t_det if t_det is not None else t_end) - t_core,
            # CPU seconds of the node's own code (thread CPU time; rclpy's executor and the
            # middleware not included): input callbacks of this frame, conversion, outputs
            "cpu_inputs": cpu_in, "cpu_convert": c_conv - c_start, "cpu_core": c_core - c_conv,
            "cpu_detections_out": (c_det if c_det is not None else c_end) - c_core,
            "cpu_outputs": c_end - c_core}
        self.counters["frames_processed"] += 1
        self.last_result = res
        self.last_latency_s = latency
        self.latencies.append(FrameTiming(f.stamp_ns, latency, res.timings.get("total", 0.0),
                                          dict(self.last_overhead), t_in, t_det))
        self._last_failures = failures
        for oid, inst in best.items():
            self._last_poses[oid] = (f.stamp_ns, inst.pose)
        if self._p("diagnostics_period") == 0.0:
            self._publish_diagnostics()  # every frame; otherwise the timer publishes

    # ------------------------------------------------------------------ outputs
    def _publish(self, res, header, frame: FrameInput,
                 best: dict) -> tuple[float | None, float | None]:
        """Build and publish the outputs, each only while it has a subscriber (building rclpy
        messages is the node's largest per-frame cost); ``~/detections`` first. Counts
        ``published_<output>``.

        Returns:
            (``time.perf_counter()``, ``time.thread_time()``) after ``~/detections`` was
            handed to the middleware ((None, None) when it has no subscriber or the node was
            deactivated meanwhile).
        """
        pipe = self.pipeline
        pubs = self._pubs
        if "detections" not in pubs:
            return None, None  # deactivated meanwhile
        counters = self.counters
        t_det = c_det = None
        pub = pubs["detections"]
        if pub.get_subscription_count():
            # serialised directly (same numbers as frame_result_to_detection3d_array, which
            # the tests compare it with), without rclpy's per-field message objects
            pub.publish(conv.frame_result_to_detection3d_array_cdr(
                res, header, pipe.objects, self._class_of))
            t_det, c_det = time.perf_counter(), time.thread_time()
            counters["published_detections"] += 1
        pub = pubs["poses"]
        if pub.get_subscription_count():
            pub.publish(conv.frame_result_to_pose_array(res, header))
            counters["published_poses"] += 1
        for oid, inst in best.items():
            pub = self._pose_pubs.get(oid)
            if pub is not None and pub.get_subscription_count():
                pub.publish(conv.pose_stamped(inst.pose, header))
                counters["published_pose_topics"] += 1
        pub = pubs.get("markers")
        if pub is not None and pub.get_subscription_count():
            from surfemb_ros.markers import markers

            pub.publish(markers(res, header, self._names, pipe.meshes))
            counters["published_markers"] += 1
        pub = pubs.get("overlay")
        if pub is not None and pub.get_subscription_count():
            from surfemb_ros.markers import overlay

            img = overlay(frame.rgb, frame.K, res, pipe.objects, self._names)
            pub.publish(conv.numpy_to_image(img, "rgb8", header))
            counters["overlays"] += 1
        pub = pubs.get("tf")
        if pub is not None and pub.get_subscription_count():
            seen: Counter = Counter()
            tfs = []
            for inst in res.instances:
                if not inst.ok:
                    continue
                oid = inst.detection.obj_id
                child = f"{self._frame_names.get(oid, oid)}_{seen[oid]}"
                seen[oid] += 1
                tfs.append(conv.transform_stamped(inst.pose, header, child))
            if tfs:
                pub.publish(TFMessage(transforms=tfs))
                counters["published_tf"] += 1
        return t_det, c_det

    def _publish_diagnostics(self, force: bool = False) -> None:
        """Publish ``/diagnostics`` now (``force``: even without a subscriber).

        Called by a timer every ``diagnostics_period`` seconds (a fixed rate, as
        diagnostic_updater does), after every frame when the period is 0, at activation, and
        by the bag replay to flush them.
        """
        pub = self._pubs.get("diagnostics")
        if pub is None or not (force or pub.get_subscription_count()):
            return
        counters = {k: int(v) for k, v in sorted(self.counters.items())}
        counters.update({f"sync_dropped_{k}": v for k, v in self.sync.dropped.items()})
        res = self.last_result
        pipe = self.pipeline
        pub.publish(node_diagnostics(
            self.get_clock().now().to_msg(), self.get_fully_qualified_name(),
            getattr(pipe, "device", "cpu"), self._state, self.last_latency_s,
            {**(res.timings if res is not None else {}),
             **{f"node_{k}": v for k, v in self.last_overhead.items()}},
            counters, self._last_failures,
            pipe.load_errors if pipe is not None else {}))

    def _restart_diagnostics_timer(self, period: float) -> None:
        """(Re)create the timer that publishes ``/diagnostics`` every ``period`` s (none for 0)."""
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        if period > 0.0 and "diagnostics" in self._pubs:
            self._diag_timer = self.create_timer(period, self._publish_diagnostics)


def replace_depth(qos: QoSProfile, depth: int) -> QoSProfile:
    """A copy of a QoS profile with another history depth."""
    return QoSProfile(history=qos.history, depth=int(depth), reliability=qos.reliability,
                      durability=qos.durability)


#: values of the ``executor`` parameter
EXECUTORS = ("events", "single")


def make_executor(kind: str = "events", context=None, logger=None):
    """The executor the console script spins the node with.

    Args:
        kind: ``"events"``: ``rclpy.experimental.EventsExecutor`` (C++, in rclpy since Jazzy
            7.1.4; it waits and dispatches without Python code between callbacks, so it
            does not compete with the inference thread for the GIL: on the node benchmark it
            cut the inference thread's wake-up from about 0.9 ms to 0.07 ms and the core's
            own time too); ``"single"``: ``rclpy.executors.SingleThreadedExecutor``.
            Where ``EventsExecutor`` is not available (older rclpy), ``"events"`` falls back
            to ``"single"`` with a warning.
        context: the rclpy context (default: the global one).
        logger: where the fall-back warning goes (an rclpy logger).

    Raises:
        ConfigError: an unknown ``kind`` (the parameter's name and value in the message).
    """
    from rclpy.executors import SingleThreadedExecutor

    if kind not in EXECUTORS:
        raise ConfigError(f"parameter executor: {kind!r} is not one of {', '.join(EXECUTORS)}")
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            if logger is not None:
                logger.warning("executor: rclpy has no experimental EventsExecutor; "
                               "using the SingleThreadedExecutor")
        else:
            # EventsExecutor() calls faulthandler.enable() on sys.stderr, which raises where
            # stderr is no file (a notebook, captured output): give it the process's stderr
            stream = _stream_with_fileno(sys.stderr) or _stream_with_fileno(sys.__stderr__)
            if stream is not None:
                with contextlib.redirect_stderr(stream):
                    return EventsExecutor(context=context)
            if logger is not None:
                logger.warning("executor: no stderr file for the EventsExecutor's fault "
                               "handler; using the SingleThreadedExecutor")
    return SingleThreadedExecutor(context=context)


def _stream_with_fileno(stream):
    """``stream`` when it is backed by a file descriptor, else None."""
    try:
        stream.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        return None
    return stream


def spin_guarded(executor, node, should_stop: Callable[[], bool] | None = None) -> None:
    """Spin until the context shuts down, surviving ``RCLError`` from service handlers.

    rclpy 7.1.6 raises ``RCLError`` inside the lifecycle service for an illegal transition
    requested by id, which ends ``spin()`` (ros2/rclpy#1209). The node refuses such requests
    itself; this loop is the second line of defence for anything else of the kind.
    """
    from rclpy._rclpy_pybind11 import RCLError
    from rclpy.executors import ExternalShutdownException

    ctx = executor.context
    while ctx.ok() and not (should_stop and should_stop()):
        try:
            executor.spin_once(timeout_sec=0.1)
        except RCLError as err:
            node.get_logger().error(f"executor: RCLError {err} (ros2/rclpy#1209); still serving")
        except ExternalShutdownException:
            break


def main(args=None) -> int:
    """Console entry point ``surfemb_node`` (``ros2 run surfemb_ros surfemb_node``)."""
    rclpy.init(args=args)
    node = None
    executor = None
    try:
        node = SurfEmbNode()
        try:
            executor = make_executor(node.get_parameter("executor").value,
                                     logger=node.get_logger())
        except ConfigError as err:
            node.get_logger().error(str(err))
            return 2
        executor.add_node(node)
        if node.get_parameter("autostart").value:
            if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().error("autostart: configure failed; staying unconfigured")
            elif node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
                node.get_logger().error("autostart: activate failed; staying inactive")
        spin_guarded(executor, node)
    except KeyboardInterrupt:
        pass
    finally:
        if node is not None:
            node._stop_worker()
            if executor is not None:
                executor.remove_node(node)
            node.destroy_node()
        if executor is not None:
            executor.shutdown()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
