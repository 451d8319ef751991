"""``surfemb bag replay``: a bag through the pose node (or its per-frame path), with results.

Three ways to run a bag (``ReplayConfig.mode``):

* ``"dds"`` (default): an in-process rclpy graph on loopback: a publisher node plays each
  frame's recorded messages (CDR bytes as recorded, ``Publisher.publish(bytes)``) on the
  node's input topics, **the real node** (``surfemb_ros.node``, configured by the params file)
  estimates, and a subscriber node takes its outputs. The next frame is published only when
  the node's ``~/detections`` for this frame (matched by header stamp) has arrived, so no
  frame is dropped.
* ``"realtime"``: the same graph, frames published at the recorded rate (log times) without
  waiting; the node keeps only the newest frame when it is busy, so frames may be dropped:
  they are counted (``dropped``) and get no results (the evaluation counts them as misses).
* ``"offline"``: no DDS, no node: each frame is decoded with ``surfemb_ros.conversions`` and
  run through ``surfemb_core.pipeline.FramePipeline.process`` with the seed key the node uses
  (``(seed, stamp.sec, stamp.nanosec)``), and the outputs are built with the node's own
  output functions; the fastest way, and the reference the DDS path must equal.

Outputs in ``out``:

* ``results.csv``: BOP19 results (``surfemb_core.eval.results_log.ResultsLog``: one durable
  write per frame). Poses are read back from the ``Detection3DArray`` the node published
  (metres -> mm), in both modes, so the two modes give the same rows. ``time`` is the
  frame's wall time (DDS: from publishing to the answer; offline: the pipeline's total).
* ``bag/``: a rosbag2 bag (MCAP) with the frame's input messages and the node's outputs,
  every message of a frame logged at the colour image's log time.
* ``eval.json`` and the printed table when the bag has ground truth
  (``surfemb_core.eval.evaluate``: AR_VSD (with depth), AR_MSSD, AR_MSPD, AR, ADD(-S)).

Interruption and resume: Ctrl-C (SIGINT, and SIGTERM) stops after the current frame's wait,
closes the output bag properly (a complete, readable bag) and leaves ``results.csv``
consistent. After SIGKILL the bag folder lacks ``metadata.yaml`` and its MCAP file ends
early; :func:`surfemb_ros.bag.io.open_bag` with ``recover=True`` reads every complete chunk.
Running the same command again resumes: the frames whose results are in ``results.csv`` and
whose outputs are in the old bag are copied into a fresh output bag; the others are run again
(the seeds depend on the stamps only, so the final results equal an uninterrupted run's).
``fresh=True`` starts over.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

from surfemb_core.errors import ConfigError
from surfemb_ros.bag.frames import BagFrame, FrameSet, read_frames
from surfemb_ros.bag.io import BagError, BagWriter, RawMessage, open_bag
from surfemb_ros.bag.topics import TopicMap

log = logging.getLogger(__name__)

MODES = ("dds", "realtime", "offline")
#: the node's name in the replay graph (its outputs are under /<name>/...)
NODE_NAME = "surfemb_node"


@dataclass(frozen=True)
class ReplayConfig:
    """Settings of :func:`replay_bag`.

    Attributes:
        bag: input bag (rosbag2 folder or ``.mcap`` file).
        out: output folder (``results.csv``, ``eval.json``, ``bag/``).
        mode: ``"dds"``, ``"realtime"`` or ``"offline"`` (module docstring).
        params_file: the node's ROS parameters YAML (``surfemb_node: ros__parameters: ...``);
            None: the node's defaults (the embedded demo objects and checkpoint).
        params: extra parameter overrides (name -> value), applied after the file.
        topics: the bag's topic mapping.
        fresh: start over instead of resuming.
        frame_timeout_s: DDS: how long the node may sit idle without answering a frame (a
            node still estimating is waited for however long it takes).
        rate_scale: realtime: playback speed (1 = the recorded rate).
        evaluate: write ``eval.json`` when the bag has ground truth.
    """

    bag: Path
    out: Path
    mode: str = "dds"
    params_file: Path | None = None
    params: dict = field(default_factory=dict)
    topics: TopicMap = field(default_factory=TopicMap)
    fresh: bool = False
    frame_timeout_s: float = 300.0
    rate_scale: float = 1.0
    evaluate: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "bag", Path(self.bag))
        object.__setattr__(self, "out", Path(self.out))
        if self.mode not in MODES:
            raise ConfigError(f"mode must be one of {MODES}, got {self.mode!r}")
        if not self.frame_timeout_s > 0:
            raise ConfigError(f"frame_timeout_s must be > 0, got {self.frame_timeout_s}")
        if not self.rate_scale > 0:
            raise ConfigError(f"rate_scale must be > 0, got {self.rate_scale}")


@dataclass
class ReplaySummary:
    """What :func:`replay_bag` did.

    Attributes:
        out: output folder; files: name -> path.
        mode: the mode.
        frames: frames in the bag; processed: run now; resumed: taken from an earlier run;
            dropped: realtime frames the node did not answer.
        poses: poses in results.csv.
        wall_s: wall time of the processing loop; fps: processed / wall_s.
        eval: ``EvalReport.to_dict()`` without curves (None without ground truth).
        table: the printed metrics table (None without ground truth).
        warnings: problems that did not stop the replay.
    """

    out: Path
    mode: str
    frames: int
    processed: int = 0
    resumed: int = 0
    dropped: int = 0
    poses: int = 0
    wall_s: float = 0.0
    eval: dict | None = None
    table: str | None = None
    files: dict[str, Path] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    report: object | None = None

    @property
    def fps(self) -> float:
        return self.processed / self.wall_s if self.wall_s > 0 else 0.0

    def to_dict(self) -> dict:
        return {"out": str(self.out), "mode": self.mode, "frames": self.frames,
                "processed": self.processed, "resumed": self.resumed, "dropped": self.dropped,
                "poses": self.poses, "wall_s": round(self.wall_s, 3),
                "frames_per_s": round(self.fps, 3), "eval": self.eval,
                "files": {k: str(v) for k, v in self.files.items()},
                "warnings": self.warnings[:50]}


# --------------------------------------------------------------------------- outputs
@dataclass
class FrameOutputs:
    """The node's answer to one frame: output messages and the BOP rows."""

    messages: list[tuple[str, object]]        # (topic, rclpy message or RawMessage)
    rows: list                                  # PoseResult
    seconds: float


def rows_from_detections(frame: BagFrame, msg, class_map: dict[str, int],
                         seconds: float) -> tuple[list, list[str]]:
    """BOP rows of a frame from the node's ``Detection3DArray`` (poses in mm)."""
    from surfemb_core.bop.results import PoseResult
    from surfemb_ros.conversions import detection3d_array_to_instances

    inst, warns = detection3d_array_to_instances(msg, class_map)
    rows = [PoseResult(frame.scene_id, frame.im_id, o, s, p, float(seconds))
            for o, p, s, _ in inst]
    return rows, warns


# --------------------------------------------------------------------------- resume
def _rewrite_done(done_path: Path, keep: set[tuple[int, int]]) -> None:
    """Keep only the ``keep`` images in a ResultsLog's ``.done`` file (atomically)."""
    if not done_path.exists():
        return
    lines = []
    for ln in done_path.read_text(encoding="utf-8").split("\n"):
        f = ln.split()
        if len(f) == 2 and f[0].lstrip("-").isdigit() and f[1].lstrip("-").isdigit():
            if (int(f[0]), int(f[1])) in keep:
                lines.append(ln)
    tmp = done_path.with_name(f".{done_path.name}.{os.getpid()}.tmp")
    tmp.write_text("".join(x + "\n" for x in lines), encoding="utf-8")
    os.replace(tmp, done_path)


def _prepare_output(cfg: ReplayConfig, fs: FrameSet, detections_topic: str):
    """Set up ``results.csv`` and the output bag, resuming what an earlier run left.

    Returns:
        (ResultsLog, BagWriter, resumed frame keys, warnings).
    """
    from surfemb_core.eval.results_log import ResultsLog

    out = cfg.out
    out.mkdir(parents=True, exist_ok=True)
    csv = out / "results.csv"
    done_path = csv.with_name(csv.name + ".done")
    bag_dir, old = out / "bag", out / ".bag.old"
    warnings: list[str] = []
    if cfg.fresh:
        for p in (csv, done_path):
            if p.exists():
                p.unlink()
        for d in (bag_dir, old):
            shutil.rmtree(d, ignore_errors=True)
    if old.exists():  # a resume was itself cut off while copying: the old bag is the source
        shutil.rmtree(bag_dir, ignore_errors=True)
    elif bag_dir.exists():
        os.replace(bag_dir, old)
    by_log = {f.image.log_time_ns: f for f in fs.frames}
    old_msgs: list[RawMessage] = []
    old_topics = {}
    with_outputs: set[tuple[int, int]] = set()
    if old.exists():
        try:
            reader = open_bag(old, recover=True)
            old_msgs = list(reader.messages())
            old_topics = reader.topics
            if reader.note:
                warnings.append(f"output bag of the earlier run: {reader.note}")
        except BagError as err:
            warnings.append(f"output bag of the earlier run unreadable ({err}); its frames "
                            "are run again")
        for m in old_msgs:
            f = by_log.get(m.log_time_ns)
            if f is not None and m.topic == detections_topic:
                with_outputs.add(f.key)
    if csv.exists():
        _rewrite_done(done_path, with_outputs)
    rlog = ResultsLog(csv, resume=True)
    keys = {f.key for f in fs.frames}
    resumed = rlog.done & keys
    writer = BagWriter(bag_dir, custom_data={"surfemb.replay_of": str(cfg.bag.resolve()),
                                             "surfemb.replay_mode": cfg.mode})
    try:
        for m in old_msgs:
            f = by_log.get(m.log_time_ns)
            if f is None or f.key not in resumed:
                continue
            if not writer.has_topic(m.topic):
                info = old_topics[m.topic]
                writer.add_topic(m.topic, m.msgtype, schema=info.schema
                                 if info.schema[0] else None)
            writer.write(m.topic, m.data, m.log_time_ns)
        writer.flush()
    except BaseException:
        writer.close()
        raise
    shutil.rmtree(old, ignore_errors=True)
    for k in sorted(rlog.done - keys):
        warnings.append(f"results.csv holds image {k}, which is not in this bag")
    return rlog, writer, resumed, warnings


def _write_frame(writer: BagWriter, fs: FrameSet, frame: BagFrame, outputs: FrameOutputs,
                 in_topics: dict) -> None:
    t = frame.image.log_time_ns
    for role, m in frame.messages():
        if not writer.has_topic(m.topic):
            writer.add_topic(m.topic, m.msgtype, qos=in_topics.get(role, "reliable"))
        writer.write(m.topic, m.data, t)
    for topic, msg in outputs.messages:
        if isinstance(msg, RawMessage):
            if not writer.has_topic(topic):
                writer.add_topic(topic, msg.msgtype)
            writer.write(topic, msg.data, t)
        else:
            writer.write(topic, msg, t)


@contextmanager
def _sigterm_as_interrupt():
    """SIGTERM raises KeyboardInterrupt in the main thread (so it closes the bag like SIGINT)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise KeyboardInterrupt

    prev = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, prev)


# --------------------------------------------------------------------------- main entry
def replay_bag(cfg: ReplayConfig, pipeline_factory: Callable | None = None,
               progress: bool = False, echo: Callable[[str], None] | None = None
               ) -> ReplaySummary:
    """Replay a bag (see the module docstring).

    Args:
        cfg: settings.
        pipeline_factory: test seam: ``PipelineParams -> FramePipeline`` used instead of
            ``load_pipeline`` (by the node in DDS mode, directly offline), e.g. an oracle.
        progress: tqdm progress bar (frames/s).
        echo: called with each line of the report (e.g. ``print``).

    Returns:
        ReplaySummary.

    Raises:
        BagError: the bag cannot be read or lacks what a replay needs (one line).
        KeyboardInterrupt: Ctrl-C / SIGTERM, after the output bag was closed.
    """
    from surfemb_ros.bag import backends

    say = echo or (lambda s: log.info("%s", s))
    bag = open_bag(cfg.bag)
    fs = read_frames(bag, cfg.topics)
    if not fs.frames:
        raise BagError(f"bag {cfg.bag}: no colour images on {cfg.topics.image}")
    settings = backends.load_settings(cfg.params_file, cfg.params)
    backend = backends.make_backend(cfg, fs, settings, pipeline_factory)
    summary = ReplaySummary(cfg.out, cfg.mode, len(fs.frames), warnings=list(fs.warnings))
    rlog = writer = None
    try:
        rlog, writer, resumed, warns = _prepare_output(cfg, fs, backend.detections_topic)
        summary.warnings += warns
        summary.resumed = len(resumed)
        todo = [f for f in fs.frames if f.key not in resumed]
        if resumed:
            say(f"resuming: {len(resumed)} of {len(fs.frames)} frames done in an earlier run")
        qos_kinds = {"image": "sensor", "camera_info": "sensor", "depth": "sensor"}
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo), desc=f"replay ({cfg.mode})", unit="frame")
        with _sigterm_as_interrupt():
            backend.start()  # loading the pipeline / starting the graph: not in frames/s
            t0 = time.perf_counter()
            for frame, outputs in backend.run(todo):
                if outputs is None:  # realtime: dropped by the node
                    summary.dropped += 1
                    rlog.append_image(frame.scene_id, frame.im_id, [])
                else:
                    _write_frame(writer, fs, frame, outputs, qos_kinds)
                    writer.flush()  # the frame is on disk before results.csv says so
                    rlog.append_image(frame.scene_id, frame.im_id, outputs.rows)
                summary.processed += 1
                summary.wall_s = time.perf_counter() - t0
                if bar is not None:
                    bar.update(1)
        if bar is not None:
            bar.close()
        summary.warnings += backend.warnings
    finally:
        backend.stop()
        if writer is not None:
            writer.close()
    summary.files["results"] = cfg.out / "results.csv"
    summary.files["bag"] = cfg.out / "bag"
    from surfemb_core.bop.results import read_results_csv

    rows = [r for r in read_results_csv(cfg.out / "results.csv")
            if (r.scene_id, r.im_id) in {f.key for f in fs.frames}]
    summary.poses = len(rows)
    say(f"replay ({cfg.mode}): {summary.processed} frames run, {summary.resumed} resumed, "
        f"{summary.dropped} dropped, {summary.poses} poses, "
        f"{summary.fps:.2f} frames/s")
    if cfg.evaluate and fs.has_ground_truth:
        ev, table, summary.report = evaluate_replay(fs, rows, settings, cfg.bag)
        summary.eval, summary.table = {k: v for k, v in ev.items() if k != "curves"}, table
        (cfg.out / "eval.json").write_text(json.dumps(ev, indent=2) + "\n")
        summary.files["eval"] = cfg.out / "eval.json"
        say(table)
    (cfg.out / "replay.json").write_text(json.dumps(summary.to_dict(), indent=2) + "\n")
    summary.files["summary"] = cfg.out / "replay.json"
    return summary


def evaluate_replay(fs: FrameSet, rows: list, settings, bag_path) -> tuple[dict, str, object]:
    """The core's BOP19 evaluation of the replay's rows against the bag's ground truth.

    Returns:
        (``EvalReport.to_dict()`` plus counts, the printed table, the ``EvalReport``).
    """
    from surfemb_core.eval.evaluate import EvalConfig, evaluate_results, targets_from_gt
    from surfemb_ros.bag.evaluation import BagGroundTruth

    objects = settings.objects
    gt = BagGroundTruth(str(bag_path), settings.class_map)
    for f in fs.frames:
        gt.add_frame(f)
    targets = [t for t in targets_from_gt(gt) if t.obj_id in objects]
    renderer = None
    if fs.has_depth:
        from surfemb_core.render.renderer import get_renderer

        renderer = get_renderer()
    metrics = ("vsd", "mssd", "mspd", "add_s") if fs.has_depth else ("mssd", "mspd", "add_s")
    report = evaluate_results(gt, objects, rows, targets, EvalConfig(metrics=metrics),
                              renderer)
    ev = report.to_dict()
    ev.update({"bag": str(bag_path), "frames": len(fs.frames), "depth": fs.has_depth,
               "ground_truth_warnings": gt.warnings[:20]})
    return ev, report.table(), report
