"""Surface sampling: evenness at 75,000 points, on-surface, normals, disk cache, uniform.

The 75,000-point set is the mug's (seed 0) in the session's cache (``SURFEMB_CACHE``, set by
test/conftest.py): the same set the estimator's full-size test asks for, which then reads it from
the cache instead of sampling it a second time (about 15 s of the suite).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import point_cloud_utils as pcu
import pytest

from surfemb_core.errors import ConfigError
from surfemb_core.objects import (
    default_cache_dir,
    even_surface_samples,
    load_object,
    nn_distance_cv,
    uniform_surface_samples,
)
from surfemb_core.objects import sampling as sampling_mod

ASSETS = Path(__file__).resolve().parents[3] / "surfemb_core" / "assets" / "objects"


@pytest.fixture(scope="module")
def can():
    return load_object(ASSETS / "obj_000003.ply", 3)


@pytest.fixture(scope="module")
def mug():
    return load_object(ASSETS / "obj_000001.ply", 1)


@pytest.fixture(scope="module")
def even75k(mug):
    # the session's cache: another test file's 75,000 samples of the mug are these (see above)
    return default_cache_dir(), even_surface_samples(mug, 75_000, seed=0)


def _on_surface_distance(obj, pts):
    v = np.ascontiguousarray(obj.mesh.vertices, dtype=np.float64)
    f = np.ascontiguousarray(obj.mesh.faces, dtype=np.int32)
    d, _, _ = pcu.closest_points_on_mesh(np.ascontiguousarray(pts, dtype=np.float64), v, f)
    return np.abs(np.asarray(d))


def test_even_samples_evenness_at_75k(mug, even75k):
    _, s = even75k
    assert abs(len(s) - 75_000) <= 0.03 * 75_000
    assert s.points.dtype == np.float32 and s.normals.shape == s.points.shape
    cv = nn_distance_cv(s.points)
    assert cv <= 0.10, cv  # about 0.06
    # the same measure on uniform samples is far worse (the measure has teeth): about 0.52
    u = uniform_surface_samples(mug, len(s), np.random.default_rng(0))
    assert nn_distance_cv(u.points) > 0.3


def test_even_samples_lie_on_surface_with_unit_normals(mug, even75k):
    _, s = even75k
    idx = np.random.default_rng(1).choice(len(s), 500, replace=False)
    assert _on_surface_distance(mug, s.points[idx]).max() < 1e-3
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)


def test_even_sample_normals_point_outward(can):
    # the can is convex around its centre: outward normals point away from it (the normals come
    # from the faces the same way at any n; 3,000 samples take well under a second)
    s = even_surface_samples(can, 3_000, seed=0)
    assert _on_surface_distance(can, s.points[:500]).max() < 1e-3
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0, atol=1e-5)
    assert np.all(np.einsum("ij,ij->i", s.points - can.center, s.normals) > 0)


def test_cache_hit_on_second_load(mug, even75k, monkeypatch, tmp_path):
    shared, first = even75k
    files = list((shared / "samples").glob(f"{mug.mesh_hash}_n75000_s0_*.npz"))
    assert len(files) == 1
    # the checks below in a cache of this test's own, holding only the 75,000-point file (other
    # tests write other sample sets into the shared cache)
    cache = tmp_path / "cache"
    (cache / "samples").mkdir(parents=True)
    shutil.copy2(files[0], cache / "samples" / files[0].name)

    def boom(*a, **k):
        raise AssertionError("sampler called although the cache holds the samples")

    monkeypatch.setattr(sampling_mod, "_poisson_disk", boom)
    second = even_surface_samples(mug, 75_000, cache_dir=cache, seed=0)
    assert np.array_equal(first.points, second.points)
    assert np.array_equal(first.normals, second.normals)
    # another n is another key: the sampler would run
    with pytest.raises(AssertionError, match="sampler called"):
        even_surface_samples(mug, 1000, cache_dir=cache, seed=0)
    assert [p.name for p in (cache / "samples").iterdir()] == [files[0].name]


def test_cache_dir_from_environment(can, tmp_path, monkeypatch):
    monkeypatch.setenv("SURFEMB_CACHE", str(tmp_path / "envcache"))
    calls = []
    real = sampling_mod._poisson_disk

    def counting(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(sampling_mod, "_poisson_disk", counting)
    a = even_surface_samples(can, 2000)
    b = even_surface_samples(can, 2000)
    assert len(calls) == 1 and np.array_equal(a.points, b.points)
    # one file, and no temporary file left beside it
    assert [p.name for p in (tmp_path / "envcache" / "samples").iterdir()] == [
        sampling_mod._cache_path(tmp_path / "envcache", can, 2000, 0).name]
    assert list((tmp_path / "envcache" / "samples").glob("*_n2000_*.npz"))
    # a corrupt cache file is ignored and rewritten
    f = next((tmp_path / "envcache" / "samples").glob("*.npz"))
    f.write_bytes(b"garbage")
    c = even_surface_samples(can, 2000)
    assert len(calls) == 2 and np.array_equal(a.points, c.points)  # same seed, same samples


def test_uniform_samples(can):
    rng = np.random.default_rng(3)
    s = uniform_surface_samples(can, 4000, rng)
    assert s.points.shape == (4000, 3) and s.normals.shape == (4000, 3)
    assert _on_surface_distance(can, s.points[:300]).max() < 1e-3
    # area weighting: the fraction on the two caps matches their share of the area
    cap = np.abs(np.abs(s.points[:, 2]) - 50.0) < 1e-3
    r, h = 33.0, 100.0
    cap_share = 2 * np.pi * r**2 / (2 * np.pi * r**2 + 2 * np.pi * r * h)
    assert cap.mean() == pytest.approx(cap_share, abs=0.03)
    again = uniform_surface_samples(can, 4000, np.random.default_rng(3))
    assert np.array_equal(s.points, again.points)
    with pytest.raises(ConfigError):
        even_surface_samples(can, 0)


def test_the_suite_never_writes_the_home_cache(tmp_path_factory):
    """test/conftest.py points SURFEMB_CACHE at the session's temporary folder (under
    pytest-xdist: the run's, which holds every worker's)."""
    from surfemb_core.objects import default_cache_dir

    base = tmp_path_factory.getbasetemp().resolve()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    assert default_cache_dir().resolve().is_relative_to(base)
    assert not default_cache_dir().resolve().is_relative_to(Path.home() / ".cache")
