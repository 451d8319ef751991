"""``surfemb train``: refused run directories are left untouched; the summary is strict JSON."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from surfemb_core.cli import main

FIXTURES = Path(__file__).resolve().parents[1] / "train"
pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("surfemb train: error: ")
    return lines[0]


def _snapshot(folder: Path) -> dict:
    return {p.relative_to(folder): p.read_bytes() for p in sorted(folder.rglob("*"))
            if p.is_file()}


def test_existing_run_without_resume_is_refused_before_any_write(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"steps": 5, "lr_query": 0.5}\n')
    (run / "latest.json").write_text('{"step": 5, "checkpoint": "checkpoints/x.pt"}\n')
    before = _snapshot(run)
    rc = main(["train", "--data", str(tmp_path / "nowhere"), "--out", str(run), "--steps", "1"])
    assert rc == 1
    assert "already holds a run: pass --resume" in _one_error_line(capsys.readouterr().err)
    assert _snapshot(run) == before                     # config.json is the old run's


def test_out_is_a_file(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    rc = main(["train", "--data", str(tmp_path), "--out", str(tmp_path / "afile")])
    assert rc == 1 and "is a file" in _one_error_line(capsys.readouterr().err)


@pytest.fixture(scope="module")
def toy(tmp_path_factory) -> Path:
    sys.path.insert(0, str(FIXTURES))
    from train_bop_fixture import shared_toy_bop  # the training tests' tiny BOP folder

    return shared_toy_bop(tmp_path_factory)  # 2 scenes x 2 images, written once per run


def test_tiny_run_prints_strict_json_and_writes_config(toy, tmp_path, capsys):
    run = tmp_path / "run"
    args = ["train", "--data", str(toy), "--out", str(run), "--steps", "1", "--batch", "2",
            "--res", "64", "--n-pos", "16", "--n-neg", "16", "--min-px-visib", "100",
            "--width", "0.125", "--emb-dim", "6", "--warmup", "1", "--workers", "0",
            "--val-fraction", "0", "--no-progress", "--log-every", "1", "--threads", "1"]
    assert main(args) == 0
    out = capsys.readouterr().out.strip().splitlines()[-1]
    assert "NaN" not in out
    summary = json.loads(out)                            # strict: would fail on NaN
    assert summary["step"] == 1 and summary["val_loss"] is None
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["steps"] == 1 and cfg["res"] == 64
    assert (run / "log.csv").read_text().startswith("step,")
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]
    # the same command again is refused and changes nothing
    before = _snapshot(run)
    assert main(args) == 1
    assert "already holds a run" in _one_error_line(capsys.readouterr().err)
    assert _snapshot(run) == before


def test_trainer_writes_config_only_after_the_resume_checks(tmp_path):
    from surfemb_core.errors import MissingFileError
    from surfemb_core.models import SurfEmbModel
    from surfemb_core.train.trainer import TrainConfig, Trainer

    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text('{"old": true}\n')
    (run / "latest.json").write_text('{"step": 3, "checkpoint": "checkpoints/gone.pt"}\n')
    before = _snapshot(run)
    model = SurfEmbModel([1], width=0.125, mlp_hidden_features=16)
    trainer = Trainer(model, {}, None, None, TrainConfig(steps=1, batch_size=1, workers=0),
                      run, resume=True, run_config={"new": float("nan")})
    with pytest.raises(MissingFileError, match="gone.pt"):
        trainer.run()                                   # the resume check fails first
    assert _snapshot(run) == before and not (run / "checkpoints").exists()
