"""One synthetic image: sample a scene, render it, derive BOP ground truth, write its files.

Image ``(scene_id, im_id)`` depends only on ``(cfg.seed, scene_id, im_id)``, the objects and the
config (see :func:`surfemb_core.data.synth.scene_sampler.image_rng`), so any image can be
regenerated alone and the data set does not depend on the number of workers.

Ground truth per target instance ``k`` (distractors occlude but get no GT):

- ``mask``: full silhouette of the instance rendered alone (``SilhouetteRenderer``, pixel-equal
  to ``Renderer.render_object(...).mask``); skipped, and set to the visible mask, when no other
  instance can occlude it (every other instance's projected-vertex box misses its box, or lies
  entirely behind it in depth), in which case both are the same pixels.
- ``mask_visib``: ``SceneRender.instance_ids == k``.
- ``px_count_all`` / ``px_count_visib``: pixels of the two masks; ``px_count_valid``: mask pixels
  with a non-zero stored depth; ``visib_fract = px_count_visib / px_count_all`` (0 if empty).
- ``bbox_visib``: box of ``mask_visib`` (``[-1, -1, -1, -1]`` if empty).
- ``bbox_obj``: box of the full silhouette, extended beyond the image like BOP's (which renders
  on an enlarged canvas): on each side where the mask touches the image border, the extent of
  the projected mesh vertices is used instead.

Options closer to real photographs (``SynthConfig``, all off by default): ``support_plane``
(tabletop scenes, ``tabletop.py``; the plane gets depth but no ground truth and occludes
nothing), ``shadows`` (shadow mapping from the strongest light), ``sensor_effects``
(``sensor.py``, drawn from a stream of their own: the scene does not change) and
``extra_backgrounds``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from surfemb_core.bop import io as bop_io
from surfemb_core.bop.io import InstanceGT, InstanceInfo, SceneCamera
from surfemb_core.data.synth import scene_sampler as ss
from surfemb_core.data.synth.backgrounds import EXTRA_KINDS, KINDS, random_background
from surfemb_core.data.synth.config import SynthConfig
from surfemb_core.data.synth.distractors import primitive_pool
from surfemb_core.data.synth.silhouettes import SilhouetteRenderer
from surfemb_core.data.synth.writer import ImageRecord, write_image_files
from surfemb_core.errors import ConfigError
from surfemb_core.geometry.pose import Pose
from surfemb_core.objects.model import ObjectModel, mesh_hash

#: Dihedral angle (degrees) above which shading normals are not averaged across an edge.
CREASE_ANGLE_DEG = 45.0
#: An instance whose nearest point is this much (mm) behind another's farthest cannot occlude it.
_DEPTH_MARGIN_MM = 1.0
#: Above this many vertices, box/overlap tests use the convex hull's vertices.
_HULL_MIN_VERTS = 200
#: Tag of the random stream of the sensor effects (apart from the scene's).
SENSOR_STREAM = 0x5E45


def _box_from_mask(mask: np.ndarray) -> np.ndarray:
    """[x, y, w, h] int64 of a (H, W) bool mask, [-1, -1, -1, -1] when empty."""
    ys = np.flatnonzero(mask.any(axis=1))
    if len(ys) == 0:
        return np.array([-1, -1, -1, -1], np.int64)
    xs = np.flatnonzero(mask.any(axis=0))
    return np.array([xs[0], ys[0], xs[-1] - xs[0] + 1, ys[-1] - ys[0] + 1], np.int64)


def bbox_obj(mask: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """BOP-style full-silhouette box, extended beyond the image where the object is truncated.

    Args:
        mask: (H, W) bool full silhouette.
        uv: (N, 2) float64 projected mesh vertices, pixels.

    Returns:
        (4,) int64 [x, y, w, h]; [-1, -1, -1, -1] when the mask is empty.
    """
    H, W = mask.shape
    b = _box_from_mask(mask)
    if b[0] < 0:
        return b
    x1, y1, x2, y2 = b[0], b[1], b[0] + b[2] - 1, b[1] + b[3] - 1
    if x1 == 0:
        x1 = min(x1, int(np.ceil(uv[:, 0].min())))
    if y1 == 0:
        y1 = min(y1, int(np.ceil(uv[:, 1].min())))
    if x2 == W - 1:
        x2 = max(x2, int(np.floor(uv[:, 0].max())))
    if y2 == H - 1:
        y2 = max(y2, int(np.floor(uv[:, 1].max())))
    return np.array([x1, y1, x2 - x1 + 1, y2 - y1 + 1], np.int64)


@dataclass(frozen=True, eq=False)
class SynthImage:
    """One generated image and its ground truth, before writing.

    Attributes:
        scene_id, im_id: BOP ids.
        rgb: (H, W, 3) uint8 RGB.
        depth: (H, W) float32 mm, 0 where nothing (already limited to the uint16 range).
        K: (3, 3) float64 intrinsics.
        gt: target instances (gt_idx order).
        masks: (N, H, W) bool full silhouettes of the targets.
        masks_visib: (N, H, W) bool visible masks of the targets.
        info: one InstanceInfo per target.
        instance_ids: (H, W) int32 scene instance image (targets 0..N-1, distractors after,
            -1 background).
    """

    scene_id: int
    im_id: int
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    gt: tuple[InstanceGT, ...]
    masks: np.ndarray
    masks_visib: np.ndarray
    info: tuple[InstanceInfo, ...]
    instance_ids: np.ndarray


class SynthGenerator:
    """Samples, renders and writes synthetic images of a set of target objects.

    Args:
        targets: ``{obj_id: ObjectModel}`` of the objects that get ground truth.
        cfg: generator config.
        distractors: extra meshes that appear without ground truth (e.g. the non-target objects
            of a set); random primitives are always available in addition.
        renderer: a ``surfemb_core.render.Renderer``; default: this process's renderer,
            created on first use (no GL work before the first image).
        primitives: the distractor primitive pool, if already built (it must be
            ``primitive_pool(cfg.seed, cfg.n_primitives)``); default: built here.

    Raises:
        ConfigError: no targets, or a distractor id equal to a target id.
    """

    def __init__(self, targets: Mapping[int, ObjectModel], cfg: SynthConfig,
                 distractors: Mapping[int, ObjectModel] | None = None, renderer=None,
                 primitives: list[ObjectModel] | None = None):
        if not targets:
            raise ConfigError("synth needs at least one target object")
        self.cfg = cfg
        self.targets = [targets[k] for k in sorted(targets)]
        self.distractor_meshes = [distractors[k] for k in sorted(distractors or {})]
        clash = {o.obj_id for o in self.targets} & {o.obj_id for o in self.distractor_meshes}
        if clash:
            raise ConfigError(f"objects {sorted(clash)} are both targets and distractors")
        if primitives is None:
            primitives = primitive_pool(cfg.seed, cfg.n_primitives)
        if len(primitives) != cfg.n_primitives:
            raise ConfigError(f"got {len(primitives)} primitives, config says {cfg.n_primitives}")
        self.primitives = list(primitives)
        self._renderer = renderer
        self._silhouettes = SilhouetteRenderer()
        self._hull: dict[int, np.ndarray] = {}
        self._shading: dict[int, ObjectModel] = {}
        self._rest: dict = {}  # stable resting poses per mesh (tabletop scenes)
        self._plane: ObjectModel | None = None

    @property
    def renderer(self):
        if self._renderer is None:
            from surfemb_core.render import get_renderer

            self._renderer = get_renderer()
        return self._renderer

    def _hull_vertices(self, obj: ObjectModel) -> np.ndarray:
        """(M, 3) float64 mm vertices bounding the mesh's projection (hull vertices)."""
        key = id(obj)
        if key not in self._hull:
            v = np.asarray(obj.mesh.vertices, dtype=np.float64)
            if len(v) > _HULL_MIN_VERTS:
                try:
                    v = np.asarray(obj.mesh.convex_hull.vertices, dtype=np.float64)
                except Exception:  # degenerate hull (flat mesh): keep every vertex
                    pass
            self._hull[key] = v
        return self._hull[key]

    def _shading_model(self, obj: ObjectModel) -> ObjectModel:
        """The model as drawn: vertices split at creases sharper than CREASE_ANGLE_DEG.

        Meshes that share vertices across sharp edges (a can's rim, a box's corners) get vertex
        normals averaged over the edge and look rounded; splitting the vertices there keeps the
        triangles (positions, winding) exactly, so silhouettes, depth and ground truth are
        unchanged. Meshes with vertex colours or textures are drawn as they are.
        """
        key = id(obj)
        if key not in self._shading:
            model = obj
            if not (obj.has_vertex_colors or obj.has_texture):
                mesh = trimesh.graph.smooth_shade(obj.mesh, angle=np.radians(CREASE_ANGLE_DEG))
                if len(mesh.faces) == len(obj.mesh.faces):
                    model = dataclasses.replace(obj, mesh=mesh, mesh_hash=mesh_hash(mesh))
            self._shading[key] = model
        return self._shading[key]

    # ------------------------------------------------------------------ sampling
    def sample_scene(self, scene_id: int, im_id: int):
        """Draw the scene of image ``(scene_id, im_id)``.

        Returns:
            (SceneSpec, K (3, 3), n_targets): the spec lists the placed targets first.
        """
        from surfemb_core.render import Light, Material, SceneObject, SceneSpec

        cfg = self.cfg
        rng = ss.image_rng(cfg.seed, scene_id, im_id)
        K = ss.sample_intrinsics(rng, cfg)
        n_t, n_d = ss.sample_counts(rng, cfg)
        objs = ss.choose(rng, self.targets, n_t)
        for _ in range(n_d):
            if not self.distractor_meshes or rng.random() < cfg.primitive_fraction:
                objs.append(self.primitives[int(rng.integers(len(self.primitives)))])
            else:
                objs.append(self.distractor_meshes[int(rng.integers(len(self.distractor_meshes)))])
        table = None
        if cfg.support_plane:
            from surfemb_core.data.synth.tabletop import sample_tabletop

            table = sample_tabletop(rng, objs, K, cfg, self._rest)
            poses = table.poses
        else:
            centers = np.array([o.center for o in objs])
            radii = np.array([o.radius for o in objs])
            diams = np.array([o.diameter for o in objs])
            poses = ss.sample_poses(rng, centers, radii, diams, K, cfg)
        scene_objs, n_targets, placed = [], 0, []
        for k, (obj, pose) in enumerate(zip(objs, poses)):
            mat = ss.sample_material(rng, cfg, obj.has_vertex_colors or obj.has_texture)
            if pose is None:
                continue
            scene_objs.append(SceneObject(self._shading_model(obj), pose, Material(
                base_color=mat.base_color, specular=mat.specular, shininess=mat.shininess,
                use_texture=mat.use_texture)))
            placed.append(pose.R_cam_obj @ obj.center + pose.t_cam_obj)
            n_targets += int(k < n_t)
        center = np.mean(placed, axis=0) if placed else np.array([0.0, 0.0, 1000.0])
        lights, ambient = ss.sample_lights(rng, cfg, center)
        kinds = KINDS + EXTRA_KINDS if cfg.extra_backgrounds else KINDS
        background = random_background(rng, cfg.height, cfg.width, kinds)
        if table is not None:
            from surfemb_core.data.synth.tabletop import (
                lift_light_above_plane,
                support_plane_object,
            )

            lights = [dataclasses.replace(li, position=lift_light_above_plane(li.position,
                                                                              table))
                      for li in lights]
            if self._plane is None:
                self._plane = support_plane_object()
            scene_objs.append(SceneObject(
                self._plane, Pose(table.R_cam_plane, table.p0),
                Material(base_color=np.ones(3), specular=0.0, shininess=1.0,
                         use_texture=False), casts_shadow=False))
        shadow_light = None
        if cfg.shadows and lights:
            shadow_light = int(np.argmax([li.intensity for li in lights]))
        spec = SceneSpec(
            objects=scene_objs,
            lights=[Light(li.position, li.color, li.intensity) for li in lights],
            ambient=np.clip(ambient, 0.0, 1.0),
            background=background,
            shadow_light=shadow_light,
        )
        return spec, K, n_targets

    # ------------------------------------------------------------------ rendering
    def render(self, scene_id: int, im_id: int) -> SynthImage:
        """Sample and render image ``(scene_id, im_id)`` and compute its ground truth."""
        cfg = self.cfg
        W, H = cfg.width, cfg.height
        spec, K, n_t = self.sample_scene(scene_id, im_id)
        r = self.renderer
        # composite the background here (cheaper than the renderer's boolean indexing)
        out = r.render_scene(dataclasses.replace(spec, background=None), K, W, H)
        objects = list(spec.objects)
        if self._plane is not None and objects and objects[-1].obj is self._plane:
            # the support plane shows the background texture, lit (and shadowed) as rendered
            plane_idx = len(objects) - 1
            objects = objects[:-1]
            on_plane = out.instance_ids == plane_idx
            shade = out.rgb.astype(np.float32) / 255.0
            lit_bg = np.clip(spec.background.astype(np.float32) * shade + 0.5, 0, 255
                             ).astype(np.uint8)
            rgb = np.where((out.instance_ids >= 0)[..., None], out.rgb, spec.background)
            rgb = np.where(on_plane[..., None], lit_bg, rgb)
        else:
            rgb = np.where((out.instance_ids >= 0)[..., None], out.rgb, spec.background)
        if cfg.sensor_effects > 0:
            from surfemb_core.data.synth.sensor import apply_sensor_effects

            fx_rng = np.random.default_rng(np.random.SeedSequence(
                [int(cfg.seed), int(scene_id), int(im_id), SENSOR_STREAM]))
            rgb = apply_sensor_effects(np.ascontiguousarray(rgb), fx_rng, cfg.sensor_effects)
        # depth as stored: round to the uint16 grid, drop what does not fit (BOP: 0 = no data)
        q = np.round(out.depth.astype(np.float64) / cfg.depth_scale)
        q[q > 65535] = 0
        depth = (q * cfg.depth_scale).astype(np.float32)
        valid = q > 0
        boxes = []  # projected-vertex boxes (x1, y1, x2, y2) and depth range of every instance
        uvs = []
        for so in objects:  # the support plane occludes nothing (objects rest on top of it)
            pts = so.pose.transform(self._hull_vertices(so.obj))
            uv = (pts @ K.T)
            uv = uv[:, :2] / uv[:, 2:3]
            uvs.append(uv)
            boxes.append((uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max(),
                          pts[:, 2].min(), pts[:, 2].max()))
        boxes_a = np.array(boxes).reshape(-1, 6)
        overlapping = []  # targets that another instance may occlude: need their own render
        for k in range(n_t):
            b = boxes_a[k]
            o = np.delete(boxes_a, k, axis=0)
            may_occlude = ((o[:, 0] <= b[2] + 1) & (o[:, 2] >= b[0] - 1)
                           & (o[:, 1] <= b[3] + 1) & (o[:, 3] >= b[1] - 1)
                           & (o[:, 4] <= b[5] + _DEPTH_MARGIN_MM))
            if np.any(may_occlude):
                overlapping.append(k)
        full_masks = self._silhouettes.masks(
            [(spec.objects[k].obj, spec.objects[k].pose) for k in overlapping], K, W, H)
        masks_visib = out.instance_ids[None] == np.arange(n_t)[:, None, None]
        masks = masks_visib.copy()
        masks[overlapping] = full_masks
        gts, infos = [], []
        for k in range(n_t):
            so = spec.objects[k]
            full, vis = masks[k], masks_visib[k]
            n_all, n_vis = int(np.count_nonzero(full)), int(np.count_nonzero(vis))
            infos.append(InstanceInfo(
                bbox_obj=bbox_obj(full, uvs[k]),
                bbox_visib=_box_from_mask(vis),
                px_count_all=n_all,
                px_count_valid=int(np.count_nonzero(valid & full)),
                px_count_visib=n_vis,
                visib_fract=(n_vis / n_all) if n_all > 0 else 0.0,
            ))
            gts.append(InstanceGT(obj_id=so.obj.obj_id, pose=Pose(so.pose.R_cam_obj,
                                                                   so.pose.t_cam_obj)))
        return SynthImage(scene_id, im_id, rgb, depth, K, tuple(gts), masks, masks_visib,
                          tuple(infos), out.instance_ids)

    # ------------------------------------------------------------------ writing
    def write(self, split_dir: str | Path, scene_id: int, im_id: int) -> ImageRecord:
        """Render image ``(scene_id, im_id)`` and write its files into ``split_dir``.

        Writes ``rgb/{im}.jpg``, ``depth/{im}.png`` and ``mask[_visib]/{im}_{k}.png``; the scene
        JSONs are written by the caller from the returned record (see ``writer``).
        """
        img = self.render(scene_id, im_id)
        scene_path = bop_io.scene_dir(split_dir, scene_id)
        write_image_files(scene_path, im_id, img.rgb, img.depth, img.masks, img.masks_visib,
                          self.cfg.depth_scale, self.cfg.jpg_quality)
        cam = SceneCamera(K=img.K, depth_scale=self.cfg.depth_scale)
        return ImageRecord(scene_id, im_id, cam, img.gt, img.info)
