"""Symmetry transformations for the metrics: the BOP toolkit's set for each object.

The discretisation itself lives in ``surfemb_core.objects.symmetry`` (its module docstring
gives the toolkit's rule: ``get_symmetry_transformations`` with the BOP19 evaluation's
``max_sym_disc_step = 0.01``); this module only picks it for the evaluation, whatever step other
stages use (the pose estimator's coarser sets, for example).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from surfemb_core.objects.symmetry import BOP_MAX_SYM_DISC_STEP, bop_symmetry_transforms

__all__ = [
    "BOP_MAX_SYM_DISC_STEP",
    "bop_symmetry_transforms",
    "is_symmetric",
    "object_symmetry_transforms",
    "symmetries_from_info",
]


def symmetries_from_info(info: Mapping,
                         max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP) -> np.ndarray:
    """Symmetry transforms (N, 4, 4) float64 (mm) from one ``models_info.json`` entry (a dict)."""
    return bop_symmetry_transforms(
        info.get("symmetries_discrete"), info.get("symmetries_continuous"), max_sym_disc_step
    )


def object_symmetry_transforms(obj: object,
                               max_sym_disc_step: float = BOP_MAX_SYM_DISC_STEP) -> np.ndarray:
    """Symmetry transforms (N, 4, 4) float64 (mm) of an ``ObjectModel``, by the toolkit's rule.

    Reads ``obj.symmetries`` (``surfemb_core.objects.Symmetries``); an object without
    symmetries gives the identity only, (1, 4, 4).
    """
    syms = getattr(obj, "symmetries", None)
    if syms is None:
        return np.eye(4)[None]
    return syms.transforms(max_sym_disc_step=max_sym_disc_step)


def is_symmetric(transforms: np.ndarray) -> bool:
    """True when the set holds more than the identity (ADD-S rather than ADD applies)."""
    return int(np.asarray(transforms).shape[0]) > 1
