"""Shared fixtures of the bag tests: tiny held-out synthetic BOP scenes of the demo objects
(3 images, 192 x 144, 2-3 objects each) and a bag written from them by ``from-bop``."""

from __future__ import annotations

import pytest

pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy) is not importable")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs is not built")
pytest.importorskip("rosbags", reason="rosbags is not installed")

TINY = dict(images=3, seed=7, width=192, height=144,
            synth_overrides={"targets_per_image": (2, 3), "distractors_per_image": (0, 1),
                             "pp_jitter": 5.0})


@pytest.fixture(scope="session")
def tiny_scenes(tmp_path_factory):
    """(dataset root, split name) of 3 tiny synthetic test images (depth, GT, masks)."""
    import os

    import torch

    from surfemb_core.demo import DemoConfig, make_test_scenes

    tmp = tmp_path_factory.mktemp("scenes")
    os.environ.setdefault("SURFEMB_CACHE", str(tmp / "cache"))
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        summary, _ = make_test_scenes(DemoConfig(out=tmp / "demo", **TINY))
    finally:
        torch.set_num_threads(n)
    return summary.root, "test"


@pytest.fixture(scope="session")
def tiny_bag(tiny_scenes, tmp_path_factory):
    """A bag written by from-bop from the tiny scenes: GT boxes, depth, 10 Hz."""
    from surfemb_ros.bag.from_bop import FromBopConfig, bop_to_bag

    root, split = tiny_scenes
    out = tmp_path_factory.mktemp("bag") / "scenes"
    bop_to_bag(FromBopConfig(dataset=root, split=split, out=out, depth=True, rate_hz=10.0))
    return out
