"""Typed descriptions of what to render and what comes back.

Everything is in the camera frame of OpenCV (x right, y down, z forward), millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from surfemb_core.errors import ConfigError, ShapeError
from surfemb_core.geometry.pose import Pose
from surfemb_core.objects.model import ObjectModel
from surfemb_core.render.shaders import MAX_LIGHTS


def _vec3(value, name: str, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"{name} must be 3 finite numbers, got {value!r}")
    if (lo is not None and np.any(v < lo)) or (hi is not None and np.any(v > hi)):
        raise ConfigError(f"{name} must lie in [{lo}, {hi}], got {v.tolist()}")
    return v


@dataclass(frozen=True, eq=False)
class Material:
    """Surface appearance of one instance (Blinn-Phong).

    Attributes:
        base_color: (3,) RGB albedo in [0, 1], used when the mesh has no vertex colours or
            texture, or when ``use_texture`` is False.
        specular: specular strength in [0, 1].
        shininess: Blinn-Phong exponent, > 0.
        use_texture: use the mesh's texture or vertex colours as albedo when it has them.
        flat_shading: use face normals (from screen-space derivatives) instead of the mesh's
            vertex normals.
    """

    base_color: np.ndarray = field(default_factory=lambda: np.array([0.7, 0.7, 0.7]))
    specular: float = 0.3
    shininess: float = 32.0
    use_texture: bool = True
    flat_shading: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "base_color", _vec3(self.base_color, "base_color", 0.0, 1.0))
        if not 0.0 <= float(self.specular) <= 1.0:
            raise ConfigError(f"specular must lie in [0, 1], got {self.specular}")
        if not float(self.shininess) > 0:
            raise ConfigError(f"shininess must be > 0, got {self.shininess}")


@dataclass(frozen=True, eq=False)
class Light:
    """A point light.

    Attributes:
        position: (3,) mm, camera frame.
        color: (3,) RGB in [0, 1].
        intensity: multiplier of ``color``, >= 0.
    """

    position: np.ndarray
    color: np.ndarray = field(default_factory=lambda: np.ones(3))
    intensity: float = 1.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _vec3(self.position, "Light.position"))
        object.__setattr__(self, "color", _vec3(self.color, "Light.color", 0.0, 1.0))
        if not float(self.intensity) >= 0:
            raise ConfigError(f"Light.intensity must be >= 0, got {self.intensity}")


@dataclass(frozen=True, eq=False)
class SceneObject:
    """One instance in a scene.

    Attributes:
        obj: the object model.
        pose: object-to-camera pose (mm).
        material: appearance.
        casts_shadow: drawn into the shadow map (a support plane that only receives shadows
            sets it False).
    """

    obj: ObjectModel
    pose: Pose
    material: Material = field(default_factory=Material)
    casts_shadow: bool = True


def default_lights() -> tuple[Light, ...]:
    """A key light above-left of the camera and a weaker fill light to the right (mm)."""
    return (
        Light(position=np.array([-400.0, -600.0, 0.0]), intensity=0.8),
        Light(position=np.array([500.0, 200.0, 100.0]), intensity=0.4),
    )


@dataclass(frozen=True, eq=False)
class SceneSpec:
    """A scene: instances, lights, ambient light and an optional background.

    Attributes:
        objects: the instances; ``SceneRender.instance_ids`` indexes this sequence.
        lights: point lights (at most ``MAX_LIGHTS``).
        ambient: (3,) RGB ambient light in [0, 1].
        background: (H, W, 3) uint8 RGB image shown where no object is, or None (black).
        near: near clipping plane, mm (None: chosen from the objects' bounding spheres).
        far: far clipping plane, mm (None: chosen from the objects' bounding spheres).
        shadow_light: index into ``lights`` of the one light that casts shadows (shadow
            mapping from its position towards the shadow casters), or None: no shadows.
        shadow_map_size: side of the square shadow map, pixels.
    """

    objects: Sequence[SceneObject]
    lights: Sequence[Light] = field(default_factory=default_lights)
    ambient: np.ndarray = field(default_factory=lambda: np.array([0.25, 0.25, 0.25]))
    background: np.ndarray | None = None
    near: float | None = None
    far: float | None = None
    shadow_light: int | None = None
    shadow_map_size: int = 1024

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        object.__setattr__(self, "lights", tuple(self.lights))
        if self.shadow_light is not None and not 0 <= int(self.shadow_light) < len(self.lights):
            raise ConfigError(f"shadow_light {self.shadow_light} is not a light index "
                              f"(there are {len(self.lights)} lights)")
        if not 16 <= int(self.shadow_map_size) <= 8192:
            raise ConfigError(f"shadow_map_size must be in [16, 8192], got "
                              f"{self.shadow_map_size}")
        object.__setattr__(self, "ambient", _vec3(self.ambient, "ambient", 0.0, 1.0))
        if len(self.lights) > MAX_LIGHTS:
            raise ConfigError(f"at most {MAX_LIGHTS} lights, got {len(self.lights)}")
        if self.background is not None:
            bg = np.asarray(self.background)
            if bg.ndim != 3 or bg.shape[2] != 3 or bg.dtype != np.uint8:
                raise ShapeError(f"background must be (H, W, 3) uint8, got {bg.shape} {bg.dtype}")


@dataclass(frozen=True, eq=False)
class ObjectRender:
    """One object rendered alone.

    Attributes:
        coords: (H, W, 3) float32 normalised object coordinates ``(p - center) / radius``,
            0 outside the mask.
        mask: (H, W) bool full silhouette.
        depth: (H, W) float32 camera z, mm, 0 outside the mask.
    """

    coords: np.ndarray
    mask: np.ndarray
    depth: np.ndarray


@dataclass(frozen=True, eq=False)
class SceneRender:
    """A rendered scene.

    Attributes:
        rgb: (H, W, 3) uint8 shaded image (background where no object).
        depth: (H, W) float32 camera z, mm, 0 where no object.
        instance_ids: (H, W) int32, -1 background, else the index into ``SceneSpec.objects``.
    """

    rgb: np.ndarray
    depth: np.ndarray
    instance_ids: np.ndarray

    def visible_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: pixels where instance ``i`` is the front-most surface."""
        return self.instance_ids == int(i)
