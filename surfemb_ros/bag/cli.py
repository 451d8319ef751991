"""``surfemb bag``: rosbag2 (MCAP) bags of BOP scenes, replayed through the pose node.

Examples::

    # BOP scenes -> a bag (ground-truth visible boxes as the detector, with depth, 10 Hz)
    surfemb bag from-bop --dataset out/demo/data --split test --out out/scenes.bag \\
        --gt-boxes --depth --rate 10
    # what is in it
    surfemb bag info out/scenes.bag
    # through the node over DDS (loopback), then results.csv, eval.json, bag/ in out/replay
    surfemb bag replay out/scenes.bag --out out/replay
    # the same per-frame path without DDS; or at the recorded rate (frames may drop)
    surfemb bag replay out/scenes.bag --out out/replay_offline --offline
    surfemb bag replay out/scenes.bag --out out/replay_rt --realtime
    # a bag recorded by other tools: map its topics
    surfemb bag replay robot.bag --out out/robot --topics config/bag_topics_realsense.yaml

Every process that starts rclpy keeps discovery on this machine
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``, set here when unset).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bag_command", required=True, metavar="COMMAND")
    p = sub.add_parser("from-bop", help="write BOP scenes as a rosbag2 bag (MCAP)")
    p.add_argument("--dataset", required=True, type=Path, help="BOP dataset root")
    p.add_argument("--split", default="test", help="split folder (default: test)")
    p.add_argument("--out", required=True, type=Path, help="bag folder to create")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--gt-boxes", action="store_true",
                     help="detections: the ground-truth visible boxes")
    src.add_argument("--detections", type=Path, help="detections: a BOP detections JSON")
    p.add_argument("--box-noise", type=float, default=0.0,
                   help="with --gt-boxes: corner noise std, fraction of the box size")
    p.add_argument("--min-visib", type=float, default=0.1,
                   help="with --gt-boxes: instances less visible get no box (default 0.1)")
    p.add_argument("--depth", action="store_true", help="add the depth images")
    p.add_argument("--rate", type=float, default=10.0, help="frame rate, Hz (default 10)")
    p.add_argument("--start", type=float, default=1_700_000_000.0,
                   help="stamp of the first frame, s since the epoch")
    p.add_argument("--seed", type=int, default=0, help="seed of the box noise")
    p.add_argument("--max-images", type=int, default=None, help="at most this many images")
    p.add_argument("--topics", type=Path, default=None,
                   help="topic names / frame id YAML (default config/bag_topics_default.yaml)")
    p.add_argument("--frame-id", default=None, help="header frame id (overrides --topics)")
    p.add_argument("--no-progress", action="store_true")

    r = sub.add_parser("replay", help="replay a bag through the node; results, metrics, bag")
    r.add_argument("bag", type=Path, help="rosbag2 folder or .mcap file")
    r.add_argument("--out", required=True, type=Path, help="output folder")
    mode = r.add_mutually_exclusive_group()
    mode.add_argument("--offline", action="store_true",
                      help="no DDS: the node's per-frame path in this process")
    mode.add_argument("--realtime", action="store_true",
                      help="publish at the recorded rate; frames may drop (counted)")
    r.add_argument("--params-file", type=Path, default=None,
                   help="the node's parameters YAML (default: the node's defaults)")
    r.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="a node parameter override (YAML value), repeatable")
    r.add_argument("--topics", type=Path, default=None, help="topic mapping YAML")
    r.add_argument("--fresh", action="store_true", help="start over instead of resuming")
    r.add_argument("--timeout", type=float, default=300.0,
                   help="seconds the node may sit idle without answering a frame (default 300;"
                        " a node still estimating is waited for)")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON line")
    r.add_argument("--no-progress", action="store_true")

    i = sub.add_parser("info", help="topics, types, counts, duration, ground truth")
    i.add_argument("bag", type=Path, help="rosbag2 folder or .mcap file")
    i.add_argument("--topics", type=Path, default=None, help="topic mapping YAML (roles)")
    i.add_argument("--json", action="store_true", help="print JSON instead of the table")


def ros_environment() -> None:
    """Keep DDS discovery on this machine; give the process a ROS domain when it has none."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ.setdefault("ROS_DOMAIN_ID", str(os.getpid() % 90 + 10))


def parse_param(text: str) -> tuple[str, object]:
    """``name:=value`` (value parsed as YAML) -> (name, value)."""
    import yaml

    from surfemb_core.errors import ConfigError

    if ":=" not in text:
        raise ConfigError(f"-p expects NAME:=VALUE, got {text!r}")
    name, value = text.split(":=", 1)
    return name.strip(), yaml.safe_load(value)


def run(args: argparse.Namespace) -> int:
    ros_environment()
    from surfemb_ros.bag.topics import load_topic_map

    if args.bag_command == "from-bop":
        from surfemb_ros.bag.from_bop import FromBopConfig, bop_to_bag

        topics = load_topic_map(args.topics, frame_id=args.frame_id)
        cfg = FromBopConfig(dataset=args.dataset, split=args.split, out=args.out,
                            detections=args.detections, depth=args.depth, rate_hz=args.rate,
                            start_s=args.start, box_noise=args.box_noise,
                            min_visib=args.min_visib, seed=args.seed, topics=topics,
                            max_images=args.max_images)
        s = bop_to_bag(cfg, progress=not args.no_progress)
        print(f"wrote {s.out}: {s.frames} frames, "
              + ", ".join(f"{t} {n}" for t, n in s.counts.items())
              + f"; ground truth {'yes' if s.has_ground_truth else 'no'}; {s.seconds:.1f} s")
        return 0
    if args.bag_command == "info":
        from surfemb_ros.bag.info import bag_info, info_text
        from surfemb_ros.bag.io import open_bag

        d = bag_info(open_bag(args.bag, recover=True), load_topic_map(args.topics))
        print(json.dumps(d) if args.json else info_text(d))
        return 0
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    mode = "offline" if args.offline else ("realtime" if args.realtime else "dds")
    cfg = ReplayConfig(bag=args.bag, out=args.out, mode=mode, params_file=args.params_file,
                       params=dict(parse_param(p) for p in args.param),
                       topics=load_topic_map(args.topics), fresh=args.fresh,
                       frame_timeout_s=args.timeout)
    try:
        s = replay_bag(cfg, progress=not args.no_progress, echo=print)
    except KeyboardInterrupt:
        print(f"interrupted: {args.out / 'bag'} is closed and readable; run the same command "
              "again to resume")
        raise
    for w in s.warnings[:10]:
        print(f"warning: {w}")
    for k, v in s.files.items():
        print(f"  {k:<8} {v}")
    if args.json:
        print(json.dumps(s.to_dict()))
    return 0
