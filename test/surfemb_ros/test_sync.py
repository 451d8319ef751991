"""surfemb_ros.sync: the approximate-time synchroniser (no rclpy needed)."""

from __future__ import annotations

from types import SimpleNamespace

import pytest

from surfemb_ros.sync import ApproximateTimeSync


def msg(t: float, tag: str = ""):
    sec = int(t)
    ns = int(round((t - sec) * 1e9))
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=ns)),
                           tag=tag)


def feed(sync, items):
    out = []
    for topic, t in items:
        f = sync.add(topic, msg(t, f"{topic}@{t}"))
        if f is not None:
            out.append(f)
    return out


def test_match_within_slop_and_depth_optional():
    s = ApproximateTimeSync(slop=0.02, queue_size=5)
    out = feed(s, [("image", 1.0), ("camera_info", 1.01), ("detections", 1.015)])
    assert len(out) == 1 and out[0].depth is None and out[0].image.tag == "image@1.0"
    out = feed(s, [("image", 2.0), ("depth", 2.005), ("camera_info", 2.0), ("detections", 2.0)])
    assert len(out) == 1 and out[0].depth.tag == "depth@2.005"
    # outside the slop: no frame
    assert feed(s, [("image", 3.0), ("camera_info", 3.0), ("detections", 3.05)]) == []


def test_require_depth_waits_for_depth():
    s = ApproximateTimeSync(slop=0.01, require_depth=True)
    assert feed(s, [("image", 1.0), ("camera_info", 1.0), ("detections", 1.0)]) == []
    out = feed(s, [("depth", 1.004)])
    assert len(out) == 1 and out[0].depth.tag == "depth@1.004"


def test_closest_message_is_taken_and_newest_image_wins():
    s = ApproximateTimeSync(slop=0.05, queue_size=10)
    feed(s, [("image", 1.0), ("image", 1.1), ("camera_info", 1.0), ("camera_info", 1.1)])
    out = feed(s, [("detections", 1.09)])
    assert len(out) == 1
    f = out[0]
    assert (f.image.tag, f.camera_info.tag) == ("image@1.1", "camera_info@1.1")
    assert s.dropped["image"] == 1  # the older, unmatched image was dropped
    assert s.queued("image") == 0


def test_queues_are_bounded_and_drops_counted():
    s = ApproximateTimeSync(slop=0.001, queue_size=3)
    feed(s, [("image", 1.0 + i) for i in range(10)])
    assert s.queued("image") == 3 and s.dropped["image"] == 7


def test_stamp_going_back_clears_the_queues():
    s = ApproximateTimeSync(slop=0.01)
    feed(s, [("image", 100.0), ("camera_info", 100.0)])
    feed(s, [("image", 5.0)])  # a bag restarted
    assert s.resets == 1 and s.queued("camera_info") == 0
    out = feed(s, [("camera_info", 5.0), ("detections", 5.0)])
    assert len(out) == 1 and out[0].image.tag == "image@5.0"


def test_bad_settings_are_refused():
    from surfemb_core.errors import ConfigError

    with pytest.raises(ConfigError):
        ApproximateTimeSync(slop=-1.0)
    with pytest.raises(ConfigError):
        ApproximateTimeSync(queue_size=0)
    with pytest.raises(ConfigError):
        ApproximateTimeSync().add("imu", msg(1.0))


def test_frames_wait_for_depth_while_a_depth_stream_is_present():
    """Topics arrive in any order: with a depth stream, detections first must not win."""
    s = ApproximateTimeSync(slop=0.01)
    out = feed(s, [("image", 1.0), ("depth", 1.0), ("camera_info", 1.0), ("detections", 1.0)])
    assert out[0].depth is not None
    assert feed(s, [("image", 2.0), ("camera_info", 2.0), ("detections", 2.0)]) == []
    out = feed(s, [("depth", 2.0)])
    assert len(out) == 1 and out[0].depth.tag == "depth@2.0"
    s.depth_window = 0.0  # the depth stream went away
    out = feed(s, [("image", 3.0), ("camera_info", 3.0), ("detections", 3.0)])
    assert len(out) == 1 and out[0].depth is None
