"""An approximate-time synchroniser of image, camera info, detections and optional depth.

message_filters is not available as a wheel, so this is the node's own, small and explicit:

* every input topic has a bounded queue (``queue_size`` messages, oldest dropped and counted);
* a frame is emitted for an image when a camera info **and** a detections message with stamps
  within ``slop`` seconds of the image's exist (the closest of each is taken), plus the
  closest depth image within ``slop``. Depth is optional: while a depth stream is present (a
  depth message arrived less than ``depth_window`` seconds ago, wall clock) a frame waits for
  its depth image, since the four topics arrive in any order; without a depth stream frames
  go out without depth. ``require_depth`` always waits;
* matching runs after every arrival; when several images can be matched the **newest** one
  wins, and every message at or before the matched stamp is consumed, so older images that
  were never matched are dropped (counted in ``dropped["image"]``);
* a message whose stamp goes backwards by more than ``slop`` (a bag restarted, a clock reset)
  clears the queues.

Not thread-safe by itself: the node calls it from one callback group (mutually exclusive).
Stamps are ``builtin_interfaces/Time`` (``sec``, ``nanosec``), compared as integer
nanoseconds.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from surfemb_core.errors import ConfigError

TOPICS = ("image", "camera_info", "detections", "depth")


def stamp_ns(msg: Any) -> int:
    """A message's ``header.stamp`` in integer nanoseconds."""
    s = msg.header.stamp
    return int(s.sec) * 1_000_000_000 + int(s.nanosec)


@dataclass(frozen=True)
class SyncedFrame:
    """One matched set of messages (depth None when absent)."""

    image: Any
    camera_info: Any
    detections: Any
    depth: Any | None
    stamp_ns: int


@dataclass
class ApproximateTimeSync:
    """See the module docstring.

    Attributes:
        slop: largest stamp difference to the image, seconds (>= 0).
        queue_size: messages kept per topic (>= 1).
        require_depth: match only images that have a depth image within ``slop``.
        depth_window: a depth stream counts as present for this many seconds (wall clock)
            after its last message.
        dropped: topic -> messages dropped without being part of a frame.
    """

    slop: float = 0.05
    queue_size: int = 10
    require_depth: bool = False
    depth_window: float = 1.0
    dropped: dict[str, int] = field(default_factory=lambda: {t: 0 for t in TOPICS})

    def __post_init__(self) -> None:
        if not self.slop >= 0:
            raise ConfigError(f"sync slop must be >= 0 s, got {self.slop!r}")
        if int(self.queue_size) < 1:
            raise ConfigError(f"sync queue_size must be >= 1, got {self.queue_size!r}")
        self._q: dict[str, deque] = {t: deque() for t in TOPICS}
        self._last: dict[str, int] = {}
        self._depth_wall = -1e18
        self.resets = 0

    @property
    def slop_ns(self) -> int:
        return int(round(self.slop * 1e9))

    def queued(self, topic: str) -> int:
        return len(self._q[topic])

    def clear(self) -> None:
        for q in self._q.values():
            q.clear()
        self._last.clear()

    def add(self, topic: str, msg: Any) -> SyncedFrame | None:
        """Queue one message; return the newest frame that is now complete, if any."""
        if topic not in self._q:
            raise ConfigError(f"unknown sync topic {topic!r} (one of {TOPICS})")
        t = stamp_ns(msg)
        last = self._last.get(topic)
        if last is not None and t < last - self.slop_ns:
            self.resets += 1
            for k, q in self._q.items():
                self.dropped[k] += len(q)
            self.clear()
        self._last[topic] = t
        if topic == "depth":
            self._depth_wall = time.monotonic()
        q = self._q[topic]
        q.append((t, msg))
        while len(q) > self.queue_size:
            q.popleft()
            self.dropped[topic] += 1
        return self._match()

    def _closest(self, topic: str, t: int) -> tuple[int, Any] | None:
        best = None
        for tm, m in self._q[topic]:
            d = abs(tm - t)
            if d <= self.slop_ns and (best is None or d < best[0]):
                best = (d, (tm, m))
        return None if best is None else best[1]

    def _match(self) -> SyncedFrame | None:
        need_depth = self.require_depth or (
            time.monotonic() - self._depth_wall < self.depth_window)
        for t, img in reversed(self._q["image"]):  # newest image first
            info = self._closest("camera_info", t)
            dets = self._closest("detections", t)
            if info is None or dets is None:
                continue
            depth = self._closest("depth", t)
            if depth is None and need_depth:
                continue
            self._consume(t, {"camera_info": info[0], "detections": dets[0],
                              "depth": depth[0] if depth else None})
            return SyncedFrame(img, info[1], dets[1], depth[1] if depth else None, t)
        return None

    def _consume(self, t: int, used: dict[str, int | None]) -> None:
        """Remove the matched image and everything older (older images count as dropped)."""
        qi = self._q["image"]
        while qi and qi[0][0] <= t:
            tm, _ = qi.popleft()
            if tm != t:
                self.dropped["image"] += 1
        for topic in ("camera_info", "detections", "depth"):
            q = self._q[topic]
            keep_from = used[topic] if used[topic] is not None else t - self.slop_ns
            while q and q[0][0] < keep_from:
                q.popleft()
                if topic != "camera_info":  # camera info is often sent once per image
                    self.dropped[topic] += 1
            if q and used[topic] is not None and q[0][0] == used[topic] and topic != "camera_info":
                q.popleft()  # consumed by this frame (camera info may serve the next one too)
