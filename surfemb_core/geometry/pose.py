"""Rigid poses and pinhole cameras: the one naming scheme used everywhere in the core.

A pose maps object coordinates to camera coordinates, ``x_cam = R_cam_obj @ x_obj + t_cam_obj``,
with translations in millimetres. BOP's ``cam_R_m2c`` / ``cam_t_m2c`` are mapped to this in
``surfemb_core.bop`` only. Cameras follow OpenCV: pixel centres at integer coordinates,
``u = fx * x / z + cx``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfemb_core.errors import IntrinsicsError, ShapeError


def check_K(K: np.ndarray, name: str = "K") -> np.ndarray:
    """Validate a pinhole camera matrix and return it as float64.

    Args:
        K: (3, 3) intrinsics, pixels.
        name: how the caller calls it, for the error message.

    Raises:
        IntrinsicsError: wrong shape, non-finite, or not invertible.
    """
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise IntrinsicsError(f"{name} must have shape (3, 3), got {K.shape}")
    if not np.all(np.isfinite(K)):
        raise IntrinsicsError(f"{name} has non-finite entries: {K.tolist()}")
    with np.errstate(over="ignore", invalid="ignore"):
        det = float(np.linalg.det(K))
    if not np.isfinite(det):
        raise IntrinsicsError(f"{name} has entries too large for a pinhole matrix: {K.tolist()}")
    if abs(det) < 1e-12 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise IntrinsicsError(f"{name} is not an invertible pinhole matrix: {K.tolist()}")
    return K


@dataclass(frozen=True)
class Pose:
    """Object-to-camera rigid transform.

    Attributes:
        R_cam_obj: (3, 3) float64 rotation.
        t_cam_obj: (3,) float64 translation, millimetres.
    """

    R_cam_obj: np.ndarray
    t_cam_obj: np.ndarray

    def __post_init__(self) -> None:
        R = np.asarray(self.R_cam_obj, dtype=np.float64)
        t = np.asarray(self.t_cam_obj, dtype=np.float64).reshape(-1)
        if R.shape != (3, 3):
            raise ShapeError(f"R_cam_obj must have shape (3, 3), got {R.shape}")
        if t.shape != (3,):
            raise ShapeError(f"t_cam_obj must have 3 entries, got shape {t.shape}")
        object.__setattr__(self, "R_cam_obj", R)
        object.__setattr__(self, "t_cam_obj", t)

    @classmethod
    def identity(cls) -> Pose:
        return cls(np.eye(3), np.zeros(3))

    @classmethod
    def from_matrix(cls, T_cam_obj: np.ndarray) -> Pose:
        """From a (4, 4) homogeneous matrix with translation in mm."""
        T = np.asarray(T_cam_obj, dtype=np.float64)
        if T.shape != (4, 4):
            raise ShapeError(f"T_cam_obj must have shape (4, 4), got {T.shape}")
        return cls(T[:3, :3], T[:3, 3])

    def as_matrix(self) -> np.ndarray:
        """(4, 4) float64 homogeneous matrix, translation in mm."""
        T = np.eye(4)
        T[:3, :3] = self.R_cam_obj
        T[:3, 3] = self.t_cam_obj
        return T

    def transform(self, pts_obj: np.ndarray) -> np.ndarray:
        """Object points (N, 3) mm -> camera points (N, 3) mm."""
        return np.asarray(pts_obj) @ self.R_cam_obj.T + self.t_cam_obj

    def inverse(self) -> Pose:
        return Pose(self.R_cam_obj.T, -self.R_cam_obj.T @ self.t_cam_obj)


def project(pts_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Project camera-frame points (N, 3) mm to pixels (N, 2), OpenCV convention."""
    p = np.asarray(pts_cam, dtype=np.float64) @ np.asarray(K, dtype=np.float64).T
    return p[:, :2] / p[:, 2:3]


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics and image size.

    Attributes:
        K: (3, 3) float64 intrinsics, pixels (pixel centres at integer coordinates).
        width: image width, pixels.
        height: image height, pixels.
    """

    K: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "K", check_K(self.K))
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise IntrinsicsError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    def project(self, pts_cam: np.ndarray) -> np.ndarray:
        """Camera points (N, 3) mm -> pixels (N, 2)."""
        return project(pts_cam, self.K)
