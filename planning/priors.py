"""Prior change probabilities p_i (paper Eq. 1, ``q(s_i) = p_i`` outside detected changes;
supplementary Sec. A, table 'change probability': WUSU classes mapped to UrbanBIS labels).

Per label (``planning.config.PriorsConfig``, overridable in the config file):

    terrain, vehicle -> WUSU 'Road'          vegetation -> 'Woodland'
    water, boat      -> 'Lake'               bridge     -> 'Structure'
    building         -> 'Low building'  if its height <= building_split_m (40 m)
                        'High building' otherwise

Building height (``building_heights``): the height of a building above the local ground.
A building is a connected group of building-labelled faces of one source object
(``Mesh.face_object``; vertices merged by position at 1 cm so split-vertex exports still connect).
Its height is ``top z - ground z`` where ground z is the terrain surface straight below the
group's xy centroid (a vertical ray cast against the terrain faces), or, where no terrain lies
below, the lowest z of the group itself.

Pure functions: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from planning.config import LABEL_ID, LABELS, PriorsConfig
from planning.scene import Mesh


def label_prior_table(cfg: PriorsConfig) -> np.ndarray:
    """``(len(LABELS),)`` prior per label id; the building entry is the low-building value
    (``label_priors`` applies the height split)."""
    table = np.zeros(len(LABELS), np.float64)
    for name in LABELS:
        table[LABEL_ID[name]] = cfg.building_low if name == "building" else getattr(cfg, name)
    return table


def label_priors(labels: np.ndarray, building_height: np.ndarray | None, cfg: PriorsConfig) -> np.ndarray:
    """``(N,)`` prior p_i for labels ``(N,)`` (ids into ``LABELS``) and building heights ``(N,)``
    (metres; ignored where the label is not building; ``None`` = all buildings low)."""
    labels = np.asarray(labels)
    if labels.size and (labels.min() < 0 or labels.max() >= len(LABELS)):
        raise ValueError(f"label ids must lie in 0..{len(LABELS) - 1}, got {labels.min()}..{labels.max()}")
    p = label_prior_table(cfg)[labels.astype(np.int64)]
    if building_height is not None:
        h = np.asarray(building_height, dtype=np.float64)
        if h.shape != labels.shape:
            raise ValueError(f"building_height {h.shape} must match labels {labels.shape}")
        high = (labels == LABEL_ID["building"]) & (h > cfg.building_split_m)
        p[high] = cfg.building_high
    return p


def building_groups(mesh: Mesh) -> np.ndarray:
    """``(F,)`` building id per face (-1 for non-building faces): connected components of the
    building faces of each object, vertices merged by position (1 cm)."""
    is_b = mesh.face_labels == LABEL_ID["building"]
    out = np.full(mesh.n_faces, -1, np.int64)
    if not is_b.any():
        return out
    fb = np.flatnonzero(is_b)
    tri = mesh.faces[fb]
    # merge coincident vertices, and keep objects apart by pairing the vertex key with the object
    # position key at 1 cm: 21 bits per axis (21 km), packed in one int64
    q = np.round((mesh.vertices[tri.reshape(-1)] - mesh.vertices.min(axis=0)) * 100.0).astype(np.int64)
    q &= (1 << 21) - 1
    key = q[:, 0] | (q[:, 1] << 21) | (q[:, 2] << 42)
    _, pos_id = np.unique(key, return_inverse=True)
    obj = np.repeat(mesh.face_object[fb], 3).astype(np.int64)
    _, vid = np.unique(pos_id.reshape(-1) * (int(obj.max()) + 1) + obj, return_inverse=True)
    vid = vid.reshape(-1, 3)
    nf = len(fb)
    # two edges per face join its three vertices: components of that vertex graph (weak
    # connectivity, no transpose built) are the building parts; a face takes its first vertex's
    graph = sparse.coo_matrix((np.ones(2 * nf, np.int32), (vid[:, :2].reshape(-1), vid[:, 1:].reshape(-1))),
                              shape=(int(vid.max()) + 1,) * 2).tocsr()
    _, comp = connected_components(graph, directed=True, connection="weak")
    # numbered in the order of each building's first face
    _, first, inv = np.unique(comp[vid[:, 0]], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    out[fb] = rank[inv.reshape(-1)]
    return out


def building_heights(mesh: Mesh) -> np.ndarray:
    """``(F,)`` height above the local ground of the building each face belongs to (0 for
    faces that are not building)."""
    group = building_groups(mesh)
    heights = np.zeros(mesh.n_faces, np.float64)
    if (group < 0).all():
        return heights
    fb = np.flatnonzero(group >= 0)
    g = group[fb]
    ng = int(g.max()) + 1
    tri = mesh.triangles[fb]  # (Fb, 3, 3)
    top = np.full(ng, -np.inf)
    low = np.full(ng, np.inf)
    np.maximum.at(top, g, tri[:, :, 2].max(axis=1))
    np.minimum.at(low, g, tri[:, :, 2].min(axis=1))
    area = mesh.face_areas[fb] + 1e-9
    cxy = np.zeros((ng, 2))
    np.add.at(cxy, g, tri[:, :, :2].mean(axis=1) * area[:, None])
    cxy /= np.bincount(g, weights=area, minlength=ng)[:, None]
    ground = low.copy()
    terrain = mesh.face_labels == LABEL_ID["terrain"]
    if terrain.any():
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(mesh.vertices.astype(np.float32)),
            o3d.core.Tensor(mesh.faces[terrain].astype(np.uint32)),
        )
        z0 = float(mesh.vertices[:, 2].max()) + 10.0
        rays = np.zeros((ng, 6), np.float32)
        rays[:, :2] = cxy
        rays[:, 2] = z0
        rays[:, 5] = -1.0
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        hit = np.isfinite(t)
        ground[hit] = z0 - t[hit]
    heights[fb] = np.maximum(top - ground, 0.0)[g]
    return heights


def face_priors(mesh: Mesh, cfg: PriorsConfig) -> np.ndarray:
    """``(F,)`` prior p per face of ``mesh`` (labels + building height split)."""
    return label_priors(mesh.face_labels, building_heights(mesh), cfg)
