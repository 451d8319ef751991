"""``surfemb demo``: the main job on the embedded objects and checkpoint, through the node.

Example::

    surfemb demo                                   # defaults: 8 images, seed 7, CPU, RGB
    surfemb demo --images 4 --depth --out out/demo_rgbd
    surfemb demo --offline                         # the node's per-frame path without DDS
    surfemb demo --checkpoint run/model.pt

Renders held-out synthetic test scenes of the demo objects (mug, power drill, can), writes
them as a rosbag2 bag (MCAP), replays the bag through ``surfemb_node`` over DDS on loopback
(ground-truth boxes as the stand-in detector), evaluates the poses (BOP19 AR) and draws
pictures. Everything lands in ``--out``; see docs/demo.md.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, default=None,
                        help="project checkpoint (default: the embedded "
                             "surfemb_core/assets/checkpoints/demo_small.pt)")
    parser.add_argument("--out", type=Path, default=Path("out/demo"),
                        help="output folder (default out/demo)")
    parser.add_argument("--images", type=int, default=8,
                        help="held-out test images (default 8)")
    parser.add_argument("--seed", type=int, default=7,
                        help="seed of the test scenes; not 0, the training data's (default 7)")
    parser.add_argument("--depth", action="store_true",
                        help="RGB-D: depth crops to the estimator (depth adjustment)")
    parser.add_argument("--device", default="cpu", help="torch device (default cpu)")
    parser.add_argument("--no-tta", action="store_true",
                        help="no four-rotation test-time augmentation (faster)")
    parser.add_argument("--fast", action="store_true",
                        help="the estimator's fast setting (EstimatorConfig.fast(): fewer "
                             "hypotheses, a shorter refinement)")
    parser.add_argument("--hypotheses", type=int, default=None,
                        help="pose hypotheses per crop (default: EstimatorConfig's 10000)")
    parser.add_argument("--surface-samples", type=int, default=75_000,
                        help="even surface samples per object (default 75000)")
    parser.add_argument("--offline", action="store_true",
                        help="replay without DDS: the node's per-frame path in this process")
    parser.add_argument("--rate", type=float, default=2.0,
                        help="frame rate of the bag's stamps, Hz (default 2)")
    parser.add_argument("--json", action="store_true",
                        help="print the summary as one JSON line at the end")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from surfemb_core.demo import DemoConfig, run_demo

    estimator = None
    if args.fast or args.hypotheses is not None:
        from dataclasses import replace

        from surfemb_core.pose import EstimatorConfig

        estimator = EstimatorConfig.fast() if args.fast else EstimatorConfig()
        if args.hypotheses is not None:
            estimator = replace(estimator, n_samples=args.hypotheses,
                                max_scored=min(estimator.max_scored, args.hypotheses))
    config = DemoConfig(out=args.out, checkpoint=args.checkpoint, images=args.images,
                        seed=args.seed, use_depth=args.depth, device=args.device,
                        tta=not args.no_tta, n_surface_samples=args.surface_samples,
                        estimator=estimator, offline=args.offline, rate_hz=args.rate)
    summary = run_demo(config, progress=not args.no_progress, echo=print)
    print(summary.text())
    if args.json:
        print(json.dumps(summary.to_dict()))
    return 0
