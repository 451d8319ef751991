"""Pictures of embeddings and correspondence distributions, as in the paper's figures.

Colouring of an E-dimensional embedding: the dimensions are split into three disjoint groups
(contiguous, ``np.array_split(range(E), 3)``); each colour channel is the sum of its group after
subtracting a mean embedding (by default the mean key over the object's silhouette), mapped with
``0.5 + scale * x``, so that zero is mid grey. Query and key pictures of one crop share the same
mean and scale, so equal colours mean similar embeddings.

A correspondence distribution for a query pixel is the softmax of ``q . k_i`` over the object's
surface samples; it is drawn on the object at its ground-truth pose by projecting the samples
into the crop (keeping those that pass a depth test against the object's render) and
accumulating their probability per pixel.

All functions take and return numpy arrays; nothing is shown or written (``surfemb_core.io.
save_png`` writes the pictures). :func:`crop_embedding_pictures` is the whole pipeline for one
object instance (crop, query model, keys re-normalised to the checkpoint's sphere, pictures),
shared by ``surfemb show`` and the demo.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from surfemb_core.errors import ShapeError
from surfemb_core.io import save_png  # noqa: F401  (re-exported: the one PNG writer)

GREY = 0.5


def dimension_groups(emb_dim: int) -> list[np.ndarray]:
    """Three disjoint, contiguous groups of embedding dimensions covering ``range(emb_dim)``."""
    if emb_dim < 3:
        raise ShapeError(f"need at least 3 embedding dimensions for a colour picture, "
                         f"got {emb_dim}")
    return [g for g in np.array_split(np.arange(emb_dim), 3)]


def group_sums(emb: np.ndarray, mean: np.ndarray | None = None) -> np.ndarray:
    """(..., E) embeddings -> (..., 3) sums over the three dimension groups (after demeaning)."""
    emb = np.asarray(emb, dtype=np.float64)
    if mean is not None:
        emb = emb - np.asarray(mean, dtype=np.float64).reshape(-1)
    return np.stack([emb[..., g].sum(axis=-1) for g in dimension_groups(emb.shape[-1])], -1)


def auto_scale(x3: np.ndarray, mask: np.ndarray | None = None, quantile: float = 0.99) -> float:
    """Scale so that the ``quantile`` of ``|x|`` (inside ``mask``) maps to 0 / 1."""
    vals = np.abs(x3[mask] if mask is not None else x3.reshape(-1, 3))
    if vals.size == 0:
        return 1.0
    m = float(np.quantile(vals, quantile))
    return 0.5 / m if m > 1e-12 else 1.0


def embedding_rgb(emb: np.ndarray, mask: np.ndarray | None = None,
                  mean: np.ndarray | None = None, scale: float | None = None,
                  ) -> tuple[np.ndarray, float]:
    """Colour picture of an embedding image.

    Args:
        emb: (H, W, E) float embeddings (queries or keys).
        mask: (H, W) bool pixels to show; the others are grey. None: all.
        mean: (E,) embedding subtracted first (None: nothing subtracted).
        scale: colour scale; None: chosen so the 99th percentile of ``|x|`` spans [0, 1].

    Returns:
        (rgb (H, W, 3) float in [0, 1], scale used).
    """
    emb = np.asarray(emb)
    if emb.ndim != 3:
        raise ShapeError(f"embedding image must be (H, W, E), got {emb.shape}")
    x = group_sums(emb, mean)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != emb.shape[:2]:
            raise ShapeError(f"mask {mask.shape} does not match embedding {emb.shape[:2]}")
    if scale is None:
        scale = auto_scale(x, mask)
    rgb = np.clip(GREY + scale * x, 0.0, 1.0)
    if mask is not None:
        rgb[~mask] = GREY
    return rgb, float(scale)


def softmax_probs(query: np.ndarray, keys: np.ndarray) -> np.ndarray:
    """Correspondence distribution of one query over surface samples.

    Args:
        query: (E,) query embedding.
        keys: (M, E) keys of the surface samples.

    Returns:
        (M,) float64 probabilities (sum 1).
    """
    s = np.asarray(keys, dtype=np.float64) @ np.asarray(query, dtype=np.float64).reshape(-1)
    s -= s.max()
    p = np.exp(s)
    return p / p.sum()


def project_points(points_mm: np.ndarray, R_cam_obj: np.ndarray, t_cam_obj: np.ndarray,
                   K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) object points -> (uv (M, 2) pixels, z (M,) mm camera depth)."""
    x = np.asarray(points_mm, np.float64) @ np.asarray(R_cam_obj).T + np.asarray(t_cam_obj)
    z = x[:, 2]
    uvw = x @ np.asarray(K, np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def splat_on_object(values: np.ndarray, points_mm: np.ndarray, R_cam_obj: np.ndarray,
                    t_cam_obj: np.ndarray, K: np.ndarray, depth: np.ndarray,
                    depth_tol_mm: float | None = None, blur_px: float = 1.0) -> np.ndarray:
    """Sum per-sample values into the pixels where the samples are visible.

    Args:
        values: (M,) per-sample values (e.g. probabilities).
        points_mm: (M, 3) sample positions, object frame, mm.
        R_cam_obj, t_cam_obj: ground-truth pose (mm).
        K: (3, 3) intrinsics of the picture (e.g. ``K_crop``).
        depth: (H, W) float mm depth of the object rendered alone at the pose (0 = background).
        depth_tol_mm: depth test tolerance; default 1 % of the median object depth + 1 mm.
        blur_px: Gaussian sigma (pixels) spreading each sample over its neighbours.

    Returns:
        (H, W) float64 accumulated values (0 off the object).
    """
    depth = np.asarray(depth, dtype=np.float64)
    H, W = depth.shape
    uv, z = project_points(points_mm, R_cam_obj, t_cam_obj, K)
    u = np.round(uv[:, 0]).astype(np.int64, copy=False) if len(uv) else np.zeros(0, np.int64)
    v = np.round(uv[:, 1]).astype(np.int64, copy=False) if len(uv) else np.zeros(0, np.int64)
    ok = np.isfinite(uv).all(1) & (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    u, v, z, vals = u[ok], v[ok], z[ok], np.asarray(values, np.float64)[ok]
    d = depth[v, u]
    if depth_tol_mm is None:
        fg = depth[depth > 0]
        depth_tol_mm = 0.01 * float(np.median(fg)) + 1.0 if fg.size else 1.0
    vis = (d > 0) & (np.abs(z - d) <= depth_tol_mm)
    acc = np.zeros((H, W), np.float64)
    np.add.at(acc, (v[vis], u[vis]), vals[vis])
    if blur_px > 0:
        acc = cv2.GaussianBlur(acc, (0, 0), blur_px)
        acc[depth <= 0] = 0.0
    return acc


def heat_overlay(heat: np.ndarray, base_rgb: np.ndarray, object_mask: np.ndarray | None = None,
                 gamma: float = 0.5) -> np.ndarray:
    """Draw a non-negative map on a (dimmed) base picture.

    Args:
        heat: (H, W) non-negative values; normalised by their maximum.
        base_rgb: (H, W, 3) float in [0, 1] (e.g. the crop or a grey object render).
        object_mask: (H, W) bool; the object is shown lighter than the background.
        gamma: exponent on the normalised values (<1 shows the tails).

    Returns:
        (H, W, 3) float in [0, 1].
    """
    h = np.asarray(heat, np.float64)
    h = (h / h.max()) ** gamma if h.max() > 0 else h
    base = 0.35 * np.asarray(base_rgb, np.float64)
    if object_mask is not None:
        base = base + 0.25 * np.asarray(object_mask, np.float64)[..., None]
    colour = cv2.applyColorMap((255 * h).astype(np.uint8), cv2.COLORMAP_INFERNO)[..., ::-1]
    colour = colour.astype(np.float64) / 255.0
    a = h[..., None]
    return np.clip(base * (1 - a) + colour * a, 0.0, 1.0)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """float [0, 1] -> uint8."""
    return (np.clip(np.asarray(rgb, np.float64), 0, 1) * 255 + 0.5).astype(np.uint8)


def mark_pixels(rgb_u8: np.ndarray, pixels: Sequence[tuple[int, int]],
                colors: Sequence[tuple[int, int, int]] | None = None) -> np.ndarray:
    """Copy of an RGB uint8 image with small crosses at pixels (u, v)."""
    out = np.ascontiguousarray(rgb_u8).copy()
    colors = colors or marker_colors(len(pixels))
    for (u, v), c in zip(pixels, colors):
        cv2.drawMarker(out, (int(u), int(v)), tuple(int(x) for x in c), cv2.MARKER_CROSS, 9, 2)
    return out


def marker_colors(n: int) -> list[tuple[int, int, int]]:
    """n distinct bright RGB colours."""
    base = [(0, 255, 0), (0, 200, 255), (255, 0, 255), (255, 255, 0), (255, 128, 0)]
    return [base[i % len(base)] for i in range(n)]


def hstack_panels(panels: Sequence[np.ndarray], gap: int = 4) -> np.ndarray:
    """Side-by-side uint8 RGB panels of equal height with white gaps."""
    H = max(p.shape[0] for p in panels)
    parts = []
    for i, p in enumerate(panels):
        if p.ndim == 2:
            p = np.repeat(p[..., None], 3, -1)
        if p.shape[0] != H:
            p = cv2.resize(p, (int(p.shape[1] * H / p.shape[0]), H))
        parts.append(p)
        if i + 1 < len(panels):
            parts.append(np.full((H, gap, 3), 255, np.uint8))
    return np.concatenate(parts, axis=1)


def instance_pictures(crop_rgb: np.ndarray, mask_logits: np.ndarray, queries: np.ndarray,
                      key_image: np.ndarray, gt_mask: np.ndarray,
                      pixels: Sequence[tuple[int, int]],
                      sample_points_mm: np.ndarray, sample_keys: np.ndarray,
                      R_cam_obj: np.ndarray, t_cam_obj: np.ndarray, K_crop: np.ndarray,
                      gt_depth: np.ndarray) -> dict[str, np.ndarray]:
    """All pictures of one crop.

    Args:
        crop_rgb: (H, W, 3) uint8 crop.
        mask_logits: (H, W) predicted mask logits.
        queries: (H, W, E) query image.
        key_image: (H, W, E) keys of the ground-truth object coordinates (0 outside the mask).
        gt_mask: (H, W) bool full silhouette under the ground-truth pose.
        pixels: query pixels (u, v) in the crop for the distributions.
        sample_points_mm: (M, 3) surface samples (object frame, mm); sample_keys (M, E).
        R_cam_obj, t_cam_obj, K_crop: ground-truth pose and crop intrinsics.
        gt_depth: (H, W) depth of the object alone at the pose (mm, 0 = background).

    Returns:
        name -> (H, W, 3) uint8: "crop" (with pixel markers), "mask", "query", "keys",
        "dist_<i>" per pixel, and "sheet" (all side by side).
    """
    gt_mask = np.asarray(gt_mask, bool)
    mean = key_image[gt_mask].mean(0) if gt_mask.any() else None
    key_rgb, _ = embedding_rgb(key_image, gt_mask, mean=mean)
    prob = 1.0 / (1.0 + np.exp(-np.asarray(mask_logits, np.float64)))
    # Queries get their own colour scale (over the predicted object): their norm carries the
    # certainty and is much larger than the keys', so a shared scale saturates them.
    fg = prob > 0.5
    q_scale = auto_scale(group_sums(np.asarray(queries), mean), fg if fg.any() else None)
    query_rgb, _ = embedding_rgb(queries, None, mean=mean, scale=q_scale)
    out = {"crop": mark_pixels(crop_rgb, pixels),
           "mask": to_uint8(np.repeat(prob[..., None], 3, -1)),
           "query": mark_pixels(to_uint8(query_rgb), pixels),
           "keys": to_uint8(key_rgb)}
    base = np.asarray(crop_rgb, np.float64) / 255.0
    H, W = gt_mask.shape
    for i, (u, v) in enumerate(pixels):
        if not (0 <= u < W and 0 <= v < H):
            raise ShapeError(f"pixel ({u}, {v}) is outside the {W}x{H} crop")
        p = softmax_probs(queries[int(v), int(u)], sample_keys)
        heat = splat_on_object(p, sample_points_mm, R_cam_obj, t_cam_obj, K_crop, gt_depth)
        img = to_uint8(heat_overlay(heat, base, gt_mask))
        out[f"dist_{i}"] = mark_pixels(img, [(u, v)], [marker_colors(len(pixels))[i]])
    out["sheet"] = hstack_panels([out[k] for k in out])
    return out


@dataclass(frozen=True)
class InstancePictures:
    """The pictures of one object instance (:func:`crop_embedding_pictures`).

    Attributes:
        pictures: name -> (res, res, 3) uint8 RGB (``sheet`` is wider): see
            :func:`instance_pictures`.
        pixels: the query pixels (u, v) of the ``dist_<i>`` pictures, crop coordinates.
        K_crop: (3, 3) float64 intrinsics of the crop, pixels.
    """

    pictures: dict
    pixels: list
    K_crop: np.ndarray


def rendered_key_image(model, obj, normalisation: tuple[np.ndarray, float], render,
                       device="cpu") -> np.ndarray:
    """Keys of the object coordinates of a render, re-normalised to the key model's sphere.

    The renderer's coordinates are normalised to the object's own bounding sphere
    (``obj.center``, ``obj.radius``); the key model expects the sphere it was trained with
    (``normalisation``), which may differ (another mesh version, an imported checkpoint). The
    coordinates are mapped back to mm and normalised again before the key model sees them.

    Args:
        model: a ``SurfEmbModel`` that knows ``obj.obj_id``.
        obj: the ``ObjectModel`` that was rendered.
        normalisation: (center (3,) float64 mm, radius float mm) of the key model's input.
        render: ``ObjectRender`` with coords (H, W, 3) float32 (object's sphere) and mask
            (H, W) bool.
        device: torch device of the model.

    Returns:
        (H, W, E) float32 keys, 0 outside the mask.
    """
    import torch

    center = np.asarray(normalisation[0], np.float64).reshape(3)
    radius = float(normalisation[1])
    mask = np.asarray(render.mask, bool)
    key_img = np.zeros((*mask.shape, model.emb_dim), np.float32)
    if not mask.any():
        return key_img
    pts = obj.denormalize(np.asarray(render.coords)[mask].astype(np.float64))
    coords = torch.from_numpy(((pts - center) / radius).astype(np.float32))
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            keys = model.keys(model.obj_index(obj.obj_id), coords.to(device))
    finally:
        model.train(was_training)
    key_img[mask] = keys.float().cpu().numpy()
    return key_img


def crop_embedding_pictures(model, obj, normalisation: tuple[np.ndarray, float],
                            rgb: np.ndarray, K: np.ndarray, box_xyxy, pose, renderer, *,
                            res: int = 224, tta: bool = True, device="cpu",
                            n_samples: int = 20_000,
                            pixels: Sequence[tuple[int, int]] | None = None, n_pixels: int = 3,
                            rng: np.random.Generator | None = None,
                            visible_mask: np.ndarray | None = None,
                            key_cache=None) -> InstancePictures | None:
    """Embedding pictures of one object instance, from the image to the panels.

    Crops the image around ``box_xyxy`` (``geometry.crop.inference_crop``), runs the query
    model (with the rotation ensemble when ``tta``), renders the object alone at ``pose`` into
    the crop, computes the keys of the rendered object coordinates and of ``n_samples`` even
    surface samples, and draws :func:`instance_pictures`. Coordinates given to the key model are
    normalised with ``normalisation`` (the checkpoint's sphere for the object), not with the
    object's own sphere, so a checkpoint trained with another sphere is pictured correctly.

    Args:
        model: a ``SurfEmbModel`` that knows ``obj.obj_id``.
        obj: the ``ObjectModel`` (mesh in mm).
        normalisation: (center (3,) float64 mm, radius float mm) of the key model's input,
            e.g. ``LoadedCheckpoint.normalisation(obj_id)``.
        rgb: (H, W, 3) uint8 RGB image.
        K: (3, 3) float64 intrinsics of ``rgb``, pixels.
        box_xyxy: (4,) box (x1, y1, x2, y2), pixels.
        pose: ``Pose`` of the object in the camera (mm), e.g. the ground truth.
        renderer: a ``render.Renderer`` (``get_renderer()``).
        res: crop side, pixels (a multiple of 32).
        tta: four-rotation test-time augmentation.
        device: torch device of the model.
        n_samples: even surface samples for the distributions.
        pixels: query pixels (u, v) in crop coordinates; None: ``n_pixels`` drawn with ``rng``
            among the pixels of the rendered silhouette (and of ``visible_mask`` when given).
        n_pixels: how many pixels to draw when ``pixels`` is None.
        rng: generator for the pixel draw (default ``default_rng(0)``).
        visible_mask: (H, W) bool visible mask of the instance in the image, or None.
        key_cache: ``models.ObjectKeyCache`` for the surface keys (default: the process' cache).

    Returns:
        InstancePictures, or None when no query pixel can be drawn (object not in the crop).

    Raises:
        ShapeError: a given pixel lies outside the crop.
    """
    from surfemb_core.geometry.crop import inference_crop, warp_crop
    from surfemb_core.models.inference import infer_queries, object_keys
    from surfemb_core.objects import even_surface_samples

    center = np.asarray(normalisation[0], np.float64).reshape(3)
    radius = float(normalisation[1])
    crop = inference_crop(tuple(float(v) for v in box_xyxy), K, res=res)
    crop_rgb = warp_crop(rgb, crop)
    ren = renderer.render_object(obj, crop.K_crop, pose, res, res)
    q = infer_queries(model, crop_rgb[None], [obj.obj_id], tta=tta, device=device)
    key_img = rendered_key_image(model, obj, (center, radius), ren, device=device)
    samples = even_surface_samples(obj, n=n_samples)
    pts_norm = ((np.asarray(samples.points, np.float64) - center) / radius).astype(np.float32)
    keys = object_keys(model, obj.obj_id, pts_norm, cache=key_cache).detach().cpu().numpy()
    if pixels is None:
        allowed = ren.mask
        if visible_mask is not None:
            allowed = allowed & warp_crop(np.asarray(visible_mask).astype(np.uint8), crop,
                                          cv2.INTER_NEAREST).astype(bool)
        vs, us = np.nonzero(allowed)
        if len(us) == 0:
            return None
        rng = rng if rng is not None else np.random.default_rng(0)
        pick = rng.choice(len(us), size=min(int(n_pixels), len(us)), replace=False)
        pixels = [(int(us[i]), int(vs[i])) for i in pick]
    pixels = [(int(u), int(v)) for u, v in pixels]
    pics = instance_pictures(
        crop_rgb, q.mask_logits[0].cpu().numpy(), q.queries[0].cpu().numpy(), key_img,
        ren.mask, pixels, np.asarray(samples.points), keys, pose.R_cam_obj, pose.t_cam_obj,
        crop.K_crop, ren.depth)
    return InstancePictures(pictures=pics, pixels=pixels, K_crop=crop.K_crop)
