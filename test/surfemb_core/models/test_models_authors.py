"""Import of the authors' checkpoints, laid out exactly as SPEC §2.

The test writes a model with the authors' module layout (a ``cnn`` U-Net whose encoder is
registered twice, decoders registered as ``decoder{i}_<part>``, ``mlps.<j>.net.*`` Sirens),
fills it with random tensors, saves it as a Lightning checkpoint (with an ``AttributeDict``
from a stand-in ``pytorch_lightning`` module) and as the compact file, imports both, and checks
every tensor is used and the outputs equal the authors'-layout forward.
"""

import math
import os
import sys
import types
from collections import OrderedDict

import pytest
import torch
from torch import nn
from torch.nn import functional as F

from surfemb_core.cli import main as cli_main
from surfemb_core.errors import CheckpointError
from surfemb_core.models.authors import (
    export_authors_state_dict,
    import_authors_checkpoint,
    import_authors_state_dict,
    read_authors_checkpoint,
)
from surfemb_core.models.checkpoint import load_checkpoint
from surfemb_core.models.resnet import ResNet18

pytestmark = pytest.mark.usefixtures("one_torch_thread")


WIDTH = 0.25  # small channels keep the test fast; the layout is the same at 1.0
E = 5


def convrelu(i, o, k):
    return nn.Sequential(nn.Conv2d(i, o, k, padding=k // 2), nn.ReLU(inplace=True))


class AuthorsUNet(nn.Module):
    """The authors' ResNetUNet layout (SPEC §2), with its own forward."""

    def __init__(self, n_class, n_decoders):
        super().__init__()
        self.base_model = ResNet18(width=WIDTH, with_fc=True)  # torchvision names
        b = self.base_model
        self.layer0 = nn.Sequential(b.conv1, b.bn1, b.relu)
        self.layer1 = nn.Sequential(b.maxpool, b.layer1)
        self.layer2, self.layer3, self.layer4 = b.layer2, b.layer3, b.layer4
        c0, c1, c2, c3, c4 = b.channels
        s = [int(round(x * WIDTH)) for x in (512, 256, 256, 128, 64)]
        self.parts = []
        for i in range(n_decoders):
            d = dict(layer0_1x1=convrelu(c0, c0, 1), layer1_1x1=convrelu(c1, c1, 1),
                     layer2_1x1=convrelu(c2, c2, 1), layer3_1x1=convrelu(c3, c3, 1),
                     layer4_1x1=convrelu(c4, c4, 1), conv_up3=convrelu(c4 + c3, s[0], 3),
                     conv_up2=convrelu(s[0] + c2, s[1], 3), conv_up1=convrelu(s[1] + c1, s[2], 3),
                     conv_up0=convrelu(s[2] + c0, s[3], 3),
                     conv_original_size=convrelu(s[3], s[4], 3),
                     conv_last=nn.Conv2d(s[4], n_class, 1))
            for k, v in d.items():
                setattr(self, f"decoder{i}_{k}", v)
            self.parts.append(d)

    def forward(self, x, dec):
        l0 = self.layer0(x)
        l1 = self.layer1(l0)
        l2 = self.layer2(l1)
        l3 = self.layer3(l2)
        layers = [l0, l1, l2, l3, self.layer4(l3)]
        d = self.parts[dec]

        def up(t):
            return F.interpolate(t, scale_factor=2, mode="bilinear", align_corners=False)
        y = up(d["layer4_1x1"](layers[4]))
        for k in (3, 2, 1, 0):
            y = up(d[f"conv_up{k}"](torch.cat([y, d[f"layer{k}_1x1"](layers[k])], 1)))
        return d["conv_last"](d["conv_original_size"](y))


class Sine(nn.Module):
    def __init__(self, i, o):
        super().__init__()
        self.linear = nn.Linear(i, o)

    def forward(self, x):
        return torch.sin(30 * self.linear(x))


class Siren(nn.Module):
    def __init__(self, hidden=16):
        super().__init__()
        self.net = nn.Sequential(Sine(3, hidden), Sine(hidden, hidden), Sine(hidden, hidden),
                                 nn.Linear(hidden, E))

    def forward(self, x):
        return self.net(x)


class AuthorsModel(nn.Module):
    def __init__(self, n_objs, separate):
        super().__init__()
        self.n_objs, self.separate = n_objs, separate
        self.cnn = AuthorsUNet((E + 1) if separate else n_objs * (E + 1),
                               n_objs if separate else 1)
        self.mlps = nn.Sequential(*[Siren() for _ in range(n_objs)])

    def infer(self, img, obj_idx):
        """(mask (1,H,W), query (1,E,H,W)) as the authors' infer_cnn without the ensemble."""
        out = self.cnn(img, obj_idx if self.separate else 0)
        if not self.separate:
            ch = [obj_idx] + [self.n_objs + obj_idx * E + j for j in range(E)]
            out = out[:, ch]
        return out[:, 0], out[:, 1:]


def make_authors(n_objs=3, separate=True, seed=0):
    g = torch.Generator().manual_seed(seed)
    m = AuthorsModel(n_objs, separate).eval()
    with torch.no_grad():
        seen = set()
        for name, t in m.state_dict(keep_vars=True).items():
            if id(t) in seen or not t.is_floating_point():
                continue
            seen.add(id(t))
            t.copy_(torch.randn(t.shape, generator=g) * (0.1 if "weight" in name else 0.05))
            if name.endswith("running_var"):
                t.abs_().add_(0.5)
            if "mlps" in name and name.endswith("weight"):
                t.mul_(1 / (30 * math.sqrt(t.shape[1])))
    return m


def hparams(n_objs, separate):
    return dict(n_objs=n_objs, emb_dim=E, n_pos=1024, n_neg=1024, lr_cnn=3e-4, lr_mlp=3e-5,
                mlp_name="siren", mlp_hidden_features=16, mlp_hidden_layers=2, key_noise=1e-3,
                warmup_steps=2000, separate_decoders=separate, dataset="tless", res_crop=224)


@pytest.fixture
def lightning_attribute_dict(monkeypatch):
    """A stand-in pytorch_lightning AttributeDict (only for writing the file)."""
    cls = type("AttributeDict", (dict,), {"__module__": "pytorch_lightning.utilities.parsing"})
    names = ["pytorch_lightning", "pytorch_lightning.utilities",
             "pytorch_lightning.utilities.parsing"]
    for n in names:
        monkeypatch.setitem(sys.modules, n, types.ModuleType(n))
    sys.modules["pytorch_lightning.utilities.parsing"].AttributeDict = cls
    return cls


def _check_layout(sd, n_objs):
    assert "cnn.base_model.fc.weight" in sd and "cnn.layer0.0.weight" in sd
    assert "cnn.layer0.1.running_var" in sd and "cnn.layer1.1.0.conv1.weight" in sd
    assert "cnn.layer4.1.bn2.num_batches_tracked" in sd
    assert f"cnn.decoder{n_objs - 1}_conv_last.bias" in sd or "cnn.decoder0_conv_last.bias" in sd
    assert "cnn.decoder0_layer3_1x1.0.weight" in sd and "cnn.decoder0_conv_up0.0.bias" in sd
    assert "mlps.0.net.2.linear.weight" in sd and "mlps.0.net.3.bias" in sd


def _assert_same_outputs(theirs, ours, n_objs):
    x = torch.randn(2, 3, 64, 64, generator=torch.Generator().manual_seed(5))
    pts = torch.rand(50, 3, generator=torch.Generator().manual_seed(6)) * 2 - 1
    with torch.no_grad():
        for j in range(n_objs):
            m_ref, q_ref = theirs.infer(x, j)
            m, q = ours.query(x, torch.full((2,), j))
            torch.testing.assert_close(m, m_ref, rtol=0, atol=1e-6)
            torch.testing.assert_close(q, q_ref, rtol=0, atol=1e-6)
            torch.testing.assert_close(ours.keys(j, pts), theirs.mlps[j](pts), rtol=0, atol=1e-6)


@pytest.mark.parametrize("separate", [True, False])
def test_lightning_ckpt_imports_every_tensor(tmp_path, lightning_attribute_dict, separate):
    n = 3
    theirs = make_authors(n, separate)
    sd = theirs.state_dict()
    _check_layout(sd, n)
    assert torch.equal(sd["cnn.layer2.0.downsample.1.running_mean"],
                       sd["cnn.base_model.layer2.0.downsample.1.running_mean"])
    opt = torch.optim.Adam(theirs.parameters())
    ckpt = {"epoch": 4, "global_step": 1000, "pytorch-lightning_version": "1.5.10",
            "state_dict": sd, "optimizer_states": [opt.state_dict()],
            "lr_schedulers": [{"last_epoch": 1000, "lr_lambdas": [None, None]}],
            "callbacks": {"ModelCheckpoint{'monitor': 'valid_loss'}": {
                "best_model_score": torch.tensor(0.5), "dirpath": "data/models"}},
            "hparams_name": "kwargs",
            "hyper_parameters": lightning_attribute_dict(hparams(n, separate))}
    torch.save(ckpt, tmp_path / "tless.ckpt")
    for k in list(sys.modules):  # the reader never needs the Lightning package
        if k.startswith("pytorch_lightning"):
            del sys.modules[k]
    raw = read_authors_checkpoint(tmp_path / "tless.ckpt")
    assert raw.kind == "lightning" and type(raw.hparams) is dict and raw.global_step == 1000
    ours, report = import_authors_checkpoint(tmp_path / "tless.ckpt", [1, 5, 9])
    assert ours.obj_ids == [1, 5, 9] and ours.arch.separate_decoders == separate
    # every tensor accounted for: mapped + verified duplicates = all of the file's tensors
    assert report.n_mapped + report.n_duplicates == report.n_tensors == len(sd)
    assert report.n_mapped == len(ours.state_dict())
    _assert_same_outputs(theirs, ours, n)
    # re-export: one-to-one the file's tensors
    back = export_authors_state_dict(ours)
    assert set(back) == set(sd)
    for k, v in sd.items():
        assert torch.equal(back[k], v), k


def test_compact_file_and_cli(tmp_path):
    theirs = make_authors(2, True, seed=1)
    torch.save({"state_dict": theirs.state_dict(), "hyper_parameters": hparams(2, True)},
               tmp_path / "c.compact.ckpt")
    out = tmp_path / "imported.pt"
    rc = cli_main(["import-checkpoint", "--authors", str(tmp_path / "c.compact.ckpt"),
                   "--obj-ids", "4,2", "--out", str(out)])
    assert rc == 0 and out.is_file()
    loaded = load_checkpoint(out)
    assert loaded.model.obj_ids == [4, 2] and loaded.spec["source"].startswith("authors:")
    assert loaded.spec["training"]["authors_hparams"]["dataset"] == "tless"
    _assert_same_outputs(theirs, loaded.model, 2)


def test_import_errors(tmp_path):
    theirs = make_authors(2, True, seed=2)
    hp = hparams(2, True)
    sd = dict(theirs.state_dict())
    with pytest.raises(CheckpointError, match="n_objs=2 but 3"):
        import_authors_state_dict(sd, hp, [1, 2, 3])
    bad = dict(sd)
    bad["cnn.layer3.0.conv1.weight"] = bad["cnn.layer3.0.conv1.weight"] + 1
    with pytest.raises(CheckpointError, match="differ"):
        import_authors_state_dict(bad, hp, [1, 2])
    bad = dict(sd)
    bad["cnn.decoder0_extra.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match="unexpected.*decoder0_extra"):
        import_authors_state_dict(bad, hp, [1, 2])
    bad = dict(sd)
    del bad["mlps.1.net.3.bias"]
    with pytest.raises(CheckpointError, match="missing.*key_models.1.net.3.bias"):
        import_authors_state_dict(bad, hp, [1, 2])
    marker = tmp_path / "PWNED"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))
    torch.save({"state_dict": sd, "hyper_parameters": {"n_objs": 2, "x": Evil()}},
               tmp_path / "evil.ckpt")
    with pytest.raises(CheckpointError, match="refusing"):
        read_authors_checkpoint(tmp_path / "evil.ckpt")
    assert not marker.exists()
    od = OrderedDict(sd)  # OrderedDict state dicts are fine
    torch.save({"state_dict": od, "hyper_parameters": hp}, tmp_path / "od.ckpt")
    assert read_authors_checkpoint(tmp_path / "od.ckpt").kind == "compact"


def test_layout_rule_every_tensor_present(tmp_path):
    """docs/models.md: missing tensors raise, duplicates and the fc head included."""
    theirs = make_authors(2, True, seed=3)
    hp = hparams(2, True)
    sd = dict(theirs.state_dict())
    no_dups = {k: v for k, v in sd.items() if not k.startswith("cnn.layer2.")}
    n_cut = len(sd) - len(no_dups)
    assert n_cut == 30                                   # the 30 duplicated layer2 tensors
    with pytest.raises(CheckpointError, match=rf"missing encoder duplicates {n_cut}: "
                                              r"cnn\.layer2\.0\.bn1\.bias, .*\(24 more\)"):
        import_authors_state_dict(no_dups, hp, [1, 2])
    no_fc = {k: v for k, v in sd.items() if not k.startswith("cnn.base_model.fc.")}
    with pytest.raises(CheckpointError, match=r"missing 2: query_model\.encoder\.fc\.bias"):
        import_authors_state_dict(no_fc, hp, [1, 2])
    bad = dict(sd)
    for i in range(8):
        bad[f"cnn.decoder0_extra{i}.weight"] = torch.zeros(1)
    with pytest.raises(CheckpointError, match=r"unexpected 8: .*\(2 more\)"):
        import_authors_state_dict(bad, hp, [1, 2])


def test_emb_dim_and_n_objs_come_from_the_tensors(caplog):
    import logging

    theirs = make_authors(2, True, seed=4)
    sd = dict(theirs.state_dict())
    hp = {k: v for k, v in hparams(2, True).items() if k not in ("emb_dim", "n_objs")}
    with caplog.at_level(logging.WARNING):
        ours, _ = import_authors_state_dict(sd, hp, [1, 2])
    assert ours.emb_dim == E and ours.n_objs == 2          # not the default 12
    msgs = " ".join(r.getMessage() for r in caplog.records)
    assert "no 'emb_dim' hyper-parameter; using 5" in msgs and "no 'n_objs'" in msgs
    _assert_same_outputs(theirs, ours, 2)
    with pytest.raises(CheckpointError, match=r"emb_dim=12 but the key models' output layer"):
        import_authors_state_dict(sd, dict(hparams(2, True), emb_dim=12), [1, 2])
    with pytest.raises(CheckpointError, match="n_objs=2 but 1 object ids"):
        import_authors_state_dict(sd, hp, [1])             # without n_objs: counted, checked
    # a decoder whose output does not fit the key models' emb_dim names emb_dim
    bad = dict(sd)
    bad["cnn.decoder0_conv_last.weight"] = bad["cnn.decoder0_conv_last.weight"][:-1]
    with pytest.raises(CheckpointError, match=r"conv_last has 5 output channels, but "
                                              r"emb_dim=5 .* needs 6"):
        import_authors_state_dict(bad, hparams(2, True), [1, 2])


def test_project_checkpoint_given_to_import_gets_a_hint(tmp_path, capsys):
    from surfemb_core.models import SurfEmbModel
    from surfemb_core.models.checkpoint import save_checkpoint

    p = save_checkpoint(tmp_path / "mine.pt", SurfEmbModel([1], width=0.125,
                                                           mlp_hidden_features=16))
    with pytest.raises(CheckpointError, match="already a project checkpoint"):
        read_authors_checkpoint(p)
    rc = cli_main(["import-checkpoint", "--authors", str(p), "--obj-ids", "1", "--out",
                   str(tmp_path / "o.pt")])
    assert rc == 1 and "already a project checkpoint" in capsys.readouterr().err
