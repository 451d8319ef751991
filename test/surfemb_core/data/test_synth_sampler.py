"""Scene sampling, backgrounds, primitives and config of the synthetic generator (no GL)."""

from __future__ import annotations

import numpy as np
import pytest

from surfemb_core.data.synth import scene_sampler as ss
from surfemb_core.data.synth.backgrounds import KINDS, random_background, texture
from surfemb_core.data.synth.config import SynthConfig
from surfemb_core.data.synth.distractors import PRIMITIVE_ID_BASE, primitive_pool
from surfemb_core.errors import ConfigError


def test_config_validation_and_roundtrip():
    cfg = SynthConfig(seed=3, targets_per_image=[2, 4])
    assert cfg.targets_per_image == (2, 4)
    assert SynthConfig.from_dict(cfg.to_dict()) == cfg
    for bad in (dict(targets_per_image=(5, 2)), dict(fx_range=(0.0, 10.0)), dict(width=0),
                dict(depth_scale=0.0), dict(jpg_quality=101), dict(specular_range=(0.0, 2.0)),
                dict(seed=-1), dict(lights_per_image=(1, 9))):
        with pytest.raises(ConfigError):
            SynthConfig(**bad)
    with pytest.raises(ConfigError, match="unknown"):
        SynthConfig.from_dict({"nope": 1})


def test_image_rng_independent_and_reproducible():
    a = ss.image_rng(0, 1, 2).random(4)
    assert np.array_equal(a, ss.image_rng(0, 1, 2).random(4))
    for other in ((0, 1, 3), (0, 2, 2), (1, 1, 2)):
        assert not np.allclose(a, ss.image_rng(*other).random(4))


def test_intrinsics_in_range():
    cfg = SynthConfig()
    rng = np.random.default_rng(0)
    Ks = np.array([ss.sample_intrinsics(rng, cfg) for _ in range(500)])
    assert Ks[:, 0, 0].min() >= 500 and Ks[:, 0, 0].max() <= 650
    assert np.all(np.abs(Ks[:, 1, 1] / Ks[:, 0, 0] - 1) <= cfg.fy_jitter + 1e-12)
    assert np.all(np.abs(Ks[:, 0, 2] - 319.5) <= cfg.pp_jitter)
    assert np.all(np.abs(Ks[:, 1, 2] - 239.5) <= cfg.pp_jitter)
    assert Ks[:, 0, 2].std() > 5  # jitter is really applied
    assert np.all(Ks[:, 0, 1] == 0) and np.all(Ks[:, 2] == [0, 0, 1])


def test_poses_use_the_shared_uniform_rotation_draw():
    """Rotations come from ``geometry.random_rotations`` (its uniformity is tested there)."""
    from surfemb_core.geometry.rotations import random_rotations

    cfg = SynthConfig()
    K = ss.sample_intrinsics(np.random.default_rng(0), cfg)
    poses = ss.sample_poses(np.random.default_rng(3), np.zeros((1, 3)), np.array([40.0]),
                            np.array([80.0]), K, cfg)
    rng = np.random.default_rng(3)
    rng.uniform(size=2)                                   # the cluster centre comes first
    np.testing.assert_array_equal(poses[0].R_cam_obj, random_rotations(1, rng)[0])


def test_poses_in_view_with_sizes_and_limited_overlap():
    cfg = SynthConfig()
    rng = np.random.default_rng(2)
    n_placed = 0
    for _ in range(50):
        K = ss.sample_intrinsics(rng, cfg)
        n = 10
        centers = rng.normal(0, 10, (n, 3))
        radii = rng.uniform(30, 100, n)
        diams = 2 * radii
        poses = ss.sample_poses(rng, centers, radii, diams, K, cfg)
        cs, rs = [], []
        for p, c, r, d in zip(poses, centers, radii, diams):
            if p is None:
                continue
            n_placed += 1
            c_cam = p.R_cam_obj @ c + p.t_cam_obj
            assert c_cam[2] - r > 0
            uv = K @ c_cam
            uv = uv[:2] / uv[2]
            assert -1e-6 <= uv[0] <= cfg.width - 1 + 1e-6
            assert -1e-6 <= uv[1] <= cfg.height - 1 + 1e-6
            size = K[0, 0] * d / c_cam[2] / cfg.height
            assert cfg.size_range[0] - 1e-9 <= size <= cfg.size_range[1] + 1e-9
            cs.append(c_cam)
            rs.append(r)
        cs, rs = np.array(cs), np.array(rs)
        for i in range(len(cs)):
            for j in range(i):
                dist = np.linalg.norm(cs[i] - cs[j])
                assert dist >= (1 - cfg.max_sphere_overlap) * (rs[i] + rs[j]) - 1e-9
    assert n_placed > 0.8 * 500  # almost every instance finds a place


def test_lights_materials_counts():
    cfg = SynthConfig()
    rng = np.random.default_rng(3)
    c = np.array([0.0, 0.0, 800.0])
    counts = set()
    for _ in range(200):
        lights, amb = ss.sample_lights(rng, cfg, c)
        counts.add(len(lights))
        assert cfg.lights_per_image[0] <= len(lights) <= cfg.lights_per_image[1]
        for li in lights:
            assert li.position[2] <= c[2] + 1e-9  # on the camera side of the scene
            assert np.all((li.color >= 0) & (li.color <= 1)) and li.color.max() == pytest.approx(1)
            assert cfg.light_intensity[0] <= li.intensity <= cfg.light_intensity[1]
        assert np.all((amb >= 0) & (amb <= cfg.ambient_range[1] + 1e-9))
        m = ss.sample_material(rng, cfg, has_color=False)
        assert np.all((m.base_color >= 0) & (m.base_color <= 1)) and not m.use_texture
        assert cfg.shininess_range[0] <= m.shininess <= cfg.shininess_range[1]
        assert ss.sample_material(rng, cfg, has_color=True).use_texture
        n_t, n_d = ss.sample_counts(rng, cfg)
        assert cfg.targets_per_image[0] <= n_t <= cfg.targets_per_image[1]
    assert len(counts) == cfg.lights_per_image[1] - cfg.lights_per_image[0] + 1


def test_backgrounds_reproducible_and_varied():
    a = random_background(np.random.default_rng(5), 120, 160)
    b = random_background(np.random.default_rng(5), 120, 160)
    assert a.shape == (120, 160, 3) and a.dtype == np.uint8
    assert np.array_equal(a, b)
    means = [random_background(np.random.default_rng(s), 60, 80).mean() for s in range(20)]
    assert np.std(means) > 5  # not the same picture every time
    for kind in KINDS:
        t = texture(np.random.default_rng(0), 30, 40, kind)
        assert t.shape == (30, 40, 3) and t.min() >= 0 and t.max() <= 1


def test_primitive_pool_deterministic():
    p1 = primitive_pool(0, 6)
    p2 = primitive_pool(0, 6)
    assert [o.mesh_hash for o in p1] == [o.mesh_hash for o in p2]
    assert [o.obj_id for o in p1] == [PRIMITIVE_ID_BASE + k for k in range(6)]
    assert p1[0].mesh_hash != primitive_pool(1, 6)[0].mesh_hash
    assert all(o.radius > 0 and len(o.mesh.faces) > 0 for o in p1)
