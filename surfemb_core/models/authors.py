"""Import of the authors' SurfEmb checkpoints (Lightning ``.ckpt`` and compact files; SPEC §2).

Both files are pickles of ``{"state_dict": ..., "hyper_parameters": ...}`` (the Lightning one has
more entries: optimizer states, loops, callbacks). They are read with PyTorch's restricted
``weights_only`` unpickler, which accepts only tensor rebuild functions, ``OrderedDict`` and plain
types; Lightning's ``AttributeDict`` (a ``dict`` subclass from a package that is not installed)
is mapped to plain ``dict``. Anything else in the file is refused with CheckpointError.

Key mapping (authors -> project), every tensor accounted for:

- ``cnn.base_model.<torchvision name>`` -> ``query_model.encoder.<same name>``
- ``cnn.layer0.0.*`` / ``cnn.layer0.1.*`` / ``cnn.layer1.1.*`` / ``cnn.layer{2,3,4}.*``: the same
  encoder tensors a second time (``conv1``, ``bn1``, ``layer1``, ``layer2..4``); each is checked
  equal to its ``cnn.base_model`` twin and then mapped to that one copy.
- ``cnn.decoder<i>_<part>.*`` -> ``query_model.decoders.<i>.<part>.*``
- ``mlps.<j>.*`` -> ``key_models.<j>.*``

The rule: the file must hold exactly the authors' layout. Every tensor of it must be there
(the torchvision encoder with its ``fc`` head, every duplicate of the encoder, every decoder
part, every key model), and nothing else: a missing, unknown or differing tensor raises
:class:`CheckpointError` with the count and the first names. ``emb_dim`` and ``n_objs`` are read
from the tensors (the key models' output layer, the number of ``mlps.<j>``); hyper-parameters
that disagree with them raise, missing ones are reported with a warning.

The object ids are not in the files: the user supplies them (the authors used the sorted ids of
the dataset's models); ``mlps.<j>`` / ``decoder<j>`` belong to the j-th id.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from surfemb_core.errors import CheckpointError
from surfemb_core.models.checkpoint import FORMAT_NAME, name_list, safe_torch_load
from surfemb_core.models.resnet import BASE_WIDTHS
from surfemb_core.models.surfemb import SurfEmbModel

#: module paths under which Lightning versions define AttributeDict (mapped to ``dict``)
ATTRIBUTE_DICT_PATHS = (
    "pytorch_lightning.utilities.parsing.AttributeDict",
    "lightning_fabric.utilities.data.AttributeDict",
    "lightning.fabric.utilities.data.AttributeDict",
    "lightning.pytorch.utilities.parsing.AttributeDict",
)

#: authors' duplicate encoder prefixes -> the torchvision-named prefix they duplicate
_DUPLICATE_PREFIXES = (
    ("cnn.layer0.0.", "cnn.base_model.conv1."),
    ("cnn.layer0.1.", "cnn.base_model.bn1."),
    ("cnn.layer1.1.", "cnn.base_model.layer1."),
    ("cnn.layer2.", "cnn.base_model.layer2."),
    ("cnn.layer3.", "cnn.base_model.layer3."),
    ("cnn.layer4.", "cnn.base_model.layer4."),
)
_DECODER_PARTS = ("layer0_1x1", "layer1_1x1", "layer2_1x1", "layer3_1x1", "layer4_1x1",
                  "conv_up3", "conv_up2", "conv_up1", "conv_up0", "conv_original_size",
                  "conv_last")
_DECODER_RE = re.compile(r"^cnn\.decoder(\d+)_(" + "|".join(_DECODER_PARTS) + r")\.(.+)$")
_MLP_RE = re.compile(r"^mlps\.(\d+)\.(.+)$")

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AuthorsCheckpoint:
    """Raw content of an authors' file.

    Attributes:
        state_dict: authors' tensor names -> tensors.
        hparams: hyper-parameters as a plain dict.
        kind: "lightning" (full training checkpoint) or "compact".
        global_step: training steps done (Lightning files; 0 when unknown).
    """

    state_dict: dict[str, torch.Tensor]
    hparams: dict
    kind: str
    global_step: int = 0


@dataclass(frozen=True)
class ImportReport:
    """How the authors' tensors were used.

    Attributes:
        n_tensors: tensors in the file's state dict.
        n_mapped: tensors loaded into the project model.
        n_duplicates: duplicate encoder tensors verified equal to their twin.
        hparams: the file's hyper-parameters (plain dict).
    """

    n_tensors: int
    n_mapped: int
    n_duplicates: int
    hparams: dict


def _to_plain(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _to_plain(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_to_plain(v) for v in x]
    if isinstance(x, tuple):
        return tuple(_to_plain(v) for v in x)
    return x


def read_authors_checkpoint(path: str | Path) -> AuthorsCheckpoint:
    """Read an authors' ``.ckpt`` or compact file without executing pickled code.

    Raises:
        MissingFileError: no such file.
        CheckpointError: unsafe content or missing ``state_dict`` / ``hyper_parameters``.
    """
    path = Path(path)
    with torch.serialization.safe_globals([(dict, p) for p in ATTRIBUTE_DICT_PATHS]):
        payload = safe_torch_load(path, what="authors' checkpoint")
    if isinstance(payload, dict) and payload.get("format") == FORMAT_NAME:
        raise CheckpointError(f"{path} is already a project checkpoint ({FORMAT_NAME}): use it "
                              "as it is (--checkpoint, load_checkpoint); there is nothing to "
                              "import")
    if not isinstance(payload, dict) or not isinstance(payload.get("state_dict"), dict):
        raise CheckpointError(f"{path}: not an authors' SurfEmb checkpoint (no 'state_dict')")
    hp = payload.get("hyper_parameters")
    if not isinstance(hp, dict):
        raise CheckpointError(f"{path}: no 'hyper_parameters' dict in the file")
    sd = payload["state_dict"]
    bad = [k for k, v in sd.items() if not isinstance(v, torch.Tensor)]
    if bad:
        raise CheckpointError(f"{path}: state_dict entries that are not tensors: {bad[:5]}")
    kind = "lightning" if ("optimizer_states" in payload or "epoch" in payload) else "compact"
    step = payload.get("global_step", 0)
    return AuthorsCheckpoint(state_dict=dict(sd), hparams=_to_plain(dict(hp)), kind=kind,
                             global_step=int(step) if isinstance(step, int) else 0)


def _from_tensors(hp: Mapping[str, Any], name: str, value: int, source: str,
                  where: str) -> int:
    """``value`` read from the tensors, checked against the hyper-parameter ``name``."""
    if name not in hp:
        log.warning("%s: no '%s' hyper-parameter; using %d from %s", where, name, value, source)
        return value
    try:
        given = int(hp[name])
    except (TypeError, ValueError):
        raise CheckpointError(f"{where}: hyper-parameter {name}={hp[name]!r} is not an "
                              "integer") from None
    if given != value:
        raise CheckpointError(f"{where}: hyper-parameter {name}={given} but {source} give "
                              f"{value}")
    return given


def _arch_from_authors(sd: Mapping[str, torch.Tensor], hp: Mapping[str, Any],
                       where: str) -> dict:
    """Model settings from the tensors, cross-checked with the hyper-parameters."""
    mlp_name = hp.get("mlp_name", "siren")
    if mlp_name != "siren":
        raise CheckpointError(f"{where}: key model '{mlp_name}' is not supported (only 'siren')")
    conv1 = sd.get("cnn.base_model.conv1.weight")
    if conv1 is None:
        raise CheckpointError(f"{where}: no 'cnn.base_model.conv1.weight' (not a SurfEmb file?)")
    width = conv1.shape[0] / BASE_WIDTHS[0]
    mlp_ids = sorted({int(m.group(1)) for k in sd if (m := _MLP_RE.match(k))})
    if not mlp_ids:
        raise CheckpointError(f"{where}: no key model tensors (mlps.<j>.*)")
    if mlp_ids != list(range(len(mlp_ids))):
        raise CheckpointError(f"{where}: key models mlps.{mlp_ids} are not numbered 0..n-1")
    hidden = [int(m.group(1)) for k in sd
              if (m := re.match(r"^mlps\.0\.net\.(\d+)\.linear\.weight$", k))]
    last = sd.get(f"mlps.0.net.{max(hidden) + 1 if hidden else 3}.weight")
    if last is None or last.ndim != 2:
        raise CheckpointError(f"{where}: no output layer of key model 0 (mlps.0.net.<n>.weight)")
    emb_dim = _from_tensors(hp, "emb_dim", int(last.shape[0]),
                            "the key models' output layer (mlps.0)", where)
    n_objs = _from_tensors(hp, "n_objs", len(mlp_ids), "the key models (mlps.<j>)", where)
    separate = bool(hp.get("separate_decoders", True))
    conv_last = sd.get("cnn.decoder0_conv_last.weight")
    if conv_last is not None:
        want = emb_dim + 1 if separate else n_objs * (emb_dim + 1)
        if int(conv_last.shape[0]) != want:
            raise CheckpointError(
                f"{where}: cnn.decoder0_conv_last has {int(conv_last.shape[0])} output channels, "
                f"but emb_dim={emb_dim} with n_objs={n_objs} and "
                f"{'separate decoders' if separate else 'a single decoder'} needs {want}")
    return dict(
        emb_dim=emb_dim,
        width=float(width),
        separate_decoders=separate,
        mlp_hidden_features=int(hp.get("mlp_hidden_features", 256)),
        mlp_hidden_layers=int(hp.get("mlp_hidden_layers", 2)),
        align_corners=bool(hp.get("align_corners", False)),
        encoder_fc=True,  # the authors' torchvision encoder always carries its fc head
    ), n_objs


def authors_key_to_project(key: str) -> tuple[str | None, str | None]:
    """Map one authors' tensor name.

    Returns:
        (project name, None) for a primary tensor, (None, twin authors' name) for a duplicate
        encoder tensor, (None, None) for an unknown name.
    """
    for dup, base in _DUPLICATE_PREFIXES:
        if key.startswith(dup):
            return None, base + key[len(dup):]
    if key.startswith("cnn.base_model."):
        return "query_model.encoder." + key[len("cnn.base_model."):], None
    m = _DECODER_RE.match(key)
    if m:
        return f"query_model.decoders.{m.group(1)}.{m.group(2)}.{m.group(3)}", None
    m = _MLP_RE.match(key)
    if m:
        return f"key_models.{m.group(1)}.{m.group(2)}", None
    return None, None


def import_authors_state_dict(state_dict: Mapping[str, torch.Tensor], hparams: Mapping[str, Any],
                              obj_ids: Sequence[int], where: str = "authors' checkpoint",
                              ) -> tuple[SurfEmbModel, ImportReport]:
    """Build a SurfEmbModel holding the authors' tensors.

    Args:
        state_dict: the authors' state dict (SPEC §2 layout), name -> tensor.
        hparams: their hyper-parameters (``n_objs``, ``emb_dim``, ``separate_decoders``, ...);
            ``emb_dim`` and ``n_objs`` are checked against the tensors (a missing one is taken
            from them, with a warning).
        obj_ids: the object ids, in the authors' object-index order (sorted dataset ids).
        where: the file, for messages.

    Returns:
        (model in eval mode, float32, report).

    Raises:
        CheckpointError: wrong number of ids; unknown or missing tensors (the encoder's ``fc``
            and every duplicate of the encoder included) or duplicates that differ, with the
            count and the first names; ``emb_dim`` / ``n_objs`` hyper-parameters that disagree
            with the tensors; shapes that do not fit.
    """
    obj_ids = [int(i) for i in obj_ids]
    arch, n_objs = _arch_from_authors(state_dict, hparams, where)
    if n_objs != len(obj_ids):
        raise CheckpointError(f"{where}: the file has n_objs={n_objs} but {len(obj_ids)} object "
                              f"ids were given ({obj_ids})")
    model = SurfEmbModel(obj_ids, **arch)
    own = model.state_dict()
    mapped: dict[str, torch.Tensor] = {}
    unexpected, differing = [], []
    n_dup = 0
    for k, v in state_dict.items():
        target, twin = authors_key_to_project(k)
        if target is not None:
            mapped[target] = v
        elif twin is not None:
            if twin not in state_dict:
                unexpected.append(k)
            elif not (v.shape == state_dict[twin].shape and torch.equal(v, state_dict[twin])):
                differing.append(f"{k} != {twin}")
            else:
                n_dup += 1
        else:
            unexpected.append(k)
    if differing:
        raise CheckpointError(f"{where}: duplicated encoder tensors differ "
                              f"({name_list(differing, 3)})")
    unexpected += [k for k in state_dict
                   if authors_key_to_project(k)[0] is not None
                   and authors_key_to_project(k)[0] not in own]
    missing = sorted(set(own) - set(mapped))
    # the authors' layout holds every encoder tensor twice: a missing duplicate is a missing
    # tensor too (the file was edited or is not the authors')
    missing_dups = sorted(dup + k[len(base):] for dup, base in _DUPLICATE_PREFIXES
                          for k in state_dict if k.startswith(base)
                          and dup + k[len(base):] not in state_dict)
    if unexpected or missing or missing_dups:
        raise CheckpointError(
            f"{where}: tensors do not fit the authors' SurfEmb layout with {n_objs} objects "
            f"({'separate decoders' if arch['separate_decoders'] else 'single decoder'}): "
            f"unexpected {name_list(unexpected)}; missing {name_list(missing)}; missing "
            f"encoder duplicates {name_list(missing_dups)}")
    for k, v in mapped.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise CheckpointError(f"{where}: tensor for {k} has shape {tuple(v.shape)}, "
                                  f"expected {tuple(own[k].shape)}")
    model.load_state_dict({k: (v.float() if v.is_floating_point() else v)
                           for k, v in mapped.items()}, strict=True)
    report = ImportReport(n_tensors=len(state_dict), n_mapped=len(mapped), n_duplicates=n_dup,
                          hparams=dict(hparams))
    return model.eval(), report


def import_authors_checkpoint(path: str | Path, obj_ids: Sequence[int],
                              ) -> tuple[SurfEmbModel, ImportReport]:
    """Read and import an authors' file (see :func:`import_authors_state_dict`)."""
    ck = read_authors_checkpoint(path)
    return import_authors_state_dict(ck.state_dict, ck.hparams, obj_ids, where=str(path))


def export_authors_state_dict(model: SurfEmbModel) -> OrderedDict[str, torch.Tensor]:
    """The inverse mapping: the model's tensors in the authors' layout, duplicates included.

    Needs ``encoder_fc=True`` (their files always carry the ImageNet ``fc``).
    """
    if not model.arch.encoder_fc:
        raise CheckpointError("export to the authors' layout needs a model with encoder_fc=True")
    out: OrderedDict[str, torch.Tensor] = OrderedDict()
    sd = model.state_dict()
    for k, v in sd.items():
        if k.startswith("query_model.encoder."):
            out["cnn.base_model." + k[len("query_model.encoder."):]] = v
    for dup, base in _DUPLICATE_PREFIXES:
        for k in [k for k in out if k.startswith(base)]:
            out[dup + k[len(base):]] = out[k]
    for k, v in sd.items():
        m = re.match(r"^query_model\.decoders\.(\d+)\.([a-z0-9_]+)\.(.+)$", k)
        if m:
            out[f"cnn.decoder{m.group(1)}_{m.group(2)}.{m.group(3)}"] = v
        elif k.startswith("key_models."):
            out["mlps." + k[len("key_models."):]] = v
    return out


def authors_hparams(model: SurfEmbModel, **extra: Any) -> dict:
    """Hyper-parameters dict in the authors' naming for ``model`` (plus ``extra``)."""
    a = model.arch
    hp = dict(n_objs=model.n_objs, emb_dim=a.emb_dim, n_pos=1024, n_neg=1024, lr_cnn=3e-4,
              lr_mlp=3e-5, mlp_name="siren", mlp_hidden_features=a.mlp_hidden_features,
              mlp_hidden_layers=a.mlp_hidden_layers, key_noise=1e-3, warmup_steps=2000,
              separate_decoders=a.separate_decoders, pa_sigma=0.0,
              align_corners=a.align_corners)
    hp.update(extra)
    return hp
