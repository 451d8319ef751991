"""``surfemb bag info``: a bag on one screen (topics, types, counts, duration, ground truth)."""

from __future__ import annotations

from datetime import UTC, datetime
from pathlib import Path

from surfemb_ros.bag.frames import BOP_FRAMES_KEY
from surfemb_ros.bag.io import BagReader, open_bag
from surfemb_ros.bag.topics import TopicMap


def _qos_short(text: str) -> str:
    t = text.lower()
    rel = "best_effort" if "best_effort" in t else ("reliable" if "reliable" in t else "")
    dur = "transient_local" if "transient_local" in t else ("volatile" if "volatile" in t
                                                             else "")
    return "/".join(x for x in (rel, dur) if x) or "-"


def bag_info(bag: BagReader, topics: TopicMap | None = None) -> dict:
    """A JSON-ready description of the bag (what :func:`info_text` prints)."""
    topics = topics or TopicMap()
    roles = {t: r for r, t in topics.roles().items()}
    gt = bag.topics.get(topics.ground_truth) if topics.ground_truth else None
    return {
        "path": str(bag.path), "kind": bag.kind, "messages": bag.message_count,
        "start_ns": bag.start_ns, "end_ns": bag.end_ns, "duration_s": bag.duration_s,
        "topics": [{"name": t.name, "type": t.msgtype, "count": t.count,
                    "qos": _qos_short(t.qos), "role": roles.get(t.name, "")}
                   for t in sorted(bag.topics.values(), key=lambda x: x.name)],
        "ground_truth": bool(gt is not None and gt.count > 0),
        "bop_frames": BOP_FRAMES_KEY in bag.custom_data,
        "custom_data": {k: (v if len(v) < 120 else v[:117] + "...")
                        for k, v in bag.custom_data.items()},
        "note": bag.note,
    }


def info_text(d: dict) -> str:
    """The one-screen text of :func:`bag_info`'s dict."""
    def stamp(ns: int) -> str:
        if not ns:
            return "-"
        return datetime.fromtimestamp(ns / 1e9, tz=UTC).strftime(
            "%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"

    lines = [
        f"bag:        {d['path']} ({d['kind']})",
        f"messages:   {d['messages']}",
        f"duration:   {d['duration_s']:.3f} s  ({stamp(d['start_ns'])} .. {stamp(d['end_ns'])})",
        f"ground truth: {'yes' if d['ground_truth'] else 'no'}"
        + ("  (BOP frame keys recorded)" if d["bop_frames"] else ""),
    ]
    if d["note"]:
        lines.append(f"note:       {d['note']}")
    w = max([len(t["name"]) for t in d["topics"]] + [5])
    tw = max([len(t["type"]) for t in d["topics"]] + [4])
    lines.append(f"{'topic':<{w}}  {'type':<{tw}}  {'count':>6}  {'qos':<24} role")
    for t in d["topics"]:
        lines.append(f"{t['name']:<{w}}  {t['type']:<{tw}}  {t['count']:>6}  {t['qos']:<24} "
                     f"{t['role']}")
    for k, v in d["custom_data"].items():
        if k != BOP_FRAMES_KEY:
            lines.append(f"custom_data {k}: {v}")
    return "\n".join(lines)


def info(path: str | Path, topics: TopicMap | None = None, recover: bool = True) -> str:
    """Open a bag (recovering a cut-off one) and return its one-screen description."""
    return info_text(bag_info(open_bag(path, recover=recover), topics))
