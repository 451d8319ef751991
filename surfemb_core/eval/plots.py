"""Recall-vs-threshold plots drawn with OpenCV (no matplotlib in the runtime dependencies).

One panel per error type (VSD, MSSD, MSPD, ADD(-S)); in each, the data set's recall (thick,
black) and one thin coloured line per object, over that error type's correctness thresholds.
For VSD the recall is averaged over the taus at each threshold. Returns an RGB image; writing
it is the caller's business (``save_png``).
"""

from __future__ import annotations

from collections.abc import Mapping

import cv2
import numpy as np

from surfemb_core.eval.recall import RecallCurve
from surfemb_core.io import save_png  # noqa: F401  (re-exported: the one PNG writer)

_TITLES = {"vsd": "VSD (mean over tau)", "mssd": "MSSD", "mspd": "MSPD", "add_s": "ADD(-S)"}
_XLABELS = {"vsd": "VSD threshold", "mssd": "threshold / diameter",
            "mspd": "threshold, px at 640 px width", "add_s": "threshold / diameter"}

# distinct colours (RGB) for the per-object lines
_PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
            (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


def _text(img, s, org, scale=0.45, color=(0, 0, 0), thick=1):
    cv2.putText(img, s, org, cv2.FONT_HERSHEY_SIMPLEX, scale, color, thick, cv2.LINE_AA)


def plot_panel(curve: RecallCurve, width: int = 420, height: int = 320,
               max_objects: int = len(_PALETTE)) -> np.ndarray:
    """One recall-vs-threshold panel.

    Args:
        curve: the error type's recall curves.
        width, height: panel size, pixels.
        max_objects: at most this many per-object lines (the first object ids).

    Returns:
        (height, width, 3) uint8 RGB image.
    """
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 48, 64, 28, 40
    pw, ph = width - left - right, height - top - bottom
    th = np.asarray(curve.thresholds, dtype=np.float64)
    x_lo, x_hi = 0.0, float(th.max()) if th.size else 1.0
    if x_hi <= x_lo:
        x_hi = x_lo + 1.0

    def px(x, y):
        return (int(round(left + (x - x_lo) / (x_hi - x_lo) * pw)),
                int(round(top + (1.0 - y) * ph)))

    # grid and axes
    for k in range(6):
        y = k / 5
        cv2.line(img, px(x_lo, y), px(x_hi, y), (225, 225, 225), 1)
        _text(img, f"{y:.1f}", (6, px(x_lo, y)[1] + 4), 0.38)
    for x in np.linspace(x_lo, x_hi, 6):
        cv2.line(img, px(x, 0), px(x, 1), (235, 235, 235), 1)
        label = f"{x:g}" if abs(x) >= 1 or x == 0 else f"{x:.2f}"
        _text(img, label, (px(x, 0)[0] - 12, top + ph + 16), 0.38)
    cv2.rectangle(img, px(x_lo, 1), px(x_hi, 0), (0, 0, 0), 1)
    _text(img, f"{_TITLES.get(curve.name, curve.name)}   AR {curve.average_recall:.3f}",
          (left, 18), 0.5)
    _text(img, _XLABELS.get(curve.name, "threshold"), (left + pw // 2 - 70, height - 6), 0.4)

    def poly(y, color, thick):
        pts = np.array([px(x, v) for x, v in zip(th, y)], np.int32)
        if len(pts) == 1:
            cv2.circle(img, tuple(int(c) for c in pts[0]), 4 + thick, color, -1, cv2.LINE_AA)
        else:
            cv2.polylines(img, [pts], False, color, thick, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, tuple(int(c) for c in p), thick + 1, color, -1, cv2.LINE_AA)

    legend_y = top + 14
    for i, (obj_id, rec) in enumerate(sorted(curve.obj_recall.items())[:max_objects]):
        color = _PALETTE[i % len(_PALETTE)]
        poly(rec.mean(axis=0), color, 1)
        _text(img, f"obj {obj_id}", (left + pw + 8, legend_y), 0.38, color)
        legend_y += 14
    poly(curve.curve(), (0, 0, 0), 2)
    _text(img, "all", (left + pw + 8, legend_y), 0.38, (0, 0, 0), 1)
    return img


def plot_recall_curves(curves: Mapping[str, RecallCurve], panel_w: int = 420,
                       panel_h: int = 320) -> np.ndarray:
    """All panels side by side, in the order VSD, MSSD, MSPD, ADD(-S). (H, W, 3) uint8 RGB."""
    order = [n for n in ("vsd", "mssd", "mspd", "add_s") if n in curves]
    order += [n for n in curves if n not in order]
    panels = [plot_panel(curves[n], panel_w, panel_h) for n in order]
    if not panels:
        return np.full((panel_h, panel_w, 3), 255, np.uint8)
    return np.concatenate(panels, axis=1)
