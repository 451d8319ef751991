"""Bad bags give one clear line (``surfemb bag replay`` / ``info``: exit code 1, no traceback):
a truncated storage file, an unknown message type, no camera_info, a topic with no messages,
something that is not a bag."""

from __future__ import annotations

import shutil

import pytest


def _replay_error(capsys, bag, out) -> str:
    from surfemb_core.cli import main

    assert main(["bag", "replay", str(bag), "--out", str(out), "--offline",
                 "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err, err
    assert err.startswith("surfemb bag: error: "), err
    return err


def _copy_without(src, dst, drop=(), empty=(), retype=None):
    """A copy of a bag without some topics / with some topics declared but empty / with a
    topic re-declared under another (unknown) type."""
    from surfemb_ros.bag.io import BagWriter, open_bag

    r = open_bag(src)
    with BagWriter(dst) as w:
        for t in r.topics.values():
            if t.name in drop:
                continue
            if retype and t.name in retype:
                w.add_topic(t.name, retype[t.name], schema=("uint8[] data\n", ""))
            else:
                w.add_topic(t.name, t.msgtype)
        for m in r.messages():
            if m.topic not in drop and m.topic not in empty:
                w.write(m.topic, m.data, m.log_time_ns)


def test_truncated_file(tiny_bag, tmp_path, capsys):
    bag = tmp_path / "cut"
    shutil.copytree(tiny_bag, bag)
    f = next(bag.glob("*.mcap"))
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    err = _replay_error(capsys, bag, tmp_path / "o1")
    assert str(bag) in err and "truncated or corrupt" in err
    # a bare .mcap cut the same way: named as truncated, with what is left
    bare = tmp_path / "cut.mcap"
    bare.write_bytes(data[: len(data) // 2])
    err = _replay_error(capsys, bare, tmp_path / "o2")
    assert "is truncated" in err and "complete messages before the cut" in err


def test_unknown_message_type(tiny_bag, tmp_path, capsys):
    bag = tmp_path / "alien"
    _copy_without(tiny_bag, bag, retype={"/camera/color/image_raw": "acme_msgs/msg/Frame"})
    err = _replay_error(capsys, bag, tmp_path / "o")
    assert "topic /camera/color/image_raw (image) has unknown message type " \
           "acme_msgs/msg/Frame, expected sensor_msgs/msg/Image" in err


def test_missing_camera_info_and_empty_topic(tiny_bag, tmp_path, capsys):
    bag = tmp_path / "noinfo"
    _copy_without(tiny_bag, bag, drop=("/camera/color/camera_info",))
    err = _replay_error(capsys, bag, tmp_path / "o1")
    assert "no topic /camera/color/camera_info (camera_info)" in err and "--topics" in err
    bag2 = tmp_path / "emptyinfo"
    _copy_without(tiny_bag, bag2, empty=("/camera/color/camera_info",))
    err = _replay_error(capsys, bag2, tmp_path / "o2")
    assert "topic /camera/color/camera_info (camera_info) has no messages" in err
    # an optional topic with no messages (depth) is not an error: the frames go without
    from surfemb_ros.bag.frames import read_frames
    from surfemb_ros.bag.io import open_bag
    from surfemb_ros.bag.topics import TopicMap

    bag3 = tmp_path / "emptydepth"
    _copy_without(tiny_bag, bag3, empty=("/camera/aligned_depth_to_color/image_raw",))
    fs = read_frames(open_bag(bag3), TopicMap())
    assert len(fs.frames) == 3 and not fs.has_depth


def test_not_a_bag(tmp_path, capsys):
    from surfemb_core.cli import main

    (tmp_path / "folder").mkdir()
    err = _replay_error(capsys, tmp_path / "folder", tmp_path / "o")
    assert "is not a rosbag2 bag" in err
    err = _replay_error(capsys, tmp_path / "missing", tmp_path / "o")
    assert "does not exist" in err
    (tmp_path / "x.txt").write_text("hello")
    assert main(["bag", "info", str(tmp_path / "x.txt")]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "not a bag" in err


@pytest.mark.parametrize("text,match", [
    ("image: camera/rgb\n", "absolute topic name"),
    ("colour: /x\n", "unknown keys"),
    ("image: /a\ncamera_info: /a\n", "share a topic"),
])
def test_bad_topic_mapping(tmp_path, text, match):
    from surfemb_core.errors import SurfEmbError
    from surfemb_ros.bag.topics import load_topic_map

    p = tmp_path / "t.yaml"
    p.write_text(text)
    with pytest.raises(SurfEmbError, match=match):
        load_topic_map(p)
