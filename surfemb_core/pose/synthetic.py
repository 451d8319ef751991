"""Synthetic "oracle" crops with known ground truth, for tests and benchmarks (no network).

Queries are a known key function of the rendered object coordinates (normalised random Fourier
features), scaled, plus noise; keys are the same function at the surface samples; mask logits
come from the full silhouette; an optional band of rows plays an occluder (queries there are
noise while the mask still says "object"). The estimator should then recover the rendering pose.

Harder conditions (``make_oracle_crop`` keywords; ``benchmarks/estimator.py`` combines them):
soft distributions (``query_scale`` 5, ``noise`` up to 1 = noise norm equal to the signal's),
a strong-noise occluder (``band_noise``), small objects (``span``), truncation at the crop
border (``truncate``), a real occluder whose mask is the visible part (``band_visible``), soft
mask edges (``mask_blur``), a noisy depth crop (``depth_noise``); objects with interior or
overlapping parts (:func:`multipart_object`) and thin plates (:func:`plate_object`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.ndimage

from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import random_rotations
from surfemb_core.objects.model import ObjectModel, make_object
from surfemb_core.pose.types import CropObservation, ObjectSurface

KeyFn = Callable[[np.ndarray], np.ndarray]


def fourier_key_fn(emb_dim: int = 12, sigma: float = 1.0, seed: int = 0) -> KeyFn:
    """Unit-norm random Fourier features of normalised object coordinates.

    Args:
        emb_dim: even embedding dimension E.
        sigma: frequency scale (cycles per normalised unit).
        seed: frequency seed.

    Returns:
        f: (N, 3) normalised coordinates -> (N, E) float32 unit vectors.
    """
    rng = np.random.default_rng(seed)
    B = rng.normal(0.0, sigma, size=(3, emb_dim // 2))
    ph = rng.uniform(0, 2 * np.pi, size=emb_dim // 2)

    def f(c: np.ndarray) -> np.ndarray:
        a = 2 * np.pi * np.asarray(c, dtype=np.float64) @ B + ph
        return (np.concatenate([np.cos(a), np.sin(a)], axis=-1) / np.sqrt(emb_dim / 2)).astype(
            np.float32
        )

    return f


def axial_key_fn(emb_dim: int = 12, sigma: float = 1.0, seed: int = 0) -> KeyFn:
    """Keys invariant to rotations about the z axis: Fourier features of (z, distance to axis)."""
    inner = fourier_key_fn(emb_dim, sigma, seed)

    def f(c: np.ndarray) -> np.ndarray:
        c = np.asarray(c, dtype=np.float64)
        rho = np.linalg.norm(c[..., :2], axis=-1)
        return inner(np.stack([c[..., 2], rho, np.zeros_like(rho)], axis=-1))

    return f


@dataclass(frozen=True)
class OracleCrop:
    """One synthetic crop and its ground truth.

    Attributes:
        obs: the observation to feed the estimator.
        pose: ground-truth pose.
        mask: (H, W) bool full silhouette.
        depth: (H, W) float32 rendered depth, mm (0 outside).
    """

    obs: CropObservation
    pose: Pose
    mask: np.ndarray
    depth: np.ndarray


def point_render(
    points: np.ndarray, normals: np.ndarray, K: np.ndarray, pose: Pose, res: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fallback renderer: z-buffer of dense surface samples, holes filled from neighbours.

    Returns:
        (point index (H, W) int64, -1 empty; mask (H, W) bool; depth (H, W) float32 mm).
    """
    cam = pose.transform(points)
    facing = np.einsum("ij,nj->ni", pose.R_cam_obj, normals)
    ok = (np.sum(facing * cam, axis=1) < 0) & (cam[:, 2] > 0)
    idx = np.nonzero(ok)[0]
    c = cam[idx]
    uv = c @ K.T
    u = np.round(uv[:, 0] / uv[:, 2]).astype(int)
    v = np.round(uv[:, 1] / uv[:, 2]).astype(int)
    ins = (u >= 0) & (u < res) & (v >= 0) & (v < res)
    idx, u, v, z = idx[ins], u[ins], v[ins], c[ins, 2]
    order = np.argsort(-z)  # far first, near overwrite
    img = np.full((res, res), -1, dtype=np.int64)
    img[v[order], u[order]] = idx[order]
    mask = img >= 0
    depth = np.zeros((res, res), dtype=np.float32)
    depth[mask] = cam[img[mask], 2]
    return img, mask, depth


def smooth_mask(mask: np.ndarray, radius: float) -> np.ndarray:
    """``mask`` opened, then closed, by a disk of ``radius`` pixels (the pixel centres within
    it; Euclidean distance transforms, the outside of the array neither object nor
    background).

    Args:
        mask: (H, W) bool.
        radius: disk radius, pixels (> 0).

    Returns:
        (H, W) bool.
    """
    edt = scipy.ndimage.distance_transform_edt

    def erode(m):
        return edt(m) > radius if (~m).any() else m.copy()

    def dilate(m):
        return edt(~m) <= radius if m.any() else m.copy()

    return erode(dilate(dilate(erode(mask))))


def make_oracle_crop(
    rng: np.random.Generator,
    points: np.ndarray,
    normals: np.ndarray,
    diameter: float,
    key_fn: KeyFn,
    normalize: Callable[[np.ndarray], np.ndarray],
    render: Callable[[np.ndarray, Pose, int], tuple[np.ndarray, np.ndarray, np.ndarray]]
    | None = None,
    res: int = 224,
    query_scale: float = 20.0,
    noise: float = 0.05,
    band: float = 0.2,
    mask_logit: float = 6.0,
    rotation: np.ndarray | None = None,
    band_noise: float | None = None,
    span: float = 0.8 / 1.2,
    truncate: float = 0.0,
    depth_noise: float | None = None,
    depth_dropout: float = 0.0,
    pose: Pose | None = None,
    band_visible: bool = False,
    mask_blur: float = 0.0,
    mask_offset_px: float = 0.0,
    mask_smooth_px: float = 0.0,
) -> OracleCrop:
    """Render an object at a random pose into a crop and build oracle network outputs.

    Args:
        rng: numpy generator (pose, noise, band position).
        points, normals: (M, 3) surface samples of the object, mm (used by the fallback
            renderer and nothing else).
        diameter: object diameter, mm.
        key_fn: normalised coordinates (N, 3) -> keys (N, E).
        normalize: mm object points -> normalised coordinates.
        render: optional ``(K, pose, res) -> (coords_norm (H, W, 3), mask, depth mm)``, e.g. a
            wrapper of ``Renderer.render_object``; default: point z-buffer of ``points``.
        res: crop side, pixels.
        query_scale: queries = ``query_scale * key_fn(coords) + noise``.
        noise: per-dimension Gaussian noise std of the queries, relative: the std is
            ``noise * query_scale / sqrt(E)``, so ``noise = 1`` gives a noise vector as long
            as the signal (unit keys).
        band: height fraction of a horizontal occluding band across the object (0 = none);
            its queries are noise while the mask logits still say "object".
        mask_logit: magnitude of the mask logits (+ inside the silhouette, - outside).
        rotation: optional fixed rotation (3, 3) instead of a random one.
        band_noise: per-dimension std of the band's queries (absolute); None keeps the
            original weak occluder (std 1). ``query_scale / sqrt(E)`` makes it as strong as
            the signal (confident, wrong correspondences under a confident mask).
        span: the object's diameter spans about ``span x res`` pixels (default 0.67: a
            detector box 1.2 x the object; 40 / 224 for a small object).
        truncate: fraction (0..1) of the object's horizontal extent cut off at the crop's
            right border: those columns are "outside the image" (mask logits say background,
            queries are noise), the ground-truth pose is unchanged; ``obs.valid`` marks them
            False (the crop code knows where the image ends).
        depth_noise: when given, ``OracleCrop.obs`` carries a depth crop: the rendered depth
            times ``1 + depth_noise * N(0, 1)`` per pixel (0 outside the silhouette).
        depth_dropout: fraction of the object's depth pixels set invalid (0).
        pose: optional fixed ground-truth pose instead of a random one (tracking sequences).
        band_visible: the band is a real occluder: the mask logits say "background" there
            too (the mask of the visible part, as a trained mask head predicts), where by
            default they still say "object" (a confident mask over occluded queries).
        mask_blur: standard deviation (pixels) of a Gaussian blur of the mask logits: a
            trained mask head is soft for a pixel or two at the silhouette (0 = a step).
        mask_offset_px: the mask a little too loose (> 0) or too tight (< 0), as a trained
            mask head can be: the mask logits say "object" on the pixels within this many
            pixels (Euclidean, between pixel centres) of the silhouette (dilated), or only on
            the silhouette's pixels farther than ``-mask_offset_px`` from the background
            (eroded). Applied before ``band_visible``, truncation and the blur; the queries
            and ``OracleCrop.mask`` keep the true silhouette.
        mask_smooth_px: the mask a blob, as a weak mask head predicts: opened, then closed,
            by a disk of this radius (pixels, Euclidean between pixel centres), so that parts
            thinner than twice the radius (a mug's handle seen edge-on) vanish and gaps and
            holes narrower than that (the handle's hole) fill. Applied after
            ``mask_offset_px``; the queries and ``OracleCrop.mask`` keep the true silhouette.

    Returns:
        An ``OracleCrop``.
    """
    if rotation is None and pose is None:
        R = random_rotations(1, rng)[0]
    elif pose is not None:
        R = np.asarray(pose.R_cam_obj, dtype=np.float64)
    else:
        R = np.asarray(rotation, dtype=np.float64)
    z = rng.uniform(400.0, 900.0)
    f = span * res * z / diameter  # the diameter spans about span x res pixels
    c = (res - 1) / 2.0
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    off = rng.uniform(-0.05, 0.05, size=2) * res
    center_cam = np.array([off[0] * z / f, off[1] * z / f, z])
    centroid = points.mean(axis=0)
    if pose is None:
        pose = Pose(R, center_cam - R @ centroid)
    else:  # keep the crop centred on the given pose (as a detector box would be)
        zc = float((pose.R_cam_obj @ centroid + pose.t_cam_obj)[2])
        f = span * res * zc / diameter
        cc = pose.R_cam_obj @ centroid + pose.t_cam_obj
        K = np.array([[f, 0.0, c - f * cc[0] / cc[2]], [0.0, f, c - f * cc[1] / cc[2]],
                      [0.0, 0.0, 1.0]])  # fmt: skip
    if render is None:
        img, mask, depth = point_render(points, normals, K, pose, res)
        coords = np.zeros((res, res, 3), dtype=np.float32)
        coords[mask] = normalize(points[img[mask]])
    else:
        coords, mask, depth = render(K, pose, res)
    e = key_fn(np.zeros((1, 3))).shape[1]
    queries = np.zeros((res, res, e), dtype=np.float32)
    queries[mask] = query_scale * key_fn(coords[mask])
    queries += rng.normal(0.0, noise * query_scale / np.sqrt(e), size=queries.shape).astype(
        np.float32
    )
    if band > 0 and mask.any():
        ys = np.nonzero(mask.any(axis=1))[0]
        hgt = max(1, int(band * (ys[-1] - ys[0] + 1)))
        y0 = int(rng.integers(ys[0], max(ys[0] + 1, ys[-1] - hgt + 1)))
        std = 1.0 if band_noise is None else band_noise
        queries[y0 : y0 + hgt] = rng.normal(0.0, std, size=(hgt, res, e)).astype(np.float32)
    seen = mask.copy()
    if mask_offset_px > 0:
        seen = scipy.ndimage.distance_transform_edt(~mask) <= mask_offset_px
    elif mask_offset_px < 0:
        seen = scipy.ndimage.distance_transform_edt(mask) > -mask_offset_px
    if mask_smooth_px > 0:
        seen = smooth_mask(seen, mask_smooth_px)
    if band > 0 and band_visible and mask.any():
        seen[y0 : y0 + hgt] = False
    mask_logits = np.where(seen, mask_logit, -mask_logit).astype(np.float32)
    if truncate > 0 and mask.any():
        xs = np.nonzero(mask.any(axis=0))[0]
        x_cut = int(round(xs[-1] + 1 - truncate * (xs[-1] - xs[0] + 1)))
        x_cut = min(max(x_cut, 1), res)
        queries[:, x_cut:] = rng.normal(
            0.0, noise * query_scale / np.sqrt(e), size=(res, res - x_cut, e)
        ).astype(np.float32)
        mask_logits[:, x_cut:] = -mask_logit
    if mask_blur > 0:
        mask_logits = scipy.ndimage.gaussian_filter(
            mask_logits, mask_blur, mode="nearest"
        ).astype(np.float32)
    depth = depth.astype(np.float32)
    valid = None
    if truncate > 0 and mask.any():
        valid = np.ones((res, res), dtype=bool)
        valid[:, x_cut:] = False
    obs_depth = None
    if depth_noise is not None:
        obs_depth = depth * (1.0 + depth_noise * rng.standard_normal(depth.shape)).astype(
            np.float32
        )
        obs_depth[~mask] = 0.0
        if depth_dropout > 0:
            obs_depth[rng.random(depth.shape) < depth_dropout] = 0.0
        if truncate > 0 and mask.any():
            obs_depth[:, x_cut:] = 0.0
    obs = CropObservation(mask_logits, queries, K, depth=obs_depth, valid=valid)
    return OracleCrop(obs=obs, pose=pose, mask=mask, depth=depth)


def multipart_object(obj_id: int = 101) -> ObjectModel:
    """A mesh of overlapping primitives (box, cylinder, sphere) that are not merged.

    Each primitive keeps its faces inside the others, so surface samples include interior
    points that are never visible (as in meshes built by concatenating parts).

    Returns:
        An ``ObjectModel`` in millimetres (diameter about 150 mm).
    """
    import trimesh

    box = trimesh.creation.box(extents=(90.0, 60.0, 50.0))
    cyl = trimesh.creation.cylinder(radius=18.0, height=110.0, sections=48)
    cyl.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    cyl.apply_translation((20.0, 10.0, 20.0))
    sph = trimesh.creation.icosphere(subdivisions=3, radius=28.0)
    sph.apply_translation((-35.0, -20.0, 25.0))
    mesh = trimesh.util.concatenate([box, cyl, sph])
    return make_object(mesh, obj_id, name="multipart")


def plate_object(obj_id: int = 102, thickness: float = 4.0) -> ObjectModel:
    """A thin flat plate 120 x 80 x ``thickness`` mm with a notch (no symmetry).

    Returns:
        An ``ObjectModel`` in millimetres.
    """
    import trimesh

    plate = trimesh.creation.box(extents=(120.0, 80.0, thickness))
    tab = trimesh.creation.box(extents=(30.0, 20.0, thickness))
    tab.apply_translation((45.0, 45.0, 0.0))
    mesh = trimesh.util.concatenate([plate, tab])
    return make_object(mesh, obj_id, name="plate")


def oracle_surface(
    points: np.ndarray, normals: np.ndarray, diameter: float, key_fn: KeyFn, normalize
) -> ObjectSurface:
    """The ``ObjectSurface`` matching :func:`make_oracle_crop`'s key function."""
    return ObjectSurface(
        points=np.asarray(points, dtype=np.float32),
        normals=np.asarray(normals, dtype=np.float32),
        keys=key_fn(normalize(points)),
        diameter=diameter,
    )
