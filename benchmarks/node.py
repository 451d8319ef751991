"""Benchmark of surfemb_node over DDS: latency, node overhead, and a soak run.

Default run: frames with 1 and with 10 detections are published by a driver node to a running
``surfemb_node`` (same process, one rclpy context, one executor thread of the kind the
console script uses: ``--executor events``, rclpy's EventsExecutor, its default, or ``single``;
loopback DDS), one frame at a time (each waits for its ``~/detections``; the waiting
thread sleeps on a condition, it does not poll). Per frame (``time.perf_counter``):

The driver stands for the nodes around ``surfemb_node``: it serialises the frame's four
messages before the frame (image 256 x 192 rgb8, depth 16UC1, camera info, detections; timed
apart as ``upstream_serialise``), publishes the bytes, and subscribes to ``~/detections`` as
bytes (``raw``), deserialising them after their arrival is stamped (``downstream_deserialise``).
Those two are the neighbours' own costs (rclpy's, in Python; a C++ driver or planner takes
microseconds), so they are reported beside the node's overhead, not in it, and
``overhead_python_endpoints`` = overhead + both is the figure for Python neighbours.

* latency = the bytes of ``~/detections`` arrive in the driver's callback - start of the
  driver's ``publish`` of the frame's four serialised messages;
* core = ``FramePipeline.process``'s own wall time (``FrameResult.timings["total"]``);
* overhead = latency - core, split exactly (per frame the three parts add up to it):
  ``dds_in`` (driver publish start -> the node's subscription callback that completes the
  frame hands it over: the DDS writes (``driver_publish``), transport, the executor taking
  the four messages, the node reading them, the synchroniser),
  ``node_internal`` (hand-over -> ``publish`` of ``~/detections`` returned, minus core: the
  wake-up of the inference thread, message -> numpy conversion, the pipeline call's own
  bookkeeping, building and serialising ``~/detections``), ``dds_out`` (that ``publish``
  returned -> the driver's callback got the bytes: transport, executor);
* ``node_internal_all_outputs``: hand-over -> every output published, minus core (the
  outputs after ``~/detections`` do not delay it, but they cost the node CPU).

Wall-clock figures on a shared machine include waiting for a CPU (and for the GIL), so the
CPU time is reported too: ``node_cpu`` (the node's own code up to ``~/detections``, per
thread: input callbacks, conversion, building and publishing ``~/detections``; not rclpy's
executor) and ``process_cpu_overhead`` (CPU of the whole benchmark process from the driver's
publish to the driver's callback, every thread, minus the core's own CPU and minus the
process's idle background CPU rate (measured for 3 s before the frames:
``process_idle_cpu_ms_per_s``) times the frame's latency). It also holds the CPU of any
helper threads the core itself starts (OpenBLAS), which ``cpu_core`` (the inference thread's
CPU) does not, so it is an upper bound of the CPU around the core.

``--outputs detections`` (a downstream node takes ``~/detections`` only: the node builds the
other outputs only while they have subscribers), ``all`` (poses, pose topics, markers, /tf and
/diagnostics subscribed too; not the overlay image), ``both`` (default, one after the other).

The pipeline is the oracle test seam (``surfemb_ros.testing.OracleFactory``: no trained network,
so the core's time is the estimator's), small crops and a cheap estimator setting.

``--soak``: ``--frames`` (10,000) frames at ``--rate`` Hz (30) with 1 detection and a cheaper
setting; the node serves the newest frame (the others are dropped, as designed). Reports the
node process's RSS growth after a warm-up and the drift of the latency (median of the last
10 % of served frames - median of the first 10 %).

The last line of output is JSON. Usage::

    python -m benchmarks.node [--repeats 10] [--outputs both] [--out FILE]
    nice -n 19 python -m benchmarks.node --soak [--frames 10000] [--rate 30]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 10))

import numpy as np  # noqa: E402


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _loadavg() -> list[float]:
    return [float(x) for x in open("/proc/loadavg").read().split()[:3]]


def _truth():
    from scipy.spatial.transform import Rotation

    from surfemb_core.geometry.pose import Pose

    def R(*a):
        return Rotation.from_euler("xyz", a).as_matrix()

    return {1: Pose(R(0.3, 0.2, 0.1), [-60.0, 5.0, 650.0]),
            2: Pose(R(1.2, 0.3, -0.4), [10.0, 40.0, 800.0]),
            3: Pose(R(0.5, -0.2, 0.1), [60.0, -30.0, 700.0])}


K = np.array([[420.0, 0.0, 128.0], [0.0, 420.0, 96.0], [0.0, 0.0, 1.0]])
W, H = 256, 192

BENCH_PARAMS = {
    "crop_res": 64, "top_k": 2, "covariance": True, "max_instances_per_class": 10,
    "estimator.n_samples": 400, "estimator.max_scored": 80, "estimator.sampling_chunk": 200,
    "estimator.refine_max_iter": 8, "estimator.min_score_points": 400,
    "estimator.refine_max_points": 1000, "estimator.refine_norm_keys": 512,
    "estimator.background_norm_keys": 512, "require_depth": True, "diagnostics_period": 1.0,
}
SOAK_PARAMS = dict(BENCH_PARAMS, **{
    "crop_res": 32, "top_k": 0, "covariance": False, "estimator.n_samples": 100,
    "estimator.max_scored": 20, "estimator.sampling_chunk": 100, "estimator.refine_max_iter": 3,
    "estimator.min_score_points": 100, "estimator.refine_max_points": 200,
    "estimator.refine_norm_keys": 128, "estimator.background_norm_keys": 128,
    "estimator.downsample": 2, "sync_queue_size": 5, "warn_throttle": 60.0,
})


def _frames(objects, n_dets: int):
    """A rendered frame of the three demo objects with ``n_dets`` detections."""
    from dataclasses import replace

    from surfemb_core.pipeline import BoxDetection, synthetic_frame

    fr, _ = synthetic_frame(objects, _truth(), K, W, H)
    dets = list(fr.detections)
    out = []
    for i in range(n_dets):
        d = dets[i % len(dets)]
        j = i // len(dets)  # repeated instances: the box shifted by a pixel or two
        out.append(BoxDetection(d.obj_id, d.box_xyxy + [j, -j, j, -j], d.score, f"det{i}"))
    return replace(fr, detections=tuple(out))


def _graph(params, outputs: str = "detections", executor: str = "events"):
    from surfemb_ros.testing import NodeGraph, OracleFactory

    # one executor thread of the console script's kind (default: rclpy's EventsExecutor;
    # inference has its own thread).
    # outputs="detections": a downstream node takes ~/detections only (the node builds the
    # outputs nobody subscribes to only for viewers); "all": every output is subscribed
    # (poses, pose topics, markers, /tf, /diagnostics; the overlay image is not).
    pose_topics = ("mug", "power_drill", "can") if outputs == "all" else ()
    g = NodeGraph(OracleFactory(_truth()), params, namespace="/bench", executor=executor,
                  record=("detections",) if outputs == "detections" else None,
                  pose_topics=pose_topics, raw_outputs=("detections",))
    assert g.change_state(label="configure").success, "configure failed"
    assert g.change_state(label="activate").success, "activate failed"
    assert g.wait_connected(), "driver and node did not connect"
    if outputs == "all":  # every output matched before the first frame
        pubs = list(g.node._pubs.values()) + list(g.node._pose_pubs.values())
        assert g.wait_for(lambda: all(p.get_subscription_count() > 0 for k, p in
                                      zip(g.node._pubs, pubs) if k != "overlay"), 20)
    return g


def _stamp(msgs, sec: int, nanosec: int = 0) -> None:
    for _, m in msgs.all():
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec


def _ms(x) -> float:
    return round(1e3 * float(x), 2)


def latency(repeats: int, counts=(1, 10), outputs: str = "detections",
            executor: str = "events") -> dict:
    """Per detection count: latency, core, overhead and where the overhead goes (see
    ``main``'s docstring of the JSON keys)."""
    from rclpy.serialization import deserialize_message, serialize_message
    from vision_msgs.msg import Detection3DArray

    from surfemb_ros.testing import frame_messages

    g = _graph(BENCH_PARAMS, outputs, executor)
    out = {}
    try:
        # the process's background CPU while idle (executor time-outs, middleware threads)
        time.sleep(0.5)
        c0, t0 = time.process_time(), time.perf_counter()
        time.sleep(3.0)
        idle_cpu = (time.process_time() - c0) / (time.perf_counter() - t0)  # s per s
        objects = g.node.pipeline.objects
        sec = 100
        for n in counts:
            msgs = frame_messages(_frames(objects, n), sec)
            rows = []
            for r in range(repeats + 1):  # the first is a warm-up
                sec += 1
                _stamp(msgs, sec)
                # the upstream nodes' serialisation, timed apart from the frame (a C++
                # driver and detector do it in microseconds; rclpy's is reported beside)
                t_ser = time.perf_counter()
                wire = [(topic, serialize_message(m)) for topic, m in msgs.all()]
                ser = time.perf_counter() - t_ser
                k = g.count("detections")
                c_pub = time.process_time()
                t_pub = g.publish(wire)
                t_pub_end = t_pub + g.last_publish_s
                assert g.wait_count("detections", k + 1, 300), "no ~/detections"
                t_recv, raw = g.received["detections"][k]  # the bytes' arrival
                c_recv = time.process_time()  # (a little after t_recv: the wake-up)
                t_de = time.perf_counter()
                deserialize_message(raw, Detection3DArray)  # a Python consumer's next step
                deser = time.perf_counter() - t_de
                assert g.wait_for(lambda s=sec: g.node.latencies and
                                  g.node.latencies[-1].stamp_ns == s * 10**9, 10)
                ft = g.node.latencies[-1]
                st = ft.stages
                if r == 0:
                    continue
                lat = t_recv - t_pub
                rows.append({
                    "latency": lat, "core": ft.core_s, "overhead": lat - ft.core_s,
                    "driver_publish": t_pub_end - t_pub,
                    "upstream_serialise": ser,
                    "downstream_deserialise": deser,
                    "overhead_python_endpoints": lat - ft.core_s + ser + deser,
                    "dds_in": ft.t_in - t_pub,
                    "node_to_detections": ft.t_detections - ft.t_in - ft.core_s,
                    "node_all_outputs": ft.latency_s - ft.core_s,
                    "dds_out": t_recv - ft.t_detections,
                    # CPU: the node's own code up to ~/detections, and the whole process's
                    # (driver, middleware threads, executor, node) beside the core's
                    "node_cpu": st["cpu_inputs"] + st["cpu_convert"] + st["cpu_detections_out"],
                    "process_cpu_overhead": (c_recv - c_pub) - st["cpu_core"]
                    - idle_cpu * (t_recv - t_pub),
                    **{f"stage_{k}": v for k, v in ft.stages.items()},
                })
            med = {k: _ms(np.median([r_[k] for r_ in rows])) for k in rows[0]}
            p90 = {k: _ms(np.percentile([r_[k] for r_ in rows], 90)) for k in
                   ("latency", "overhead", "node_to_detections", "dds_in", "dds_out")}
            out[str(n)] = {
                "latency_ms_median": med["latency"],
                "latency_ms_p90": p90["latency"],
                "core_ms_median": med["core"],
                "overhead_ms_median": med["overhead"],
                "overhead_ms_p90": p90["overhead"],
                "overhead_ms_min": _ms(min(r_["overhead"] for r_ in rows)),
                "upstream_serialise_ms_median": med["upstream_serialise"],
                "downstream_deserialise_ms_median": med["downstream_deserialise"],
                "overhead_python_endpoints_ms_median": med["overhead_python_endpoints"],
                "node_internal_overhead_ms_median": med["node_to_detections"],
                "node_internal_all_outputs_ms_median": med["node_all_outputs"],
                "dds_in_ms_median": med["dds_in"],
                "driver_publish_ms_median": med["driver_publish"],
                "dds_out_ms_median": med["dds_out"],
                "node_cpu_ms_median": med["node_cpu"],
                "process_cpu_overhead_ms_median": med["process_cpu_overhead"],
                "process_idle_cpu_ms_per_s": _ms(idle_cpu),
                "p90_ms": p90,
                "node_stage_ms_median": {k[6:]: v for k, v in med.items()
                                         if k.startswith("stage_")},
                "poses_per_frame": len(g.messages("detections")[-1].detections),
                "repeats": repeats,
            }
            o = out[str(n)]
            print(f"{n:2d} detection(s), subscribed: {outputs}: latency "
                  f"{o['latency_ms_median']:.1f} ms, core {o['core_ms_median']:.1f} ms, "
                  f"overhead {o['overhead_ms_median']:.2f} ms (p90 {o['overhead_ms_p90']:.2f}) ="
                  f" in {o['dds_in_ms_median']:.2f} (driver publish "
                  f"{o['driver_publish_ms_median']:.2f}) + node "
                  f"{o['node_internal_overhead_ms_median']:.2f} + out "
                  f"{o['dds_out_ms_median']:.2f}; with rclpy (de)serialisation at both ends "
                  f"{o['overhead_python_endpoints_ms_median']:.2f} (upstream "
                  f"{o['upstream_serialise_ms_median']:.2f}, downstream "
                  f"{o['downstream_deserialise_ms_median']:.2f}); node with every output "
                  f"{o['node_internal_all_outputs_ms_median']:.2f}; CPU: node "
                  f"{o['node_cpu_ms_median']:.2f}, process beside the core "
                  f"{o['process_cpu_overhead_ms_median']:.2f}; stages "
                  f"{o['node_stage_ms_median']}", flush=True)
    finally:
        g.close()
    return out


def soak(frames: int, rate: float, warmup: int, executor: str = "events") -> dict:
    from surfemb_ros.testing import frame_messages

    g = _graph(SOAK_PARAMS, executor=executor)
    try:
        objects = g.node.pipeline.objects
        base = [frame_messages(_frames(objects, 1), 0) for _ in range(1)]
        t0 = time.perf_counter()
        rss0 = None
        samples, loads = [], []
        for i in range(frames):
            target = t0 + i / rate
            now = time.perf_counter()
            if target > now:
                time.sleep(target - now)
            m = base[i % len(base)]
            _stamp(m, 1000 + i // 1000, (i % 1000) * 1_000_000)
            g.publish(m)
            if i == warmup:
                rss0 = _rss_mb()
            if i % 500 == 0:
                samples.append((i, round(_rss_mb(), 1)))
                loads.append(round(_loadavg()[0], 2))
                print(f"frame {i}: RSS {samples[-1][1]:.1f} MB, served "
                      f"{g.node.counters['frames_processed']}, dropped "
                      f"{g.node.counters['frames_dropped']}", flush=True)
        g.wait_for(g.node.idle, 60)
        wall = time.perf_counter() - t0
        rss1 = _rss_mb()
        lat = [x.latency_s for x in g.node.latencies]
        n10 = max(1, len(lat) // 10)
        first, last = np.median(lat[:n10]) * 1e3, np.median(lat[-n10:]) * 1e3
        c = g.node.counters
        return {
            "frames_published": frames,
            "rate_hz": rate,
            "wall_s": round(wall, 1),
            "frames_received_by_node": int(c["received_image"]),
            "frames_served": int(c["frames_processed"]),
            "frames_dropped_newest_wins": int(c["frames_dropped"]),
            "frames_skipped": int(c["frames_skipped"]),
            "errors": int(c["errors"]),
            "rss_mb_after_warmup": round(rss0, 1),
            "rss_mb_end": round(rss1, 1),
            "rss_growth_mb": round(rss1 - rss0, 1),
            "rss_samples": samples,
            "latency_ms_first_10pct": round(float(first), 2),
            "latency_ms_last_10pct": round(float(last), 2),
            "latency_drift_ms": round(float(last - first), 2),
            # served frames in ten equal groups, in order: where a drift happens
            "latency_ms_median_by_tenth": [round(float(np.median(c)) * 1e3, 2) for c in
                                           np.array_split(np.asarray(lat), 10) if len(c)],
            "loadavg_by_500_frames": loads,
        }
    finally:
        g.close()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10, help="frames per detection count")
    ap.add_argument("--dets", default="1,10", help="detection counts, comma-separated")
    ap.add_argument("--outputs", choices=("detections", "all", "both"), default="both",
                    help="outputs the driver subscribes to: ~/detections only, all, or both "
                         "runs one after the other")
    ap.add_argument("--executor", choices=("events", "single"), default="events",
                    help="the node's executor (the console script's `executor` parameter; "
                         "default events)")
    ap.add_argument("--soak", action="store_true", help="the soak run instead")
    ap.add_argument("--frames", type=int, default=10_000, help="soak: frames to publish")
    ap.add_argument("--rate", type=float, default=30.0, help="soak: publishing rate, Hz")
    ap.add_argument("--warmup", type=int, default=300, help="soak: frames before the RSS base")
    ap.add_argument("--out", help="also write the JSON here")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    load0 = _loadavg()
    t = time.perf_counter()
    if args.soak:
        res = {"mode": "soak", **soak(args.frames, args.rate, min(args.warmup, args.frames - 1),
                                         args.executor)}
    else:
        counts = tuple(int(x) for x in args.dets.split(","))
        res = {"mode": "latency"}
        if args.outputs in ("detections", "both"):
            res["detections"] = latency(args.repeats, counts, "detections", args.executor)
        if args.outputs in ("all", "both"):
            res["all_outputs"] = latency(args.repeats, counts, "all", args.executor)
    res.update({"device": "cpu", "torch_threads": 1, "executor": args.executor,
                "wall_s_total": round(time.perf_counter() - t, 1), "loadavg_start": load0,
                "loadavg_end": _loadavg(), "cpu_count": os.cpu_count()})
    line = json.dumps(res)
    if args.out:
        with open(args.out, "w") as f:
            f.write(line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
