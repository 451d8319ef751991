"""Which topic of a bag holds what: the topic mapping of ``surfemb bag from-bop`` / ``replay``.

A mapping names the topic of each role; a YAML file (``--topics``) overrides the defaults
(``config/bag_topics_default.yaml``), so a bag recorded by other tools (a camera driver and a
detector with their own topic names) replays with a few lines::

    image: /camera/camera/color/image_raw
    camera_info: /camera/camera/color/camera_info
    depth: /camera/camera/aligned_depth_to_color/image_raw   # "" or null: no depth
    detections: /detector/detections
    ground_truth: ""                                         # no ground truth

Roles and their message types:

========================  =====================================  ========
role                      type                                   needed
========================  =====================================  ========
``image``                 sensor_msgs/msg/Image (rgb8/bgr8/mono8)  yes
``camera_info``           sensor_msgs/msg/CameraInfo               yes
``depth``                 sensor_msgs/msg/Image (16UC1 / 32FC1)    no
``detections``            vision_msgs/msg/Detection2DArray         yes
``ground_truth``          vision_msgs/msg/Detection3DArray         no
========================  =====================================  ========

``frame_id`` (the camera's optical frame) is used by ``from-bop`` when it writes headers;
``slop_s`` is how far (seconds) a depth image, camera info or detection array's header stamp
may lie from the colour image's to belong to its frame (0: only equal stamps).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

from surfemb_core.errors import ConfigError, MalformedFileError

#: role -> message type
ROLE_TYPES = {
    "image": "sensor_msgs/msg/Image",
    "camera_info": "sensor_msgs/msg/CameraInfo",
    "depth": "sensor_msgs/msg/Image",
    "detections": "vision_msgs/msg/Detection2DArray",
    "ground_truth": "vision_msgs/msg/Detection3DArray",
}
REQUIRED_ROLES = ("image", "camera_info", "detections")


@dataclass(frozen=True)
class TopicMap:
    """Topic of each role ("" = the bag has none), the optical frame id and the stamp slop.

    Defaults: RealSense-style names (``config/bag_topics_default.yaml``).
    """

    image: str = "/camera/color/image_raw"
    camera_info: str = "/camera/color/camera_info"
    depth: str = "/camera/aligned_depth_to_color/image_raw"
    detections: str = "/detections"
    ground_truth: str = "/ground_truth/detections"
    frame_id: str = "camera_color_optical_frame"
    slop_s: float = 0.0

    def __post_init__(self) -> None:
        for role in ROLE_TYPES:
            v = getattr(self, role)
            if v is None:
                object.__setattr__(self, role, "")
            elif not isinstance(v, str) or (v and not v.startswith("/")):
                raise ConfigError(f"topic of {role!r} must be an absolute topic name "
                                  f"('/...') or empty, got {v!r}")
        for role in REQUIRED_ROLES:
            if not getattr(self, role):
                raise ConfigError(f"the topic of {role!r} cannot be empty")
        used = [getattr(self, r) for r in ROLE_TYPES if getattr(self, r)]
        if len(set(used)) != len(used):
            raise ConfigError(f"two roles share a topic: {used}")
        if not isinstance(self.frame_id, str) or not self.frame_id:
            raise ConfigError(f"frame_id must be a non-empty string, got {self.frame_id!r}")
        if not (isinstance(self.slop_s, (int, float)) and math.isfinite(self.slop_s)
                and self.slop_s >= 0):
            raise ConfigError(f"slop_s must be a number >= 0, got {self.slop_s!r}")

    def roles(self) -> dict[str, str]:
        """role -> topic for the roles this map names (non-empty)."""
        return {r: getattr(self, r) for r in ROLE_TYPES if getattr(self, r)}

    def with_depth(self, on: bool) -> TopicMap:
        return self if on else replace(self, depth="")


def load_topic_map(path: str | Path | None = None, **overrides) -> TopicMap:
    """A :class:`TopicMap` from a YAML file (missing keys keep their defaults) and overrides.

    Raises:
        MalformedFileError: the YAML cannot be parsed or has unknown keys.
        ConfigError: a value is invalid.
    """
    import yaml

    values: dict = {}
    if path is not None:
        path = Path(path)
        try:
            content = yaml.safe_load(path.read_text(encoding="utf-8"))
        except OSError as err:
            raise MalformedFileError(path, f"cannot read the topic mapping ({err})") from None
        except yaml.YAMLError as err:
            raise MalformedFileError(path, f"not YAML ({' '.join(str(err).split())})") \
                from None
        content = content or {}
        if not isinstance(content, dict):
            raise MalformedFileError(path, "expected a mapping of role: topic")
        known = {f.name for f in fields(TopicMap)}
        unknown = sorted(set(content) - known)
        if unknown:
            raise MalformedFileError(path, f"unknown keys {unknown} (known: {sorted(known)})")
        values.update(content)
    values.update({k: v for k, v in overrides.items() if v is not None})
    return TopicMap(**values)
