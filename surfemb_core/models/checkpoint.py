"""The project's checkpoint format: a state dict and a readable spec, loaded without pickled code.

Format (version 1): one file written by ``torch.save`` holding only plain data::

    {"format": "surfemb-ros-checkpoint", "format_version": 1,
     "spec": {...str/int/float/bool/None/list/dict only...},
     "state_dict": {name: tensor},
     "extra": {...}}            # optional: optimizer / scheduler state for resuming training

and read back with ``torch.load(weights_only=True)``: PyTorch's restricted unpickler rebuilds
tensors and plain containers and refuses every other global, so a file carrying code (an object
whose ``__reduce__`` calls ``os.system``) raises :class:`CheckpointError` instead of running it.
Why not a zip of ``spec.json`` + raw tensors: ``torch.save`` files already are zip archives with
one entry per tensor, keep every dtype (fp16 storage for small checkpoints), load lazily with
``mmap=True``, and the ``weights_only`` loader is PyTorch's maintained safe path; a home-made
tensor container would have to re-implement all of that. The spec stays readable with
:func:`read_spec` (``surfemb import-checkpoint --print-spec FILE`` prints it as JSON).

Spec fields: ``objects`` (list of ``{id, name, mesh_hash, center (mm), radius (mm)}``, in the
model's index order), ``emb_dim``, ``architecture`` (:class:`ModelArch` fields), ``training``
(plain settings), ``step``, ``source``, ``dtype``, ``created_utc``.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from surfemb_core.errors import CheckpointError, ConfigError, MissingFileError
from surfemb_core.io import atomic_open, json_safe
from surfemb_core.models.surfemb import ModelArch, SurfEmbModel

log = logging.getLogger(__name__)

FORMAT_NAME = "surfemb-ros-checkpoint"
FORMAT_VERSION = 1
_PLAIN = (str, int, float, bool, type(None))


@dataclass(frozen=True)
class ObjectEntry:
    """One object of a checkpoint spec.

    Attributes:
        obj_id: BOP object id.
        name: readable name.
        mesh_hash: sha256 hex of the mesh (``ObjectModel.mesh_hash``), None when unknown.
        center: (3,) mm bounding-sphere centre used for normalisation, None when unknown.
        radius: mm bounding-sphere radius, None when unknown.
    """

    obj_id: int
    name: str
    mesh_hash: str | None = None
    center: tuple[float, float, float] | None = None
    radius: float | None = None

    @classmethod
    def from_object(cls, obj: Any) -> ObjectEntry:
        """From an ``ObjectModel`` (any object with obj_id, name, mesh_hash, center, radius)."""
        return cls(obj_id=int(obj.obj_id), name=str(obj.name), mesh_hash=str(obj.mesh_hash),
                   center=tuple(float(c) for c in np.asarray(obj.center).reshape(3)),
                   radius=float(obj.radius))

    def to_dict(self) -> dict:
        return {"id": self.obj_id, "name": self.name, "mesh_hash": self.mesh_hash,
                "center": None if self.center is None else list(self.center),
                "radius": self.radius}

    @classmethod
    def from_dict(cls, d: Mapping) -> ObjectEntry:
        c = d.get("center")
        return cls(obj_id=int(d["id"]), name=str(d.get("name", f"obj_{int(d['id']):06d}")),
                   mesh_hash=d.get("mesh_hash"),
                   center=None if c is None else tuple(float(v) for v in c),
                   radius=None if d.get("radius") is None else float(d["radius"]))


@dataclass(frozen=True)
class LoadedCheckpoint:
    """What :func:`load_checkpoint` returns.

    Attributes:
        model: the SurfEmbModel with the file's weights (eval mode, on ``map_location``).
        spec: the spec dict as stored.
        objects: the spec's objects, in model index order.
        extra: the optional ``extra`` dict (optimizer state, ...), {} when absent.
        sha256: sha256 hex of the file.
        path: the file.
    """

    model: SurfEmbModel
    spec: dict
    objects: tuple[ObjectEntry, ...]
    extra: dict = field(default_factory=dict)
    sha256: str = ""
    path: Path | None = None

    @property
    def step(self) -> int:
        return int(self.spec.get("step", 0))

    def normalisation(self, obj_id: int) -> tuple[np.ndarray, float]:
        """(center (3,) mm, radius mm) the key model of ``obj_id`` was trained with."""
        for o in self.objects:
            if o.obj_id == int(obj_id):
                if o.center is None or o.radius is None:
                    raise CheckpointError(f"checkpoint has no normalisation for object {obj_id}")
                return np.asarray(o.center, dtype=np.float64), float(o.radius)
        raise CheckpointError(f"object {obj_id} is not in the checkpoint "
                              f"(ids {[o.obj_id for o in self.objects]})")


def name_list(names: Iterable[str], k: int = 6) -> str:
    """``"3: a, b, c"`` or ``"40: a, b, c, d, e, f, ... (34 more)"``: a count and the first
    ``k`` names, sorted, for error messages."""
    names = sorted(names)
    shown = ", ".join(names[:k])
    more = f", ... ({len(names) - k} more)" if len(names) > k else ""
    return f"{len(names)}: {shown}{more}" if names else "none"


def _check_plain(x: Any, where: str) -> None:
    if isinstance(x, _PLAIN):
        return
    if isinstance(x, (list, tuple)):
        for i, v in enumerate(x):
            _check_plain(v, f"{where}[{i}]")
        return
    if isinstance(x, dict):
        for k, v in x.items():
            if not isinstance(k, str):
                raise ConfigError(f"spec key {where}.{k!r} must be a string")
            _check_plain(v, f"{where}.{k}")
        return
    raise ConfigError(f"spec value {where} has type {type(x).__name__}; only str/int/float/"
                      "bool/None/list/dict are allowed")


def build_spec(model: SurfEmbModel, objects: Iterable[Any] | Mapping[int, Any] | None = None,
               training: Mapping[str, Any] | None = None, step: int = 0,
               source: str = "trained", names: Mapping[int, str] | None = None) -> dict:
    """Spec dict of a model.

    Args:
        model: the model.
        objects: ``ObjectModel``s (or ObjectEntry) of the model's ids, as a mapping id -> object
            or an iterable. When None, hashes and normalisation are left unknown (None).
        training: plain training settings (lr, batch size, ...).
        step: optimisation steps done.
        source: "trained", or e.g. "authors:<file name>".
        names: names to use when ``objects`` is None.

    Raises:
        ConfigError: objects missing for some of the model's ids, or non-plain settings.
    """
    by_id: dict[int, Any] = {}
    if objects is not None:
        items = objects.values() if isinstance(objects, Mapping) else objects
        for o in items:
            by_id[int(o.obj_id)] = o
    entries = []
    for oid in model.obj_ids:
        if objects is None:
            name = (names or {}).get(oid, f"obj_{oid:06d}")
            entries.append(ObjectEntry(obj_id=oid, name=name))
        elif oid not in by_id:
            raise ConfigError(f"no object model given for object id {oid}")
        else:
            o = by_id[oid]
            entries.append(o if isinstance(o, ObjectEntry) else ObjectEntry.from_object(o))
    spec = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "objects": [e.to_dict() for e in entries],
        "emb_dim": model.emb_dim,
        "architecture": model.arch.to_dict(),
        "training": json_safe(dict(training or {})),
        "step": int(step),
        "source": str(source),
        "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
    }
    _check_plain(spec, "spec")
    return spec


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_torch_save(obj: Any, path: str | Path) -> Path:
    """``torch.save`` through ``surfemb_core.io.atomic_open`` (temporary file, fsync, replace,
    fsync of the folder; the temporary file is removed on failure). Returns the path."""
    with atomic_open(path, "wb") as f:
        torch.save(obj, f)
    return Path(path)


def save_checkpoint(path: str | Path, model: SurfEmbModel, spec: dict | None = None,
                    extra: Mapping[str, Any] | None = None,
                    dtype: torch.dtype | None = None, **spec_kwargs) -> Path:
    """Write a checkpoint atomically.

    Args:
        path: output file (conventionally ``*.pt``).
        model: the model (a DDP-wrapped model: pass ``.module``).
        spec: a spec from :func:`build_spec`; built from ``spec_kwargs`` (objects, training,
            step, source, names) when None.
        extra: optional tensors/plain data (e.g. ``{"optimizer": opt.state_dict()}``); it must
            itself be loadable with ``weights_only=True`` (tensors and plain containers).
        dtype: store floating tensors in this dtype (``torch.float16`` halves the file);
            loading casts back to float32.

    Returns:
        The path written.
    """
    if spec is None:
        spec = build_spec(model, **spec_kwargs)
    elif spec_kwargs:
        raise ConfigError("pass either spec or spec keyword arguments, not both")
    spec = dict(spec)
    spec["dtype"] = str(dtype or torch.float32).replace("torch.", "")
    _check_plain(spec, "spec")
    sd = {}
    for k, v in model.state_dict().items():
        v = v.detach().cpu()
        if dtype is not None and v.is_floating_point():
            v = v.to(dtype)
        sd[k] = v.clone()
    payload = {"format": FORMAT_NAME, "format_version": FORMAT_VERSION, "spec": spec,
               "state_dict": sd}
    if extra:
        payload["extra"] = dict(extra)
    return atomic_torch_save(payload, path)


def safe_torch_load(path: str | Path, what: str = "checkpoint") -> Any:
    """``torch.load(weights_only=True)`` with each kind of failure reported as what it is.

    Args:
        path: the file.
        what: what the file should be, for messages ("checkpoint", "authors' checkpoint").

    Returns:
        The unpickled payload (tensors and plain containers only), tensors on the CPU.

    Raises:
        MissingFileError: no such file.
        CheckpointError: ``path`` is a folder; the file cannot be read (the OSError is the
            ``__cause__``); it carries pickled objects other than tensors and plain data
            ("refusing": pickled code is never run); or it is not a torch file / is truncated.
            The original exception is always chained as ``__cause__``.
    """
    import pickle

    path = Path(path)
    if path.is_dir():
        raise CheckpointError(f"{path} is a folder, not a {what} file")
    if not path.exists():
        raise MissingFileError(path, what)
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except OSError as err:
        raise CheckpointError(f"{path}: cannot read the {what}: "
                              f"{err.strerror or type(err).__name__}") from err
    except Exception as err:  # noqa: BLE001 - UnpicklingError, RuntimeError, EOFError, ...
        lines = [ln.strip() for ln in str(err).strip().splitlines() if ln.strip()]
        refused = [ln for ln in lines if "GLOBAL" in ln or "Unsupported global" in ln
                   or "Can only" in ln]
        if isinstance(err, pickle.UnpicklingError) and refused:
            raise CheckpointError(
                f"{path}: refusing to load the {what}: it carries pickled objects other than "
                f"tensors and plain data, and pickled code is never run ({refused[0][:300]})"
            ) from err
        detail = [ln for ln in lines if "Unsupported operand" in ln or "zip" in ln
                  or "invalid load key" in ln]
        head = (detail or lines or [type(err).__name__])[0][:300]
        raise CheckpointError(f"{path}: not a readable torch file (damaged, truncated or another "
                              f"format; {type(err).__name__}: {head})") from err


def read_spec(path: str | Path) -> dict:
    """The spec of a project checkpoint (safe load; validates format name and version)."""
    payload = safe_torch_load(path)
    return _validate_payload(payload, Path(path))["spec"]


def _validate_payload(payload: Any, path: Path) -> dict:
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        hint = ""
        if isinstance(payload, dict) and "state_dict" in payload and (
                "hyper_parameters" in payload):
            hint = " (this looks like an authors' checkpoint: use surfemb import-checkpoint)"
        raise CheckpointError(f"{path}: not a {FORMAT_NAME} file{hint}")
    version = payload.get("format_version")
    if version != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format version {version!r} is not supported "
                              f"(this build reads version {FORMAT_VERSION})")
    for key in ("spec", "state_dict"):
        if not isinstance(payload.get(key), dict):
            raise CheckpointError(f"{path}: missing or malformed '{key}'")
    return payload


def check_objects(spec: dict, objects: Iterable[Any] | Mapping[int, Any],
                  path: str | Path = "checkpoint", exact: bool = False) -> None:
    """Check the configured objects against a checkpoint spec.

    Every configured object id must be in the checkpoint, with the same mesh hash (when the
    spec knows it) and, as a consistency check, the same normalisation (1e-3 relative).

    Args:
        spec: checkpoint spec.
        objects: configured ``ObjectModel``s (mapping id -> object, or iterable).
        exact: also require the checkpoint to hold no other objects.

    Raises:
        CheckpointError: naming the object id and what differs.
    """
    items = list(objects.values() if isinstance(objects, Mapping) else objects)
    entries = {e.obj_id: e for e in (ObjectEntry.from_dict(d) for d in spec.get("objects", []))}
    conf_ids = [int(o.obj_id) for o in items]
    missing = [i for i in conf_ids if i not in entries]
    if missing:
        raise CheckpointError(f"{path}: configured object id(s) {missing} are not in the "
                              f"checkpoint (it has ids {sorted(entries)})")
    if exact and set(entries) != set(conf_ids):
        raise CheckpointError(f"{path}: checkpoint object ids {sorted(entries)} differ from the "
                              f"configured ids {sorted(conf_ids)}")
    for o in items:
        e = entries[int(o.obj_id)]
        if e.mesh_hash is None:
            log.warning("%s: no mesh hash stored for object %d; not checked", path, e.obj_id)
        elif str(o.mesh_hash) != e.mesh_hash:
            raise CheckpointError(
                f"{path}: object {e.obj_id} ({e.name}): the configured mesh (hash "
                f"{str(o.mesh_hash)[:12]}...) is not the mesh the checkpoint was trained on "
                f"(hash {e.mesh_hash[:12]}...)")
        if e.center is not None and e.radius is not None:
            c = np.asarray(o.center, dtype=np.float64).reshape(3)
            tol = 1e-3 * max(e.radius, 1e-9)
            if abs(float(o.radius) - e.radius) > tol or np.abs(c - e.center).max() > tol:
                raise CheckpointError(
                    f"{path}: object {e.obj_id} ({e.name}): normalisation differs: configured "
                    f"center {c.tolist()} radius {float(o.radius):.4f} mm, checkpoint center "
                    f"{list(e.center)} radius {e.radius:.4f} mm")


def model_from_spec(spec: dict, state_dict: Mapping[str, torch.Tensor],
                    path: str | Path = "checkpoint") -> SurfEmbModel:
    """Rebuild a SurfEmbModel from a spec and load ``state_dict`` strictly (as float32)."""
    try:
        arch = ModelArch.from_dict(dict(spec["architecture"]))
        obj_ids = [int(d["id"]) for d in spec["objects"]]
        if int(spec.get("emb_dim", arch.emb_dim)) != arch.emb_dim:
            raise ConfigError("emb_dim differs from architecture.emb_dim")
        model = SurfEmbModel.from_arch(obj_ids, arch)
    except (KeyError, TypeError, ValueError) as err:
        raise CheckpointError(f"{path}: malformed spec: {err}") from None
    own = model.state_dict()
    missing = sorted(set(own) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(own))
    if missing or unexpected:
        raise CheckpointError(f"{path}: state dict does not match the spec's architecture: "
                              f"missing {name_list(missing)}; unexpected {name_list(unexpected)}")
    sd = {}
    for k, v in state_dict.items():
        if tuple(v.shape) != tuple(own[k].shape):
            raise CheckpointError(f"{path}: tensor {k} has shape {tuple(v.shape)}, the spec's "
                                  f"architecture needs {tuple(own[k].shape)}")
        sd[k] = v.to(own[k].dtype) if v.is_floating_point() else v
    model.load_state_dict(sd, strict=True)
    return model


def load_checkpoint(path: str | Path, objects: Iterable[Any] | Mapping[int, Any] | None = None,
                    map_location: torch.device | str = "cpu",
                    exact_objects: bool = False) -> LoadedCheckpoint:
    """Load a project checkpoint safely and check it against the configured objects.

    Args:
        path: checkpoint file.
        objects: configured ``ObjectModel``s; when given, see :func:`check_objects`.
        map_location: device of the returned model.
        exact_objects: require the same set of object ids.

    Returns:
        LoadedCheckpoint (model in eval mode, with ``model.checkpoint_sha256`` set).

    Raises:
        MissingFileError, CheckpointError.
    """
    path = Path(path)
    payload = _validate_payload(safe_torch_load(path), path)
    spec = payload["spec"]
    if objects is not None:
        check_objects(spec, objects, path, exact=exact_objects)
    model = model_from_spec(spec, payload["state_dict"], path).to(map_location).eval()
    sha = _sha256_file(path)
    model.checkpoint_sha256 = sha
    entries = tuple(ObjectEntry.from_dict(d) for d in spec["objects"])
    return LoadedCheckpoint(model=model, spec=spec, objects=entries,
                            extra=dict(payload.get("extra") or {}), sha256=sha, path=path)


def spec_json(spec: dict) -> str:
    """The spec as indented JSON text."""
    return json.dumps(spec, indent=2, sort_keys=False)


def file_size_mb(path: str | Path) -> float:
    """File size in MB (1e6 bytes)."""
    return Path(path).stat().st_size / 1e6
