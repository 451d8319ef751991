"""Pose estimator benchmark: a family of synthetic oracle conditions, accuracy and seconds.

Run: ``python -m benchmarks.estimator [--crops 6] [--samples 75000] [--conditions all]
[--configs default,authors] [--threads N] [--device cpu] [--loaded-crops 4] [--hog-nice 0]
[--inter-op]``.

Every condition renders an object at random poses into 224 x 224 crops and builds oracle network
outputs (``surfemb_core.pose.synthetic``): queries ``scale x`` unit random Fourier features of the
rendered object coordinates plus noise, keys the same features at the surface samples. The
conditions (``CONDITIONS``): sharp and soft distributions (query scale 5-25, noise up to the
signal), Poisson-disk and area-uniform samples, a mesh of overlapping parts (interior samples),
a thin plate, a small object (<= 40 px), truncation at the crop border, a confident mask over
strong-noise occluded queries, a rotationally symmetric can (recall up to symmetry), RGB-D with a
10 % depth error, the issue's held-out mix (overlapping parts, area-uniform samples, scale
25, noise 1.1 per dimension, mask +-4, a strong-noise band), and a real occluder (the same
strong-noise band, but the mask is that of the visible part, with edges blurred by 1.5 px as a
trained mask head's are), and the sharp mug with its mask dilated or eroded by 2 px (a mask head
a little too loose or too tight).

Per condition, whether the ground truth is identifiable to 0.1 d: the median image motion
(MSPD) of a 0.1 d depth error along the viewing ray, ``depth_motion_px``, against
``IDENTIFIABLE_MIN_PX`` (1 px; the 36 px object's is 0.3-0.4 px, every other condition's
1.2-2.1 px). The JSON also gives the lowest recall over the identifiable conditions and the
highest median MSPD over the sharp ones, per configuration. The JSON is strict: a figure with
no value (the median MSPD of a condition where most crops got no pose) is ``null``.
Per condition and configuration: recall (MSSD < 0.1 d), median MSPD of the best hypothesis
(before refinement) and of the final pose, median wall and CPU seconds per crop. ``default`` is
``EstimatorConfig()``; ``authors`` the authors' configuration of the same method on the same
inputs (``EstimatorConfig.authors()``: every hypothesis scored, one refinement of the best).
The loaded mode times the default setting on ``--loaded-crops`` sharp crops while two spinning
worker processes keep both cores busy, at the estimator's priority by default (``--hog-nice
0``; 19 was the default before 2026-12-19 and lets the estimator take whatever it needs).
``--inter-op`` also times one frame of ``--inter-op-crops`` crops through ``estimate_batch``
with 1 and 2 inter-op workers.
Give ``cat /proc/loadavg`` beside every figure: the load average is printed and in the JSON.
CUDA runs when ``--device cuda`` and a GPU is present. The last printed line is JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import os
import time
from pathlib import Path

import numpy as np
import torch

import surfemb_core
from surfemb_core.eval.metrics import mspd, mssd
from surfemb_core.geometry.pose import Pose
from surfemb_core.io import json_safe
from surfemb_core.objects.model import load_bop_models
from surfemb_core.objects.sampling import even_surface_samples, uniform_surface_samples
from surfemb_core.pose import EstimatorConfig, PoseEstimator
from surfemb_core.pose.synthetic import (
    axial_key_fn,
    fourier_key_fn,
    make_oracle_crop,
    multipart_object,
    oracle_surface,
    plate_object,
)

E = 12
STRONG = 1.0 / np.sqrt(E)  # x query_scale: a band as strong as the signal

# A condition counts as identifiable to 0.1 d when a depth error of 0.1 d along the viewing ray
# moves the object's image by at least this much (MSPD, px; median over its crops,
# ``depth_motion_px``). Why: depth is what the failures miss, and its cue from RGB is the
# object's image size. The mask outline is quantised to whole pixels (each side uniform over
# one pixel), so below about a pixel of motion the 0.1 d ball is finer than what the crop
# resolves: at 36 px a 0.1 d depth error moves the image by 0.4 px (0.26 px at the least).
# The threshold is a convention (a pixel), not a bound: averaging along a long outline can
# resolve less than a pixel, and the small object is still benchmarked and reported.
IDENTIFIABLE_MIN_PX = 1.0
# step of the discretised continuous symmetry in the symmetric condition's MSSD and MSPD,
# degrees. 2 before 2026-12-24 (third session): the nearest of its rotations could then be up
# to 1 deg off, 0.6 px at the can's rim at these distances, which the median MSPD counted as
# error (measured on 10 can crops of seed 0: 1.49 px at 2 deg, 1.38 px at 0.1 deg).
SYMMETRY_STEP_DEG = 0.5
# name: object, sample kind, key function, crop keywords, sharp (identifiability is measured:
# ``IDENTIFIABLE_MIN_PX``)
CONDITIONS: dict[str, dict] = {
    "sharp": dict(obj="mug", crop=dict(query_scale=20.0, noise=0.05, band=0.2)),
    "scale25_noisy": dict(obj="mug", crop=dict(query_scale=25.0, noise=0.15, band=0.0)),
    "soft": dict(obj="mug", crop=dict(query_scale=5.0, noise=1.0, band=0.0), sharp=False),
    "uniform_samples": dict(obj="mug", samples="uniform", crop=dict(query_scale=20.0)),
    "multipart": dict(obj="multipart", crop=dict(query_scale=20.0)),
    "thin_plate": dict(obj="plate", crop=dict(query_scale=20.0)),
    "small_40px": dict(obj="mug", crop=dict(query_scale=20.0, span=36 / 224)),
    "truncated": dict(obj="mug", crop=dict(query_scale=20.0, band=0.0, truncate=0.35)),
    "occluded_confident_mask": dict(
        obj="mug", crop=dict(query_scale=20.0, band=0.35, band_noise=20.0 * STRONG)
    ),
    "symmetric": dict(obj="can", keys="axial", crop=dict(query_scale=20.0), symmetric=True),
    "rgbd_10pct": dict(
        obj="mug", crop=dict(query_scale=20.0, depth_noise=0.10, depth_dropout=0.1)
    ),
    "heldout": dict(
        obj="multipart", samples="uniform",
        crop=dict(query_scale=25.0, noise=1.1 * np.sqrt(E) / 25.0, mask_logit=4.0, band=0.25,
                  band_noise=25.0 * STRONG),
        sharp=False,
    ),  # fmt: skip
    # appended: a condition's seed follows its index here
    "occluded_visible_mask": dict(
        obj="mug", crop=dict(query_scale=20.0, band=0.35, band_noise=20.0 * STRONG,
                             band_visible=True, mask_blur=1.5),
    ),  # fmt: skip
    # appended (fourth 2026-12-24 session): a mask head 2 px too loose or too tight, which
    # the rendered masks above never are; a refinement term that trusts the outline to a
    # pixel (``refine_outline``) fails here
    "mask_dilated_2px": dict(obj="mug", crop=dict(query_scale=20.0, mask_offset_px=2.0)),
    "mask_eroded_2px": dict(obj="mug", crop=dict(query_scale=20.0, mask_offset_px=-2.0)),
    # appended (fifth 2026-12-24 session): a blob of a mask, as a weak mask head predicts (the
    # handle, thinner than 6 px in some views, gone, its hole and the concavities filled): an
    # error that no uniform offset of the outline absorbs
    "mask_smoothed_3px": dict(obj="mug", crop=dict(query_scale=20.0, mask_smooth_px=3.0)),
}


def authors_config() -> EstimatorConfig:
    """The authors' configuration (falls back to ``score_all=True`` for older estimators)."""
    if hasattr(EstimatorConfig, "authors"):
        return EstimatorConfig.authors()
    return EstimatorConfig(score_all=True)


def _hog(stop, niceness: int) -> None:  # pragma: no cover - runs in a child process
    os.nice(niceness)
    x = 0
    while not stop.is_set():
        for _ in range(100_000):
            x += 1


class CpuHog:
    """Spinning worker processes (both cores busy) for the loaded mode.

    Args:
        n: processes.
        niceness: their ``nice`` increment: 0 competes with the estimator as another node of
            a robot would (the default of ``--hog-nice``); 19 only soaks up idle time.
    """

    def __init__(self, n: int = 2, niceness: int = 0):
        ctx = mp.get_context("spawn")
        self.stop = ctx.Event()
        self.procs = [
            ctx.Process(target=_hog, args=(self.stop, niceness), daemon=True) for _ in range(n)
        ]

    def __enter__(self):
        for p in self.procs:
            p.start()
        time.sleep(0.5)
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for p in self.procs:
            p.join(5)
            if p.is_alive():
                p.terminate()


class _Object:
    """Object, surface samples, keys and a renderer for one condition."""

    def __init__(self, obj, samples: str, keys: str, n: int, renderer, seed: int):
        self.obj = obj
        if samples == "uniform":
            ss = uniform_surface_samples(obj, n, np.random.default_rng(seed))
        else:
            ss = even_surface_samples(obj, n)
        self.points, self.normals = ss.points, ss.normals
        self.key_fn = (axial_key_fn if keys == "axial" else fourier_key_fn)(E, 1.0, seed=0)
        self.surface = oracle_surface(ss.points, ss.normals, obj.diameter, self.key_fn,
                                      obj.normalize)  # fmt: skip
        self.verts = np.asarray(obj.mesh.vertices)
        self.renderer = renderer

    def render(self, K, pose, res):
        r = self.renderer.render_object(self.obj, K, pose, res, res)
        return r.coords, r.mask, r.depth

    def crop(self, rng, **kw):
        return make_oracle_crop(
            rng, self.points, self.normals, self.obj.diameter, self.key_fn, self.obj.normalize,
            self.render if self.renderer is not None else None, **kw,
        )  # fmt: skip


def _objects() -> dict:
    bop = load_bop_models(Path(surfemb_core.__file__).parent / "assets" / "objects")
    return {"mug": bop[1], "can": bop[3], "multipart": multipart_object(), "plate": plate_object()}


def depth_motion_px(crops, verts: np.ndarray, diameter: float, syms=None) -> float:
    """Median image motion of a 0.1 d depth error: MSPD (px) between each crop's true pose and
    the same pose moved ``0.1 * diameter`` farther along its viewing ray.

    Args:
        crops: oracle crops (``.pose``, ``.obs.K_crop``).
        verts: (V, 3) mesh vertices, object frame, mm.
        diameter: object diameter, mm.
        syms: optional (S, 4, 4) symmetry transforms (MSPD up to symmetry).
    """
    px = []
    for c in crops:
        t = np.asarray(c.pose.t_cam_obj, dtype=np.float64)
        far = Pose(c.pose.R_cam_obj, t * (1.0 + 0.1 * diameter / np.linalg.norm(t)))
        px.append(mspd(far, c.pose, c.obs.K_crop, verts, syms))
    return float(np.median(px)) if px else float("nan")


def _evaluate(est, crops, scene, syms, seed0: int, generator_device: str) -> list[dict]:
    rows = []
    d = scene.obj.diameter
    for i, c in enumerate(crops):
        g = torch.Generator(device=generator_device).manual_seed(seed0 + i)
        c0 = time.process_time()
        r = est.estimate(c.obs, scene.surface, g)
        cpu = time.process_time() - c0
        ok = r.pose is not None
        K = c.obs.K_crop
        rows.append(
            {
                "total": r.timings.get("total", float("nan")),
                "cpu": cpu,
                "refine": r.timings.get("refine", float("nan")),
                "mssd": mssd(r.pose, c.pose, scene.verts, syms) / d if ok else np.inf,
                "mspd_init": mspd(r.initial_pose, c.pose, K, scene.verts, syms) if ok else np.inf,
                "mspd": mspd(r.pose, c.pose, K, scene.verts, syms) if ok else np.inf,
            }
        )
    return rows


def _summary(rows: list[dict]) -> dict:
    timed = rows[1:] if len(rows) > 2 else rows  # first crop: warm-up
    return {
        "recall": float(np.mean([r["mssd"] < 0.1 for r in rows])),
        "median_mspd_init_px": float(np.median([r["mspd_init"] for r in rows])),
        "median_mspd_px": float(np.median([r["mspd"] for r in rows])),
        "median_total_s": float(np.median([r["total"] for r in timed])),
        "median_cpu_s": float(np.median([r["cpu"] for r in timed])),
        "median_refine_s": float(np.median([r["refine"] for r in timed])),
        "crops": len(rows),
    }


def _inter_op(est_cfg, scene, crops, device) -> dict:
    """One frame of crops through estimate_batch: sequential vs inter-op workers."""
    out = {}
    obs = [c.obs for c in crops]
    surfs = [scene.surface] * len(crops)
    for workers in (1, 2):
        cfg = dataclasses.replace(est_cfg, **({"batch_workers": workers}
                                              if hasattr(est_cfg, "batch_workers") else {}))
        est = PoseEstimator(cfg, device=device)
        est.estimate_batch(obs[:1], surfs[:1], torch.Generator().manual_seed(0))  # warm-up
        t0, c0 = time.perf_counter(), time.process_time()
        est.estimate_batch(obs, surfs, torch.Generator().manual_seed(0))
        out[f"workers_{workers}"] = {
            "frame_s": time.perf_counter() - t0,
            "cpu_s": time.process_time() - c0,
            "crops": len(crops),
        }
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--crops", type=int, default=6, help="crops per condition")
    p.add_argument("--samples", type=int, default=75_000)
    p.add_argument("--conditions", default="all", help="comma list or 'all'")
    p.add_argument("--configs", default="default,authors")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch default)")
    p.add_argument("--device", default="cpu", help="cpu or cuda (cuda: skipped without GPU)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--loaded-crops", type=int, default=4, help="0 skips the loaded mode")
    p.add_argument("--hog-nice", type=int, default=0,
                   help="nice increment of the loaded mode's two spinning processes (0: they "
                        "compete at the estimator's priority; 19: idle time only)")
    p.add_argument("--inter-op", action="store_true")
    p.add_argument("--inter-op-crops", type=int, default=4, help="crops of the inter-op frame")
    p.add_argument("--no-render", action="store_true", help="point z-buffer instead of GL")
    p.add_argument(
        "--set", action="append", default=[], metavar="FIELD=VALUE",
        help="override a field of the default configuration (repeatable), e.g. refine_top_k=1",
    )  # fmt: skip
    args = p.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        print(f"device {device} not available: CUDA run skipped")
        out = {"device": device, "skipped": "no CUDA device"}
        print(json.dumps(out))
        return out
    renderer = None
    if not args.no_render:
        try:
            from surfemb_core.render.renderer import Renderer

            renderer = Renderer()
        except Exception as e:  # noqa: BLE001 - any GL failure: fall back to points
            print(f"renderer unavailable ({e}); point z-buffer crops")
    names = list(CONDITIONS) if args.conditions == "all" else args.conditions.split(",")
    overrides = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        overrides[k] = json.loads(v) if v[:1] in "-0123456789tf[" else v
    configs = {"default": EstimatorConfig(**overrides), "authors": authors_config()}
    configs = {k: configs[k] for k in args.configs.split(",")}
    objects = _objects()
    scenes: dict[tuple, _Object] = {}
    load0 = os.getloadavg()
    print(
        f"{args.crops} crops per condition, 224 x 224, ~{args.samples} samples, torch threads "
        f"{torch.get_num_threads()}, device {device}, load average {load0[0]:.2f} on "
        f"{os.cpu_count()} cores"
    )
    results: dict[str, dict] = {}
    all_rows: dict[str, list] = {k: [] for k in configs}
    for name in names:
        spec = CONDITIONS[name]
        skey = (spec["obj"], spec.get("samples", "poisson"), spec.get("keys", "fourier"))
        if skey not in scenes:
            scenes[skey] = _Object(objects[skey[0]], skey[1], skey[2], args.samples, renderer,
                                   args.seed)  # fmt: skip
        scene = scenes[skey]
        syms = (scene.obj.symmetries.transforms(SYMMETRY_STEP_DEG) if spec.get("symmetric")
                else None)  # fmt: skip
        rng = np.random.default_rng(args.seed + 1000 * list(CONDITIONS).index(name))
        crops = [scene.crop(rng, **spec["crop"]) for _ in range(args.crops)]
        motion = depth_motion_px(crops, scene.verts, scene.obj.diameter, syms)
        res = {
            "identifiable": bool(motion >= IDENTIFIABLE_MIN_PX), "depth_motion_px": motion,
            "sharp": spec.get("sharp", True),
        }  # fmt: skip
        for cname, cfg in configs.items():
            est = PoseEstimator(cfg, device=device)
            rows = _evaluate(est, crops, scene, syms, args.seed, "cpu")
            all_rows[cname] += rows[1:] if len(rows) > 2 else rows
            res[cname] = _summary(rows)
        res["load_average"] = os.getloadavg()[0]
        results[name] = res
        line = f"{name:24s} load {res['load_average']:.2f} | 0.1 d depth: {motion:.2f} px"
        for cname in configs:
            s = res[cname]
            line += (
                f" | {cname}: recall {s['recall']:.2f} MSPD {s['median_mspd_init_px']:.2f} -> "
                f"{s['median_mspd_px']:.2f} px, {s['median_total_s']:.2f} s "
                f"(cpu {s['median_cpu_s']:.2f})"
            )
        print(line, flush=True)
    out: dict = {
        "device": device,
        "crops_per_condition": args.crops,
        "samples": args.samples,
        "threads": torch.get_num_threads(),
        "overrides": overrides,
        "num_threads_config": getattr(EstimatorConfig(), "num_threads", None),
        "load_average_start": load0[0],
        "load_average_end": os.getloadavg()[0],
    }
    if "default" in configs:
        out["median_total_s"] = float(np.median([r["total"] for r in all_rows["default"]]))
        out["median_cpu_s"] = float(np.median([r["cpu"] for r in all_rows["default"]]))
    if args.loaded_crops > 0 and "default" in configs:
        scene = scenes.get(("mug", "poisson", "fourier")) or _Object(
            objects["mug"], "poisson", "fourier", args.samples, renderer, args.seed
        )
        rng = np.random.default_rng(args.seed + 99)
        crops = [scene.crop(rng, **CONDITIONS["sharp"]["crop"]) for _ in range(args.loaded_crops)]
        est = PoseEstimator(configs["default"], device=device)
        with CpuHog(2, args.hog_nice):
            la = os.getloadavg()[0]
            rows = _evaluate(est, crops, scene, None, args.seed, "cpu")
            la = max(la, os.getloadavg()[0])
        s = _summary(rows)
        out["median_total_loaded_s"] = s["median_total_s"]
        out["loaded"] = {**s, "load_average": la, "hog_nice": args.hog_nice}
        print(f"loaded (2 spinning workers at nice {args.hog_nice} beside it, load {la:.2f}): "
              f"median {s['median_total_s']:.2f} s per crop (cpu {s['median_cpu_s']:.2f} s), "
              f"recall {s['recall']:.2f}")  # fmt: skip
    if args.inter_op and "default" in configs:
        scene = scenes.get(("mug", "poisson", "fourier")) or _Object(
            objects["mug"], "poisson", "fourier", args.samples, renderer, args.seed
        )
        rng = np.random.default_rng(args.seed + 77)
        spec = CONDITIONS["sharp"]["crop"]
        crops = [scene.crop(rng, **spec) for _ in range(args.inter_op_crops)]
        out["inter_op"] = _inter_op(configs["default"], scene, crops, device)
        out["inter_op"]["load_average"] = os.getloadavg()[0]
        print("inter-op:", out["inter_op"])
    out["not_identifiable"] = [n for n in names if not results[n]["identifiable"]]
    for cname in configs:
        out[f"recall_{cname}"] = {n: results[n][cname]["recall"] for n in names}
        ident = [results[n][cname]["recall"] for n in names if results[n]["identifiable"]]
        out[f"min_recall_identifiable_{cname}"] = min(ident) if ident else None
        sharp = [results[n][cname]["median_mspd_px"] for n in names if results[n]["sharp"]]
        out[f"max_median_mspd_sharp_px_{cname}"] = max(sharp) if sharp else None
    out["conditions"] = results
    out = json_safe(out)  # strict JSON: a condition without poses has MSPD null, not Infinity
    print(json.dumps(out, allow_nan=False))
    return out


if __name__ == "__main__":
    main()
