"""A bag recorded by another tool replays with a topic mapping.

The bag is written here with ``rosbags`` directly (its own writer, typestore and CDR
serialiser; not the project's writer nor rclpy): renamed topics, ``bgr8`` colour images,
detections whose class ids are object names, another frame id, no depth and no ground truth.
Replayed over DDS through the node with a ``--topics`` YAML, it must give the same poses as
the project's own bag of the same frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")

START_NS = 1_700_000_000 * 10**9


def _write_foreign_bag(path: Path, root: Path, split: str) -> None:
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.eval.infer import gt_detections

    store = get_typestore(Stores.ROS2_JAZZY)
    iface = Path(__file__).resolve().parents[3] / "interfaces" / "vision_msgs" / "msg"
    types = {}
    for f in iface.glob("*.msg"):
        types.update(get_types_from_msg(f.read_text(), f"vision_msgs/msg/{f.stem}"))
    store.register(types)
    T = store.types
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    Image, CameraInfo = T["sensor_msgs/msg/Image"], T["sensor_msgs/msg/CameraInfo"]
    RoI = T["sensor_msgs/msg/RegionOfInterest"]
    D2A, D2 = T["vision_msgs/msg/Detection2DArray"], T["vision_msgs/msg/Detection2D"]
    BB2, P2, Pt2 = (T["vision_msgs/msg/BoundingBox2D"], T["vision_msgs/msg/Pose2D"],
                    T["vision_msgs/msg/Point2D"])
    OHP, OH = T["vision_msgs/msg/ObjectHypothesisWithPose"], T["vision_msgs/msg/ObjectHypothesis"]
    PWC, Pose = T["geometry_msgs/msg/PoseWithCovariance"], T["geometry_msgs/msg/Pose"]
    Point, Quat = T["geometry_msgs/msg/Point"], T["geometry_msgs/msg/Quaternion"]
    names = {1: "mug", 2: "power_drill", 3: "can"}
    sp = BopSplit(root, split)
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_img = w.add_connection("/rs/color/image", "sensor_msgs/msg/Image", typestore=store)
        c_info = w.add_connection("/rs/color/info", "sensor_msgs/msg/CameraInfo",
                                  typestore=store)
        c_det = w.add_connection("/yolo/dets", "vision_msgs/msg/Detection2DArray",
                                 typestore=store)
        for i, (s, im) in enumerate(sorted(sp.images())):
            t = START_NS + i * 10**8
            hdr = Header(stamp=Time(sec=t // 10**9, nanosec=t % 10**9), frame_id="rs_optical")
            bgr = np.ascontiguousarray(sp.rgb(s, im)[:, :, ::-1])
            h, wd = bgr.shape[:2]
            img = Image(header=hdr, height=h, width=wd, encoding="bgr8", is_bigendian=0,
                        step=3 * wd, data=bgr.reshape(-1))
            K = sp.camera(s, im).K
            P = np.zeros((3, 4))
            P[:, :3] = K
            info = CameraInfo(header=hdr, height=h, width=wd, distortion_model="plumb_bob",
                              d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1),
                              p=P.reshape(-1), binning_x=0, binning_y=0,
                              roi=RoI(x_offset=0, y_offset=0, height=0, width=0,
                                      do_rectify=False))
            dets = []
            for k, d in enumerate(gt_detections(sp, s, im)):
                x1, y1, x2, y2 = d.box_xyxy
                hyp = OHP(hypothesis=OH(class_id=names[d.obj_id], score=0.9),
                          pose=PWC(pose=Pose(position=Point(x=0.0, y=0.0, z=0.0),
                                             orientation=Quat(x=0.0, y=0.0, z=0.0, w=1.0)),
                                   covariance=np.zeros(36)))
                dets.append(D2(header=hdr, results=[hyp], id=f"yolo{k}",
                               bbox=BB2(center=P2(position=Pt2(x=(x1 + x2) / 2,
                                                               y=(y1 + y2) / 2), theta=0.0),
                                        size_x=x2 - x1, size_y=y2 - y1)))
            w.write(c_info, t + 1000, store.serialize_cdr(info, "sensor_msgs/msg/CameraInfo"))
            w.write(c_img, t + 2000, store.serialize_cdr(img, "sensor_msgs/msg/Image"))
            w.write(c_det, t + 5_000_000,
                    store.serialize_cdr(D2A(header=hdr, detections=dets),
                                        "vision_msgs/msg/Detection2DArray"))


def test_foreign_bag_replays_with_topic_mapping(tiny_scenes, tiny_bag, oracle_factory,
                                                tmp_path, fast_params):
    from surfemb_core.bop.results import read_results_csv
    from surfemb_ros.bag.frames import read_frames
    from surfemb_ros.bag.io import open_bag
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag
    from surfemb_ros.bag.topics import TopicMap, load_topic_map

    root, split = tiny_scenes
    foreign = tmp_path / "foreign"
    _write_foreign_bag(foreign, root, split)
    mapping = tmp_path / "topics.yaml"
    mapping.write_text("image: /rs/color/image\ncamera_info: /rs/color/info\n"
                       "detections: /yolo/dets\ndepth: ''\nground_truth: null\n")
    topics = load_topic_map(mapping)
    # without the mapping, the default names are not there: one clear line
    from surfemb_ros.bag.io import BagError

    with pytest.raises(BagError, match=r"no topic /camera/color/image_raw \(image\).*"
                                       r"/rs/color/image.*--topics"):
        read_frames(open_bag(foreign), TopicMap())
    fs = read_frames(open_bag(foreign), topics)
    assert len(fs.frames) == 3 and not fs.has_ground_truth and not fs.has_depth
    assert [f.key for f in fs.frames] == [(0, 0), (0, 1), (0, 2)]  # numbered in stamp order
    s = replay_bag(ReplayConfig(bag=foreign, out=tmp_path / "foreign_out", topics=topics,
                                params=fast_params), pipeline_factory=oracle_factory)
    assert s.processed == 3 and s.eval is None and not (tmp_path / "foreign_out" /
                                                        "eval.json").exists()
    ref = replay_bag(ReplayConfig(bag=tiny_bag, out=tmp_path / "ref", mode="offline",
                                  params=fast_params), pipeline_factory=oracle_factory)
    assert ref.processed == 3

    def key(r):
        return (r.scene_id, r.im_id, r.obj_id, -r.score)

    a = sorted(read_results_csv(tmp_path / "foreign_out" / "results.csv"), key=key)
    b = sorted(read_results_csv(tmp_path / "ref" / "results.csv"), key=key)
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert key(x) == key(y)
        np.testing.assert_array_equal(x.pose.t_cam_obj, y.pose.t_cam_obj)
        np.testing.assert_array_equal(x.pose.R_cam_obj, y.pose.R_cam_obj)
    # the node's outputs carry the foreign frame id and stamps
    out = open_bag(tmp_path / "foreign_out" / "bag")
    from surfemb_ros.bag.types import deserialize

    dets = [deserialize(m.data, m.msgtype) for m in out.messages(["/surfemb_node/detections"])]
    assert [d.header.frame_id for d in dets] == ["rs_optical"] * 3
    assert {d.id for a_ in dets for d in a_.detections} <= {f"yolo{k}" for k in range(5)}
    assert {"/rs/color/image", "/rs/color/info", "/yolo/dets"} <= set(out.topics)
