"""A bag written by ``surfemb bag from-bop``, read back by an independent reader.

The reader is ``mcap`` + ``mcap_ros2`` (decoding with the schema text stored in the file, not
with rclpy or the project's code); the expected values come from the BOP files read with
``json`` and OpenCV directly. Every field of every message is checked, and the rosbag2
container itself (metadata.yaml version 9, MCAP storage, CDR, ros2msg schemas, offered QoS).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

RATE = 10.0
START_NS = 1_700_000_000 * 10**9


def _bop(root: Path, split: str):
    """(images [(scene, im)], camera, gt, gt_info, models_info) read with json only."""
    sdir = root / split / "000000"
    cam = json.loads((sdir / "scene_camera.json").read_text())
    gt = json.loads((sdir / "scene_gt.json").read_text())
    info = json.loads((sdir / "scene_gt_info.json").read_text())
    models = json.loads((root / "models" / "models_info.json").read_text())
    images = sorted(int(k) for k in gt)
    return images, cam, gt, info, models


def _read_independently(bag_dir: Path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    files = list(bag_dir.glob("*.mcap"))
    assert len(files) == 1
    out: dict[str, list] = {}
    with open(files[0], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        for _schema, channel, message, ros_msg in reader.iter_decoded_messages():
            out.setdefault(channel.topic, []).append((message.log_time, ros_msg))
    return summary, out


def test_from_bop_bag_read_independently(tiny_scenes, tiny_bag):
    root, split = tiny_scenes
    images, cam, gt, info, models = _bop(root, split)
    summary, msgs = _read_independently(tiny_bag)

    # --- the rosbag2 container
    meta = yaml.safe_load((tiny_bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == "mcap"
    assert meta["relative_file_paths"] == [f"{tiny_bag.name}.mcap"]
    n = len(images)
    topics = {t["topic_metadata"]["name"]: t for t in meta["topics_with_message_count"]}
    want_types = {"/camera/color/image_raw": "sensor_msgs/msg/Image",
                  "/camera/color/camera_info": "sensor_msgs/msg/CameraInfo",
                  "/camera/aligned_depth_to_color/image_raw": "sensor_msgs/msg/Image",
                  "/detections": "vision_msgs/msg/Detection2DArray",
                  "/ground_truth/detections": "vision_msgs/msg/Detection3DArray"}
    assert set(topics) == set(want_types)
    for name, t in topics.items():
        assert t["topic_metadata"]["type"] == want_types[name]
        assert t["topic_metadata"]["serialization_format"] == "cdr"
        assert t["message_count"] == n
        qos = t["topic_metadata"]["offered_qos_profiles"]
        assert len(qos) == 1 and qos[0]["reliability"] in ("reliable", "best_effort")
        assert t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    assert topics["/camera/color/image_raw"]["topic_metadata"]["offered_qos_profiles"][0][
        "reliability"] == "best_effort"
    assert meta["message_count"] == 5 * n
    assert meta["duration"]["nanoseconds"] == int(round((n - 1) * 1e9 / RATE))
    frames = json.loads(meta["custom_data"]["surfemb.bop_frames"])
    assert frames == [[START_NS + int(round(i * 1e9 / RATE)), 0, im] for i, im in
                      enumerate(images)]
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr" and "offered_qos_profiles" in ch.metadata
        sc = summary.schemas[ch.schema_id]
        assert sc.encoding == "ros2msg" and sc.name == want_types[ch.topic]
    det_schema = next(summary.schemas[c.schema_id] for c in summary.channels.values()
                      if c.topic == "/detections").data.decode()
    assert "\n" + "=" * 80 + "\nMSG: vision_msgs/Detection2D\n" in det_schema
    assert det_schema.startswith("std_msgs/Header header\nvision_msgs/Detection2D[] detections")

    # --- every message against the BOP files
    for i, im in enumerate(images):
        stamp = START_NS + int(round(i * 1e9 / RATE))
        K = np.array(cam[str(im)]["cam_K"], dtype=np.float64)
        rgb = cv2.cvtColor(cv2.imread(str(next((root / split / "000000" / "rgb").glob(
            f"{im:06d}.*")))), cv2.COLOR_BGR2RGB)
        h, w = rgb.shape[:2]
        by = {t: m[i] for t, m in msgs.items()}
        for t, (log_time, m) in by.items():
            assert log_time == stamp, t
            assert m.header.stamp.sec * 10**9 + m.header.stamp.nanosec == stamp
            assert m.header.frame_id == "camera_color_optical_frame"
        img = by["/camera/color/image_raw"][1]
        assert (img.encoding, img.height, img.width, img.step, img.is_bigendian) == (
            "rgb8", h, w, 3 * w, 0)
        assert bytes(img.data) == rgb.tobytes()
        ci = by["/camera/color/camera_info"][1]
        assert (ci.width, ci.height) == (w, h)
        np.testing.assert_array_equal(np.array(ci.k), K)
        np.testing.assert_array_equal(np.array(ci.p).reshape(3, 4)[:, :3], K.reshape(3, 3))
        np.testing.assert_array_equal(np.array(ci.p).reshape(3, 4)[:, 3], 0)
        np.testing.assert_array_equal(np.array(ci.r), np.eye(3).reshape(-1))
        dep = by["/camera/aligned_depth_to_color/image_raw"][1]
        raw = cv2.imread(str(root / split / "000000" / "depth" / f"{im:06d}.png"),
                         cv2.IMREAD_UNCHANGED)
        depth_mm = raw.astype(np.float64) * cam[str(im)]["depth_scale"]
        assert dep.encoding == "32FC1" and (dep.height, dep.width, dep.step) == (h, w, 4 * w)
        got = np.frombuffer(bytes(dep.data), "<f4").reshape(h, w).astype(np.float64)
        np.testing.assert_allclose(got * 1000.0, depth_mm, rtol=1e-6, atol=1e-6)
        # detections: the GT visible boxes of the instances >= 10 % visible, in GT order
        dets = by["/detections"][1].detections
        want = [(g, e) for g, e in enumerate(info[str(im)]) if e["visib_fract"] >= 0.1
                and e["px_count_visib"] > 0]
        assert len(dets) == len(want) and len(dets) >= 1
        for k, (d, (g, e)) in enumerate(zip(dets, want)):
            x, y, bw, bh = e["bbox_visib"]
            assert d.id == f"0/{im}/{k}"
            assert d.results[0].hypothesis.class_id == str(gt[str(im)][g]["obj_id"])
            assert d.results[0].hypothesis.score == 1.0
            assert d.bbox.center.position.x == pytest.approx(x + bw / 2, abs=1e-9)
            assert d.bbox.center.position.y == pytest.approx(y + bh / 2, abs=1e-9)
            assert (d.bbox.size_x, d.bbox.size_y) == (pytest.approx(bw), pytest.approx(bh))
        # ground truth: every instance, pose in metres, score = visible fraction
        gts = by["/ground_truth/detections"][1].detections
        assert len(gts) == len(gt[str(im)])
        for g, (d, e, inf) in enumerate(zip(gts, gt[str(im)], info[str(im)])):
            r = d.results[0]
            assert d.id == str(g) and r.hypothesis.class_id == str(e["obj_id"])
            assert r.hypothesis.score == pytest.approx(inf["visib_fract"], abs=0)
            p, q = r.pose.pose.position, r.pose.pose.orientation
            np.testing.assert_allclose([p.x, p.y, p.z], np.array(e["cam_t_m2c"]) / 1000.0,
                                       atol=1e-12)
            # quaternion -> matrix written out by hand (independent of scipy)
            x_, y_, z_, w_ = q.x, q.y, q.z, q.w
            R = np.array([[1 - 2 * (y_ * y_ + z_ * z_), 2 * (x_ * y_ - z_ * w_),
                           2 * (x_ * z_ + y_ * w_)],
                          [2 * (x_ * y_ + z_ * w_), 1 - 2 * (x_ * x_ + z_ * z_),
                           2 * (y_ * z_ - x_ * w_)],
                          [2 * (x_ * z_ - y_ * w_), 2 * (y_ * z_ + x_ * w_),
                           1 - 2 * (x_ * x_ + y_ * y_)]])
            np.testing.assert_allclose(R, np.array(e["cam_R_m2c"]).reshape(3, 3), atol=1e-9)
            mi = models[str(e["obj_id"])]
            np.testing.assert_allclose([d.bbox.size.x, d.bbox.size.y, d.bbox.size.z],
                                       np.array([mi["size_x"], mi["size_y"], mi["size_z"]])
                                       / 1000.0, atol=1e-6)


def test_from_bop_cli_and_info(tiny_scenes, tmp_path, capsys):
    from surfemb_core.cli import main

    root, split = tiny_scenes
    topics = tmp_path / "topics.yaml"
    topics.write_text("image: /cam/rgb\ncamera_info: /cam/info\ndetections: /det\n"
                      "frame_id: my_optical\n")
    out = tmp_path / "b"
    assert main(["bag", "from-bop", "--dataset", str(root), "--split", split, "--out",
                 str(out), "--gt-boxes", "--rate", "5", "--max-images", "2", "--topics",
                 str(topics), "--no-progress"]) == 0
    assert "2 frames" in capsys.readouterr().out
    assert main(["bag", "info", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    names = {t["name"]: t for t in d["topics"]}
    # no --depth: no depth topic; the default ground-truth topic name is kept
    assert set(names) == {"/cam/rgb", "/cam/info", "/det", "/ground_truth/detections"}
    assert all(t["count"] == 2 for t in names.values())
    assert d["ground_truth"] is True and d["duration_s"] == pytest.approx(0.2)
    assert main(["bag", "info", str(out)]) == 0
    text = capsys.readouterr().out
    assert "ground truth: yes" in text and "/cam/rgb" in text and "best_effort" in text
    # the bare MCAP file of the bag (read with mcap, not rosbags): same topics and counts
    assert main(["bag", "info", str(out / "b.mcap"), "--json"]) == 0
    bare = json.loads(capsys.readouterr().out)
    assert bare["kind"] == "mcap" and bare["messages"] == d["messages"] == 8
    assert {t["name"]: t["count"] for t in bare["topics"]} == {
        t["name"]: t["count"] for t in d["topics"]}
    from surfemb_ros.bag.frames import read_frames
    from surfemb_ros.bag.io import open_bag
    from surfemb_ros.bag.topics import load_topic_map

    fs = read_frames(open_bag(out / "b.mcap"), load_topic_map(topics))
    assert len(fs.frames) == 2 and fs.has_ground_truth
    # the output folder exists: refused in one line
    assert main(["bag", "from-bop", "--dataset", str(root), "--out", str(out),
                 "--gt-boxes", "--no-progress"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "exists" in err
