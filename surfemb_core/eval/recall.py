"""Matching estimates to ground truth, recall per object and per data set, average recall.

Follows the BOP toolkit's 6D localisation scoring (``pose_matching.match_poses``,
``score.calc_localization_scores``, ``scripts/eval_calc_scores.py``, BOP19):

* Per image and object, the estimates (already cut to the ``inst_count`` best by score) are
  matched greedily in order of decreasing score: each goes to the valid, still unmatched GT
  instance of the same object with the smallest error, if that error is *strictly below* the
  correctness threshold. Each estimate and each GT instance is matched at most once.
* Which GT instances are valid (the targets): per target ``(scene, image, object,
  inst_count)``, the ``inst_count`` most visible instances of that object (BOP19 with
  ``visib_gt_min = -1``; the targets file itself lists instances at least 10 % visible).
* Recall = true positives / number of valid GT instances. The per-data-set recall pools all
  targets of the data set (it is not the mean of the per-object recalls); both are reported.
* Errors are normalised before thresholding as the toolkit does: MSSD and ADD(-S) by the
  object diameter, MSPD by ``640 / image width``; the thresholds below are then pure numbers.
* AR of one error type is the mean recall over its thresholds (and over tau for VSD);
  ``AR = mean(AR_VSD, AR_MSSD, AR_MSPD)``.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from surfemb_core.errors import ShapeError
from surfemb_core.eval.metrics import BOP19_FRACTIONS

#: BOP19 correctness thresholds of MSSD, fractions of the object diameter: the toolkit's
#: ``np.arange(0.05, 0.51, 0.05)`` values (``metrics.BOP19_FRACTIONS``)
MSSD_THRESHOLDS = BOP19_FRACTIONS
#: BOP19 correctness thresholds of MSPD, pixels at a 640 px wide image (scaled by width / 640):
#: the toolkit's ``np.arange(5, 51, 5)``
MSPD_THRESHOLDS = tuple(float(x) for x in np.arange(5, 51, 5))
#: BOP19 VSD correctness thresholds (on the VSD error, in [0, 1]), the toolkit's values
VSD_THRESHOLDS = BOP19_FRACTIONS
#: LINEMOD-style ADD / ADD-S threshold, fraction of the diameter
ADD_THRESHOLDS = (0.1,)


def mssd_thresholds_mm(diameter: float) -> np.ndarray:
    """MSSD correctness thresholds in mm for an object: 0.05 .. 0.5 x diameter, (10,)."""
    return np.asarray(MSSD_THRESHOLDS) * float(diameter)


def mspd_thresholds_px(image_width: int) -> np.ndarray:
    """MSPD correctness thresholds in pixels for an image width: 5 .. 50 x width / 640, (10,)."""
    return np.asarray(MSPD_THRESHOLDS) * (float(image_width) / 640.0)


@dataclass(frozen=True)
class GtTarget:
    """One ground-truth instance of an evaluated image.

    Attributes:
        scene_id, im_id: the image.
        gt_id: index of the instance in the image's ``scene_gt`` list.
        obj_id: object id.
        visib_fract: visible fraction from ``scene_gt_info``.
        valid: whether the instance is a target (counted in the recall's denominator).
    """

    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    visib_fract: float
    valid: bool


@dataclass(frozen=True)
class EstimateErrors:
    """Errors of one pose estimate against the GT instances of its object in its image.

    Attributes:
        scene_id, im_id, obj_id: where the estimate belongs.
        est_id: index of the estimate (row order in the results, for traceability).
        score: confidence; higher is matched first.
        errors: gt_id -> (V,) normalised errors (V = number of taus for VSD, else 1).
    """

    scene_id: int
    im_id: int
    obj_id: int
    est_id: int
    score: float
    errors: Mapping[int, np.ndarray]


def valid_targets_bop19(gt_obj_ids: Sequence[int], visib_fracts: Sequence[float],
                        inst_counts: Mapping[int, int]) -> list[bool]:
    """Which GT instances of one image are targets, by the BOP19 rule.

    Args:
        gt_obj_ids: (G,) object id of each GT instance of the image.
        visib_fracts: (G,) visible fraction of each instance.
        inst_counts: obj_id -> ``inst_count`` of the image's targets.

    Returns:
        (G,) flags: for each target object, its ``inst_count`` most visible instances.
    """
    if len(gt_obj_ids) != len(visib_fracts):
        raise ShapeError("gt_obj_ids and visib_fracts must have the same length")
    order = sorted(range(len(gt_obj_ids)), key=lambda g: visib_fracts[g], reverse=True)
    left = {int(k): int(v) for k, v in inst_counts.items()}
    valid = [False] * len(gt_obj_ids)
    for g in order:
        o = int(gt_obj_ids[g])
        if left.get(o, 0) > 0:
            valid[g] = True
            left[o] -= 1
    return valid


def match_greedy(scores: np.ndarray, errors: np.ndarray, valid: np.ndarray,
                 thresholds: np.ndarray) -> np.ndarray:
    """Greedy matching of one image-object group, for many thresholds at once.

    Args:
        scores: (E,) estimate confidences.
        errors: (E, G, V) errors of each estimate against each GT instance of the object
            (np.inf or nan: not comparable), for V error variants (e.g. VSD taus).
        valid: (G,) bool, GT instances that may be matched.
        thresholds: (K,) correctness thresholds (a match needs error < threshold).

    Returns:
        (G, V, K) int: index of the estimate matched to each GT instance, -1 if none.
    """
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    err = np.asarray(errors, dtype=np.float64)
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    valid = np.asarray(valid, dtype=bool).reshape(-1)
    if err.ndim != 3 or err.shape[0] != scores.size or err.shape[1] != valid.size:
        raise ShapeError(f"errors must be (E={scores.size}, G={valid.size}, V), got {err.shape}")
    err = np.where(np.isnan(err), np.inf, err)
    n_gt, n_var = err.shape[1], err.shape[2]
    matched = np.full((n_gt, n_var, th.size), -1, dtype=np.int64)
    for e in np.argsort(-scores, kind="stable"):
        e_err = np.broadcast_to(err[e][:, :, None], matched.shape)  # (G, V, K)
        cand = valid[:, None, None] & (matched < 0) & (e_err < th[None, None, :])
        if not cand.any():
            continue
        masked = np.where(cand, e_err, np.inf)
        g_best = np.argmin(masked, axis=0)  # (V, K)
        has = np.isfinite(np.take_along_axis(masked, g_best[None], axis=0)[0])
        v_idx, k_idx = np.nonzero(has)
        matched[g_best[v_idx, k_idx], v_idx, k_idx] = e
    return matched


@dataclass(frozen=True)
class RecallCurve:
    """Recall of one error type over its thresholds (and variants).

    Attributes:
        name: "vsd", "mssd", "mspd", "add_s" ...
        thresholds: (K,) correctness thresholds, normalised units (see module docstring).
        variants: (V,) variant parameters (VSD taus); ``[nan]`` when there is one variant.
        recall: (V, K) recall over all targets of the data set.
        obj_recall: obj_id -> (V, K) recall over that object's targets.
        n_targets: number of targets (valid GT instances).
        obj_targets: obj_id -> number of targets of that object.
    """

    name: str
    thresholds: np.ndarray
    variants: np.ndarray
    recall: np.ndarray
    obj_recall: dict[int, np.ndarray] = field(default_factory=dict)
    n_targets: int = 0
    obj_targets: dict[int, int] = field(default_factory=dict)

    @property
    def average_recall(self) -> float:
        """Mean of the recall over all thresholds and variants (BOP's AR of this error)."""
        return float(np.mean(self.recall)) if self.recall.size else 0.0

    def obj_average_recall(self) -> dict[int, float]:
        """obj_id -> mean recall over thresholds and variants."""
        return {o: float(np.mean(r)) for o, r in sorted(self.obj_recall.items())}

    def curve(self) -> np.ndarray:
        """(K,) recall vs threshold, averaged over variants (what the plots show)."""
        return self.recall.mean(axis=0)

    def to_dict(self) -> dict:
        return {
            "name": self.name,
            "thresholds": [float(x) for x in self.thresholds],
            "variants": [None if np.isnan(v) else float(v) for v in self.variants],
            "average_recall": self.average_recall,
            "recall": self.recall.tolist(),
            "n_targets": int(self.n_targets),
            "objects": {
                str(o): {"average_recall": float(np.mean(r)), "recall": r.tolist(),
                         "n_targets": int(self.obj_targets.get(o, 0))}
                for o, r in sorted(self.obj_recall.items())
            },
        }


def compute_recall(name: str, gts: Iterable[GtTarget], estimates: Iterable[EstimateErrors],
                   thresholds: Sequence[float], variants: Sequence[float] | None = None
                   ) -> RecallCurve:
    """Match estimates to GT per image and object and compute recall curves.

    Args:
        name: the error type's name (for reports).
        gts: every GT instance of the evaluated images (valid or not; invalid ones can still
            not be matched, as in the toolkit).
        estimates: errors of the (top ``inst_count``) estimates per image and object.
        thresholds: (K,) correctness thresholds in the errors' normalised units.
        variants: (V,) parameters of the error variants (VSD taus), None for one variant.

    Returns:
        A :class:`RecallCurve`.
    """
    th = np.asarray(thresholds, dtype=np.float64).reshape(-1)
    var = np.asarray([np.nan] if variants is None else variants, dtype=np.float64).reshape(-1)
    n_var = var.size
    groups_gt: dict[tuple[int, int, int], list[GtTarget]] = defaultdict(list)
    for g in gts:
        groups_gt[(g.scene_id, g.im_id, g.obj_id)].append(g)
    groups_est: dict[tuple[int, int, int], list[EstimateErrors]] = defaultdict(list)
    for e in estimates:
        groups_est[(e.scene_id, e.im_id, e.obj_id)].append(e)

    obj_tp: dict[int, np.ndarray] = {}
    obj_tar: dict[int, int] = {}
    for key, g_list in groups_gt.items():
        obj_id = key[2]
        valid = np.array([g.valid for g in g_list], dtype=bool)
        obj_tar[obj_id] = obj_tar.get(obj_id, 0) + int(valid.sum())
        obj_tp.setdefault(obj_id, np.zeros((n_var, th.size)))
        e_list = groups_est.get(key, [])
        if not e_list or not valid.any():
            continue
        err = np.full((len(e_list), len(g_list), n_var), np.inf)
        for i, e in enumerate(e_list):
            for j, g in enumerate(g_list):
                v = e.errors.get(g.gt_id)
                if v is not None:
                    v = np.asarray(v, dtype=np.float64).reshape(-1)
                    if v.size != n_var:
                        raise ShapeError(f"{name}: estimate {e.est_id} has {v.size} error "
                                         f"values for gt {g.gt_id}, expected {n_var}")
                    err[i, j] = v
        scores = np.array([e.score for e in e_list])
        matched = match_greedy(scores, err, valid, th)
        obj_tp[obj_id] += (matched[valid] >= 0).sum(axis=0)

    obj_ids = sorted(o for o, n in obj_tar.items() if n > 0)
    total_tar = sum(obj_tar[o] for o in obj_ids)
    total_tp = sum((obj_tp[o] for o in obj_ids), np.zeros((n_var, th.size)))
    recall = total_tp / total_tar if total_tar > 0 else np.zeros((n_var, th.size))
    return RecallCurve(
        name=name, thresholds=th, variants=var, recall=recall,
        obj_recall={o: obj_tp[o] / obj_tar[o] for o in obj_ids},
        n_targets=int(total_tar), obj_targets={o: int(obj_tar[o]) for o in obj_ids},
    )


def average_recall(curves: Mapping[str, RecallCurve]) -> float:
    """BOP19 AR: mean of the ARs of "vsd", "mssd" and "mspd" (those present)."""
    names = [n for n in ("vsd", "mssd", "mspd") if n in curves]
    if not names:
        return 0.0
    return float(np.mean([curves[n].average_recall for n in names]))
