"""A T1 building's walls, and a change's hull fitted to them (not in the paper).

Why. The change volume of a removed, raised or extended building is completed with its
T1 building (``perception.extract.BuildingObjects``): the bundle contract's ground truth
is the old volume, or the union of the old and the new. T1 is a reconstruction, and its
geometry is "slightly wobbly" (``../shared/design/scene-bundle.md``): its walls undulate
about the true wall planes. A convex hull takes the outermost point in every direction,
so the completed hull stands out by the wobble's crest on every side. Measured on the
removed buildings of eight replayed rehearsal flights, the T1 buildings' extremes stood
0.6-0.8 m past the true walls on each side, the plan 11-16 % too large, and the removals'
volume IoU was 0.85-0.92 (docs/perception.md, "A T1 building's walls").

What. ``walls_of``: the building's walls are found as the peaks of its wall points'
normal azimuths (faces within ``max_nz`` of vertical, 2-degree bins). A wall's plane is
the **median** offset, along its normal, of the points that face that way and lie within
``band_m`` of the walls' outermost point along it. The median is the plane the
surface undulates about; with straight walls it is the wall itself, so an exact T1 loses
nothing. ``wall_cuts`` decides which walls cut a change's hull. Along a wall's normal the
hull may stand past the building's outermost point:

- by no more than ``tolerance_m``: the wobble. The hull is cut at the wall plane.
- by more, with what stands past rising ``raise_m`` above the building's top (its 98th
  height percentile): the spill of a raised building's new top over its old walls. The
  new top's plane extent comes from the masks, which also cover its new facades. It is
  cut at the wall plane too: a raised building rises within its walls.
- otherwise (an annex no taller than the building, other new structure): no cut.

A wall never cuts across another T1 building the same hull holds (a removed neighbour
reported with an extended one). A removal (``Target.kind`` 'removed') is also cut at the top
of the buildings it holds, ``ceiling_m`` over their highest point: nothing of the old volume
stood higher (11-12 points triangulated over the cleared lot had carried two removals'
hulls 6 m over their roofs), unless a tenth of its evidence stands there (``raise_m``
over the top: 25-35 % on three raised buildings whose hidden old roof read as removed). ``cut_hull`` intersects the hull with the cuts'
half-spaces (scipy's ``HalfspaceIntersection``, about a Chebyshev centre from HiGHS).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Wall:
    """One wall of a T1 building in plan: ``normal (2,)`` outward, unit; ``offset`` the
    plane ``normal . xy = offset`` (the median of its points); ``outer`` the outermost of
    the building's wall points along ``normal``."""

    normal: np.ndarray
    offset: float
    outer: float


def walls_of(points: np.ndarray, normals: np.ndarray, band_m: float = 2.0, max_nz: float = 0.3,
             bin_deg: float = 2.0, min_points: int = 15, apart_deg: float = 15.0,
             window_deg: float = 8.0) -> list[Wall]:
    """The walls of one building from its surface ``points (N, 3)`` and their unit
    ``normals (N, 3)``: each peak of the wall normals' azimuth histogram (``bin_deg`` bins,
    peaks ``apart_deg`` apart, at least ``min_points``) whose points within ``window_deg``
    face the way the mean of their normals gives; its offset is the median, along that
    normal, of those of them within ``band_m`` of the outermost wall point (``Wall.outer``)."""
    P = np.asarray(points, np.float64).reshape(-1, 3)
    N = np.asarray(normals, np.float64).reshape(-1, 3)
    w = np.abs(N[:, 2]) < max_nz
    if w.sum() < min_points:
        return []
    xy_all = P[w, :2]
    Nw = N[w]
    az = np.degrees(np.arctan2(Nw[:, 1], Nw[:, 0])) % 360.0
    hist, _ = np.histogram(az, bins=int(round(360.0 / bin_deg)), range=(0.0, 360.0))
    out: list[Wall] = []
    peaks: list[float] = []
    for k in np.argsort(-hist, kind="stable"):
        if hist[k] < min_points:
            break
        a = (k + 0.5) * bin_deg
        if any(abs((a - b + 180.0) % 360.0 - 180.0) < apart_deg for b in peaks):
            continue
        peaks.append(a)
        near = np.abs((az - a + 180.0) % 360.0 - 180.0) < window_deg
        u = Nw[near, :2].mean(axis=0)
        u = u / max(float(np.linalg.norm(u)), 1e-12)
        wall = None
        for _ in range(2):  # the normal, then the plane's own direction
            outer = float((xy_all @ u).max())
            sel = np.flatnonzero(near)[xy_all[near] @ u > outer - band_m]
            if len(sel) < min_points:
                wall = None
                break
            wall = Wall(u, float(np.median(xy_all[sel] @ u)), outer)
            # the principal axis of the plane's points: a peak of normals tilted off a
            # wobbly wall selects a strip of that wall, whose axis is the wall's own
            c = xy_all[sel] - xy_all[sel].mean(axis=0)
            axis = np.linalg.eigh(c.T @ c)[1][:, -1]
            n = np.array([axis[1], -axis[0]])
            u = n if n @ u >= 0 else -n
            near = (Nw[:, :2] @ u) > np.cos(np.radians(window_deg + apart_deg)) * np.linalg.norm(Nw[:, :2], axis=1)
        if wall is None or any(float(wall.normal @ w.normal) > np.cos(np.radians(apart_deg)) for w in out):
            continue
        out.append(wall)
    return out


def wall_cuts(hull_vertices: np.ndarray, points: np.ndarray, buildings: list[tuple[np.ndarray, list[Wall]]],
              tolerance_m: float = 1.0, raise_m: float = 2.0) -> list[tuple[np.ndarray, float]]:
    """``[(normal (2,), offset), ...]``: the walls of the T1 ``buildings`` a change's hull
    holds (``(points (M, 3), walls)`` each) that cut the hull (``hull_vertices (K, 3)``; its
    change's ``points (N, 3)``), by the rules of the module's docstring: the hull stands
    no more than ``tolerance_m`` past the building's outermost point along the wall's
    normal, or what of ``points`` stands past it rises (90th percentile) ``raise_m`` above
    the building's top; and no other held building reaches ``tolerance_m`` past the wall."""
    V = np.asarray(hull_vertices, np.float64).reshape(-1, 3)
    X = np.asarray(points, np.float64).reshape(-1, 3)
    cuts = []
    for i, (P, walls) in enumerate(buildings):
        others = [Q for j, (Q, _) in enumerate(buildings) if j != i]
        top = float(np.quantile(P[:, 2], 0.98))
        for w in walls:
            reach = float((V[:, :2] @ w.normal).max())
            if reach <= w.offset:
                continue
            if any(float((Q[:, :2] @ w.normal).max()) > w.offset + tolerance_m for Q in others):
                continue
            if reach > w.outer + tolerance_m:
                past = X[(X[:, :2] @ w.normal) > w.outer + tolerance_m]
                if not len(past) or float(np.quantile(past[:, 2], 0.9)) <= top + raise_m:
                    continue
            cuts.append((w.normal, w.offset))
    return cuts


def cut_hull(vertices: np.ndarray, cuts: list[tuple[np.ndarray, float]], min_depth_m: float = 0.5,
             ceiling: float | None = None) -> np.ndarray | None:
    """``(M, 3)``: the vertices of the convex hull of ``vertices`` cut by the vertical
    half-spaces ``normal . xy <= offset`` of ``cuts`` (and by ``z <= ceiling``); None where
    the cut leaves no solid at least ``min_depth_m`` deep (no interior point that far from
    every face)."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection, QhullError

    try:
        eq = ConvexHull(np.asarray(vertices, np.float64)).equations
    except (QhullError, ValueError):
        return None
    extra = np.array([[n[0], n[1], 0.0, -h] for n, h in cuts] + ([] if ceiling is None else [[0.0, 0.0, 1.0, -ceiling]]))
    extra = extra.reshape(-1, 4)
    A = np.vstack([eq, extra])
    norm = np.linalg.norm(A[:, :3], axis=1)
    # the Chebyshev centre: the interior point farthest from every face
    res = linprog(np.r_[0.0, 0.0, 0.0, -1.0], A_ub=np.c_[A[:, :3], norm], b_ub=-A[:, 3],
                  bounds=[(None, None)] * 3 + [(0, None)], method="highs")
    if not res.success or res.x[3] < min_depth_m:
        return None
    try:
        return HalfspaceIntersection(A, res.x[:3]).intersections
    except (QhullError, ValueError):
        return None


@dataclass(frozen=True)
class WallFit:
    """A change's hull fitted to the T1 buildings it holds (``fit_hull``): ``vertices (M,
    3)`` of the new hull; ``walls`` the wall planes that cut it; ``ceiling`` a removal's
    cut height; ``raised_to`` the heights the raised buildings' plans were lifted to."""

    vertices: np.ndarray
    walls: int
    ceiling: float | None
    raised_to: tuple[float, ...]

    def as_dict(self, buildings: int, volume_before_m3: float) -> dict:
        out = {"walls": self.walls, "buildings": buildings, "volume_before_m3": round(float(volume_before_m3), 1)}
        if self.ceiling is not None:
            out["ceiling_m"] = round(self.ceiling, 2)
        if self.raised_to:
            out["raised_to_m"] = [round(h, 2) for h in self.raised_to]
        return out


def _over(P: np.ndarray, X: np.ndarray, raise_m: float):
    """``(plan, over (N,) bool)``: building ``P``'s plan (a shapely polygon, the convex hull
    of its points) and which of ``X`` stand in it ``raise_m`` over its top."""
    import shapely
    import shapely.geometry as sg

    plan = sg.MultiPoint(P[:, :2]).convex_hull
    top = float(P[:, 2].max())
    over = (X[:, 2] > top + raise_m) & shapely.contains_xy(plan, X[:, 0], X[:, 1])
    return plan, over


RAISE_SHARE = 0.1
"""The share of a change's evidence standing over a T1 building's top that makes it a raise
(``raised_top``), and under which a removal's points over the top are ghosts (``fit_hull``)."""


def raised_top(P: np.ndarray, points: np.ndarray, core: np.ndarray, raise_m: float = 2.0,
               min_share: float = RAISE_SHARE, min_cover: float = 0.3, min_points: int = 10) -> float | None:
    """The height of a raise over T1 building ``P (M, 3)``, or None: at least
    ``min_share`` of the change's evidence ``core`` standing in its plan ``raise_m`` over its
    top, and the plan hull of its ``points`` there (``min_points`` or more) covering
    ``min_cover`` of the building's plan. The height: the median of those points' top
    quartile (the new roof). A raised building's new top is seen in part (measured on
    eight raises: 45-93 % of the plan), and the convex hull of the old building and that
    part slopes from the old roof's edge to the new roof: the old plan lifted to the new
    roof fills it out. A partial raise (a storey on part of the roof) covering
    ``min_cover`` is filled out too."""
    import shapely.geometry as sg

    plan, over = _over(P, points, raise_m)
    _, over_core = _over(P, core, raise_m)
    if over.sum() < min_points or over_core.mean() < min_share or plan.area <= 0:
        return None
    up = points[over]
    if sg.MultiPoint(up[:, :2]).convex_hull.intersection(plan).area < min_cover * plan.area:
        return None
    z = up[:, 2]
    return float(np.median(z[z >= np.percentile(z, 75)]))


def fit_hull(hull_vertices: np.ndarray, points: np.ndarray, core: np.ndarray, kind: str,
             held: list[tuple[np.ndarray, list[Wall]]], tolerance_m: float = 1.0, raise_m: float = 2.0,
             ceiling_m: float = 0.5, min_cover: float = 0.3) -> WallFit | None:
    """A change's hull (``hull_vertices``; its ``points``, its evidence ``core``, its
    ``kind``) fitted to the T1 buildings it holds (``held``: ``(points, walls)`` each), or
    None where nothing changes or the cut would leave nothing: a raised building's plan
    lifted to its new roof (``raised_top``); the hull cut at the walls (``wall_cuts``); a
    removal (``kind`` 'removed') with less than a tenth of its evidence over the buildings'
    top cut ``ceiling_m`` over it."""
    import shapely.geometry as sg

    V = np.asarray(hull_vertices, np.float64).reshape(-1, 3)
    X = np.asarray(points, np.float64).reshape(-1, 3)
    core = np.asarray(core, np.float64).reshape(-1, 3) if len(core) else X
    if not held:
        return None
    raised = []
    for P, _ in held:
        h = raised_top(P, X, core, raise_m, min_cover=min_cover)
        if h is not None:
            ring = np.asarray(sg.MultiPoint(P[:, :2]).convex_hull.exterior.coords)[:-1]
            V = np.vstack([V, np.c_[ring, np.full(len(ring), h)]])
            raised.append(h)
    cuts = wall_cuts(V, X, held, tolerance_m=tolerance_m, raise_m=raise_m)
    ceiling = None
    if kind == "removed" and not raised:
        top = max(float(P[:, 2].max()) for P, _ in held)
        over = np.any([_over(P, core, raise_m)[1] for P, _ in held], axis=0)
        # a few points over the roof are ghosts over the cleared lot; many are a raise the
        # evidence mistook for a removal (its old roof hidden under the new top)
        if float(V[:, 2].max()) > top + ceiling_m and over.mean() < RAISE_SHARE:
            ceiling = top + ceiling_m
    if not cuts and ceiling is None and not raised:
        return None
    W = cut_hull(V, cuts, ceiling=ceiling) if cuts or ceiling is not None else V
    if W is None:
        return None
    return WallFit(W, len(cuts), ceiling, tuple(raised))
