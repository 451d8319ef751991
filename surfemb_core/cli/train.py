"""``surfemb train``: train the query and key models on BOP-format folders.

Single process::

    surfemb train --data data/synth --objects surfemb_core/assets/objects --out runs/demo \\
        --steps 20000 --width 0.5

Several processes (GPUs of one node, or several nodes) through torchrun, same arguments::

    torchrun --nproc_per_node 4 -m surfemb_core.cli.train --data ... --out runs/big

See docs/training.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from surfemb_core.errors import ConfigError, MalformedFileError
from surfemb_core.io import atomic_write_text, dumps_json, json_safe

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    d = p.add_argument_group("data")
    d.add_argument("--data", action="append", required=True, metavar="ROOT",
                   help="BOP dataset folder holding the split folder (repeat for several)")
    d.add_argument("--split", default="train_pbr", help="split folder in every ROOT "
                   "(default train_pbr)")
    obj = d.add_mutually_exclusive_group()
    obj.add_argument("--objects", metavar="DIR", help="BOP models folder (models_info.json + "
                     "obj_XXXXXX.ply, mm); default: ROOT/models of the first --data")
    obj.add_argument("--objects-yaml", metavar="FILE", help="objects YAML (config/objects_demo."
                     "yaml format)")
    d.add_argument("--obj-ids", type=int, nargs="+", help="train on these object ids only")
    d.add_argument("--val-scenes", type=int, nargs="+", metavar="SCENE",
                   help="scene ids held out for validation (in every ROOT)")
    d.add_argument("--val-fraction", type=float, default=0.05,
                   help="fraction of images held out when --val-scenes is not given "
                   "(default 0.05)")
    d.add_argument("--val-samples", type=int, default=64,
                   help="validation crops per evaluation (fixed subset; default 64)")
    d.add_argument("--res", type=int, default=224, help="crop side, px (default 224)")
    d.add_argument("--n-pos", type=int, default=1024, help="positive pixels per crop (1024)")
    d.add_argument("--n-neg", type=int, default=1024, help="negative samples per crop (1024)")
    d.add_argument("--no-augment", action="store_true", help="disable image augmentations")
    d.add_argument("--min-visib-fract", type=float, default=0.1,
                   help="skip instances less visible than this (default 0.1)")
    d.add_argument("--min-px-visib", type=int, default=1024,
                   help="skip instances with fewer visible pixels (default 1024)")
    d.add_argument("--principal-point-shift", type=float, default=0.0,
                   help="add to cx, cy (px); the authors used -0.5 for BOP PBR images")

    m = p.add_argument_group("model")
    m.add_argument("--emb-dim", type=int, default=12, help="embedding size E (default 12)")
    m.add_argument("--width", type=float, default=1.0,
                   help="channel multiplier of the query model (1.0 = paper; 0.5 = small)")
    m.add_argument("--single-decoder", action="store_true",
                   help="one decoder for all objects instead of one per object")
    m.add_argument("--backbone-weights", metavar="PATH",
                   help="local torchvision resnet18 ImageNet state dict (width 1.0 only)")
    m.add_argument("--init-checkpoint", metavar="PATH",
                   help="start from this project checkpoint's weights (fine-tuning; same "
                   "width, objects and embedding size); the optimizer starts fresh")

    t = p.add_argument_group("training")
    t.add_argument("--out", required=True, metavar="RUN_DIR", help="run directory")
    t.add_argument("--resume", action="store_true", help="continue the run in --out")
    t.add_argument("--steps", type=int, default=10_000, help="total optimisation steps")
    t.add_argument("--max-time", type=float, metavar="SECONDS",
                   help="stop with a checkpoint after this much training time")
    t.add_argument("--batch", type=int, default=16, help="global batch size (default 16)")
    t.add_argument("--lr-query", type=float, default=1e-4,
                   help="query model learning rate (default 1e-4, the authors' code)")
    t.add_argument("--paper-lr", action="store_true",
                   help="use the paper's query learning rate 3e-4")
    t.add_argument("--lr-key", type=float, default=3e-5, help="key model lr (default 3e-5)")
    t.add_argument("--warmup", type=int, default=2000, help="linear warm-up steps (2000)")
    t.add_argument("--lr-schedule", choices=("constant", "cosine", "onecycle"),
                   default="constant", help="after the warm-up: constant (the authors'), "
                   "cosine decay, or one-cycle (warm-up from --min-lr-factor, cosine decay)")
    t.add_argument("--schedule-steps", type=int, metavar="N",
                   help="step at which the cosine decay ends (default --steps)")
    t.add_argument("--min-lr-factor", type=float, default=0.0,
                   help="learning-rate factor at the end of the decay (default 0)")
    t.add_argument("--share-negatives", action="store_true",
                   help="one negative set per object and batch (cheaper keys and loss; "
                   "combine with a smaller --n-pos, e.g. 256)")
    t.add_argument("--time-clock", choices=("wall", "process"), default="wall",
                   help="what --max-time measures: training wall time, or this process' CPU "
                   "time (workers not counted: use --workers 0 to budget the data too)")
    t.add_argument("--prefetch", type=int, default=2,
                   help="batches each DataLoader worker renders ahead (default 2)")
    t.add_argument("--amp-dtype", choices=("float16", "bfloat16"), default="float16",
                   help="autocast dtype on CUDA (float16 with a loss scaler, or bfloat16)")
    t.add_argument("--cpu-bf16", action="store_true",
                   help="bfloat16 autocast of the query model on the CPU")
    t.add_argument("--channels-last", action="store_true",
                   help="channels-last memory format for the query model")
    t.add_argument("--key-noise", type=float, default=1e-3,
                   help="noise on normalised coordinates before the key model (1e-3)")
    t.add_argument("--workers", type=int, default=2, help="DataLoader workers per process")
    t.add_argument("--threads", type=int, help="torch intra-op threads of the trainer")
    t.add_argument("--ckpt-every", type=int, default=1000, help="checkpoint interval, steps")
    t.add_argument("--val-every", type=int, default=500,
                   help="validation interval, steps (0: only at the end)")
    t.add_argument("--log-every", type=int, default=20, help="log.csv row interval, steps")
    t.add_argument("--keep", type=int, default=2, help="step checkpoints to keep (default 2)")
    t.add_argument("--export-dtype", choices=("float32", "float16"), default="float32",
                   help="dtype of RUN_DIR/model.pt (float16 halves it)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
    t.add_argument("--no-amp", action="store_true", help="no mixed precision on CUDA")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--write-weights-hash", action="store_true",
                   help="each rank writes RUN_DIR/weights_hash.rank<R>.txt at the end (tests)")


def _load_objects(args):
    from surfemb_core.objects.model import load_bop_models, load_objects_yaml

    if args.objects_yaml:
        objects = load_objects_yaml(args.objects_yaml)
    else:
        objects = load_bop_models(args.objects or Path(args.data[0]) / "models")
    if args.obj_ids:
        missing = sorted(set(args.obj_ids) - set(objects))
        if missing:
            raise ConfigError(f"--obj-ids {missing} are not among the objects "
                              f"{sorted(objects)}")
        objects = {i: objects[i] for i in sorted(set(args.obj_ids))}
    return dict(sorted(objects.items()))


def _run_config(args) -> dict:
    keys = ("data", "split", "objects", "objects_yaml", "obj_ids", "val_scenes", "val_fraction",
            "val_samples", "res", "n_pos", "n_neg", "no_augment", "min_visib_fract",
            "min_px_visib", "principal_point_shift", "emb_dim", "width", "single_decoder",
            "backbone_weights", "steps", "max_time", "batch", "lr_query", "lr_key", "warmup",
            "key_noise", "ckpt_every", "val_every", "seed", "init_checkpoint", "lr_schedule",
            "schedule_steps", "min_lr_factor", "share_negatives", "time_clock", "paper_lr")
    return {k: getattr(args, k) for k in keys}


def check_run_dir(out: Path, resume: bool) -> None:
    """Refuse, before anything is read or written, a run directory that cannot be used.

    Raises:
        ConfigError: ``out`` is a file, or it holds a run (``latest.json``) and ``resume`` is
            False (without this check a new run would replace the old run's ``config.json``).
    """
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} is a file, not a run directory")
    if not resume and (out / "latest.json").exists():
        raise ConfigError(f"{out} already holds a run: pass --resume to continue it, or choose "
                          "another --out")


def run(args: argparse.Namespace) -> int:
    import torch

    from surfemb_core.data.training import (
        CropConfig,
        TrainingCrops,
        index_instances,
        list_images,
        open_splits,
        split_images,
    )
    from surfemb_core.models.surfemb import SurfEmbModel
    from surfemb_core.train.distributed import init_distributed, shutdown_distributed
    from surfemb_core.train.trainer import TrainConfig, Trainer

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    check_run_dir(out, args.resume)
    ctx = init_distributed(args.device)
    try:
        objects = _load_objects(args)
        obj_ids = list(objects)
        crop_cfg = CropConfig(res=args.res, n_pos=args.n_pos, n_neg=args.n_neg,
                              augment=not args.no_augment, min_visib_fract=args.min_visib_fract,
                              min_px_visib=args.min_px_visib,
                              principal_point_shift=args.principal_point_shift)
        val_cfg = dataclasses.replace(crop_cfg, augment=False)
        splits = open_splits(args.data, args.split)
        train_images, val_images = split_images(list_images(splits), args.val_scenes,
                                                args.val_fraction, args.seed)
        train_inst = index_instances(splits, train_images, obj_ids, crop_cfg)
        val_inst = index_instances(splits, val_images, obj_ids, crop_cfg)
        counts = {o: sum(i.obj_id == o for i in train_inst) for o in obj_ids}
        log.info("%d training images (%d instances: %s), %d validation images (%d instances)",
                 len(train_images), len(train_inst), counts, len(val_images), len(val_inst))
        for o, c in counts.items():
            if c == 0:
                log.warning("object %d has no usable training instance", o)
        train_set = TrainingCrops(splits, objects, obj_ids, train_inst, crop_cfg,
                                  seed=args.seed, rank=ctx.rank)
        val_set = (TrainingCrops(splits, objects, obj_ids, val_inst, val_cfg,
                                 seed=args.seed + 1, rank=0) if val_inst else None)
        torch.manual_seed(args.seed)  # initial weights (DDP then broadcasts rank 0's)
        model = SurfEmbModel(obj_ids, emb_dim=args.emb_dim, width=args.width,
                             separate_decoders=not args.single_decoder,
                             backbone_weights=args.backbone_weights)
        if args.init_checkpoint:
            from surfemb_core.train.trainer import load_initial_weights

            load_initial_weights(model, args.init_checkpoint, objects)
        cfg = TrainConfig(
            steps=args.steps, batch_size=args.batch,
            lr_query=3e-4 if args.paper_lr else args.lr_query, lr_key=args.lr_key,
            warmup_steps=args.warmup, key_noise=args.key_noise, ckpt_every=args.ckpt_every,
            val_every=args.val_every, val_samples=args.val_samples, log_every=args.log_every,
            workers=args.workers, amp=not args.no_amp, seed=args.seed,
            keep_checkpoints=args.keep, export_dtype=args.export_dtype,
            max_time_s=args.max_time, time_clock=args.time_clock,
            lr_schedule=args.lr_schedule, schedule_steps=args.schedule_steps,
            min_lr_factor=args.min_lr_factor, share_negatives=args.share_negatives,
            prefetch=args.prefetch, amp_dtype=args.amp_dtype, cpu_bf16=args.cpu_bf16,
            channels_last=args.channels_last)
        run_cfg = json_safe(_run_config(args))
        if ctx.is_main and args.resume and (out / "config.json").is_file():
            try:
                old = json.loads((out / "config.json").read_text())
            except ValueError as err:
                raise MalformedFileError(out / "config.json", f"not JSON ({err})") from None
            diff = {k: (old.get(k), v) for k, v in run_cfg.items()
                    if k not in ("steps", "max_time") and old.get(k) != v}
            if diff:
                log.warning("resuming with changed settings (old, new): %s", diff)
        spec = {"data": [str(d) for d in args.data], "split": args.split, "res": args.res,
                "n_pos": args.n_pos, "n_neg": args.n_neg, "augment": not args.no_augment,
                "val_scenes": args.val_scenes, "val_fraction": args.val_fraction,
                "init_checkpoint": args.init_checkpoint}
        trainer = Trainer(model, objects, train_set, val_set, cfg, out, ctx,
                          resume=args.resume, progress=not args.no_progress,
                          training_spec=spec, run_config=run_cfg)
        result = trainer.run()
        if args.write_weights_hash:
            atomic_write_text(out / f"weights_hash.rank{ctx.rank}.txt",
                              result.weights_sha256 + "\n")
        if ctx.is_main:
            # strict JSON: a loss that was never measured (no validation set) prints null
            print(dumps_json({"step": result.step, "train_loss": result.train_loss,
                              "val_loss": result.val_loss, "elapsed_s": round(
                                  result.elapsed_s, 1), "checkpoint": str(result.checkpoint),
                              "model": str(out / "model.pt")}, indent=None))
        return 0
    finally:
        shutdown_distributed(ctx)


def main(argv: list[str] | None = None) -> int:
    """Entry point for ``python -m surfemb_core.cli.train`` (used by torchrun)."""
    from surfemb_core.cli import main as surfemb_main

    return surfemb_main(["train", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
