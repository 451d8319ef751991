"""Tabletop scenes: objects resting on a random support plane in stable poses.

An alternative to the floating cluster of ``scene_sampler.sample_poses`` (``SynthConfig.
support_plane``). The camera looks down at a plane at an elevation drawn from
``plane_elevation_deg`` (90 = straight down) with a small roll; the optical axis meets the plane
at a distance set, like the floating cluster's, by a projected size drawn from ``size_range``
for the mean object diameter. Each instance takes one of its mesh's stable resting poses
(``trimesh.poses.compute_stable_poses``, drawn with their quasi-static probabilities), a
uniform yaw about the plane normal, and a position where the ray of a random pixel (middle 80 %
of the image) meets the plane; footprints (the circle around the resting mesh's vertices,
shrunk by ``max_sphere_overlap``) may not overlap, else the position is redrawn up to
``MAX_PLACEMENT_TRIES`` times and the instance is dropped. Objects therefore rest on the plane
with plausible (gravity-stable) poses and touch it; they do not rest on each other.

The plane itself is a large square rendered with a white, matte material; the generator
multiplies the procedural background by its shading, so it shows the background texture lit
by the scene's lights, with the shadows of the objects when ``SynthConfig.shadows`` is on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from surfemb_core.data.synth.config import SynthConfig
from surfemb_core.geometry.pose import Pose
from surfemb_core.objects.model import ObjectModel, make_object

#: redraws of an instance's position whose footprint overlaps a placed one
MAX_PLACEMENT_TRIES = 30
#: the support plane's square side, mm (it reaches about to the horizon of any tabletop view)
PLANE_SIDE_MM = 20_000.0
#: largest roll of the camera about its optical axis, radians
MAX_ROLL = np.radians(15.0)
#: nearest allowed distance (mm) between the camera and an instance's bounding sphere
NEAR_MM = 20.0


@dataclass(frozen=True)
class StablePoses:
    """Resting poses of one mesh on the plane z = 0 (z up), from trimesh.

    Attributes:
        transforms: (n, 4, 4) float64 maps of the object frame to a frame where the mesh rests
            on z = 0 above the origin.
        probabilities: (n,) float64, summing to 1.
        footprints: (n, 3) float64 (x, y, r) mm: centre and radius of the circle around the
            resting mesh's vertices, seen from above.
    """

    transforms: np.ndarray
    probabilities: np.ndarray
    footprints: np.ndarray


def stable_poses(obj: ObjectModel, max_poses: int = 24) -> StablePoses:
    """The ``max_poses`` most probable resting poses of an object's mesh (convex hull)."""
    mesh = obj.mesh
    try:
        T, p = trimesh.poses.compute_stable_poses(mesh)
    except Exception:  # degenerate meshes (flat, open): rest on the bounding-box bottom
        T, p = np.eye(4)[None], np.ones(1)
    T, p = np.asarray(T, np.float64), np.asarray(p, np.float64)
    if len(T) == 0:
        T, p = np.eye(4)[None], np.ones(1)
    order = np.argsort(-p)[:max_poses]
    T, p = T[order], p[order]
    p = p / p.sum() if p.sum() > 0 else np.full(len(p), 1.0 / len(p))
    v = np.asarray(mesh.vertices, np.float64)
    foot = []
    for k in range(len(T)):
        w = v @ T[k, :3, :3].T + T[k, :3, 3]
        # trimesh rests the hull on z = 0; enforce it exactly for meshes where it did not
        T[k, 2, 3] -= w[:, 2].min()
        lo, hi = w[:, :2].min(0), w[:, :2].max(0)
        c = 0.5 * (lo + hi)
        foot.append((c[0], c[1], float(np.linalg.norm(w[:, :2] - c, axis=1).max())))
    return StablePoses(T, p, np.array(foot))


def support_plane_object(side_mm: float = PLANE_SIDE_MM) -> ObjectModel:
    """A square of side ``side_mm`` in the plane z = 0 (normal +z), centred at the origin."""
    h = 0.5 * side_mm
    mesh = trimesh.Trimesh(vertices=[[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]],
                           faces=[[0, 1, 2], [0, 2, 3]], process=False)
    return make_object(mesh, 0, name="support_plane")


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Tabletop:
    """A sampled tabletop: instance poses and the plane.

    Attributes:
        poses: one per instance, None when it could not be placed.
        R_cam_plane: (3, 3) float64 plane frame (x, y in the plane, z its normal towards the
            camera side) in the camera frame.
        p0: (3,) float64 mm, the plane point on the optical axis (the plane frame's origin).
        distance: mm, ``p0[2]``.

    ``Pose(R_cam_plane, p0)`` places ``support_plane_object()``.
    """

    poses: list[Pose | None]
    R_cam_plane: np.ndarray
    p0: np.ndarray
    distance: float

    @property
    def normal(self) -> np.ndarray:
        """(3,) unit normal of the plane, camera frame, pointing to the camera's side."""
        return self.R_cam_plane[:, 2]


def sample_tabletop(rng: np.random.Generator, objs: list[ObjectModel], K: np.ndarray,
                    cfg: SynthConfig, rest: dict[int, StablePoses]) -> Tabletop:
    """Place ``objs`` on a random support plane (module docstring).

    Args:
        rng: the image's generator.
        objs: the instances' models (targets first).
        K: (3, 3) intrinsics.
        cfg: ``plane_elevation_deg``, ``size_range``, ``max_sphere_overlap``, image size.
        rest: cache ``id(obj) -> StablePoses`` (filled on first use of a mesh).

    Returns:
        Tabletop.
    """
    W, H = cfg.width, cfg.height
    K_inv = np.linalg.inv(K)
    elev = np.radians(rng.uniform(*cfg.plane_elevation_deg))
    roll = rng.uniform(-MAX_ROLL, MAX_ROLL)
    Rr = _rz(roll)
    n = Rr @ np.array([0.0, -np.cos(elev), -np.sin(elev)])
    x_p = Rr @ np.array([1.0, 0.0, 0.0])
    y_p = np.cross(n, x_p)
    R_cam_plane = np.stack([x_p, y_p, n], axis=1)
    mean_diam = float(np.mean([o.diameter for o in objs])) if objs else 100.0
    size_px = rng.uniform(*cfg.size_range) * H
    D = K[0, 0] * mean_diam / size_px
    p0 = np.array([0.0, 0.0, D])
    placed: list[tuple[np.ndarray, float]] = []
    poses: list[Pose | None] = []
    shrink = 1.0 - cfg.max_sphere_overlap
    for obj in objs:
        sp = rest.get(id(obj))
        if sp is None:
            sp = rest[id(obj)] = stable_poses(obj)
        k = int(rng.choice(len(sp.probabilities), p=sp.probabilities))
        yaw = rng.uniform(0.0, 2 * np.pi)
        fx, fy, fr = sp.footprints[k]
        pose = None
        for _ in range(MAX_PLACEMENT_TRIES):
            uv = np.array([rng.uniform(0.1, 0.9) * (W - 1), rng.uniform(0.1, 0.9) * (H - 1)])
            d = K_inv @ np.array([uv[0], uv[1], 1.0])
            denom = float(n @ d)
            if denom >= -1e-6:  # the ray does not meet the plane in front of the camera
                continue
            t = float(n @ p0) / denom
            q = t * d
            ab = np.array([(q - p0) @ x_p, (q - p0) @ y_p])
            if any(np.linalg.norm(ab - c) < shrink * (fr + r) for c, r in placed):
                continue
            Rz = _rz(yaw)
            R_po = Rz @ sp.transforms[k, :3, :3]
            t_po = Rz @ (sp.transforms[k, :3, 3] - np.array([fx, fy, 0.0])) \
                + np.array([ab[0], ab[1], 0.0])
            R = R_cam_plane @ R_po
            tt = R_cam_plane @ t_po + p0
            c_cam = R @ obj.center + tt
            if c_cam[2] < obj.radius + NEAR_MM:
                continue
            placed.append((ab, float(fr)))
            pose = Pose(R, tt)
            break
        poses.append(pose)
    return Tabletop(poses=poses, R_cam_plane=R_cam_plane, p0=p0, distance=float(D))


def lift_light_above_plane(position: np.ndarray, table: Tabletop) -> np.ndarray:
    """A light position mirrored to the camera's side of the plane when it lies below it."""
    pos = np.asarray(position, np.float64)
    h = float((pos - table.p0) @ table.normal)
    return pos - 2.0 * h * table.normal if h < 0 else pos
