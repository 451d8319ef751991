"""Project checkpoints: round trip, spec checks, safe loading (malicious pickles refused)."""

import os
import pickle
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from surfemb_core.errors import CheckpointError, ConfigError, MissingFileError
from surfemb_core.models import SurfEmbModel
from surfemb_core.models.checkpoint import (
    build_spec,
    load_checkpoint,
    read_spec,
    save_checkpoint,
)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _objects():
    return [SimpleNamespace(obj_id=i, name=f"o{i}", mesh_hash=f"{i:064x}",
                            center=np.array([i, 0.5, -1.0]), radius=10.0 * i) for i in (1, 2, 3)]


def _model(**kw):
    torch.manual_seed(0)
    return SurfEmbModel([1, 2, 3], emb_dim=6, width=0.25, mlp_hidden_features=32, **kw).eval()


@pytest.mark.parametrize("separate", [True, False])
def test_round_trip_identical_outputs(tmp_path, separate):
    m = _model(separate_decoders=separate)
    # make BN statistics non-trivial so that buffers matter
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.running_mean.uniform_(-0.2, 0.2)
                mod.running_var.uniform_(0.5, 1.5)
    opt = torch.optim.Adam(m.parameters())
    path = save_checkpoint(tmp_path / "c.pt", m, objects=_objects(), step=42,
                           training={"lr_cnn": 1e-4, "batch": 16, "root": tmp_path},
                           extra={"optimizer": opt.state_dict()})
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]
    loaded = load_checkpoint(path, objects=_objects())
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    idx = torch.tensor([2, 0])
    with torch.no_grad():
        for a, b in zip(m.query(x, idx), loaded.model.query(x, idx)):
            assert torch.equal(a, b)
        pts = torch.rand(20, 3)
        assert torch.equal(m.keys(1, pts), loaded.model.keys(1, pts))
    assert loaded.step == 42 and loaded.spec["training"]["root"] == str(tmp_path)
    assert loaded.model.obj_ids == [1, 2, 3] and loaded.model.arch == m.arch
    assert "optimizer" in loaded.extra and len(loaded.sha256) == 64
    c, r = loaded.normalisation(2)
    assert r == 20.0 and c.tolist() == [2.0, 0.5, -1.0]
    spec = read_spec(path)
    assert [o["mesh_hash"] for o in spec["objects"]] == [o.mesh_hash for o in _objects()]
    assert spec["format_version"] == 1 and spec["emb_dim"] == 6


def test_fp16_storage_halves_size(tmp_path):
    m = _model()
    p32 = save_checkpoint(tmp_path / "a.pt", m, objects=_objects())
    p16 = save_checkpoint(tmp_path / "b.pt", m, objects=_objects(), dtype=torch.float16)
    assert p16.stat().st_size < 0.6 * p32.stat().st_size
    loaded = load_checkpoint(p16)
    assert loaded.spec["dtype"] == "float16"
    w = loaded.model.query_model.encoder.conv1.weight
    assert w.dtype == torch.float32
    torch.testing.assert_close(w, m.query_model.encoder.conv1.weight, rtol=1e-3, atol=1e-4)


def test_spec_mismatch_errors_name_the_problem(tmp_path):
    path = save_checkpoint(tmp_path / "c.pt", _model(), objects=_objects())
    objs = _objects()
    objs[1].mesh_hash = "f" * 64
    with pytest.raises(CheckpointError, match="object 2 .*not the mesh"):
        load_checkpoint(path, objects=objs)
    extra = _objects() + [SimpleNamespace(obj_id=9, name="x", mesh_hash="0", center=np.zeros(3),
                                          radius=1.0)]
    with pytest.raises(CheckpointError, match=r"\[9\] are not in the checkpoint"):
        load_checkpoint(path, objects=extra)
    objs = _objects()
    objs[0].radius = 11.0
    with pytest.raises(CheckpointError, match="normalisation"):
        load_checkpoint(path, objects=objs)
    with pytest.raises(CheckpointError, match="differ"):
        load_checkpoint(path, objects=_objects()[:2], exact_objects=True)
    load_checkpoint(path, objects=_objects()[:2])  # a subset of the objects is fine


def test_not_a_checkpoint(tmp_path):
    with pytest.raises(MissingFileError):
        load_checkpoint(tmp_path / "none.pt")
    torch.save({"state_dict": {}, "hyper_parameters": {}}, tmp_path / "authors.ckpt")
    with pytest.raises(CheckpointError, match="import-checkpoint"):
        load_checkpoint(tmp_path / "authors.ckpt")
    (tmp_path / "junk.pt").write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="not a readable torch file") as info:
        load_checkpoint(tmp_path / "junk.pt")
    assert "refusing" not in str(info.value) and info.value.__cause__ is not None


def test_load_failures_say_what_happened_and_keep_the_cause(tmp_path, monkeypatch):
    path = save_checkpoint(tmp_path / "m.pt", _model())
    # truncated file: a damaged torch file, not "pickled code"
    (tmp_path / "cut.pt").write_bytes(path.read_bytes()[:300])
    with pytest.raises(CheckpointError, match="not a readable torch file") as info:
        load_checkpoint(tmp_path / "cut.pt")
    assert isinstance(info.value.__cause__, RuntimeError)
    # a folder is not "not found"
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(CheckpointError, match="is a folder"):
        load_checkpoint(tmp_path / "dir.pt")
    # an I/O error is reported as one, with the OSError as the cause
    import errno

    def failing_load(*a, **k):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(torch, "load", failing_load)
    with pytest.raises(CheckpointError, match="cannot read the checkpoint: Input/output") as info:
        load_checkpoint(path)
    assert isinstance(info.value.__cause__, OSError) and "refusing" not in str(info.value)


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_not_run(tmp_path):
    marker = tmp_path / "PWNED"
    m = _model()
    good = save_checkpoint(tmp_path / "good.pt", m, objects=_objects())
    payload = torch.load(good, weights_only=True)
    payload["spec"]["objects"][0]["name"] = _Evil(marker)
    torch.save(payload, tmp_path / "evil.pt")                    # torch zip format
    with open(tmp_path / "evil_legacy.pt", "wb") as f:           # plain pickle
        pickle.dump({"format": "surfemb-ros-checkpoint", "x": _Evil(marker)}, f, protocol=2)
    # sanity: the payload really would run code under an unrestricted loader
    with open(tmp_path / "evil_legacy.pt", "rb") as f:
        assert b"system" in f.read()
    for name in ("evil.pt", "evil_legacy.pt"):
        with pytest.raises(CheckpointError, match="refusing"):
            load_checkpoint(tmp_path / name)
        with pytest.raises(CheckpointError, match="refusing"):
            read_spec(tmp_path / name)
    assert not marker.exists()


def test_build_spec_rejects_unknown_types():
    m = _model()
    with pytest.raises(ConfigError, match="only str"):
        build_spec(m, training={"f": object()})
    spec = build_spec(m)
    assert spec["objects"][0] == {"id": 1, "name": "obj_000001", "mesh_hash": None,
                                  "center": None, "radius": None}
