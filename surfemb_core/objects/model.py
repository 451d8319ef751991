"""Object models: a mesh in millimetres with its bounding sphere, diameter and symmetries.

Meshes are read with trimesh (PLY, OBJ, STL, anything trimesh reads as a single mesh) without
vertex merging, so vertex colours, UV coordinates and textures stay as in the file. Lengths are
converted to millimetres on load (``units`` in ``{"mm", "cm", "m"}``).
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from surfemb_core.errors import MalformedFileError, MeshError, MissingFileError
from surfemb_core.objects.symmetry import Symmetries

log = logging.getLogger(__name__)

UNIT_SCALE_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0}


def mesh_hash(mesh: trimesh.Trimesh) -> str:
    """sha256 hex digest of a mesh's vertices (float64, mm) and faces (int64) bytes."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()


def max_vertex_distance(vertices: np.ndarray) -> float:
    """Largest distance between two vertices (N, 3), computed on the convex hull's vertices."""
    v = np.asarray(vertices, dtype=np.float64)
    if len(v) > 4:
        try:
            from scipy.spatial import ConvexHull

            v = v[ConvexHull(v).vertices]
        except Exception:  # degenerate (flat) point sets: fall back to all vertices
            pass
    best = 0.0
    for i in range(0, len(v), 2048):  # chunked all-pairs on the hull vertices
        d = np.linalg.norm(v[i : i + 2048, None, :] - v[None, :, :], axis=-1)
        best = max(best, float(d.max()))
    return best


def bounding_sphere(mesh: trimesh.Trimesh) -> tuple[np.ndarray, float]:
    """Minimal bounding sphere of a mesh: (centre (3,) float64 mm, radius mm).

    trimesh's exact minimal sphere (as the authors used); for flat meshes, where it fails, the
    sphere about the bounding-box centre that encloses every vertex.
    """
    try:
        with np.errstate(all="ignore"):
            sphere = mesh.bounding_sphere.primitive
        center = np.asarray(sphere.center, dtype=np.float64).copy()
        radius = float(sphere.radius)
        if np.all(np.isfinite(center)) and np.isfinite(radius) and radius > 0:
            return center, radius
    except (ValueError, RuntimeError, IndexError) as e:  # qhull on degenerate point sets
        log.debug("minimal bounding sphere failed (%s); using the box-centred sphere", e)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    center = 0.5 * (v.min(0) + v.max(0))
    return center, float(np.linalg.norm(v - center, axis=1).max())


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """One object: mesh (mm), minimal bounding sphere, diameter and symmetries.

    Attributes:
        obj_id: object id (BOP ``obj_id``).
        name: human-readable name.
        mesh: vertices in mm in the object frame of the CAD model; visuals (vertex colours,
            UVs, texture) kept as read.
        center: (3,) float64 mm, centre of the mesh's minimal bounding sphere.
        radius: mm, radius of that sphere.
        diameter: mm, largest vertex distance (BOP ``models_info`` value when given).
        symmetries: the object's symmetries.
        mesh_hash: sha256 hex of vertex + face bytes (cache key, checkpoint spec).
    """

    obj_id: int
    name: str
    mesh: trimesh.Trimesh
    center: np.ndarray
    radius: float
    diameter: float
    symmetries: Symmetries
    mesh_hash: str

    def normalize(self, pts_mm: np.ndarray) -> np.ndarray:
        """Object points (N, 3) mm -> normalised coordinates (N, 3), ``(p - center) / radius``."""
        return (np.asarray(pts_mm) - self.center) / self.radius

    def denormalize(self, pts_norm: np.ndarray) -> np.ndarray:
        """Normalised coordinates (N, 3) -> object points (N, 3) mm."""
        return np.asarray(pts_norm) * self.radius + self.center

    @property
    def has_vertex_colors(self) -> bool:
        return mesh_vertex_colors(self.mesh) is not None

    @property
    def has_texture(self) -> bool:
        return mesh_texture(self.mesh) is not None


def mesh_vertex_colors(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """Per-vertex RGB (V, 3) float32 in [0, 1] if the mesh has per-vertex colours, else None."""
    vis = mesh.visual
    if getattr(vis, "kind", None) != "vertex":
        return None
    c = np.asarray(vis.vertex_colors)
    if c.shape != (len(mesh.vertices), 4):
        return None
    return (c[:, :3].astype(np.float32) / 255.0).astype(np.float32)


def mesh_texture(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray] | None:
    """(uv (V, 2) float32, image (H, W, 3) uint8 RGB) if the mesh has a texture, else None."""
    vis = mesh.visual
    if getattr(vis, "kind", None) != "texture" or vis.uv is None:
        return None
    arr = mesh.metadata.get("texture_rgb") if isinstance(mesh.metadata, dict) else None
    if arr is None:
        mat = vis.material
        img = getattr(mat, "image", None)
        if img is None:
            img = getattr(mat, "baseColorTexture", None)
        if img is None:
            return None
        arr = np.asarray(img.convert("RGB"), dtype=np.uint8)
    arr = np.asarray(arr, dtype=np.uint8)
    uv = np.asarray(vis.uv, dtype=np.float32)
    if uv.shape != (len(mesh.vertices), 2):
        return None
    return uv, arr


def make_object(
    mesh: trimesh.Trimesh,
    obj_id: int,
    name: str | None = None,
    info: Mapping | None = None,
    source: str | Path = "<mesh>",
) -> ObjectModel:
    """Build an ObjectModel from a mesh already in millimetres.

    Args:
        mesh: triangle mesh, vertices in mm.
        obj_id: object id.
        name: name; defaults to ``obj_{obj_id:06d}``.
        info: optional BOP ``models_info`` entry (``diameter`` mm, symmetries).
        source: where it came from, for error messages.

    Raises:
        MeshError: the mesh has no faces or non-finite vertices.
        MalformedFileError: a bad field in ``info``.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"{source}: mesh has no faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise MeshError(f"{source}: mesh has non-finite vertex coordinates")
    center, radius = bounding_sphere(mesh)
    if not radius > 0:
        raise MeshError(f"{source}: mesh is degenerate (bounding sphere radius {radius})")
    diameter = None
    if info and info.get("diameter") is not None:
        try:
            diameter = float(info["diameter"])
        except (TypeError, ValueError) as e:
            raise MalformedFileError(source, f"bad value {info['diameter']!r}", "diameter") from e
        if not diameter > 0:
            raise MalformedFileError(source, f"must be > 0, got {diameter}", "diameter")
    if diameter is None:
        diameter = max_vertex_distance(mesh.vertices)
    symmetries = Symmetries.from_info(info, source)
    return ObjectModel(
        obj_id=int(obj_id),
        name=name or f"obj_{int(obj_id):06d}",
        mesh=mesh,
        center=center,
        radius=radius,
        diameter=diameter,
        symmetries=symmetries,
        mesh_hash=mesh_hash(mesh),
    )


def load_mesh(path: str | Path, units: str = "mm") -> trimesh.Trimesh:
    """Read a mesh file and convert it to millimetres.

    Args:
        path: PLY, OBJ, STL (or any single-mesh format trimesh reads).
        units: length unit of the file, one of ``"mm"``, ``"cm"``, ``"m"``.

    Raises:
        MissingFileError: no such file.
        MeshError: unknown unit, unreadable file or a mesh without faces.
    """
    path = Path(path)
    if units not in UNIT_SCALE_TO_MM:
        raise MeshError(
            f"{path}: unknown units {units!r}; expected one of {sorted(UNIT_SCALE_TO_MM)}"
        )
    if not path.is_file():
        raise MissingFileError(path, "mesh file")
    try:
        mesh = trimesh.load(str(path), force="mesh", process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        raise MeshError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from e
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"{path}: mesh has no faces")
    scale = UNIT_SCALE_TO_MM[units]
    if scale != 1.0:
        mesh.apply_scale(scale)
    _attach_obj_texture(mesh, path)
    return mesh


def _attach_obj_texture(mesh: trimesh.Trimesh, path: Path) -> None:
    """Read an OBJ's ``map_Kd`` texture with OpenCV when trimesh kept the UVs but no image.

    trimesh needs Pillow to decode textures; without it the UVs survive and the image is lost.
    The image is then stored as ``mesh.metadata["texture_rgb"]`` (H, W, 3) uint8 RGB.
    """
    vis = mesh.visual
    if path.suffix.lower() != ".obj" or getattr(vis, "kind", None) != "texture":
        return
    if getattr(vis.material, "image", None) is not None:
        return
    try:
        import cv2

        mtl_names = [
            line.split(None, 1)[1].strip()
            for line in path.read_text(errors="replace").splitlines()
            if line.startswith("mtllib ") and len(line.split(None, 1)) == 2
        ]
        for mtl_name in mtl_names:
            mtl = path.parent / mtl_name
            if not mtl.is_file():
                continue
            for line in mtl.read_text(errors="replace").splitlines():
                parts = line.strip().split()
                if parts and parts[0] == "map_Kd" and len(parts) >= 2:
                    img = cv2.imread(str(mtl.parent / parts[-1]), cv2.IMREAD_COLOR)
                    if img is not None:
                        mesh.metadata["texture_rgb"] = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
                        return
    except (OSError, UnicodeError) as e:
        log.warning("%s: could not read the texture (%s)", path, e)


def load_object(
    path: str | Path,
    obj_id: int,
    units: str = "mm",
    name: str | None = None,
    info: Mapping | None = None,
) -> ObjectModel:
    """Load one object model from a mesh file.

    Args:
        path: mesh file (PLY, OBJ, STL).
        obj_id: object id.
        units: the file's length unit (``"mm"``, ``"cm"``, ``"m"``); the model is in mm.
        name: name; defaults to the file stem.
        info: optional BOP ``models_info`` entry (``diameter`` in mm, symmetries in mm).

    Raises:
        MissingFileError, MeshError, MalformedFileError.
    """
    mesh = load_mesh(path, units)
    return make_object(mesh, obj_id, name or Path(path).stem, info, source=path)


def _read_json(path: Path) -> object:
    if not path.is_file():
        raise MissingFileError(path)
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise MalformedFileError(path, f"invalid JSON: {e}") from e


def load_bop_models(models_dir: str | Path) -> dict[int, ObjectModel]:
    """Load a BOP models folder: ``models_info.json`` + ``obj_{id:06d}.ply`` (mm).

    Returns:
        ``{obj_id: ObjectModel}`` sorted by id.

    Raises:
        MissingFileError: folder, ``models_info.json`` or a listed PLY missing.
        MalformedFileError: ``models_info.json`` is not an object keyed by integer ids.
    """
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise MissingFileError(models_dir, "models folder")
    info_path = models_dir / "models_info.json"
    infos = _read_json(info_path)
    if not isinstance(infos, dict):
        raise MalformedFileError(info_path, f"expected an object keyed by obj_id, got {infos!r}")
    out: dict[int, ObjectModel] = {}
    for key in sorted(infos, key=lambda k: int(k) if str(k).lstrip("-").isdigit() else 0):
        try:
            obj_id = int(key)
        except ValueError as e:
            raise MalformedFileError(info_path, f"object key {key!r} is not an integer") from e
        info = infos[key]
        if not isinstance(info, dict):
            raise MalformedFileError(info_path, f"expected an object, got {info!r}", str(key))
        ply = models_dir / f"obj_{obj_id:06d}.ply"
        out[obj_id] = load_object(ply, obj_id, "mm", name=ply.stem, info=info)
    return out


@dataclass(frozen=True)
class ObjectsConfig:
    """What :func:`load_objects_config` read from an objects YAML.

    Attributes:
        objects: obj_id -> ObjectModel of every object that loaded, sorted by id.
        class_ids: detector class id (str) -> obj_id, for the objects that loaded (each
            entry's ``class_ids``; default: its id as a string and its name).
        errors: object name (or ``objects[i]`` when it has none) -> why it did not load.
        meshes: obj_id -> (mesh file, its units) of the objects that loaded (for viewers that
            load the file themselves, e.g. RViz mesh markers).
    """

    objects: dict[int, ObjectModel]
    class_ids: dict[str, int]
    errors: dict[str, str]
    meshes: dict[int, tuple[Path, str]] = field(default_factory=dict)


def _read_objects_doc(path: Path) -> list:
    import yaml

    if not path.is_file():
        raise MissingFileError(path, "objects YAML")
    try:
        doc = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise MalformedFileError(path, f"invalid YAML: {e}") from e
    entries = doc.get("objects") if isinstance(doc, dict) else None
    if not isinstance(entries, list):
        raise MalformedFileError(path, f"expected a list, got {entries!r}", "objects")
    return entries


def _load_objects_entry(
    path: Path, i: int, e: object, taken: Mapping[int, ObjectModel]
) -> tuple[ObjectModel, list[str], tuple[Path, str]]:
    """One entry of an objects YAML -> (ObjectModel, its detector class ids, (mesh, units))."""
    where = f"objects[{i}]"
    if not isinstance(e, dict):
        raise MalformedFileError(path, f"expected a mapping, got {e!r}", where)
    for req in ("id", "mesh"):
        if req not in e:
            raise MalformedFileError(path, "missing", f"{where}.{req}")
    try:
        obj_id = int(e["id"])
    except (TypeError, ValueError) as err:
        raise MalformedFileError(path, f"not an integer: {e['id']!r}", f"{where}.id") from err
    if obj_id in taken:
        raise MalformedFileError(path, f"duplicate id {obj_id}", f"{where}.id")
    units = e.get("units", "mm")
    if units not in UNIT_SCALE_TO_MM:
        raise MalformedFileError(
            path, f"unknown units {units!r} (mm, cm or m)", f"{where}.units"
        )
    mesh_path = Path(str(e["mesh"]))
    if not mesh_path.is_absolute():
        mesh_path = (path.parent / mesh_path).resolve()
    info = {
        k: e[k] for k in ("diameter", "symmetries_discrete", "symmetries_continuous") if k in e
    }
    name = str(e.get("name") or mesh_path.stem)
    class_ids = e.get("class_ids", [str(obj_id), name])
    if not isinstance(class_ids, list) or not all(
        isinstance(c, (str, int)) and not isinstance(c, bool) for c in class_ids
    ):
        raise MalformedFileError(
            path, "expected a list of strings or integers", f"{where}.class_ids", class_ids
        )
    mesh = load_mesh(mesh_path, units)
    obj = make_object(mesh, obj_id, name, info, source=path)
    return obj, [str(c) for c in class_ids], (mesh_path, str(units))


def load_objects_config(path: str | Path) -> ObjectsConfig:
    """Load an objects YAML object by object: a bad object is reported, the others load.

    Same format as :func:`load_objects_yaml`, plus an optional per-object ``class_ids`` list:
    the detector class ids (strings; integers are turned into strings) that mean this object.

    Raises:
        MissingFileError: the YAML is missing.
        MalformedFileError: the YAML is unreadable or has no ``objects`` list (a bad entry is
            only listed in ``errors``).
    """
    path = Path(path)
    entries = _read_objects_doc(path)
    objects: dict[int, ObjectModel] = {}
    class_ids: dict[str, int] = {}
    errors: dict[str, str] = {}
    meshes: dict[int, tuple[Path, str]] = {}
    for i, e in enumerate(entries):
        label = str(e.get("name") or f"objects[{i}]") if isinstance(e, dict) else f"objects[{i}]"
        try:
            obj, cids, mesh_file = _load_objects_entry(path, i, e, objects)
        except (MalformedFileError, MissingFileError, MeshError) as err:
            errors[label if label not in errors else f"{label} (objects[{i}])"] = str(err)
            log.warning("%s: object %s not loaded: %s", path, label, err)
            continue
        clash = [c for c in cids if c in class_ids]
        if clash:
            errors[label] = (f"{path}: objects[{i}].class_ids {clash} already name object "
                             f"{class_ids[clash[0]]}")
            continue
        objects[obj.obj_id] = obj
        meshes[obj.obj_id] = mesh_file
        class_ids.update({c: obj.obj_id for c in cids})
    return ObjectsConfig(dict(sorted(objects.items())), class_ids, errors, meshes)


def load_objects_yaml(path: str | Path) -> dict[int, ObjectModel]:
    """Load the objects listed in a YAML file (see ``config/objects_demo.yaml``).

    Format: ``objects: [{id, name, mesh, units, diameter?, symmetries_discrete?,
    symmetries_continuous?, class_ids?}]``; ``mesh`` is absolute or relative to the YAML file.
    Strict: the first bad object raises (:func:`load_objects_config` skips and reports it).

    Raises:
        MissingFileError: YAML or mesh missing.
        MalformedFileError: bad YAML or a bad field (names the file, field and value).
        MeshError: unknown units or an unusable mesh.
    """
    path = Path(path)
    entries = _read_objects_doc(path)
    out: dict[int, ObjectModel] = {}
    for i, e in enumerate(entries):
        obj, _, _ = _load_objects_entry(path, i, e, out)
        out[obj.obj_id] = obj
    return dict(sorted(out.items()))


def load_objects(path: str | Path) -> dict[int, ObjectModel]:
    """Objects from a BOP models folder (:func:`load_bop_models`) or an objects YAML
    (:func:`load_objects_yaml`), whichever ``path`` is.

    Returns:
        ``{obj_id: ObjectModel}`` sorted by id.

    Raises:
        MissingFileError, MalformedFileError, MeshError: as the two loaders.
    """
    p = Path(path)
    return load_bop_models(p) if p.is_dir() else load_objects_yaml(p)
