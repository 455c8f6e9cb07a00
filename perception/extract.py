"""3D change extraction from the nearest views (paper Sec. 5 and Algorithm 1 lines 9-10:
``{P_j^t} <- Reconstruct({I_{j-8..j}^T2}, {D_{j-8..j}})``, then the candidate nearest the
drone).

Revisit replaces DUSt3R with the known geometry:

1. Candidate points per view ``k`` of the recent sequence (at most ``recent_views``):
   raised T1 surface points seen inside the diff mask ``D_k`` (back-projected T1 depth at
   the refined pose: the volume of a removed or lowered building; T1 ground inside a mask
   lies under or behind an added structure and is left out) and the
   triangulated T2 points the ray-range comparison classified as changed (roofs of added
   or raised structure, the ground uncovered by a removed one).
2. Consistency across views (space carving over voxels of ``voxel_m``): a voxel is kept
   when, of the views that see it (inside the image, not hidden behind T1), at least
   ``min_view_support`` vote and at least 60 % of the votes fall inside the masks.
3. DBSCAN (open3d, ``cluster_eps_m``), then each cluster is filled down to the ground
   (a T1 terrain height model): a raised building's volume is the whole building, a
   removed one reaches down to the uncovered ground.
4. Clusters closer than ``merge_distance_m`` or stacked in plan view are merged; a cluster touching a T1
   building is completed with that building (``BuildingObjects``: the change volume of a
   raised, extended or removed building is the whole building); clusters with fewer than
   ``min_cluster_points`` points or a hull volume under ``min_change_volume_m3`` dropped.

``ChangeCluster.kind``: 'added' when triangulated T2 structure above T1 dominates,
'removed' when raised T1 structure without T2 support dominates, else 'mixed'.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose, backproject


@dataclass
class ChangeCluster:
    """A candidate change target: ``points (N, 3)`` ENU, ``kind`` 'added' | 'removed' |
    'mixed', ``volume`` of the convex hull (m^3)."""

    points: np.ndarray
    kind: str
    volume: float = 0.0

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)


@dataclass
class ViewRecord:
    """What extraction keeps of one processed frame (all at the detection scale):
    ``pose`` refined, ``K (3, 3)``, ``mask (h, w) bool`` fused diff mask, ``depth (h, w)``
    T1 z-depth at ``pose``, ``t2_changed (N, 3)`` triangulated T2 points classified changed
    with ``t2_sign (N,)`` +1 in front of T1 (added) / -1 behind (removed)."""

    view_id: int
    pose: Pose
    K: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    t2_changed: np.ndarray
    t2_sign: np.ndarray


class GroundModel:
    """Terrain height ``z(x, y)`` of T1: median height of the nearest terrain face
    centroids (all faces' lowest ones when nothing is labelled terrain)."""

    def __init__(self, mesh, max_points: int = 200_000):
        from scipy.spatial import cKDTree

        from planning.config import LABEL_ID

        cent = mesh.triangles.mean(axis=1)
        sel = mesh.face_labels == LABEL_ID["terrain"]
        pts = cent[sel] if sel.sum() >= 3 else cent[cent[:, 2] <= np.percentile(cent[:, 2], 20)]
        if len(pts) > max_points:
            pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
        self.z = pts[:, 2]
        self.tree = cKDTree(pts[:, :2])

    def height(self, xy: np.ndarray) -> np.ndarray:
        k = min(8, len(self.z))
        _, idx = self.tree.query(np.asarray(xy)[:, :2], k=k)
        idx = idx.reshape(len(xy), -1)
        return np.median(self.z[idx], axis=1)


class BuildingObjects:
    """T1 buildings as separate objects (``Mesh.face_object`` of building-labelled faces;
    a bundle whose buildings are one object gives no completion). A change cluster that
    touches an object with enough of its points (``contact_m``, ``min_fraction``) is
    completed with it: the change volume of a raised, extended or removed building is
    the whole building."""

    def __init__(self, mesh, max_objects_fraction: float = 0.2):
        from scipy.spatial import cKDTree

        from planning.config import LABEL_ID

        sel = np.flatnonzero(mesh.face_labels == LABEL_ID["building"])
        self.points = np.zeros((0, 3))
        self.group = np.zeros(0, np.int64)
        self.tree = None
        if not len(sel):
            return
        tri = mesh.vertices[mesh.faces[sel]]
        obj = mesh.face_object[sel].astype(np.int64)
        pts = np.concatenate([tri.reshape(-1, 3), tri.mean(axis=1)])
        grp = np.concatenate([np.repeat(obj, 3), obj])
        key = np.concatenate([np.floor(pts / 0.5).astype(np.int64), grp[:, None]], axis=1)
        _, first = np.unique(key, axis=0, return_index=True)
        first = np.sort(first)
        pts, grp = pts[first], grp[first]
        # one object holding most building faces is a merged mesh, not a building
        _, counts = np.unique(grp, return_counts=True)
        if counts.max() > max(1, max_objects_fraction * len(grp)) and len(counts) < 3:
            return
        self.points, self.group = pts, grp
        self.tree = cKDTree(self.points)

    def touching(self, cluster: np.ndarray, contact_m: float = 2.0, min_fraction: float = 0.02) -> list[int]:
        """Groups that at least ``min_fraction`` of the cluster's points (and 5) touch."""
        if self.tree is None or not len(cluster):
            return []
        d, idx = self.tree.query(cluster, k=1, distance_upper_bound=contact_m)
        hit = np.isfinite(d)
        if not hit.any():
            return []
        g, n = np.unique(self.group[idx[hit]], return_counts=True)
        return [int(a) for a, c in zip(g, n) if c >= max(5, min_fraction * len(cluster))]

    def points_of(self, group: int) -> np.ndarray:
        return self.points[self.group == group]


def _project(points: np.ndarray, rec: ViewRecord) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pc = rec.pose.world2cam(points)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = rec.K[0, 0] * pc[:, 0] / z + rec.K[0, 2]
        v = rec.K[1, 1] * pc[:, 1] / z + rec.K[1, 2]
    return u, v, z


def view_consistency(points: np.ndarray, from_t1: np.ndarray, views: list[ViewRecord], tolerance_px: int = 2,
                     behind: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Votes ``(N,)`` and mask hits ``(N,)`` of ``points (N, 3)`` over ``views``. T1
    points vote where T1 shows them (depth within 1.5 m + 1 %), T2 points where they are
    not behind T1. Masks are dilated by ``tolerance_px`` (pose residuals)."""
    import cv2

    votes = np.zeros(len(points), np.int32)
    hits = np.zeros(len(points), np.int32)
    behind = np.zeros(len(points), bool) if behind is None else np.asarray(behind, bool)
    for rec in views:
        h, w = rec.mask.shape
        u, v, z = _project(points, rec)
        inside = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
        idx = np.flatnonzero(inside)
        ui, vi = np.round(u[idx]).astype(int), np.round(v[idx]).astype(int)
        d = rec.depth[vi, ui]
        d = np.where(np.isfinite(d), d, np.inf)
        zi = z[idx]
        tol = 1.5 + 0.01 * zi
        # T1 points vote where T1 shows them; T2 points in front of T1 where not hidden;
        # T2 points behind T1 (uncovered ground, an excavation) lie behind T1 by nature:
        # they vote wherever they project (the T1 surface in front of them is what changed)
        seen = np.where(from_t1[idx], np.abs(d - zi) < tol, (zi < d + tol) | behind[idx])
        idx, ui, vi = idx[seen], ui[seen], vi[seen]
        m = rec.mask
        if tolerance_px:
            m = cv2.dilate(m.astype(np.uint8), np.ones((2 * tolerance_px + 1,) * 2, np.uint8)) > 0
        votes[idx] += 1
        hits[idx] += m[vi, ui]
    return votes, hits


def _voxel_unique(points: np.ndarray, source: np.ndarray, voxel: float) -> np.ndarray:
    """Indices of one point per (voxel, source)."""
    if not len(points):
        return np.zeros(0, np.int64)
    key = np.concatenate([np.floor(points / voxel).astype(np.int64), source[:, None].astype(np.int64)], axis=1)
    _, first = np.unique(key, axis=0, return_index=True)
    return np.sort(first)


def hull_volume(points: np.ndarray) -> float:
    from scipy.spatial import ConvexHull, QhullError

    if len(points) < 4:
        return 0.0
    try:
        return float(ConvexHull(points).volume)
    except (QhullError, ValueError):
        return 0.0


def _dbscan(points: np.ndarray, eps: float, min_points: int) -> np.ndarray:
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    return np.asarray(pc.cluster_dbscan(eps=eps, min_points=min_points, print_progress=False))


def _merge_groups(groups: list[np.ndarray], distance: float, overlap: float = 0.5) -> list[list[int]]:
    """Union-find over clusters whose closest points are within ``distance`` or whose
    plan-view bounding boxes overlap by ``overlap`` of the smaller one."""
    from scipy.spatial import cKDTree

    n = len(groups)
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    trees = [cKDTree(g) for g in groups]
    for i in range(n):
        for j in range(i + 1, n):
            lo_i, hi_i = groups[i].min(0), groups[i].max(0)
            lo_j, hi_j = groups[j].min(0), groups[j].max(0)
            # stacked parts of one change (a raised building: old roof below, new top
            # above) overlap in plan view even when far apart in height
            ov = np.maximum(0.0, np.minimum(hi_i[:2], hi_j[:2]) - np.maximum(lo_i[:2], lo_j[:2])).prod()
            ai, aj = np.prod(np.maximum(hi_i[:2] - lo_i[:2], 0.5)), np.prod(np.maximum(hi_j[:2] - lo_j[:2], 0.5))
            if ov >= overlap * min(ai, aj):
                parent[find(i)] = find(j)
                continue
            if np.any(lo_i - hi_j > distance) or np.any(lo_j - hi_i > distance):
                continue
            d, _ = trees[j].query(groups[i], k=1, distance_upper_bound=distance)
            if np.isfinite(d).any():
                parent[find(i)] = find(j)
    out: dict[int, list[int]] = {}
    for i in range(n):
        out.setdefault(find(i), []).append(i)
    return list(out.values())


def extract_changes(views: list[ViewRecord], ground: GroundModel, params, stride: int = 2,
                    buildings: BuildingObjects | None = None) -> list[ChangeCluster]:
    """Candidate change targets from ``views`` (the recent sequence, newest last); see the
    module docstring. ``params`` is a ``perception.config.DetectionParams``."""
    pts, src = [], []  # src: 0 = T1 surface in mask, 1 = T2 added, 2 = T2 removed (uncovered ground)
    for rec in views:
        if rec.mask.any():
            m = np.zeros_like(rec.mask)
            m[::stride, ::stride] = rec.mask[::stride, ::stride]
            m &= np.isfinite(rec.depth)
            if m.any():
                X = backproject(np.where(m, rec.depth, np.inf), rec.K, rec.pose)[m].astype(np.float64)
                # only raised T1 structure is evidence of its own (a removed volume); T1
                # ground in a mask is either under or behind an added structure, whose
                # extent the T2 points and the fill-down give without it
                X = X[X[:, 2] - ground.height(X) > params.range_threshold_m]
                pts.append(X)
                src.append(np.zeros(len(X), np.int8))
        if len(rec.t2_changed):
            pts.append(rec.t2_changed)
            src.append(np.where(rec.t2_sign > 0, 1, 2).astype(np.int8))
    if not pts:
        return []
    P = np.concatenate(pts)
    S = np.concatenate(src)
    keep = _voxel_unique(P, S, params.voxel_m)
    P, S = P[keep], S[keep]
    votes, hits = view_consistency(P, S == 0, views, behind=S == 2)
    ok = (votes >= min(params.min_view_support, len(views))) & (hits >= 0.6 * votes) & (hits >= 1)
    P, S = P[ok], S[ok]
    if len(P) < params.min_cluster_points:
        return []
    labels = _dbscan(P, params.cluster_eps_m, 4)
    groups, gsrc = [], []
    for lab in range(labels.max() + 1 if len(labels) else 0):
        sel = labels == lab
        groups.append(P[sel])
        gsrc.append(S[sel])
    if not groups:
        return []
    clusters = []
    for members in _merge_groups(groups, params.merge_distance_m):
        Q = np.concatenate([groups[i] for i in members])
        Qs = np.concatenate([gsrc[i] for i in members])
        if len(Q) < params.min_cluster_points:
            continue
        gz = ground.height(Q)
        above = Q[:, 2] - gz
        t1_raised = int(((Qs == 0) & (above > params.range_threshold_m)).sum())
        t1_raised += int(((Qs == 2) & (above < -params.range_threshold_m)).sum())  # dug out
        t2_added = int((Qs == 1).sum())
        # fill down to the ground: the change volume reaches the terrain (and up to it
        # from below: an excavation's volume is between the old and the new surface)
        off = np.abs(above) > 1.0
        down = Q[off].copy()
        down[:, 2] = gz[off]
        full = np.concatenate([Q, down]) if len(down) else Q
        if buildings is not None and params.complete_buildings:
            extra = [buildings.points_of(g) for g in buildings.touching(full)]
            if extra:
                full = np.concatenate([full] + extra)
        vol = hull_volume(full)
        if vol < params.min_change_volume_m3:
            continue
        if t2_added >= 2 * max(t1_raised, 1) or (t2_added > 0 and t1_raised == 0):
            kind = "added"
        elif t1_raised >= 2 * max(t2_added, 1) or (t1_raised > 0 and t2_added == 0):
            kind = "removed"
        else:
            kind = "mixed"
        clusters.append(ChangeCluster(full, kind, vol))
    return clusters


def nearest_cluster(clusters: list[ChangeCluster], position: np.ndarray) -> int | None:
    """Index of the cluster whose closest point is nearest ``position (3,)``."""
    if not clusters:
        return None
    d = [np.min(np.linalg.norm(c.points - position, axis=1)) for c in clusters]
    return int(np.argmin(d))
