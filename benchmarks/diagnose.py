"""Why the estimator misses on a benchmark condition: search failure or objective failure.

Run: ``python -m benchmarks.diagnose --condition soft [--crops 30] [--seed 2]
[--set FIELD=VALUE] [--from-truth]``.

The crops are those of ``benchmarks.estimator`` for the same condition and seed. Each crop is
estimated with the configuration; then the ground-truth pose and the estimate are both refined
with the estimator's refinement objective (the same points, iterations and robust weight,
``refine_pose``) and compared:

- ``ok``: the estimate is within MSSD 0.1 d.
- ``search``: it is not, but either refining the estimate once more (the visible surface
  re-selected there) brings it within 0.1 d, or the refined truth stays within 0.1 d and
  reaches a higher mean log-likelihood than the refined estimate: the objective prefers a
  pose near the truth, the search stopped short of it.
- ``objective``: neither: the refined truth leaves the 0.1 d ball or ends with a lower
  likelihood than the refined estimate, which stays out: this objective does not single out
  the truth on this crop, so no search can fix it.

With ``--from-truth`` it measures the objective's own bias instead: every crop's ground truth
refined with the estimator's objective, the depth error of the result (``dz / d``, positive =
too far) and its MSSD; the JSON then gives their mean and median over the crops.

Per failing crop it also prints the depth error (``dz / d``, positive = too far), the rotation
of the symmetry axis for symmetric objects, and the ranks of the hypotheses within 0.2 d.
The last printed line is JSON: the counts per class and the recall.
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from benchmarks.estimator import CONDITIONS, SYMMETRY_STEP_DEG, _Object, _objects
from surfemb_core.eval.metrics import mssd
from surfemb_core.geometry.pose import Pose
from surfemb_core.pose import EstimatorConfig, PoseEstimator
from surfemb_core.pose.refine import refine_pose


def _refine(cfg: EstimatorConfig, crop, surface, pose: Pose):
    """``pose`` refined with the estimator's objective and settings: (Pose, mean ll)."""
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
    obs = crop.obs
    valid = None if obs.valid is None else torch.as_tensor(np.asarray(obs.valid))
    out = refine_pose(
        pose.R_cam_obj.copy(), pose.t_cam_obj.copy(), as_t(obs.queries), as_t(surface.points),
        as_t(surface.normals), as_t(surface.keys), obs.K_crop, surface.diameter,
        cfg.refine_max_iter, cfg.refine_norm_keys, cfg.refine_norm_stride, cfg.refine_max_points,
        cfg.refine_gtol, cfg.chunk_pixels, cfg.chunk_keys, valid=valid,
        outlier=cfg.refine_outlier, min_cos=cfg.refine_min_cos,
        mask_logits=as_t(obs.mask_logits), silhouette=cfg.refine_silhouette,
        half_pixel_outline=cfg.refine_half_pixel_outline, outline=cfg.refine_outline,
    )  # fmt: skip
    if out is None:
        return pose, -np.inf
    return Pose(out[0], out[1]), float(out[3])


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--condition", required=True, choices=sorted(CONDITIONS))
    p.add_argument("--crops", type=int, default=30)
    p.add_argument("--samples", type=int, default=75_000)
    p.add_argument("--seed", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a field of the default configuration (repeatable)")
    p.add_argument("--from-truth", action="store_true",
                   help="refine every crop's ground truth and report the objective's bias")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    overrides = {}
    for kv in args.set:
        k, v = kv.split("=", 1)
        overrides[k] = json.loads(v) if v[:1] in "-0123456789tf[" else v
    cfg = EstimatorConfig(**overrides)

    from surfemb_core.render.renderer import Renderer

    spec = CONDITIONS[args.condition]
    scene = _Object(_objects()[spec["obj"]], spec.get("samples", "poisson"),
                    spec.get("keys", "fourier"), args.samples, Renderer(), args.seed)  # fmt: skip
    syms = scene.obj.symmetries.transforms(SYMMETRY_STEP_DEG) if spec.get("symmetric") else None
    rng = np.random.default_rng(args.seed + 1000 * list(CONDITIONS).index(args.condition))
    crops = [scene.crop(rng, **spec["crop"]) for _ in range(args.crops)]
    est = PoseEstimator(cfg)
    d = scene.obj.diameter
    err = lambda pose, gt: mssd(pose, gt, scene.verts, syms) / d  # noqa: E731
    if args.from_truth:
        return _from_truth(args, cfg, crops, scene, err, overrides)
    counts = {"ok": 0, "search": 0, "objective": 0, "no_pose": 0}
    for i, c in enumerate(crops):
        r = est.estimate(c.obs, scene.surface, torch.Generator().manual_seed(args.seed + i))
        if r.pose is None:
            counts["no_pose"] += 1
            print(f"{i:3d} no pose: {r.failure}")
            continue
        e = err(r.pose, c.pose)
        if e < 0.1:
            counts["ok"] += 1
            continue
        truth_ref, ll_t = _refine(cfg, c, scene.surface, c.pose)
        est_ref, ll_e = _refine(cfg, c, scene.surface, r.pose)
        e_t, e_e = err(truth_ref, c.pose), err(est_ref, c.pose)
        kind = "search" if (e_t < 0.1 and ll_t > ll_e) or e_e < 0.1 else "objective"
        counts[kind] += 1
        H = r.hypotheses
        n = min(len(H.score), 200)
        good = [j for j in range(n) if err(H.pose(j), c.pose) < 0.2][:8]
        dz = (r.pose.t_cam_obj[2] - c.pose.t_cam_obj[2]) / d
        line = (f"{i:3d} {kind:9s} MSSD {e:.3f} d, dz {dz:+.3f} d | refined truth: MSSD "
                f"{e_t:.3f} d, ll {ll_t:.4f} against the estimate's {ll_e:.4f} nats/point "
                f"(refined once more: MSSD {e_e:.3f} d) | "
                f"hypotheses within 0.2 d at ranks {good}")  # fmt: skip
        if syms is not None:
            za = np.clip(c.pose.R_cam_obj[:, 2] @ r.pose.R_cam_obj[:, 2], -1.0, 1.0)
            line += f" | axis tilt {np.degrees(np.arccos(za)):.1f} deg"
        print(line, flush=True)
    out = {
        "condition": args.condition, "crops": args.crops, "seed": args.seed,
        "overrides": overrides, **counts, "recall": counts["ok"] / max(args.crops, 1),
    }  # fmt: skip
    print(json.dumps(out))
    return out


def _from_truth(args, cfg, crops, scene, err, overrides) -> dict:
    """Refine each crop's ground truth; print and return the depth bias and MSSD."""
    d = scene.obj.diameter
    dz, e = [], []
    for i, c in enumerate(crops):
        ref, ll = _refine(cfg, c, scene.surface, c.pose)
        dz.append((ref.t_cam_obj[2] - c.pose.t_cam_obj[2]) / d)
        e.append(err(ref, c.pose))
        print(f"{i:3d} truth refined: dz {dz[-1]:+.4f} d, MSSD {e[-1]:.4f} d, ll {ll:.4f}")
    out = {
        "condition": args.condition, "crops": args.crops, "seed": args.seed,
        "overrides": overrides, "from_truth": True,
        "mean_dz_d": float(np.mean(dz)), "median_dz_d": float(np.median(dz)),
        "median_mssd_d": float(np.median(e)), "max_mssd_d": float(np.max(e)),
        "beyond_0.1_d": int(np.sum(np.asarray(e) >= 0.1)),
    }  # fmt: skip
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
