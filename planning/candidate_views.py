"""Candidate views V = {v_j} (paper Sec. 3.1; supplementary B 'Candidate View Generation Details').

Positions are Poisson-disk samples on the safe-height plane z = h over the target's xy
footprint expanded by the padding margin l_pad; at every position five views are made
(nadir, then tilted by ``tilt`` toward +x, -x, +y, -y: ``planning.view.orientation_rotations``).
The five views of one position share a *station* id (one stop of a five-camera rig).

Padding margin (supplementary: ``l_pad = h tan(beta - alpha) + d``). We read alpha as the half
field of view and beta as the angle of the outer ray of a tilted view from the vertical,
beta = tilt + alpha, so ``beta - alpha = tilt`` and

    l_pad = h_rel * tan(tilt) + d,

with h_rel the height of the view plane above the lowest target point and d the Poisson
radius. A tilted view at l_pad outside the target edge and looking back toward it has its
optical axis meet the ground h_rel * tan(tilt) inward, i.e. d inside the edge: every edge
sample lies near the image centre of some outside view. (The field of view cancels.)
``pad_limit`` clips l_pad (the mission layer passes the geofence margin).

Poisson-disk sampler (``poisson_disk``): grid-accelerated dart throwing, vectorised in the
manner of Wei (2008) 'Parallel Poisson disk sampling' -- a background grid of cells of side
r / sqrt(2) holds at most one point; cells are processed in 9 phase groups (cell index mod 3
in x and y), so that cells of one group are at least 2 cells (sqrt(2) r > r) apart and can all
receive a dart at once; each dart is tested against the 5 x 5 neighbouring cells. ``tries``
rounds (Bridson's k) of the 9 phases, in a seeded random phase order, give a maximal set.
"""

from __future__ import annotations

import math

import numpy as np

from planning.view import SOURCE_PRIOR, ViewSet, orientation_rotations


def padding_margin(height_above_target: float, tilt_deg: float, radius: float) -> float:
    """``l_pad = h tan(tilt) + d`` (see the module docstring)."""
    if height_above_target <= 0:
        raise ValueError(f"the view plane must lie above the target (height above it {height_above_target:.1f} m)")
    return float(height_above_target * math.tan(math.radians(tilt_deg)) + radius)


def poisson_disk(lo: np.ndarray, hi: np.ndarray, radius: float, seed: int = 0, tries: int = 30) -> np.ndarray:
    """``(M, 2)`` points in the rectangle ``[lo, hi]`` with pairwise distance >= ``radius``."""
    lo = np.asarray(lo, dtype=np.float64).reshape(2)
    hi = np.asarray(hi, dtype=np.float64).reshape(2)
    if not np.isfinite(radius) or radius <= 0:
        raise ValueError(f"Poisson-disk radius must be a positive number, got {radius!r}")
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()) or (hi < lo).any():
        raise ValueError(f"bad Poisson-disk region {lo} .. {hi}")
    rng = np.random.default_rng(seed)
    cell = radius / math.sqrt(2.0)
    nx = max(1, int(math.ceil((hi[0] - lo[0]) / cell)))
    ny = max(1, int(math.ceil((hi[1] - lo[1]) / cell)))
    if nx * ny > 50_000_000:
        raise ValueError(f"Poisson-disk region too large for radius {radius} m ({nx} x {ny} cells)")
    pad = 2
    grid = np.full((ny + 2 * pad, nx + 2 * pad, 2), np.nan)
    r2 = radius * radius
    offsets = [(di, dj) for di in range(-2, 3) for dj in range(-2, 3) if (di, dj) != (0, 0)]
    iy_all, ix_all = np.mgrid[0:ny, 0:nx]
    phases = [(iy_all % 3 == a) & (ix_all % 3 == b) for a in range(3) for b in range(3)]
    phase_cells = [(iy_all[m], ix_all[m]) for m in phases]
    for _ in range(tries):
        for p in rng.permutation(9):
            iy, ix = phase_cells[p]
            empty = np.isnan(grid[iy + pad, ix + pad, 0])
            iy, ix = iy[empty], ix[empty]
            if len(iy) == 0:
                continue
            cand = lo + (np.stack([ix, iy], axis=1) + rng.random((len(iy), 2))) * cell
            ok = (cand <= hi).all(axis=1)
            for di, dj in offsets:
                nb = grid[iy + pad + di, ix + pad + dj]
                d2 = ((nb - cand) ** 2).sum(axis=1)
                ok &= ~(d2 < r2)  # NaN neighbours compare False
            grid[iy[ok] + pad, ix[ok] + pad] = cand[ok]
        # cells whose whole 5x5 neighbourhood is blocked stay empty; extra rounds cost little
    pts = grid[pad:-pad, pad:-pad].reshape(-1, 2)
    return pts[~np.isnan(pts[:, 0])]


def view_region(target_xy: np.ndarray, pad: float):
    """The xy region for candidate positions: the convex hull of ``target_xy (N, 2)`` buffered
    by ``pad`` (a shapely geometry)."""
    import shapely

    pts = np.asarray(target_xy, dtype=np.float64).reshape(-1, 2)
    if len(pts) == 0:
        raise ValueError("no target points to generate candidate views for")
    return shapely.convex_hull(shapely.multipoints(pts)).buffer(pad, quad_segs=8)


def candidate_positions(target_points: np.ndarray, safe_height: float, radius: float, tilt_deg: float,
                        seed: int = 0, pad_limit: float | None = None) -> tuple[np.ndarray, float]:
    """Poisson-disk positions ``(M, 3)`` on z = ``safe_height`` over the target ``(N, 3)``
    padded by l_pad; returns the positions and the l_pad used."""
    import shapely

    pts = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    if len(pts) == 0:
        raise ValueError("no target points to generate candidate views for")
    pad = padding_margin(safe_height - float(pts[:, 2].min()), tilt_deg, radius)
    if pad_limit is not None:
        pad = min(pad, float(pad_limit))
    region = view_region(pts[:, :2], pad)
    x0, y0, x1, y1 = region.bounds
    xy = poisson_disk(np.array([x0, y0]), np.array([x1, y1]), radius, seed=seed)
    xy = xy[shapely.contains_xy(region, xy[:, 0], xy[:, 1])]
    if len(xy) == 0:  # a target smaller than one disk: one position over its centre
        c = region.centroid
        xy = np.array([[c.x, c.y]])
    return np.column_stack([xy, np.full(len(xy), float(safe_height))]), pad


def views_at(positions: np.ndarray, tilt_deg: float, station_offset: int = 0, source: int = SOURCE_PRIOR) -> ViewSet:
    """Five views per position ``(M, 3)``: ``ViewSet`` of 5M views, station-major
    (view ``5 m + k`` is orientation k at station ``station_offset + m``)."""
    pos = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    m = len(pos)
    rot = orientation_rotations(tilt_deg)
    return ViewSet(
        positions=np.repeat(pos, 5, axis=0),
        rotations=np.tile(rot, (m, 1, 1)),
        orientation=np.tile(np.arange(5), m),
        station=np.repeat(np.arange(m) + station_offset, 5),
        source=np.full(5 * m, source),
    )


def candidate_views(target_points: np.ndarray, safe_height: float, radius: float, tilt_deg: float, seed: int = 0,
                    station_offset: int = 0, source: int = SOURCE_PRIOR, pad_limit: float | None = None) -> ViewSet:
    """Candidate views over a target given by points ``(N, 3)`` (T1 samples for the prior
    path, a change hull's vertices or samples for real-time planning)."""
    pos, _ = candidate_positions(target_points, safe_height, radius, tilt_deg, seed=seed, pad_limit=pad_limit)
    return views_at(pos, tilt_deg, station_offset=station_offset, source=source)
