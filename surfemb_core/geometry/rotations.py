"""Rotations: axis-angle <-> matrix, random rotations, and angles between rotations.

Every function takes either numpy arrays or torch tensors and returns the same kind (torch is
imported only when a tensor is passed). Torch versions are batched over leading dimensions,
differentiable, and stable near the identity (Taylor expansions below 1e-4 rad) and near pi
(matrix -> quaternion by Shepperd's method).

Example:
    >>> import numpy as np
    >>> R = axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    >>> np.round(R @ [1.0, 0.0, 0.0], 6).tolist()
    [0.0, 1.0, 0.0]
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from surfemb_core.errors import ShapeError

__all__ = [
    "axis_angle_to_matrix",
    "matrix_to_axis_angle",
    "matrix_to_quaternion",
    "quaternion_to_matrix",
    "random_rotations",
    "rotation_about_axis",
    "rotation_angle",
]

_SMALL = 1e-4  # rad: below, use Taylor expansions


def _is_torch(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _check_last(x: Any, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[len(x.shape) - len(shape) :]) != shape:
        raise ShapeError(
            f"{name} must have shape (..., {', '.join(map(str, shape))}), got {tuple(x.shape)}"
        )


def _skew(r, xp):
    z = xp.zeros_like(r[..., 0])
    x, y, w = r[..., 0], r[..., 1], r[..., 2]
    rows = [xp.stack([z, -w, y], -1), xp.stack([w, z, -x], -1), xp.stack([-y, x, z], -1)]
    return xp.stack(rows, -2)


def axis_angle_to_matrix(rotvec):
    """Rodrigues' formula: rotation vectors (..., 3) -> rotation matrices (..., 3, 3).

    Args:
        rotvec: (..., 3) axis times angle, radians; numpy array or torch tensor (float).

    Returns:
        (..., 3, 3) rotation matrices, same kind and dtype.

    Raises:
        ShapeError: the last dimension is not 3.
    """
    if _is_torch(rotvec):
        import torch as xp

        r = rotvec
        eye = _torch_eye(r)
    else:
        xp = np
        r = np.asarray(rotvec, dtype=np.float64)
        eye = np.eye(3)
    _check_last(r, (3,), "rotvec")
    t2 = (r * r).sum(-1)
    small = t2 < _SMALL**2
    t2_safe = xp.where(small, xp.ones_like(t2), t2)
    t = xp.sqrt(t2_safe)
    A = xp.where(small, 1 - t2 / 6, xp.sin(t) / t)
    B = xp.where(small, 0.5 - t2 / 24, (1 - xp.cos(t)) / t2_safe)
    Kx = _skew(r, xp)
    return eye + A[..., None, None] * Kx + B[..., None, None] * (Kx @ Kx)


def rotation_about_axis(axis, angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about ``axis`` (any non-zero length): Rodrigues' formula.

    Args:
        axis: (3,) direction, normalised here.
        angle: radians (right-handed about ``axis``).

    Returns:
        (3, 3) float64 rotation matrix.

    Raises:
        ShapeError: the axis is not 3 finite numbers of non-zero length.

    Example:
        >>> np.round(rotation_about_axis([0.0, 0.0, 2.0], np.pi / 2) @ [1.0, 0.0, 0.0], 6).tolist()
        [0.0, 1.0, 0.0]
    """
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,):
        raise ShapeError(f"axis must have shape (3,), got {a.shape}")
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n < 1e-12:
        raise ShapeError(f"axis must be a non-zero finite vector, got {a.tolist()}")
    return axis_angle_to_matrix(a * (float(angle) / n))


def _torch_eye(like):
    """(3, 3) identity with the dtype and device of a tensor."""
    import torch

    return torch.eye(3, dtype=like.dtype, device=like.device)


def matrix_to_quaternion(R):
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) as (w, x, y, z), w >= 0.

    Shepperd's method: the largest of the four candidate denominators is used, so the result is
    accurate for every angle including pi.

    Raises:
        ShapeError: the last dimensions are not (3, 3).
    """
    if _is_torch(R):
        import torch as xp

        clamp = lambda v: xp.clamp(v, min=1e-12)  # noqa: E731
        argmax = lambda v: xp.argmax(v, dim=-1)  # noqa: E731
    else:
        xp = np
        R = np.asarray(R, dtype=np.float64)
        clamp = lambda v: np.maximum(v, 1e-12)  # noqa: E731
        argmax = lambda v: np.argmax(v, axis=-1)  # noqa: E731
    _check_last(R, (3, 3), "R")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    d = xp.stack([tr, m00, m11, m22], -1)
    # four candidates, each normalised by its own dominant component
    s0 = xp.sqrt(clamp(1 + tr)) * 2  # 4 w
    q0 = xp.stack(
        [
            s0 / 4,
            (R[..., 2, 1] - R[..., 1, 2]) / s0,
            (R[..., 0, 2] - R[..., 2, 0]) / s0,
            (R[..., 1, 0] - R[..., 0, 1]) / s0,
        ],
        -1,
    )
    s1 = xp.sqrt(clamp(1 + m00 - m11 - m22)) * 2  # 4 x
    q1 = xp.stack(
        [
            (R[..., 2, 1] - R[..., 1, 2]) / s1,
            s1 / 4,
            (R[..., 0, 1] + R[..., 1, 0]) / s1,
            (R[..., 0, 2] + R[..., 2, 0]) / s1,
        ],
        -1,
    )
    s2 = xp.sqrt(clamp(1 - m00 + m11 - m22)) * 2  # 4 y
    q2 = xp.stack(
        [
            (R[..., 0, 2] - R[..., 2, 0]) / s2,
            (R[..., 0, 1] + R[..., 1, 0]) / s2,
            s2 / 4,
            (R[..., 1, 2] + R[..., 2, 1]) / s2,
        ],
        -1,
    )
    s3 = xp.sqrt(clamp(1 - m00 - m11 + m22)) * 2  # 4 z
    q3 = xp.stack(
        [
            (R[..., 1, 0] - R[..., 0, 1]) / s3,
            (R[..., 0, 2] + R[..., 2, 0]) / s3,
            (R[..., 1, 2] + R[..., 2, 1]) / s3,
            s3 / 4,
        ],
        -1,
    )
    k = argmax(d)[..., None]
    q = xp.where(k == 0, q0, xp.where(k == 1, q1, xp.where(k == 2, q2, q3)))
    q = q * xp.where(q[..., :1] < 0, -xp.ones_like(q[..., :1]), xp.ones_like(q[..., :1]))
    n = xp.sqrt((q * q).sum(-1))[..., None]
    return q / n


def quaternion_to_matrix(q):
    """Quaternions (..., 4) as (w, x, y, z), not necessarily unit -> matrices (..., 3, 3).

    Raises:
        ShapeError: the last dimension is not 4.
    """
    if _is_torch(q):
        import torch as xp
    else:
        xp = np
        q = np.asarray(q, dtype=np.float64)
    _check_last(q, (4,), "q")
    q = q / xp.sqrt((q * q).sum(-1))[..., None]
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    rows = [
        xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ]
    return xp.stack(rows, -2)


def matrix_to_axis_angle(R):
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3), angle in [0, pi] radians.

    Raises:
        ShapeError: the last dimensions are not (3, 3).
    """
    q = matrix_to_quaternion(R)
    xp = _xp(q)
    w, v = q[..., 0], q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < (_SMALL / 2) ** 2
    n = xp.sqrt(xp.where(small, xp.ones_like(n2), n2))
    # small angles: atan2(n, w) ~ n / w - (n / w)^3 / 3, so factor ~ 2 / w (1 - n^2 / (3 w^2))
    factor = xp.where(small, 2 / w * (1 - n2 / (3 * w * w)), 2 * xp.arctan2(n, w) / n)
    return v * factor[..., None]


def _xp(x):
    if _is_torch(x):
        import torch

        return torch
    return np


def rotation_angle(R_a, R_b=None):
    """Angle (radians, in [0, pi]) of ``R_a^T R_b`` (or of ``R_a`` alone), batched.

    Uses ``atan2(|axis part|, cos part)``, accurate for small and large angles.

    Args:
        R_a: (..., 3, 3) rotations.
        R_b: (..., 3, 3) rotations (broadcast against R_a), or None for the angle of R_a.

    Returns:
        (...) angles, radians.
    """
    xp = _xp(R_a)
    if xp is np:
        R_a = np.asarray(R_a, dtype=np.float64)
    _check_last(R_a, (3, 3), "R_a")
    if R_b is not None:
        if xp is np:
            R_b = np.asarray(R_b, dtype=np.float64)
        _check_last(R_b, (3, 3), "R_b")
        R = xp.swapaxes(R_a, -1, -2) @ R_b if xp is np else R_a.transpose(-1, -2) @ R_b
    else:
        R = R_a
    c = (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1) / 2
    s_vec = xp.stack(
        [R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1
    )
    s2 = (s_vec * s_vec).sum(-1)
    tiny = s2 < 1e-30
    s = xp.where(tiny, xp.zeros_like(s2), xp.sqrt(xp.where(tiny, xp.ones_like(s2), s2))) / 2
    return xp.arctan2(s, c)


def random_rotations(n: int, generator, dtype=None, device=None):
    """``n`` rotations drawn uniformly on SO(3) (normalised Gaussian quaternions).

    Args:
        n: number of rotations.
        generator: ``numpy.random.Generator`` (returns numpy float64) or ``torch.Generator``
            (returns a tensor of ``dtype``, default float32, on the generator's device unless
            ``device`` is given).

    Returns:
        (n, 3, 3) rotation matrices.

    Raises:
        ShapeError: n < 0. TypeError: generator of another kind.
    """
    if int(n) < 0:
        raise ShapeError(f"n must be >= 0, got {n}")
    if isinstance(generator, np.random.Generator):
        q = generator.standard_normal((int(n), 4))
        return quaternion_to_matrix(q)
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(generator, torch.Generator):
        dev = device if device is not None else generator.device
        q = torch.randn(int(n), 4, generator=generator, dtype=dtype or torch.float32, device=dev)
        return quaternion_to_matrix(q)
    raise TypeError(
        f"generator must be a numpy.random.Generator or torch.Generator, got {type(generator)}"
    )
