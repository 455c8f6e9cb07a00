"""Scene model: a scene bundle (``shared/design/scene-bundle.md``) loaded into arrays.

The ground floor of Revisit: the planner samples T1's surface, the renderer draws
T1 (virtual images) and T2 (the rehearsal world) from the same ``Mesh`` arrays.

Frames: mesh coordinates are local ENU metres (x east, y north, z up) around the
manifest origin; ``Geo.enu2geodetic`` / ``Geo.geodetic2enu`` convert at the
boundary (pymap3d, WGS84 ellipsoid; altitudes are AMSL metres as in the manifest).
"""

from __future__ import annotations

import contextlib
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml

from planning.config import LABEL_ID, LABELS
from planning.texture_budget import DEFAULT_BUDGET_MB as DEFAULT_TEXTURE_BUDGET_MB


class SceneError(ValueError):
    """A scene bundle that cannot be used; the message names the file and the problem."""


# --------------------------------------------------------------------------- geo


@dataclass(frozen=True)
class Geo:
    """WGS84 anchor of the local ENU frame: ``(0, 0, 0)`` is (lat, lon, alt AMSL)."""

    lat: float
    lon: float
    alt: float = 0.0

    def enu2geodetic(self, enu: np.ndarray) -> np.ndarray:
        """``(N, 3)`` ENU metres -> ``(N, 3)`` (lat deg, lon deg, alt AMSL m)."""
        import pymap3d

        enu = np.asarray(enu, dtype=np.float64).reshape(-1, 3)
        lat, lon, alt = pymap3d.enu2geodetic(enu[:, 0], enu[:, 1], enu[:, 2], self.lat, self.lon, self.alt)
        return np.stack([lat, lon, alt], axis=1)

    def geodetic2enu(self, lla: np.ndarray) -> np.ndarray:
        """``(N, 3)`` (lat deg, lon deg, alt AMSL m) -> ``(N, 3)`` ENU metres."""
        import pymap3d

        lla = np.asarray(lla, dtype=np.float64).reshape(-1, 3)
        e, n, u = pymap3d.geodetic2enu(lla[:, 0], lla[:, 1], lla[:, 2], self.lat, self.lon, self.alt)
        return np.stack([e, n, u], axis=1)


# --------------------------------------------------------------------------- mesh


@dataclass
class Material:
    """glTF-style material: base colour factor times texture times vertex colour."""

    name: str
    base_color: np.ndarray  # (4,) float32 in [0, 1]
    texture: np.ndarray | None = None  # (H, W, 3) uint8 base colour texture, or None


@dataclass
class Mesh:
    """A labelled, textured triangle mesh in ENU metres (all geometries concatenated).

    Shapes: ``vertices (V, 3) float64``, ``faces (F, 3) int32``, ``face_labels (F,) int8``
    (index into ``planning.config.LABELS``), ``face_material (F,) int32`` (index into
    ``materials``), ``uv (V, 2) float32`` (NaN where a geometry has no UVs),
    ``vertex_colors (V, 4) float32`` in [0, 1] (ones where absent), ``face_object (F,) int32``
    (which source geometry / node a face came from), ``object_names``.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_labels: np.ndarray
    face_material: np.ndarray
    uv: np.ndarray
    vertex_colors: np.ndarray
    materials: list[Material]
    face_object: np.ndarray
    object_names: list[str]
    texture_notes: list[str] = field(default_factory=list)  #: what the loader reduced (``planning.texture_budget``)

    def __post_init__(self) -> None:
        v, f = self.vertices, self.faces
        if v.ndim != 2 or v.shape[1] != 3:
            raise SceneError(f"vertices must be (V, 3), got {v.shape}")
        if f.ndim != 2 or f.shape[1] != 3:
            raise SceneError(f"faces must be (F, 3), got {f.shape}")
        nf = len(f)
        for name in ("face_labels", "face_material", "face_object"):
            if len(getattr(self, name)) != nf:
                raise SceneError(f"{name} has {len(getattr(self, name))} entries for {nf} faces")

    @property
    def n_faces(self) -> int:
        return int(len(self.faces))

    @property
    def triangles(self) -> np.ndarray:
        """``(F, 3, 3)`` triangle corner coordinates."""
        return self.vertices[self.faces]

    @property
    def face_normals(self) -> np.ndarray:
        tri = self.triangles
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        norm = np.linalg.norm(n, axis=1, keepdims=True)
        return n / np.maximum(norm, 1e-12)

    @property
    def face_areas(self) -> np.ndarray:
        tri = self.triangles
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def label_shares(self) -> dict[str, float]:
        """Share of the surface area per label (the labels present only)."""
        area = self.face_areas
        total = float(area.sum()) or 1.0
        per = np.bincount(self.face_labels.astype(np.int64), weights=area, minlength=len(LABELS))
        return {LABELS[i]: round(float(per[i]) / total, 4) for i in range(len(LABELS)) if per[i] > 0}

    @property
    def bounds(self) -> np.ndarray:
        """``(2, 3)`` min and max corner."""
        return np.stack([self.vertices.min(axis=0), self.vertices.max(axis=0)])

    def to_trimesh(self):
        import trimesh

        return trimesh.Trimesh(self.vertices, self.faces, process=False)

    def raycasting_scene(self):
        """An open3d ``RaycastingScene`` holding this mesh (geometry id 0)."""
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(self.vertices.astype(np.float32)),
            o3d.core.Tensor(self.faces.astype(np.uint32)),
        )
        return scene


# --------------------------------------------------------------------------- bundle


@dataclass(frozen=True)
class GroundTruthChange:
    """A ground-truth change volume (closed mesh) for evaluation only."""

    id: str
    kind: Literal["added", "removed", "modified"]
    hull_path: Path
    vertices: np.ndarray  # (V, 3)
    faces: np.ndarray  # (F, 3)

    @property
    def volume(self) -> float:
        import trimesh

        return float(abs(trimesh.Trimesh(self.vertices, self.faces, process=False).volume))


@dataclass
class SceneBundle:
    """A loaded scene bundle: manifest, T1 mesh, optional T2 world and ground truth."""

    root: Path
    name: str
    geo: Geo
    t1: Mesh
    t2: Mesh | None = None
    t1_lighting: Literal["baked", "none"] = "baked"
    t2_lighting: Literal["baked", "none"] = "none"
    changes: list[GroundTruthChange] = field(default_factory=list)
    manifest: dict[str, Any] = field(default_factory=dict)

    @property
    def extent_xy(self) -> np.ndarray:
        """``(2, 2)`` xy min/max of the T1 mesh."""
        return self.t1.bounds[:, :2]

    @property
    def label_warning(self) -> str | None:
        """A warning when T1 has no face labelled building (every building rule -- the
        40 m priors, the completion of changed buildings, the street grid of new
        footprints -- then has nothing to work with), else None."""
        if "building" in self.t1.label_shares():
            return None
        how = (self.manifest.get("labels") or {}).get("from", "names")
        return (f"{self.root / 'scene.yaml'}: T1 has no face labelled building (labels.from: {how}; shares "
                f"{self.t1.label_shares()}); check the labels: changes are still detected, but building priors "
                f"and completion do not apply")

    @property
    def texture_notes(self) -> list[str]:
        """What the loader's texture budget reduced, per mesh ("t1: ...", "t2: ...")."""
        return [f"{k}: {n}" for k, m in (("t1", self.t1), ("t2", self.t2)) if m is not None for n in m.texture_notes]


def _read_manifest(root: Path) -> dict[str, Any]:
    path = root / "scene.yaml"
    if not root.is_dir():
        raise SceneError(f"{root}: scene bundle folder not found")
    if not path.is_file():
        raise SceneError(f"{path}: manifest not found (a scene bundle needs scene.yaml)")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise SceneError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise SceneError(f"{path}: expected a mapping at the top level")
    for key in ("name", "origin", "t1"):
        if key not in data:
            raise SceneError(f"{path}: missing key '{key}'")
    origin = data["origin"]
    if not isinstance(origin, dict) or not {"lat", "lon"} <= set(origin):
        raise SceneError(f"{path}: 'origin' must be a mapping with lat, lon (and alt)")
    frame = data.get("frame", "enu")
    if frame != "enu":
        raise SceneError(f"{path}: 'frame' must be 'enu', got {frame!r}")
    for key in ("t1_lighting", "t2_lighting"):
        if key in data and data[key] not in ("baked", "none"):
            raise SceneError(f"{path}: '{key}' must be 'baked' or 'none', got {data[key]!r}")
    return data


def _label_of_name(*names: str | None) -> int | None:
    """First UrbanBIS label name contained (case-insensitively) in the given names."""
    for name in names:
        if not name:
            continue
        low = name.lower()
        for label in LABELS:
            if label in low:
                return LABEL_ID[label]
    return None


def _decode_textures(mesh: "Mesh", pending: dict[int, Any], budget_mb: float | None) -> None:
    """Decode the materials' ``pending`` textures into ``mesh.materials``, each image once
    however many materials share it, reduced to fit ``budget_mb`` (None: no budget) by
    ``planning.texture_budget``; what was reduced goes to ``mesh.texture_notes``."""
    from planning import texture_budget as tb

    if not pending:
        return
    images: list[Any] = []
    slot: dict[int, int] = {}
    image_of_material = np.full(len(mesh.materials), -1, np.int64)
    for m, img in sorted(pending.items()):
        if id(img) not in slot:
            slot[id(img)] = len(images)
            images.append(img)
        image_of_material[m] = slot[id(img)]
    sizes = [(int(img.size[0]), int(img.size[1])) for img in images]
    texel = tb.texel_sizes(mesh.vertices, mesh.faces, mesh.uv, image_of_material[mesh.face_material], sizes)
    budget = math.inf if budget_mb is None else float(budget_mb) * 1e6
    plan = tb.plan_reductions(sizes, texel, budget)
    arrays = []
    for img, r in zip(images, plan):
        try:
            arrays.append(tb.decode_reduced(img, r.k))
        except (OSError, ValueError, SyntaxError) as exc:  # PIL's errors on a corrupt image
            w, h = sizes[len(arrays)]
            name = getattr(img, "filename", "") or f"{w} x {h} px"
            raise SceneError(f"a texture ({name}) cannot be decoded ({type(exc).__name__}: {exc})") from None
    for m, i in enumerate(image_of_material):
        if i >= 0:
            mesh.materials[m].texture = arrays[i]
    reduced = [(r, img) for r, img in zip(plan, images) if r.k > 1]
    if reduced:
        before = sum(3 * w * h for w, h in sizes) / 1e6
        after = sum(a.nbytes for a in arrays) / 1e6
        mesh.texture_notes.append(
            f"{len(reduced)} of {len(images)} textures reduced to fit "
            f"{'the renderer side limit of ' + str(tb.MAX_SIDE) + ' px' if budget_mb is None else f'{budget_mb:g} MB'} "
            f"({before:.0f} -> {after:.0f} MB decoded; factors {sorted({r.k for r, _ in reduced})}, "
            f"finest texel kept {min(r.texel_m * r.k for r in plan):.3f} m)")


@contextlib.contextmanager
def _dropped_images():
    """Collect what trimesh's glTF reader says, at debug level only, when it leaves an
    image out (KTX2 / Basis textures it cannot decode, an image PIL cannot open, a URI it
    cannot resolve): the mesh then loads untextured with no error, so the loader says so
    in ``Mesh.texture_notes`` instead. Yields the list of reasons, one per image."""
    reasons: list[str] = []

    class _Catch(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            msg = record.getMessage()
            if "ktx2" in msg:
                reasons.append("KTX2 texture, unsupported")
            elif "failed to load image" in msg:
                reasons.append("image data PIL cannot open")
            elif "unable to load image" in msg:
                reasons.append("image URI not found")

    from trimesh.util import log as logger  # the glTF reader's logger ("trimesh.util")

    level, propagate, shown = logger.level, logger.propagate, logger.getEffectiveLevel()

    class _Forward(logging.Handler):  # what the application's handlers saw before, no more
        def emit(self, record: logging.LogRecord) -> None:
            if record.levelno >= shown and propagate and logger.parent is not None:
                logger.parent.handle(record)

    handlers = [_Catch(logging.DEBUG), _Forward(logging.DEBUG)]
    for h in handlers:
        logger.addHandler(h)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False
    try:
        yield reasons
    finally:
        for h in handlers:
            logger.removeHandler(h)
        logger.setLevel(level)
        logger.propagate = propagate


def _material_of(visual, cache: dict[int, int], materials: list[Material], pending: dict[int, Any]) -> tuple[int, str | None]:
    """The index of ``visual``'s material in ``materials`` (added on first sight) and its
    name; a base colour texture is left undecoded in ``pending`` (material index -> PIL
    image) for ``_decode_textures``."""
    mat = getattr(visual, "material", None)
    if mat is None:
        key = -1
        if key not in cache:
            cache[key] = len(materials)
            materials.append(Material("default", np.ones(4, np.float32)))
        return cache[key], None
    key = id(mat)
    if key not in cache:
        name = getattr(mat, "name", None) or f"material_{len(materials)}"
        factor = getattr(mat, "baseColorFactor", None)
        tex = getattr(mat, "baseColorTexture", None)
        if factor is None and hasattr(mat, "diffuse"):  # SimpleMaterial (OBJ+MTL)
            factor = mat.diffuse
            tex = getattr(mat, "image", None)
        factor = np.ones(4) if factor is None else np.asarray(factor, dtype=np.float64)
        if factor.max() > 1.0:
            factor = factor / 255.0
        if factor.shape[0] == 3:
            factor = np.append(factor, 1.0)
        cache[key] = len(materials)
        materials.append(Material(name, factor.astype(np.float32), None))
        if tex is not None:
            pending[cache[key]] = tex
    return cache[key], getattr(mat, "name", None)


def load_mesh(path: Path, labels_spec: dict[str, Any] | None = None, root: Path | None = None,
              texture_budget_mb: float | None = DEFAULT_TEXTURE_BUDGET_MB, with_textures: bool = True) -> Mesh:
    """Load a labelled mesh (GLB/glTF, OBJ+MTL, PLY) into a ``Mesh`` in ENU metres.

    ``labels_spec`` is the manifest's ``labels`` mapping (from: names | face_property |
    points). Faces with no label are terrain. The decoded textures fit
    ``texture_budget_mb`` (``planning.texture_budget``; None: kept whole);
    ``with_textures=False`` decodes none (planning and evaluation never render).
    """
    import trimesh

    labels_spec = labels_spec or {"from": "names"}
    source = labels_spec.get("from", "names")
    if source not in ("names", "face_property", "points"):
        raise SceneError(f"labels.from must be names, face_property or points, got {source!r}")
    if not path.is_file():
        raise SceneError(f"{path}: mesh file not found")
    try:
        with _dropped_images() as dropped:
            loaded = trimesh.load(str(path), force="scene", process=False)
    except Exception as exc:  # trimesh raises many kinds on corrupt files
        raise SceneError(f"{path}: cannot be read as a mesh ({type(exc).__name__}: {exc})") from None

    verts, faces, labels, mats, uvs, cols, objs, names = [], [], [], [], [], [], [], []
    materials: list[Material] = []
    cache: dict[int, int] = {}
    pending: dict[int, Any] = {}  # material index -> its undecoded texture
    offset = 0
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry[geom_name]
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        v = trimesh.transform_points(np.asarray(geom.vertices, dtype=np.float64), transform)
        f = np.asarray(geom.faces, dtype=np.int64)
        nv, nf = len(v), len(f)
        visual = geom.visual
        mat_index, mat_name = _material_of(visual, cache, materials, pending)
        uv = getattr(visual, "uv", None)
        uv = np.full((nv, 2), np.nan, np.float32) if uv is None or len(uv) != nv else np.asarray(uv, np.float32)
        col = None
        if "_color" in geom.vertex_attributes:
            col = np.asarray(geom.vertex_attributes["_color"], dtype=np.float32)
        elif "color" in geom.vertex_attributes:
            col = np.asarray(geom.vertex_attributes["color"], dtype=np.float32)
        elif "color" in getattr(visual, "vertex_attributes", {}):  # glTF COLOR_0 next to a texture
            col = np.asarray(visual.vertex_attributes["color"], dtype=np.float32)
            col = col / 255.0 if np.asarray(visual.vertex_attributes["color"]).dtype == np.uint8 else col
        elif isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "vertex":
            col = np.asarray(visual.vertex_colors, dtype=np.float32)
        if col is not None and len(col) == nv:
            if col.max() > 1.0:
                col = col / 255.0
            if col.shape[1] == 3:
                col = np.concatenate([col, np.ones((nv, 1), np.float32)], axis=1)
        else:
            col = np.ones((nv, 4), np.float32)
            if isinstance(visual, trimesh.visual.ColorVisuals) and visual.kind == "face":
                # face colours: fold into per-vertex by unsharing is costly; keep a material tint
                fc = np.asarray(visual.face_colors, np.float32) / 255.0
                materials[mat_index] = Material(materials[mat_index].name, fc.mean(axis=0), None)
                pending.pop(mat_index, None)
        label = None
        if source == "names":
            label = _label_of_name(str(node), str(geom_name), mat_name, geom.metadata.get("name"))
        obj_index = len(names)
        names.append(str(node))
        verts.append(v)
        faces.append(f + offset)
        labels.append(np.full(nf, LABEL_ID["terrain"] if label is None else label, np.int8))
        mats.append(np.full(nf, mat_index, np.int32))
        uvs.append(uv)
        cols.append(col)
        objs.append(np.full(nf, obj_index, np.int32))
        if source == "face_property":
            labels[-1] = _face_property_labels(geom, path, labels_spec)
        offset += nv

    if not faces:
        raise SceneError(f"{path}: the mesh has no faces")
    mesh = Mesh(
        vertices=np.concatenate(verts),
        faces=np.concatenate(faces).astype(np.int32),
        face_labels=np.concatenate(labels),
        face_material=np.concatenate(mats),
        uv=np.concatenate(uvs),
        vertex_colors=np.concatenate(cols).astype(np.float32),
        materials=materials,
        face_object=np.concatenate(objs),
        object_names=names,
    )
    if not np.isfinite(mesh.vertices).all():
        raise SceneError(f"{path}: the mesh has non-finite vertex coordinates")
    if with_textures and dropped:
        mesh.texture_notes.append(
            f"{len(dropped)} image(s) the loader could not open and left out ({'; '.join(sorted(set(dropped)))}): "
            f"their faces render in their base colour only, untextured")
    try:
        _decode_textures(mesh, pending if with_textures else {}, texture_budget_mb)
    except SceneError as exc:
        raise SceneError(f"{path}: {exc}") from None
    if source == "points":
        mesh.face_labels = _point_labels(mesh, labels_spec, root or path.parent)
    return mesh


def _ids_map(labels_spec: dict[str, Any], where: str) -> dict[int, int]:
    ids = labels_spec.get("ids") or {i: n for i, n in enumerate(LABELS)}
    out: dict[int, int] = {}
    for key, name in ids.items():
        if str(name).lower() not in LABEL_ID:
            raise SceneError(f"{where}: labels.ids maps {key} to unknown label {name!r}; expected one of {', '.join(LABELS)}")
        out[int(key)] = LABEL_ID[str(name).lower()]
    return out


def _face_property_labels(geom, path: Path, labels_spec: dict[str, Any]) -> np.ndarray:
    ids = _ids_map(labels_spec, str(path))
    raw = None
    ply = geom.metadata.get("_ply_raw")
    if ply is not None and "face" in ply:
        data = ply["face"]["data"]
        names = data.keys() if isinstance(data, dict) else (data.dtype.names or ())
        if "label" in names:
            raw = np.asarray(data["label"]).reshape(-1)
    if raw is None and "label" in getattr(geom, "face_attributes", {}):
        raw = np.asarray(geom.face_attributes["label"]).reshape(-1)
    if raw is None or len(raw) != len(geom.faces):
        raise SceneError(f"{path}: labels.from is face_property but the mesh has no per-face 'label' property")
    unknown = sorted(set(np.unique(raw).tolist()) - set(ids))
    if unknown:
        raise SceneError(f"{path}: face labels {unknown} are not in labels.ids {sorted(ids)}")
    lut = np.zeros(max(ids) + 1, np.int8)
    for k, v in ids.items():
        lut[k] = v
    return lut[raw.astype(np.int64)]


def _point_labels(mesh: Mesh, labels_spec: dict[str, Any], root: Path) -> np.ndarray:
    """Labels from a labelled point cloud: each point votes for its nearest face; faces
    without votes take the label of the point nearest their centroid."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    rel = labels_spec.get("path")
    if not rel:
        raise SceneError("labels.from is points but labels.path is missing")
    ppath = (root / rel) if not Path(rel).is_absolute() else Path(rel)
    if not ppath.is_file():
        raise SceneError(f"{ppath}: labelled point file not found")
    ids = _ids_map(labels_spec, str(ppath))
    try:
        if ppath.suffix == ".npy":
            pts = np.load(ppath)
        elif ppath.suffix == ".ply":
            import trimesh

            pc = trimesh.load(str(ppath), process=False)
            raw = pc.metadata["_ply_raw"]["vertex"]["data"]
            pts = np.stack([raw["x"], raw["y"], raw["z"], raw["label"]], axis=1)
        else:
            pts = np.loadtxt(ppath, dtype=np.float64, ndmin=2)
    except Exception as exc:
        raise SceneError(f"{ppath}: cannot read labelled points x y z label ({exc})") from None
    if pts.ndim != 2 or pts.shape[1] < 4 or len(pts) == 0:
        raise SceneError(f"{ppath}: expected rows of x y z label")
    raw = pts[:, 3].astype(np.int64)
    unknown = sorted(set(np.unique(raw).tolist()) - set(ids))
    if unknown:
        raise SceneError(f"{ppath}: point labels {unknown} are not in labels.ids {sorted(ids)}")
    lut = np.zeros(max(ids) + 1, np.int8)
    for k, v in ids.items():
        lut[k] = v
    plabel = lut[raw]
    scene = mesh.raycasting_scene()
    res = scene.compute_closest_points(o3d.core.Tensor(pts[:, :3].astype(np.float32)))
    face = res["primitive_ids"].numpy().astype(np.int64)
    votes = np.zeros((mesh.n_faces, len(LABELS)), np.int32)
    np.add.at(votes, (face, plabel), 1)
    out = votes.argmax(axis=1).astype(np.int8)
    empty = votes.sum(axis=1) == 0
    if empty.any():
        centroids = mesh.triangles[empty].mean(axis=1)
        _, nn = cKDTree(pts[:, :3]).query(centroids)
        out[empty] = plabel[nn]
    return out


def load_bundle(root: str | Path, *, with_t2: bool = True, with_changes: bool = True,
                texture_budget_mb: float | None = DEFAULT_TEXTURE_BUDGET_MB, with_textures: bool = True) -> SceneBundle:
    """Load a scene bundle folder exactly as ``shared/design/scene-bundle.md`` specifies;
    each mesh's decoded textures fit ``texture_budget_mb`` (``planning.texture_budget``;
    ``with_textures=False``: none decoded, for planning and evaluation)."""
    root = Path(root)
    data = _read_manifest(root)
    labels_spec = data.get("labels") or {"from": "names"}
    if not isinstance(labels_spec, dict):
        raise SceneError(f"{root / 'scene.yaml'}: 'labels' must be a mapping")
    o = data["origin"]
    try:
        geo = Geo(float(o["lat"]), float(o["lon"]), float(o.get("alt", 0.0)))
    except (TypeError, ValueError):
        raise SceneError(f"{root / 'scene.yaml'}: origin lat/lon/alt must be numbers") from None
    if not (-90 <= geo.lat <= 90 and -180 <= geo.lon <= 180):
        raise SceneError(f"{root / 'scene.yaml'}: origin lat/lon out of range: {geo}")
    t1 = load_mesh(root / str(data["t1"]), labels_spec, root, texture_budget_mb, with_textures)
    t2 = None
    if with_t2 and data.get("t2"):
        t2 = load_mesh(root / str(data["t2"]), labels_spec, root, texture_budget_mb, with_textures)
    changes: list[GroundTruthChange] = []
    if with_changes:
        for i, ch in enumerate(data.get("changes") or []):
            if not isinstance(ch, dict) or "hull" not in ch:
                raise SceneError(f"{root / 'scene.yaml'}: changes[{i}] needs id, kind, hull")
            kind = ch.get("kind", "modified")
            if kind not in ("added", "removed", "modified"):
                raise SceneError(f"{root / 'scene.yaml'}: changes[{i}].kind must be added, removed or modified")
            hpath = root / str(ch["hull"])
            hull = load_mesh(hpath, {"from": "names"})
            changes.append(GroundTruthChange(str(ch.get("id", f"c{i + 1:02d}")), kind, hpath, hull.vertices, hull.faces))
    return SceneBundle(
        root=root,
        name=str(data["name"]),
        geo=geo,
        t1=t1,
        t2=t2,
        t1_lighting=data.get("t1_lighting", "baked"),
        t2_lighting=data.get("t2_lighting", "none"),
        changes=changes,
        manifest=data,
    )
