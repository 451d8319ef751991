"""The ``surfemb_node`` console script with the shipped config/surfemb_node.yaml: autostart,
the embedded demo objects and checkpoint, answers over DDS from another process."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs not built (bash scripts/setup.sh)")

pytestmark = [pytest.mark.ros]
REPO = Path(__file__).resolve().parents[2]


def _script() -> str:
    exe = Path(sys.executable).parent / "surfemb_node"
    if exe.is_file():
        return str(exe)
    found = shutil.which("surfemb_node")
    if found is None:
        pytest.skip("the surfemb_node console script is not installed (bash scripts/setup.sh)")
    return found


def test_an_unknown_executor_is_refused_by_name(tmp_path):
    """``-p executor:=...`` other than events / single: exit status 2 and a message that names
    the parameter and the value, before anything is loaded."""
    proc = subprocess.run([_script(), "--ros-args", "-r", f"__ns:=/ex{os.getpid()}",
                           "-p", "executor:=multi"], capture_output=True, text=True,
                          timeout=60, cwd=tmp_path, env=dict(os.environ))
    assert proc.returncode == 2, proc.stdout + proc.stderr
    assert "executor: 'multi' is not one of events, single" in proc.stdout + proc.stderr


# about a minute on a loaded 2-core machine (checkpoint, surface samples, keys, one frame)
@pytest.mark.slow
def test_console_script_serves_the_demo_objects_with_the_shipped_params(ros_context, tmp_path):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import CameraInfo, Image
    from vision_msgs.msg import Detection2DArray, Detection3DArray

    from surfemb_core.geometry.pose import Pose
    from surfemb_core.objects.model import load_objects_config
    from surfemb_core.pipeline import synthetic_frame
    from surfemb_ros.testing import frame_messages

    ns = f"/cs{os.getpid()}"
    # the shipped file, plus cheap overrides for a test (fewer surface samples, small crops)
    cmd = [_script(), "--ros-args", "-r", f"__ns:={ns}", "--params-file",
           str(REPO / "config" / "surfemb_node.yaml"),
           "-p", "n_surface_samples:=800", "-p", f"cache_dir:={tmp_path}",
           "-p", "crop_res:=64", "-p", "estimator.n_samples:=300",
           "-p", "estimator.max_scored:=60", "-p", "estimator.refine_max_iter:=5",
           "-p", "top_k:=0", "-p", "covariance:=false", "-p", "score_threshold:=0.0"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=tmp_path)
    node = rclpy.create_node("console_script_driver", context=ros_context, namespace=ns)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(node)
    got = []
    try:
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE)
        pubs = {"image": node.create_publisher(Image, "image", qos),
                "camera_info": node.create_publisher(CameraInfo, "camera_info", qos),
                "detections": node.create_publisher(Detection2DArray, "detections", qos),
                "depth": node.create_publisher(Image, "depth", qos)}
        node.create_subscription(Detection3DArray, f"{ns}/surfemb_node/detections",
                                 got.append, qos)
        objs = load_objects_config(REPO / "config" / "objects_demo.yaml").objects
        from scipy.spatial.transform import Rotation

        truth = {1: Pose(Rotation.from_euler("xyz", [0.3, 0.2, 0.1]).as_matrix(),
                         [0.0, 0.0, 600.0])}
        K = np.array([[420.0, 0, 128], [0, 420, 96], [0, 0, 1]])
        fr, _ = synthetic_frame(objs, truth, K, 256, 192)
        msgs = frame_messages(fr, 77, 0, class_ids={1: "mug"})
        deadline = time.monotonic() + 150
        sent = 0
        while not got and time.monotonic() < deadline and proc.poll() is None:
            if all(p.get_subscription_count() > 0 for p in pubs.values()) and (
                    time.monotonic() - sent > 2.0):
                for topic, m in msgs.all():
                    pubs[topic].publish(m)
                sent = time.monotonic()
            ex.spin_once(timeout_sec=0.1)
    finally:
        ex.shutdown()
        node.destroy_node()
        proc.terminate()
        try:
            out, _ = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            out, _ = proc.communicate()
    assert got, f"no Detection3DArray from the console script; its output:\n{out}"
    det = got[0]
    assert det.header.stamp.sec == 77 and det.header.frame_id == "camera_color_optical_frame"
    assert "serving ['mug', 'power_drill', 'can']" in out
    assert len(det.detections) <= 1 and all(d.id == "det0" for d in det.detections)
