"""Inference API: input normalisation, rotation TTA, key cache."""

import numpy as np
import pytest
import torch

from surfemb_core.errors import ShapeError
from surfemb_core.models import (
    ObjectKeyCache,
    QueryOutput,
    SurfEmbModel,
    infer_queries,
    normalize_crops,
    object_keys,
)
from surfemb_core.models.inference import query_with_tta

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class PointwiseModel(torch.nn.Module):
    """Per-pixel model (a 1x1 conv): rotation-equivariant by construction."""

    def __init__(self, emb_dim=4):
        super().__init__()
        self.obj_ids = [1, 2]
        self.emb_dim = emb_dim
        self.conv = torch.nn.Conv2d(3, 1 + emb_dim, 1)
        with torch.no_grad():
            self.conv.weight.copy_(torch.randn(1 + emb_dim, 3, 1, 1,
                                               generator=torch.Generator().manual_seed(0)))

    def obj_indices(self, ids):
        return torch.tensor([self.obj_ids.index(i) for i in ids])

    def query(self, images, obj_idx):
        out = self.conv(images) + obj_idx.view(-1, 1, 1, 1).float()
        return out[:, 0], out[:, 1:]


@pytest.mark.parametrize("hw", [(32, 32), (32, 64)])
def test_tta_round_trip_exact_for_equivariant_model(hw):
    model = PointwiseModel()
    crops = np.random.default_rng(0).integers(0, 256, (3, *hw, 3), dtype=np.uint8)
    plain = infer_queries(model, crops, [1, 2, 1], tta=False)
    tta = infer_queries(model, crops, [1, 2, 1], tta=True)
    # every rotation gives the same pixels back, so the mean is the plain output (to 1 ulp)
    torch.testing.assert_close(tta.mask_logits, plain.mask_logits, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(tta.queries, plain.queries, rtol=1e-6, atol=1e-6)
    assert tta.queries.shape == (3, *hw, 4)


def test_tta_equals_mean_of_rotations_on_real_model():
    m = SurfEmbModel([1, 2], emb_dim=4, width=0.25).eval()
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(1))
    idx = torch.tensor([0, 1])
    mask, q = query_with_tta(m, x, idx, tta=True)
    ref_m, ref_q = [], []
    for k in range(4):
        with torch.no_grad():
            mk, qk = m.query(torch.rot90(x, k, (2, 3)), idx)
        ref_m.append(torch.rot90(mk, -k, (1, 2)))
        ref_q.append(torch.rot90(qk, -k, (2, 3)))
    torch.testing.assert_close(mask, torch.stack(ref_m).mean(0), rtol=0, atol=1e-5)
    torch.testing.assert_close(q, torch.stack(ref_q).mean(0), rtol=0, atol=1e-5)
    # rotating the input by 90 degrees rotates the TTA output exactly (same four rotations)
    mask_r, q_r = query_with_tta(m, torch.rot90(x, 1, (2, 3)), idx, tta=True)
    torch.testing.assert_close(mask_r, torch.rot90(mask, 1, (1, 2)), rtol=0, atol=1e-5)
    torch.testing.assert_close(q_r, torch.rot90(q, 1, (2, 3)), rtol=0, atol=1e-5)


def test_infer_queries_restores_mode_and_checks_input():
    m = SurfEmbModel([1], emb_dim=4, width=0.25).train()
    out = infer_queries(m, np.zeros((1, 32, 32, 3), np.uint8), 1, tta=False)
    assert isinstance(out, QueryOutput) and m.training
    assert out.mask_logits.dtype == torch.float32 and out.mask_prob.shape == (1, 32, 32)
    with pytest.raises(ShapeError):
        infer_queries(m, np.zeros((2, 32, 32, 3), np.uint8), [1], tta=False)
    with pytest.raises(ShapeError):
        normalize_crops(np.zeros((2, 32, 32, 4), np.uint8))


def test_normalize_crops_uint8_and_float_agree():
    rgb = np.random.default_rng(2).integers(0, 256, (2, 8, 8, 3), dtype=np.uint8)
    a = normalize_crops(rgb)
    b = normalize_crops(torch.from_numpy(rgb.astype(np.float32) / 255))
    torch.testing.assert_close(a, b)
    assert a.shape == (2, 3, 8, 8)
    torch.testing.assert_close(a[0, 1, 0, 0], torch.tensor((rgb[0, 0, 0, 1] / 255 - 0.456)
                                                           / 0.224, dtype=torch.float32))


def test_key_cache_memory_disk_and_invalidation(tmp_path):
    m = SurfEmbModel([3, 7], emb_dim=4, width=0.25, mlp_hidden_features=32)
    pts = np.random.default_rng(0).uniform(-1, 1, (500, 3)).astype(np.float32)
    cache = ObjectKeyCache(tmp_path)
    k1 = cache.get(m, 7, pts)
    assert k1.shape == (500, 4) and cache.misses == 1
    with torch.no_grad():
        torch.testing.assert_close(k1, m.keys(1, torch.from_numpy(pts)))
    assert cache.get(m, 7, pts) is k1 and cache.hits == 1
    assert len(list(tmp_path.glob("keys_obj000007_*.npy"))) == 1
    fresh = ObjectKeyCache(tmp_path)          # new process: served from disk
    torch.testing.assert_close(fresh.get(m, 7, pts), k1)
    assert fresh.misses == 0
    with torch.no_grad():                     # new weights -> new checkpoint hash -> recompute
        m.key_models[1].net[3].bias.add_(1.0)
    k2 = cache.get(m, 7, pts)
    assert cache.misses == 2
    torch.testing.assert_close(k2, k1 + 1.0, rtol=0, atol=1e-5)
    torch.testing.assert_close(object_keys(m, 3, pts), m.keys(0, torch.from_numpy(pts)).detach())


def test_key_cache_is_bounded_and_hashes_weights_once(monkeypatch):
    from surfemb_core.models import inference as inf

    m = SurfEmbModel([3, 7], emb_dim=4, width=0.25, mlp_hidden_features=32)
    rng = np.random.default_rng(0)
    sets = [rng.uniform(-1, 1, (50, 3)).astype(np.float32) for _ in range(3)]
    calls = []
    real = inf.key_model_hash
    monkeypatch.setattr(inf, "key_model_hash", lambda *a: calls.append(a[1]) or real(*a))
    cache = ObjectKeyCache(max_entries=2)
    for _ in range(5):
        cache.get(m, 7, sets[0])
    assert calls == [1] and cache.hits == 4            # the weights are hashed once, not per call
    cache.get(m, 7, sets[1])
    cache.get(m, 7, sets[0])                           # sets[0] becomes the most recent
    cache.get(m, 7, sets[2])                           # evicts sets[1], the least recent
    assert len(cache) == 2
    misses = cache.misses
    cache.get(m, 7, sets[0])
    assert cache.misses == misses                      # kept
    cache.get(m, 7, sets[1])
    assert cache.misses == misses + 1                  # evicted: computed again
    with torch.no_grad():                              # an in-place update re-hashes
        m.key_models[1].net[3].bias.add_(1.0)
    cache.get(m, 7, sets[0])
    assert calls == [1, 1]
    m2 = SurfEmbModel([3, 7], emb_dim=4, width=0.25, mlp_hidden_features=32)
    m2.load_state_dict(m.state_dict())                 # other weights loaded: re-hashed
    cache.get(m2, 7, sets[0])
    assert len(calls) == 3
    with pytest.raises(ShapeError):
        ObjectKeyCache(max_entries=0)


def test_normalisation_is_float64_then_cast_as_the_authors():
    """uint8 crops give exactly the authors' float64-normalised input, rounded once."""
    rgb = np.random.default_rng(3).integers(0, 256, (2, 16, 16, 3), dtype=np.uint8)
    ref = ((rgb / 255.0 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225]))
    ref = ref.astype(np.float32).transpose(0, 3, 1, 2)
    out = normalize_crops(rgb)
    assert out.dtype == torch.float32
    np.testing.assert_array_equal(out.numpy(), ref)
