"""A replay interrupted by SIGINT or killed by SIGKILL leaves an output the independent reader
opens (SIGKILL: after recovery), and the resumed run ends with the results of an
uninterrupted one."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.usefixtures("one_torch_thread")

CHILD = Path(__file__).with_name("replay_child.py")


def _key(r):
    return (r.scene_id, r.im_id, r.obj_id, -r.score)


def _rows(path):
    from surfemb_core.bop.results import read_results_csv

    return sorted(read_results_csv(path), key=_key)


def _assert_same_results(a, b):
    assert len(a) == len(b) > 0
    for x, y in zip(a, b):
        assert _key(x) == _key(y)
        np.testing.assert_array_equal(x.pose.R_cam_obj, y.pose.R_cam_obj)
        np.testing.assert_array_equal(x.pose.t_cam_obj, y.pose.t_cam_obj)


def _start(bag, out, scenes, delay, mode="dds"):
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str((int(os.environ["ROS_DOMAIN_ID"]) + 1 - 10) % 90 + 10)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return subprocess.Popen([sys.executable, str(CHILD), str(bag), str(out), str(scenes[0]),
                             scenes[1], str(delay), mode], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def _wait_frames(proc, out: Path, n: int, timeout: float = 240.0) -> None:
    done = out / "results.csv.done"
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        if done.exists() and len(done.read_text().splitlines()) >= n:
            return
        if proc.poll() is not None:
            raise AssertionError(f"child ended early: {proc.stdout.read()[-3000:]}")
        time.sleep(0.05)
    proc.kill()
    raise AssertionError("child too slow")


def _independent_messages(bag_dir: Path):
    """(topic -> count) read with mcap's seeking reader, summary required (a complete file)."""
    from mcap.reader import make_reader

    with open(next(bag_dir.glob("*.mcap")), "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary() is not None
        counts: dict[str, int] = {}
        for _, channel, _ in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


@pytest.fixture(scope="module")
def reference(tiny_bag, oracle_factory, tmp_path_factory, fast_params_session):
    """An uninterrupted replay's results (offline: equal to DDS, test_replay)."""
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    out = tmp_path_factory.mktemp("ref")
    replay_bag(ReplayConfig(bag=tiny_bag, out=out, mode="offline",
                            params=fast_params_session), pipeline_factory=oracle_factory)
    return _rows(out / "results.csv")


def _resume(bag, out, factory, params):
    from surfemb_ros.bag.replay import ReplayConfig, replay_bag

    return replay_bag(ReplayConfig(bag=bag, out=out, params=params), pipeline_factory=factory)


def test_sigint_leaves_a_readable_bag_and_resumes(tiny_scenes, tiny_bag, reference, tmp_path,
                                                  oracle_factory, fast_params):
    for attempt, delay in enumerate((2.0, 6.0)):
        out = tmp_path / f"run{attempt}"
        proc = _start(tiny_bag, out, tiny_scenes, delay=delay)
        _wait_frames(proc, out, 1)
        proc.send_signal(signal.SIGINT)
        log = proc.communicate(timeout=120)[0]
        done = len((out / "results.csv.done").read_text().splitlines())
        if proc.returncode == 0 and done == 3 and attempt == 0:
            # measured twice in a loaded two-worker suite: the child ended every frame before
            # the interrupt took effect, so the premise (Ctrl-C between frames) did not hold;
            # once more with frames three times slower
            continue
        break
    assert proc.returncode == 130, (done, log[-3000:])
    # a complete rosbag2 bag: metadata.yaml and an MCAP file with its summary
    assert (out / "bag" / "metadata.yaml").is_file()
    counts = _independent_messages(out / "bag")
    n_done = len((out / "results.csv.done").read_text().splitlines())
    assert 1 <= counts["/surfemb_node/detections"] < 3
    assert counts["/surfemb_node/detections"] >= n_done
    from surfemb_ros.bag.io import open_bag

    assert open_bag(out / "bag").kind == "rosbag2"
    # the same replay again resumes and ends with the uninterrupted results
    s = _resume(tiny_bag, out, oracle_factory, fast_params)
    assert s.resumed == n_done and s.processed == 3 - n_done
    _assert_same_results(_rows(out / "results.csv"), reference)
    counts = _independent_messages(out / "bag")
    assert counts["/surfemb_node/detections"] == 3 and counts["/camera/color/image_raw"] == 3


def test_sigkill_recovers_and_resumes(tiny_scenes, tiny_bag, reference, tmp_path,
                                      oracle_factory, fast_params):
    from mcap.stream_reader import StreamReader

    from surfemb_ros.bag.io import BagError, open_bag

    out = tmp_path / "run"
    proc = _start(tiny_bag, out, tiny_scenes, delay=2.0, mode="offline")
    _wait_frames(proc, out, 1)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    # no metadata.yaml: refused with a clear line, or read with recovery
    assert not (out / "bag" / "metadata.yaml").exists()
    with pytest.raises(BagError, match="no metadata.yaml.*did not finish"):
        open_bag(out / "bag")
    rec = open_bag(out / "bag", recover=True)
    assert rec.kind == "recovered" and "recovered" in rec.note
    assert rec.topics["/surfemb_node/detections"].count >= 1
    # the independent stream reader gets the same complete messages before the cut
    n = 0
    with open(next((out / "bag").glob("*.mcap")), "rb") as f:
        try:
            for rec_ in StreamReader(f).records:
                n += type(rec_).__name__ == "Message"
        except Exception:  # noqa: BLE001 - the cut-off end of the file
            pass
    assert n == rec.message_count
    # resume (over DDS this time) -> the uninterrupted results and a complete bag
    s = _resume(tiny_bag, out, oracle_factory, fast_params)
    assert s.resumed >= 1 and s.processed + s.resumed == 3
    assert any("recovered" in w for w in s.warnings)
    _assert_same_results(_rows(out / "results.csv"), reference)
    counts = _independent_messages(out / "bag")
    assert counts["/surfemb_node/detections"] == 3
    assert open_bag(out / "bag").kind == "rosbag2"
