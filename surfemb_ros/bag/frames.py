"""A bag's messages grouped into frames: one per colour image, with its camera info, depth,
detections and ground truth.

Messages belong together by their header stamps (every role's type starts with a
``std_msgs/Header``, read straight from the CDR bytes, so grouping decodes nothing else): the
depth image, camera info, detection array and ground truth of a frame are those whose stamp
equals the colour image's, or, with ``slop_s > 0``, the nearest one within ``slop_s``. A
camera info with no stamp near the image's falls back to the latest earlier one (drivers
publish one per image, but a bag may hold it only once). A frame with no detection array gets
no detections (a warning says how many).

The frame's (scene_id, im_id) for the BOP results come from the bag's ``custom_data`` entry
``surfemb.bop_frames`` (written by ``surfemb bag from-bop``: a JSON list of ``[stamp_ns,
scene_id, im_id]``); a bag from elsewhere numbers its frames ``(0, 0), (0, 1), ...`` in stamp
order.
"""

from __future__ import annotations

import bisect
import json
import logging
import struct
from dataclasses import dataclass, field

from surfemb_ros.bag.io import BagError, BagReader, RawMessage
from surfemb_ros.bag.topics import REQUIRED_ROLES, ROLE_TYPES, TopicMap
from surfemb_ros.bag.types import UnknownMessageType, message_class

log = logging.getLogger(__name__)

#: custom_data key of the stamp -> (scene_id, im_id) table written by from-bop
BOP_FRAMES_KEY = "surfemb.bop_frames"


def header_stamp_ns(data: bytes) -> int:
    """The ``header.stamp`` (ns) of a CDR message whose first field is a ``std_msgs/Header``.

    Raises:
        ValueError: fewer than 12 bytes, or an unknown CDR encapsulation.
    """
    if len(data) < 12:
        raise ValueError(f"{len(data)} bytes: too short for a header")
    kind = data[1]
    if data[0] != 0 or kind not in (0, 1):
        raise ValueError(f"unknown CDR encapsulation {bytes(data[:2]).hex()}")
    sec, nsec = struct.unpack_from("<iI" if kind == 1 else ">iI", data, 4)
    return sec * 1_000_000_000 + nsec


@dataclass(frozen=True)
class BagFrame:
    """The messages of one frame (CDR bytes, decoded later by the replay).

    Attributes:
        index: position in stamp order.
        stamp_ns: the colour image's header stamp, ns.
        scene_id, im_id: the frame's BOP image key.
        image, camera_info: required messages.
        depth, detections, ground_truth: optional messages (None when absent).
    """

    index: int
    stamp_ns: int
    scene_id: int
    im_id: int
    image: RawMessage
    camera_info: RawMessage
    depth: RawMessage | None = None
    detections: RawMessage | None = None
    ground_truth: RawMessage | None = None

    @property
    def key(self) -> tuple[int, int]:
        return (self.scene_id, self.im_id)

    def messages(self) -> list[tuple[str, RawMessage]]:
        """(role, message) of every message of the frame."""
        out = [("image", self.image), ("camera_info", self.camera_info)]
        for role in ("depth", "detections", "ground_truth"):
            m = getattr(self, role)
            if m is not None:
                out.append((role, m))
        return out


@dataclass
class FrameSet:
    """All frames of a bag, with what the grouping noticed.

    Attributes:
        frames: in stamp order.
        topics: the topic map used (roles the bag lacks emptied).
        has_depth, has_ground_truth: whether any frame has them.
        warnings: one line per problem that did not stop the replay.
    """

    frames: list[BagFrame]
    topics: TopicMap
    has_depth: bool
    has_ground_truth: bool
    warnings: list[str] = field(default_factory=list)


def check_roles(bag: BagReader, topics: TopicMap) -> TopicMap:
    """Check the bag against the map; return the map with absent optional roles emptied.

    Raises:
        BagError: a required topic is absent or empty, a topic has the wrong or an unknown
            type (one line, naming the bag, the role and the topic).
    """
    from dataclasses import replace

    names = sorted(bag.topics)
    changes = {}
    for role, topic in topics.roles().items():
        info = bag.topics.get(topic)
        if info is None:
            if role in REQUIRED_ROLES:
                raise BagError(f"bag {bag.path}: no topic {topic} ({role}); its topics: "
                               f"{', '.join(names) or 'none'} (map them with --topics YAML)")
            changes[role] = ""
            continue
        want = ROLE_TYPES[role]
        if info.msgtype != want:
            try:
                message_class(info.msgtype)
                what = "type"
            except UnknownMessageType:
                what = "unknown message type"
            raise BagError(f"bag {bag.path}: topic {topic} ({role}) has {what} "
                           f"{info.msgtype}, expected {want}")
        if info.count == 0:
            if role in REQUIRED_ROLES:
                raise BagError(f"bag {bag.path}: topic {topic} ({role}) has no messages")
            changes[role] = ""
    return replace(topics, **changes) if changes else topics


def _nearest(stamps: list[int], msgs: list[RawMessage], s: int, slop_ns: int,
             earlier_fallback: bool = False) -> RawMessage | None:
    if not stamps:
        return None
    i = bisect.bisect_left(stamps, s)
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(stamps) and abs(stamps[j] - s) <= slop_ns:
            if best is None or abs(stamps[j] - s) < abs(stamps[best] - s):
                best = j
    if best is None and earlier_fallback:
        j = bisect.bisect_right(stamps, s) - 1
        best = j if j >= 0 else 0
    return None if best is None else msgs[best]


def read_frames(bag: BagReader, topics: TopicMap) -> FrameSet:
    """Group the bag's messages into frames (see the module docstring).

    Raises:
        BagError: see :func:`check_roles`; a message whose header cannot be read.
    """
    topics = check_roles(bag, topics)
    roles = topics.roles()
    by_role: dict[str, list[tuple[int, RawMessage]]] = {r: [] for r in roles}
    role_of = {t: r for r, t in roles.items()}
    for m in bag.messages(list(roles.values())):
        try:
            s = header_stamp_ns(m.data)
        except ValueError as err:
            raise BagError(f"bag {bag.path}: a message on {m.topic} at {m.log_time_ns} ns "
                           f"has no readable header ({err})") from None
        by_role[role_of[m.topic]].append((s, m))
    warnings: list[str] = []
    images = sorted(by_role["image"], key=lambda x: x[0])
    seen: set[int] = set()
    unique = []
    for s, m in images:
        if s in seen:
            warnings.append(f"{topics.image}: two images with stamp {s} ns; the second is "
                            "ignored")
            continue
        seen.add(s)
        unique.append((s, m))
    table = {}
    raw = bag.custom_data.get(BOP_FRAMES_KEY)
    if raw:
        try:
            table = {int(s): (int(a), int(b)) for s, a, b in json.loads(raw)}
        except (ValueError, TypeError) as err:
            warnings.append(f"custom_data {BOP_FRAMES_KEY} unreadable ({err}); frames are "
                            "numbered instead")
    slop = int(round(topics.slop_s * 1e9))
    index = {}
    for role in ("camera_info", "depth", "detections", "ground_truth"):
        if role in by_role:
            lst = sorted(by_role[role], key=lambda x: x[0])
            index[role] = ([s for s, _ in lst], [m for _, m in lst])
    frames = []
    no_dets = 0
    for i, (s, img) in enumerate(unique):
        scene_id, im_id = table.get(s, (0, i))
        parts = {}
        for role, (st, ms) in index.items():
            parts[role] = _nearest(st, ms, s, slop, earlier_fallback=role == "camera_info")
        if parts.get("detections") is None:
            no_dets += 1
        frames.append(BagFrame(i, s, scene_id, im_id, img, parts["camera_info"],
                               parts.get("depth"), parts.get("detections"),
                               parts.get("ground_truth")))
    if no_dets:
        warnings.append(f"{no_dets} of {len(frames)} frames have no detection array on "
                        f"{topics.detections} within {topics.slop_s} s: they get no poses")
    keys = [f.key for f in frames]
    if len(set(keys)) != len(keys):
        raise BagError(f"bag {bag.path}: custom_data {BOP_FRAMES_KEY} gives two frames the "
                       "same (scene_id, im_id)")
    for w in warnings:
        log.warning("%s", w)
    return FrameSet(frames, topics, any(f.depth is not None for f in frames),
                    any(f.ground_truth is not None for f in frames), warnings)
