"""Change-area tracking: Algorithm 1, lines 10-16 (paper Sec. 5), plus the queue of
further change areas ("added to a processing queue and handled sequentially").

How Revisit reads the IoU rule. The paper's text: if IoU(P^t, P^t_j) < phi then
P^t = P^t u P^t_j, otherwise P^t = P^t_j (Algorithm 1 only writes the union branch).
Read literally, two disjoint clusters (IoU 0 < phi) would be merged, so a building seen
on the far side of the block would swell the current target into a hull spanning both.
Revisit therefore first *associates*, then applies the paper's rule:

- IoU is computed over the convex-hull *volumes* (occupancy of a voxel grid over the two
  hulls' joint bounding box), not over the point sets: two reconstructions of the same
  building from different views share almost no points but overlap in volume.
- A new cluster P_j is associated with the current target when the volumes overlap
  (IoU > 0) or their point sets come within ``gap_m`` (a partial view of the same
  building whose hull does not yet reach the old one); an 'added' cluster and a 'removed'
  area (or the reverse) only when the volumes overlap or the points come within
  ``cross_kind_gap_m`` (0 by default: a demolition and a new building next to it are two
  changes).
- Associated and IoU < phi: P^t = P^t u P^t_j (the new view adds an unseen part: grow).
  Associated and IoU >= phi: P^t = P^t_j (a fresh reconstruction of the same area from
  the latest, refined views replaces the older one: the paper's text).
- Not associated: the cluster is a different change area and goes to the queue (merged
  by the same rule into a queued area it is associated with). A cluster associated with
  an area already explored (``done``) may replace that area's hull by a larger one that
  overlaps it (IoU >= phi) or contains most of it (later, better placed views see more of
  it) but does not re-open it, so the drone does not return to it.
- Excavations (not in the paper; ``union_excavations``): when both the area and the
  cluster are excavations (``ChangeCluster.evidence['excavation']``: ground dug out, no old
  structure above the ground, nothing new), the union branch applies whatever the IoU, to
  an explored area too. A pit's clusters each reach part of its rim (its sloping sides are
  shallower than the range threshold, its floor has few features), and a pit casts no
  facade strip, so their union is its extent, where the freshest one alone cut its corners.
- Confirmation (not in the paper): a new area enters the queue as *tentative* and is
  confirmed once ``min_updates`` frames have seen it (the extraction over the latest 8
  views drops a one-frame artefact on the next frame); a tentative area not seen again
  within ``tentative_frames`` frames is forgotten. ``min_updates=1`` is the paper's
  immediate behaviour.
- With no current target, the confirmed area nearest the drone becomes current
  (Algorithm 1 line 10: the nearest change area). ``finish_current`` (the planner found no
  candidate view left, lines 21-22) pushes T^t to ``done`` and pops the nearest queued.

T^t is the convex hull of P^t (scipy ``ConvexHull``), faces oriented outward.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from perception.extract import ChangeCluster


@dataclass
class Target:
    """A change target T^t: ``points (N, 3)`` P^t, ``hull_vertices (M, 3)``,
    ``hull_faces (K, 3)`` outward triangles, ``kind``, ``id``, ``volume`` m^3,
    ``updates`` how many frames changed it, ``support`` the evidence behind its hull."""

    points: np.ndarray
    hull_vertices: np.ndarray
    hull_faces: np.ndarray
    kind: str = "mixed"
    id: int = 0
    volume: float = 0.0
    updates: int = 1
    history: list[str] = field(default_factory=list)
    support: int = 0
    """evidence points (``ChangeCluster.evidence['points']``) of the cluster(s) behind the hull"""
    seen_from: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """``(K, 3)`` positions of the views whose clusters made or updated it (the latest kept)"""
    core: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """``(M, 3)`` the evidence behind the hull (``ChangeCluster.core`` of its clusters,
    thinned), before the fill to the ground and the completion with T1 buildings"""
    confirmation: dict | None = None
    """the flight's votes on its evidence (``perception.confirm.Confirmation.as_dict``), once checked"""
    split_of: int | None = None
    """the tracked area this one was split from, one change per T1 building (``perception.split_by_building``)"""
    footprint: dict | None = None
    """the reported hull's footprint when it is not the evidence's hull: the rectangle in T1's
    street grid (``perception.footprint``: ``{'shape': 'rectangle', 'grid_deg', 'grid_strength',
    'hull_volume_m3'}``, the last the evidence hull's volume)"""
    trim: dict | None = None
    """the flight's trim of its roof (``perception.confirm.RoofTrim.as_dict``), once trimmed"""
    excavation: bool = False
    """made only of excavation clusters (``ChangeCluster.evidence['excavation']``): another
    one grows it by union whatever the IoU (``TargetTracker`` ``union_excavations``)"""
    completed: frozenset = frozenset()
    """the T1 buildings its hull took in whole (``ChangeCluster.evidence['completed']`` of
    the clusters behind it)"""
    growth: dict | None = None
    """the flight's growth of its roof (``perception.roof_extent.RoofGrowth.as_dict``), when it
    grew"""
    walls: dict | None = None
    """the reported hull's fit to the T1 buildings it holds (``perception.walls.WallFit``),
    when it changed it: ``{'walls', 'buildings', 'volume_before_m3'[, 'ceiling_m'][,
    'raised_to_m']}``"""
    site_clip: dict | None = None
    """the cut of the reported hull to the site's plan (``perception.site``), when it cut:
    ``{'outside_m', 'volume_before_m3'}``"""

    @property
    def centroid(self) -> np.ndarray:
        return self.points.mean(axis=0)

    def properties(self) -> dict:
        """What the result folder keeps of the target beside its hull (changes.geojson)."""
        out = {"kind": self.kind, "target_id": int(self.id), "support": int(self.support), "updates": int(self.updates)}
        if self.confirmation is not None:
            out["confirmation"] = dict(self.confirmation)
        if self.split_of is not None:
            out["split_of"] = int(self.split_of)
        if self.footprint is not None:
            out["footprint"] = dict(self.footprint)
        if self.trim is not None:
            out["roof_trim"] = dict(self.trim)
        if self.growth is not None:
            out["roof_growth"] = dict(self.growth)
        if self.walls is not None:
            out["walls"] = dict(self.walls)
        if self.site_clip is not None:
            out["site_clip"] = dict(self.site_clip)
        return out


def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(vertices (M, 3), faces (K, 3) outward, volume)``; degenerate sets give a thin
    box around their bounds."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, float)
    try:
        h = ConvexHull(pts)
    except (QhullError, ValueError):
        lo, hi = pts.min(0) - 0.25, pts.max(0) + 0.25
        box = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
        h = ConvexHull(box)
        pts = box
    verts_idx = h.vertices
    remap = -np.ones(len(pts), np.int64)
    remap[verts_idx] = np.arange(len(verts_idx))
    faces = remap[h.simplices]
    V = pts[verts_idx]
    # orient outward: normal . (centroid of face - hull centroid) > 0
    c = V.mean(0)
    tri = V[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    flip = np.einsum("ij,ij->i", n, tri.mean(1) - c) < 0
    faces[flip] = faces[flip][:, ::-1]
    return V, faces.astype(np.int64), float(h.volume)


def _inside(points: np.ndarray, hull_pts: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    try:
        eq = ConvexHull(hull_pts).equations
    except (QhullError, ValueError):
        return np.zeros(len(points), bool)
    return np.all(points @ eq[:, :3].T + eq[:, 3] <= 1e-9, axis=1)


def hull_iou(a: np.ndarray, b: np.ndarray, max_cells: int = 120_000) -> float:
    """Volume IoU of the convex hulls of point sets ``a (N, 3)`` and ``b (M, 3)``, on a
    voxel grid of at most ``max_cells`` cells over the joint bounding box."""
    lo = np.minimum(a.min(0), b.min(0))
    hi = np.maximum(a.max(0), b.max(0))
    if np.any(a.max(0) < b.min(0)) or np.any(b.max(0) < a.min(0)):
        return 0.0
    ext = np.maximum(hi - lo, 1e-3)
    step = max((np.prod(ext) / max_cells) ** (1 / 3), 0.05)
    axes = [np.arange(lo[i] + step / 2, hi[i], step) for i in range(3)]
    axes = [ax if len(ax) else np.array([lo[i] + ext[i] / 2]) for i, ax in enumerate(axes)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    ia, ib = _inside(g, a), _inside(g, b)
    union = np.count_nonzero(ia | ib)
    return float(np.count_nonzero(ia & ib) / union) if union else 0.0


def containment(a: np.ndarray, b: np.ndarray, max_cells: int = 60_000) -> float:
    """Share of the convex hull of ``a (N, 3)`` inside the convex hull of ``b (M, 3)``
    (voxel grid over ``a``'s bounding box)."""
    if np.any(a.max(0) < b.min(0)) or np.any(b.max(0) < a.min(0)):
        return 0.0
    lo, hi = a.min(0), a.max(0)
    ext = np.maximum(hi - lo, 1e-3)
    step = max((np.prod(ext) / max_cells) ** (1 / 3), 0.05)
    axes = [np.arange(lo[i] + step / 2, hi[i], step) for i in range(3)]
    axes = [ax if len(ax) else np.array([lo[i] + ext[i] / 2]) for i, ax in enumerate(axes)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    ia = _inside(g, a)
    n = np.count_nonzero(ia)
    return float(np.count_nonzero(ia & _inside(g, b)) / n) if n else 0.0


def plan_width(points: np.ndarray) -> float:
    """Short side (m) of the minimum-area rectangle around ``points (N, 3)`` in plan."""
    import cv2

    if len(points) < 3:
        return 0.0
    (_, _), (w, h), _ = cv2.minAreaRect(np.asarray(points)[:, :2].astype(np.float32))
    return float(min(w, h))


def final_targets(targets: list[Target], min_volume_m3: float, contained: float = 0.5,
                  min_width_m: float = 0.0, occlusion_check: bool = True, confirm=None) -> list[Target]:
    """The change areas a flight reports (the result folder's hulls): those of at least
    ``min_volume_m3`` and ``min_width_m`` wide in plan (a sliver is a facade's mask strip
    back-projected, not a building: measured over seven flights, 11 of 40 false hulls were
    under 4 m wide, no true one under 10 m), without one that lies mostly (``contained``)
    inside a larger one (a second track of the same change, started before the first was
    explored), and, with ``occlusion_check``, without a 'removed' area that the views which
    saw it saw through new structure the flight found (``hidden_by_new_structure``), and,
    with ``confirm`` (a callable: targets -> ``perception.confirm.Confirmation`` each, e.g.
    ``ChangePerception.confirm_targets``), without one whose evidence the flight's views
    refute; each checked target gets its ``confirmation``. A second track is also one whose
    evidence (``Target.core``) lies mostly within 2 m of a larger one's (``shared_evidence``):
    an area split off at the end (``split_areas_by_building``) and the area that tracked the
    same annex on its own reach past each other's hulls. Order kept."""
    keep = [t for t in targets if t.volume >= min_volume_m3 and (min_width_m <= 0 or plan_width(t.hull_vertices) >= min_width_m)]
    if confirm is not None and keep:
        checked = confirm(keep)
        for t, c in zip(keep, checked):
            t.confirmation = c.as_dict()
        keep = [t for t, c in zip(keep, checked) if c.kept]
    if occlusion_check:
        from perception.extract import area_occluders

        occ = [o for _, o in area_occluders(keep)]
        keep = [t for t in keep if not hidden_by_new_structure(t, occ)]
    by_size = sorted(keep, key=lambda t: -t.volume)
    drop: set[int] = set()
    for i, t in enumerate(by_size):
        if any(id(b) not in drop and (containment(t.points, b.points) >= contained
                                      or shared_evidence(t.core, b.core) >= contained) for b in by_size[:i]):
            drop.add(id(t))
    return [t for t in keep if id(t) not in drop]


def shared_evidence(a: np.ndarray, b: np.ndarray, within_m: float = 2.0) -> float:
    """Share of the evidence points ``a (N, 3)`` (``Target.core``) within ``within_m`` of
    evidence ``b (M, 3)``; 0 when either has fewer than 4 points."""
    from scipy.spatial import cKDTree

    if len(a) < 4 or len(b) < 4:
        return 0.0
    d, _ = cKDTree(b).query(a, k=1, distance_upper_bound=within_m)
    return float(np.isfinite(d).mean())


def reported_targets(tracker: "TargetTracker", config, perception=None) -> list[Target]:
    """The change areas a flight reports now: the tracker's explored, current and queued
    areas through ``final_targets`` with the settings of ``config`` (a
    ``mission.config.PerceptionConfig`` or any object with ``min_change_volume_m3``,
    ``min_change_width_m``, ``occlusion_check`` and ``flight_confirmation``); with
    ``perception`` (``perception.pipeline.ChangePerception``, the flight's) and
    ``config.flight_confirmation``, confirmed by all its captures (``perception.confirm``:
    the end of a flight; mid-flight writes leave it out)."""
    targets = tracker.done + ([tracker.current] if tracker.current is not None else []) + tracker.queue
    if getattr(config, "apart_excavations", False):
        targets = apart_from_excavations(targets, kind_of=getattr(perception, "area_kind", None))
    if perception is not None and hasattr(perception, "building_changes"):
        targets = split_areas_by_building(targets, perception.building_changes, tracker)
    tracker.checked = targets
    confirm = None
    if perception is not None and getattr(config, "flight_confirmation", False):
        from perception.confirm import ConfirmParams

        params = ConfirmParams.from_config(config)
        confirm = lambda ts: perception.confirm_targets(ts, params)  # noqa: E731
    out = final_targets(targets, config.min_change_volume_m3, min_width_m=getattr(config, "min_change_width_m", 0.0),
                        occlusion_check=getattr(config, "occlusion_check", True), confirm=confirm)
    if perception is not None and getattr(config, "roof_trim", False) and hasattr(perception, "trim_roofs"):
        out = perception.trim_roofs(out, within_site=bool(getattr(config, "site_clip", False)))
    shape = getattr(config, "new_building_footprint", "hull")
    if perception is not None and shape in ("rectangle", "octagon") and hasattr(perception, "footprint_of"):
        out = [regular_footprint(t, perception.footprint_of(t, shape=shape), shape) for t in out]
    if (perception is not None and shape in ("rectangle", "octagon") and getattr(config, "roof_growth", False)
            and hasattr(perception, "grow_roofs")):
        from perception.roof_extent import RoofGrowthParams

        out = perception.grow_roofs(out, shape=shape,
                                    params=RoofGrowthParams(fraction=float(getattr(config, "roof_growth_fraction", 0.7))),
                                    trim=bool(getattr(config, "roof_trim", False)),
                                    within_site=bool(getattr(config, "site_clip", False)))
    if perception is not None and getattr(config, "wall_fit", False) and hasattr(perception, "fit_to_walls"):
        out = perception.fit_to_walls(out, raise_m=float(getattr(config, "wall_raise_m", 2.0)))
    if perception is not None and getattr(config, "site_clip", False) and hasattr(perception, "clip_to_site"):
        out = perception.clip_to_site(out, min_volume_m3=config.min_change_volume_m3)
    return out


def regular_footprint(t: Target, box, shape: str = "rectangle") -> Target:
    """``t`` with the hull of ``box`` = ``(vertices (K, 3), theta, strength)`` from
    ``ChangePerception.footprint_of`` (``perception.footprint``: a ``shape`` 'rectangle' or
    'octagon' in the street grid), or ``t`` itself (None)."""
    if box is None:
        return t
    V, F, vol = convex_hull(box[0])
    if not len(F):
        return t
    return replace(t, hull_vertices=V, hull_faces=F, volume=vol,
                   footprint={"shape": shape, "grid_deg": round(float(np.degrees(box[1])), 2),
                              "grid_strength": round(float(box[2]), 3), "hull_volume_m3": round(float(t.volume), 1)})


def apart_from_excavations(targets: list[Target], contained: float = 0.5, over_m: float = 1.0,
                           min_points: int = 30, kind_of=None) -> list[Target]:
    """The areas without the excavations they took in (not in the paper). The union branch
    joins every cluster within 2 m of an area (``TargetTracker.gap_m``), so a new building
    beside a building site takes in the site's clusters, and ``final_targets`` then drops the
    excavation's own area as a second track of it (mostly inside the larger hull). Here an
    area that is not an excavation and holds most (``contained``) of an excavation's area
    (``Target.excavation``) gives up its points and evidence inside that area's plan (its
    convex hull grown by ``over_m``, extruded) up to ``over_m`` over the excavation's top:
    the pit's rim, floor and the fill down into it; what it keeps above (a neighbour's roof
    reaching over the plan) stays. An area left with fewer than ``min_points`` points is dropped (it was the pit).
    A 'mixed' area (the union of a pit's 'removed' clusters with 'added' ones) takes the kind
    of what it keeps from ``kind_of`` (a callable: core -> kind or None, e.g.
    ``ChangePerception.area_kind``), so a new building is 'added' again.
    Measured: docs/perception.md, "Neighbouring changes kept apart at the end of a flight"."""
    from scipy.spatial import ConvexHull, QhullError

    pits = [t for t in targets if t.excavation and len(t.points) >= 4]
    if not pits:
        return targets
    out = []
    for t in targets:
        if t.excavation:
            out.append(t)
            continue
        inside = [e for e in pits if containment(e.points, t.points) >= contained]
        if not inside:
            out.append(t)
            continue
        pts, core = t.points, t.core
        for e in inside:
            xy = e.points[:, :2]
            try:
                xy = xy[ConvexHull(xy).vertices]
            except (QhullError, ValueError):
                continue
            # the plan grown by ``over_m``: the area's copy of the pit's points differs from the pit's own
            ring = over_m * np.c_[np.cos(np.arange(8) * np.pi / 4), np.sin(np.arange(8) * np.pi / 4)]
            xy = (xy[:, None, :] + ring[None]).reshape(-1, 2)
            top = float(e.points[:, 2].max()) + over_m
            low = min(float(pts[:, 2].min()), float(e.points[:, 2].min())) - 1.0
            prism = np.concatenate([np.c_[xy, np.full(len(xy), top)], np.c_[xy, np.full(len(xy), low)]])
            pts = pts[~_inside(pts, prism)]
            if len(core):
                core = core[~_inside(core, prism)]
        if len(pts) < min_points:
            continue
        V, F, vol = convex_hull(pts)
        kind = t.kind
        if kind == "mixed" and kind_of is not None and len(core):
            kind = kind_of(core) or kind
        out.append(replace(t, points=pts, hull_vertices=V, hull_faces=F, volume=vol, core=core, kind=kind,
                           history=t.history + [f"apart from excavation {[e.id for e in inside]}"]))
    return out


def split_areas_by_building(targets: list[Target], parts_of, tracker: "TargetTracker") -> list[Target]:
    """The areas with each one involving two or more T1 buildings replaced by one per
    building (``parts_of``: a core -> ``ChangeCluster`` list or None, e.g.
    ``ChangePerception.building_changes``; ``extract.area_building_changes``). The part with
    the most evidence keeps the area's id; the others get ids from ``tracker``, the same
    ones each time the area is cut again (``TargetTracker.split_ids``). Order kept, parts
    in place of their area."""
    out = []
    for t in targets:
        parts = parts_of(t.core if len(t.core) else t.points)
        if not parts:
            out.append(t)
            continue
        parts = sorted(parts, key=lambda c: -_support(c))
        ids = [t.id] + tracker.split_ids(t.id, len(parts) - 1)
        for tid, c in zip(ids, parts):
            pts = _thin(c.points)
            V, F, vol = convex_hull(pts)
            out.append(Target(pts, V, F, c.kind, tid, vol, t.updates,
                              t.history + [f"split by building {c.evidence.get('completed')} of area {t.id}"],
                              support=_support(c), seen_from=t.seen_from, core=_thin(c.evidence_points, max_points=20_000),
                              split_of=t.id))
    return out


def refute_current(tracker: "TargetTracker", perception, config, explore_views: int):
    """Mid-flight refutation of the area being explored (not in the paper): once
    ``explore_views`` exploration stops have been spent on ``tracker.current`` (at least
    ``config.refute_after_views``, 0 = off), every capture so far votes on its evidence with
    the rule of the flight confirmation (``perception.confirm``: ``confirm_point_support``,
    ``confirm_min_share``; the other areas' new structure hides what lies behind it).
    Returns the ``Confirmation`` when the votes refute the area -- the planner may stop
    exploring it -- else None. Refuting needs evidence (``min_voted`` judged points): an
    area no capture could judge is never refuted. The end of the flight confirms every area
    again, this one included, over all the captures."""
    after = int(getattr(config, "refute_after_views", 0) or 0)
    t = tracker.current
    if t is None or perception is None or after <= 0 or explore_views < after \
            or not getattr(config, "flight_confirmation", False):
        return None
    from perception.confirm import ConfirmParams

    conf = perception.confirm_targets([t] + tracker.done + tracker.queue, ConfirmParams.from_config(config), first=1)[0]
    return None if conf.kept else conf


def confirmation_log(tracker: "TargetTracker") -> list[dict]:
    """The flight confirmation's record of every area it checked (kept or refuted), for
    the result folder's log."""
    targets = tracker.checked if tracker.checked is not None else (
        tracker.done + ([tracker.current] if tracker.current is not None else []) + tracker.queue)
    return [{"target_id": int(t.id), "kind": t.kind, "volume_m3": round(float(t.volume), 1),
             "centroid_enu": [round(float(c), 2) for c in t.centroid], **t.confirmation,
             **({} if t.split_of is None else {"split_of": int(t.split_of)})}
            for t in targets if t.confirmation is not None]


def _cameras(*sets: np.ndarray, max_count: int = 128) -> np.ndarray:
    """The camera positions of ``sets`` (oldest first), one per 0.5 m, the latest ``max_count``."""
    P = np.concatenate([np.asarray(a, float).reshape(-1, 3) for a in sets]) if sets else np.zeros((0, 3))
    if not len(P):
        return P
    _, last = np.unique(np.round(P[::-1] / 0.5).astype(np.int64), axis=0, return_index=True)
    P = P[::-1][np.sort(last)][::-1]
    return P[-max_count:]


def hidden_by_new_structure(target: Target, occluders: list, min_hidden: float = 0.5, max_points: int = 64) -> bool:
    """Whether a 'removed' ``target`` is an occlusion artefact: from at least ``min_hidden``
    of the views that saw it (``Target.seen_from``), at least ``min_hidden`` of its raised
    points lie behind new structure (``occluders``: ``perception.extract.Occluder`` of the
    added areas, not standing on the target). A view of T1 structure that new structure
    hides shows the new structure, and the diff mask reads the T1 structure as gone; while
    the new structure is not yet found, extraction cannot discount those views
    (``extract.view_consistency``'s occluders), so the check runs again over the areas the
    whole flight found (measured on a 0.4 km^2 city: the views of the prior path beside an
    80 m extension, before the extension was found, made 3 false 'removed' hulls of the
    buildings behind it)."""
    if target.kind != "removed" or not len(target.seen_from) or not occluders:
        return False
    P = np.asarray(target.points, float)
    P = P[P[:, 2] > P[:, 2].min() + 2.0]
    if len(P) > max_points:
        P = P[np.random.default_rng(int(target.id)).choice(len(P), max_points, replace=False)]
    if not len(P):
        return False
    mine = [o for o in occluders if not o.under(P, margin_m=0.0).any()]
    if not mine:
        return False
    hidden_views = 0
    for cam in target.seen_from:
        hid = np.zeros(len(P), bool)
        for o in mine:
            hid |= o.hides(cam, P)
        hidden_views += hid.mean() >= min_hidden
    return hidden_views >= min_hidden * len(target.seen_from)


def _support(c: ChangeCluster) -> int:
    return int(c.evidence.get("points", len(c.points))) if getattr(c, "evidence", None) else int(len(c.points))


def _completed(c: ChangeCluster) -> frozenset:
    """The T1 buildings cluster ``c`` was completed with (``evidence['completed']``)."""
    return frozenset(int(a) for a in (c.evidence.get("completed") or ())) if getattr(c, "evidence", None) else frozenset()


def min_gap(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between two point sets."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(b).query(a, k=1)
    return float(d.min())


def _thin(points: np.ndarray, voxel: float = 0.5, max_points: int = 60_000) -> np.ndarray:
    key = np.floor(points / voxel).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    pts = points[np.sort(first)]
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), max_points, replace=False)]
    return pts


class TargetTracker:
    """Algorithm 1 lines 10-16 with a queue (module docstring)."""

    def __init__(self, phi: float = 0.3, gap_m: float = 2.0, min_updates: int = 2, tentative_frames: int = 3,
                 stronger: float = 1.25, refine_off_nadir_deg: float = 40.0, union_excavations: bool = True,
                 partial_inside: float = 0.9, cross_kind_gap_m: float = 0.0, guard_completion: bool = True):
        if not 0 < phi < 1:
            raise ValueError(f"phi must be in (0, 1), got {phi}")
        if min_updates < 1:
            raise ValueError(f"min_updates must be >= 1, got {min_updates}")
        if not 0 < partial_inside <= 1:
            raise ValueError(f"partial_inside must be in (0, 1], got {partial_inside}")
        self.phi = float(phi)
        self.stronger = float(stronger)
        self.partial_inside = float(partial_inside)
        self.refine_off_nadir_deg = float(refine_off_nadir_deg)
        self.union_excavations = bool(union_excavations)
        self.gap_m = float(gap_m)
        if not 0 <= cross_kind_gap_m <= self.gap_m:
            raise ValueError(f"cross_kind_gap_m must be in [0, gap_m={self.gap_m}], got {cross_kind_gap_m}")
        self.cross_kind_gap_m = float(cross_kind_gap_m)
        self.guard_completion = bool(guard_completion)
        self.min_updates = int(min_updates)
        self.tentative_frames = int(tentative_frames)
        self._frame = 0
        self._seen: dict[int, int] = {}  # target id -> last frame that saw it
        self._current: Target | None = None
        self._queue: list[Target] = []
        self._done: list[Target] = []
        self._next_id = 1
        self._last_position = np.zeros(3)
        self._split_ids: dict[int, list[int]] = {}
        self.checked: list[Target] | None = None
        """the areas ``reported_targets`` last checked (with any split by building)"""

    @classmethod
    def from_config(cls, phi: float, perception) -> "TargetTracker":
        """The tracker of a flight: ``phi`` (``planning.phi``) and the tracking keys of a
        ``mission.config.PerceptionConfig`` (``union_excavations``, ``cross_kind_gap_m``,
        ``guard_completion``)."""
        return cls(phi=phi, union_excavations=perception.union_excavations,
                   cross_kind_gap_m=perception.cross_kind_gap_m,
                   guard_completion=perception.guard_completion)

    def split_ids(self, area: int, n: int) -> list[int]:
        """``n`` ids for the parts cut from ``area`` beside the one that keeps its id: fresh
        ones the first time, the same ones when the area is cut again (the result is
        written more than once)."""
        ids = self._split_ids.setdefault(int(area), [])
        while len(ids) < n:
            ids.append(self._next_id)
            self._next_id += 1
        return ids[:n]

    @property
    def current(self) -> Target | None:
        return self._current

    @property
    def queue(self) -> list[Target]:
        """Confirmed change areas waiting (tentative ones are not listed)."""
        return [q for q in self._queue if q.updates >= self.min_updates]

    @property
    def tentative(self) -> list[Target]:
        return [q for q in self._queue if q.updates < self.min_updates]

    @property
    def done(self) -> list[Target]:
        return list(self._done)

    def _make(self, points: np.ndarray, kind: str, tid: int | None = None, support: int = 0,
              seen_from: np.ndarray | None = None, core: np.ndarray | None = None, excavation: bool = False,
              completed=()) -> Target:
        pts = _thin(np.asarray(points, float))
        V, F, vol = convex_hull(pts)
        if tid is None:
            tid, self._next_id = self._next_id, self._next_id + 1
        core = pts if core is None else _thin(np.asarray(core, float).reshape(-1, 3), max_points=20_000)
        return Target(pts, V, F, kind, tid, vol, support=int(support),
                      seen_from=np.zeros((0, 3)) if seen_from is None else seen_from, core=core,
                      excavation=bool(excavation), completed=frozenset(int(a) for a in completed))

    def _from_cluster(self, c: ChangeCluster, t: Target | None = None) -> Target:
        """A target whose hull is ``c``'s: a new one, or ``t`` replaced (its id and cameras kept)."""
        done = _completed(c)
        if t is None:
            return self._make(c.points, c.kind, support=_support(c), seen_from=_cameras(c.cameras),
                              core=c.evidence_points, excavation=bool(c.evidence.get("excavation")), completed=done)
        return self._make(c.points, c.kind, t.id, _support(c), _cameras(t.seen_from, c.cameras), c.evidence_points,
                          excavation=bool(c.evidence.get("excavation")), completed=done)

    def _pit_union(self, t: Target, c: ChangeCluster) -> bool:
        """Both an excavation (``union_excavations``): the union branch whatever the IoU."""
        return self.union_excavations and t.excavation and bool(c.evidence.get("excavation"))

    def _union(self, t: Target, c: ChangeCluster, note: str) -> Target:
        """The area ``t`` grown by the cluster ``c`` (the paper's union branch). With
        ``guard_completion``, a cluster with less evidence than the area that completed a T1
        building the area has not taken in adds its points without that building: a partial
        view of an annex's far edge completed the neighbour across the 1.4 m gap -- its
        triangulated points stood 1.4-1.9 m from either building, its masks' extent touched
        only the neighbour -- and the union took the whole neighbour into the extension
        (demo, simulation seed 2, with a third pair partner: IoU 0.87 -> 0.30,
        docs/perception.md). One frame cannot tell; the area's fuller evidence can."""
        done = _completed(c)
        points, taken = c.points, done
        if (self.guard_completion and done - t.completed and _support(c) < t.support
                and c.uncompleted is not None):
            points, taken = c.uncompleted, frozenset()
            note += f" without building {sorted(done - t.completed)}"
        new = self._make(np.concatenate([t.points, points]), t.kind if t.kind == c.kind else "mixed", t.id,
                         max(t.support, _support(c)), _cameras(t.seen_from, c.cameras),
                         np.concatenate([t.core, c.evidence_points]), excavation=self._pit_union(t, c),
                         completed=t.completed | taken)
        new.history = t.history + [note]
        return new

    def _associated(self, t: Target, c: ChangeCluster) -> tuple[bool, float]:
        """The pair is one change area: the hull volumes overlap, or the point sets come
        within ``gap_m`` -- within ``cross_kind_gap_m`` when one is 'added' and the other
        'removed' (a demolished building and a new one on the next lot are two changes;
        measured on a replayed flight: a ghost 'removed' area joined a new 62 m tower 2 m
        away, one 50 587 m^3 hull for both, docs/perception.md "Opposite kinds")."""
        iou = hull_iou(t.points, c.points)
        gap = self.cross_kind_gap_m if {t.kind, c.kind} == {"added", "removed"} else self.gap_m
        return (iou > 0 or min_gap(c.points, t.points) <= gap), iou

    def _apply_rule(self, t: Target, c: ChangeCluster, iou: float) -> Target:
        """The paper's rule on an associated pair."""
        if iou < self.phi or self._pit_union(t, c):
            new = self._union(t, c, f"union iou={iou:.2f}" + (" excavation" if iou >= self.phi else ""))
        elif _support(c) < t.support and (c.volume < 0.5 * t.volume
                                          or containment(c.points, t.points) >= self.partial_inside):
            # a partial view (less evidence, and less than half the volume or lying inside the
            # area's hull) does not replace a fuller reconstruction of the same area: the
            # rule's 'newest is best' holds for views of the whole area, not for the edge of
            # the footprint (measured on two demo flights: the added building's hull ended at
            # a third of its volume), nor for views that no longer see its new roof (a raised
            # building explored away from overhead: one replacement at a time, each above
            # half the volume, its hull fell to the old building's, 21 962 -> 9 377 m^3). A
            # cluster reproducing the hull keeps it too, with its best evidence count; letting
            # such a cluster replace (IoU >= 0.9) was tried and flew worse on four scenes
            # (docs/perception.md, "A raised building worn down")
            new = replace(t, history=t.history + [f"keep iou={iou:.2f} partial"],
                          seen_from=_cameras(t.seen_from, c.cameras))
        else:
            new = self._from_cluster(c, t)
            new.history = t.history + [f"replace iou={iou:.2f}"]
        new.updates = t.updates + 1
        return new

    def update(self, clusters: list[ChangeCluster], drone_position: np.ndarray) -> Target | None:
        """Feed this frame's candidate clusters; returns the current target T^t (or None)."""
        pos = np.asarray(drone_position, float).reshape(3)
        self._last_position = pos
        self._frame += 1
        touched: set[int] = set()
        order = sorted(range(len(clusters)), key=lambda i: float(np.min(np.linalg.norm(clusters[i].points - pos, axis=1))))
        for i in order:
            c = clusters[i]
            if len(c.points) < 4:
                continue
            if self._refine_done(c, touched):
                continue
            if self._current is not None:
                assoc, iou = self._associated(self._current, c)
                if assoc:
                    self._current = self._apply_rule(self._current, c, iou)
                    continue
            for k, q in enumerate(self._queue):
                assoc, iou = self._associated(q, c)
                if assoc:
                    if q.id in touched:  # one update per area and frame
                        break
                    self._queue[k] = self._apply_rule(q, c, iou)
                    touched.add(q.id)
                    self._seen[q.id] = self._frame
                    break
            else:
                t = self._from_cluster(c)
                t.history.append("new")
                self._queue.append(t)
                touched.add(t.id)
                self._seen[t.id] = self._frame
        # forget tentative areas not seen again in time
        self._queue = [q for q in self._queue if q.updates >= self.min_updates
                       or self._frame - self._seen.get(q.id, self._frame) < self.tentative_frames]
        if self._current is None:
            self._pop_nearest()
        return self._current

    def _refine_done(self, c: ChangeCluster, touched: set[int]) -> bool:
        """A cluster associated with an explored area replaces that area's hull when it is
        larger and either overlaps it by IoU >= phi (the paper's replace branch) or contains
        most of it (later, better placed views see more of it); it never re-opens the area
        for exploration. True when the cluster belonged to an explored area."""
        for k, d in enumerate(self._done):
            assoc, iou = self._associated(d, c)
            if assoc and self._off_nadir_deg(c.points) > self.refine_off_nadir_deg:
                # seen from far and low: a facade's mask pixels back-project onto the roof
                # plane in a strip up to h tan(angle) wide, and the roof is foreshortened;
                # the area's exploration saw it from above (measured on a demo flight: a
                # raised building's hull grew 11 m toward views 120-200 m away)
                return True
            if assoc and self._pit_union(d, c):
                # an excavation's clusters each reach part of its rim; the union of the
                # consistent ones is its extent (a pit does not lean: no facade strip)
                if d.id not in touched:
                    new = self._union(d, c, f"refine union iou={iou:.2f} excavation")
                    new.updates = d.updates + 1
                    self._done[k] = new
                    touched.add(d.id)
                return True
            if assoc:
                # only the replace branch, and only by a hull no smaller: a cluster from
                # views passing by covers less of the area than its exploration did, and a
                # union with whatever lies next to it would grow it with its neighbours
                # a fuller view that contains most of the explored hull replaces it too (the
                # first, partial track of a change; the rule's union branch would also take in
                # whatever lies beside it)
                fuller = c.volume > d.volume and (iou >= self.phi or containment(d.points, c.points) >= 0.5)
                # an overlapping cluster with clearly more evidence replaces it as well (an area
                # first explored from far, oblique views: its hull shifted and low, and a
                # later pass overhead sees it whole; measured on a demo flight: 0.16 -> 0.69)
                stronger = iou > 0 and _support(c) >= self.stronger * max(d.support, 1)
                if d.id not in touched and (fuller or stronger):
                    new = self._from_cluster(c, d)
                    new.history = d.history + [f"refine iou={iou:.2f}" + ("" if fuller else " stronger")]
                    new.updates = d.updates + 1
                    self._done[k] = new
                    touched.add(d.id)
                return True
        return False

    def _off_nadir_deg(self, points: np.ndarray) -> float:
        """Angle from the vertical of the line from the drone to the centroid of ``points``."""
        d = np.asarray(points, float).mean(axis=0) - self._last_position
        return float(np.degrees(np.arctan2(np.hypot(d[0], d[1]), max(-d[2], 1e-6))))

    def _pop_nearest(self) -> None:
        ready = [k for k, q in enumerate(self._queue) if q.updates >= self.min_updates]
        if not ready:
            self._current = None
            return
        d = [float(np.min(np.linalg.norm(self._queue[k].points - self._last_position, axis=1))) for k in ready]
        self._current = self._queue.pop(ready[int(np.argmin(d))])

    def finish_current(self) -> Target | None:
        """The planner found T^t explored: push it to ``done``, pop the nearest queued area;
        returns the closed area (None: there was none)."""
        t = self._current
        if t is not None:
            self._done.append(t)
        self._current = None
        self._pop_nearest()
        return t

    def finish_nearest(self, centroid: np.ndarray, within_m: float = 25.0) -> Target | None:
        """Close the area a flight's log closed (``revisit replay``): of the current and the
        confirmed queued areas, the one nearest ``centroid (3,)`` (the closed area's centroid,
        as the flight recorded it; by its own centroid or its nearest point, whichever is
        nearer), if that is within ``within_m``; returns it, or None (nothing closed: the
        replay found no such area). A replay whose
        perception tracks other areas than the flight did would otherwise close whatever it
        has current, and explore the flight's area as if it were another."""
        c = np.asarray(centroid, float).reshape(3)
        ready = ([self._current] if self._current is not None else []) + self.queue
        if not ready:
            return None
        d = [min(float(np.linalg.norm(t.centroid - c)), float(np.min(np.linalg.norm(t.points - c, axis=1))))
             if len(t.points) else np.inf for t in ready]
        k = int(np.argmin(d))
        if d[k] > within_m:
            return None
        t = ready[k]
        if t is self._current:
            return self.finish_current()
        self._queue = [q for q in self._queue if q is not t]  # by identity: == compares arrays
        self._done.append(t)
        return t
