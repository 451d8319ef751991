"""The two ways a replay runs a frame: through the node over DDS, or offline (no DDS).

Both take the same settings (:class:`ReplaySettings`, from the node's parameters file) and
return, per frame, the node's output messages and the BOP rows read back from the node's
``Detection3DArray``.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from surfemb_core.errors import ConfigError, MalformedFileError
from surfemb_ros.bag import types as bag_types
from surfemb_ros.bag.frames import BagFrame, FrameSet

log = logging.getLogger(__name__)


@dataclass
class ReplaySettings:
    """The node's parameters as a replay needs them.

    Attributes:
        node_params: parameter name -> value (the params file's ``ros__parameters`` of the
            node, then the overrides).
        pipeline_params: ``surfemb_core.pipeline.PipelineParams`` the node builds from them.
        seed: the node's seed (seed key ``(seed, stamp.sec, stamp.nanosec)``).
        objects: obj_id -> ``ObjectModel`` of the objects file (for the evaluation).
        class_map: detector class id -> obj_id of the objects file.
        params_file: the file (None: defaults).
    """

    node_params: dict
    pipeline_params: object
    seed: int
    objects: dict
    class_map: dict[str, int]
    params_file: Path | None = None
    warnings: list[str] = field(default_factory=list)


def read_params_file(path: Path, node_name: str) -> dict:
    """``ros__parameters`` of ``node_name`` (or of ``/**``) in a ROS 2 parameters YAML.

    Nested mappings are flattened with dots (``estimator: {n_samples: 5}`` ->
    ``estimator.n_samples``), as ROS does.

    Raises:
        MalformedFileError: unreadable, not YAML, or no parameters for the node.
    """
    import yaml

    try:
        content = yaml.safe_load(Path(path).read_text(encoding="utf-8")) or {}
    except OSError as err:
        raise MalformedFileError(path, f"cannot read the parameters file ({err})") from None
    except yaml.YAMLError as err:
        raise MalformedFileError(path, f"not YAML ({' '.join(str(err).split())})") from None
    if not isinstance(content, dict):
        raise MalformedFileError(path, "expected `node_name: ros__parameters: {...}`")
    out: dict = {}
    found = False
    for key in ("/**", node_name, f"/{node_name}"):
        sect = content.get(key)
        if isinstance(sect, dict) and isinstance(sect.get("ros__parameters"), dict):
            found = True
            _flatten(sect["ros__parameters"], "", out)
    if not found:
        raise MalformedFileError(path, f"no `{node_name}: ros__parameters:` section "
                                 f"(sections: {sorted(map(str, content))})")
    return out


def _flatten(d: Mapping, prefix: str, out: dict) -> None:
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            _flatten(v, name + ".", out)
        else:
            out[name] = v


def load_settings(params_file: Path | None, overrides: Mapping | None = None,
                  node_name: str = "surfemb_node") -> ReplaySettings:
    """The replay's settings from the node's parameters file and overrides.

    The values go through the node's own parameter table (``surfemb_ros.params``): the
    declared defaults, then the file, then the overrides; ``PipelineConfig`` and
    ``EstimatorConfig`` come from ``params.configs_from_values`` as in the node.

    Raises:
        MalformedFileError / ConfigError: a bad file, an unknown parameter or a value the
            core refuses.
    """
    from surfemb_core.objects.model import load_objects_config
    from surfemb_core.pipeline import PipelineParams, default_objects_file
    from surfemb_ros import params as P

    given = read_params_file(params_file, node_name) if params_file is not None else {}
    given.update(dict(overrides or {}))
    specs = {s.name: s for s in P.all_specs()}
    unknown = sorted(set(given) - set(specs))
    if unknown:
        raise ConfigError(f"unknown node parameters {unknown} (see docs/node.md)")
    values = {n: s.default for n, s in specs.items()}
    values.update(given)
    pc, ec = P.configs_from_values(values)
    pp = PipelineParams(objects_file=values["objects_file"] or None,
                        checkpoint=values["checkpoint"] or None, device=values["device"],
                        n_surface_samples=int(values["n_surface_samples"]),
                        cache_dir=values["cache_dir"] or None, pipeline=pc, estimator=ec)
    objects_file = Path(pp.objects_file) if pp.objects_file else default_objects_file()
    conf = load_objects_config(objects_file)
    if not conf.objects:
        raise ConfigError(f"{objects_file}: no object loaded ({conf.errors})")
    return ReplaySettings(values, pp, int(values["seed"]), dict(conf.objects),
                          dict(conf.class_ids),
                          Path(params_file) if params_file is not None else None,
                          [f"object {k} not loaded: {v}" for k, v in conf.errors.items()])


def seed_key(seed: int, stamp_ns: int) -> tuple[int, int, int]:
    """The node's seed key of a frame: ``(seed, stamp.sec, stamp.nanosec)``."""
    return (int(seed), int(stamp_ns // 1_000_000_000), int(stamp_ns % 1_000_000_000))


def make_backend(cfg, fs: FrameSet, settings: ReplaySettings,
                 pipeline_factory: Callable | None = None):
    """The backend of ``cfg.mode``."""
    if cfg.mode == "offline":
        return OfflineBackend(cfg, fs, settings, pipeline_factory)
    from surfemb_ros.bag.dds import DdsBackend

    return DdsBackend(cfg, fs, settings, pipeline_factory)


class OfflineBackend:
    """Frames through ``FramePipeline.process`` in this process: no DDS, no node.

    Decoding and outputs are composed of the same ``surfemb_ros.conversions`` /
    ``surfemb_ros.markers`` calls as the node's ``_frame_input`` and ``_publish`` (the test
    ``test_replay_paths_agree`` checks that the two give the same poses); diagnostics are
    the node's alone.
    """

    def __init__(self, cfg, fs: FrameSet, settings: ReplaySettings,
                 pipeline_factory: Callable | None = None):
        self.cfg, self.fs, self.settings = cfg, fs, settings
        self._factory = pipeline_factory
        self.pipeline = None
        self.detections_topic = f"/{NODE_NAME_DEFAULT}/detections"
        self.warnings: list[str] = []

    def start(self) -> None:
        from surfemb_core.pipeline import load_pipeline

        if self.pipeline is None:
            factory = self._factory or load_pipeline
            self.pipeline = factory(self.settings.pipeline_params)
            self._class_of: dict[int, str] = {}
            for cid, oid in self.pipeline.class_map.items():
                self._class_of.setdefault(oid, cid)

    def stop(self) -> None:
        pass

    def frame_input(self, msgs: dict):
        """The node's conversion of one frame's messages (None when unusable, with why)."""
        from surfemb_core.errors import SurfEmbError
        from surfemb_core.pipeline import FrameInput
        from surfemb_ros import conversions as conv

        pipe, p = self.pipeline, self.settings.node_params
        try:
            arr, enc = conv.image_to_numpy(msgs["image"])
            if enc not in conv.COLOR_ENCODINGS:
                return None, [f"image encoding {enc!r} refused"]
            rgb = conv.color_to_rgb(arr, enc)
            K = conv.camera_info_to_K(msgs["camera_info"], rectified=bool(p["rectified"]))
        except SurfEmbError as err:
            return None, [str(err)]
        warns: list[str] = []
        depth = None
        if msgs.get("depth") is not None and pipe.config.use_depth:
            try:
                darr, denc = conv.image_to_numpy(msgs["depth"])
                if denc in conv.DEPTH_ENCODINGS:
                    depth = conv.depth_to_mm(darr, denc)
                    if depth.shape != rgb.shape[:2] or not depth.any():
                        depth = None
            except conv.MessageError as err:
                warns.append(f"depth: {err}")
        dets: list = []
        if msgs.get("detections") is not None:
            dets, w = conv.detections2d_from_msg(msgs["detections"], pipe.class_map)
            warns += w
        return FrameInput(rgb, K, depth, tuple(dets)), warns

    def outputs(self, res, header, frame) -> list[tuple[str, object]]:
        """The node's output messages of one frame (topic, message), as ``_publish`` makes."""
        from surfemb_ros import conversions as conv
        from surfemb_ros.markers import markers, overlay
        from surfemb_ros.node import TFMessage, topic_name

        pipe, p, ns = self.pipeline, self.settings.node_params, f"/{NODE_NAME_DEFAULT}"
        names = {oid: o.name for oid, o in pipe.objects.items()}
        out: list[tuple[str, object]] = [
            (f"{ns}/detections", conv.frame_result_to_detection3d_array(
                res, header, pipe.objects, self._class_of)),
            (f"{ns}/poses", conv.frame_result_to_pose_array(res, header))]
        best: dict[int, object] = {}
        for inst in res.instances:
            if inst.ok and (inst.detection.obj_id not in best
                            or inst.estimate.score > best[inst.detection.obj_id].estimate.score):
                best[inst.detection.obj_id] = inst
        if p["publish_pose_topics"]:
            for oid, inst in best.items():
                out.append((f"{ns}/pose/{topic_name(names[oid])}",
                            conv.pose_stamped(inst.pose, header)))
        if p["publish_markers"]:
            out.append((f"{ns}/markers", markers(res, header, names, pipe.meshes)))
        if p["publish_overlay"]:
            img = overlay(frame.rgb, frame.K, res, pipe.objects, names)
            out.append((f"{ns}/debug/overlay", conv.numpy_to_image(img, "rgb8", header)))
        if p["publish_tf"] and TFMessage is not None:
            seen: dict[int, int] = {}
            tfs = []
            for inst in res.instances:
                if inst.ok:
                    oid = inst.detection.obj_id
                    tfs.append(conv.transform_stamped(
                        inst.pose, header, f"{topic_name(names.get(oid, str(oid)))}_"
                                           f"{seen.get(oid, 0)}"))
                    seen[oid] = seen.get(oid, 0) + 1
            if tfs:
                out.append(("/tf", TFMessage(transforms=tfs)))
        return out

    def run(self, frames: list[BagFrame]) -> Iterator[tuple[BagFrame, object]]:
        from surfemb_ros.bag.replay import FrameOutputs, rows_from_detections

        for f in frames:
            msgs = {role: bag_types.deserialize(m.data, m.msgtype) for role, m in f.messages()
                    if role != "ground_truth"}
            frame, warns = self.frame_input(msgs)
            self.warnings += [f"frame {f.key}: {w}" for w in warns]
            if frame is None:
                yield f, FrameOutputs([], [], 0.0)
                continue
            header = msgs["image"].header
            result = self.pipeline.process(frame, seed_key(self.settings.seed, f.stamp_ns))
            out = self.outputs(result, header, frame)
            rows, w2 = rows_from_detections(f, out[0][1], self.settings.class_map,
                                            result.timings["total"])
            self.warnings += w2
            yield f, FrameOutputs(out, rows, result.timings["total"])


NODE_NAME_DEFAULT = "surfemb_node"
