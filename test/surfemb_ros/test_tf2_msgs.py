"""interfaces/tf2_msgs: TFMessage as in ROS 2 (geometry_msgs/TransformStamped[] transforms)."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def test_msg_file_is_the_ros_definition():
    lines = [ln.split("#", 1)[0].strip() for ln in
             (REPO / "interfaces" / "tf2_msgs" / "msg" / "TFMessage.msg").read_text().splitlines()]
    assert [ln for ln in lines if ln] == ["geometry_msgs/TransformStamped[] transforms"]


@pytest.mark.ros
def test_built_tfmessage_layout_and_round_trip():
    tf2 = pytest.importorskip("tf2_msgs.msg", reason="tf2_msgs not built (bash scripts/setup.sh)")
    from geometry_msgs.msg import TransformStamped
    from rclpy.serialization import deserialize_message, serialize_message

    assert tf2.TFMessage.get_fields_and_field_types() == {
        "transforms": "sequence<geometry_msgs/TransformStamped>"}
    t = TransformStamped(child_frame_id="mug_0")
    t.header.frame_id = "cam"
    t.transform.translation.z = 0.5
    t.transform.rotation.w = 1.0
    msg = tf2.TFMessage(transforms=[t])
    assert deserialize_message(serialize_message(msg), tf2.TFMessage) == msg
