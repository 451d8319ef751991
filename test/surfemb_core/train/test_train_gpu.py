"""The CUDA path of the trainer: AMP (float16 + GradScaler, bfloat16), pinned memory, resume.

Marked ``gpu``: deselected by default (``-m 'not slow and not gpu'`` in pyproject.toml) and
skipped with a reason when torch sees no CUDA device. Run on a GPU machine with
``python -m pytest test/surfemb_core/train/test_train_gpu.py -m gpu -q``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from surfemb_core.train.trainer import TrainConfig, Trainer, batch_loss

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture(scope="module")
def toy_bop(tmp_path_factory) -> Path:
    here = Path(__file__).resolve().parent
    root = tmp_path_factory.mktemp("toy_bop_gpu")
    code = ("import sys; sys.path.insert(0, sys.argv[1]); import train_bop_fixture as f; "
            "f.write_toy_bop(sys.argv[2], n_scenes=1, n_images=2, size=128)")
    subprocess.run([sys.executable, "-c", code, str(here), str(root)], check=True)
    return root


def _crops(root: Path):
    from surfemb_core.data.training import (
        CropConfig,
        TrainingCrops,
        index_instances,
        list_images,
        open_splits,
    )
    from surfemb_core.objects.model import load_bop_models

    splits = open_splits([root], "train_pbr")
    objects = load_bop_models(root / "models")
    cfg = CropConfig(res=64, n_pos=32, n_neg=64, min_px_visib=200)
    inst = index_instances(splits, list_images(splits), list(objects), cfg)
    return objects, TrainingCrops(splits, objects, list(objects), inst, cfg, seed=0)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_autocast_loss_on_cuda_is_finite_and_close_to_float32(dtype):
    from surfemb_core.data.training import TrainingBatch
    from surfemb_core.models.surfemb import SurfEmbModel

    torch.manual_seed(0)
    dev = torch.device("cuda")
    model = SurfEmbModel([1, 2, 3], width=0.25).to(dev).eval()
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(4, 64, 64, dtype=torch.bool)
    mask[:, 16:48, 16:48] = True
    batch = TrainingBatch(
        images=torch.randint(0, 255, (4, 64, 64, 3), generator=g, dtype=torch.uint8),
        mask=mask, pos_yx=torch.randint(16, 48, (4, 32, 2), generator=g),
        pos_coords=torch.rand(4, 32, 3, generator=g) * 2 - 1,
        neg_coords=torch.rand(4, 64, 3, generator=g) * 2 - 1,
        obj_idx=torch.tensor([0, 1, 2, 0])).pin_memory().to(dev, non_blocking=True)
    ref = batch_loss(model, batch, 0.0, None)
    amp = batch_loss(model, batch, 0.0, None, amp=True, amp_dtype=dtype, share_negatives=True)
    assert math.isfinite(float(amp.total))
    assert abs(float(amp.total) - float(ref.total)) < 0.1 * float(ref.total)


@pytest.mark.parametrize("amp_dtype", ["float16", "bfloat16"])
def test_trainer_on_cuda_with_amp_checkpoints_and_resumes(toy_bop, tmp_path, amp_dtype):
    from surfemb_core.models.checkpoint import load_checkpoint
    from surfemb_core.models.surfemb import SurfEmbModel
    from surfemb_core.train.distributed import init_distributed

    objects, crops = _crops(toy_bop)
    ctx = init_distributed("cuda")
    cfg = TrainConfig(steps=4, batch_size=3, warmup_steps=1, ckpt_every=2, val_every=0,
                      log_every=1, workers=1, amp=True, amp_dtype=amp_dtype,
                      share_negatives=True, lr_schedule="cosine")
    torch.manual_seed(0)
    t = Trainer(SurfEmbModel(list(objects), width=0.25), objects, crops, None, cfg,
                tmp_path / "run", ctx)
    assert t.amp and t.scaler.is_enabled() == (amp_dtype == "float16")
    r = t.run()
    assert r.step == 4 and all(math.isfinite(float(h["train_loss"])) for h in r.history)
    # resume to 6 steps from the checkpoint written at step 4 (scaler state included)
    cfg6 = dataclasses.replace(cfg, steps=6)
    r6 = Trainer(SurfEmbModel(list(objects), width=0.25), objects, crops, None, cfg6,
                 tmp_path / "run", ctx, resume=True).run()
    assert r6.step == 6
    assert json.loads((tmp_path / "run" / "latest.json").read_text())["step"] == 6
    loaded = load_checkpoint(tmp_path / "run" / "model.pt", objects)  # loads on the CPU
    assert loaded.step == 6


def test_train_benchmark_reports_cuda_steps_per_second():
    proc = subprocess.run([sys.executable, "-m", "benchmarks.train", "--device", "cuda",
                           "--widths", "0.25", "--steps", "2", "--no-data"], cwd=REPO,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["device"] == "cuda" and out["model_steps"][0]["steps_per_s"] > 0
