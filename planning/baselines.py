"""Baselines of the paper's Sec. 7.1 and 7.2, as flight plans of capture stops.

Region-Division (RD, Liu et al. 2021, as the paper's Sec. 7.1 uses it): the region is
divided into a predefined grid of square cells of side epsilon / k (k = 2 or 3); the drone
visits every cell centre at the safe height on a boustrophedon (lawn-mower) path and takes
four images per cell, tilted by the rig's tilt toward +x, -x, +y, -y. epsilon is the side
of one nadir image footprint at the safe height (the short side,
``2 (h - z_ground) tan(vfov / 2)``): the paper's grid sizes are fractions of what one image
covers (its Table 1 grid counts, 12 and 20 cells, fit a region about 1.6 x 1.2 epsilon).

Full re-exploration (what a team does today, Sec. 7.2 / Table 3): a reconstruction-grade
coverage flight over the whole scene -- a double grid (two perpendicular lawn-mower passes)
of nadir and oblique captures with ``front_overlap`` / ``side_overlap`` of the nadir
footprint, which observes every upward-facing sample of the region. The same planner
over each detected hull's padded footprint gives the *reconstruction flight over the hulls*;
``reconstruction_lengths`` compares its length (hull flights linked by a TSP tour from home)
with the whole-scene flight, as in Table 3.

Pure: arrays in, ``FlightPlan`` out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planning.config import CameraConfig, RigConfig
from planning.view import orientation_rotations


@dataclass
class FlightPlan:
    """Stops in flying order: ``positions (S, 3)`` ENU; ``rotations[s] (k, 3, 3)`` cam2world
    of the views captured at stop s; ``orientation[s] (k,)``; ``name``; ``cell`` side (m)."""

    name: str
    positions: np.ndarray
    rotations: list[np.ndarray]
    orientation: list[np.ndarray]
    cell_m: float = 0.0

    @property
    def n_stops(self) -> int:
        return int(len(self.positions))

    @property
    def n_views(self) -> int:
        return int(sum(len(r) for r in self.rotations))

    def length(self, home: np.ndarray | None = None) -> float:
        """Polyline length through the stops (home -> stops -> home when ``home`` given)."""
        pts = self.positions
        if home is not None:
            h = np.asarray(home, dtype=np.float64).reshape(1, 3)
            top = np.array([[h[0, 0], h[0, 1], pts[0, 2] if len(pts) else h[0, 2]]])
            pts = np.vstack([h, top, pts, top, h]) if len(pts) else h
        return float(np.linalg.norm(np.diff(pts, axis=0), axis=1).sum()) if len(pts) > 1 else 0.0


def footprint_epsilon(camera: CameraConfig, height_above_ground: float) -> float:
    """epsilon: short side of the nadir image footprint (m) at ``height_above_ground``."""
    if height_above_ground <= 0:
        raise ValueError(f"height above ground must be > 0, got {height_above_ground}")
    return 2.0 * height_above_ground * math.tan(min(camera.hfov, camera.vfov) / 2.0)


def grid_centres(lo: np.ndarray, hi: np.ndarray, cell: float) -> np.ndarray:
    """``(R, C, 2)`` centres of square cells of side ``cell`` covering the box [lo, hi]
    (the grid is centred on the box), rows along y."""
    lo = np.asarray(lo, dtype=np.float64).reshape(2)
    hi = np.asarray(hi, dtype=np.float64).reshape(2)
    if cell <= 0 or not np.isfinite(cell):
        raise ValueError(f"cell size must be > 0, got {cell}")
    size = np.maximum(hi - lo, 1e-9)
    n = np.maximum(1, np.ceil(size / cell - 1e-9)).astype(int)
    start = (lo + hi) / 2.0 - n * cell / 2.0 + cell / 2.0
    xs = start[0] + cell * np.arange(n[0])
    ys = start[1] + cell * np.arange(n[1])
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy], axis=-1)


def boustrophedon(centres: np.ndarray) -> np.ndarray:
    """``(R*C, 2)`` lawn-mower order of ``(R, C, 2)`` grid centres (alternate row direction)."""
    rows = [centres[r] if r % 2 == 0 else centres[r][::-1] for r in range(centres.shape[0])]
    return np.concatenate(rows, axis=0)


def region_division(bounds_xy: np.ndarray, camera: CameraConfig, rig: RigConfig, safe_height: float,
                    ground_z: float, k: int) -> FlightPlan:
    """RD-epsilon/k over ``bounds_xy (2, 2)`` (min, max): four oblique images per cell."""
    if k < 1:
        raise ValueError(f"RD divisor k must be >= 1, got {k}")
    eps = footprint_epsilon(camera, safe_height - ground_z)
    cell = eps / k
    b = np.asarray(bounds_xy, dtype=np.float64).reshape(2, 2)
    xy = boustrophedon(grid_centres(b[0], b[1], cell))
    pos = np.column_stack([xy, np.full(len(xy), float(safe_height))])
    rot = orientation_rotations(rig.tilt_deg)[1:]  # +x, -x, +y, -y
    ori = np.arange(1, 5)
    return FlightPlan(f"rd{k}", pos, [rot.copy() for _ in pos], [ori.copy() for _ in pos], cell)


def coverage_flight(bounds_xy: np.ndarray, camera: CameraConfig, rig: RigConfig, height: float, ground_z: float,
                    front_overlap: float = 0.8, side_overlap: float = 0.7, double_grid: bool = True,
                    name: str = "full") -> FlightPlan:
    """Reconstruction-grade coverage of ``bounds_xy (2, 2)``: lawn-mower rows spaced by the
    footprint width x (1 - side_overlap), captures every footprint height x (1 -
    front_overlap); with ``double_grid`` a second, perpendicular pass. Each capture takes
    the five orientations (nadir + four obliques)."""
    if not (0 <= front_overlap < 1 and 0 <= side_overlap < 1):
        raise ValueError("overlaps must lie in [0, 1)")
    hag = height - ground_z
    if hag <= 0:
        raise ValueError(f"flight height {height} m must be above the ground ({ground_z} m)")
    w = 2.0 * hag * math.tan(camera.hfov / 2.0)
    h = 2.0 * hag * math.tan(camera.vfov / 2.0)
    b = np.asarray(bounds_xy, dtype=np.float64).reshape(2, 2)
    row_step = w * (1.0 - side_overlap)
    shot_step = h * (1.0 - front_overlap)
    passes = []
    for axis in ([0, 1] if double_grid else [0]):
        lo, hi = b[0].copy(), b[1].copy()
        along, across = axis, 1 - axis
        n_rows = max(1, int(math.ceil((hi[across] - lo[across]) / row_step)) + 1)
        n_shots = max(1, int(math.ceil((hi[along] - lo[along]) / shot_step)) + 1)
        a = np.linspace(lo[along], hi[along], n_shots)
        c = np.linspace(lo[across], hi[across], n_rows) if n_rows > 1 else np.array([(lo[across] + hi[across]) / 2])
        for r, cv in enumerate(c):
            line = a if r % 2 == 0 else a[::-1]
            pts = np.zeros((len(line), 2))
            pts[:, along] = line
            pts[:, across] = cv
            passes.append(pts)
    xy = np.concatenate(passes)
    pos = np.column_stack([xy, np.full(len(xy), float(height))])
    rot = orientation_rotations(rig.tilt_deg)
    return FlightPlan(name, pos, [rot.copy() for _ in pos], [np.arange(5) for _ in pos], shot_step)


def hull_footprint_box(vertices: np.ndarray, tilt_deg: float, margin: float = 10.0) -> np.ndarray:
    """``(2, 2)`` xy box of a hull padded so the obliques see its walls: by its height x
    tan(tilt) + ``margin``."""
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    pad = (v[:, 2].max() - v[:, 2].min()) * math.tan(math.radians(tilt_deg)) + margin
    return np.stack([v[:, :2].min(axis=0) - pad, v[:, :2].max(axis=0) + pad])


@dataclass
class ReconstructionComparison:
    """Table 3: ``hulls_length_m`` / ``hulls_views`` of reconstruction flights over the
    detected hulls (linked from home by a TSP tour), ``scene_length_m`` / ``scene_views`` of
    the whole-scene flight."""

    hulls_length_m: float
    hulls_views: int
    scene_length_m: float
    scene_views: int
    per_hull: list[dict]


def reconstruction_lengths(hulls: list[np.ndarray], scene_bounds_xy: np.ndarray, camera: CameraConfig, rig: RigConfig,
                           ground_z: float, home: np.ndarray, scene_top_z: float, height_agl: float = 60.0,
                           clearance_m: float = 20.0, **kw) -> ReconstructionComparison:
    """Reconstruction flight over each hull (``coverage_flight`` of its padded footprint)
    versus one over the whole scene. A reconstruction flies low for resolution: at
    ``height_agl`` above the ground, raised where needed to clear the highest point of the
    area it covers by ``clearance_m`` (the hull's top, or the scene's ``scene_top_z``)."""
    from planning.tour import closed_tour

    home = np.asarray(home, dtype=np.float64).reshape(3)
    h_scene = max(ground_z + height_agl, scene_top_z + clearance_m)
    scene = coverage_flight(scene_bounds_xy, camera, rig, h_scene, ground_z, **kw)
    per = []
    plans = []
    for i, v in enumerate(hulls):
        v = np.asarray(v, dtype=np.float64)
        h = max(ground_z + height_agl, float(v[:, 2].max()) + clearance_m)
        plan = coverage_flight(hull_footprint_box(v, rig.tilt_deg), camera, rig, h, ground_z, name=f"hull{i}", **kw)
        plans.append(plan)
        per.append({"hull": i, "views": plan.n_views, "length_m": round(plan.length(), 1), "height_m": round(h, 1)})
    inner = sum(p.length() for p in plans)
    link = 0.0
    if plans:
        starts = np.array([p.positions[0] for p in plans])
        link = closed_tour(starts, home, 1.0).length
    return ReconstructionComparison(inner + link, sum(p.n_views for p in plans), scene.length(home), scene.n_views, per)
