"""The main job end to end on two tiny held-out images with a tiny random-init checkpoint:
scenes -> bag -> the node over DDS (or offline) -> metrics and pictures.

A random model gives wrong poses; the test checks that every step runs and writes its files,
that the files agree with each other, and that the demo refuses what it must refuse.
"""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("rclpy", reason="the main job replays through the ROS node")
pytest.importorskip("vision_msgs.msg", reason="vision_msgs is not built")
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _tiny_checkpoint(path):
    from surfemb_core.demo import default_objects_dir
    from surfemb_core.models.checkpoint import build_spec, save_checkpoint
    from surfemb_core.models.surfemb import SurfEmbModel
    from surfemb_core.objects import load_bop_models

    objects = load_bop_models(default_objects_dir())
    torch.manual_seed(0)
    model = SurfEmbModel(sorted(objects), width=0.25, mlp_hidden_features=32).eval()
    return save_checkpoint(path, model, build_spec(model, objects))


def _tiny_config(tmp_path, ckpt, **kw):
    from surfemb_core.demo import DemoConfig
    from surfemb_core.pose import EstimatorConfig

    est = EstimatorConfig(n_samples=200, max_scored=50, refine=False, min_score_points=200)
    base = dict(out=tmp_path / "demo", checkpoint=ckpt, images=2, seed=7, width=192,
                height=144, crop_res=64, tta=False, n_surface_samples=300, estimator=est,
                synth_overrides={"targets_per_image": (2, 3), "distractors_per_image": (0, 1),
                                 "pp_jitter": 5.0},
                n_pixels=2)
    base.update(kw)
    return DemoConfig(**base)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("demo")
    return tmp, _tiny_checkpoint(tmp / "tiny.pt")


def test_demo_end_to_end(tiny, monkeypatch, capsys):
    from surfemb_core.bop.results import read_results_csv
    from surfemb_core.cli import main
    from surfemb_core.demo import run_demo

    tmp, ckpt = tiny
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp / "cache"))
    lines: list[str] = []
    s = run_demo(_tiny_config(tmp, ckpt), echo=lines.append)
    out = tmp / "demo"
    # 1. the held-out split was rendered with the demo's seed
    state = json.loads((out / "data" / "synth_test.json").read_text())
    assert state["config"]["seed"] == 7
    assert s.n_images == 2 and s.n_crops >= 2
    # 2. results CSV in BOP19 format, one row per estimated pose, only demo images
    text = (out / "results.csv").read_text()
    assert text.startswith("scene_id,im_id,obj_id,score,R,t,time\n")
    rows = read_results_csv(out / "results.csv")
    assert len(rows) == s.n_poses
    assert {(r.scene_id, r.im_id) for r in rows} <= {(0, 0), (0, 1)}
    assert all(r.obj_id in (1, 2, 3) for r in rows)
    # 3. eval.json holds the AR figures of the printed table
    ev = json.loads((out / "eval.json").read_text())
    assert ev["n_images"] == 2 and ev["n_targets"] >= 1
    for k in ("bop19_average_recall", "bop19_average_recall_vsd",
              "bop19_average_recall_mssd", "bop19_average_recall_mspd"):
        assert 0.0 <= ev[k] <= 1.0
    assert ev["bop19_average_recall"] == pytest.approx(np.mean(
        [ev["bop19_average_recall_vsd"], ev["bop19_average_recall_mssd"],
         ev["bop19_average_recall_mspd"]]))
    assert "AR_MSSD" in s.table and any("AR_MSSD" in ln for ln in lines)
    # the bags: the input written by from-bop, the output with the node's outputs (DDS)
    from mcap.reader import make_reader

    assert s.mode == "dds" and s.files["input_bag"] == out / "scenes_bag"
    with open(next((out / "bag").glob("*.mcap")), "rb") as f:
        summ = make_reader(f).get_summary()
    counts = {summ.channels[c].topic: n
              for c, n in summ.statistics.channel_message_counts.items()}
    assert counts["/surfemb_node/detections"] == 2 and counts["/camera/color/image_raw"] == 2
    assert counts["/surfemb_node/debug/overlay"] == 2 and counts.get("/diagnostics", 0) >= 1
    assert sorted(p.name for p in (out / "overlays").iterdir()) == ["0000.png", "0001.png"]
    # 4. pictures: decodable PNGs of sensible sizes
    import cv2

    for name in ("recall_curves", "outlines", "embeddings", "overlays"):
        path = s.files[name]
        assert path == out / f"{name}.png"
        img = cv2.imread(str(path))
        assert img is not None and img.shape[0] > 50 and img.shape[1] > 100, name
        assert img.std() > 5, f"{name} is flat"
    # 5. summary: text and JSON
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_poses"] == s.n_poses
    assert s.mean_time_per_image_s > 0
    assert "time per image" in s.text() and str(out / "outlines.png") in s.text()
    assert "Foxglove" in s.text().splitlines()[-2] and "foxglove_layout.json" in \
        s.text().splitlines()[-1]

    # second run through the CLI: the scenes are not rendered again, results start afresh
    before = (out / "data" / "test" / "000000" / "rgb" / "000000.jpg").stat().st_mtime_ns
    cfg = _tiny_config(tmp, ckpt)
    seen = {}

    def tiny_from_cli(**kw):  # the CLI's settings, shrunk to the tiny test size
        seen.update(kw)
        return replace(cfg, out=kw["out"], checkpoint=kw["checkpoint"])

    monkeypatch.setattr("surfemb_core.demo.DemoConfig", tiny_from_cli)
    assert main(["demo", "--out", str(cfg.out), "--checkpoint", str(ckpt), "--no-progress",
                 "--json"]) == 0
    printed = capsys.readouterr().out
    assert "already there" in printed and "AR" in printed
    last = json.loads(printed.strip().splitlines()[-1])
    assert last["n_images"] == 2
    assert (out / "data" / "test" / "000000" / "rgb" / "000000.jpg").stat().st_mtime_ns == before
    assert len(read_results_csv(out / "results.csv")) == last["n_poses"]
    assert seen["images"] == 8 and seen["seed"] == 7 and seen["device"] == "cpu"
    assert seen["use_depth"] is False and seen["tta"] is True


def test_demo_rgbd(tiny, monkeypatch):
    from surfemb_core.bop.results import read_results_csv
    from surfemb_core.demo import run_demo

    tmp, ckpt = tiny
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp / "cache"))
    cfg = _tiny_config(tmp, ckpt, out=tmp / "rgbd", images=1, seed=3, use_depth=True,
                       offline=True)
    s = run_demo(cfg)
    assert s.mode == "offline" and (tmp / "rgbd" / "bag" / "metadata.yaml").is_file()
    rows = read_results_csv(tmp / "rgbd" / "results.csv")
    assert s.n_images == 1 and len(rows) == s.n_poses
    assert all(r.pose.t_cam_obj[2] > 0 for r in rows)
    assert json.loads((tmp / "rgbd" / "eval.json").read_text())["n_images"] == 1
    assert s.files["outlines"].is_file()
    # another seed into the same folder: the demo's scenes are replaced, not mixed
    first = (tmp / "rgbd" / "data" / "test" / "000000" / "rgb" / "000000.jpg").read_bytes()
    run_demo(replace(cfg, seed=5, use_depth=False))
    state = json.loads((tmp / "rgbd" / "data" / "synth_test.json").read_text())
    assert state["config"]["seed"] == 5
    assert (tmp / "rgbd" / "data" / "test" / "000000" / "rgb" / "000000.jpg").read_bytes() \
        != first


def test_missing_default_checkpoint_names_the_file(tmp_path, monkeypatch, capsys):
    from surfemb_core import demo
    from surfemb_core.cli import main
    from surfemb_core.errors import MissingFileError

    missing = tmp_path / "assets" / "checkpoints" / "demo_small.pt"
    monkeypatch.setattr(demo, "default_checkpoint", lambda: missing)
    with pytest.raises(MissingFileError, match="demo_small.pt"):
        demo.run_demo(demo.DemoConfig(out=tmp_path / "o"))
    assert not (tmp_path / "o" / "data").exists()  # failed before rendering anything
    assert main(["demo", "--out", str(tmp_path / "o"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "demo checkpoint not found" in err and str(missing) in err


def test_training_seed_is_refused(tmp_path):
    from surfemb_core.demo import TRAIN_SEED, DemoConfig
    from surfemb_core.errors import ConfigError

    with pytest.raises(ConfigError, match="not held out"):
        DemoConfig(out=tmp_path, seed=TRAIN_SEED)
    with pytest.raises(ConfigError):
        DemoConfig(out=tmp_path, images=0)


def test_checkpoint_of_other_objects_is_refused(tiny, tmp_path):
    from surfemb_core.demo import load_demo_checkpoint
    from surfemb_core.errors import CheckpointError
    from surfemb_core.models.checkpoint import build_spec, save_checkpoint
    from surfemb_core.models.surfemb import SurfEmbModel

    model = SurfEmbModel([41, 42], width=0.25, mlp_hidden_features=16)
    path = save_checkpoint(tmp_path / "other.pt", model, build_spec(model))
    with pytest.raises(CheckpointError, match="none of the demo objects"):
        load_demo_checkpoint(path, {1: object(), 2: object()}, "cpu")


def test_cli_options_reach_the_config(monkeypatch, tmp_path, capsys):
    from surfemb_core import demo
    from surfemb_core.cli import main

    got = {}

    class Done:
        def text(self):
            return "summary"

        def to_dict(self):
            return {"ok": 1}

    def fake_run_demo(config, progress=False, echo=None):
        got["config"], got["progress"] = config, progress
        return Done()

    monkeypatch.setattr(demo, "run_demo", fake_run_demo)
    assert main(["demo", "--out", str(tmp_path), "--images", "3", "--seed", "11", "--depth",
                 "--no-tta", "--fast", "--hypotheses", "500", "--surface-samples", "2000",
                 "--no-progress", "--json", "--offline", "--rate", "5"]) == 0
    c = got["config"]
    assert c.offline is True and c.rate_hz == 5.0
    assert (c.out, c.images, c.seed, c.use_depth, c.tta, c.n_surface_samples) == (
        tmp_path, 3, 11, True, False, 2000)
    from surfemb_core.pose import EstimatorConfig

    fast = EstimatorConfig.fast()
    assert c.estimator.n_samples == 500 and c.estimator.max_scored == min(500, fast.max_scored)
    assert c.estimator.refine_max_iter == fast.refine_max_iter and got["progress"] is False
    assert capsys.readouterr().out.strip().splitlines()[-1] == '{"ok": 1}'
    # the estimator's depth adjustment follows the RGB / RGB-D mode
    assert demo._estimator_config(c).depth_adjust is True
    assert demo._estimator_config(demo.DemoConfig(out=tmp_path)).depth_adjust is False
    assert main(["demo", "--seed", "0", "--out", str(tmp_path)]) == 1
    assert "not held out" in capsys.readouterr().err
