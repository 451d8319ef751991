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


#: cheap node parameters for replay tests (the estimator's work is tiny; no uncertainty)
FAST_PARAMS = {"estimator.n_samples": 300, "estimator.max_scored": 50,
               "estimator.refine": False, "top_k": 0, "covariance": False, "crop_res": 64,
               "use_depth": False, "n_surface_samples": 500}


class OracleFactory:
    """``PipelineParams -> FramePipeline`` with the oracle query model (the pipeline's test
    seam) whose true poses are the BOP ground truth of the frame's colour image (looked up
    by the image's bytes, so the same frame gets the same truth in every path)."""

    def __init__(self, root, split):
        import hashlib

        from surfemb_core.bop.dataset import BopSplit

        self.split = BopSplit(root, split)
        self.truth = {}
        for k in self.split.images():
            per = {}
            for g in self.split.gt(*k):
                per.setdefault(g.obj_id, []).append(g.pose)
            self.truth[hashlib.sha1(self.split.rgb(*k).tobytes()).hexdigest()] = per

    def lookup(self, frame):
        import hashlib

        return self.truth.get(hashlib.sha1(frame.rgb.tobytes()).hexdigest(), {})

    def __call__(self, params):
        from surfemb_core.pipeline import oracle_pipeline

        return oracle_pipeline(params, truth=self.lookup, n_surface_samples=500)


@pytest.fixture(scope="session")
def oracle_factory(tiny_scenes):
    return OracleFactory(*tiny_scenes)


@pytest.fixture
def fast_params():
    return dict(FAST_PARAMS)


@pytest.fixture(scope="session")
def fast_params_session():
    return dict(FAST_PARAMS)
