"""The estimator benchmark and its failure diagnosis run end to end on tiny inputs."""

import json
from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks import diagnose, estimator
from surfemb_core.geometry.pose import Pose


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread_module):
    """Small torch ops on 2 contended threads spin for ages on a shared machine."""


def test_benchmark_reports_every_condition_asked_for(capsys):
    names = ["occluded_visible_mask", "small_40px"]
    out = estimator.main([
        "--crops", "2", "--samples", "3000", "--conditions", ",".join(names),
        "--configs", "default,authors", "--threads", "1", "--loaded-crops", "0",
    ])  # fmt: skip
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last == json.loads(json.dumps(out))
    assert set(last["recall_default"]) == set(names) == set(last["recall_authors"])
    for name in names:
        row = last["conditions"][name]["default"]
        assert row["crops"] == 2 and 0.0 <= row["recall"] <= 1.0
        assert row["median_total_s"] > 0
    assert last["median_total_s"] > 0
    # a 0.1 d depth error moves the 150 px mug by more than a pixel, the 36 px one by less
    big, small = (last["conditions"][n] for n in names)
    assert big["depth_motion_px"] > 1.0 > small["depth_motion_px"] > 0.1
    assert big["identifiable"] and not small["identifiable"]
    assert last["not_identifiable"] == ["small_40px"]
    assert last["min_recall_identifiable_default"] == big["default"]["recall"]
    # the authors' configuration gets no pose at 36 px: its MSPD is null (strict JSON), so is
    # the maximum over the sharp conditions
    assert last["conditions"]["small_40px"]["authors"]["median_mspd_px"] is None
    assert last["max_median_mspd_sharp_px_authors"] is None
    assert last["max_median_mspd_sharp_px_default"] == max(
        last["conditions"][n]["default"]["median_mspd_px"] for n in names
    )


def test_depth_motion_is_the_image_motion_of_a_tenth_of_the_diameter():
    """On the optical axis a 0.1 d step moves a point at lateral offset r by f r (1/z - 1/z')."""
    f, z, d = 500.0, 400.0, 100.0
    K = np.array([[f, 0, 112.0], [0, f, 112.0], [0, 0, 1]])
    verts = np.array([[0.0, 0, 0], [30.0, 0, 0], [0, -10.0, 5.0]])
    crop = SimpleNamespace(pose=Pose(np.eye(3), np.array([0.0, 0, z])),
                           obs=SimpleNamespace(K_crop=K))  # fmt: skip
    want = f * 30.0 * (1 / z - 1 / (z + 0.1 * d))
    got = estimator.depth_motion_px([crop, crop], verts, d)
    assert got == pytest.approx(want, rel=1e-9)


def test_diagnosis_counts_every_crop(capsys):
    out = diagnose.main(["--condition", "small_40px", "--crops", "2", "--samples", "3000"])
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["condition"] == "small_40px"
    assert sum(last[k] for k in ("ok", "search", "objective", "no_pose")) == 2 == out["crops"]
    assert last["recall"] == last["ok"] / 2


def test_bias_from_the_truth(capsys):
    out = diagnose.main(["--condition", "sharp", "--crops", "2", "--samples", "3000",
                         "--from-truth"])  # fmt: skip
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["from_truth"] and last["crops"] == 2 == out["crops"]
    assert abs(last["mean_dz_d"]) < 0.5 and 0.0 <= last["median_mssd_d"] <= last["max_mssd_d"]
