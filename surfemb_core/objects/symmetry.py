"""Object symmetries in the BOP ``models_info.json`` convention, discretised as the toolkit does.

A symmetry ``S`` (4, 4) maps the object onto itself, ``x' = S[:3, :3] @ x + S[:3, 3]`` (mm),
so the poses ``T_cam_obj`` and ``T_cam_obj @ S`` render the same image. BOP stores discrete
symmetries as row-major 4x4 lists (translation in mm) and continuous ones as an axis and an
offset (a point on the axis, mm).

:func:`bop_symmetry_transforms` is the project's one discretisation, the BOP toolkit's
``misc.get_symmetry_transformations(model_info, max_sym_disc_step)`` (the evaluation uses it
with ``max_sym_disc_step = 0.01``):

* the discrete set is the identity followed by the listed discrete symmetries;
* each continuous symmetry gives ``n = ceil(pi / max_sym_disc_step)`` rotations by
  ``i * 2 pi / n`` for ``i = 0 .. n - 1`` (so ``i = 0``, the identity, is included; 315
  rotations about 1.14 degrees apart for 0.01) about the axis line through ``offset``:
  ``R = rot(axis, angle)``, ``t = offset - R @ offset``; several continuous symmetries are
  concatenated (each contributes its own ``i = 0``);
* the result composes every continuous rotation with every discrete symmetry,
  ``T = T_cont @ T_disc``, discrete-major (``T[d * C + c]``); without continuous symmetries it
  is the discrete set. The first transform is always the identity.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np

from surfemb_core.errors import ConfigError, MalformedFileError, ShapeError
from surfemb_core.geometry.rotations import rotation_about_axis

#: The BOP19 evaluation's ``max_sym_disc_step``: the largest fraction of the diameter that the
#: vertex furthest from a continuous symmetry's axis may travel between two discretised rotations.
BOP_MAX_SYM_DISC_STEP = 0.01


class ContinuousSymmetry(NamedTuple):
    """Rotational symmetry about a line (a named tuple: ``axis, offset = sym`` works too).

    Attributes:
        axis: (3,) float64 unit direction of the axis, object frame.
        offset: (3,) float64 a point on the axis, mm.
    """

    axis: np.ndarray
    offset: np.ndarray

    def rotation(self, angle: float) -> np.ndarray:
        """(4, 4) float64 transform: rotation by ``angle`` radians about the axis line."""
        R = rotation_about_axis(self.axis, angle)
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = self.offset - R @ self.offset
        return T


@dataclass(frozen=True, eq=False)
class Symmetries:
    """The symmetries of one object.

    Attributes:
        discrete: (S, 4, 4) float64 discrete symmetry transforms (translation mm), identity
            not included (as in BOP).
        continuous: continuous rotational symmetries, each an ``(axis (3,), offset (3,) mm)``
            named tuple.
    """

    discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    continuous: tuple[ContinuousSymmetry, ...] = ()

    @property
    def is_symmetric(self) -> bool:
        return len(self.discrete) > 0 or len(self.continuous) > 0

    def transforms(self, continuous_step_deg: float | None = None,
                   max_sym_disc_step: float | None = None) -> np.ndarray:
        """All symmetry transforms, discretised by :func:`bop_symmetry_transforms`.

        Give at most one of the two steps; with neither, the BOP19 evaluation's
        ``max_sym_disc_step = 0.01`` (315 rotations per continuous symmetry).

        Args:
            continuous_step_deg: largest angle between two rotations of a continuous symmetry,
                degrees, > 0: ``n = ceil(360 / continuous_step_deg)`` rotations (the toolkit's
                rule with ``max_sym_disc_step = pi / n``).
            max_sym_disc_step: the toolkit's parameter, in (0, 1].

        Returns:
            (N, 4, 4) float64 transforms in mm, ``N >= 1``, the first one the identity.

        Raises:
            ConfigError: a step out of range, or both given.
        """
        if continuous_step_deg is not None and max_sym_disc_step is not None:
            raise ConfigError("give continuous_step_deg or max_sym_disc_step, not both")
        if continuous_step_deg is not None:
            if not continuous_step_deg > 0:
                raise ConfigError(f"continuous_step_deg must be > 0, got {continuous_step_deg}")
            n_steps = int(math.ceil(360.0 / continuous_step_deg - 1e-9))
        else:
            n_steps = _toolkit_steps(BOP_MAX_SYM_DISC_STEP if max_sym_disc_step is None
                                     else max_sym_disc_step)
        return _discretise(self.discrete, self.continuous, n_steps)

    @classmethod
    def from_info(cls, info: Mapping | None, source: str | Path = "<models_info>") -> Symmetries:
        """From one object's entry of BOP ``models_info.json`` (or the objects YAML).

        Args:
            info: mapping with optional ``symmetries_discrete`` (list of 16 numbers, row-major,
                mm) and ``symmetries_continuous`` (list of ``{axis: [3], offset: [3] mm}``).
            source: the file the entry came from, for error messages.

        Raises:
            MalformedFileError: a symmetry entry has the wrong length or non-finite values.
        """
        if not info:
            return cls()
        disc_raw = info.get("symmetries_discrete") or []
        cont_raw = info.get("symmetries_continuous") or []
        disc = []
        for i, d in enumerate(disc_raw):
            fld = f"symmetries_discrete[{i}]"
            try:
                m = np.asarray(d, dtype=np.float64).reshape(4, 4)
            except (ValueError, TypeError) as e:
                raise MalformedFileError(source, f"expected 16 numbers, got {d!r}", fld) from e
            if not np.all(np.isfinite(m)):
                raise MalformedFileError(source, f"non-finite values {d!r}", fld)
            R = m[:3, :3]
            if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
                raise MalformedFileError(source, f"rotation part is not orthonormal: {d!r}", fld)
            disc.append(m)
        cont = []
        if isinstance(cont_raw, Mapping):
            cont_raw = [cont_raw]
        for i, c in enumerate(cont_raw):
            fld = f"symmetries_continuous[{i}]"
            try:
                axis = np.asarray(c["axis"], dtype=np.float64).reshape(3)
                offset = np.asarray(c.get("offset", [0, 0, 0]), dtype=np.float64).reshape(3)
            except (KeyError, ValueError, TypeError, AttributeError) as e:
                raise MalformedFileError(
                    source, f"expected {{axis: [3], offset: [3]}}, got {c!r}", fld
                ) from e
            norm = np.linalg.norm(axis)
            if not (np.all(np.isfinite(axis)) and np.all(np.isfinite(offset)) and norm > 1e-9):
                raise MalformedFileError(source, f"bad axis/offset {c!r}", fld)
            cont.append(ContinuousSymmetry(axis / norm, offset))
        disc_arr = np.stack(disc) if disc else np.zeros((0, 4, 4))
        return cls(discrete=disc_arr, continuous=tuple(cont))

    def to_info(self) -> dict:
        """The BOP ``models_info`` fields (JSON-serialisable) of these symmetries."""
        out: dict = {}
        if len(self.discrete):
            out["symmetries_discrete"] = [d.reshape(-1).tolist() for d in self.discrete]
        if self.continuous:
            out["symmetries_continuous"] = [
                {"axis": c.axis.tolist(), "offset": c.offset.tolist()} for c in self.continuous
            ]
        return out


def symmetries_from_lists(
    discrete: Sequence | None = None, continuous: Sequence | None = None
) -> Symmetries:
    """Convenience constructor from BOP-style lists (see ``Symmetries.from_info``)."""
    return Symmetries.from_info(
        {"symmetries_discrete": discrete or [], "symmetries_continuous": continuous or []},
        source="<arguments>",
    )


def _toolkit_steps(max_sym_disc_step: float) -> int:
    """The toolkit's ``discrete_steps_count = ceil(pi / max_sym_disc_step)``."""
    if not (0.0 < float(max_sym_disc_step) <= 1.0):
        raise ConfigError(f"max_sym_disc_step must be in (0, 1], got {max_sym_disc_step}")
    return int(math.ceil(math.pi / float(max_sym_disc_step)))


def _continuous_fields(sym) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(sym, Mapping):
        axis, offset = sym["axis"], sym.get("offset", (0.0, 0.0, 0.0))
    elif hasattr(sym, "axis"):
        axis, offset = sym.axis, getattr(sym, "offset", (0.0, 0.0, 0.0))
    else:
        axis, offset = sym
    return (np.asarray(axis, dtype=np.float64).reshape(3),
            np.asarray(offset, dtype=np.float64).reshape(3))


def _discretise(discrete, continuous, n_steps: int) -> np.ndarray:
    """The toolkit's combination (module docstring) with ``n_steps`` rotations per axis."""
    disc = [np.eye(4)]
    if discrete is not None and len(discrete) > 0:
        arr = np.asarray(discrete, dtype=np.float64).reshape(-1, 16).reshape(-1, 4, 4)
        if not np.all(np.isfinite(arr)):
            raise ShapeError("symmetries_discrete has non-finite entries")
        disc.extend(arr)
    cont: list[np.ndarray] = []
    step = 2.0 * math.pi / n_steps
    for sym in continuous or ():
        axis, offset = _continuous_fields(sym)
        for i in range(n_steps):
            T = np.eye(4)
            T[:3, :3] = rotation_about_axis(axis, i * step)
            T[:3, 3] = offset - T[:3, :3] @ offset
            cont.append(T)
    disc_arr = np.stack(disc)  # (D, 4, 4)
    if not cont:
        return disc_arr
    cont_arr = np.stack(cont)  # (C, 4, 4)
    # every continuous rotation after every discrete symmetry: (D, C, 4, 4) -> (D * C, 4, 4)
    return np.einsum("cij,djk->dcik", cont_arr, disc_arr).reshape(-1, 4, 4)


def bop_symmetry_transforms(
    discrete: np.ndarray | Sequence[Sequence[float]] | None = None,
    continuous: Iterable | None = None,
    max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP,
) -> np.ndarray:
    """The symmetry set of the BOP toolkit's ``get_symmetry_transformations`` (module docstring).

    Args:
        discrete: (S, 4, 4) or (S, 16) homogeneous transforms, translation mm; may be empty.
            The identity is always added first (do not list it).
        continuous: iterable of ``(axis (3,), offset (3,) mm)`` pairs, ``{"axis", "offset"}``
            dicts or objects with ``axis`` and ``offset`` attributes (``ContinuousSymmetry``).
        max_sym_disc_step: fraction of the diameter, in (0, 1] (BOP19: 0.01).

    Returns:
        (N, 4, 4) float64 transforms in the object frame (mm), the identity first.

    Raises:
        ConfigError: ``max_sym_disc_step`` out of range. ShapeError: non-finite discrete
        entries or a zero axis.
    """
    return _discretise(discrete, continuous, _toolkit_steps(max_sym_disc_step))
