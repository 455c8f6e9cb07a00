"""The footprint of a new building: a rectangle or an octagon in the local street grid (not in the paper).

Why. The paper's change area is the convex hull of the points DUSt3R reconstructs from the
latest eight images (Sec. 5). Revisit's classical evidence for a new building is its
roof: triangulated points fix the height, the diff masks give the extent
(``perception.extract.roof_plane_points``). Masks cover a new roof in part (a weakly
textured roof that resembles what stood there), so the hull of the evidence is a
polygon inside the roof that cuts its corners: measured on 13 added buildings in nine
flights of five 300 m rehearsal scenes, the hulls' volume IoU was 0.32-0.73 (mean 0.55;
with the rectangle 0.63, docs/perception.md).

What. Buildings in a city stand in the street grid of their neighbours. The local grid's
direction is read from T1 itself: the building walls (faces labelled building, normal
within ``max_wall_nz`` of horizontal) within ``radius_m`` of the area, each wall's
azimuth folded modulo 90 degrees (the four sides of a rectangle agree) and averaged
as ``exp(4 i theta)`` weighted by area. ``strength`` is the length of that mean (1: every
wall on one grid; a rotated and an unrotated block half and half: 0). Where the grid is
clear (``strength >= min_strength``) a new building's footprint is the rectangle, in that
grid, that bounds its evidence; its height range stays the hull's. Elsewhere the hull
stays. Only areas of new structure standing clear of every T1 building get the
rectangle (``applies``): a raised or extended building's volume is completed with its
T1 building (``perception.extract.BuildingObjects``), which already gives its shape, and
an excavation keeps its hull (its sloped sides: a rectangle lowered 7 of 9 pits' IoU).

The octagon (``octagonal_footprint``, the default since 2026-12-24): the rectangle that
bounds the 1st-99th percentiles of the area's points along the grid axes, cut by the
rectangle at 45 degrees to the grid that bounds the evidence hull. The rectangle fills out
every protrusion of the evidence to a full side (an L-shaped building's missing quarter, a
ghost strip along part of a side, a tower's stray roof points); measured on 15 added
buildings of ten flights, mean IoU 0.587 with the rectangle, 0.632 with the octagon
(docs/perception.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _building_triangles(mesh) -> np.ndarray:
    """``(N, 3, 3)`` the triangles of ``mesh``'s faces labelled building."""
    from planning.config import LABEL_ID

    sel = np.flatnonzero(np.asarray(mesh.face_labels) == LABEL_ID["building"])
    return np.asarray(mesh.vertices, np.float64)[np.asarray(mesh.faces)[sel]].reshape(-1, 3, 3)


@dataclass(frozen=True)
class WallField:
    """T1's building walls in plan: ``xy (N, 2)`` face centroids, ``c4``/``s4 (N,)`` the
    area-weighted ``cos``/``sin`` of four times each wall normal's azimuth."""

    xy: np.ndarray
    c4: np.ndarray
    s4: np.ndarray

    @classmethod
    def of(cls, mesh, max_wall_nz: float = 0.3) -> "WallField":
        """From a ``planning.scene.Mesh`` (``vertices``, ``faces``, ``face_labels``)."""
        tri = _building_triangles(mesh)
        if not len(tri):
            return cls(np.zeros((0, 2)), np.zeros(0), np.zeros(0))
        cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        area2 = np.linalg.norm(cross, axis=1)
        n = cross / np.maximum(area2, 1e-12)[:, None]
        wall = (np.abs(n[:, 2]) <= max_wall_nz) & (area2 > 1e-9)
        az = np.arctan2(n[wall, 1], n[wall, 0])
        w = 0.5 * area2[wall] * np.hypot(n[wall, 0], n[wall, 1])
        return cls(tri[wall].mean(axis=1)[:, :2], w * np.cos(4 * az), w * np.sin(4 * az))


class BuildingPlan:
    """Where T1 has buildings in plan: points over every building-labelled face
    (``perception.extract.face_points``, about one per square metre) in a KD-tree. Unlike
    ``perception.extract.BuildingObjects`` it needs no separate building objects (a merged
    mesh has them too)."""

    def __init__(self, mesh, spacing_m: float = 1.0):
        from scipy.spatial import cKDTree

        from perception.extract import face_points

        tri = _building_triangles(mesh)
        pts = face_points(tri, spacing_m)[0] if len(tri) else np.zeros((0, 3))
        self.tree = cKDTree(pts[:, :2]) if len(pts) else None

    def over(self, points: np.ndarray, within_m: float = 1.0) -> np.ndarray:
        """``(N,) bool``: ``points (N, >= 2)`` within ``within_m`` of a T1 building in plan."""
        points = np.asarray(points, np.float64)
        if self.tree is None or not len(points):
            return np.zeros(len(points), bool)
        d, _ = self.tree.query(points[:, :2], k=1, distance_upper_bound=within_m)
        return np.isfinite(d)


def grid_orientation(walls: WallField, center_xy: np.ndarray, radius_m: float = 80.0) -> tuple[float, float]:
    """``(theta, strength)``: the street grid's direction (radians in [-pi/4, pi/4): a
    rectangle's sides lie along ``theta`` and ``theta + pi/2``) from the walls within
    ``radius_m`` of ``center_xy (2,)``, and the length of the mean of ``exp(4 i az)``
    (module docstring). No wall near: ``(0.0, 0.0)``."""
    if not len(walls.xy):
        return 0.0, 0.0
    near = np.sum((walls.xy - np.asarray(center_xy, np.float64)[:2]) ** 2, axis=1) <= radius_m**2
    if not near.any():
        return 0.0, 0.0
    c, s = float(walls.c4[near].sum()), float(walls.s4[near].sum())
    total = float(np.hypot(walls.c4[near], walls.s4[near]).sum())
    if total <= 0:
        return 0.0, 0.0
    return float(np.arctan2(s, c) / 4.0), float(np.hypot(c, s) / total)


def _grid_rectangle(xy: np.ndarray, theta: float, percentile: float = 0.0) -> np.ndarray:
    """``(4, 2)`` counter-clockwise corners of the rectangle along ``theta`` that bounds the
    ``percentile``-th to ``100 - percentile``-th percentiles of ``xy (N, 2)`` along its axes
    (0: their extremes)."""
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, -s], [s, c]])  # grid frame -> ENU
    uv = np.asarray(xy, np.float64) @ R  # ENU -> grid frame
    if percentile > 0:
        (u0, v0), (u1, v1) = np.percentile(uv, percentile, axis=0), np.percentile(uv, 100.0 - percentile, axis=0)
    else:
        (u0, v0), (u1, v1) = uv.min(axis=0), uv.max(axis=0)
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]]) @ R.T


def _prism(plan: np.ndarray, vertices: np.ndarray) -> np.ndarray:
    """``(2K, 3)``: the plan polygon ``(K, 2)`` at the height range of ``vertices (N, 3)``."""
    z0, z1 = float(vertices[:, 2].min()), float(vertices[:, 2].max())
    return np.vstack([np.c_[plan, np.full(len(plan), z0)], np.c_[plan, np.full(len(plan), z1)]])


def rectangular_footprint(vertices: np.ndarray, theta: float) -> np.ndarray:
    """``(8, 3)``: the box whose plan is the rectangle along ``theta`` bounding
    ``vertices (N, 3)`` and whose height range is theirs."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    return _prism(_grid_rectangle(v[:, :2], theta), v)


def octagonal_footprint(vertices: np.ndarray, theta: float, points: np.ndarray | None = None,
                        percentile: float = 1.0) -> np.ndarray:
    """``(2K, 3)``: the prism whose plan is the rectangle along ``theta`` that bounds the
    area, cut by the rectangle along ``theta + 45 deg`` that bounds ``vertices (N, 3)`` (its
    evidence hull): an octagon, fewer sides where a cut misses; its height range is the
    vertices'. The grid rectangle bounds ``vertices``, or with ``points (M, 3)`` (the area's
    points) their ``percentile``-th to ``100 - percentile``-th percentiles along each grid
    axis: a few stray roof points metres past a wall (facade ghosts the trim left, a tall
    tower's above all) do not carry a whole side out with them. A corner of the grid
    rectangle the evidence does not reach along the diagonal is cut off through the farthest
    hull vertex that does: an L-shaped building is not filled out to its bounding rectangle."""
    import shapely.geometry as sg

    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    if points is None or len(points) < 20:
        grid = sg.Polygon(_grid_rectangle(v[:, :2], theta))
    else:
        grid = sg.Polygon(_grid_rectangle(np.asarray(points, np.float64)[:, :2], theta, percentile))
    plan = grid.intersection(sg.Polygon(_grid_rectangle(v[:, :2], theta + np.pi / 4.0)))
    if plan.is_empty or plan.area <= 0:
        plan = grid
    return _prism(np.asarray(plan.exterior.coords, np.float64)[:-1], v)


def applies(kind: str, core_over: np.ndarray, points_over: np.ndarray, max_over: float = 0.1) -> bool:
    """Whether an area gets the rectangle: new structure (``kind`` 'added') standing off
    T1's buildings but for at most ``max_over`` of its evidence (``core_over (N,)`` bool:
    the core's points within a metre of a T1 building in plan) and of its hull's points
    (``points_over (M,)``: an extension's evidence stands beside its building, and its
    completion brings that building into the hull's points)."""
    core_over, points_over = np.asarray(core_over, bool), np.asarray(points_over, bool)
    return (kind == "added" and len(core_over) >= 4 and len(points_over) >= 4
            and float(core_over.mean()) <= max_over and float(points_over.mean()) <= max_over)

