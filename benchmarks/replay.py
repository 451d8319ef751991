"""Benchmark of ``surfemb bag replay``: a 100-frame bag offline and through the node over DDS.

The bag: ``--frames`` (100) frames of the three demo objects rendered by the core's renderer
(``surfemb_core.pipeline.synthetic_frame``, 256 x 192, colour + 16UC1 depth + camera info +
the visible boxes as detections), the objects moving a little from frame to frame, written
with the project's ``BagWriter`` at 30 Hz. The pipeline is the oracle test seam
(``surfemb_ros.testing.OracleFactory``: no trained network) with a cheap estimator setting, so
the per-frame core time is small and the node path's own cost shows.

Runs (same bag, same settings, fresh output each):

* ``offline``: ``replay --offline`` (decode + ``FramePipeline.process`` + output messages,
  no DDS);
* ``dds``: ``replay`` (player -> ``surfemb_node`` -> recorder over DDS on loopback, each
  frame waited for).

Reported: frames/s of each, and the node path's overhead = DDS seconds per frame - offline
seconds per frame (absolute, ms, and relative to offline), with the load average, since the
machine is shared. The last line of output is JSON. Usage::

    nice -n 19 python -m benchmarks.replay [--frames 100] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 10))

import numpy as np  # noqa: E402

W, H = 256, 192
K = np.array([[420.0, 0.0, 128.0], [0.0, 420.0, 96.0], [0.0, 0.0, 1.0]])
PARAMS = {
    "crop_res": 64, "top_k": 0, "covariance": False, "use_depth": False,
    "estimator.n_samples": 400, "estimator.max_scored": 80, "estimator.refine_max_iter": 8,
    "estimator.min_score_points": 400, "estimator.refine_max_points": 1000,
    "estimator.refine_norm_keys": 512, "estimator.background_norm_keys": 512,
    "n_surface_samples": 1500,
}


def _loadavg() -> list[float]:
    return [float(x) for x in open("/proc/loadavg").read().split()[:3]]


def write_bag(path: Path, n: int) -> dict:
    """Render ``n`` frames and write them as a bag; returns rgb sha1 -> true poses."""
    import hashlib

    from scipy.spatial.transform import Rotation

    from surfemb_core.geometry.pose import Pose
    from surfemb_core.objects.model import load_objects_config
    from surfemb_core.pipeline import default_objects_file, synthetic_frame
    from surfemb_ros.bag.io import BagWriter
    from surfemb_ros.bag.topics import ROLE_TYPES, TopicMap
    from surfemb_ros.testing import frame_messages

    objects = load_objects_config(default_objects_file()).objects
    topics = TopicMap()
    truth_by_hash = {}
    with BagWriter(path) as w:
        for role, t in topics.roles().items():
            if role != "ground_truth":
                w.add_topic(t, ROLE_TYPES[role], qos="sensor")
        for i in range(n):
            a = 0.02 * i

            def R(*e):
                return Rotation.from_euler("xyz", e).as_matrix()

            truth = {1: Pose(R(0.3 + a, 0.2, 0.1), [-60.0 + i * 0.3, 5.0, 650.0]),
                     2: Pose(R(1.2, 0.3 + a, -0.4), [10.0, 40.0 - i * 0.2, 800.0]),
                     3: Pose(R(0.5, -0.2, 0.1 + a), [60.0, -30.0, 700.0 + i])}
            frame, _ = synthetic_frame(objects, truth, K, W, H)
            truth_by_hash[hashlib.sha1(frame.rgb.tobytes()).hexdigest()] = truth
            stamp = 1_700_000_000 * 10**9 + int(round(i * 1e9 / 30.0))
            msgs = frame_messages(frame, stamp // 10**9, stamp % 10**9)
            for role, m in msgs.all():
                w.write(getattr(topics, role), m, stamp)
    return truth_by_hash


def main(argv=None) -> int:
    import hashlib

    import torch

    from surfemb_ros.bag.replay import ReplayConfig, replay_bag
    from surfemb_ros.testing import OracleFactory

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp(prefix="surfemb_bench_replay_"))
    try:
        t = time.perf_counter()
        truth = write_bag(tmp / "bag", args.frames)
        t_bag = time.perf_counter() - t

        def lookup(frame):
            return truth.get(hashlib.sha1(frame.rgb.tobytes()).hexdigest(), {})

        factory = OracleFactory(truth=lookup)
        res = {}
        for mode in ("offline", "dds"):
            load0 = _loadavg()
            s = replay_bag(ReplayConfig(bag=tmp / "bag", out=tmp / mode, mode=mode,
                                        params=PARAMS), pipeline_factory=factory)
            res[mode] = {"frames": s.processed, "wall_s": round(s.wall_s, 3),
                         "frames_per_s": round(s.fps, 3), "poses": s.poses,
                         "loadavg_before": load0, "loadavg_after": _loadavg()}
            print(f"{mode}: {s.processed} frames in {s.wall_s:.1f} s = {s.fps:.2f} frames/s, "
                  f"{s.poses} poses (load {load0[0]:.2f})", flush=True)
        off_s = res["offline"]["wall_s"] / max(1, res["offline"]["frames"])
        dds_s = res["dds"]["wall_s"] / max(1, res["dds"]["frames"])
        out = {
            "benchmark": "replay", "frames": args.frames, "image": f"{W}x{H}",
            "detections_per_frame": 3, "bag_write_s": round(t_bag, 2),
            "offline_frames_per_s": res["offline"]["frames_per_s"],
            "dds_frames_per_s": res["dds"]["frames_per_s"],
            "node_overhead_ms_per_frame": round((dds_s - off_s) * 1000.0, 2),
            "node_overhead_relative": round(dds_s / off_s - 1.0, 3) if off_s > 0 else None,
            "runs": res, "torch_threads": args.threads, "loadavg": _loadavg(),
            "cpus": os.cpu_count(),
        }
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    line = json.dumps(out)
    if args.out is not None:
        args.out.write_text(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
