"""Random cameras, poses, lights and materials of one synthetic image.

Pose model ("floating cluster"): every instance floats freely in front of the camera. The image
gets one cluster centre, uniform in the middle 60 % of the image; each instance's bounding-sphere
centre projects to a pixel drawn from a normal distribution around it (std
``cluster_spread * height``, clipped to the image, so every instance is at least partly in
view). Its distance follows from a projected diameter drawn uniformly in
``size_range * height``: ``z = fx * diameter / size``. Rotations are uniform on SO(3), so all
views of the view sphere are equally likely. Because instances share image positions at
different depths they occlude each other heavily; bounding spheres may overlap by at most
``max_sphere_overlap`` of the sum of their radii (a draw that overlaps more is redrawn, up to 30
times, after which the instance is dropped), which limits interpenetration without a physics
simulation. There is no supporting plane, gravity or contact between objects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from surfemb_core.data.synth.config import SynthConfig
from surfemb_core.geometry.pose import Pose
from surfemb_core.geometry.rotations import random_rotations

#: Redraws of an instance whose bounding sphere overlaps an already placed one too much.
MAX_PLACEMENT_TRIES = 30
#: Nearest allowed distance (mm) between the camera and an instance's bounding sphere.
NEAR_MM = 20.0


def image_rng(seed: int, scene_id: int, im_id: int) -> np.random.Generator:
    """The generator of image ``(scene_id, im_id)`` in data set ``seed`` (independent streams)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(scene_id), int(im_id)]))


def sample_intrinsics(rng: np.random.Generator, cfg: SynthConfig) -> np.ndarray:
    """A pinhole K around typical sensors.

    Returns:
        (3, 3) float64 K: fx ~ U(fx_range), fy = fx (1 + U(+-fy_jitter)), principal point at the
        image centre ``((W - 1) / 2, (H - 1) / 2)`` plus U(+-pp_jitter) px, no skew.
    """
    fx = rng.uniform(*cfg.fx_range)
    fy = fx * (1.0 + rng.uniform(-cfg.fy_jitter, cfg.fy_jitter))
    cx = (cfg.width - 1) / 2.0 + rng.uniform(-cfg.pp_jitter, cfg.pp_jitter)
    cy = (cfg.height - 1) / 2.0 + rng.uniform(-cfg.pp_jitter, cfg.pp_jitter)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def sample_poses(rng: np.random.Generator, centers: np.ndarray, radii: np.ndarray,
                 diameters: np.ndarray, K: np.ndarray, cfg: SynthConfig) -> list[Pose | None]:
    """Poses of instances floating in a cluster in front of the camera (see module docstring).

    Args:
        rng: the image's generator.
        centers: (N, 3) mm bounding-sphere centres in each instance's object frame.
        radii: (N,) mm bounding-sphere radii.
        diameters: (N,) mm object diameters (sets the distance from the projected size).
        K: (3, 3) intrinsics.
        cfg: the generator's config.

    Returns:
        N poses, ``None`` for an instance that could not be placed without too much overlap.
    """
    W, H = cfg.width, cfg.height
    fx = K[0, 0]
    K_inv = np.linalg.inv(K)
    cluster = np.array([rng.uniform(0.2, 0.8) * (W - 1), rng.uniform(0.2, 0.8) * (H - 1)])
    spread = cfg.cluster_spread * H
    placed_c: list[np.ndarray] = []
    placed_r: list[float] = []
    poses: list[Pose | None] = []
    for i in range(len(radii)):
        R = random_rotations(1, rng)[0]
        pose = None
        for _ in range(MAX_PLACEMENT_TRIES):
            uv = cluster + rng.standard_normal(2) * spread
            uv = np.clip(uv, [0.0, 0.0], [W - 1.0, H - 1.0])
            size_px = rng.uniform(*cfg.size_range) * H
            z = max(fx * float(diameters[i]) / size_px, float(radii[i]) + NEAR_MM)
            c_cam = z * (K_inv @ np.array([uv[0], uv[1], 1.0]))
            limit = (1.0 - cfg.max_sphere_overlap) * (np.asarray(placed_r) + radii[i])
            if placed_c and np.any(np.linalg.norm(np.asarray(placed_c) - c_cam, axis=1) < limit):
                continue
            placed_c.append(c_cam)
            placed_r.append(float(radii[i]))
            pose = Pose(R, c_cam - R @ np.asarray(centers[i], dtype=np.float64))
            break
        poses.append(pose)
    return poses


@dataclass(frozen=True)
class LightDraw:
    """One point light, camera frame.

    Attributes:
        position: (3,) float64 mm, camera frame.
        color: (3,) float64 RGB in [0, 1].
        intensity: scalar multiplier.
    """

    position: np.ndarray
    color: np.ndarray
    intensity: float


@dataclass(frozen=True)
class MaterialDraw:
    """Surface appearance of one instance.

    Attributes:
        base_color: (3,) float64 RGB in [0, 1] (used when the mesh has no colours/texture).
        specular: specular weight in [0, 1].
        shininess: Phong exponent.
        use_texture: use the mesh's vertex colours / texture.
    """

    base_color: np.ndarray
    specular: float
    shininess: float
    use_texture: bool


def hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    """HSV in [0, 1]^3 -> (3,) float64 RGB in [0, 1]."""
    i = int(h * 6.0) % 6
    f = h * 6.0 - int(h * 6.0)
    p, q, t = v * (1 - s), v * (1 - f * s), v * (1 - (1 - f) * s)
    return np.array([(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i])


def sample_lights(rng: np.random.Generator, cfg: SynthConfig,
                  scene_center: np.ndarray) -> tuple[list[LightDraw], np.ndarray]:
    """Point lights around the camera side of the scene, plus ambient.

    Each light sits at ``scene_center + d * u`` with ``u`` a random direction on the half
    sphere facing the camera (negative z in the camera frame) and ``d`` from 0.5 to 2 times the
    scene's distance; colours are tinted white (saturation <= 0.3).

    Args:
        rng: the image's generator.
        cfg: config (``lights_per_image``, ``light_intensity``, ``ambient_range``).
        scene_center: (3,) mm camera-frame centre of the placed instances.

    Returns:
        (lights, ambient (3,) float64 RGB).
    """
    dist = max(float(np.linalg.norm(scene_center)), 100.0)
    n = int(rng.integers(cfg.lights_per_image[0], cfg.lights_per_image[1] + 1))
    lights = []
    for _ in range(n):
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        u[2] = -abs(u[2])
        pos = scene_center + rng.uniform(0.5, 2.0) * dist * u
        color = hsv_to_rgb(rng.uniform(), rng.uniform(0.0, 0.3), 1.0)
        lights.append(LightDraw(pos, color, float(rng.uniform(*cfg.light_intensity))))
    ambient = rng.uniform(*cfg.ambient_range) * hsv_to_rgb(rng.uniform(), rng.uniform(0, 0.2), 1.0)
    return lights, ambient


def sample_material(rng: np.random.Generator, cfg: SynthConfig, has_color: bool) -> MaterialDraw:
    """A random material: random base colour, specular weight and log-uniform shininess.

    Meshes with vertex colours or a texture use them (``use_texture``); the base colour is drawn
    anyway so that the random stream does not depend on the mesh.
    """
    base = hsv_to_rgb(rng.uniform(), rng.uniform(0.0, 1.0), rng.uniform(0.15, 1.0))
    spec = float(rng.uniform(*cfg.specular_range))
    lo, hi = np.log(cfg.shininess_range[0]), np.log(cfg.shininess_range[1])
    shininess = float(np.exp(rng.uniform(lo, hi)))
    return MaterialDraw(base, spec, shininess, bool(has_color))


def sample_counts(rng: np.random.Generator, cfg: SynthConfig) -> tuple[int, int]:
    """(number of target instances, number of distractor instances) of one image."""
    n_t = int(rng.integers(cfg.targets_per_image[0], cfg.targets_per_image[1] + 1))
    n_d = int(rng.integers(cfg.distractors_per_image[0], cfg.distractors_per_image[1] + 1))
    return n_t, n_d


def choose(rng: np.random.Generator, items: Sequence, n: int) -> list:
    """n draws with replacement (repeats allowed) from ``items``."""
    if n == 0 or not items:
        return []
    return [items[int(i)] for i in rng.integers(0, len(items), size=n)]
