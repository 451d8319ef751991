"""End to end: tiny random model -> ``surfemb infer`` -> results CSV -> ``surfemb eval``.

Checks that it runs, writes a BOP19 CSV, resumes, and warns on bad detections; the poses of
a random model are of course wrong.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from eval_tiny_split import make_tiny_split

from surfemb_core.bop.dataset import BopSplit
from surfemb_core.bop.results import Detection, read_results_csv, write_detections_json
from surfemb_core.cli import main

torch = pytest.importorskip("torch")


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from surfemb_core.models.checkpoint import build_spec, save_checkpoint
    from surfemb_core.models.surfemb import SurfEmbModel
    from surfemb_core.objects import load_bop_models
    from surfemb_core.render import Renderer

    tmp = tmp_path_factory.mktemp("infer")
    r = Renderer()
    root = make_tiny_split(tmp / "data", r)
    r.release()
    objects = load_bop_models(root / "models")
    torch.manual_seed(0)
    model = SurfEmbModel(sorted(objects), width=0.25).eval()
    ckpt = save_checkpoint(tmp / "tiny.pt", model, build_spec(model, objects))
    return tmp, root, objects, model, ckpt


def _fast_cli_args(root, ckpt, out):
    return ["infer", "--dataset", str(root), "--split", "test", "--checkpoint", str(ckpt),
            "--out", str(out), "--no-tta", "--surface-samples", "300", "--hypotheses", "100",
            "--no-refine", "--no-progress", "--device", "cpu", "--crop-res", "96"]


def test_infer_gt_boxes_resume_and_eval(setup, monkeypatch, capsys):
    tmp, root, objects, model, ckpt = setup
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp / "cache"))
    out = tmp / "res_gt.csv"
    args = _fast_cli_args(root, ckpt, out) + ["--gt-boxes", "--box-noise", "0.05"]
    assert main(args) == 0
    first = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert first["images_done"] == 2 and first["crops"] == 4
    rows = read_results_csv(out)
    assert {(r.scene_id, r.im_id) for r in rows} == {(1, 0), (1, 1)}
    # one time per image, identical on its rows
    for im in (0, 1):
        assert len({r.time_s for r in rows if r.im_id == im}) <= 1
    text = out.read_text()
    assert text.startswith("scene_id,im_id,obj_id,score,R,t,time\n")
    # resume: nothing left to do, the file is unchanged
    assert main(args) == 0
    again = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert again["images_done"] == 0 and again["images_skipped_resume"] == 2
    assert out.read_text() == text
    # evaluation of the CSV runs end to end
    ev = tmp / "eval"
    assert main(["eval", "--results", str(out), "--dataset", str(root), "--split", "test",
                 "--out", str(ev), "--no-progress"]) == 0
    scores = json.loads((ev / "scores.json").read_text())
    assert scores["n_targets"] == 4
    assert 0.0 <= scores["bop19_average_recall"] <= 1.0
    assert (ev / "recall_curves.png").stat().st_size > 1000
    assert main(["show-results", "--results", str(out), "--dataset", str(root),
                 "--split", "test", "--out", str(tmp / "sheet.png")]) == 0
    assert (tmp / "sheet.png").stat().st_size > 1000


def test_bad_inputs_warn_and_run_goes_on(setup, monkeypatch, capsys, caplog):
    import shutil

    tmp, root, objects, model, ckpt = setup
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp / "cache"))
    data = tmp / "corrupt"
    shutil.copytree(root, data)
    (data / "test" / "000001" / "rgb" / "000001.png").write_bytes(b"not a png")
    split = BopSplit(data, "test")
    good = split.gt_info(1, 0)[0].bbox_visib.astype(float)
    dets = [
        Detection(1, 0, 1, 0.9, good),
        Detection(1, 0, 99, 0.8, good),                              # unknown object
        Detection(1, 0, 3, 0.7, np.array([10.0, 10.0, 0.0, 5.0])),   # degenerate box
        Detection(1, 1, 2, 0.9, good),                               # corrupt image file
        Detection(1, 7, 1, 0.9, good),                               # image not in the split
    ]
    djson = write_detections_json(tmp / "dets.json", dets)
    out = tmp / "res_dets.csv"
    with caplog.at_level(logging.WARNING):
        assert main(_fast_cli_args(data, ckpt, out) + ["--detections", str(djson)]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["images_done"] == 1 and summary["images_failed"] == 2
    msgs = " ".join(r.getMessage() for r in caplog.records)
    assert "unknown object 99" in msgs
    assert "image 7" in msgs and "cannot decode image" in msgs
    assert "non-positive extent" in msgs
    rows = read_results_csv(out)
    assert [(r.im_id, r.obj_id) for r in rows] == [(0, 1)]


def test_run_inference_is_deterministic(setup, monkeypatch):
    from surfemb_core.eval.infer import InferConfig, ObjectSurfaceSource, run_inference
    from surfemb_core.pose import EstimatorConfig, PoseEstimator

    tmp, root, objects, model, ckpt = setup
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp / "cache"))
    split = BopSplit(root, "test")
    cfg = InferConfig(res=96, tta=False, n_surface_samples=300, box_noise=0.05)
    est = PoseEstimator(EstimatorConfig(n_samples=100, refine=False, depth_adjust=False))
    surf = ObjectSurfaceSource(model, objects, None, 300)
    a = tmp / "a.csv"
    run_inference(split, model, est, surf, a, config=cfg, images=[(1, 1)])
    b = tmp / "b.csv"
    run_inference(split, model, est, surf, b, config=cfg, images=[(1, 1)])
    ra, rb = read_results_csv(a), read_results_csv(b)
    assert [(r.obj_id, r.score) for r in ra] == [(r.obj_id, r.score) for r in rb]
    for x, y in zip(ra, rb):
        np.testing.assert_array_equal(x.pose.t_cam_obj, y.pose.t_cam_obj)


def _one_error_line(err: str, name: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith(f"surfemb {name}: error: ")
    return lines[0]


def test_infer_fails_when_no_image_succeeds(setup, monkeypatch, capsys):
    import shutil

    tmp, root, objects, model, ckpt = setup
    data = tmp / "bad_gt"
    shutil.copytree(root, data)
    (data / "test" / "000001" / "scene_gt.json").write_text("{ not json")
    out = tmp / "res_none.csv"
    rc = main(_fast_cli_args(data, ckpt, out) + ["--gt-boxes"])
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert summary["images_done"] == 0 and summary["images_failed"] == 2
    assert rc == 1
    line = _one_error_line(captured.err, "infer")
    assert "no image succeeded (2 failed)" in line and "scene_gt.json" in line
    # a run with nothing to do at all fails too
    rc = main(_fast_cli_args(root, ckpt, tmp / "res_empty.csv") + ["--gt-boxes", "--scenes",
                                                                    "42"])
    assert rc == 1 and "no image to process" in _one_error_line(capsys.readouterr().err,
                                                                 "infer")


def test_unwritable_outputs_and_folders_give_one_line(setup, capsys):
    tmp, root, objects, model, ckpt = setup
    afile = tmp / "afile"
    afile.write_text("x")
    # infer --out where a folder is a file: an OSError, one line naming the path
    rc = main(_fast_cli_args(root, ckpt, afile / "res.csv") + ["--gt-boxes"])
    line = _one_error_line(capsys.readouterr().err, "infer")
    assert rc == 1 and str(afile) in line and "Traceback" not in line
    # eval --out afile/sub fails before scoring, in one line
    args = ["eval", "--results", str(tmp / "none.csv"), "--dataset", str(root), "--split",
            "test", "--out", str(afile / "sub"), "--no-progress"]
    assert main(args) == 1
    line = _one_error_line(capsys.readouterr().err, "eval")
    assert "Not a directory" in line and str(afile / "sub") in line
    # --log-level DEBUG keeps the traceback
    assert main(args + ["--log-level", "DEBUG"]) == 1
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err
    assert err.strip().splitlines()[-1].startswith("surfemb eval: error: Not a directory")
    # eval --results <a folder> says so (not "file not found")
    (tmp / "resdir").mkdir(exist_ok=True)
    args = ["eval", "--results", str(tmp / "resdir"), "--dataset", str(root), "--split",
            "test", "--out", str(tmp / "ev_dir"), "--no-progress"]
    assert main(args) == 1
    line = _one_error_line(capsys.readouterr().err, "eval")
    assert "is a folder, not a results CSV file" in line and "not found" not in line
