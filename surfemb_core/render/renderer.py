"""Headless OpenGL renderer: object-coordinate images, silhouettes, depth and shaded scenes.

Camera model: OpenCV pinhole ``K`` with pixel centres at integer coordinates. GL samples pixel
``(i, j)`` at window position ``(i + 0.5, j + 0.5)``, so the projection adds 0.5 px to the
principal point and maps image rows top-down; the read-back is flipped vertically. Pixel
``(u, v)`` of every output is therefore the ray through OpenCV image point ``(u, v)``.

One ``Renderer`` per process (``get_renderer()``); the GL context is created on the first render
call in the process that renders, never at import. Per-mesh GPU buffers are cached by
``ObjectModel.mesh_hash`` (plus a digest of the colours / texture when the mesh has them).
"""

from __future__ import annotations

import hashlib
import logging
import os
import weakref

import numpy as np

from surfemb_core.errors import RenderError, ShapeError
from surfemb_core.geometry.pose import Pose, check_K
from surfemb_core.objects.model import ObjectModel, mesh_texture, mesh_vertex_colors
from surfemb_core.render import shaders
from surfemb_core.render.context import get_context
from surfemb_core.render.scene import (
    Light,
    Material,
    ObjectRender,
    SceneObject,
    SceneRender,
    SceneSpec,
)

log = logging.getLogger(__name__)

__all__ = [
    "Light",
    "Material",
    "ObjectRender",
    "Renderer",
    "SceneObject",
    "SceneRender",
    "SceneSpec",
    "get_renderer",
    "projection_matrix",
]


def projection_matrix(
    K: np.ndarray, width: int, height: int, near: float, far: float
) -> np.ndarray:
    """OpenGL clip matrix (4, 4) float64 for an OpenCV camera.

    Maps camera points (x right, y down, z forward, mm) to clip space so that the GL window
    position, flipped vertically, equals the OpenCV pixel + 0.5:
    ``x_ndc = 2 (u + 0.5) / W - 1``, ``y_ndc = 1 - 2 (v + 0.5) / H``, ``z_ndc`` in [-1, 1] over
    [near, far].

    Args:
        K: (3, 3) intrinsics (skew allowed).
        width, height: image size, pixels.
        near, far: clipping planes, mm, ``0 < near < far``.
    """
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    W, H = float(width), float(height)
    P = np.zeros((4, 4))
    P[0] = [2 * fx / W, 2 * s / W, 2 * (cx + 0.5) / W - 1.0, 0.0]
    P[1] = [0.0, -2 * fy / H, 1.0 - 2 * (cy + 0.5) / H, 0.0]
    P[2] = [0.0, 0.0, (far + near) / (far - near), -2.0 * far * near / (far - near)]
    P[3] = [0.0, 0.0, 1.0, 0.0]
    return P


def _near_far(spheres: list[tuple[np.ndarray, float]], near, far) -> tuple[float, float]:
    """Clipping planes (mm) enclosing bounding spheres given as (centre_cam (3,), radius)."""
    z_lo = min(c[2] - r for c, r in spheres)
    z_hi = max(c[2] + r for c, r in spheres)
    if near is None:
        near = max(z_lo * 0.98, z_hi * 1e-4, 1e-3)
    if far is None:
        far = max(z_hi * 1.02, near * 2.0)
    if not 0 < near < far:
        raise RenderError(f"bad clipping planes near={near} far={far} (mm)")
    return float(near), float(far)


def _check_size(width, height) -> tuple[int, int]:
    w, h = int(width), int(height)
    if w <= 0 or h <= 0 or w != width or h != height:
        raise ShapeError(f"image size must be positive integers, got {width}x{height}")
    return w, h


_MAX_FBOS = 8
#: shadow-map depth bias: a fragment is lit when its light-frame z is at most the caster's
#: z + SHADOW_BIAS_REL * z + SHADOW_BIAS_MM (avoids self-shadowing "acne")
SHADOW_BIAS_REL = 0.004
SHADOW_BIAS_MM = 1.0


class _GpuMesh:
    """Vertex/index buffers of one mesh plus its VAOs and optional texture."""

    def __init__(self, ctx, obj: ObjectModel):
        mesh = obj.mesh
        V = len(mesh.vertices)
        data = np.zeros((V, 11), dtype=np.float32)
        data[:, 0:3] = mesh.vertices
        data[:, 3:6] = mesh.vertex_normals
        colors = mesh_vertex_colors(mesh)
        tex = mesh_texture(mesh)
        self.albedo_mode = 0
        self.texture = None
        if colors is not None:
            data[:, 6:9] = colors
            self.albedo_mode = 1
        else:
            data[:, 6:9] = 1.0
        if tex is not None:
            uv, image = tex
            data[:, 9:11] = uv
            self.albedo_mode = 2
            img = np.ascontiguousarray(np.flipud(image))  # UV v = 0 is the image's bottom row
            self.texture = ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes())
            self.texture.build_mipmaps()
            self.texture.repeat_x = True
            self.texture.repeat_y = True
        self.vbo = ctx.buffer(data.tobytes())
        self.ibo = ctx.buffer(np.ascontiguousarray(mesh.faces, dtype=np.int32).tobytes())
        self.vaos: dict[str, object] = {}
        self.n_faces = len(mesh.faces)
        # A closed, consistently wound mesh with outward normals hides its back faces from any
        # viewpoint outside it: those can be culled (about 2x faster on llvmpipe).
        try:
            self.closed = bool(
                mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
            )
        except (ValueError, IndexError):
            self.closed = False

    def vao(self, ctx, key: str, prog):
        if key not in self.vaos:
            if key == "object":
                content = [(self.vbo, "3f 32x", "in_pos")]
            else:
                content = [(self.vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")]
            self.vaos[key] = ctx.vertex_array(
                prog, content, index_buffer=self.ibo, index_element_size=4
            )
        return self.vaos[key]

    def release(self) -> None:
        for v in self.vaos.values():
            v.release()
        self.vbo.release()
        self.ibo.release()
        if self.texture is not None:
            self.texture.release()


_visual_keys: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _gpu_key(obj: ObjectModel) -> str:
    """GPU cache key: the mesh hash, plus a digest of the colours / texture when it has them
    (two models with one geometry and different colours get different buffers)."""
    key = _visual_keys.get(obj)
    if key is None:
        colors = mesh_vertex_colors(obj.mesh)
        tex = mesh_texture(obj.mesh)
        if colors is None and tex is None:
            key = obj.mesh_hash
        else:
            h = hashlib.sha1(obj.mesh_hash.encode())
            for part in (colors, *(tex or ())):
                if part is not None:
                    h.update(np.ascontiguousarray(part).tobytes())
            key = f"{obj.mesh_hash}:{h.hexdigest()}"
        _visual_keys[obj] = key
    return key


def _set(prog, name: str, value) -> None:
    """Write a uniform if the compiler kept it (inactive uniforms are optimised away)."""
    if name in prog:
        u = prog[name]
        if isinstance(value, bytes):
            u.write(value)
        else:
            u.value = value


def _mat3_bytes(R: np.ndarray) -> bytes:
    return np.asarray(R, dtype=np.float32).T.tobytes()  # column-major for GLSL


def _mat4_bytes(P: np.ndarray) -> bytes:
    return np.asarray(P, dtype=np.float32).T.tobytes()


def light_frame(light_pos: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) float64 map from the camera frame to a light's frame (mm), z towards ``target``.

    Args:
        light_pos: (3,) mm, camera frame.
        target: (3,) mm, camera frame, the point the light frame looks at.
    """
    z = np.asarray(target, np.float64) - np.asarray(light_pos, np.float64)
    z /= np.linalg.norm(z)
    up = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(up, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    V = np.eye(4)
    V[:3, :3] = np.stack([x, y, z])
    V[:3, 3] = -V[:3, :3] @ np.asarray(light_pos, np.float64)
    return V


def shadow_camera(V: np.ndarray, spheres: list[tuple[np.ndarray, float]], size: int
                  ) -> tuple[np.ndarray, float, float] | None:
    """Intrinsics and clipping planes of a light's view that encloses bounding spheres.

    Args:
        V: (4, 4) camera frame -> light frame.
        spheres: (centre (3,) mm camera frame, radius mm) of the shadow casters.
        size: shadow map side, pixels.

    Returns:
        (K (3, 3), near, far) mm, or None when the light is inside a sphere (no shadow map).
    """
    tan_max, z_lo, z_hi = 0.0, np.inf, 0.0
    for c, r in spheres:
        q = V[:3, :3] @ c + V[:3, 3]
        if q[2] - r <= 1e-3:
            return None
        tan_max = max(tan_max, (max(abs(q[0]), abs(q[1])) + r) / (q[2] - r))
        z_lo, z_hi = min(z_lo, q[2] - r), max(z_hi, q[2] + r)
    if not spheres or tan_max <= 0:
        return None
    f = 0.5 * size / tan_max
    c0 = 0.5 * (size - 1)
    K = np.array([[f, 0.0, c0], [0.0, f, c0], [0.0, 0.0, 1.0]])
    return K, 0.95 * z_lo, 1.05 * z_hi


class Renderer:
    """Renders object models with moderngl (EGL, headless; GPU when the driver has one).

    Create one per process (or use ``get_renderer()``). Nothing touches OpenGL until the first
    render call; a renderer used after a ``fork`` drops the parent's resources and makes a fresh
    context in the child.
    """

    def __init__(self, cull_closed_meshes: bool = True) -> None:
        """
        Args:
            cull_closed_meshes: cull back faces of watertight, consistently wound meshes with
                positive volume (same images unless the camera is inside a mesh or the near
                plane cuts one open).
        """
        self.cull_closed_meshes = bool(cull_closed_meshes)
        self._ctx = None
        self._pid: int | None = None
        self._meshes: dict[str, _GpuMesh] = {}
        self._fbos: dict[tuple, tuple] = {}
        self._progs: dict[str, object] = {}
        self._shadow: dict[int, tuple] = {}

    # ------------------------------------------------------------------ GL state
    def _context(self):
        pid = os.getpid()
        if self._ctx is None or self._pid != pid:
            self._meshes, self._fbos, self._progs, self._shadow = {}, {}, {}, {}
            self._ctx = get_context()
            self._pid = pid
        return self._ctx

    @property
    def gl_renderer(self) -> str:
        """The GL renderer string (e.g. 'llvmpipe ...'); creates the context."""
        return str(self._context().info.get("GL_RENDERER"))

    def _program(self, key: str):
        if key not in self._progs:
            ctx = self._ctx
            if key == "object":
                self._progs[key] = ctx.program(
                    vertex_shader=shaders.OBJECT_VS, fragment_shader=shaders.OBJECT_FS
                )
            else:
                self._progs[key] = ctx.program(
                    vertex_shader=shaders.SCENE_VS, fragment_shader=shaders.SCENE_FS
                )
        return self._progs[key]

    def _mesh(self, obj: ObjectModel) -> _GpuMesh:
        key = _gpu_key(obj)
        gm = self._meshes.get(key)
        if gm is None:
            gm = _GpuMesh(self._ctx, obj)
            self._meshes[key] = gm
        return gm

    def _fbo(self, kind: str, width: int, height: int):
        key = (kind, width, height)
        if key not in self._fbos:
            if len(self._fbos) >= _MAX_FBOS:  # free the oldest size
                old = next(iter(self._fbos))
                fbo, atts, depth = self._fbos.pop(old)
                for res in (fbo, *atts, depth):
                    res.release()
            ctx = self._ctx
            depth = ctx.depth_renderbuffer((width, height))
            if kind == "object":
                atts = [ctx.renderbuffer((width, height), 4, dtype="f4")]
            else:
                atts = [
                    ctx.renderbuffer((width, height), 4, dtype="f1"),
                    ctx.renderbuffer((width, height), 4, dtype="f4"),
                ]
            fbo = ctx.framebuffer(color_attachments=atts, depth_attachment=depth)
            self._fbos[key] = (fbo, atts, depth)
        return self._fbos[key][0]

    def release(self) -> None:
        """Free the GPU buffers of this renderer (the process's context stays)."""
        if self._ctx is not None and self._pid == os.getpid():
            for gm in self._meshes.values():
                gm.release()
            for fbo, atts, depth in self._fbos.values():
                fbo.release()
                for a in atts:
                    a.release()
                depth.release()
            for p in self._progs.values():
                p.release()
            for res in self._shadow.values():
                for r in res:
                    r.release()
        self._meshes, self._fbos, self._progs, self._shadow = {}, {}, {}, {}

    def _shadow_target(self, size: int):
        """(fbo, texture, depth) of a square shadow map (0 = 1x1 dummy), cached per size."""
        if size not in self._shadow:
            ctx = self._ctx
            side = max(size, 1)
            tex = ctx.texture((side, side), 4, dtype="f4")
            tex.filter = (self._nearest(), self._nearest())
            tex.repeat_x = tex.repeat_y = False
            depth = ctx.depth_renderbuffer((side, side))
            fbo = ctx.framebuffer(color_attachments=[tex], depth_attachment=depth)
            if size == 0:
                fbo.clear(0.0, 0.0, 0.0, 0.0)
            self._shadow[size] = (fbo, tex, depth)
        return self._shadow[size]

    @staticmethod
    def _nearest():
        import moderngl

        return moderngl.NEAREST

    def _render_shadow_map(self, scene: SceneSpec):
        """Render the shadow casters' light-frame depth; returns (texture, V, P) or None."""
        light = scene.lights[int(scene.shadow_light)]
        casters = [so for so in scene.objects if so.casts_shadow]
        if not casters:
            return None
        spheres = [(so.pose.R_cam_obj @ so.obj.center + so.pose.t_cam_obj, so.obj.radius * 1.01)
                   for so in casters]
        target = np.mean([c for c, _ in spheres], axis=0)
        V = light_frame(light.position, target)
        S = int(scene.shadow_map_size)
        cam = shadow_camera(V, spheres, S)
        if cam is None:
            return None
        K, n, f = cam
        P = projection_matrix(K, S, S, n, f)
        fbo, tex, _ = self._shadow_target(S)
        self._begin(fbo, S, S)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        prog = self._program("object")
        _set(prog, "P", _mat4_bytes(P))
        for so in casters:
            R = V[:3, :3] @ so.pose.R_cam_obj
            t = V[:3, :3] @ so.pose.t_cam_obj + V[:3, 3]
            _set(prog, "R", _mat3_bytes(R))
            _set(prog, "t", tuple(float(x) for x in t))
            _set(prog, "center", tuple(float(x) for x in so.obj.center))
            _set(prog, "inv_radius", float(1.0 / so.obj.radius))
            self._draw(self._mesh(so.obj), "object", prog)
        # GL window y is up in both the map and its lookup: P's flip cancels out.
        return tex, V, P

    def _begin(self, fbo, width: int, height: int) -> None:
        import moderngl

        ctx = self._ctx
        fbo.use()
        ctx.viewport = (0, 0, width, height)
        ctx.enable(moderngl.DEPTH_TEST)
        ctx.disable(moderngl.CULL_FACE)
        ctx.disable(moderngl.BLEND)
        # Outward faces, counter-clockwise seen from outside, appear clockwise in OpenCV image
        # coordinates (y down) and counter-clockwise again in GL window coordinates (y up).
        ctx.front_face = "ccw"
        ctx.cull_face = "back"

    def _draw(self, gm: _GpuMesh, key: str, prog) -> None:
        import moderngl

        cull = self.cull_closed_meshes and gm.closed
        if cull:
            self._ctx.enable(moderngl.CULL_FACE)
        try:
            gm.vao(self._ctx, key, prog).render()
        finally:
            if cull:  # leave the shared context in GL's default state for other users
                self._ctx.disable(moderngl.CULL_FACE)

    # ------------------------------------------------------------------ object
    def render_object(
        self,
        obj: ObjectModel,
        K: np.ndarray,
        pose: Pose,
        width: int,
        height: int,
        near: float | None = None,
        far: float | None = None,
    ) -> ObjectRender:
        """Render one object alone: object coordinates, full silhouette and depth.

        Args:
            obj: the object model.
            K: (3, 3) intrinsics of the output image (e.g. ``K_crop``), pixels.
            pose: object-to-camera pose, mm.
            width, height: output size, pixels.
            near, far: clipping planes, mm (default: from the bounding sphere).

        Returns:
            ObjectRender with coords (H, W, 3) float32 normalised, mask (H, W) bool and depth
            (H, W) float32 mm; pixel ``(u, v)`` is the OpenCV pixel centre ``(u, v)``.

        Raises:
            IntrinsicsError, ShapeError, RenderError.
        """
        K = check_K(K)
        width, height = _check_size(width, height)
        self._context()
        c_cam = pose.R_cam_obj @ obj.center + pose.t_cam_obj
        n, f = _near_far([(c_cam, obj.radius * 1.01)], near, far)
        prog = self._program("object")
        gm = self._mesh(obj)
        fbo = self._fbo("object", width, height)
        self._begin(fbo, width, height)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        _set(prog, "R", _mat3_bytes(pose.R_cam_obj))
        _set(prog, "t", tuple(float(x) for x in pose.t_cam_obj))
        _set(prog, "P", _mat4_bytes(projection_matrix(K, width, height, n, f)))
        _set(prog, "center", tuple(float(x) for x in obj.center))
        _set(prog, "inv_radius", float(1.0 / obj.radius))
        self._draw(gm, "object", prog)
        raw = fbo.read(components=4, dtype="f4", attachment=0)
        img = np.frombuffer(raw, dtype=np.float32).reshape(height, width, 4)[::-1]
        depth = np.ascontiguousarray(img[..., 3])
        mask = depth > 0
        coords = np.ascontiguousarray(img[..., :3])
        return ObjectRender(coords=coords, mask=mask, depth=depth)

    # ------------------------------------------------------------------ scene
    def render_scene(
        self, scene: SceneSpec, K: np.ndarray, width: int, height: int
    ) -> SceneRender:
        """Render a scene: shaded RGB, depth and instance ids.

        Albedo per instance: the mesh's texture, else its vertex colours, else
        ``material.base_color`` (``material.use_texture=False`` forces the base colour).
        Shading: ambient + Blinn-Phong per point light (light positions in the camera frame).

        Args:
            scene: instances, lights, ambient, optional background (H, W, 3) uint8.
            K: (3, 3) intrinsics, pixels.
            width, height: output size, pixels.

        Returns:
            SceneRender with rgb (H, W, 3) uint8, depth (H, W) float32 mm (0 where empty) and
            instance_ids (H, W) int32 (-1 background, else index into ``scene.objects``).

        Raises:
            IntrinsicsError, ShapeError, RenderError.
        """
        K = check_K(K)
        width, height = _check_size(width, height)
        if scene.background is not None and scene.background.shape[:2] != (height, width):
            raise ShapeError(
                f"background is {scene.background.shape[:2]}, image is {(height, width)}"
            )
        self._context()
        shadow = None
        if scene.shadow_light is not None and scene.objects:
            shadow = self._render_shadow_map(scene)
        fbo = self._fbo("scene", width, height)
        self._begin(fbo, width, height)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        rgb = np.zeros((height, width, 3), np.uint8)
        depth = np.zeros((height, width), np.float32)
        ids = np.full((height, width), -1, np.int32)
        if scene.objects:
            spheres = [
                (so.pose.R_cam_obj @ so.obj.center + so.pose.t_cam_obj, so.obj.radius * 1.01)
                for so in scene.objects
            ]
            n, f = _near_far(spheres, scene.near, scene.far)
            prog = self._program("scene")
            _set(prog, "P", _mat4_bytes(projection_matrix(K, width, height, n, f)))
            lp = np.zeros((shaders.MAX_LIGHTS, 3), np.float32)
            lc = np.zeros((shaders.MAX_LIGHTS, 3), np.float32)
            for i, light in enumerate(scene.lights):
                lp[i] = light.position
                lc[i] = light.color * float(light.intensity)
            _set(prog, "n_lights", len(scene.lights))
            _set(prog, "light_pos", lp.tobytes())
            _set(prog, "light_col", lc.tobytes())
            _set(prog, "ambient", tuple(float(x) for x in scene.ambient))
            _set(prog, "tex", 0)
            _set(prog, "shadow_tex", 1)
            if shadow is not None:
                tex, V, P_l = shadow
                _set(prog, "shadow_light", int(scene.shadow_light))
                _set(prog, "shadow_V", _mat4_bytes(V))
                _set(prog, "shadow_P", _mat4_bytes(P_l))
                _set(prog, "shadow_bias_rel", SHADOW_BIAS_REL)
                _set(prog, "shadow_bias_mm", SHADOW_BIAS_MM)
            else:
                tex = self._shadow_target(0)[1]
                _set(prog, "shadow_light", -1)
            tex.use(1)
            for i, so in enumerate(scene.objects):
                gm = self._mesh(so.obj)
                mat = so.material
                mode = gm.albedo_mode if mat.use_texture else 0
                if mode == 2:
                    gm.texture.use(0)
                _set(prog, "R", _mat3_bytes(so.pose.R_cam_obj))
                _set(prog, "t", tuple(float(x) for x in so.pose.t_cam_obj))
                _set(prog, "base_color", tuple(float(x) for x in mat.base_color))
                _set(prog, "specular", float(mat.specular))
                _set(prog, "shininess", float(mat.shininess))
                _set(prog, "albedo_mode", int(mode))
                _set(prog, "flat_shading", int(bool(mat.flat_shading)))
                _set(prog, "instance_id", float(i))
                self._draw(gm, "scene", prog)
            raw_rgb = fbo.read(components=3, dtype="f1", attachment=0)
            raw_id = fbo.read(components=4, dtype="f4", attachment=1)
            rgb = np.frombuffer(raw_rgb, np.uint8).reshape(height, width, 3)[::-1].copy()
            idz = np.frombuffer(raw_id, np.float32).reshape(height, width, 4)[::-1]
            ids = np.rint(idz[..., 0]).astype(np.int32) - 1
            depth = np.where(ids >= 0, idz[..., 1], 0.0).astype(np.float32)
        if scene.background is not None:
            bg = ids < 0
            rgb[bg] = scene.background[bg]
        return SceneRender(rgb=rgb, depth=depth, instance_ids=ids)


_renderers: dict[int, Renderer] = {}


def get_renderer() -> Renderer:
    """This process's Renderer (created on first call; a forked child gets its own)."""
    pid = os.getpid()
    r = _renderers.get(pid)
    if r is None:
        _renderers.clear()
        r = Renderer()
        _renderers[pid] = r
    return r
