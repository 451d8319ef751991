"""Inference API: query images of crops (with the four-rotation TTA) and cached object keys.

``infer_queries`` turns RGB crops into mask logits and query images; with ``tta=True`` every
crop is also run rotated by 90, 180 and 270 degrees, the outputs are rotated back and the mask
logits and queries are averaged (as the authors' ``infer_cnn(rotation_ensemble=True)``).

``ObjectKeyCache`` computes the keys of an object's fixed surface samples once per
(object id, checkpoint hash, samples hash), in memory and optionally on disk. The checkpoint hash
is the sha256 of the object's key-model tensors, so it changes whenever those weights change.
"""

from __future__ import annotations

import hashlib
import logging
import weakref
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from surfemb_core.errors import ShapeError
from surfemb_core.io import atomic_open
from surfemb_core.models.surfemb import SurfEmbModel

log = logging.getLogger(__name__)

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass(frozen=True)
class QueryOutput:
    """Query-model output for a batch of crops (torch tensors on the inference device).

    Attributes:
        mask_logits: (B, H, W) float32 mask logits (sigmoid -> probability of the object).
        queries: (B, H, W, E) float32 query embeddings, channels last.
    """

    mask_logits: torch.Tensor
    queries: torch.Tensor

    def __post_init__(self):
        m, q = self.mask_logits, self.queries
        if m.ndim != 3 or q.ndim != 4 or tuple(q.shape[:3]) != tuple(m.shape):
            raise ShapeError(f"QueryOutput needs mask (B,H,W) and queries (B,H,W,E), got "
                             f"{tuple(m.shape)} and {tuple(q.shape)}")

    @property
    def mask_prob(self) -> torch.Tensor:
        """(B, H, W) float32 sigmoid of the mask logits."""
        return torch.sigmoid(self.mask_logits)


def normalize_crops(crops_rgb, device: torch.device | str | None = None) -> torch.Tensor:
    """RGB crops -> ImageNet-normalised network input.

    The arithmetic runs in float64 and the result is rounded once to float32, as the authors'
    pipeline does (their numpy normalisation is float64), so that the same uint8 crop gives
    bit-identical network inputs here and there.

    Args:
        crops_rgb: (B, H, W, 3) uint8 RGB, or float RGB in [0, 1]; numpy array or tensor.
            A single (H, W, 3) crop is accepted too.
        device: target device (default: the input's, CPU for numpy).

    Returns:
        (B, 3, H, W) float32 tensor, ``((rgb / 255 - mean) / std)`` channel-first.

    Raises:
        ShapeError: not (B, H, W, 3) or (H, W, 3).
    """
    x = torch.from_numpy(np.ascontiguousarray(crops_rgb)) if isinstance(
        crops_rgb, np.ndarray) else torch.as_tensor(crops_rgb)
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ShapeError(f"crops must be (B, H, W, 3) RGB, got {tuple(x.shape)}")
    if device is not None:
        x = x.to(device)
    if x.device.type == "mps":  # no float64 there
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        mean = torch.tensor(IMAGENET_MEAN, device=x.device)
        std = torch.tensor(IMAGENET_STD, device=x.device)
    else:
        x = x.double() / 255.0 if x.dtype == torch.uint8 else x.double()
        mean = torch.tensor(IMAGENET_MEAN, dtype=torch.float64, device=x.device)
        std = torch.tensor(IMAGENET_STD, dtype=torch.float64, device=x.device)
    return ((x - mean) / std).float().permute(0, 3, 1, 2).contiguous()


def _model_device(model: torch.nn.Module) -> torch.device:
    return next(model.parameters()).device


@torch.no_grad()
def query_with_tta(model: SurfEmbModel, images: torch.Tensor, obj_idx: torch.Tensor,
                   tta: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Query forward with optional four-rotation test-time augmentation.

    Args:
        model: the model (used as is: call ``.eval()`` first).
        images: (B, 3, H, W) normalised images.
        obj_idx: (B,) long object indices.
        tta: average over rotations by 0, 90, 180 and 270 degrees (outputs rotated back).

    Returns:
        mask_logits (B, H, W) float32 and queries (B, E, H, W) float32.
    """
    if not tta:
        m, q = model.query(images, obj_idx)
        return m.float(), q.float()
    # Four sequential forwards, accumulated: the memory of one forward (a 4x batch would need
    # four times the activations, about 1 GB per 8 crops at 224 px on the decoder's last layers).
    mask = queries = None
    for k in (0, 1, 2, 3):
        m, q = model.query(torch.rot90(images, k, dims=(2, 3)).contiguous(), obj_idx)
        m = torch.rot90(m.float(), -k, dims=(1, 2))
        q = torch.rot90(q.float(), -k, dims=(2, 3))
        mask = m if mask is None else mask + m
        queries = q if queries is None else queries + q
    return mask / 4.0, queries / 4.0


def infer_queries(model: SurfEmbModel, crops_rgb, obj_ids: Sequence[int] | int,
                  tta: bool = True, device: torch.device | str | None = None,
                  max_batch: int = 8) -> QueryOutput:
    """Mask logits and query images for a batch of crops.

    Args:
        model: a SurfEmbModel; switched to eval mode for the call (its mode is restored).
        crops_rgb: (B, H, W, 3) uint8 RGB or float RGB in [0, 1] (numpy or tensor); H, W
            multiples of 32 (224 in the paper).
        obj_ids: object id of each crop (B ids) or one id for all. Ids, not indices.
        tta: four-rotation test-time augmentation.
        device: where to run (default: the model's device). The model is not moved.
        max_batch: crops per forward (bounds memory; TTA runs four forwards per chunk).

    Returns:
        QueryOutput with mask_logits (B, H, W) and queries (B, H, W, E), float32 on ``device``.
    """
    dev = torch.device(device) if device is not None else _model_device(model)
    images = normalize_crops(crops_rgb, dev)
    B = images.shape[0]
    ids = [int(obj_ids)] * B if isinstance(obj_ids, (int, np.integer)) else list(obj_ids)
    if len(ids) != B:
        raise ShapeError(f"got {B} crops but {len(ids)} object ids")
    obj_idx = model.obj_indices(ids).to(dev)
    was_training = model.training
    model.eval()
    try:
        masks, queries = [], []
        for s in range(0, B, max(1, int(max_batch))):
            m, q = query_with_tta(model, images[s:s + max_batch], obj_idx[s:s + max_batch], tta)
            masks.append(m)
            queries.append(q.permute(0, 2, 3, 1))
    finally:
        model.train(was_training)
    return QueryOutput(mask_logits=torch.cat(masks).contiguous(),
                       queries=torch.cat(queries).contiguous())


def key_model_hash(model: SurfEmbModel, obj_idx: int) -> str:
    """sha256 hex of one object's key-model tensors (names, shapes, dtypes and bytes)."""
    h = hashlib.sha256()
    for name, t in model.key_models[int(obj_idx)].state_dict().items():
        a = t.detach().cpu().contiguous().reshape(-1)
        h.update(f"{name}:{tuple(a.shape)}:{a.dtype};".encode())
        h.update(a.view(torch.uint8).numpy().tobytes() if a.numel() else b"")
    return h.hexdigest()


def _array_hash(a: np.ndarray) -> str:
    a = np.ascontiguousarray(a, dtype=np.float32)
    return hashlib.sha256(str(a.shape).encode() + a.tobytes()).hexdigest()


@torch.no_grad()
def compute_keys(model: SurfEmbModel, obj_idx: int, samples_norm, chunk: int = 65536,
                 device: torch.device | str | None = None) -> torch.Tensor:
    """Keys of many surface points, computed in chunks.

    Args:
        samples_norm: (M, 3) normalised coordinates (numpy or tensor).

    Returns:
        (M, E) float32 tensor on ``device`` (default: the model's).
    """
    dev = torch.device(device) if device is not None else _model_device(model)
    pts = torch.as_tensor(np.asarray(samples_norm, dtype=np.float32) if isinstance(
        samples_norm, np.ndarray) else samples_norm).float().to(dev)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ShapeError(f"samples_norm must be (M, 3), got {tuple(pts.shape)}")
    was_training = model.training
    model.eval()
    try:
        out = [model.keys(obj_idx, pts[s:s + chunk]).float() for s in range(0, len(pts), chunk)]
    finally:
        model.train(was_training)
    return torch.cat(out) if out else pts.new_zeros((0, model.emb_dim))


class ObjectKeyCache:
    """Keys of objects' fixed surface samples, cached per (object, checkpoint, samples).

    The in-memory cache holds at most ``max_entries`` key sets and evicts the least recently
    used. The sha256 of a key model's weights is computed once and reused while the model's
    tensors are unchanged (same tensors, same in-place version counters: an optimizer step or
    ``load_state_dict`` bumps them and triggers a new hash), so a hit costs no weight hashing.

    Args:
        cache_dir: optional folder for ``.npy`` key files (written atomically); memory only when
            None.
        max_entries: in-memory key sets kept (each (M, E) float32: about 3.6 MB for 75,000
            samples and E = 12), >= 1.

    Example:
        >>> cache = ObjectKeyCache()
        >>> keys = cache.get(model, obj_id=1, samples_norm=pts)   # doctest: +SKIP
    """

    def __init__(self, cache_dir: str | Path | None = None, max_entries: int = 16):
        if int(max_entries) < 1:
            raise ShapeError(f"max_entries must be >= 1, got {max_entries}")
        self.cache_dir = Path(cache_dir) if cache_dir is not None else None
        self.max_entries = int(max_entries)
        self._mem: OrderedDict[tuple[int, str, str], torch.Tensor] = OrderedDict()
        # id(key module) -> (weak reference, tensor fingerprint, sha256)
        self._hashes: dict[int, tuple[weakref.ref, tuple, str]] = {}
        self.hits = 0
        self.misses = 0
        self.hash_computations = 0

    def __len__(self) -> int:
        return len(self._mem)

    def weights_hash(self, model: SurfEmbModel, obj_idx: int) -> str:
        """:func:`key_model_hash`, memoised while the key model's tensors are unchanged."""
        module = model.key_models[int(obj_idx)]
        tensors = list(module.state_dict(keep_vars=True).items())
        fingerprint = tuple((name, t.data_ptr(), t._version, tuple(t.shape), t.dtype, t.device)
                            for name, t in tensors)
        memo = self._hashes.get(id(module))
        if memo is not None and memo[0]() is module and memo[1] == fingerprint:
            return memo[2]
        digest = key_model_hash(model, obj_idx)
        self.hash_computations += 1
        self._hashes = {k: v for k, v in self._hashes.items() if v[0]() is not None}
        self._hashes[id(module)] = (weakref.ref(module), fingerprint, digest)
        return digest

    def cache_key(self, model: SurfEmbModel, obj_id: int, samples_norm) -> tuple[int, str, str]:
        """(object id, checkpoint hash, samples hash) for the memory/disk caches."""
        idx = model.obj_index(obj_id)
        pts = samples_norm.detach().cpu().numpy() if isinstance(
            samples_norm, torch.Tensor) else np.asarray(samples_norm)
        return int(obj_id), self.weights_hash(model, idx), _array_hash(pts)

    def get(self, model: SurfEmbModel, obj_id: int, samples_norm,
            device: torch.device | str | None = None) -> torch.Tensor:
        """(M, E) float32 keys of ``samples_norm`` (M, 3) for object id ``obj_id``."""
        dev = torch.device(device) if device is not None else _model_device(model)
        key = self.cache_key(model, obj_id, samples_norm)
        if key in self._mem:
            self.hits += 1
            self._mem.move_to_end(key)
            return self._mem[key].to(dev)
        path = self._path(key)
        keys = None
        if path is not None and path.is_file():
            try:
                arr = np.load(path, allow_pickle=False)
                if arr.ndim == 2 and arr.shape[1] == model.emb_dim:
                    keys = torch.from_numpy(arr).float()
            except (OSError, ValueError) as err:
                log.warning("ignoring unreadable key cache %s: %s", path, err)
        if keys is None:
            self.misses += 1
            keys = compute_keys(model, model.obj_index(obj_id), samples_norm, device=dev)
            if path is not None:
                self._write(path, keys.cpu().numpy())
        else:
            self.hits += 1
        self._mem[key] = keys.to(dev)
        while len(self._mem) > self.max_entries:
            self._mem.popitem(last=False)  # least recently used
        return self._mem[key]

    def clear(self) -> None:
        """Forget the in-memory keys and weight hashes (disk files stay)."""
        self._mem.clear()
        self._hashes.clear()

    def _path(self, key: tuple[int, str, str]) -> Path | None:
        if self.cache_dir is None:
            return None
        obj_id, ckpt, pts = key
        return self.cache_dir / f"keys_obj{obj_id:06d}_{ckpt[:16]}_{pts[:16]}.npy"

    @staticmethod
    def _write(path: Path, arr: np.ndarray) -> None:
        with atomic_open(path, "wb") as f:
            np.save(f, arr.astype(np.float32), allow_pickle=False)


_DEFAULT_CACHE: ObjectKeyCache | None = None


def object_keys(model: SurfEmbModel, obj_id: int, samples_norm,
                cache: ObjectKeyCache | None = None) -> torch.Tensor:
    """(M, E) float32 keys of an object's surface samples, cached per object and checkpoint.

    Args:
        model: the model.
        obj_id: object id (not index).
        samples_norm: (M, 3) normalised surface coordinates (numpy or tensor).
        cache: the cache to use; default a process-wide in-memory ``ObjectKeyCache`` created
            on first use (bounded: least recently used key sets are evicted).

    Returns:
        (M, E) float32 tensor on the model's device.
    """
    global _DEFAULT_CACHE
    if cache is None:
        if _DEFAULT_CACHE is None:
            _DEFAULT_CACHE = ObjectKeyCache()
        cache = _DEFAULT_CACHE
    return cache.get(model, obj_id, samples_norm)
