"""The replay's DDS backend: player -> the real node -> recorder, in one process, on loopback.

Three nodes in one ``rclpy.Context`` (domain ``ROS_DOMAIN_ID``, discovery
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, both set by the caller):

* ``surfemb_bag_player`` publishes the recorded CDR bytes of each frame on the bag's topics
  (``Publisher.publish(bytes)``: nothing is decoded or re-encoded);
* the node (:class:`surfemb_ros.node.SurfEmbNode`, its inputs remapped to the bag's topics,
  parameters from the params file, configured and activated through its lifecycle);
* ``surfemb_bag_recorder`` subscribes to every topic the node publishes (with the node's QoS)
  and files each message under its header stamp.

One executor spins the three in a background thread: the kind of the node's ``executor``
parameter (rclpy's EventsExecutor by default, as the console script), so the replay measures
the node as it runs. In ``dds`` mode the frame's
depth, camera info and detections are published first and the image last, each after the
node has counted the previous one, so the node's synchroniser always sees the whole frame;
then the player waits for the node's ``~/detections`` with the frame's stamp (or for the node
to count the frame as skipped), and for the node's other outputs of the frame to settle.
In ``realtime`` mode a thread publishes the frames at the recorded rate and the main thread
collects answers in order; a frame whose answer never comes (the node took a newer one) is
reported as dropped.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator

from surfemb_ros.bag import types as bag_types
from surfemb_ros.bag.frames import BagFrame, FrameSet
from surfemb_ros.bag.io import BagError, RawMessage

log = logging.getLogger(__name__)

NODE_NAME = "surfemb_node"
_SKIP_TOPICS = ("/rosout", "/parameter_events")
#: after the node's detections of a frame: wait until no other output came for this long
_SETTLE_S = 0.02


def _stamp_of(msg) -> int | None:
    """Header stamp (ns) of an output message, or None (diagnostics: the node's clock)."""
    h = getattr(msg, "header", None)
    if h is None:
        for attr in ("markers", "transforms"):
            items = getattr(msg, attr, None)
            if items:
                h = items[-1].header
                break
    if h is None or type(msg).__name__ == "DiagnosticArray":
        return None
    return int(h.stamp.sec) * 1_000_000_000 + int(h.stamp.nanosec)


class DdsBackend:
    """See the module docstring. ``start`` builds the graph, ``run`` yields answers."""

    def __init__(self, cfg, fs: FrameSet, settings, pipeline_factory: Callable | None = None):
        self.cfg, self.fs, self.settings = cfg, fs, settings
        self._factory = pipeline_factory
        self.detections_topic = f"/{NODE_NAME}/detections"
        self.warnings: list[str] = []
        self._ctx = None
        self._executor = None
        self._thread = None
        self._stopping = threading.Event()
        self._nodes: list = []
        self._cv = threading.Condition()
        self._by_stamp: dict[int, list[tuple[str, object, float]]] = defaultdict(list)
        self._unstamped: list[tuple[str, object, float]] = []
        self._last_arrival = 0.0
        self.node = None

    # ------------------------------------------------------------------ graph
    def start(self) -> None:
        import rclpy
        from rclpy.lifecycle import TransitionCallbackReturn
        from rclpy.parameter import Parameter
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        from surfemb_ros.node import SurfEmbNode, make_executor

        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        domain = int(os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 10)))
        from rclpy.signals import SignalHandlerOptions

        self._ctx = rclpy.Context()
        # no rclpy signal handlers: Ctrl-C must reach the replay as KeyboardInterrupt in the main
        # thread (it closes the output bag and re-raises); rclpy's own handler would shut the
        # context down under the running replay instead, and the replay could end "normally"
        rclpy.init(context=self._ctx, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        topics = self.fs.topics
        cli = ["--ros-args"]
        for role in ("image", "camera_info", "depth", "detections"):
            t = getattr(topics, role)
            if t:
                cli += ["-r", f"{role}:={t}"]
        if self.settings.params_file is not None:
            cli += ["--params-file", str(self.settings.params_file)]
        overrides = [Parameter(k, value=v) for k, v in self.cfg.params.items()]
        node = SurfEmbNode(NODE_NAME, pipeline_factory=self._factory, context=self._ctx,
                           cli_args=cli, parameter_overrides=overrides)
        self.node = node
        self._nodes.append(node)
        if node.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            raise BagError("the node failed to configure (see its log above)")
        if node.trigger_activate() != TransitionCallbackReturn.SUCCESS:
            raise BagError("the node failed to activate (see its log above)")
        player = rclpy.create_node("surfemb_bag_player", context=self._ctx)
        recorder = rclpy.create_node("surfemb_bag_recorder", context=self._ctx)
        self._nodes += [player, recorder]
        pub_qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        self._pubs = {}
        for role, topic in topics.roles().items():
            if role == "ground_truth":
                continue
            cls = bag_types.message_class(self.fs.frames[0].image.msgtype if role in
                                          ("image", "depth") else _ROLE_CLASS[role])
            self._pubs[topic] = player.create_publisher(cls, topic, pub_qos)
        self._subs = []
        for pub in list(node.publishers):
            name = pub.topic_name
            if name in _SKIP_TOPICS or name.endswith("/transition_event"):
                continue
            q = pub.qos_profile
            qos = QoSProfile(depth=1000, reliability=q.reliability, durability=q.durability)
            cls = pub.msg_type

            def cb(msg, topic=name):
                self._on_output(topic, msg)

            self._subs.append(recorder.create_subscription(cls, name, cb, qos))
        self._executor = make_executor(node.get_parameter("executor").value, self._ctx,
                                       node.get_logger())
        for n in self._nodes:
            self._executor.add_node(n)
        self._thread = threading.Thread(target=self._spin, name="replay_spin", daemon=True)
        self._thread.start()
        self._wait_matched()

    def _spin(self) -> None:
        from surfemb_ros.node import spin_guarded

        spin_guarded(self._executor, self.node, self._stopping.is_set)

    def _wait_matched(self, timeout: float = 20.0) -> None:
        """Until every player publisher and the node's outputs are matched (discovery)."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if all(p.get_subscription_count() > 0 for p in self._pubs.values()) and all(
                    s.get_publisher_count() > 0 for s in self._subs):
                return
            time.sleep(0.01)
        missing = [t for t, p in self._pubs.items() if p.get_subscription_count() == 0]
        raise BagError(f"DDS discovery on loopback did not match the node's inputs {missing} "
                       f"within {timeout:.0f} s (ROS_DOMAIN_ID={os.environ['ROS_DOMAIN_ID']})")

    def stop(self) -> None:
        import rclpy

        if self._ctx is None:
            return
        try:
            if self.node is not None:
                self.node._stop_worker()
            # end the spin loop before the executor and nodes go away: destroying a node
            # while spin_once waits on its entities raised in the spin thread ("Couldn't find
            # sub-entities entry for removed Waitable")
            self._stopping.set()
            if self._thread is not None:
                self._thread.join(timeout=5.0)
            if self._executor is not None:
                self._executor.shutdown(timeout_sec=2.0)
            for n in self._nodes:
                n.destroy_node()
        finally:
            rclpy.try_shutdown(context=self._ctx)
            if self._thread is not None:
                self._thread.join(timeout=5.0)
            self._ctx = None

    def _on_output(self, topic: str, msg) -> None:
        now = time.perf_counter()
        s = _stamp_of(msg)
        with self._cv:
            if s is None:
                self._unstamped.append((topic, msg, now))
            else:
                self._by_stamp[s].append((topic, msg, now))
            self._last_arrival = now
            self._cv.notify_all()

    # ------------------------------------------------------------------ frames
    def _publish_frame(self, f: BagFrame, wait_receipt: bool) -> None:
        order = [("depth", f.depth), ("camera_info", f.camera_info),
                 ("detections", f.detections), ("image", f.image)]
        for role, m in order:
            if m is None:
                continue
            key = f"received_{role}"
            before = self.node.counters[key]
            self._pubs[m.topic].publish(m.data)
            if wait_receipt:
                t0 = time.monotonic()
                while self.node.counters[key] <= before:
                    if time.monotonic() - t0 > self.cfg.frame_timeout_s:
                        raise BagError(f"the node did not receive {m.topic} of frame {f.key} "
                                       f"within {self.cfg.frame_timeout_s:.0f} s")
                    time.sleep(0.0005)

    def _answer(self, f: BagFrame) -> list[tuple[str, object, float]] | None:
        with self._cv:
            items = self._by_stamp.get(f.stamp_ns)
            if items and any(t == self.detections_topic for t, _, _ in items):
                return items
        return None

    def _collect(self, f: BagFrame, t_pub: float):
        from surfemb_ros.bag.replay import FrameOutputs, rows_from_detections

        with self._cv:
            items = self._by_stamp.pop(f.stamp_ns, [])
            # unstamped outputs (diagnostics, on the node's clock) since the last frame,
            # including those of the node's activation before the first frame
            extra, self._unstamped = self._unstamped, []
        det = next((m for t, m, _ in items if t == self.detections_topic), None)
        t_det = next((a for t, _, a in items if t == self.detections_topic), time.perf_counter())
        seconds = t_det - t_pub
        rows, warns = ([], []) if det is None else rows_from_detections(
            f, det, self.settings.class_map, seconds)
        self.warnings += warns
        seen: set[str] = set()
        msgs = []
        for t, m, _ in items + extra:
            if t in seen and t != "/diagnostics":
                continue  # one answer per topic and frame
            seen.add(t)
            msgs.append((t, m))
        return FrameOutputs(msgs, rows, seconds)

    def run(self, frames: list[BagFrame]) -> Iterator[tuple[BagFrame, object]]:
        if self.cfg.mode == "realtime":
            yield from self._run_realtime(frames)
            return
        node = self.node
        for f in frames:
            skipped0 = node.counters["frames_skipped"]
            processed0 = node.counters["frames_processed"]
            t_pub = time.perf_counter()
            self._publish_frame(f, wait_receipt=True)
            deadline = time.monotonic() + self.cfg.frame_timeout_s
            # the node counts a frame as processed after publishing all its outputs
            while self._answer(f) is None or node.counters["frames_processed"] <= processed0:
                if node.counters["frames_skipped"] > skipped0:
                    # the node took the frame but found it unusable: no outputs
                    self.warnings.append(f"frame {f.key}: the node skipped it (see its "
                                         "warnings); no poses")
                    break
                if not node.idle():  # still estimating: a slow frame, not a lost one
                    deadline = time.monotonic() + self.cfg.frame_timeout_s
                elif time.monotonic() > deadline:
                    raise BagError(f"the node did not answer frame {f.key} (stamp "
                                   f"{f.stamp_ns} ns): idle for {self.cfg.frame_timeout_s:.0f}"
                                   " s after it")
                with self._cv:
                    self._cv.wait(timeout=0.01)
            self._wait_complete(f)
            self._flush_diagnostics()
            yield f, self._collect(f, t_pub)

    def expected_topics(self, det_msg) -> set[str]:
        """The topics the node publishes for a frame whose ``~/detections`` is ``det_msg``
        (its ``_publish``: detections, poses, one ``~/pose/<name>`` per object with a pose,
        markers, overlay, and ``/tf`` when an instance has a pose)."""
        from surfemb_ros.node import TFMessage, topic_name

        p, ns = self.settings.node_params, f"/{NODE_NAME}"
        objs = {self.settings.class_map.get(d.results[0].hypothesis.class_id)
                for d in det_msg.detections if d.results}
        want = {f"{ns}/detections", f"{ns}/poses"}
        if p["publish_pose_topics"]:
            names = {oid: o.name for oid, o in self.settings.objects.items()}
            want |= {f"{ns}/pose/{topic_name(names[o])}" for o in objs if o in names}
        if p["publish_markers"]:
            want.add(f"{ns}/markers")
        if p["publish_overlay"]:
            want.add(f"{ns}/debug/overlay")
        if p["publish_tf"] and TFMessage is not None and det_msg.detections:
            want.add("/tf")
        subscribed = {s.topic_name for s in self._subs}
        return want & subscribed

    def _wait_complete(self, f: BagFrame, timeout: float = 30.0) -> None:
        """Until every output the node published for the frame has arrived (DDS delivery is
        asynchronous; a reliable sample that needs a resend arrives a heartbeat later)."""
        items = self._answer(f)
        if items is None:
            self._settle()
            return
        det = next(m for t, m, _ in items if t == self.detections_topic)
        want = self.expected_topics(det)
        t0 = time.monotonic()
        while True:
            with self._cv:
                have = {t for t, _, _ in self._by_stamp.get(f.stamp_ns, [])}
                if want <= have:
                    return
                if time.monotonic() - t0 > timeout:
                    self.warnings.append(f"frame {f.key}: outputs {sorted(want - have)} did "
                                         f"not arrive within {timeout:.0f} s")
                    return
                self._cv.wait(timeout=0.01)

    def _flush_diagnostics(self, timeout: float = 2.0) -> None:
        """Have the node publish its diagnostics now and wait for them to arrive, so that each
        answered frame carries them into the output bag (the node itself publishes them at
        most every ``diagnostics_period``, which a fast replay can finish within)."""
        def count() -> int:
            return sum(1 for t, _, _ in self._unstamped if t == "/diagnostics")

        with self._cv:
            n0 = count()
        self.node._publish_diagnostics(force=True)
        t0 = time.monotonic()
        with self._cv:
            while count() <= n0 and time.monotonic() - t0 < timeout:
                self._cv.wait(timeout=0.01)

    def _settle(self) -> None:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 1.0:
            with self._cv:
                quiet = time.perf_counter() - self._last_arrival
            if quiet >= _SETTLE_S:
                return
            time.sleep(_SETTLE_S / 5)

    def _run_realtime(self, frames: list[BagFrame]) -> Iterator[tuple[BagFrame, object]]:
        if not frames:
            return
        base = frames[0].image.log_time_ns
        t_start = time.perf_counter()
        t_pub: dict[int, float] = {}
        stop = threading.Event()
        errors: list[BaseException] = []

        def play():
            try:
                for f in frames:
                    due = t_start + (f.image.log_time_ns - base) * 1e-9 / self.cfg.rate_scale
                    while not stop.is_set() and time.perf_counter() < due:
                        time.sleep(min(0.002, max(0.0, due - time.perf_counter())))
                    if stop.is_set():
                        return
                    t_pub[f.stamp_ns] = time.perf_counter()
                    self._publish_frame(f, wait_receipt=False)
            except BaseException as err:  # reported by the main thread
                errors.append(err)

        player = threading.Thread(target=play, name="replay_player", daemon=True)
        player.start()
        try:
            for i, f in enumerate(frames):
                deadline = None
                while True:
                    if self._answer(f) is not None:
                        self._settle()
                        yield f, self._collect(f, t_pub.get(f.stamp_ns, t_start))
                        break
                    later = any(self._answer(g) is not None for g in frames[i + 1:])
                    if later:  # the node answered a newer frame: this one was dropped
                        yield f, None
                        break
                    if not player.is_alive():
                        if errors:
                            raise errors[0]
                        if deadline is None:
                            deadline = time.monotonic() + self.cfg.frame_timeout_s
                        if self.node.idle() and time.monotonic() > deadline - \
                                self.cfg.frame_timeout_s + 2.0:
                            yield f, None  # the node is idle and never answered it
                            break
                        if time.monotonic() > deadline:
                            yield f, None
                            break
                    with self._cv:
                        self._cv.wait(timeout=0.01)
        finally:
            stop.set()
            player.join(timeout=5.0)


_ROLE_CLASS = {"camera_info": "sensor_msgs/msg/CameraInfo",
               "detections": "vision_msgs/msg/Detection2DArray"}
# RawMessage is re-exported for type checkers of FrameOutputs users
__all__ = ["DdsBackend", "RawMessage"]
