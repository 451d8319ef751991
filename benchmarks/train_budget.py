"""Fixed-budget training benchmark: accuracy per CPU minute of a training recipe.

Run: ``python -m benchmarks.train_budget --minutes 5 [--recipes baseline,authors,cheap]
[--scratch] [--heldout-images 6] [--out runs/budget]``.

For each recipe (``RECIPES``) the benchmark trains the demo objects for ``--minutes`` of **process
CPU time** (``surfemb train --time-clock process --workers 0``: the crops are rendered in the
training process, so its CPU time covers data and model), not wall time, so that other load on a
shared machine does not shorten a recipe's budget. It does not make CPU time load-proof: on a
loaded 2-core machine a step costs more CPU seconds (shared caches and cores) than on an idle one,
so the load average is printed next to every figure. By default every recipe fine-tunes the
embedded checkpoint (``surfemb_core/assets/checkpoints/demo_small.pt``: AR is then far from zero,
so a few CPU minutes can show a difference); ``--scratch`` starts from random weights instead.

Each trained model is then measured on one fixed held-out synthetic split (rendered once with a
seed of its own and, by default, a *different generator setting* than the training data:
``HELDOUT_SETTINGS``), with the core's own tools:

- **held-out InfoNCE** (and mask BCE): the training loss on ``--val-crops`` fixed crops of the
  split at 224 px, 1024 positives and 1024 per-crop negatives, no augmentation, the same for every
  recipe (whatever the recipe trains with);
- **AR**: ``surfemb_core.eval.infer.run_inference`` with ground-truth boxes (224 px crops, TTA,
  RGB), then ``surfemb_core.eval.evaluate.evaluate_results`` (BOP19 VSD, MSSD, MSPD and ADD(-S)).

``baseline`` trains nothing (the starting weights). The last printed line is JSON; a Markdown
table is printed before it.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ASSETS = REPO / "surfemb_core" / "assets"

#: Recipes: ``surfemb train`` arguments on top of the common ones (``_train_command``).
#: "cosine" schedules end at ``schedule_steps``, estimated from the budget and a calibration.
RECIPES: dict[str, dict] = {
    "baseline": {"train": False, "args": []},
    # the authors' recipe (SPEC §3), with the embedded model's query lr 3e-4 (--paper-lr)
    "authors": {"args": ["--res", "224", "--n-pos", "1024", "--paper-lr", "--lr-key", "3e-5",
                         "--warmup", "50"]},
    # shared negatives + 256 positives per crop, key lr 1e-4, cosine decay
    "cheap": {"args": ["--res", "224", "--n-pos", "256", "--share-negatives", "--paper-lr",
                       "--lr-key", "1e-4", "--warmup", "50", "--lr-schedule", "cosine",
                       "--min-lr-factor", "0.1"], "res": 224, "n_pos": 256, "share": True},
    # the same at 160 px training crops (inference stays at 224)
    "cheap160": {"args": ["--res", "160", "--n-pos", "256", "--share-negatives", "--paper-lr",
                          "--lr-key", "1e-4", "--warmup", "50", "--lr-schedule", "cosine",
                          "--min-lr-factor", "0.1"], "res": 160, "n_pos": 256, "share": True},
    # the cheap recipe with the authors' key lr (isolates the key learning rate)
    "cheap_keylr3e-5": {"args": ["--res", "224", "--n-pos", "256", "--share-negatives",
                                 "--paper-lr", "--lr-key", "3e-5", "--warmup", "50",
                                 "--lr-schedule", "cosine", "--min-lr-factor", "0.1"],
                        "res": 224, "n_pos": 256, "share": True},
}

#: Generator settings of the held-out split (``SynthConfig`` fields): "same" is the training
#: data's; "other-lights" changes the number, strength and ambient level of the lights.
HELDOUT_SETTINGS: dict[str, dict] = {
    "same": {},
    "other-lights": {"lights_per_image": (2, 6), "light_intensity": (0.2, 0.7),
                     "ambient_range": (0.05, 0.2), "specular_range": (0.2, 1.0)},
}


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from surfemb_core.cli import main; "
            "sys.exit(main(sys.argv[1:]))", *args]


def _env() -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "1")
    env.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return env


def render_split(root: Path, split: str, n_images: int, seed: int, setting: dict) -> Path:
    """Render (or reuse) a synthetic BOP split of the demo objects; returns the dataset root."""
    from surfemb_core.data.synth.config import SynthConfig
    from surfemb_core.data.synth.run import generate_dataset, load_object_set

    objects, models_src = load_object_set(ASSETS / "objects")
    generate_dataset(objects, root, n_images, SynthConfig(seed=seed, **setting), split=split,
                     workers=1, models_src=models_src)
    return root


def _cpu_per_step(res: int, n_pos: int, share: bool) -> float:
    """CPU seconds of one model step (fixed batch, no data), measured now (load included)."""
    sys.path.insert(0, str(REPO))
    from benchmarks.train import _model_step_time

    r = _model_step_time(0.25, 16, res, 1024, 2, n_pos=n_pos, share_negatives=share)
    return float(r["cpu_s_per_step"])


def train_recipe(name: str, recipe: dict, data: Path, out: Path, minutes: float,
                 init: Path | None, seed: int) -> dict:
    """Train one recipe for ``minutes`` CPU minutes in a subprocess; returns its figures."""
    args = list(recipe["args"])
    extra = []
    if "--lr-schedule" in args:
        # data (rendering in-process) adds about 0.35 CPU s per step of 16 crops
        per_step = _cpu_per_step(recipe.get("res", 224), recipe.get("n_pos", 1024),
                                 recipe.get("share", False)) + 0.35
        est = max(60, int(minutes * 60 / per_step))
        extra = ["--schedule-steps", str(est)]
    cmd = _cli("train", "--data", str(data), "--split", "train_pbr", "--objects",
               str(ASSETS / "objects"), "--out", str(out), "--width", "0.25",
               "--steps", "1000000", "--max-time", str(minutes * 60), "--time-clock",
               "process", "--batch", "16", "--workers", "0", "--threads", "1",
               "--val-every", "0", "--val-fraction", "0.0", "--ckpt-every", "100000",
               "--log-every", "10", "--seed", str(seed), "--no-progress",
               *(["--init-checkpoint", str(init)] if init else []), *args, *extra)
    load0 = os.getloadavg()[0]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, env=_env(), stdout=subprocess.DEVNULL)
    wall = time.perf_counter() - t0
    import csv

    with open(out / "log.csv") as f:
        rows = list(csv.DictReader(f))
    last = rows[-1]
    return {"steps": int(last["step"]), "cpu_min": float(last["cpu_s"]) / 60,
            "wall_min": wall / 60, "train_loss_last": float(last["train_loss"]),
            "load_avg_start": round(load0, 2), "load_avg_end": round(os.getloadavg()[0], 2),
            "command": " ".join(cmd[3:]), "schedule_steps": extra[1] if extra else None}


def heldout_infonce(model_path: Path, root: Path, split: str, n_crops: int) -> dict:
    """Mean training loss terms on fixed held-out crops (224 px, 1024 + 1024, no augment)."""
    import torch

    from surfemb_core.data.training import (
        CropConfig,
        TrainingCrops,
        collate_samples,
        index_instances,
        list_images,
        open_splits,
    )
    from surfemb_core.models.checkpoint import load_checkpoint
    from surfemb_core.objects.model import load_bop_models
    from surfemb_core.train.trainer import batch_loss

    objects = load_bop_models(root / "models")
    ck = load_checkpoint(model_path, objects)
    model = ck.model.eval()
    splits = open_splits([root], split)
    cfg = CropConfig(res=224, n_pos=1024, n_neg=1024, augment=False)
    inst = index_instances(splits, list_images(splits), model.obj_ids, cfg)
    ds = TrainingCrops(splits, objects, model.obj_ids, inst, cfg, seed=12345)
    idx = np.linspace(0, len(ds) - 1, min(n_crops, len(ds))).round().astype(int)
    g = torch.Generator().manual_seed(1)
    sums, n = np.zeros(3), 0
    with torch.no_grad():
        for i in range(0, len(idx), 8):
            batch = collate_samples([ds[int(j)] for j in idx[i:i + 8]])
            t = batch_loss(model, batch, 1e-3, g)
            sums += np.array([float(t.total), float(t.embedding), float(t.mask)]) * len(batch)
            n += len(batch)
    s = sums / max(n, 1)
    return {"heldout_loss": float(s[0]), "heldout_infonce": float(s[1]),
            "heldout_mask_bce": float(s[2]), "heldout_crops": n}


def heldout_ar(model_path: Path, root: Path, split: str, out_dir: Path, seed: int) -> dict:
    """BOP19 AR with GT boxes (224 px, TTA, RGB) through the core's infer and eval."""
    from surfemb_core.bop.dataset import BopSplit
    from surfemb_core.bop.results import read_results_csv
    from surfemb_core.eval.evaluate import EvalConfig, evaluate_results, targets_from_gt
    from surfemb_core.eval.infer import InferConfig, ObjectSurfaceSource, run_inference
    from surfemb_core.models.checkpoint import load_checkpoint
    from surfemb_core.objects.model import load_bop_models
    from surfemb_core.pose import EstimatorConfig, PoseEstimator
    from surfemb_core.render.renderer import get_renderer

    objects = load_bop_models(root / "models")
    ck = load_checkpoint(model_path, objects)
    model = ck.model.eval()
    bsplit = BopSplit(root, split)
    images = sorted(bsplit.images())
    icfg = InferConfig(res=224, tta=True, seed=seed)
    surfaces = ObjectSurfaceSource(model, objects, ck.normalisation, icfg.n_surface_samples)
    est = PoseEstimator(EstimatorConfig(depth_adjust=False))
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "results.csv"
    t0 = time.process_time()
    run_inference(bsplit, model, est, surfaces, csv_path, None, icfg, images=images,
                  resume=False)
    infer_cpu = time.process_time() - t0
    results = read_results_csv(csv_path)
    targets = targets_from_gt(bsplit, images=images)
    report = evaluate_results(bsplit, objects, results, targets, EvalConfig(), get_renderer())
    d = report.to_dict()
    return {"ar": d["bop19_average_recall"], "ar_vsd": d["bop19_average_recall_vsd"],
            "ar_mssd": d["bop19_average_recall_mssd"], "ar_mspd": d["bop19_average_recall_mspd"],
            "add_s": d["add_s_recall"], "n_targets": d["n_targets"],
            "infer_cpu_s": round(infer_cpu, 1)}


def _measure(model_path: Path, heldout: Path, out_dir: Path, args, name: str) -> dict:
    m = heldout_infonce(model_path, heldout, "test", args.val_crops)
    if not args.no_ar and (args.ar_recipes is None or name in args.ar_recipes.split(",")):
        m.update(heldout_ar(model_path, heldout, "test", out_dir, args.seed + 1))
    m["load_avg_measure"] = round(os.getloadavg()[0], 2)
    return m


def _table(rows: list[dict]) -> str:
    def f(v, fmt="{:.3f}"):
        return "n/a" if v is None else fmt.format(v)

    lines = ["| recipe | CPU min | wall min | steps | held-out InfoNCE | mask BCE | AR | "
             "VSD / MSSD / MSPD | load avg |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| {r['recipe']} | {f(r.get('cpu_min'), '{:.1f}')} | "
            f"{f(r.get('wall_min'), '{:.1f}')} | {r.get('steps', 0)} | "
            f"{f(r.get('heldout_infonce'))} | {f(r.get('heldout_mask_bce'))} | "
            f"{f(r.get('ar'))} | {f(r.get('ar_vsd'))} / {f(r.get('ar_mssd'))} / "
            f"{f(r.get('ar_mspd'))} | {r.get('load_avg_start', '-')}-"
            f"{r.get('load_avg_end', r.get('load_avg_measure', '-'))} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--minutes", type=float, required=True, help="CPU minutes per recipe")
    p.add_argument("--recipes", default="baseline,authors,cheap,cheap160",
                   help=f"comma-separated, from {sorted(RECIPES)}")
    p.add_argument("--out", type=Path, default=REPO / "runs" / "budget")
    p.add_argument("--train-data", type=Path, help="BOP root with train_pbr of the demo "
                   "objects (default OUT/data/train, rendered with seed 0 when missing)")
    p.add_argument("--train-images", type=int, default=1000,
                   help="images rendered when --train-data is not given")
    p.add_argument("--heldout-images", type=int, default=6)
    p.add_argument("--heldout-setting", choices=sorted(HELDOUT_SETTINGS),
                   default="other-lights")
    p.add_argument("--heldout-seed", type=int, default=11,
                   help="seed of the held-out split (not 0, the training data's, nor 7, the "
                   "demo's)")
    p.add_argument("--val-crops", type=int, default=48, help="held-out InfoNCE crops")
    p.add_argument("--scratch", action="store_true", help="train from random weights")
    p.add_argument("--init", type=Path, default=ASSETS / "checkpoints" / "demo_small.pt")
    p.add_argument("--no-ar", action="store_true", help="held-out InfoNCE only")
    p.add_argument("--ar-recipes", help="comma-separated recipes that also get AR (default "
                   "all; AR costs about 40 CPU s per image on a loaded 2-core machine)")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    import torch

    torch.set_num_threads(1)
    names = [n.strip() for n in args.recipes.split(",") if n.strip()]
    unknown = sorted(set(names) - set(RECIPES))
    if unknown:
        p.error(f"unknown recipes {unknown}; known: {sorted(RECIPES)}")
    if args.heldout_seed in (0, 7):
        p.error("--heldout-seed must differ from the training (0) and demo (7) seeds")
    args.out.mkdir(parents=True, exist_ok=True)
    train_data = args.train_data or render_split(args.out / "data" / "train", "train_pbr",
                                                 args.train_images, 0, {})
    setting = HELDOUT_SETTINGS[args.heldout_setting]
    heldout = render_split(args.out / "data" / f"heldout_{args.heldout_setting}", "test",
                           args.heldout_images, args.heldout_seed, setting)
    init = None if args.scratch else args.init
    rows = []
    tag = "scratch" if args.scratch else "finetune"
    for name in names:
        recipe = RECIPES[name]
        row = {"recipe": name, "start": tag}
        run_dir = args.out / f"{tag}_{name}_{args.minutes:g}min"
        if recipe.get("train", True):
            if (run_dir / "done.json").is_file():
                row.update(json.loads((run_dir / "done.json").read_text()))
            else:
                if run_dir.exists():
                    import shutil

                    shutil.rmtree(run_dir)
                row.update(train_recipe(name, recipe, train_data, run_dir, args.minutes, init,
                                        args.seed))
                (run_dir / "done.json").write_text(json.dumps(row) + "\n")
            model_path = run_dir / "model.pt"
        else:
            if init is None:
                continue
            row.update(steps=0, cpu_min=0.0, wall_min=0.0,
                       load_avg_start=round(os.getloadavg()[0], 2))
            model_path = init
        row.update(_measure(model_path, heldout, run_dir / "heldout", args, name))
        rows.append(row)
        print(json.dumps(row), flush=True)
    table = _table(rows)
    print(table)
    out = {"benchmark": "train_budget", "minutes": args.minutes, "start": tag,
           "heldout": {"setting": args.heldout_setting, "images": args.heldout_images,
                       "seed": args.heldout_seed, "fields": {k: list(v) for k, v in
                                                             setting.items()}},
           "train_data": str(train_data), "rows": rows,
           "load_avg_1min": os.getloadavg()[0]}
    (args.out / f"budget_{tag}_{args.minutes:g}min.json").write_text(json.dumps(out, indent=2))
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
