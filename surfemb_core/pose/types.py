"""Typed inputs and outputs of the pose estimator (see docs/DESIGN.md, "Pose estimator")."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from surfemb_core.errors import ShapeError
from surfemb_core.geometry.pose import Pose, check_K

ArrayLike = np.ndarray | torch.Tensor


def _as_tensor(x: ArrayLike, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    try:
        return torch.from_numpy(np.ascontiguousarray(x))
    except TypeError as err:
        raise ShapeError(f"{name} must be a numpy array or torch tensor, got {type(x)}") from err


@dataclass(frozen=True)
class ObjectSurface:
    """The surface samples of one object and their keys; compute once per object.

    Attributes:
        points: (M, 3) float, object frame, millimetres.
        normals: (M, 3) float, unit outward normals, object frame.
        keys: (M, E) float, key embeddings of the points.
        diameter: object diameter, millimetres (> 0).

    numpy arrays or torch tensors are accepted; they are stored as given.
    """

    points: ArrayLike
    normals: ArrayLike
    keys: ArrayLike
    diameter: float

    def __post_init__(self) -> None:
        p = _as_tensor(self.points, "points")
        n = _as_tensor(self.normals, "normals")
        k = _as_tensor(self.keys, "keys")
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 4:
            raise ShapeError(f"ObjectSurface.points must be (M>=4, 3), got {tuple(p.shape)}")
        if tuple(n.shape) != tuple(p.shape):
            raise ShapeError(
                f"ObjectSurface.normals must match points {tuple(p.shape)}, got {tuple(n.shape)}"
            )
        if k.ndim != 2 or k.shape[0] != p.shape[0]:
            raise ShapeError(
                f"ObjectSurface.keys must be (M={p.shape[0]}, E), got {tuple(k.shape)}"
            )
        for name, t in (("points", p), ("normals", n), ("keys", k)):
            if not bool(torch.isfinite(t).all()):
                raise ShapeError(f"ObjectSurface.{name} has non-finite values")
        d = float(self.diameter)
        if not np.isfinite(d) or d <= 0:
            raise ShapeError(f"ObjectSurface.diameter must be a positive number, got {d}")
        object.__setattr__(self, "diameter", d)

    @property
    def n_points(self) -> int:
        return int(self.points.shape[0])

    @property
    def emb_dim(self) -> int:
        return int(self.keys.shape[1])


@dataclass(frozen=True)
class CropObservation:
    """The network's output for one crop, and its camera.

    Attributes:
        mask_logits: (H, W) float, mask logit per crop pixel.
        queries: (H, W, E) float, query embedding per crop pixel.
        K_crop: (3, 3) float64 crop intrinsics (OpenCV, pixel centres at integers).
        depth: optional (H, W) float depth crop, millimetres, 0 where invalid.
        valid: optional (H, W) bool, False where the crop lies outside the camera image
            (truncation at the image border): those pixels count neither as object nor as
            background in the mask score, are never sampled, and surface points projecting
            there are left out of refinement. None: every pixel is valid.

    Non-finite mask logits or queries are not an error here: the estimator returns a
    ``PoseEstimate`` with ``failure`` set. A bad ``K_crop`` raises ``IntrinsicsError``.
    """

    mask_logits: ArrayLike
    queries: ArrayLike
    K_crop: np.ndarray
    depth: ArrayLike | None = None
    valid: ArrayLike | None = None

    def __post_init__(self) -> None:
        m = _as_tensor(self.mask_logits, "mask_logits")
        q = _as_tensor(self.queries, "queries")
        if m.ndim != 2:
            raise ShapeError(f"CropObservation.mask_logits must be (H, W), got {tuple(m.shape)}")
        if q.ndim != 3 or tuple(q.shape[:2]) != tuple(m.shape):
            raise ShapeError(
                f"CropObservation.queries must be (H, W, E) with (H, W) = {tuple(m.shape)}, "
                f"got {tuple(q.shape)}"
            )
        if self.depth is not None:
            d = _as_tensor(self.depth, "depth")
            if tuple(d.shape) != tuple(m.shape):
                raise ShapeError(
                    f"CropObservation.depth must be (H, W) = {tuple(m.shape)}, "
                    f"got {tuple(d.shape)}"
                )
        if self.valid is not None:
            v = _as_tensor(self.valid, "valid")
            if tuple(v.shape) != tuple(m.shape):
                raise ShapeError(
                    f"CropObservation.valid must be (H, W) = {tuple(m.shape)}, "
                    f"got {tuple(v.shape)}"
                )
        object.__setattr__(self, "K_crop", check_K(self.K_crop, "K_crop"))

    @property
    def height(self) -> int:
        return int(self.mask_logits.shape[0])

    @property
    def width(self) -> int:
        return int(self.mask_logits.shape[1])


@dataclass(frozen=True)
class PoseHypotheses:
    """Scored pose hypotheses, best first.

    Attributes:
        R_cam_obj: (N, 3, 3) float64 rotations.
        t_cam_obj: (N, 3) float64 translations, millimetres.
        score: (N,) float64 total score ``s_M / log 2 + s_C / log |S|``; NaN for hypotheses
            skipped because they provably cannot beat the best (``EstimatorConfig.score_all``
            False), which are listed after the scored ones; -inf for those covering no pixel.
        mask_score: (N,) float64 ``s_M`` (mean mask log-likelihood, nats).
        corr_score: (N,) float64 ``s_C`` (mean correspondence log-likelihood, nats; NaN when
            skipped).
        n_sampled: correspondence sets drawn.
        n_pruned: dict rule -> hypotheses removed by it (``span``, ``p3p``, ``depth``,
            ``facing``), in that order of application.
        n_survived: hypotheses left after pruning (before the ``max_scored`` cut).
        n_prior: how many of the hypotheses are prior poses (warm start; not pruned).
    """

    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray
    score: np.ndarray
    mask_score: np.ndarray
    corr_score: np.ndarray
    n_sampled: int = 0
    n_pruned: dict[str, int] = field(default_factory=dict)
    n_survived: int = 0
    n_prior: int = 0

    def __len__(self) -> int:
        return int(self.score.shape[0])

    def pose(self, i: int = 0) -> Pose:
        """Hypothesis ``i`` (0 = best) as a ``Pose``."""
        return Pose(self.R_cam_obj[i], self.t_cam_obj[i])

    @classmethod
    def empty(cls, n_sampled: int = 0, n_pruned: dict[str, int] | None = None) -> PoseHypotheses:
        return cls(
            np.zeros((0, 3, 3)),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros(0),
            np.zeros(0),
            n_sampled=n_sampled,
            n_pruned=dict(n_pruned or {}),
            n_survived=0,
        )


@dataclass(frozen=True)
class PoseEstimate:
    """The estimator's answer for one crop.

    Attributes:
        pose: the final pose (refined and depth-adjusted where enabled), or None when no pose
            could be estimated (then ``failure`` says why).
        score: total score of the best hypothesis (before refinement); -inf without a pose.
        hypotheses: all scored hypotheses, best first.
        refined: whether refinement ran and its result was kept.
        failure: None on success, else a human-readable reason.
        timings: seconds per stage (``prepare``, ``normalisers``, ``sampling``, ``p3p``,
            ``scoring``, ``refine``, ``depth``, ``total``).
        initial_pose: the best hypothesis before refinement (None without a pose).
        depth_adjusted: whether the depth adjustment moved the pose.
        refine_log_likelihood: (before, after) refinement objective, mean nats per point.
        cpu_timings: process CPU seconds per stage (all threads; less disturbed by a loaded
            machine than ``timings``).
        refined_from: index into ``hypotheses`` of the hypothesis the final pose was refined
            from (0 unless another of the top distinct hypotheses won after refinement).
        candidates: the refined candidates (one per distinct top hypothesis), each as
            ``(hypothesis index, refined Pose, selection value)``, in hypothesis order.
    """

    pose: Pose | None
    score: float
    hypotheses: PoseHypotheses
    refined: bool
    failure: str | None
    timings: dict[str, float]
    initial_pose: Pose | None = None
    depth_adjusted: bool = False
    refine_log_likelihood: tuple[float, float] | None = None
    cpu_timings: dict[str, float] = field(default_factory=dict)
    refined_from: int = 0
    candidates: tuple[tuple[int, Pose, float], ...] = ()

    @property
    def ok(self) -> bool:
        return self.pose is not None
