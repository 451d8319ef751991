"""Training throughput: optimisation steps/s at 224 px, batch 16, and training crops/s.

Run: ``python -m benchmarks.train [--threads 2] [--widths 1.0,0.5,0.4] [--steps 3]
[--res 160] [--n-pos 256 --share-negatives] [--device cuda --amp-dtype bfloat16]``.

(a) Model step: forward + loss + backward + Adam step of a 3-object SurfEmbModel (separate
    decoders) on a fixed batch of 16 crops of 224 px with 1024 positives and 1024 negatives per
    crop (the batch is pre-made, so this is the trainer's compute alone), per width.
(b) Data: training crops/s made by one process (read, crop, augment, render the ground truth,
    sample positives and negatives) from a small synthetic BOP folder written first.
With ``w`` DataLoader workers on separate cores the data side delivers about ``w x`` (b) crops/s;
a step needs 16 crops, and the slower of the two sides sets the training rate. Wall-clock times
are medians; "cpu" is this process' CPU time per step (all threads), which other load on a
shared machine disturbs less. On CUDA (``--device cuda``, or ``auto`` when a GPU is present)
the step runs under autocast (``--amp-dtype``; float16 with a GradScaler) and is timed with
``torch.cuda.synchronize``; steps/s is then the GPU figure. The last printed line is JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch


def _model_step_time(width: float, batch: int, res: int, n: int, steps: int,
                     n_pos: int | None = None, share_negatives: bool = False,
                     device: str = "cpu", amp_dtype: str = "float16") -> dict:
    from surfemb_core.data.training import TrainingBatch
    from surfemb_core.models.surfemb import SurfEmbModel
    from surfemb_core.train.trainer import batch_loss

    dev = torch.device(device)
    cuda = dev.type == "cuda"
    dtype = torch.bfloat16 if amp_dtype == "bfloat16" else torch.float16
    n_pos = n if n_pos is None else n_pos
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    model = SurfEmbModel([1, 2, 3], width=width).train().to(dev)
    opt = torch.optim.Adam(model.parameters(), 1e-4)
    scaler = torch.amp.GradScaler("cuda", enabled=cuda and dtype == torch.float16)
    mask = torch.zeros(batch, res, res, dtype=torch.bool)
    mask[:, res // 4: 3 * res // 4, res // 4: 3 * res // 4] = True
    b = TrainingBatch(
        images=torch.randint(0, 255, (batch, res, res, 3), generator=g, dtype=torch.uint8),
        mask=mask,
        pos_yx=torch.randint(res // 4, 3 * res // 4, (batch, n_pos, 2), generator=g),
        pos_coords=torch.rand(batch, n_pos, 3, generator=g) * 2 - 1,
        neg_coords=torch.rand(batch, n, 3, generator=g) * 2 - 1,
        obj_idx=torch.arange(batch) % 3).to(dev)
    gd = torch.Generator(device=dev).manual_seed(0)

    def step():
        loss = batch_loss(model, b, 1e-3, gd, amp=cuda, share_negatives=share_negatives,
                          amp_dtype=dtype).total
        opt.zero_grad(set_to_none=True)
        scaler.scale(loss).backward()
        scaler.step(opt)
        scaler.update()

    def sync():
        if cuda:
            torch.cuda.synchronize(dev)

    step()  # warm-up
    sync()
    wall, cpu = [], []
    for _ in range(steps):
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        sync()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    params = sum(p.numel() for p in model.parameters())
    return {"width": width, "res": res, "n_pos": n_pos, "share_negatives": share_negatives,
            "device": str(dev), "amp": (amp_dtype if cuda else None),
            "params_M": round(params / 1e6, 3),
            "step_s": round(float(np.median(wall)), 3),
            "steps_per_s": round(1.0 / float(np.median(wall)), 4),
            "cpu_s_per_step": round(float(np.median(cpu)), 3)}


def _data_rate(res: int, n: int, crops: int) -> dict:
    """Crops/s of one process on a small synthetic folder (written by ``surfemb synth``)."""
    import subprocess

    from surfemb_core.data.training import (
        CropConfig,
        TrainingCrops,
        index_instances,
        list_images,
        open_splits,
    )
    from surfemb_core.objects.model import load_bop_models

    assets = Path(__file__).resolve().parents[1] / "surfemb_core" / "assets" / "objects"
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        cli = "import sys; from surfemb_core.cli import main; sys.exit(main(sys.argv[1:]))"
        subprocess.run([sys.executable, "-c", cli, "synth", "--models",
                        str(assets), "--out", str(root), "--images", "6", "--workers", "1",
                        "--no-progress", "--log-level", "WARNING"], check=True,
                       stdout=subprocess.DEVNULL)
        splits = open_splits([root], "train_pbr")
        objects = load_bop_models(root / "models")
        cfg = CropConfig(res=res, n_pos=n, n_neg=n)
        inst = index_instances(splits, list_images(splits), list(objects), cfg)
        ds = TrainingCrops(splits, objects, list(objects), inst, cfg, seed=0)
        ds[(0, 0)]  # GL context, shaders, mesh upload
        t0, c0 = time.perf_counter(), time.process_time()
        for i in range(crops):
            ds[(1, i % len(ds))]
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"crops_per_s": round(crops / wall, 2), "ms_per_crop": round(1000 * wall / crops, 1),
            "cpu_ms_per_crop": round(1000 * cpu / crops, 1), "instances": len(inst)}


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2, help="torch threads (default 2)")
    p.add_argument("--widths", default="1.0,0.5,0.4", help="query model widths")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--res", type=int, default=224)
    p.add_argument("--n", type=int, default=1024, help="negatives (and default positives) "
                   "per crop")
    p.add_argument("--n-pos", type=int, help="positives per crop (default --n)")
    p.add_argument("--share-negatives", action="store_true",
                   help="one negative set per object and batch (the cheaper recipe)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                   help="auto: CUDA when present")
    p.add_argument("--amp-dtype", choices=("float16", "bfloat16"), default="bfloat16",
                   help="autocast dtype on CUDA")
    p.add_argument("--no-data", action="store_true", help="skip the data benchmark")
    p.add_argument("--steps", type=int, default=3, help="timed steps per width")
    p.add_argument("--crops", type=int, default=48, help="timed crops of the data benchmark")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    device = ("cuda" if torch.cuda.is_available() else "cpu") if args.device == "auto" \
        else args.device
    if device == "cuda" and not torch.cuda.is_available():
        p.error("--device cuda, but torch sees no CUDA device")
    models = []
    for w in (float(x) for x in args.widths.split(",")):
        r = _model_step_time(w, args.batch, args.res, args.n, args.steps, args.n_pos,
                             args.share_negatives, device, args.amp_dtype)
        print(f"width {w} on {device}: {r['step_s']} s/step ({r['steps_per_s']} steps/s), "
              f"{r['cpu_s_per_step']} cpu s/step, {r['params_M']} M parameters", flush=True)
        models.append(r)
    data = None
    if not args.no_data:
        data = _data_rate(args.res, args.n, args.crops)
        print(f"data: {data['crops_per_s']} crops/s per process ({data['ms_per_crop']} ms/"
              f"crop, {data['cpu_ms_per_crop']} cpu ms/crop)", flush=True)
    out = {"benchmark": "train", "device": device,
           "gpu": torch.cuda.get_device_name(0) if device == "cuda" else None,
           "res": args.res, "batch": args.batch,
           "n_pos": args.n if args.n_pos is None else args.n_pos, "n_neg": args.n,
           "share_negatives": args.share_negatives, "threads": args.threads,
           "torch_threads": torch.get_num_threads(), "model_steps": models, "data": data,
           "load_avg_1min": os.getloadavg()[0]}  # other load on the machine disturbs the figures
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
