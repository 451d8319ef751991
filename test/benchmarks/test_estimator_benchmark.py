"""The estimator benchmark and its failure diagnosis run end to end on tiny inputs."""

import json

import pytest

from benchmarks import diagnose, estimator


@pytest.fixture(autouse=True, scope="module")
def _one_thread(one_torch_thread_module):
    """Small torch ops on 2 contended threads spin for ages on a shared machine."""


def test_benchmark_reports_every_condition_asked_for(capsys):
    names = ["occluded_visible_mask", "symmetric"]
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
