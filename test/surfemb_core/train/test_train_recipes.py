"""The cheaper training recipes: schedules, shared negatives, CPU-time budget, fine-tuning."""

from __future__ import annotations

import math

import pytest
import torch
from test_train_trainer import _crops, _model, toy_bop  # noqa: F401 (fixture)

from surfemb_core.data.training import TrainingBatch
from surfemb_core.errors import CheckpointError, ConfigError
from surfemb_core.train.schedule import lr_factor
from surfemb_core.train.trainer import (
    TrainConfig,
    Trainer,
    batch_loss,
    load_initial_weights,
    shared_negative_rows,
    state_dict_sha256,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def test_cosine_and_onecycle_schedules():
    # cosine: warm-up as the constant schedule, then 1 -> min at total_steps, min afterwards
    assert lr_factor(0, 4, "cosine", 14) == lr_factor(0, 4, "constant") == 0.25
    assert lr_factor(4, 4, "cosine", 14) == 1.0
    assert lr_factor(9, 4, "cosine", 14) == pytest.approx(0.5)
    assert lr_factor(14, 4, "cosine", 14, 0.1) == pytest.approx(0.1)
    assert lr_factor(100, 4, "cosine", 14, 0.1) == pytest.approx(0.1)
    # one-cycle: warm-up starts at min_factor and reaches 1 at the end of the warm-up
    assert lr_factor(0, 5, "onecycle", 20, 0.2) == pytest.approx(0.2)
    assert lr_factor(4, 5, "onecycle", 20, 0.2) == pytest.approx(1.0)
    assert lr_factor(20, 5, "onecycle", 20, 0.2) == pytest.approx(0.2)
    # monotone decay after the warm-up
    f = [lr_factor(s, 3, "cosine", 30) for s in range(3, 31)]
    assert all(a >= b for a, b in zip(f, f[1:]))
    with pytest.raises(ConfigError):
        lr_factor(0, 10, "cosine", 5)  # decay shorter than the warm-up
    with pytest.raises(ConfigError):
        lr_factor(0, 0, "linear", 5)
    with pytest.raises(ConfigError):
        TrainConfig(steps=10, warmup_steps=20, lr_schedule="cosine")
    with pytest.raises(ConfigError):
        TrainConfig(time_clock="gpu")
    with pytest.raises(ConfigError):
        TrainConfig(min_lr_factor=1.5, lr_schedule="cosine")


def test_shared_negative_rows():
    first, inverse = shared_negative_rows(torch.tensor([2, 0, 2, 1, 0]))
    assert first.tolist() == [0, 1, 3]
    assert inverse.tolist() == [0, 1, 0, 2, 1]


def _random_batch(b: int = 5, res: int = 32, p: int = 8, n: int = 16) -> TrainingBatch:
    g = torch.Generator().manual_seed(0)
    mask = torch.zeros(b, res, res, dtype=torch.bool)
    mask[:, 8:24, 8:24] = True
    return TrainingBatch(
        images=torch.randint(0, 255, (b, res, res, 3), generator=g, dtype=torch.uint8),
        mask=mask, pos_yx=torch.randint(8, 24, (b, p, 2), generator=g),
        pos_coords=torch.rand(b, p, 3, generator=g) * 2 - 1,
        neg_coords=torch.rand(b, n, 3, generator=g) * 2 - 1,
        obj_idx=torch.tensor([1, 0, 1, 2, 0]))


def test_shared_negatives_equal_the_authors_loss_on_the_first_crops_negatives():
    from surfemb_core.models.surfemb import SurfEmbModel

    torch.manual_seed(0)
    model = SurfEmbModel([1, 2, 3], width=0.125).eval()
    batch = _random_batch()
    shared = batch_loss(model, batch, 0.0, None, share_negatives=True)
    # The same loss, computed the authors' way on a batch whose every crop carries the
    # negatives of its object's first crop:
    first_of = {}
    rows = [first_of.setdefault(int(o), b) for b, o in enumerate(batch.obj_idx.tolist())]
    copied = TrainingBatch(batch.images, batch.mask, batch.pos_yx, batch.pos_coords,
                           batch.neg_coords[rows], batch.obj_idx)
    ref = batch_loss(model, copied, 0.0, None, share_negatives=False)
    torch.testing.assert_close(shared.total, ref.total, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(shared.embedding, ref.embedding, rtol=1e-5, atol=1e-6)
    # ... and differs from the per-crop negatives (the batch's crops have different ones)
    own = batch_loss(model, batch, 0.0, None, share_negatives=False)
    assert not torch.allclose(own.embedding, shared.embedding)
    # gradients reach the key models through both positives and shared negatives
    shared.total.backward()
    for j in range(3):
        assert model.key_models[j].net[0].linear.weight.grad.abs().sum() > 0


def test_cheap_recipe_resumes_exactly(toy_bop, tmp_path, monkeypatch):  # noqa: F811
    objects, crops = _crops(toy_bop, n_pos=16, n_neg=32)
    cfg = TrainConfig(steps=6, batch_size=3, warmup_steps=2, ckpt_every=2, val_every=0,
                      log_every=1, workers=0, lr_schedule="cosine", min_lr_factor=0.1,
                      share_negatives=True, lr_query=3e-4, lr_key=3e-4, seed=3)
    ref = Trainer(_model(objects), objects, crops, None, cfg, tmp_path / "ref").run()
    assert ref.step == 6 and ref.elapsed_cpu_s > 0
    lrs = [float(r["lr_query"]) for r in ref.history]
    assert lrs[1] == pytest.approx(3e-4) and lrs[-1] < lrs[2]  # decays after the warm-up

    calls = {"n": 0}
    real_step = torch.optim.Adam.step

    def dying_step(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real_step(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", dying_step)
    with pytest.raises(KeyboardInterrupt):
        Trainer(_model(objects), objects, crops, None, cfg, tmp_path / "cut").run()
    monkeypatch.setattr(torch.optim.Adam, "step", real_step)
    resumed = Trainer(_model(objects, seed=5), objects, crops, None, cfg, tmp_path / "cut",
                      resume=True).run()
    assert resumed.weights_sha256 == ref.weights_sha256


def test_cpu_time_budget_stops_the_run(toy_bop, tmp_path):  # noqa: F811
    objects, crops = _crops(toy_bop, n_pos=16, n_neg=16)
    cfg = TrainConfig(steps=1000, batch_size=2, warmup_steps=0, ckpt_every=1000, val_every=0,
                      log_every=50, workers=0, max_time_s=1e-3, time_clock="process")
    result = Trainer(_model(objects), objects, crops, None, cfg, tmp_path / "run").run()
    assert result.step == 1  # the first step alone uses more than 1 ms of CPU
    assert result.elapsed_cpu_s > 1e-3
    assert (tmp_path / "run" / "model.pt").is_file()


def test_fine_tuning_starts_from_the_checkpoint_weights(toy_bop, tmp_path):  # noqa: F811
    from surfemb_core.models.surfemb import SurfEmbModel

    objects, crops = _crops(toy_bop, n_pos=16, n_neg=16)
    cfg = TrainConfig(steps=1, batch_size=2, warmup_steps=0, val_every=0, workers=0)
    first = Trainer(_model(objects), objects, crops, None, cfg, tmp_path / "a").run()
    fresh = _model(objects, seed=9)
    assert state_dict_sha256(fresh) != first.weights_sha256
    spec = load_initial_weights(fresh, tmp_path / "a" / "model.pt", objects)
    assert spec["step"] == 1
    assert state_dict_sha256(fresh) == first.weights_sha256
    torch.manual_seed(0)
    with pytest.raises(CheckpointError):
        load_initial_weights(SurfEmbModel(list(objects), width=0.125),
                             tmp_path / "a" / "model.pt", objects)


def test_bf16_autocast_on_cpu_gives_a_finite_close_loss():
    from surfemb_core.models.surfemb import SurfEmbModel

    torch.manual_seed(0)
    model = SurfEmbModel([1, 2, 3], width=0.125).eval()
    batch = _random_batch()
    ref = batch_loss(model, batch, 0.0, None)
    bf = batch_loss(model, batch, 0.0, None, amp=True, amp_dtype=torch.bfloat16)
    assert math.isfinite(float(bf.total.detach()))
    bt, rt = float(bf.total.detach()), float(ref.total.detach())
    assert abs(bt - rt) < 0.05 * rt
