"""Contact sheet of generated images with the outline of every visible target instance."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from surfemb_core.bop.dataset import BopSplit
from surfemb_core.errors import ConfigError
from surfemb_core.io import save_png


def _palette(i: int) -> tuple[int, int, int]:
    """A distinct bright RGB colour per index (golden-ratio hue steps)."""
    h = (i * 0.61803398875) % 1.0
    hsv = np.uint8([[[int(h * 179), 255, 255]]])
    r, g, b = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]
    return int(r), int(g), int(b)


def annotate(rgb: np.ndarray, masks_visib: list[np.ndarray], obj_ids: list[int]) -> np.ndarray:
    """Draw each visible mask's outline and its obj_id onto a copy of rgb (H, W, 3) uint8."""
    out = rgb.copy()
    for k, (m, obj_id) in enumerate(zip(masks_visib, obj_ids)):
        if not m.any():
            continue
        color = _palette(k)
        contours, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(out, contours, -1, color, 2, cv2.LINE_AA)
        ys, xs = np.nonzero(m)
        org = (int(xs.mean()) - 6, int(ys.mean()) + 6)
        cv2.putText(out, str(obj_id), org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 0, 0), 3,
                    cv2.LINE_AA)
        cv2.putText(out, str(obj_id), org, cv2.FONT_HERSHEY_SIMPLEX, 0.6, color, 1, cv2.LINE_AA)
    return out


def contact_sheet(root: str | Path, split: str, out_path: str | Path, n: int = 12,
                  cols: int = 4, tile_width: int = 480) -> Path:
    """Write a PNG grid of the first n images of a split with instance outlines.

    Args:
        root: dataset root.
        split: split name.
        out_path: PNG to write.
        n: number of images.
        cols: images per row.
        tile_width: width of each tile, px.

    Returns:
        The path written.

    Raises:
        ConfigError: the split has no image. OSError: the PNG cannot be written.
    """
    bs = BopSplit(root, split)
    tiles = []
    for scene_id, im_id in bs.images():
        if len(tiles) >= n:
            break
        rgb = bs.rgb(scene_id, im_id)
        gts = bs.gt(scene_id, im_id)
        masks = [bs.mask(scene_id, im_id, k, visib=True) for k in range(len(gts))]
        tile = annotate(rgb, masks, [g.obj_id for g in gts])
        cv2.putText(tile, f"{scene_id}/{im_id}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.7,
                    (255, 255, 255), 2, cv2.LINE_AA)
        h = int(round(tile.shape[0] * tile_width / tile.shape[1]))
        tiles.append(cv2.resize(tile, (tile_width, h), interpolation=cv2.INTER_AREA))
    if not tiles:
        raise ConfigError(f"{Path(root) / split} has no images to preview")
    th, tw = tiles[0].shape[:2]
    rows = -(-len(tiles) // cols)
    sheet = np.zeros((rows * th, min(cols, len(tiles)) * tw, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[r * th:(r + 1) * th, c * tw:(c + 1) * tw] = t[:th, :tw]
    return save_png(out_path, sheet)
