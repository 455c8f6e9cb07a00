"""3D change extraction from the nearest views (paper Sec. 5 and Algorithm 1 lines 9-10:
``{P_j^t} <- Reconstruct({I_{j-8..j}^T2}, {D_{j-8..j}})``, then the candidate nearest the
drone).

Revisit replaces DUSt3R with the known geometry:

1. Candidate points per view ``k`` of the recent sequence (at most ``recent_views``):
   raised T1 surface points seen inside the diff mask ``D_k`` (back-projected T1 depth at
   the refined pose: the volume of a removed or lowered building; T1 ground inside a mask
   lies under or behind an added structure and is left out, except over dug T2 points,
   where it is the top of an excavation; T1 vegetation is no evidence: trees differ with
   season and wind) and the triangulated T2 points the ray-range comparison classified
   as changed (roofs of added or raised structure, the ground uncovered by a removed one).
   T2 refutes T1: a T1 point with a triangulated T2 point agreeing with T1 within
   ``refute_m`` is still there (a view's occlusion artefact or a mask's spill).
2. Consistency across views (space carving over voxels of ``voxel_m``): a voxel is kept
   when, of the views that see it (inside the image, not hidden behind T1), at least
   ``min_view_support`` vote and at least 60 % of the votes fall inside the masks; a T1
   point hidden from a view by detected new structure (``Occluder``) gets no vote from it.
3. DBSCAN (open3d, ``cluster_eps_m``); clusters closer than ``merge_distance_m`` or
   stacked in plan view are merged. A cluster with new structure takes the masks' extent
   at its roof height (``roof_plane_points``, checked by the same consistency): sparse
   T2 points fix a roof's height but cover part of a weakly textured roof, the masks
   cover all of it; clusters whose roof extents overlap in plan by half are one roof
   (``merge_roofs``). Uncovered ground at ground level is dropped (no volume); the same
   DBSCAN over what is left drops the points it leaves alone (``drop_strays``). Each cluster
   is filled down to the ground (a T1 terrain height model): a raised building's volume
   is the whole building, a removed one reaches down to the uncovered ground.
4. A cluster is completed with a T1 building it involves (``BuildingObjects.touching``:
   new structure attached to it -- triangulated points on it, or an extension's roof
   extent standing against its wall --, or the cluster covers part of its roof; a mask
   spilling onto a neighbour's facade does not): the change volume of a raised, extended
   or removed building is the whole building (the bundle contract's ground truth of a
   modified building: the union of old and new). A building is the union of the source
   objects that are its parts (``building_units``: a roof and its walls exported apart).
   A cluster completed with two or more buildings is one change per building
   (``_building_parts``, ``perception.split_by_building``: neighbours that share a wall);
   ``area_building_changes`` applies the same cut to a whole tracked area at the end.
   Clusters with fewer than ``min_cluster_points`` points or a hull volume under
   ``min_change_volume_m3`` dropped.

``ChangeCluster.kind``: 'added' when triangulated T2 structure above T1 dominates,
'removed' when raised T1 structure without T2 support dominates, else 'mixed'.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from perception.geometry import Pose, backproject, project_points
from planning.config import LABEL_ID
from planning.priors import building_groups

VEGETATION = LABEL_ID["vegetation"]
BRIDGE = LABEL_ID["bridge"]


@dataclass
class ChangeCluster:
    """A candidate change target: ``points (N, 3)`` ENU, ``kind`` 'added' | 'removed' |
    'mixed', ``volume`` of the convex hull (m^3); ``evidence``: point counts by source
    (``t1_raised``, ``t2_added``, ``t2_dug``), ``points`` before completion and the T1
    building objects it was completed with (``completed``), for the log; ``cameras``
    where the views that saw it stood."""

    points: np.ndarray
    kind: str
    volume: float = 0.0
    evidence: dict = field(default_factory=dict)
    cameras: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """``(K, 3)`` positions of the views it was extracted from"""
    core: np.ndarray | None = None
    """``(M, 3)`` the evidence itself: the consistent change points and roof extent before
    the fill to the ground and the completion with T1 buildings (None: all ``points``);
    what the flight's confirmation (``perception.confirm``) tests"""

    uncompleted: np.ndarray | None = None
    """``(L, 3)`` ``points`` before the completion with T1 buildings (None: not completed);
    what a tracked area takes in where it does not take the completion
    (``track.TargetTracker`` ``guard_completion``)"""

    @property
    def evidence_points(self) -> np.ndarray:
        return self.points if self.core is None else self.core

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)


@dataclass
class ViewRecord:
    """What extraction keeps of one processed frame (all at the detection scale):
    ``pose`` refined, ``K (3, 3)``, ``mask (h, w) bool`` fused diff mask, ``depth (h, w)``
    T1 z-depth at ``pose``, ``t2_changed (N, 3)`` triangulated T2 points classified changed
    with ``t2_sign (N,)`` +1 in front of T1 (added) / -1 behind (removed), ``t2_same (M, 3)``
    triangulated T2 points that agree with T1 (the T1 surface is still there), ``label
    (h, w)`` the T1 label render (-1 sky) or None, ``judged (h, w) bool`` the pixels where
    the view could tell a change -- the T1 surface there lies in an aligned partner's
    image, or the mask holds them -- or None (everywhere)."""

    view_id: int
    pose: Pose
    K: np.ndarray
    mask: np.ndarray
    depth: np.ndarray
    t2_changed: np.ndarray
    t2_sign: np.ndarray
    t2_same: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    label: np.ndarray | None = None
    judged: np.ndarray | None = None
    t2_swept: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """new horizontal surface found by the roof sweep (``perception.geometry.roof_sweep``):
    new structure for the roof extent and the change's kind, not for naming the T1
    building it involves (a window correlation puts points at a facade's foot too)"""
    replaced: np.ndarray | None = None
    """``(h, w) bool`` T1 trees the capture no longer shows (``detect.vegetation_replaced``):
    mask pixels for a new roof's extent only (``roof_plane_points``), or None"""
    receded: np.ndarray | None = None
    """``(h, w) bool`` the mask's regions where what changed lies behind T1 -- a removal, an
    excavation (``detect.receded_regions``): no pixels for a new roof's extent, or None"""
    geometric: np.ndarray | None = None
    """``(h, w) bool`` the geometric cue's mask, before the appearance cue extends it
    (``detect.fuse``), or None (then ``mask``): what a new roof's feet are judged on"""

    def receded_regions(self, min_points: int = 5, max_front: float = 0.2) -> np.ndarray | None:
        """The mask's regions where what changed lies behind T1 (``detect.receded_regions``)
        from the view's own triangulated changed points (new structure: ``t2_sign > 0`` and
        the swept roofs), or None where there are none."""
        from perception.detect import receded_regions

        def uv(points):
            u, v, z = project_points(np.asarray(points, float).reshape(-1, 3), self.K, self.pose)
            return np.column_stack([u, v])[z > 0]

        sign = np.asarray(self.t2_sign).reshape(-1)
        front = np.concatenate([uv(self.t2_changed[sign > 0]), uv(self.t2_swept)])
        out = receded_regions(self.mask, front, uv(self.t2_changed[sign < 0]), min_points, max_front)
        return out if out.any() else None

    def foot_mask(self) -> np.ndarray:
        """The pixels a roof point's foot reads changed in: the geometric cue's mask (a new
        building's shadow beside it changes its appearance, not its geometry)."""
        return self.mask if self.geometric is None else self.geometric

    def roof_mask(self) -> np.ndarray:
        """The pixels a new roof's extent may take: the mask less its receded regions, and
        the replaced trees."""
        m = self.mask if self.receded is None else self.mask & ~self.receded
        return m if self.replaced is None else m | self.replaced


@dataclass
class Occluder:
    """New structure as a convex volume (the hull of an extracted cluster with new
    structure): facets ``A x <= b`` and the plan footprint ``A2 xy <= b2``. A T1 point
    that a view sees through it is hidden from that view in T2: the view's mask there
    shows the new structure, not a removal (measured on a 0.4 km^2 city: an 80 m
    extension hid its neighbours' roofs from the views beside it, and 7 of them became
    false 'removed' hulls)."""

    A: np.ndarray
    b: np.ndarray
    A2: np.ndarray
    b2: np.ndarray
    lo: np.ndarray
    hi: np.ndarray

    @classmethod
    def from_points(cls, points: np.ndarray, grow_m: float = 2.0) -> "Occluder | None":
        """The hull of ``points (N, 3)`` grown by ``grow_m``: sparse points under-cover a
        structure's edges (measured: an extension's hull 3 m short of its wall)."""
        from scipy.spatial import ConvexHull, QhullError

        points = np.asarray(points, dtype=np.float64)
        try:
            h3, h2 = ConvexHull(points), ConvexHull(points[:, :2])
        except (QhullError, ValueError):
            return None
        return cls(h3.equations[:, :3], grow_m - h3.equations[:, 3], h2.equations[:, :2], grow_m - h2.equations[:, 2],
                   points.min(0) - grow_m, points.max(0) + grow_m)

    def under(self, X: np.ndarray, margin_m: float = 1.0) -> np.ndarray:
        """``(N,) bool``: points within ``margin_m`` of the footprint in plan (the old roof
        under a raised building's new floors, a facade an extension covers): the new
        structure hides them because it *is* the change there."""
        return np.all(X[:, :2] @ self.A2.T - self.b2 <= margin_m, axis=1)

    def hides(self, origin: np.ndarray, X: np.ndarray, margin_m: float = 1.0) -> np.ndarray:
        """``(N,) bool``: the segment from ``origin (3,)`` to each of ``X (N, 3)`` passes
        through the volume before the last ``margin_m`` (Cyrus-Beck clipping)."""
        out = np.zeros(len(X), bool)
        if not len(X):
            return out
        o = np.asarray(origin, dtype=np.float64)
        near = np.all(np.minimum(X, o) <= self.hi, axis=1) & np.all(np.maximum(X, o) >= self.lo, axis=1)
        idx = np.flatnonzero(near)
        if not len(idx):
            return out
        d = X[idx] - o
        num = self.b - self.A @ o  # (F,): A (o + t d) <= b  <=>  t (A d) <= num
        den = d @ self.A.T  # (n, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num / den
        enter = np.max(np.where(den < -1e-12, t, -np.inf), axis=1, initial=-np.inf)
        leave = np.min(np.where(den > 1e-12, t, np.inf), axis=1, initial=np.inf)
        outside = np.any((np.abs(den) <= 1e-12) & (num < 0), axis=1)
        t1 = 1.0 - margin_m / np.maximum(np.linalg.norm(d, axis=1), 1e-9)
        out[idx] = (np.maximum(enter, 0.0) < np.minimum(leave, t1)) & ~outside
        return out


def new_structure_occluders(clusters: list["ChangeCluster"], min_points: int) -> list[Occluder]:
    """Occluders of the clusters with new structure (``t2_added >= min_points``)."""
    out = []
    for c in clusters:
        if c.evidence.get("t2_added", 0) >= min_points:
            o = Occluder.from_points(c.points)
            if o is not None:
                out.append(o)
    return out


def area_occluders(areas: list) -> list[tuple[int, Occluder]]:
    """``(index, Occluder)`` of the change areas with new structure (kind 'added' or
    'mixed'; anything with ``points`` and ``kind``: ``ChangeCluster``, ``track.Target``)."""
    return [(i, o) for i, a in enumerate(areas) if a.kind in ("added", "mixed")
            for o in [Occluder.from_points(a.points)] if o is not None]


def _plan_overlap(lo_a: np.ndarray, hi_a: np.ndarray, lo_b: np.ndarray, hi_b: np.ndarray) -> float:
    """Overlap of two plan-view bounding boxes as a fraction of the smaller (sides of at
    least 0.5 m)."""
    ov = np.maximum(0.0, np.minimum(hi_a[:2], hi_b[:2]) - np.maximum(lo_a[:2], lo_b[:2])).prod()
    small = min(np.prod(np.maximum(hi_a[:2] - lo_a[:2], 0.5)), np.prod(np.maximum(hi_b[:2] - lo_b[:2], 0.5)))
    return float(ov / small)


def remember_occluders(memory: list[Occluder], found: list[Occluder], max_count: int = 64,
                       overlap: float = 0.5) -> list[Occluder]:
    """``memory`` with ``found`` added: a new occluder replaces the ones whose plan
    bounding box overlaps it by ``overlap`` of the smaller (a later, fuller view of the
    same structure); the oldest go beyond ``max_count``."""
    out = list(memory)
    for o in found:
        keep = []
        for m in out:
            if _plan_overlap(o.lo, o.hi, m.lo, m.hi) < overlap:
                keep.append(m)
        out = keep + [o]
    return out[-max_count:]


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


def face_points(tri: np.ndarray, spacing_m: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """``(points (M, 3), face (M,))``: the vertices and centroids of triangles ``tri (N, 3,
    3)`` and points over the large ones (about one per ``spacing_m``^2, seeded), so a coarse
    mesh's roof (two triangles of a box) is represented over its whole area."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    n = np.minimum(np.ceil(area / spacing_m**2).astype(np.int64), 4000)
    n[area < 2 * spacing_m**2] = 0
    rng = np.random.default_rng(0)
    fi = np.repeat(np.arange(len(tri)), n)
    r1, r2 = rng.random(len(fi)), rng.random(len(fi))
    flip = r1 + r2 > 1
    r1, r2 = np.where(flip, 1 - r1, r1), np.where(flip, 1 - r2, r2)
    t = tri[fi]
    extra = t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])
    faces = np.arange(len(tri))
    return np.concatenate([tri.reshape(-1, 3), tri.mean(axis=1), extra]), np.concatenate([np.repeat(faces, 3), faces, fi])


ROOF_CUT_M = 1.5
"""A new roof's extent from the masks loses its points within this of a T1 building the
change does not involve (``BuildingObjects.over_others``; step 7)."""
ABUT_M = 1.5
"""How near a building's surface triangulated new structure stands when it is built against
that building (``BuildingObjects.touching``): on a demo flight the nearest triangulated point
of each annex cluster lay 0.4-1.3 m from its own building's wall, and the annex's points
nearest the neighbour across the 1.4 m gap 1.7-1.9 m from it"""


NOTCH_MARGIN_M = 3.0
"""How far past a building's plan rectangle (its minimum-area rectangle) an annex filling its
notch may reach (``BuildingObjects.notch_of``): the generator's annexes and real ones stand out of the notch
by a few metres (3.2 m on ``scene synth --size 350 --seed 101``)"""


class BuildingObjects:
    """T1 buildings as separate objects: connected pieces of the building-labelled faces
    of each source object (``planning.priors.building_groups``, so the buildings of one
    merged mesh come apart), the parts of one building joined again by
    ``building_units``; in a merged mesh (``merged``) the pieces cut at their roofs
    (``roof_segments``); where one piece holds nearly all, no completion. A change
    cluster that touches an object with enough of its points (``contact_m``,
    ``min_fraction``) is completed with it: the change volume of a raised, extended or
    removed building is the whole building."""

    def __init__(self, mesh, max_objects_fraction: float = 0.2, spacing_m: float = 1.0, merged_pieces: int = 3,
                 notch: bool = True):
        from scipy.spatial import cKDTree

        from planning.config import LABEL_ID

        self.notch = bool(notch)  # ``notch_of`` in ``touching`` (``perception.notch_completion``)
        self._rects: dict[int, tuple | None] = {}  # ``_rectangle`` per group

        sel = np.flatnonzero(mesh.face_labels == LABEL_ID["building"])
        self.points = np.zeros((0, 3))
        self.normals = np.zeros((0, 3))  # unit normal of each point's face (perception.walls)
        self.group = np.zeros(0, np.int64)
        self.tree = None
        self.merged = False
        if not len(sel):
            return
        tri = mesh.vertices[mesh.faces[sel]]
        # connected pieces of each source object: a merged mesh's buildings come apart too
        obj = building_groups(mesh)[sel]
        pts, fi = face_points(tri, spacing_m)
        grp = obj[fi]
        key = np.concatenate([np.floor(pts / 0.5).astype(np.int64), grp[:, None]], axis=1)
        _, first = np.unique(key, axis=0, return_index=True)
        first = np.sort(first)
        pts, grp, fi = pts[first], grp[first], fi[first]
        # one object holding most building faces is a merged mesh, not a building
        _, counts = np.unique(grp, return_counts=True)
        if counts.max() > max(1, max_objects_fraction * len(grp)) and len(counts) < 3:
            return
        # a merged mesh: most building pieces lie in objects of ``merged_pieces`` or more
        # separate pieces (one mesh per label, per material or per tile, a reconstruction; a
        # city model's objects hold one or two). Neighbours that share a wall are one
        # connected piece there, cut at their roofs (``roof_segments``); else the parts of
        # one building are joined
        src = mesh.face_object[sel].astype(np.int64)
        owner = np.unique(np.stack([src, obj], axis=1), axis=0)[:, 0]  # the object of each piece
        per_object = np.bincount(owner - owner.min())
        self.merged = bool(len(owner) and (per_object[owner - owner.min()] >= merged_pieces).mean() > 0.5)
        self.points = pts
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        n = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.normals = n[fi]
        if self.merged:
            self.group = roof_segments(pts, grp, n[fi, 2])
        else:
            self.group = building_units(pts, grp)
        self.tree = cKDTree(self.points)

    def touching(self, cluster: np.ndarray, contact_m: float = 2.0, min_fraction: float = 0.02,
                 new_structure: np.ndarray | None = None, min_coverage: float = 0.3,
                 roof_extent: np.ndarray | None = None, abut_m: float = ABUT_M) -> list[int]:
        """Groups that at least ``min_fraction`` of the cluster's points (and 5) touch, and
        that the change involves as a whole: either new structure (``new_structure``,
        triangulated T2 points above T1: an extension or a raise) touches it with 5
        points; or it is the one building that the most (and 5) points of the new roof
        (``roof_extent``: its extent from the masks where no T1 roof is, with the
        triangulated points) touch, as an extension's roof touches the wall it stands
        against -- of the buildings the triangulated new structure abuts (within
        ``abut_m``), where it abuts any, and none where it stands between two buildings
        near neither: the masks' extent spills over a street gap, the triangulated points
        do not; or the cluster's points at roof height cover at least ``min_coverage``
        of the object's roof (its points within 1.5 m of its top, within ``contact_m``):
        a removed or raised building's old roof is inside every view's mask, while a mask
        that spills from a change onto a neighbour's facade touches the neighbour without
        reaching its roof (measured on the demo scene: the facade beside a removed
        building). Where new structure hit no building so, the building whose notch it fills
        (``notch_of``) is taken whether the cluster touches it or not."""
        from scipy.spatial import cKDTree

        if self.tree is None or not len(cluster):
            return []
        touch = self._contacts(cluster, contact_m)
        out = []
        new = self._contacts(new_structure, contact_m)
        new_hit = {a for a, c in new.items() if c >= 5}
        roof = self._contacts(roof_extent, contact_m)
        if roof_extent is not None and len(roof_extent) and (roof or new):
            # an extension stands against its building: of the new roof's points off any
            # T1 roof, the most lie next to that building's wall; a neighbour across a gap
            # gets fewer (demo scene: an annex 1.4 m from the next building)
            both = {a: roof.get(a, 0) + new.get(a, 0) for a in roof.keys() | new.keys()}
            # the triangulated points outrank the masks' extent: a view half past the site's
            # edge saw an annex's far edge, its mask spilled over the 1.4 m gap onto the
            # neighbour's wall (18-19 roof points there, 3 at the annex's own building) while its
            # triangulated points stood only against the annex's building (4, all within 1.5
            # m; the neighbour's nearest 1.7 m away), and the neighbour was completed into the
            # extension (demo, simulation seed 2: IoU 0.30, docs/perception.md)
            abut = {a for a, c in self._contacts(new_structure, abut_m).items() if c >= 2}
            lead = sorted(new.values(), reverse=True)[:2]
            if abut:
                both = {a: c for a, c in both.items() if a in abut}
            elif len(lead) == 2 and lead[0] < 2 * lead[1]:
                # the triangulated points stand between two buildings, near neither (an
                # infill, or an annex's edge across a gap): nothing to complete from the
                # masks (the same flight, frame 99: 3 points by each, the mask's 5 by the
                # neighbour)
                both = {}
            best = max(both, key=both.get) if both else None
            if best is not None and both[best] >= 5 and list(both.values()).count(both[best]) == 1:
                new_hit.add(best)
        notch = self.notch_of(new_structure) if not new_hit else None
        if notch is not None:  # new structure in one building's notch, short of its walls
            out.append(notch)
        for a, c in touch.items():
            if a in out:
                continue
            if c < max(5, min_fraction * len(cluster)):
                continue
            if a not in new_hit:
                pts = self.points_of(a)
                top = pts[:, 2].max()
                pts = pts[pts[:, 2] >= top - 1.5]  # its roof
                # ... covered by cluster points at roof height: a facade reaching up to the
                # roof touches only a band along its edge
                at_roof = cluster[(cluster[:, 2] >= top - 1.5) & (cluster[:, 2] <= top + 1.5)]
                if len(at_roof) < 5:
                    continue
                dd, _ = cKDTree(at_roof).query(pts, k=1, distance_upper_bound=contact_m)
                if np.isfinite(dd).mean() < min_coverage:
                    continue
            out.append(a)
        return out

    def notch_of(self, new_structure: np.ndarray | None, margin_m: float = NOTCH_MARGIN_M, inside: float = 0.8,
                 within: float = 0.25, others: float = 0.3, max_fill: float = 0.9, reach_m: float = 15.0,
                 above_m: float = 2.0) -> int | None:
        """The building whose notch the new structure fills. A building's rectangle is the
        minimum-area rectangle of its plan (OpenCV ``minAreaRect``); its *fill* the share of
        the rectangle its plan covers (1 m cells). The one building, of fill under
        ``max_fill`` (an L or a U, not a box), whose rectangle holds ``within`` of the new
        structure's points and, grown by ``margin_m``, ``inside`` of them, no other building's
        grown rectangle holding ``others`` of them, and whose top the new structure does not
        pass by more than ``above_m`` (an annex in an L's notch, not a tower in a
        courtyard). Why: an annex built into the notch of an L-shaped building stands against
        the notch's inner walls, but where those are in the building's shadow or hidden from
        the partners, its triangulated points and the masks' roof extent stop metres short of
        them, nothing touches the building, and the change is reported as the annex alone --
        under a tenth of the ground truth's old-and-new union (``scene synth --size 350 --seed
        101 --relief 20``: the annex's points 2.5-6 m from the notch's walls, 4 m from the
        neighbour across the street; docs/perception.md "An annex in a notch"). None when no
        building qualifies, or the points are fewer than 5."""
        if not self.notch or self.tree is None or new_structure is None or len(new_structure) < 5:
            return None
        pts = np.asarray(new_structure, np.float64)
        xy = pts[:, :2]
        centre = xy.mean(axis=0)
        spread = float(np.max(np.linalg.norm(xy - centre, axis=1)))
        near = self._plan_tree().query_ball_point(centre, reach_m + spread)
        if not near:
            return None
        share, rects = {}, {}
        for g in np.unique(self.group[np.asarray(near, np.int64)]):
            r = self._rectangle(int(g))
            if r is None:
                continue
            centre_g, axes, half, _, _ = rects[int(g)] = r
            sd = np.max(np.abs((xy - centre_g) @ axes.T) - half, axis=1)  # <= 0 inside the rectangle
            share[int(g)] = (float(np.mean(sd <= margin_m)), float(np.mean(sd <= 0.0)))
        if not share:
            return None
        best = max(share, key=lambda g: share[g][0])
        if (share[best][0] < inside or share[best][1] < within or rects[best][3] >= max_fill
                or any(v[0] >= others for g, v in share.items() if g != best)):
            return None
        if float(np.median(pts[:, 2])) > rects[best][4] + above_m:
            return None
        return best

    def _rectangle(self, group: int):
        """``(centre (2,), axes (2, 2), half sides (2,), fill, top z)`` of a building's plan
        (``notch_of``), cached; None for a degenerate plan."""
        import cv2

        cache = self._rects
        if group not in cache:
            pts = self.points_of(group)
            out = None
            if len(pts) >= 3:
                (cx, cy), (w, h), ang = cv2.minAreaRect(pts[:, :2].astype(np.float32))
                if w >= 1.0 and h >= 1.0:
                    a = np.radians(ang)
                    axes = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
                    cells = np.unique(np.floor((pts[:, :2] - [cx, cy]) @ axes.T).astype(np.int64), axis=0)
                    out = (np.array([cx, cy]), axes, np.array([w / 2.0, h / 2.0]), len(cells) / max(w * h, 1.0),
                           float(pts[:, 2].max()))
            cache[group] = out
        return cache[group]

    def _contacts(self, points: np.ndarray | None, contact_m: float) -> dict[int, int]:
        """Building id -> how many of ``points`` have it nearest within ``contact_m``."""
        if points is None or not len(points):
            return {}
        d, idx = self.tree.query(points, k=1, distance_upper_bound=contact_m)
        g, n = np.unique(self.group[idx[np.isfinite(d)]], return_counts=True)
        return {int(a): int(c) for a, c in zip(g, n)}

    def points_of(self, group: int) -> np.ndarray:
        return self.points[self.group == group]

    def _plan_tree(self):
        """The buildings' points in plan (x, y), a KD-tree built once."""
        from scipy.spatial import cKDTree

        if getattr(self, "_xy_tree", None) is None:
            self._xy_tree = cKDTree(self.points[:, :2])
        return self._xy_tree

    def new_structure(self, points: np.ndarray, ground: GroundModel, threshold_m: float, over_m: float = 1.0) -> np.ndarray:
        """``(N,) bool``: ``points`` standing where T1 has nothing -- off every building's
        plan (within ``over_m``) and ``threshold_m`` over the terrain, or over a building
        and ``threshold_m`` over its top."""
        points = np.asarray(points, np.float64)
        if self.tree is None or not len(points):
            return np.zeros(len(points), bool)
        if getattr(self, "_tops", None) is None:
            self._tops = np.full(int(self.group.max()) + 1, -np.inf)
            np.maximum.at(self._tops, self.group, self.points[:, 2])
        d, idx = self._plan_tree().query(points[:, :2], k=1, distance_upper_bound=over_m)
        over = np.isfinite(d)
        top = np.where(over, self._tops[self.group[np.minimum(idx, len(self.group) - 1)]], -np.inf)
        return np.where(over, points[:, 2] > top + threshold_m,
                        points[:, 2] - ground.height(points) > threshold_m)

    def against_wall(self, points: np.ndarray, reach_m: float, min_points: int = 5, below_m: float = 1.0) -> int | None:
        """The one building that ``points (N, 3)`` (new structure) stand against: the most
        of them, at least ``min_points`` and no tie, within ``reach_m`` of it in plan, and its
        top no lower than theirs less ``below_m`` (a wall at least as tall as the new roof);
        None otherwise."""
        if self.tree is None or not len(points):
            return None
        points = np.asarray(points, np.float64)
        d, idx = self._plan_tree().query(points[:, :2], k=1, distance_upper_bound=reach_m)
        ok = np.isfinite(d)
        if ok.sum() < min_points:
            return None
        g, n = np.unique(self.group[idx[ok]], return_counts=True)
        best = int(g[np.argmax(n)])
        if n.max() < min_points or (n == n.max()).sum() > 1:
            return None
        return best if self.points_of(best)[:, 2].max() >= points[:, 2].max() - below_m else None

    def over_others(self, points: np.ndarray, allowed: list[int], radius_m: float = ROOF_CUT_M) -> np.ndarray:
        """``(N,) bool``: points whose plan position is within ``radius_m`` of a building
        not in ``allowed`` (over its roof or against its walls)."""
        if self.tree is None or not len(points):
            return np.zeros(len(points), bool)
        d, idx = self._plan_tree().query(np.asarray(points)[:, :2], k=1, distance_upper_bound=radius_m)
        hit = np.isfinite(d)
        out = np.zeros(len(points), bool)
        out[hit] = ~np.isin(self.group[idx[hit]], np.asarray(allowed, np.int64))
        return out


def view_consistency(points: np.ndarray, from_t1: np.ndarray, views: list[ViewRecord], tolerance_px: int = 2,
                     behind: np.ndarray | None = None, occluders: list[Occluder] | tuple = (),
                     ignore=None, judged_only: bool = False, roof_masks: bool = False,
                     foot_masks: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Votes ``(N,)`` and mask hits ``(N,)`` of ``points (N, 3)`` over ``views``. T1
    points vote where T1 shows them (depth within 1.5 m + 1 %) and no new structure
    (``occluders``) stands between them and the camera, T2 points where they are not
    behind T1. Masks are dilated by ``tolerance_px`` (pose residuals). ``ignore``: a
    function of a view giving ``(N,)`` bool, the points that view does not vote on.
    ``judged_only``: a view votes only where it could tell a change (``ViewRecord.judged``:
    a partner's image reaches the pixel); otherwise wherever it shows the point.
    ``roof_masks``: a view's mask is ``ViewRecord.roof_mask`` (a new roof's extent);
    ``foot_masks``: ``ViewRecord.foot_mask`` (a roof point's foot)."""
    import cv2

    votes = np.zeros(len(points), np.int32)
    hits = np.zeros(len(points), np.int32)
    behind = np.zeros(len(points), bool) if behind is None else np.asarray(behind, bool)
    # T1 points each occluder can hide (not those it stands on: they are its change)
    hideable = [np.asarray(from_t1, bool) & ~o.under(points) for o in occluders]
    for rec in views:
        h, w = rec.mask.shape
        u, v, z = project_points(points, rec.K, rec.pose)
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
        if ignore is not None:
            seen &= ~ignore(rec)[idx]
        if judged_only and rec.judged is not None:
            judged = rec.judged if not (roof_masks and rec.replaced is not None) else rec.judged | rec.replaced
            seen &= judged[vi, ui]
        for o, can in zip(occluders, hideable):
            c = np.flatnonzero(seen & can[idx])
            if len(c):
                seen[c[o.hides(rec.pose.position, points[idx[c]])]] = False
        idx, ui, vi = idx[seen], ui[seen], vi[seen]
        m = rec.roof_mask() if roof_masks else rec.foot_mask() if foot_masks else rec.mask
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


def roof_segments(points: np.ndarray, group: np.ndarray, normal_z: np.ndarray | None = None, cell_m: float = 2.0,
                  step_m: float = 2.5, wall_m: float = 3.0, min_cells: int = 10) -> np.ndarray:
    """``(N,)`` building id per point of a merged mesh's building pieces (``group``): each
    piece cut into its roofs (not in the paper). On a ``cell_m`` plan grid, a cell whose
    points on near-vertical faces (``normal_z (N,)``: the z of their faces' unit normals;
    without it, all points) span more than ``wall_m`` in height holds a wall; the other
    cells of a piece are roof (their top: the highest point not on a downward face), and
    4-neighbour roof cells whose tops differ by at most ``step_m`` are one roof (a 45° roof
    rises 2 m per 2 m cell; neighbours a storey apart step 3 m, and the wall between them
    cuts them apart too; the cells are twice the 1 m spacing of the points, so every cell of
    a roof holds some). Roofs under ``min_cells`` cells (40 m²: a stairwell, a chimney, a
    dormer: structure on a roof) join the neighbouring roof they share the most cell edges
    with; a wall cell takes the neighbouring roof whose top is nearest its own (the roof it
    rises to). Two neighbours of one height with no wall between them stay one building: a
    merged mesh tells them apart by nothing else. Ids are renumbered 0..B-1 in the order of
    first appearance."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not len(points):
        return np.zeros(0, np.int64)
    ij = np.floor(points[:, :2] / cell_m).astype(np.int64)
    ij -= ij.min(axis=0)
    ny = int(ij[:, 1].max()) + 2  # a spare row: y + 1 never wraps into the next column
    key = (group.astype(np.int64) * (int(ij[:, 0].max()) + 2) + ij[:, 0]) * ny + ij[:, 1]
    cells, inv = np.unique(key, return_inverse=True)
    inv = inv.reshape(-1)
    n = len(cells)
    if normal_z is None:
        up = side = np.ones(len(points), bool)
    else:
        nz = np.asarray(normal_z, np.float64)
        up, side = nz > -0.3, np.abs(nz) < 0.3  # not a floor's underside; a facade
    top = np.full(n, -np.inf)
    np.maximum.at(top, inv[up], points[up, 2])
    hi, low = np.full(n, -np.inf), np.full(n, np.inf)
    np.maximum.at(hi, inv[side], points[side, 2])
    np.minimum.at(low, inv[side], points[side, 2])
    if not np.isfinite(top).all():  # cells of downward faces only: their own highest point
        anyz = np.full(n, -np.inf)
        np.maximum.at(anyz, inv, points[:, 2])
        top = np.where(np.isfinite(top), top, anyz)
    wall = np.isfinite(hi) & (hi - low > wall_m)
    pairs = []
    for step in (1, ny):  # 4-neighbours in the same piece: y + 1 and x + 1
        nb = np.searchsorted(cells, cells + step)
        ok = nb < n
        ok[ok] &= cells[nb[ok]] == cells[ok] + step
        pairs.append(np.stack([np.flatnonzero(ok), nb[ok]], axis=1))
    E = np.concatenate(pairs)
    roofish = ~wall[E[:, 0]] & ~wall[E[:, 1]]
    flat = E[roofish & (np.abs(top[E[:, 0]] - top[E[:, 1]]) <= step_m)]
    graph = coo_matrix((np.ones(len(flat)), (flat[:, 0], flat[:, 1])), shape=(n, n))
    _, roof = connected_components(graph, directed=False)
    roof = np.where(wall, -1, roof)
    both = np.concatenate([E, E[:, ::-1]])
    # wall cells take the neighbouring roof nearest their top, a few cells deep
    for _ in range(4):
        todo = (roof[both[:, 0]] < 0) & (roof[both[:, 1]] >= 0)
        if not todo.any():
            break
        a, b = both[todo, 0], both[todo, 1]
        gap = np.abs(top[a] - top[b])
        order = np.lexsort((gap, a))
        a, b = a[order], b[order]
        first = np.r_[True, a[1:] != a[:-1]]
        roof[a[first]] = roof[b[first]]
    left = roof < 0
    roof[left] = roof.max() + 1 + np.arange(int(left.sum()))  # walls standing alone
    # small roofs join the neighbour they share the most cell edges with, smallest first
    for _ in range(8):
        size = np.bincount(roof)
        ra, rb = roof[both[:, 0]], roof[both[:, 1]]
        sel = (ra != rb) & (size[ra] < min_cells)
        if not sel.any():
            break
        u, cnt = np.unique(np.stack([ra[sel], rb[sel]], 1), axis=0, return_counts=True)
        # each small roof's partner: the most shared edges, then the larger roof
        order = np.lexsort((-size[u[:, 1]], -cnt, u[:, 0]))
        u = u[order]
        first = np.r_[True, u[1:, 0] != u[:-1, 0]]
        link = coo_matrix((np.ones(int(first.sum())), (u[first, 0], u[first, 1])), shape=(len(size),) * 2)
        _, roof = np.unique(connected_components(link, directed=False)[1][roof], return_inverse=True)
        roof = roof.reshape(-1)
    _, first, out = np.unique(roof[inv], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[out.reshape(-1)]


def building_units(points: np.ndarray, group: np.ndarray, slack_m: float = 1.0, contact_m: float = 0.6) -> np.ndarray:
    """``(N,)`` building id per point: source objects that are parts of one building
    (a roof and its walls exported as two objects) joined. Two objects are parts of one
    building when the plan-view box of one lies inside the other's (grown by ``slack_m``)
    and their points come within ``contact_m``; neighbours in a row stand side by side,
    so neither box holds the other and they stay apart. Ids are renumbered 0..B-1 in the
    order of first appearance."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    ids, inv = np.unique(group, return_inverse=True)
    n = len(ids)
    if n < 2:
        return inv.astype(np.int64)
    lo = np.full((n, 2), np.inf)
    hi = np.full((n, 2), -np.inf)
    np.minimum.at(lo, inv, points[:, :2])
    np.maximum.at(hi, inv, points[:, :2])
    # candidate pairs (i, j): box i inside box j grown by the slack (blocks of rows)
    cand = []
    for r0 in range(0, n, 1024):
        r = slice(r0, min(n, r0 + 1024))
        inside = np.all((lo[r, None] >= lo[None] - slack_m) & (hi[r, None] <= hi[None] + slack_m), axis=2)
        i, j = np.nonzero(inside)
        i = i + r0
        cand.append(np.stack([i[i != j], j[i != j]], axis=1))
    cand = np.concatenate(cand)
    keep = []
    order = np.argsort(inv, kind="stable")
    starts = np.searchsorted(inv[order], np.arange(n + 1))
    trees: dict[int, cKDTree] = {}

    def pts_of(k: int) -> np.ndarray:
        return points[order[starts[k]:starts[k + 1]]]

    for i, j in cand:
        if j not in trees:
            trees[j] = cKDTree(pts_of(j))
        d, _ = trees[j].query(pts_of(i), k=1, distance_upper_bound=contact_m)
        if np.isfinite(d).any():
            keep.append((i, j))
    if not keep:
        return inv.astype(np.int64)
    k = np.array(keep)
    graph = coo_matrix((np.ones(len(k)), (k[:, 0], k[:, 1])), shape=(n, n))
    _, comp = connected_components(graph, directed=False)
    _, first, unit = np.unique(comp[inv], return_index=True, return_inverse=True)
    rank = np.empty(len(first), np.int64)
    rank[np.argsort(first)] = np.arange(len(first))
    return rank[unit].astype(np.int64)


def _linked_sets(n: int, linked) -> list[list[int]]:
    """The connected sets (each in ascending order, ordered by their first member) of
    ``0..n-1`` under ``linked(i, j)`` (asked for i < j; union-find)."""
    parent = list(range(n))

    def find(a):
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i in range(n):
        for j in range(i + 1, n):
            if find(i) != find(j) and linked(i, j):
                parent[find(i)] = find(j)
    out: dict[int, list[int]] = {}
    for i in range(n):
        out.setdefault(find(i), []).append(i)
    return sorted(out.values(), key=lambda s: s[0])


def _merge_groups(groups: list[np.ndarray], distance: float, overlap: float = 0.5) -> list[list[int]]:
    """Union-find over clusters whose closest points are within ``distance`` or whose
    plan-view bounding boxes overlap by ``overlap`` of the smaller one."""
    from scipy.spatial import cKDTree

    trees = [cKDTree(g) for g in groups]
    boxes = [(g.min(0), g.max(0)) for g in groups]

    def linked(i: int, j: int) -> bool:
        (lo_i, hi_i), (lo_j, hi_j) = boxes[i], boxes[j]
        # stacked parts of one change (a raised building: old roof below, new top
        # above) overlap in plan view even when far apart in height
        if _plan_overlap(lo_i, hi_i, lo_j, hi_j) >= overlap:
            return True
        if np.any(lo_i - hi_j > distance) or np.any(lo_j - hi_i > distance):
            return False
        d, _ = trees[j].query(groups[i], k=1, distance_upper_bound=distance)
        return bool(np.isfinite(d).any())

    return _linked_sets(len(groups), linked)


def roof_plane_points(views: list[ViewRecord], height: float, near_xy: np.ndarray, reach_m: float,
                      stride: int = 2, clearance_m: float = 2.5, carve_m: float = 1.5,
                      replaced_band_m: float = 3.0) -> np.ndarray:
    """Mask pixels of ``views`` back-projected onto the horizontal plane ``z = height``
    (the top of a new or raised structure, from its triangulated roof points), where the
    plane lies at least ``clearance_m`` in front of T1 along the pixel's ray (not on an
    existing roof of that height), kept within ``reach_m`` (plan view) of ``near_xy (N, 2)``,
    and not within ``carve_m`` of a free-space crossing (``free_space_crossings``). The
    sparse T2 points give a roof's height but only part of its extent on weak texture; the
    masks give its extent."""
    from scipy.spatial import cKDTree

    out = []
    tree = cKDTree(near_xy)
    for rec in views:
        pix = rec.roof_mask()
        if not pix.any():
            continue
        vv, uu = np.nonzero(pix[::stride, ::stride])
        uu, vv = uu * stride, vv * stride
        rays = np.stack([(uu - rec.K[0, 2]) / rec.K[0, 0], (vv - rec.K[1, 2]) / rec.K[1, 1], np.ones(len(uu))], 1)
        d = rays @ rec.pose.rotation.T  # world direction per unit camera z
        ok = d[:, 2] < -1e-6
        t = np.where(ok, (height - rec.pose.position[2]) / np.where(ok, d[:, 2], -1.0), -1.0)
        depth = rec.depth[vv, uu]
        depth = np.where(np.isfinite(depth), depth, np.inf)
        if rec.replaced is None:
            ok &= (t > 0) & (t < depth - clearance_m)
        else:  # a roof may stand where T1 had trees about as tall as it (the trees are gone)
            rep = rec.replaced[vv, uu] & ~rec.mask[vv, uu]
            ok &= (t > 0) & np.where(rep, np.abs(t - depth) <= clearance_m + replaced_band_m, t < depth - clearance_m)
        X = rec.pose.position + t[ok, None] * d[ok]
        if len(X):
            dist, _ = tree.query(X[:, :2], k=1, distance_upper_bound=reach_m)
            out.append(X[np.isfinite(dist)])
    if not out:
        return np.zeros((0, 3))
    X = np.concatenate(out)
    free = free_space_crossings(views, height, clearance_m)
    if len(free) and len(X):
        d, _ = cKDTree(free).query(X[:, :2], k=1, distance_upper_bound=carve_m)
        X = X[~np.isfinite(d)]
    return X


class RoofCells:
    """The plan cells (``cell_m``, grown by one) of roof points at one ``height``, and
    whether a sight line crosses that roof: ``crossed(C, X)`` is true for the lines from a
    camera at ``C (3,)`` to each of ``X (N, 3)`` below the roof that cross the plane
    ``z = height`` inside the cells (or the camera stands no higher than the roof;
    ``on_grid``: the cells on the world's grid of ``cell_m``, else from the points' corner). A
    line through the roof would meet the building, so it cannot show what lies under it."""

    def __init__(self, points: np.ndarray, cell_m: float = 1.0, height: float | None = None, on_grid: bool = False):
        from scipy.ndimage import binary_dilation

        points = np.asarray(points, float).reshape(-1, 3)
        self.height = float(points[:, 2].mean()) if height is None else float(height)
        self.cell_m = float(cell_m)
        lo = points[:, :2].min(axis=0)
        if on_grid:  # cells on the world's grid of cell_m (points at cell centres stay inside theirs)
            lo = np.floor(lo / cell_m) * cell_m
        self.lo = lo - 2 * cell_m
        ij = np.floor((points[:, :2] - self.lo) / cell_m).astype(np.int64)
        occ = np.zeros(tuple(ij.max(axis=0) + 3), bool)
        occ[ij[:, 0], ij[:, 1]] = True
        self.occ = binary_dilation(occ, np.ones((3, 3), bool))

    def crossed(self, C: np.ndarray, X: np.ndarray) -> np.ndarray:
        t = (C[2] - self.height) / np.maximum(C[2] - X[:, 2], 1e-6)
        P = C[:2] + t[:, None] * (X[:, :2] - C[:2])
        k = np.floor((P - self.lo) / self.cell_m).astype(np.int64)
        inside = (k >= 0).all(axis=1) & (k[:, 0] < self.occ.shape[0]) & (k[:, 1] < self.occ.shape[1])
        out = np.zeros(len(X), bool)
        out[inside] = self.occ[k[inside, 0], k[inside, 1]]
        return out | (C[2] <= self.height)


def refuted_feet(points: np.ndarray, ground: GroundModel, views: list[ViewRecord], params, cell_m: float = 1.0) -> np.ndarray:
    """``(N,)`` bool: roof-plane ``points`` (all at one height) whose foot -- the same plan
    point ``params.roof_foot_m`` over the terrain -- at least ``params.min_view_support`` of
    ``views`` judge and fewer than ``params.roof_foot_support`` of those mask.

    A view judges a foot it shows (in front of T1) through open air: its sight line crosses
    the roof plane outside the roof ``points`` (``RoofCells``). A sight line through the
    roof would meet the new building, so a view cannot tell a roof's foot (hidden) from
    open ground; one through open air shows the foot of a point a facade's mask pixels put
    in front of the facade (``roof_plane_points``): open ground, unchanged, where a real
    roof's foot would show its building's base. With ``params.roof_foot_geometric`` a foot
    reads masked in the geometric cue's mask only (``ViewRecord.foot_mask``)."""
    roof = RoofCells(points, cell_m)
    feet = points.copy()
    feet[:, 2] = ground.height(points) + params.roof_foot_m
    v, h = view_consistency(feet, np.zeros(len(feet), bool), views, ignore=lambda rec: roof.crossed(rec.pose.position, feet),
                            judged_only=params.judged_only, foot_masks=params.roof_foot_geometric)
    return (v >= min(params.min_view_support, len(views))) & (h < params.roof_foot_support * v)


def free_space_crossings(views: list[ViewRecord], height: float, clearance_m: float) -> np.ndarray:
    """``(N, 2)`` plan positions where the sight lines of the views' triangulated T2 points
    (changed or agreeing with T1) lying at least ``clearance_m`` under ``height`` cross the
    plane ``z = height``: a camera saw each point, so no roof can stand there (free-space
    carving; the points next to a new building -- an excavation beside it, the ground a
    mask spills onto -- would otherwise lend the roof their back-projected extent)."""
    out = []
    for rec in views:
        P = np.concatenate([rec.t2_changed, rec.t2_same]) if len(rec.t2_same) else rec.t2_changed
        if not len(P):
            continue
        C = rec.pose.position
        P = P[P[:, 2] < height - clearance_m]
        if not len(P) or C[2] <= height:
            continue
        t = (C[2] - height) / (C[2] - P[:, 2])
        out.append(C[:2] + t[:, None] * (P[:, :2] - C[:2]))
    return np.concatenate(out) if out else np.zeros((0, 2))


def extract_changes(views: list[ViewRecord], ground: GroundModel, params, stride: int = 2,
                    buildings: BuildingObjects | None = None, occluders: list[Occluder] | tuple = ()) -> list[ChangeCluster]:
    """Candidate change targets from ``views`` (the recent sequence, newest last); see the
    module docstring. ``params`` is a ``perception.config.DetectionParams``; ``occluders``:
    new structure known from earlier frames. New structure found here hides T1 points too:
    when it does, the clusters are extracted once more with it."""
    clusters = _extract(views, ground, params, stride, buildings, list(occluders))
    found = new_structure_occluders(clusters, params.min_roof_points) if params.new_structure_occludes else []
    if found and any(c.evidence.get("t1_raised", 0) for c in clusters):
        clusters = _extract(views, ground, params, stride, buildings, list(occluders) + found)
    return clusters


def _extract(views: list[ViewRecord], ground: GroundModel, params, stride: int,
             buildings: BuildingObjects | None, occluders: list[Occluder]) -> list[ChangeCluster]:
    from scipy.spatial import cKDTree

    pts, src = [], []  # src: 0 = T1 surface in mask, 1 = T2 added, 2 = T2 removed (uncovered ground), 3 = swept roof
    flat = []  # T1 ground in masks
    for rec in views:
        if rec.mask.any():
            m = np.zeros_like(rec.mask)
            m[::stride, ::stride] = rec.mask[::stride, ::stride]
            m &= np.isfinite(rec.depth)
            if rec.label is not None and not params.vegetation_evidence:
                m &= rec.label != VEGETATION
            if rec.label is not None and not params.bridge_evidence:
                m &= rec.label != BRIDGE
            if m.any():
                X = backproject(np.where(m, rec.depth, np.inf), rec.K, rec.pose)[m].astype(np.float64)
                # only raised T1 structure is evidence of its own (a removed volume); T1
                # ground in a mask is either under or behind an added structure, whose
                # extent the T2 points and the fill-down give without it, or the top of an
                # excavation (kept below where dug T2 points lie under it)
                raised = X[:, 2] - ground.height(X) > params.range_threshold_m
                pts.append(X[raised])
                src.append(np.zeros(int(raised.sum()), np.int8))
                flat.append(X[~raised])
        if len(rec.t2_changed):
            pts.append(rec.t2_changed)
            src.append(np.where(rec.t2_sign > 0, 1, 2).astype(np.int8))
        if len(rec.t2_swept):
            pts.append(rec.t2_swept)
            src.append(np.full(len(rec.t2_swept), 3, np.int8))
    if not pts:
        return []
    P = np.concatenate(pts)
    S = np.concatenate(src)
    # T2 refutes T1: a T1 surface point in a mask with a triangulated T2 point that agrees
    # with T1 next to it is still there (a view's occlusion artefact, not a removal)
    same = [rec.t2_same for rec in views if len(rec.t2_same)]
    if same and (S == 0).any():
        d, _ = cKDTree(np.concatenate(same)).query(P, k=1, distance_upper_bound=params.refute_m)
        keep = ~((S == 0) & np.isfinite(d))
        P, S = P[keep], S[keep]
    # the top surface of an excavation: T1 ground in masks over dug T2 points
    dug = P[(S == 2)]
    if len(dug) and flat:
        dug = dug[dug[:, 2] - ground.height(dug) < -params.range_threshold_m]
        F = np.concatenate(flat)
        if len(dug) and len(F):
            d, _ = cKDTree(dug[:, :2]).query(F[:, :2], k=1, distance_upper_bound=params.cluster_eps_m)
            F = F[np.isfinite(d)]
            P, S = np.concatenate([P, F]), np.concatenate([S, np.zeros(len(F), np.int8)])
    keep = _voxel_unique(P, S, params.voxel_m)
    P, S = P[keep], S[keep]
    votes, hits = view_consistency(P, S == 0, views, behind=S == 2,
                                   occluders=occluders if params.new_structure_occludes else (),
                                   judged_only=params.judged_only)
    ok = (votes >= min(params.min_view_support, len(views))) & (hits >= 0.6 * votes) & (hits >= 1)
    P, S = P[ok], S[ok]
    min_roof = params.min_roof_points if params.roof_extent else params.min_cluster_points
    if len(P) < min(params.min_cluster_points, min_roof):
        return []
    labels = _dbscan(P, params.cluster_eps_m, 4)
    groups, gsrc = [], []
    for lab in range(labels.max() + 1 if len(labels) else 0):
        sel = labels == lab
        groups.append(P[sel])
        gsrc.append(S[sel])
    if not groups:
        return []
    cameras = np.array([rec.pose.position for rec in views], dtype=np.float64).reshape(-1, 3)
    prepared = []
    for members in _merge_groups(groups, params.merge_distance_m):
        Q = np.concatenate([groups[i] for i in members])
        Qs = np.concatenate([gsrc[i] for i in members])
        new = Q[Qs == 1]  # triangulated new structure
        new_roof = Q[(Qs == 1) | (Qs == 3)]  # and the swept roofs
        Qs = np.where(Qs == 3, 1, Qs).astype(np.int8)  # new structure from here on
        free_roof = np.zeros((0, 3))  # the new roof's extent where no T1 building stands
        roofed = False  # took a roof extent from the masks
        if len(Q) < params.min_cluster_points and len(new_roof) < min_roof:
            continue
        if params.roof_extent and len(new_roof) >= params.min_roof_points:
            # the extent of a new roof from the masks, at its height (robust top)
            top = new_roof[new_roof[:, 2] >= np.percentile(new_roof[:, 2], 75)]
            R = roof_plane_points(views, float(np.median(top[:, 2])), top[:, :2], params.roof_reach_m, stride,
                                  params.range_threshold_m, replaced_band_m=params.replaced_band_m)
            if len(R):
                R = R[_voxel_unique(R, np.zeros(len(R), np.int8), params.voxel_m)]
                v, h = view_consistency(R, np.zeros(len(R), bool), views,
                                        judged_only=params.judged_only, roof_masks=True)
                R = R[(v >= min(params.min_view_support, len(views))) & (h >= params.roof_mask_support * v) & (h >= 1)]
                for _ in range(params.roof_foot_passes if params.roof_foot_check else 0):
                    # the points left hide fewer feet from the lines through them: peel again
                    gone = refuted_feet(R, ground, views, params) if len(R) else np.zeros(0, bool)
                    R = R[~gone]
                    if not gone.any():
                        break
                if len(R) and buildings is not None:
                    free_roof = R[~buildings.over_others(R, [], radius_m=0.5)]
                    # a mask spilling onto a neighbour's roof must not carry the new roof
                    # over it: plane points over T1 buildings the change does not involve go
                    own = (buildings.touching(Q, new_structure=new, roof_extent=free_roof)
                           if params.complete_buildings else [])
                    R = R[~buildings.over_others(R, own)]
                if len(R):
                    Q = np.concatenate([Q, R])
                    Qs = np.concatenate([Qs, np.ones(len(R), np.int8)])
                    roofed = True
        if len(Q) < params.min_cluster_points:
            continue
        prepared.append((Q, Qs, new, free_roof, roofed))
    if params.merge_roofs:
        prepared = _merged_roofs(prepared)
    clusters = []
    for Q, Qs, new, free_roof, _ in prepared:
        completed: list[int] | None = None
        if buildings is not None and params.complete_buildings:
            completed = buildings.touching(_filled(Q, Qs, ground, params)[0], new_structure=new,
                                           roof_extent=free_roof)
        parts = [(Q, Qs, completed)]
        if completed and len(completed) > 1 and params.split_by_building:
            parts = _building_parts(Q, Qs, completed, buildings, ground, params, free_roof)
        for Qp, Qps, own in parts:
            c = _change_cluster(Qp, Qps, own, buildings, ground, params, cameras)
            if c is not None:
                clusters.append(c)
    return clusters


def _merged_roofs(prepared: list[tuple], overlap: float = 0.5) -> list[tuple]:
    """Step 3's groups that took a roof extent (``roof_plane_points``), merged where their
    extended points overlap in plan by ``overlap`` of the smaller bounding box
    (``_plan_overlap``): one new roof whose triangulated points fell into several DBSCAN
    groups (two roof levels, a weakly textured middle) reaches out to the same masked extent
    from each, and the tracker would take those overlapping halves one after the other
    (measured on a 300 m scene's added building: three clusters per frame, pairwise hull
    IoU 0.43-0.65, each about half the building). Entries: ``(Q, Qs, new, free_roof, roofed)``."""
    boxes = [(e[0][:, :2].min(0), e[0][:, :2].max(0)) for e in prepared]
    sets = _linked_sets(len(prepared), lambda i, j: bool(prepared[i][4] and prepared[j][4])
                        and _plan_overlap(*boxes[i], *boxes[j]) >= overlap)
    # in the order of the groups, a merged set where its first member was
    return [prepared[ks[0]] if len(ks) == 1 else tuple(np.concatenate([prepared[m][j] for m in ks]) for j in range(4))
            + (True,) for ks in sets]


def _filled(Q: np.ndarray, Qs: np.ndarray, ground: GroundModel, params) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(full, Q, Qs)``: a cluster's points without uncovered ground at ground level
    (no volume; outside the old structure it only widens the hull), and ``full`` those
    filled down to the ground: the change volume reaches the terrain (and up to it from
    below: an excavation's volume is between the old and the new surface)."""
    gz = ground.height(Q)
    above = Q[:, 2] - gz
    flat2 = (Qs == 2) & (np.abs(above) <= params.range_threshold_m)
    if flat2.any() and (~flat2).sum() >= params.min_cluster_points:
        Q, Qs, gz, above = Q[~flat2], Qs[~flat2], gz[~flat2], above[~flat2]
    off = np.abs(above) > 1.0
    down = Q[off].copy()
    down[:, 2] = gz[off]
    return (np.concatenate([Q, down]) if len(down) else Q), Q, Qs


def _change_cluster(Q: np.ndarray, Qs: np.ndarray, completed: list[int] | None, buildings: BuildingObjects | None,
                    ground: GroundModel, params, cameras: np.ndarray) -> ChangeCluster | None:
    """One change from its points ``Q`` with sources ``Qs`` (0 T1 raised, 1 T2 added, 2 T2
    behind T1), filled down (``_filled``) and completed with the T1 buildings
    ``completed`` (step 4); None when under ``min_cluster_points`` or the volume limit."""
    if len(Q) < params.min_cluster_points:
        return None
    full, Q, Qs = _filled(Q, Qs, ground, params)
    if params.drop_strays and len(Q) >= 4:
        # step 3's DBSCAN once more over what the hull is built from: the roof extent's
        # points joined the cluster after it, and dropping uncovered ground at ground level
        # can leave evidence beside it alone; a lone point moves a convex hull by metres
        kept = _dbscan(Q, params.cluster_eps_m, 4) >= 0
        if not kept.all() and kept.sum() >= params.min_cluster_points:
            full, Q, Qs = _filled(Q[kept], Qs[kept], ground, params)
    above = Q[:, 2] - ground.height(Q)
    completed = list(completed or [])
    dug = (Qs == 2) & (above < -params.range_threshold_m)
    excavation = bool(dug.any() and not (Qs == 1).any() and not completed
                      and not ((Qs == 0) & (above > params.range_threshold_m)).any())
    if excavation and dug.sum() >= 8:
        # a pit's floor from its dug points, robustly: triangulated points deeper than the
        # upper Tukey fence of their depths are noise, and the deepest sets the hull's bottom
        q1, q3 = np.percentile(-above[dug], [25, 75])
        deep = dug & (-above > q3 + 1.5 * (q3 - q1))
        if deep.any():
            full, Q, Qs = _filled(Q[~deep], Qs[~deep], ground, params)
            above = Q[:, 2] - ground.height(Q)
    t1_raised = int(((Qs == 0) & (above > params.range_threshold_m)).sum())
    t1_raised += int(((Qs == 2) & (above < -params.range_threshold_m)).sum())  # dug out
    t2_added = int((Qs == 1).sum())
    uncompleted = None
    if completed:
        uncompleted = full
        full = np.concatenate([full] + [buildings.points_of(g) for g in completed])
    vol = hull_volume(full)
    if vol < params.min_change_volume_m3:
        return None
    kind = change_kind(t1_raised, t2_added)
    evidence = {"t1_raised": t1_raised, "t2_added": t2_added, "t2_dug": int((Qs == 2).sum()),
                "points": int(len(Q)), "completed": completed,
                # an excavation: ground dug out, no old structure above the ground, nothing new
                "excavation": excavation}
    return ChangeCluster(full, kind, vol, evidence, cameras, core=Q.copy(), uncompleted=uncompleted)


def change_kind(t1_raised: int, t2_added: int) -> str:
    """'added' when triangulated T2 structure above T1 dominates (twice the raised T1
    points), 'removed' when raised T1 structure without T2 support does, else 'mixed'."""
    if t2_added >= 2 * max(t1_raised, 1) or (t2_added > 0 and t1_raised == 0):
        return "added"
    if t1_raised >= 2 * max(t2_added, 1) or (t1_raised > 0 and t2_added == 0):
        return "removed"
    return "mixed"


def area_kind(core: np.ndarray, ground: GroundModel, buildings: BuildingObjects | None, params) -> str | None:
    """The kind (``change_kind``) of a change area's evidence ``core (N, 3)`` read from the
    geometry, as ``area_building_changes`` reads it (new structure: ``BuildingObjects.new_structure``;
    T1 raised: the rest ``range_threshold_m`` over the terrain or under it); None without
    T1 buildings or evidence."""
    if buildings is None or buildings.tree is None or not len(core):
        return None
    core = np.asarray(core, np.float64)
    new = buildings.new_structure(core, ground, params.range_threshold_m)
    raised = np.abs(core[:, 2] - ground.height(core)) > params.range_threshold_m
    return change_kind(int((raised & ~new).sum()), int(new.sum()))


def area_building_changes(core: np.ndarray, ground: GroundModel, buildings: BuildingObjects | None,
                          params) -> list[ChangeCluster] | None:
    """Step 4 over a whole change area at the end of a flight: the area's evidence ``core
    (N, 3)`` (its clusters' points before the fill and the completion, from every frame
    that updated it) as one change per T1 building when it involves two or more
    (``_building_parts``), each filled down and completed with its building; None when it
    stays one change. The tracker joins areas that touch (paper: the union branch), and
    neighbours in a perimeter block share walls, so a removed building beside an extended
    one is tracked as one area even when every frame extracted them apart. The core keeps
    no sources, so they are read from the geometry: a point off every T1 building's plan
    or over its roof, ``range_threshold_m`` above the terrain or the roof, is new structure
    (1); any other T1 raised (0)."""
    if buildings is None or buildings.tree is None or len(core) < 2 * params.min_cluster_points:
        return None
    core = np.asarray(core, np.float64)
    Qs = buildings.new_structure(core, ground, params.range_threshold_m).astype(np.int8)
    completed = buildings.touching(_filled(core, Qs, ground, params)[0], new_structure=core[Qs == 1])
    if not completed:
        return None
    parts = _building_parts(core, Qs, completed, buildings, ground, params, np.zeros((0, 3)), apart=True)
    if len(parts) < 2:
        return None
    out = [_change_cluster(Q, Qp, own, buildings, ground, params, np.zeros((0, 3))) for Q, Qp, own in parts]
    out = [c for c in out if c is not None]
    return out if len(out) >= 2 else None


def _building_parts(Q: np.ndarray, Qs: np.ndarray, completed: list[int], buildings: BuildingObjects,
                    ground: GroundModel, params, free_roof: np.ndarray,
                    apart: bool = False) -> list[tuple[np.ndarray, np.ndarray, list[int]]]:
    """``[(Q, Qs, completed), ...]``: a cluster that involves several T1 buildings as one
    change per building (``split_by_building``). A part keeps its building only when the
    completion rule (``BuildingObjects.touching``) still names it from the part's own
    points; a part it does not name -- a removal mask's spill across a shared wall onto
    the unchanged neighbour's roof edge -- stays with the largest named part, without its
    building. No part named: the cluster as it was. With ``apart``, new structure standing
    apart from the buildings (``split_by_building``'s ``new``) is a part of its own, completed
    with the buildings the completion rule names from its own points, if any, that no other
    part has."""
    from scipy.spatial import cKDTree

    pieces = split_by_building(Q, buildings, completed, params.cluster_eps_m, params.min_cluster_points,
                               new=(Qs == 1) if apart else None)
    if len(pieces) < 2:
        return [(Q, Qs, completed)]
    named, loose, standing = [], np.zeros(len(Q), bool), []
    for sel, own in pieces:
        Qp, Qps = Q[sel], Qs[sel]
        if not own:
            standing.append(sel)
            continue
        roof = free_roof
        if len(roof):
            d, _ = cKDTree(Qp).query(roof, k=1, distance_upper_bound=0.5)
            roof = roof[np.isfinite(d)]
        hit = buildings.touching(_filled(Qp, Qps, ground, params)[0], new_structure=Qp[Qps == 1], roof_extent=roof)
        own = [g for g in own if g in hit]
        if own:
            named.append((sel, own))
        else:
            loose |= sel
    if not named:
        return [(Q, Qs, completed)]
    big = int(np.argmax([sel.sum() for sel, _ in named]))
    named[big] = (named[big][0] | loose, named[big][1])
    taken = {g for _, own in named for g in own}
    for sel in standing:
        hit = buildings.touching(_filled(Q[sel], Qs[sel], ground, params)[0], new_structure=Q[sel][Qs[sel] == 1])
        if not hit:
            # an extension against a taller wall: its roof extent was cut ROOF_CUT_M from
            # the building before the building was known to be involved
            wall = buildings.against_wall(Q[sel], 2.0 + ROOF_CUT_M)
            hit = [] if wall is None else [wall]
        named.append((sel, [g for g in hit if g not in taken]))
    return [(Q[sel], Qs[sel], own) for sel, own in named]


def split_by_building(Q: np.ndarray, buildings: BuildingObjects, completed: list[int], eps_m: float,
                      min_points: int, over_m: float = 1.0, contact_m: float = 2.0,
                      new: np.ndarray | None = None, min_touch: int = 5) -> list[tuple[np.ndarray, list[int]]]:
    """``[(selection (N,) bool, [building]), ...]``: a cluster ``Q (N, 3)`` that involves two
    or more T1 buildings (``completed``, step 4) as one change per building -- the bundle
    contract's ground truth is one volume per changed building, and neighbours in a
    perimeter block share walls, so a removed building beside an extended one is one
    DBSCAN cluster. A point over a building's plan (within ``over_m`` of its points) is its
    own; the rest (new structure off every T1 roof: a wing, a new annex) goes, by connected
    pieces (DBSCAN ``eps_m`` in plan), to the building most of the piece's points touch
    (within ``contact_m``), else the nearest. A building with fewer than ``min_points``
    points joins the one with the most (a mask's spill onto a neighbour is not a change of
    its own); one part left: ``[(all, completed)]``.

    With ``new`` (``(N,) bool``, the new structure among ``Q``; the end-of-flight cut,
    ``area_building_changes``), a piece mostly of new structure that fewer than
    ``min_touch`` of its points touch any building with, and of ``min_points`` or more,
    is a change of its own, with no building (``[]``; its pieces found among the new
    structure alone, in plan): new structure standing apart, such
    as an annex built on the lot of a removed neighbour and tracked with it (the union
    branch joins areas within 2 m), is not that neighbour's change."""
    from scipy.spatial import cKDTree

    D = np.full((len(Q), len(completed)), np.inf)
    for k, g in enumerate(completed):
        D[:, k], _ = cKDTree(buildings.points_of(g)[:, :2]).query(Q[:, :2], k=1)
    owner = np.argmin(D, axis=1)
    rest = np.flatnonzero(D.min(axis=1) > over_m)
    apart: list[np.ndarray] = []  # pieces of new structure standing apart (with ``new``)
    if new is not None and new[rest].any():
        fresh = rest[new[rest]]
        lab = _dbscan(np.column_stack([Q[fresh, :2], np.zeros(len(fresh))]), eps_m, 1)
        for piece in np.unique(lab):
            idx = fresh[lab == piece]
            if len(idx) >= min_points and (D[idx] <= contact_m).sum(axis=0).max() < min_touch:
                apart.append(idx)
        if apart:
            rest = np.setdiff1d(rest, np.concatenate(apart))
            owner[np.concatenate(apart)] = -1
    if len(rest):
        flat = np.column_stack([Q[rest, :2], np.zeros(len(rest))])
        lab = _dbscan(flat, eps_m, 1)
        for piece in np.unique(lab):
            idx = rest[lab == piece]
            touch = (D[idx] <= contact_m).sum(axis=0)
            owner[idx] = int(np.argmax(touch)) if touch.max() > 0 else int(np.argmin(D[idx].min(axis=0)))
    count = np.bincount(owner[owner >= 0], minlength=len(completed))
    big = int(np.argmax(count))
    for k in np.flatnonzero(count < min_points):
        owner[owner == k] = big
    keep = [k for k in range(len(completed)) if (owner == k).any()]
    if len(keep) + len(apart) < 2:
        return [(np.ones(len(Q), bool), list(completed))]
    small = [completed[k] for k in range(len(completed)) if count[k] < min_points]
    out = [(owner == k, [completed[k]] + (small if k == big else [])) for k in keep]
    for idx in apart:
        sel = np.zeros(len(Q), bool)
        sel[idx] = True
        out.append((sel, []))
    return out


def nearest_cluster(clusters: list[ChangeCluster], position: np.ndarray) -> int | None:
    """Index of the cluster whose closest point is nearest ``position (3,)``."""
    if not clusters:
        return None
    d = [np.min(np.linalg.norm(c.points - position, axis=1)) for c in clusters]
    return int(np.argmin(d))
