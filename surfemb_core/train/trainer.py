"""The SurfEmb training loop: DDP, mixed precision, validation, atomic checkpoints and resume.

A run directory holds::

    config.json            the settings of the run (written by ``surfemb train``)
    log.csv                one row per log interval: step, time, train loss (+ terms), val loss
    checkpoints/step_XXXXXXXX.pt   project checkpoints (weights + spec) with the trainer state
                           (optimizer, AMP scaler, step, elapsed time) in ``extra["trainer"]``
    latest.json            {"step", "checkpoint"}: the newest complete checkpoint
    model.pt               the newest weights alone (spec, no optimizer): the file to deploy

Every file is written by rank 0 only, atomically (``surfemb_core.io``: temporary file, fsync,
``os.replace``, fsync of the folder; ``log.csv`` is rewritten whole at each log row), and
``latest.json`` is replaced only after its checkpoint is complete, so an interruption at any
moment leaves the previous checkpoint usable and a resumed run loses at most ``ckpt_every``
steps. Randomness is a pure function of (seed, step, rank) for the key noise and of (seed, epoch,
index, rank) for the crops, and the data stream is re-positioned from the step, so a resumed run
continues with the same batches it would have seen (no RNG state needs saving).

Learning rates: Adam with two parameter groups, the query model (``lr_query``, 1e-4 as the
authors' code; the paper says 3e-4) and the key models (``lr_key``, 3e-5), both scaled by a linear
warm-up over the first ``warmup_steps`` steps, then constant (the authors' schedule) or a cosine
/ one-cycle decay (``lr_schedule``, ``train/schedule.py``). ``batch_size`` is the global batch:
each of the ``world_size`` processes takes ``batch_size / world_size`` crops per step.

Cheaper steps (all off by default, which keeps the authors' recipe): ``share_negatives`` gives
every crop of an object in a batch the same negatives (those of the object's first crop in the
batch), so the key model runs on ``n_objs_in_batch x n_neg`` negative points instead of
``B x n_neg``; combined with fewer positives per crop (``CropConfig.n_pos``) the keys and the loss
cost a fraction of the authors' (each pixel still sees ``n_neg`` negatives).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader, Subset

from surfemb_core.data.training import EpochSampler, TrainingBatch, collate_samples
from surfemb_core.errors import CheckpointError, ConfigError
from surfemb_core.io import atomic_open, atomic_write_text, write_json
from surfemb_core.train.distributed import DistContext, all_reduce_mean, barrier, broadcast_object
from surfemb_core.train.loss import LossTerms, add_key_noise, surfemb_loss
from surfemb_core.train.schedule import set_learning_rates

log = logging.getLogger(__name__)

LOG_FIELDS = ("step", "time_s", "epoch", "train_loss", "train_loss_emb", "train_loss_mask",
              "val_loss", "val_loss_emb", "val_loss_mask", "lr_query", "lr_key", "steps_per_s",
              "cpu_s")

#: clocks that ``TrainConfig.max_time_s`` can be measured with
TIME_CLOCKS = ("wall", "process")
#: mixed-precision dtypes
AMP_DTYPES = ("float16", "bfloat16")


@dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run (SPEC §3 defaults).

    Attributes:
        steps: optimisation steps to reach (a resumed run continues up to this count).
        batch_size: crops per step over all processes (16).
        lr_query: Adam learning rate of the query model (1e-4; the paper: 3e-4).
        lr_key: Adam learning rate of the key models (3e-5).
        warmup_steps: linear warm-up length (2000).
        key_noise: std of the Gaussian noise added to normalised coordinates (1e-3).
        ckpt_every: checkpoint interval, steps (also written at the end).
        val_every: validation interval, steps (0 disables; also run at the end).
        val_samples: validation crops (a fixed, evenly spaced subset of the held-out instances).
        log_every: interval of the train-loss rows in log.csv, steps.
        workers: DataLoader worker processes per training process (0 renders in-process).
        amp: mixed precision (float16 autocast + GradScaler); used on CUDA only.
        seed: base seed.
        keep_checkpoints: how many step checkpoints to keep (older ones are deleted).
        export_dtype: dtype of model.pt ("float32" or "float16", which halves the file).
        max_time_s: stop (with a checkpoint) once this much training time has elapsed, seconds.
        time_clock: what ``max_time_s`` measures: ``"wall"`` (training wall time, validation and
            checkpoints excluded) or ``"process"`` (this process' CPU time over all its threads,
            same exclusions; DataLoader workers are other processes and not counted, so use
            ``workers=0`` to budget the data too). CPU time does not grow while a loaded
            machine keeps the process waiting, so budgets compare fairly across loads.
        lr_schedule: ``"constant"`` (warm-up then constant, the authors'), ``"cosine"`` or
            ``"onecycle"`` (``train/schedule.py``).
        schedule_steps: end of the cosine decay, steps (None: ``steps``).
        min_lr_factor: learning-rate factor at the end of the decay, in [0, 1].
        share_negatives: one negative set per object and batch (module docstring).
        prefetch: batches each DataLoader worker renders ahead (``prefetch_factor``).
        amp_dtype: autocast dtype on CUDA: ``"float16"`` (with a GradScaler) or ``"bfloat16"``
            (no scaler needed).
        cpu_bf16: bfloat16 autocast of the query model on the CPU too (off by default).
        channels_last: run the query model in the channels-last memory format.
    """

    steps: int = 10_000
    batch_size: int = 16
    lr_query: float = 1e-4
    lr_key: float = 3e-5
    warmup_steps: int = 2000
    key_noise: float = 1e-3
    ckpt_every: int = 1000
    val_every: int = 500
    val_samples: int = 64
    log_every: int = 20
    workers: int = 2
    amp: bool = True
    seed: int = 0
    keep_checkpoints: int = 2
    export_dtype: str = "float32"
    max_time_s: float | None = None
    time_clock: str = "wall"
    lr_schedule: str = "constant"
    schedule_steps: int | None = None
    min_lr_factor: float = 0.0
    share_negatives: bool = False
    prefetch: int = 2
    amp_dtype: str = "float16"
    cpu_bf16: bool = False
    channels_last: bool = False

    def __post_init__(self) -> None:
        positive = ("steps", "batch_size", "ckpt_every", "log_every", "keep_checkpoints")
        for name in positive:
            v = getattr(self, name)
            if int(v) != v or v < 1:
                raise ConfigError(f"TrainConfig.{name} must be a positive integer, got {v!r}")
        for name in ("warmup_steps", "val_every", "val_samples", "workers"):
            v = getattr(self, name)
            if int(v) != v or v < 0:
                raise ConfigError(f"TrainConfig.{name} must be an integer >= 0, got {v!r}")
        for name in ("lr_query", "lr_key"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"TrainConfig.{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.key_noise) and self.key_noise >= 0):
            raise ConfigError(f"TrainConfig.key_noise must be >= 0, got {self.key_noise!r}")
        if self.export_dtype not in ("float32", "float16"):
            raise ConfigError(
                f"export_dtype must be float32 or float16, got {self.export_dtype!r}")
        if self.max_time_s is not None and not self.max_time_s > 0:
            raise ConfigError(f"max_time_s must be > 0 seconds, got {self.max_time_s!r}")
        if self.time_clock not in TIME_CLOCKS:
            raise ConfigError(f"time_clock must be one of {TIME_CLOCKS}, got "
                              f"{self.time_clock!r}")
        if self.amp_dtype not in AMP_DTYPES:
            raise ConfigError(f"amp_dtype must be one of {AMP_DTYPES}, got {self.amp_dtype!r}")
        if int(self.prefetch) != self.prefetch or self.prefetch < 1:
            raise ConfigError(f"prefetch must be a positive integer, got {self.prefetch!r}")
        from surfemb_core.train.schedule import lr_factor

        # validates the schedule name, min_lr_factor and the decay length at construction
        lr_factor(0, self.warmup_steps, self.lr_schedule, self.decay_steps, self.min_lr_factor)

    @property
    def decay_steps(self) -> int:
        """Step at which a cosine / one-cycle schedule reaches ``min_lr_factor``."""
        return int(self.schedule_steps if self.schedule_steps is not None else self.steps)


@dataclass(frozen=True)
class TrainResult:
    """What a finished (or time-limited) run reached.

    Attributes:
        step: optimisation steps done.
        train_loss: mean train loss of the last log interval (nan when none).
        val_loss: last validation loss (nan when none).
        checkpoint: the last checkpoint written (None on ranks other than 0).
        weights_sha256: sha256 of this rank's final state dict (identical on every rank).
        elapsed_s: training time, seconds (over all resumes).
        history: the log rows written by this run.
        elapsed_cpu_s: this process' CPU time spent training, seconds (over all resumes).
    """

    step: int
    train_loss: float
    val_loss: float
    checkpoint: Path | None
    weights_sha256: str
    elapsed_s: float
    history: list[dict] = field(default_factory=list)
    elapsed_cpu_s: float = 0.0


def shared_negative_rows(obj_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Which crop's negatives each crop uses when negatives are shared per object.

    Args:
        obj_idx: (B,) long object indices of the batch's crops.

    Returns:
        (first (U,) long: the first crop of each distinct object, in order of appearance;
        inverse (B,) long: for each crop, the position of its object in ``first``).
    """
    idx = obj_idx.reshape(-1).tolist()
    first: list[int] = []
    pos: dict[int, int] = {}
    inverse = []
    for b, o in enumerate(idx):
        if o not in pos:
            pos[o] = len(first)
            first.append(b)
        inverse.append(pos[o])
    dev = obj_idx.device
    return (torch.tensor(first, dtype=torch.long, device=dev),
            torch.tensor(inverse, dtype=torch.long, device=dev))


class _LossForward(nn.Module):
    """Query forward under autocast, keys in float32, loss: one module for DDP to wrap.

    Args:
        model: the SurfEmbModel.
        share_negatives: every crop of an object uses the negatives of the object's first crop
            in the batch (keys computed once per object).
        amp_dtype: autocast dtype of the query model when ``amp`` is passed to ``forward``.
        channels_last: feed the query model channels-last images.
    """

    def __init__(self, model: nn.Module, share_negatives: bool = False,
                 amp_dtype: torch.dtype = torch.float16, channels_last: bool = False):
        super().__init__()
        self.model = model
        self.share_negatives = bool(share_negatives)
        self.amp_dtype = amp_dtype
        self.channels_last = bool(channels_last)

    def forward(self, images: torch.Tensor, obj_idx: torch.Tensor, mask: torch.Tensor,
                pos_yx: torch.Tensor, pos_coords: torch.Tensor, neg_coords: torch.Tensor,
                amp: bool) -> torch.Tensor:
        dev = images.device.type
        if self.channels_last:
            images = images.contiguous(memory_format=torch.channels_last)
        with torch.autocast(device_type=dev, dtype=self.amp_dtype, enabled=amp):
            mask_logits, queries = self.model.query(images, obj_idx)  # (B,H,W), (B,E,H,W)
        n_pos = pos_coords.shape[1]
        with torch.autocast(device_type=dev, enabled=False):
            # Sine layers at 30 x: keep the key models in float32 even under AMP.
            if self.share_negatives:
                first, inverse = shared_negative_rows(obj_idx)
                k_pos = self.model.batch_keys(obj_idx, pos_coords.float())  # (B, P, E)
                k_neg_u = self.model.batch_keys(obj_idx[first],
                                                neg_coords[first].float())  # (U, N, E)
                k_neg = k_neg_u[inverse]  # (B, N, E)
            else:
                coords = torch.cat([pos_coords, neg_coords], dim=1).float()  # (B, P + N, 3)
                keys = self.model.batch_keys(obj_idx, coords)  # (B, P + N, E)
                k_pos, k_neg = keys[:, :n_pos], keys[:, n_pos:]
            terms = surfemb_loss(mask_logits.float(), queries.float(), mask, pos_yx,
                                 k_pos, k_neg)
        return torch.stack([terms.total, terms.embedding, terms.mask])


def batch_loss(model: nn.Module, batch: TrainingBatch, key_noise: float,
               generator: torch.Generator | None, amp: bool = False,
               share_negatives: bool = False,
               amp_dtype: torch.dtype = torch.float16) -> LossTerms:
    """Loss of a batch with a plain (not DDP-wrapped) model, e.g. for validation.

    Args:
        model: a SurfEmbModel.
        batch: the batch, on the model's device.
        key_noise: std of the coordinate noise (normalised units).
        generator: generator of the noise, on the batch's device.
        amp: autocast of the query model in ``amp_dtype``.
        share_negatives: one negative set per object (see ``_LossForward``).
        amp_dtype: autocast dtype.
    """
    from surfemb_core.models import normalize_crops

    images = normalize_crops(batch.images)
    out = _LossForward(model, share_negatives, amp_dtype)(
        images, batch.obj_idx, batch.mask, batch.pos_yx,
        add_key_noise(batch.pos_coords, key_noise, generator),
        add_key_noise(batch.neg_coords, key_noise, generator), amp)
    return LossTerms(total=out[0], embedding=out[1], mask=out[2])


def load_initial_weights(model: nn.Module, path: str | Path, objects: Mapping) -> dict:
    """Start a run from a project checkpoint's weights (fine-tuning); the optimizer starts fresh.

    The checkpoint's architecture and object ids must equal the model's. A ``--resume`` of the
    run later reads its own checkpoints instead, so resume stays exact.

    Args:
        model: the SurfEmbModel to fill (same arch and object ids as the checkpoint).
        path: a project checkpoint (``model.pt`` or a step checkpoint).
        objects: ``{obj_id: ObjectModel}`` of the model's objects (mesh hashes are checked).

    Returns:
        The checkpoint's spec (what it was trained with).

    Raises:
        CheckpointError: the file is not a project checkpoint, or its model differs.
    """
    from surfemb_core.models.checkpoint import load_checkpoint

    loaded = load_checkpoint(Path(path), dict(objects), exact_objects=True)
    if loaded.model.arch != model.arch or list(loaded.model.obj_ids) != list(model.obj_ids):
        raise CheckpointError(
            f"{path}: its model ({loaded.model.arch}, ids {loaded.model.obj_ids}) differs from "
            f"the configured one ({model.arch}, ids {model.obj_ids}); match --width, --emb-dim, "
            "--single-decoder and the objects")
    model.load_state_dict({k: v.float() if v.is_floating_point() else v
                           for k, v in loaded.model.state_dict().items()}, strict=True)
    log.info("initial weights from %s (step %s)", path, loaded.spec.get("step"))
    return dict(loaded.spec)


def state_dict_sha256(model: nn.Module) -> str:
    """sha256 hex over the names and bytes of every tensor of the model's state dict."""
    import hashlib

    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes()
                 if v.numel() else b"")
    return h.hexdigest()


def _worker_init(_worker_id: int) -> None:
    import cv2

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def _step_seed(seed: int, step: int, rank: int) -> int:
    return int(np.random.SeedSequence((seed, step, rank, 0x5EED)).generate_state(1)[0])


class Trainer:
    """Trains a SurfEmbModel on training crops (see the module docstring).

    Args:
        model: the SurfEmbModel (on the CPU; moved to ``ctx.device``).
        objects: ``{obj_id: ObjectModel}`` of the model's objects (for the checkpoint spec).
        train_set: a ``TrainingCrops`` made with this process' rank.
        val_set: held-out ``TrainingCrops`` (augmentation off), or None.
        config: run settings.
        run_dir: the run directory (created by rank 0).
        ctx: the process' place in the world (``init_distributed``).
        resume: continue from ``run_dir/latest.json`` when it exists.
        progress: show a tqdm bar (rank 0 only).
        training_spec: plain settings stored in the checkpoint spec's ``training`` field.
        run_config: the settings written to ``run_dir/config.json`` (strict JSON, atomically)
            once the resume checks have passed; None writes no config.json.
    """

    def __init__(self, model: nn.Module, objects: Mapping, train_set, val_set,
                 config: TrainConfig, run_dir: str | Path, ctx: DistContext | None = None,
                 resume: bool = False, progress: bool = False,
                 training_spec: Mapping | None = None, run_config: Mapping | None = None):
        self.ctx = ctx or DistContext()
        if config.batch_size % self.ctx.world_size:
            raise ConfigError(f"batch size {config.batch_size} is not divisible by the "
                              f"{self.ctx.world_size} processes")
        self.config = config
        self.model = model.to(self.ctx.device)
        self.objects = dict(objects)
        self.train_set = train_set
        self.val_set = val_set
        self.run_dir = Path(run_dir)
        self.resume = resume
        self.progress = progress
        self.training_spec = dict(training_spec or {})
        self.run_config = dict(run_config) if run_config is not None else None
        self.local_batch = config.batch_size // self.ctx.world_size
        cuda = self.ctx.device.type == "cuda"
        self.amp = bool((config.amp and cuda) or (config.cpu_bf16 and not cuda))
        self.amp_dtype = (torch.bfloat16 if (config.amp_dtype == "bfloat16" or not cuda)
                          else torch.float16)
        if config.channels_last:
            self.model = self.model.to(memory_format=torch.channels_last)
        self.base_lrs = [config.lr_query, config.lr_key]
        self.optimizer = torch.optim.Adam([
            {"params": list(model.query_model.parameters()), "lr": config.lr_query},
            {"params": list(model.key_models.parameters()), "lr": config.lr_key},
        ])
        # A loss scaler only for float16 (bfloat16 has float32's exponent range).
        self.scaler = torch.amp.GradScaler(
            "cuda", enabled=self.amp and cuda and self.amp_dtype == torch.float16)
        self.step = 0
        self.elapsed_s = 0.0
        self.elapsed_cpu_s = 0.0
        self.history: list[dict] = []
        self._last_ckpt: Path | None = None

    # --------------------------------------------------------------------------- files

    @property
    def ckpt_dir(self) -> Path:
        return self.run_dir / "checkpoints"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "log.csv"

    def _trainer_state(self) -> dict:
        return {
            "step": int(self.step),
            "elapsed_s": float(self.elapsed_s),
            "elapsed_cpu_s": float(self.elapsed_cpu_s),
            "optimizer": self.optimizer.state_dict(),
            "scaler": self.scaler.state_dict(),
            "seed": int(self.config.seed),
            "world_size": int(self.ctx.world_size),
            "batch_size": int(self.config.batch_size),
        }

    def _spec(self) -> dict:
        from surfemb_core.models.checkpoint import build_spec

        training = dict(self.training_spec)
        training.update(asdict(self.config))
        training["world_size"] = self.ctx.world_size
        return build_spec(self.model, self.objects, training=training, step=self.step)

    def save_checkpoint(self) -> Path:
        """Rank 0: write the step checkpoint, model.pt and latest.json (atomic, in that order).

        Returns:
            The step checkpoint's path.
        """
        from surfemb_core.models.checkpoint import save_checkpoint

        spec = self._spec()
        path = self.ckpt_dir / f"step_{self.step:08d}.pt"
        save_checkpoint(path, self.model, spec=spec, extra={"trainer": self._trainer_state()})
        dtype = torch.float16 if self.config.export_dtype == "float16" else None
        save_checkpoint(self.run_dir / "model.pt", self.model, spec=spec, dtype=dtype)
        atomic_write_text(self.run_dir / "latest.json", json.dumps(
            {"step": self.step, "checkpoint": str(path.relative_to(self.run_dir))}) + "\n")
        old = sorted(self.ckpt_dir.glob("step_*.pt"))[:-self.config.keep_checkpoints]
        for p in old:
            p.unlink(missing_ok=True)
        self._last_ckpt = path
        log.info("checkpoint at step %d: %s", self.step, path)
        return path

    def _load_latest(self) -> None:
        """Load weights, optimizer and step from ``latest.json`` (rank 0 reads, all receive)."""
        payload = None
        if self.ctx.is_main:
            payload = self._read_latest()
        payload = broadcast_object(self.ctx, payload)
        if payload is None:
            return
        state_dict, trainer = payload
        self.model.load_state_dict(state_dict, strict=True)
        self.optimizer.load_state_dict(trainer["optimizer"])
        if trainer.get("scaler"):
            self.scaler.load_state_dict(trainer["scaler"])
        self.step = int(trainer["step"])
        self.elapsed_s = float(trainer.get("elapsed_s", 0.0))
        self.elapsed_cpu_s = float(trainer.get("elapsed_cpu_s", 0.0))
        if int(trainer.get("world_size", self.ctx.world_size)) != self.ctx.world_size:
            log.warning("resuming a run of %d process(es) with %d: weights, optimizer and step "
                        "carry over; the data stream is re-sharded, so the batches differ from "
                        "those of an uninterrupted run", trainer["world_size"],
                        self.ctx.world_size)
        if int(trainer.get("batch_size", self.config.batch_size)) != self.config.batch_size:
            log.warning("resuming with batch size %d, the checkpoint used %d",
                        self.config.batch_size, trainer["batch_size"])
        log.info("resumed from step %d", self.step)

    def _read_latest(self):
        from surfemb_core.models.checkpoint import load_checkpoint

        latest = self.run_dir / "latest.json"
        if not latest.is_file():
            log.info("no checkpoint in %s: starting from step 0", self.run_dir)
            return None
        try:
            entry = json.loads(latest.read_text())
            path = self.run_dir / entry["checkpoint"]
        except (ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{latest}: malformed ({e})") from None
        loaded = load_checkpoint(path, self.objects, exact_objects=True)
        trainer = loaded.extra.get("trainer")
        if not isinstance(trainer, dict):
            raise CheckpointError(f"{path}: no trainer state: cannot resume from it")
        if loaded.model.arch != self.model.arch or loaded.model.obj_ids != self.model.obj_ids:
            raise CheckpointError(
                f"{path}: the checkpoint's model ({loaded.model.arch}, ids "
                f"{loaded.model.obj_ids}) differs from the configured one ({self.model.arch}, "
                f"ids {self.model.obj_ids})")
        return loaded.model.state_dict(), trainer

    def _truncate_log(self) -> None:
        """Drop log rows written after the checkpoint being resumed from."""
        if not self.log_path.is_file():
            return
        with open(self.log_path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= self.step]
        self.history = [dict(r) for r in rows]
        self._write_log(self.history)

    def _write_log(self, rows: Sequence[Mapping]) -> None:
        """Replace ``log.csv`` with ``rows`` (header first), atomically (``surfemb_core.io``)."""
        with atomic_open(self.log_path, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=LOG_FIELDS)
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in LOG_FIELDS})

    # --------------------------------------------------------------------------- data

    @staticmethod
    def _mp_context() -> str | None:
        """``None`` (fork) unless this process holds a GL context, then ``"spawn"``.

        A GL context does not survive a fork (the children would hang), so workers are forked
        only from a process that has not rendered yet; otherwise they are spawned.
        """
        from surfemb_core.render.context import context_pid

        return "spawn" if context_pid() == os.getpid() else None

    def _train_loader(self) -> DataLoader:
        consumed = self.step * self.local_batch
        sampler = EpochSampler(len(self.train_set), rank=self.ctx.rank,
                               world_size=self.ctx.world_size, seed=self.config.seed)
        sampler.start_epoch, sampler.skip = divmod(consumed, sampler.per_epoch)
        self._per_epoch = sampler.per_epoch
        w = self.config.workers
        return DataLoader(self.train_set, batch_size=self.local_batch, sampler=sampler,
                          num_workers=w, collate_fn=collate_samples, drop_last=True,
                          pin_memory=self.ctx.device.type == "cuda",
                          persistent_workers=w > 0, worker_init_fn=_worker_init if w else None,
                          prefetch_factor=self.config.prefetch if w else None,
                          multiprocessing_context=self._mp_context() if w else None)

    def _val_loader(self) -> DataLoader | None:
        if self.val_set is None or len(self.val_set) == 0 or self.config.val_samples == 0:
            return None
        n = min(self.config.val_samples, len(self.val_set))
        idx = np.linspace(0, len(self.val_set) - 1, n).round().astype(int).tolist()
        # Rendered in this process: a few dozen crops, and no worker start-up per validation.
        return DataLoader(Subset(self.val_set, idx), batch_size=self.local_batch, shuffle=False,
                          num_workers=0, collate_fn=collate_samples)

    # --------------------------------------------------------------------------- loop

    @torch.no_grad()
    def validate(self) -> tuple[float, float, float]:
        """Mean (total, embedding, mask) loss over the fixed validation crops (eval mode)."""
        loader = self._val_loader()
        if loader is None:
            return (math.nan,) * 3
        was_training = self.model.training
        self.model.eval()
        g = torch.Generator(device=self.ctx.device).manual_seed(self.config.seed + 1)
        sums, n = torch.zeros(3, dtype=torch.float64), 0
        for batch in loader:
            batch = batch.to(self.ctx.device)
            t = batch_loss(self.model, batch, self.config.key_noise, g, self.amp,
                           amp_dtype=self.amp_dtype)
            b = len(batch)
            sums += torch.stack([t.total, t.embedding, t.mask]).double().cpu() * b
            n += b
        self.model.train(was_training)
        return tuple((sums / max(n, 1)).tolist())

    def _sync_buffers(self) -> None:
        """Give every rank rank 0's buffers (batch-norm statistics) so that states agree."""
        if self.ctx.distributed:
            import torch.distributed as dist

            for buf in self.model.buffers():
                dist.broadcast(buf.data, src=0)

    def run(self) -> TrainResult:
        """Train up to ``config.steps`` (or ``max_time_s``); returns the final state."""
        cfg, ctx = self.config, self.ctx
        # Checks first, writes after: a refused run leaves the run directory as it was.
        if self.resume:
            self._load_latest()
        elif broadcast_object(ctx, (self.run_dir / "latest.json").exists()
                              if ctx.is_main else None):
            raise ConfigError(f"{self.run_dir} already holds a run: pass --resume to continue "
                              "it, or choose another --out")
        if ctx.is_main:
            self.ckpt_dir.mkdir(parents=True, exist_ok=True)
            if self.run_config is not None:
                write_json(self.run_dir / "config.json", self.run_config)
            if self.resume:
                self._truncate_log()
        barrier(ctx)
        self.model.train()
        forward = _LossForward(self.model, cfg.share_negatives, self.amp_dtype,
                               cfg.channels_last)
        if ctx.distributed:
            from torch.nn.parallel import DistributedDataParallel as DDP

            forward = DDP(forward, device_ids=[ctx.device.index] if ctx.device.type == "cuda"
                          else None, find_unused_parameters=True)
        from surfemb_core.models import normalize_crops

        loader = self._train_loader()
        it = iter(loader)
        bar = None
        if self.progress and ctx.is_main:
            from tqdm import tqdm

            bar = tqdm(total=cfg.steps, initial=self.step, unit="step", dynamic_ncols=True)
        window = torch.zeros(3, dtype=torch.float64)
        window_n, window_t0 = 0, time.perf_counter()
        t_prev, c_prev = time.perf_counter(), time.process_time()
        train_loss = val_loss = math.nan
        last_val = (math.nan,) * 3
        try:
            while self.step < cfg.steps:
                batch = next(it).to(ctx.device, non_blocking=True)
                lr_f = set_learning_rates(self.optimizer, self.base_lrs, self.step,
                                          cfg.warmup_steps, cfg.lr_schedule, cfg.decay_steps,
                                          cfg.min_lr_factor)
                g = torch.Generator(device=ctx.device).manual_seed(
                    _step_seed(cfg.seed, self.step, ctx.rank))
                images = normalize_crops(batch.images)
                out = forward(images, batch.obj_idx, batch.mask, batch.pos_yx,
                              add_key_noise(batch.pos_coords, cfg.key_noise, g),
                              add_key_noise(batch.neg_coords, cfg.key_noise, g), self.amp)
                self.optimizer.zero_grad(set_to_none=True)
                self.scaler.scale(out[0]).backward()
                self.scaler.step(self.optimizer)
                self.scaler.update()
                self.step += 1
                now = time.perf_counter()
                self.elapsed_s += now - t_prev
                t_prev = now
                c_now = time.process_time()
                self.elapsed_cpu_s += c_now - c_prev
                c_prev = c_now
                window += out.detach().double().cpu()
                window_n += 1

                last = self.step >= cfg.steps
                stop = self._time_is_up()
                do_val = cfg.val_every > 0 and (self.step % cfg.val_every == 0 or last or stop)
                do_log = self.step % cfg.log_every == 0 or last or stop or do_val
                if do_log:
                    means = all_reduce_mean(ctx, (window / window_n).float()).tolist()
                    train_loss = means[0]
                    sps = window_n / max(time.perf_counter() - window_t0, 1e-9)
                    row = {"step": self.step, "time_s": f"{self.elapsed_s:.1f}",
                           "epoch": (self.step * self.local_batch) // max(self._per_epoch, 1),
                           "train_loss": f"{means[0]:.5f}", "train_loss_emb": f"{means[1]:.5f}",
                           "train_loss_mask": f"{means[2]:.5f}",
                           "lr_query": f"{cfg.lr_query * lr_f:.3e}",
                           "lr_key": f"{cfg.lr_key * lr_f:.3e}", "steps_per_s": f"{sps:.4f}",
                           "cpu_s": f"{self.elapsed_cpu_s:.1f}"}
                    if do_val and ctx.is_main:
                        last_val = self.validate()
                        val_loss = last_val[0]
                        row.update(val_loss=f"{last_val[0]:.5f}",
                                   val_loss_emb=f"{last_val[1]:.5f}",
                                   val_loss_mask=f"{last_val[2]:.5f}")
                    if ctx.is_main:
                        self.history.append(row)
                        self._write_log(self.history)
                    if bar is not None:
                        bar.set_postfix(loss=f"{train_loss:.3f}", val=f"{val_loss:.3f}",
                                        steps_s=f"{sps:.3f}")
                    window.zero_()
                    window_n, window_t0 = 0, time.perf_counter()
                    # validation time is not training time
                    t_prev, c_prev = time.perf_counter(), time.process_time()
                if bar is not None:
                    bar.update(1)
                if self.step % cfg.ckpt_every == 0 or last or stop:
                    self._sync_buffers()
                    if ctx.is_main:
                        self.save_checkpoint()
                    barrier(ctx)
                    t_prev, c_prev = time.perf_counter(), time.process_time()
                if stop:
                    log.info("time limit of %.0f s reached at step %d", cfg.max_time_s,
                             self.step)
                    break
        finally:
            if bar is not None:
                bar.close()
            del it
        self._sync_buffers()
        return TrainResult(step=self.step, train_loss=train_loss, val_loss=val_loss,
                           checkpoint=self._last_ckpt, weights_sha256=state_dict_sha256(
                               self.model), elapsed_s=self.elapsed_s, history=self.history,
                           elapsed_cpu_s=self.elapsed_cpu_s)

    def _time_is_up(self) -> bool:
        if self.config.max_time_s is None:
            return False
        used = self.elapsed_cpu_s if self.config.time_clock == "process" else self.elapsed_s
        up = torch.tensor([1.0 if used >= self.config.max_time_s else 0.0])
        if self.ctx.distributed:
            up = all_reduce_mean(self.ctx, up)  # any rank past the limit -> all stop
        return bool(up.item() > 0)
