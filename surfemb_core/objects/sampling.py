"""Surface samples of an object: even (Poisson-disk) for inference, uniform for training.

Even samples follow the authors' recipe (blue-noise samples with the normal of the face each lies
on) without their interior-face removal step: every face of the mesh can receive samples.
They are computed with point_cloud_utils' Poisson-disk sampler and cached on disk, keyed by the
mesh hash, the number of samples, the seed and the method version, in ``$SURFEMB_CACHE`` or
``~/.cache/surfemb`` (``samples/`` below it).

Evenness is measured as the coefficient of variation (std / mean) of nearest-neighbour distances,
``nn_distance_cv``: about 0.06 for these samples at 75,000 points, about 0.5 for uniform ones.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from surfemb_core.errors import ConfigError
from surfemb_core.io import atomic_open
from surfemb_core.objects.model import ObjectModel

log = logging.getLogger(__name__)

METHOD_VERSION = 1
# pcu's Poisson-disk sampler returns about 1.43x the requested count on closed meshes; the
# request is scaled by this first guess and corrected from the measured ratio.
_PCU_COUNT_RATIO = 1.433
COUNT_TOLERANCE = 0.03
_MAX_TRIES = 4


@dataclass(frozen=True, eq=False)
class SurfaceSamples:
    """Points on an object's surface.

    Attributes:
        points: (M, 3) float32 mm, object frame.
        normals: (M, 3) float32 unit outward normals of the faces the points lie on.
    """

    points: np.ndarray
    normals: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def default_cache_dir() -> Path:
    """``$SURFEMB_CACHE`` or ``~/.cache/surfemb`` (not created here)."""
    env = os.environ.get("SURFEMB_CACHE")
    return Path(env).expanduser() if env else Path.home() / ".cache" / "surfemb"


def nn_distance_cv(points: np.ndarray) -> float:
    """Coefficient of variation (std / mean) of each point's distance to its nearest neighbour.

    Args:
        points: (M, 3) points, M >= 2.
    """
    from scipy.spatial import cKDTree

    p = np.asarray(points, dtype=np.float64)
    d, _ = cKDTree(p).query(p, k=2)
    d = d[:, 1]
    return float(d.std() / d.mean())


def _points_from_barycentric(obj: ObjectModel, fid: np.ndarray, bc: np.ndarray) -> SurfaceSamples:
    tri = np.asarray(obj.mesh.triangles, dtype=np.float64)[fid]  # (M, 3, 3)
    pts = np.einsum("mk,mkd->md", bc, tri)
    normals = np.asarray(obj.mesh.face_normals, dtype=np.float64)[fid]
    return SurfaceSamples(points=pts.astype(np.float32), normals=normals.astype(np.float32))


def _poisson_disk(obj: ObjectModel, n: int, seed: int) -> SurfaceSamples:
    """Poisson-disk samples, count within ``COUNT_TOLERANCE`` of n where the sampler allows."""
    import point_cloud_utils as pcu

    v = np.ascontiguousarray(obj.mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(obj.mesh.faces, dtype=np.int32)
    request = max(int(round(n / _PCU_COUNT_RATIO)), 1)
    best = None
    for _ in range(_MAX_TRIES):
        # random_seed 0 means "from the clock" in pcu: shift by one to stay deterministic
        fid, bc = pcu.sample_mesh_poisson_disk(v, f, request, random_seed=int(seed) + 1)
        fid = np.asarray(fid)
        m = len(fid)
        if m == 0:
            request *= 2
            continue
        if best is None or abs(m - n) < abs(len(best[0]) - n):
            best = (fid, np.asarray(bc, dtype=np.float64))
        if abs(m - n) <= COUNT_TOLERANCE * n:
            break
        request = max(int(round(request * n / m)), 1)
    if best is None:
        raise ConfigError(f"Poisson-disk sampling of object {obj.obj_id} returned no points")
    if abs(len(best[0]) - n) > COUNT_TOLERANCE * n:
        log.warning("object %d: %d even samples instead of %d", obj.obj_id, len(best[0]), n)
    return _points_from_barycentric(obj, *best)


def _cache_path(cache_dir: Path, obj: ObjectModel, n: int, seed: int) -> Path:
    return cache_dir / "samples" / f"{obj.mesh_hash}_n{n}_s{seed}_v{METHOD_VERSION}.npz"


def _load_cached(path: Path) -> SurfaceSamples | None:
    if not path.is_file():
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            pts, nrm = z["points"], z["normals"]
    except (OSError, ValueError, KeyError) as e:
        log.warning("ignoring unreadable sample cache %s (%s)", path, e)
        return None
    if pts.ndim != 2 or pts.shape[1] != 3 or nrm.shape != pts.shape:
        log.warning("ignoring sample cache %s with shapes %s %s", path, pts.shape, nrm.shape)
        return None
    return SurfaceSamples(points=pts.astype(np.float32), normals=nrm.astype(np.float32))


def _save_atomic(path: Path, samples: SurfaceSamples) -> None:
    with atomic_open(path, "wb") as fh:
        np.savez(fh, points=samples.points, normals=samples.normals)


def even_surface_samples(
    obj: ObjectModel,
    n: int = 75_000,
    cache_dir: str | Path | None = None,
    seed: int = 0,
    use_cache: bool = True,
) -> SurfaceSamples:
    """About n evenly spaced (Poisson-disk) surface samples with face normals, cached on disk.

    The count M is within 3 % of n (the sampler cannot hit n exactly). The first call for a mesh
    takes seconds (about 5-10 s at 75,000 points on a CPU); later calls read the cache.

    Args:
        obj: the object model.
        n: number of samples wanted, > 0.
        cache_dir: cache root (default ``$SURFEMB_CACHE`` or ``~/.cache/surfemb``).
        seed: sampler seed (same seed and mesh, same samples).
        use_cache: read and write the on-disk cache.

    Returns:
        SurfaceSamples with points (M, 3) float32 mm and normals (M, 3) float32.

    Raises:
        ConfigError: n <= 0.
    """
    if int(n) <= 0:
        raise ConfigError(f"n must be > 0, got {n}")
    n = int(n)
    path = _cache_path(Path(cache_dir) if cache_dir else default_cache_dir(), obj, n, seed)
    if use_cache:
        cached = _load_cached(path)
        if cached is not None:
            log.debug("sample cache hit: %s", path)
            return cached
    samples = _poisson_disk(obj, n, seed)
    if use_cache:
        try:
            _save_atomic(path, samples)
        except OSError as e:
            log.warning("could not write sample cache %s (%s)", path, e)
    return samples


def uniform_surface_samples(obj: ObjectModel, n: int, rng: np.random.Generator) -> SurfaceSamples:
    """n surface samples, uniform by area (training negatives), with face normals.

    Args:
        obj: the object model.
        n: number of samples, >= 0.
        rng: the random generator to draw from.

    Returns:
        SurfaceSamples with points (n, 3) float32 mm and normals (n, 3) float32.
    """
    if int(n) < 0:
        raise ConfigError(f"n must be >= 0, got {n}")
    cum = _area_cdf(obj)
    fid = np.searchsorted(cum, rng.random(int(n)) * cum[-1], side="right")
    fid = np.minimum(fid, len(cum) - 1)
    r1 = np.sqrt(rng.random(int(n)))
    r2 = rng.random(int(n))
    bc = np.stack([1.0 - r1, r1 * (1.0 - r2), r1 * r2], axis=1)
    return _points_from_barycentric(obj, fid, bc)


def _area_cdf(obj: ObjectModel) -> np.ndarray:
    """Cumulative face areas (F,) float64 mm^2, from trimesh's cached face areas."""
    return np.cumsum(np.asarray(obj.mesh.area_faces, dtype=np.float64))
