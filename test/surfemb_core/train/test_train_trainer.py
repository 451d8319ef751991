"""The training loop on a tiny synthetic BOP scene: loss drops, checkpoints, exact resume."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest
import torch
from train_bop_fixture import shared_toy_bop

from surfemb_core.data.training import (
    CropConfig,
    TrainingCrops,
    index_instances,
    list_images,
    open_splits,
)
from surfemb_core.errors import ConfigError
from surfemb_core.train.schedule import set_learning_rates, warmup_factor
from surfemb_core.train.trainer import TrainConfig, Trainer, state_dict_sha256

HERE = Path(__file__).resolve().parent
pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def toy_bop(tmp_path_factory) -> Path:
    # 2 scenes x 2 images, written once per run in a subprocess (no GL context in this process)
    return shared_toy_bop(tmp_path_factory)


def _crops(root: Path, n_images: int | None = None, fixed: bool = False, n_pos: int = 128,
           n_neg: int = 128):
    from surfemb_core.objects.model import load_bop_models

    splits = open_splits([root], "train_pbr")
    objects = load_bop_models(root / "models")
    cfg = CropConfig(res=64, n_pos=n_pos, n_neg=n_neg, min_px_visib=200, augment=not fixed,
                     max_angle=0.0 if fixed else math.pi, offset_scale=0.0 if fixed else 1.0)
    images = list_images(splits)[:n_images]
    inst = index_instances(splits, images, list(objects), cfg)
    return objects, TrainingCrops(splits, objects, list(objects), inst, cfg, seed=0)


def _model(objects, seed: int = 0):
    from surfemb_core.models.surfemb import SurfEmbModel

    torch.manual_seed(seed)
    return SurfEmbModel(list(objects), width=0.25)


def test_warmup_is_linear_then_constant():
    assert warmup_factor(0, 4) == 0.25
    assert warmup_factor(3, 4) == 1.0
    assert warmup_factor(100, 4) == 1.0
    assert warmup_factor(0, 0) == 1.0
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.Adam([{"params": [p]}, {"params": [torch.nn.Parameter(torch.zeros(1))]}])
    set_learning_rates(opt, [1e-4, 3e-5], 999, 2000)
    assert [g["lr"] for g in opt.param_groups] == pytest.approx([5e-5, 1.5e-5])
    with pytest.raises(ConfigError):
        warmup_factor(-1, 10)


def test_config_is_validated():
    with pytest.raises(ConfigError):
        TrainConfig(steps=0)
    with pytest.raises(ConfigError):
        TrainConfig(lr_query=-1.0)
    with pytest.raises(ConfigError):
        TrainConfig(export_dtype="int8")


def test_tiny_model_loss_halves_on_one_scene(toy_bop, tmp_path):
    # Overfitting check: one image of one scene (3 instances), fixed crops, tiny model, CPU.
    # 100 steps; the mean loss of steps 1-5 against that of steps 96-100 (about 5.4 -> 1.9 on
    # this machine: a ratio of 0.35, well below the 0.5 asserted).
    objects, crops = _crops(toy_bop, n_images=1, fixed=True)
    cfg = TrainConfig(steps=100, batch_size=3, lr_query=1e-3, lr_key=1e-4, warmup_steps=0,
                      ckpt_every=10_000, val_every=0, log_every=5, workers=0)
    result = Trainer(_model(objects), objects, crops, None, cfg, tmp_path / "run").run()
    first, last = float(result.history[0]["train_loss"]), float(result.history[-1]["train_loss"])
    assert first > 4.0  # about log(129) + log(2) at the start
    assert last <= 0.5 * first, [r["train_loss"] for r in result.history]
    assert (tmp_path / "run" / "model.pt").is_file()


def test_checkpoints_logs_and_exact_resume_after_interruption(toy_bop, tmp_path, monkeypatch):
    objects, crops = _crops(toy_bop, n_pos=32, n_neg=32)
    _, val = _crops(toy_bop, n_images=1, fixed=True, n_pos=32, n_neg=32)
    cfg = TrainConfig(steps=6, batch_size=2, warmup_steps=4, ckpt_every=2, val_every=3,
                      val_samples=2, log_every=1, workers=0, keep_checkpoints=2)

    # Uninterrupted reference run.
    ref = Trainer(_model(objects), objects, crops, val, cfg, tmp_path / "ref").run()
    assert ref.step == 6
    with open(tmp_path / "ref" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [1, 2, 3, 4, 5, 6]
    assert rows[2]["val_loss"] and rows[5]["val_loss"] and not rows[0]["val_loss"]
    assert sorted(p.name for p in (tmp_path / "ref" / "checkpoints").iterdir()) == [
        "step_00000004.pt", "step_00000006.pt"]

    # Interrupted run: the optimiser step 5 raises (as a kill would stop it) -> last ckpt 4.
    run_dir = tmp_path / "cut"
    calls = {"n": 0}
    real_step = torch.optim.Adam.step

    def dying_step(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise KeyboardInterrupt
        return real_step(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        Trainer(_model(objects), objects, crops, val, cfg, run_dir).run()
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    assert json.loads((run_dir / "latest.json").read_text())["step"] == 4

    with pytest.raises(ConfigError):  # a run dir with a run needs --resume
        Trainer(_model(objects), objects, crops, val, cfg, run_dir).run()
    # Resume with a differently initialised model: the weights must come from the checkpoint.
    resumed = Trainer(_model(objects, seed=1), objects, crops, val, cfg, run_dir,
                      resume=True).run()
    assert resumed.step == 6
    assert resumed.weights_sha256 == ref.weights_sha256
    with open(run_dir / "log.csv") as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [1, 2, 3, 4, 5, 6]

    from surfemb_core.models.checkpoint import load_checkpoint

    loaded = load_checkpoint(run_dir / "model.pt", objects, exact_objects=True)
    assert loaded.step == 6
    assert state_dict_sha256(loaded.model) == ref.weights_sha256
