"""Generator options closer to real photographs: shadows, support plane, sensor effects."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from surfemb_core.data.synth.backgrounds import EXTRA_KINDS, random_background, texture
from surfemb_core.data.synth.config import OPTIONAL_FIELDS, SynthConfig
from surfemb_core.data.synth.sensor import apply_sensor_effects
from surfemb_core.errors import ConfigError, ShapeError
from surfemb_core.geometry.pose import Pose


def _sphere_over_plane(shadow_light):
    from surfemb_core.objects.model import make_object
    from surfemb_core.render import Light, Material, SceneObject, SceneSpec

    sphere = make_object(trimesh.creation.icosphere(3, 40.0), 1)
    plane = make_object(trimesh.Trimesh(
        vertices=[[-500, -500, 0], [500, -500, 0], [500, 500, 0], [-500, 500, 0]],
        faces=[[0, 1, 2], [0, 2, 3]], process=False), 2)
    objs = [SceneObject(sphere, Pose(np.eye(3), np.array([0.0, 0.0, 700.0])),
                        Material(base_color=[0.8, 0.2, 0.2])),
            # a wall behind the sphere facing the camera (normal -z)
            SceneObject(plane, Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 800.0])),
                        Material(base_color=[1, 1, 1], specular=0.0), casts_shadow=False)]
    light = Light(position=np.array([300.0, -300.0, 0.0]), intensity=1.0)
    return SceneSpec(objects=objs, lights=[light], ambient=[0.1] * 3, shadow_light=shadow_light)


def test_shadow_mapping_darkens_the_wall_behind_the_sphere_only():
    from surfemb_core.render import get_renderer

    K = np.array([[500.0, 0, 159.5], [0, 500, 119.5], [0, 0, 1]])
    r = get_renderer()
    lit = r.render_scene(_sphere_over_plane(None), K, 320, 240)
    shad = r.render_scene(_sphere_over_plane(0), K, 320, 240)
    assert np.array_equal(lit.instance_ids, shad.instance_ids)  # geometry unchanged
    wall = lit.instance_ids == 1
    diff = lit.rgb.astype(int).sum(-1) - shad.rgb.astype(int).sum(-1)
    dark = wall & (diff > 60)
    # The light is up-right of the camera (x > 0, y < 0): the shadow falls down-left of the
    # sphere, on the wall, and covers about the sphere's own area.
    ys, xs = np.nonzero(dark)
    sphere = lit.instance_ids == 0
    assert 0.3 * sphere.sum() < dark.sum() < 3 * sphere.sum()
    sy, sx = np.nonzero(sphere)
    assert xs.mean() < sx.mean() and ys.mean() > sy.mean()
    assert np.abs(diff[sphere]).max() <= 3  # the lit side of the sphere is not shadowed
    assert (diff[wall] >= -1).all()  # shadows only darken


def test_shadow_light_index_is_checked():
    with pytest.raises(ConfigError):
        _sphere_over_plane(1)


@pytest.fixture(scope="module")
def demo_objects():
    from surfemb_core.demo import default_objects_dir
    from surfemb_core.objects.model import load_bop_models

    return load_bop_models(default_objects_dir())


def test_tabletop_objects_rest_on_the_plane(demo_objects):
    from surfemb_core.data.synth.scene_sampler import image_rng, sample_intrinsics
    from surfemb_core.data.synth.tabletop import sample_tabletop

    cfg = SynthConfig(seed=5, support_plane=True)
    objs = [demo_objects[i] for i in (1, 2, 3, 1, 3)]
    rest: dict = {}
    n_placed = 0
    for im in range(3):
        rng = image_rng(cfg.seed, 0, im)
        K = sample_intrinsics(rng, cfg)
        table = sample_tabletop(rng, objs, K, cfg, rest)
        n = table.normal
        assert float(n @ (-table.p0)) > 0  # the camera is above the plane
        for obj, pose in zip(objs, table.poses):
            if pose is None:
                continue
            n_placed += 1
            v = pose.transform(np.asarray(obj.mesh.vertices, np.float64))
            height = (v - table.p0) @ n
            assert height.min() == pytest.approx(0.0, abs=0.5)  # touches the plane
            c = pose.R_cam_obj @ obj.center + pose.t_cam_obj
            assert c[2] > obj.radius  # in front of the camera
    assert n_placed >= 8
    # stable poses are cached per mesh
    assert len(rest) == 3


def test_realism_options_keep_ground_truth_consistent_and_effects_change_only_pixels(
        demo_objects):
    from surfemb_core.data.synth.generator import SynthGenerator

    base = SynthConfig(seed=2, width=160, height=120, targets_per_image=(3, 4),
                       distractors_per_image=(1, 1), n_primitives=2, support_plane=True,
                       shadows=True, extra_backgrounds=True)
    plain = SynthGenerator(demo_objects, base).render(0, 1)
    noisy = SynthGenerator(demo_objects, SynthConfig(**{**base.__dict__, "sensor_effects": 1.0})
                           ).render(0, 1)
    assert len(plain.gt) >= 1
    for a, b in zip(plain.gt, noisy.gt):  # the same scene
        assert np.array_equal(a.pose.t_cam_obj, b.pose.t_cam_obj)
    assert np.array_equal(plain.masks, noisy.masks)
    assert np.array_equal(plain.depth, noisy.depth)
    assert not np.array_equal(plain.rgb, noisy.rgb)
    assert (plain.masks_visib <= plain.masks).all()
    # the plane has depth behind the objects, and is no target
    assert (plain.depth > 0).mean() > 0.3
    n_obj = plain.instance_ids.max()
    assert len(plain.gt) <= n_obj


def test_sensor_effects():
    rng = np.random.default_rng(0)
    img = (np.random.default_rng(1).random((60, 80, 3)) * 255).astype(np.uint8)
    assert apply_sensor_effects(img, rng, 0.0) is img
    a = apply_sensor_effects(img, np.random.default_rng(3), 1.0)
    b = apply_sensor_effects(img, np.random.default_rng(3), 1.0)
    assert a.shape == img.shape and a.dtype == np.uint8
    assert np.array_equal(a, b)  # seeded
    assert np.abs(a.astype(int) - img).mean() > 2
    with pytest.raises(ShapeError):
        apply_sensor_effects(img[..., 0], rng, 0.5)
    with pytest.raises(ConfigError):
        apply_sensor_effects(img, rng, 1.5)


@pytest.mark.parametrize("kind", EXTRA_KINDS)
def test_extra_background_kinds(kind):
    t = texture(np.random.default_rng(0), 40, 50, kind)
    assert t.shape == (40, 50, 3) and np.isfinite(t).all()
    assert t.min() >= -1e-6 and t.max() <= 1 + 1e-6
    assert t.std() > 0.005 or kind == "blobs"
    bg = random_background(np.random.default_rng(0), 40, 50, EXTRA_KINDS)
    assert bg.shape == (40, 50, 3) and bg.dtype == np.uint8


def test_saved_config_lists_the_options_only_when_used():
    d = SynthConfig().to_dict()
    assert not set(OPTIONAL_FIELDS) & set(d)  # older data sets still match
    cfg = SynthConfig(shadows=True, support_plane=True, plane_elevation_deg=(30, 60),
                      sensor_effects=0.3, extra_backgrounds=True)
    d = cfg.to_dict()
    assert set(OPTIONAL_FIELDS) <= set(d)
    assert SynthConfig.from_dict(d) == cfg
    with pytest.raises(ConfigError):
        SynthConfig(sensor_effects=2.0)
    with pytest.raises(ConfigError):
        SynthConfig(plane_elevation_deg=(60, 30))



def test_cli_flags_reach_the_config(tmp_path):
    """`surfemb synth --realistic` (and each flag alone) sets the generator's options."""
    import argparse
    import json

    from surfemb_core.cli.synth import add_arguments, synth_config

    p = argparse.ArgumentParser()
    add_arguments(p)
    base = ["--out", str(tmp_path), "--images", "1"]
    assert synth_config(p.parse_args(base)) == SynthConfig()
    cfg = synth_config(p.parse_args(base + ["--realistic"]))
    assert cfg.shadows and cfg.support_plane and cfg.extra_backgrounds
    assert cfg.sensor_effects == 0.5
    cfg = synth_config(p.parse_args(base + ["--sensor-effects", "0.2", "--shadows"]))
    assert cfg == SynthConfig(sensor_effects=0.2, shadows=True)
    (tmp_path / "c.json").write_text(json.dumps({"support_plane": True}))
    cfg = synth_config(p.parse_args(base + ["--config", str(tmp_path / "c.json")]))
    assert cfg == SynthConfig(support_plane=True)
