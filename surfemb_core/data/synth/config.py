"""Configuration of the synthetic scene generator (``surfemb synth``).

Every random choice of the generator is bounded by a field of :class:`SynthConfig`; the config
is frozen, validated on construction and saved next to the data set so that a resumed run can
check that it continues the same data set.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from surfemb_core.errors import ConfigError


def _check_range(name: str, value: tuple[float, float], lo: float, hi: float) -> None:
    if len(value) != 2:
        raise ConfigError(f"SynthConfig.{name} must be a (min, max) pair, got {value!r}")
    a, b = value
    if not (lo <= a <= b <= hi):
        raise ConfigError(
            f"SynthConfig.{name} must satisfy {lo} <= min <= max <= {hi}, got {value!r}")


@dataclass(frozen=True)
class SynthConfig:
    """What the generator draws, and from which ranges.

    Attributes:
        seed: data-set seed; image ``(scene, im)`` uses ``numpy.random.default_rng((seed,
            scene, im))`` so any image can be regenerated on its own.
        width: image width, pixels.
        height: image height, pixels.
        images_per_scene: images per BOP scene folder (BOP's PBR sets use 1000).
        targets_per_image: (min, max) number of target instances (with repeats), inclusive.
        distractors_per_image: (min, max) number of distractor instances (non-target meshes
            and random primitives), inclusive.
        primitive_fraction: probability that a distractor is a random primitive rather than a
            non-target mesh (primitives only when no non-target mesh is given).
        n_primitives: size of the pool of random primitives built once from ``seed``.
        fx_range: (min, max) focal length, pixels; fy = fx * (1 + U(-fy_jitter, fy_jitter)).
        fy_jitter: relative fy/fx jitter.
        pp_jitter: principal point offset from the image centre, uniform in +-pp_jitter px.
        size_range: (min, max) projected object diameter as a fraction of the image height;
            sets each instance's distance from the camera.
        cluster_spread: standard deviation of instance image positions around the scene's
            cluster centre, as a fraction of the image height (small = heavy occlusion).
        max_sphere_overlap: two instances may not have their bounding spheres closer than
            ``(1 - max_sphere_overlap) * (r_i + r_j)`` (limits interpenetration).
        lights_per_image: (min, max) number of point lights, inclusive.
        light_intensity: (min, max) intensity of each light.
        ambient_range: (min, max) ambient intensity.
        specular_range: (min, max) specular weight of materials.
        shininess_range: (min, max) Phong exponent (drawn log-uniformly).
        depth_scale: mm per unit of the uint16 depth PNG (BOP's ``depth_scale``).
        jpg_quality: JPEG quality of rgb images.
        commit_every: images per atomic commit of a scene's JSON files.
        shadows: shadow mapping from the strongest light of each image (objects shadow each
            other and the support plane).
        support_plane: tabletop scenes: objects rest in stable poses on a random plane that
            shows the background texture (``data/synth/tabletop.py``), instead of floating.
        plane_elevation_deg: (min, max) angle between the optical axis and the support plane,
            degrees (90: looking straight down).
        sensor_effects: probability of each image-space camera effect (exposure, white
            balance, defocus, noise, JPEG; ``data/synth/sensor.py``); 0 = none.
        extra_backgrounds: draw backgrounds from more texture kinds (wood, tiles, blobs, weave).

    The last five fields are off by default, and a data set's saved config lists them only when
    they are not (so data sets made before they existed still resume).
    """

    seed: int = 0
    width: int = 640
    height: int = 480
    images_per_scene: int = 1000
    targets_per_image: tuple[int, int] = (5, 10)
    distractors_per_image: tuple[int, int] = (1, 4)
    primitive_fraction: float = 0.5
    n_primitives: int = 24
    fx_range: tuple[float, float] = (500.0, 650.0)
    fy_jitter: float = 0.01
    pp_jitter: float = 20.0
    size_range: tuple[float, float] = (0.15, 0.6)
    cluster_spread: float = 0.25
    max_sphere_overlap: float = 0.15
    lights_per_image: tuple[int, int] = (1, 4)
    light_intensity: tuple[float, float] = (0.3, 1.0)
    ambient_range: tuple[float, float] = (0.1, 0.4)
    specular_range: tuple[float, float] = (0.0, 0.8)
    shininess_range: tuple[float, float] = (2.0, 200.0)
    depth_scale: float = 0.1
    jpg_quality: int = 95
    commit_every: int = 50
    shadows: bool = False
    support_plane: bool = False
    plane_elevation_deg: tuple[float, float] = (20.0, 80.0)
    sensor_effects: float = 0.0
    extra_backgrounds: bool = False

    def __post_init__(self) -> None:
        for name in ("targets_per_image", "distractors_per_image", "lights_per_image",
                     "fx_range", "size_range", "light_intensity", "ambient_range",
                     "specular_range", "shininess_range", "plane_elevation_deg"):
            value = getattr(self, name)
            try:
                object.__setattr__(self, name, tuple(value))
            except TypeError as err:
                raise ConfigError(f"SynthConfig.{name} must be a pair, got {value!r}") from err
        for name in ("width", "height", "images_per_scene", "n_primitives", "commit_every"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"SynthConfig.{name} must be >= 1, got {getattr(self, name)}")
        if int(self.seed) < 0:
            raise ConfigError(f"SynthConfig.seed must be >= 0, got {self.seed}")
        if self.images_per_scene > 1_000_000:
            raise ConfigError("SynthConfig.images_per_scene must be <= 1000000 (6-digit ids)")
        _check_range("targets_per_image", self.targets_per_image, 1, 1000)
        _check_range("distractors_per_image", self.distractors_per_image, 0, 1000)
        _check_range("lights_per_image", self.lights_per_image, 0, 8)
        _check_range("fx_range", self.fx_range, 1.0, 1e5)
        _check_range("size_range", self.size_range, 1e-3, 10.0)
        _check_range("light_intensity", self.light_intensity, 0.0, 100.0)
        _check_range("ambient_range", self.ambient_range, 0.0, 10.0)
        _check_range("specular_range", self.specular_range, 0.0, 1.0)
        _check_range("shininess_range", self.shininess_range, 1.0, 1e4)
        if not 0.0 <= self.primitive_fraction <= 1.0:
            raise ConfigError(
                f"SynthConfig.primitive_fraction must be in [0, 1], got {self.primitive_fraction}")
        if not 0.0 <= self.fy_jitter < 0.5:
            raise ConfigError(f"SynthConfig.fy_jitter must be in [0, 0.5), got {self.fy_jitter}")
        if not 0.0 <= self.pp_jitter < min(self.width, self.height) / 2:
            raise ConfigError(f"SynthConfig.pp_jitter out of range: {self.pp_jitter}")
        if not 0.0 < self.cluster_spread <= 10.0:
            raise ConfigError(
                f"SynthConfig.cluster_spread must be in (0, 10], got {self.cluster_spread}")
        if not 0.0 <= self.max_sphere_overlap <= 1.0:
            raise ConfigError("SynthConfig.max_sphere_overlap must be in [0, 1], "
                              f"got {self.max_sphere_overlap}")
        if not 0.0 < self.depth_scale <= 100.0:
            raise ConfigError(
                f"SynthConfig.depth_scale must be in (0, 100] mm, got {self.depth_scale}")
        _check_range("plane_elevation_deg", self.plane_elevation_deg, 5.0, 90.0)
        if not 0.0 <= self.sensor_effects <= 1.0:
            raise ConfigError(f"SynthConfig.sensor_effects must be in [0, 1], got "
                              f"{self.sensor_effects}")
        if not 1 <= self.jpg_quality <= 100:
            raise ConfigError(f"SynthConfig.jpg_quality must be in [1, 100], got "
                              f"{self.jpg_quality}")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (pairs as lists); the optional realism fields only when not default."""
        out = {}
        for k, v in dataclasses.asdict(self).items():
            if k in OPTIONAL_FIELDS and v == OPTIONAL_FIELDS[k]:
                continue
            out[k] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SynthConfig:
        """Inverse of :meth:`to_dict`; unknown keys raise ConfigError."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"unknown SynthConfig fields: {sorted(unknown)}")
        return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()})


#: fields added after data sets were first written, with their defaults (omitted from
#: ``to_dict`` when at the default, so older data sets keep matching their saved config)
OPTIONAL_FIELDS: dict[str, Any] = {
    "shadows": False, "support_plane": False, "plane_elevation_deg": (20.0, 80.0),
    "sensor_effects": 0.0, "extra_backgrounds": False,
}
