"""The node's parameters: one table, generated in part from the core's config dataclasses.

Three groups:

* ``estimator.<field>``: every field of :class:`surfemb_core.pose.EstimatorConfig`, generated
  from the dataclass (default = the core's default, description = the field's docstring
  entry), so a new estimator setting is declared automatically and cannot be forgotten;
* ``pipeline`` fields at the top level (``crop_res``, ``score_threshold``, ``top_k``, ...):
  every field of :class:`surfemb_core.pipeline.PipelineConfig`, generated the same way;
* the node's own settings (:data:`NODE_PARAMS`): objects file, checkpoint, device, QoS, sync,
  seed, outputs.

Ranges are declared with ``FloatingPointRange`` / ``IntegerRange`` (ROS refuses an
out-of-range ``set_parameters`` with a message naming the range); settings whose change needs
a reconfigure (files, device, QoS, which outputs exist) are ``read_only``. A value that is in
range but still invalid for the core (an even ``estimator.mask_max_pool``) is refused by the
node's parameter callback with the core's ``ConfigError`` message.

``docs/node.md``'s parameter table is generated from :func:`all_specs` (``python -m
surfemb_ros.params --markdown``), and a test checks that the document is up to date.
"""

from __future__ import annotations

import math
import re
import sys
from dataclasses import MISSING, dataclass, fields
from typing import Any

from surfemb_core.pipeline import PipelineConfig
from surfemb_core.pose.config import EstimatorConfig

INT32_MAX = 2**31 - 1

#: (min, max[, step]) of the numeric EstimatorConfig fields; a field missing here gets a wide
#: default range (ints 0..2**31-1, floats unbounded) and the core's own validation.
ESTIMATOR_RANGES: dict[str, tuple] = {
    "gamma": (1e-3, 100.0),
    "n_samples": (1, 10_000_000),
    "max_scored": (1, 1_000_000),
    "sampling_chunk": (0, 10_000_000),
    "stop_support": (0, 1_000_000),
    "downsample": (1, 32),
    "mask_max_pool": (1, 31),
    "min_span": (0.0, 0.999),
    "min_mask_prob": (0.0, 0.999),
    "score_points_per_pixel": (1e-3, 1000.0),
    "min_score_points": (1, 10_000_000),
    "hypothesis_batch": (1, 100_000),
    "background_norm_keys": (1, 10_000_000),
    "refine_max_iter": (0, 10_000),
    "refine_norm_keys": (1, 10_000_000),
    "refine_norm_stride": (1, 64),
    "refine_max_points": (1, 10_000_000),
    "refine_gtol": (1e-12, 1.0),
    "refine_xtol_px": (0.0, 10.0),
    "refine_min_cos": (0.0, 0.999),
    "refine_silhouette": (0.0, 100.0),
    "refine_outline": (0.0, 100.0),
    "refine_outline_explore": (0.0, 100.0),
    "depth_keep": (1e-3, 1.0),
    "depth_iterations": (1, 100),
    "chunk_pixels": (1, 1_000_000),
    "chunk_keys": (1, 10_000_000),
    "num_threads": (0, 1024),
}

PIPELINE_RANGES: dict[str, tuple] = {
    "crop_res": (32, 1024, 32),
    "crop_scale": (0.1, 10.0),
    "score_threshold": (-1e6, 1e6),
    "max_instances_per_class": (1, 1000),
    "max_detections": (1, 1000),
    "max_batch": (1, 256),
    "top_k": (0, 100),
}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter.

    Attributes:
        name: parameter name (``estimator.`` prefix for estimator fields).
        default: default value (bool, int, float, str or list of floats).
        description: what it does (units included).
        range: (min, max) or (min, max, step), inclusive; None for no range.
        read_only: a change needs a reconfigure (cleanup + configure).
        group: ``node``, ``pipeline`` or ``estimator``.
    """

    name: str
    default: Any
    description: str
    range: tuple | None = None
    read_only: bool = False
    group: str = "node"

    @property
    def field(self) -> str:
        """The config dataclass field it mirrors (the name without the group prefix)."""
        return self.name.split(".", 1)[1] if self.group == "estimator" else self.name


NODE_PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("objects_file", "", "objects YAML (name, id, class_ids, mesh, units, symmetries); "
              "empty: the embedded demo objects (config/objects_demo.yaml)", read_only=True),
    ParamSpec("checkpoint", "", "SurfEmb checkpoint (project format); empty: the embedded "
              "demo checkpoint", read_only=True),
    ParamSpec("device", "cpu", "torch device of the network and estimator (cpu, cuda, "
              "cuda:1, ...)", read_only=True),
    ParamSpec("n_surface_samples", 75_000, "even surface samples per object (cached on disk; "
              "the authors used about 75,000)", (100, 1_000_000), read_only=True),
    ParamSpec("cache_dir", "", "surface-sample cache folder; empty: $SURFEMB_CACHE or "
              "~/.cache/surfemb", read_only=True),
    ParamSpec("executor", "events", "executor of the console script: events (rclpy's "
              "EventsExecutor, C++; its waiting does not hold the GIL, so the inference thread "
              "runs undisturbed) or single (rclpy's SingleThreadedExecutor); read at start-up",
              read_only=True),
    ParamSpec("autostart", False, "configure and activate at start-up (plain, non-lifecycle "
              "use)", read_only=True),
    ParamSpec("seed", 0, "seed of the per-frame generators: frame (stamp sec, nanosec) gets "
              "the generator of (seed, sec, nanosec)", (0, INT32_MAX)),
    ParamSpec("qos_reliable", False, "input QoS: false = sensor data (best effort, keep last "
              "qos_depth); true = reliable", read_only=True),
    ParamSpec("qos_depth", 5, "history depth of the input subscriptions", (1, 1000),
              read_only=True),
    ParamSpec("sync_slop", 0.05, "approximate-time synchroniser: largest stamp difference "
              "(seconds) between the image and its camera_info, detections and depth",
              (0.0, 10.0)),
    ParamSpec("sync_queue_size", 10, "messages kept per input topic while waiting for a match "
              "(older ones are dropped and counted)", (1, 1000), read_only=True),
    ParamSpec("require_depth", False, "wait for a depth image for every frame (false: frames "
              "wait for their depth image only while a depth stream is present, i.e. a depth "
              "message arrived in the last second)"),
    ParamSpec("rectified", False, "images are rectified: take the intrinsics from "
              "CameraInfo.P instead of CameraInfo.K"),
    ParamSpec("warm_start_max_age", 0.5, "warm start: a previous pose older than this "
              "(seconds of stamp time) does not seed the next frame", (0.0, 3600.0)),
    ParamSpec("publish_pose_topics", True, "publish ~/pose/<object name> (PoseStamped, the "
              "best instance of each object)", read_only=True),
    ParamSpec("publish_markers", True, "publish ~/markers (MarkerArray: meshes and labels; "
              "built only while it has a subscriber)", read_only=True),
    ParamSpec("publish_overlay", True, "publish ~/debug/overlay (only while it has a "
              "subscriber)", read_only=True),
    ParamSpec("publish_tf", True, "publish object frames <object name>_<instance> on /tf",
              read_only=True),
    ParamSpec("publish_diagnostics", True, "publish /diagnostics", read_only=True),
    ParamSpec("diagnostics_period", 1.0, "publish /diagnostics every this many seconds (a "
              "timer, frames or not; 0: after every frame instead)", (0.0, 3600.0)),
    ParamSpec("warn_throttle", 5.0, "the same kind of warning is logged at most once per this "
              "many seconds (with a count of the suppressed ones)", (0.0, 3600.0)),
)


def attribute_docs(cls) -> dict[str, str]:
    """Field name -> its entry in the class docstring's ``Attributes:`` section (one line)."""
    doc = cls.__doc__ or ""
    m = re.search(r"Attributes:\n(.*?)(?:\n\s*\n[A-Z]|\Z)", doc, re.S)
    out: dict[str, str] = {}
    if not m:
        return out
    cur = None
    for line in m.group(1).splitlines():
        fm = re.match(r"^\s{4,8}(\w+):\s*(.*)$", line)
        if fm and len(line) - len(line.lstrip()) <= 8:
            cur = fm.group(1)
            out[cur] = fm.group(2).strip()
        elif cur and line.strip():
            out[cur] += " " + line.strip()
    return {k: re.sub(r"\s+", " ", v).replace("``", "") for k, v in out.items()}


def _default_value(f) -> Any:
    if f.default is not MISSING:
        v = f.default
    elif f.default_factory is not MISSING:  # pragma: no cover - no such field today
        v = f.default_factory()
    else:  # pragma: no cover
        raise TypeError(f"field {f.name} has no default")
    if isinstance(v, tuple):
        return [float(x) for x in v]
    return v


def _generated(cls, group: str, prefix: str, ranges: dict, read_only=()) -> list[ParamSpec]:
    docs = attribute_docs(cls)
    specs = []
    for f in fields(cls):
        v = _default_value(f)
        desc = docs.get(f.name)
        if not desc:
            raise RuntimeError(
                f"{cls.__name__}.{f.name} has no entry in its docstring's Attributes section: "
                "document it there (the ROS parameter description is generated from it)")
        rng = ranges.get(f.name)
        if rng is None and isinstance(v, int) and not isinstance(v, bool):
            rng = (0, INT32_MAX) if v >= 0 else None
        specs.append(ParamSpec(prefix + f.name, v, desc, rng, f.name in read_only, group))
    return specs


def estimator_specs() -> list[ParamSpec]:
    """One parameter per ``EstimatorConfig`` field, ``estimator.<field>``."""
    return _generated(EstimatorConfig, "estimator", "estimator.", ESTIMATOR_RANGES)


def pipeline_specs() -> list[ParamSpec]:
    """One parameter per ``PipelineConfig`` field (top level)."""
    return _generated(PipelineConfig, "pipeline", "", PIPELINE_RANGES)


def all_specs() -> list[ParamSpec]:
    """Every parameter of the node, in declaration order."""
    return list(NODE_PARAMS) + pipeline_specs() + estimator_specs()


def descriptor(spec: ParamSpec):
    """The ``rcl_interfaces/ParameterDescriptor`` of a spec."""
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        ParameterType,
    )

    v = spec.default
    if isinstance(v, bool):
        t = ParameterType.PARAMETER_BOOL
    elif isinstance(v, int):
        t = ParameterType.PARAMETER_INTEGER
    elif isinstance(v, float):
        t = ParameterType.PARAMETER_DOUBLE
    elif isinstance(v, str):
        t = ParameterType.PARAMETER_STRING
    else:
        t = ParameterType.PARAMETER_DOUBLE_ARRAY
    d = ParameterDescriptor(name=spec.name, type=t, description=spec.description,
                            read_only=spec.read_only)
    if spec.range is not None and t == ParameterType.PARAMETER_INTEGER:
        step = int(spec.range[2]) if len(spec.range) > 2 else 1
        d.integer_range = [IntegerRange(from_value=int(spec.range[0]),
                                        to_value=int(spec.range[1]), step=step)]
    elif spec.range is not None and t == ParameterType.PARAMETER_DOUBLE:
        d.floating_point_range = [FloatingPointRange(from_value=float(spec.range[0]),
                                                     to_value=float(spec.range[1]), step=0.0)]
    if spec.range is not None:
        d.additional_constraints = f"range {_fmt_range(spec.range)}"
    return d


def declare_all(node) -> list[ParamSpec]:
    """Declare every parameter on ``node`` (values from --params-file / -p override)."""
    specs = all_specs()
    node.declare_parameters("", [(s.name, s.default, descriptor(s)) for s in specs])
    return specs


def _fmt_range(r: tuple) -> str:
    def f(x):
        if isinstance(x, float) and not float(x).is_integer():
            return f"{x:g}"
        if abs(x) >= 1e6:
            return f"{x:.0e}" if isinstance(x, float) else f"{int(x):,}"
        return f"{int(x):,}" if float(x).is_integer() and not isinstance(x, float) else f"{x:g}"

    s = f"[{f(r[0])}, {f(r[1])}]"
    return s + (f" step {r[2]}" if len(r) > 2 else "")


def configs_from_values(values: dict[str, Any]) -> tuple[PipelineConfig, EstimatorConfig]:
    """``PipelineConfig`` and ``EstimatorConfig`` from parameter values (name -> value).

    Raises:
        ConfigError: a value the core's validation refuses (the core's message).
    """
    pk = {}
    for s in pipeline_specs():
        pk[s.field] = values.get(s.name, s.default)
    ek = {}
    for s in estimator_specs():
        v = values.get(s.name, s.default)
        if isinstance(s.default, list):
            v = tuple(float(x) for x in v)
        elif isinstance(s.default, float) and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        ek[s.field] = v
    return PipelineConfig(**pk), EstimatorConfig(**ek)


def markdown_table() -> str:
    """The parameter table of docs/node.md (generated; do not edit the document by hand)."""
    rows = ["| name | default | range | read-only | description |", "|---|---|---|---|---|"]
    for s in all_specs():
        d = s.default
        if isinstance(d, str):
            shown = f'`"{d}"`'
        elif isinstance(d, bool):
            shown = f"`{str(d).lower()}`"
        elif isinstance(d, float) and math.isfinite(d):
            shown = f"`{d:g}`"
        else:
            shown = f"`{d}`"
        rng = _fmt_range(s.range) if s.range else ""
        desc = s.description.replace("|", "\\|")
        rows.append(f"| `{s.name}` | {shown} | {rng} | {'yes' if s.read_only else ''} | "
                    f"{desc} |")
    return "\n".join(rows)


BEGIN_MARK = "<!-- BEGIN PARAMETERS: generated by `python -m surfemb_ros.params --update-doc` -->"
END_MARK = "<!-- END PARAMETERS -->"


def doc_block(text: str) -> str | None:
    """The generated parameter table inside a document (None when the markers are missing)."""
    if BEGIN_MARK not in text or END_MARK not in text:
        return None
    return text.split(BEGIN_MARK, 1)[1].split(END_MARK, 1)[0].strip("\n")


def update_doc(path) -> bool:
    """Rewrite the parameter table of ``path`` (docs/node.md); True when it changed."""
    from pathlib import Path

    p = Path(path)
    text = p.read_text()
    old = doc_block(text)
    if old is None:
        raise SystemExit(f"{p}: no {BEGIN_MARK!r} ... {END_MARK!r} block")
    new = markdown_table()
    if old == new:
        return False
    head, rest = text.split(BEGIN_MARK, 1)
    tail = rest.split(END_MARK, 1)[1]
    p.write_text(f"{head}{BEGIN_MARK}\n{new}\n{END_MARK}{tail}")
    return True


if __name__ == "__main__":  # python -m surfemb_ros.params --markdown | --update-doc [FILE]
    if "--update-doc" in sys.argv:
        i = sys.argv.index("--update-doc")
        target = sys.argv[i + 1] if len(sys.argv) > i + 1 else "docs/node.md"
        print(f"{target}: {'updated' if update_doc(target) else 'up to date'}")
    else:
        print(markdown_table())
