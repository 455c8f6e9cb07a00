"""Visibility delta(s_i, v_j) (paper Sec. 3.2, Eq. 2) as a sparse sample-by-view matrix.

delta(s, v) = 1 iff all of:
  1. in the frustum: s projects in front of the camera and inside the image shrunk by
     ``margin_px`` (undistorted pinhole, ``planning.view`` conventions);
  2. within range: |s - C| <= ``max_range``;
  3. incidence: the angle between the sample normal and the ray s -> C is at most
     ``max_incidence_deg`` (back faces are never seen);
  4. not occluded: the segment from s (offset 1 cm along its normal and 5 cm toward the
     camera) to C hits nothing in the ray-casting scene (open3d
     ``RaycastingScene.test_occlusions``).

Only samples inside a view's footprint are examined. Views are grouped by position (the five
views of a station share one); the footprint of a group is the xy bounding box of its views'
frusta cut by the slab [min z, max z] of the samples (the eight points where the four corner
rays cross the two planes, or the range disc where a ray does not reach the slab within
``max_range``). Samples are bucketed in an xy grid sorted by cell, so each footprint row is a
contiguous index range; the candidate (sample, position) pairs are expanded vectorised, tested
for range and incidence once per position, then for the frustum of each view at it (the
views that see the pair are kept as a bit mask per pair); one occlusion ray per surviving
(sample, position) pair serves all views there. Candidates are chunked (``chunk_pairs``
candidate pairs at a time); the rays of the surviving pairs are built as each chunk passes
(float32, the arithmetic of ``_occluded``, so every ray is the one the previous
implementation cast) and cast about 2 M at a time, sorted by sample: rays from one origin
share the BVH nodes around it, which makes open3d ~1.5x faster than in position order. The answer of each ray is the same in any order (a test in
``tests/test_planning_visibility.py`` checks the batching against one ray per pair).

``method`` (every public entry point; ``METHODS``):
  'exact'  the above: box footprints, per-view frustum tests (the reference).
  'culled' the same matrix, less work: each footprint row is cut to the x interval of the
           union of the views' frustum polygons in that strip (``_row_intervals``; where all
           positions share a height and rotations it is tabulated once for one position on
           5 cm offsets and translated, ``_template_row_intervals``; problems under
           ``SMALL_BOX_PAIRS`` box pairs keep the boxes), the pairs are tested and their rays
           built by the compiled loops of ``planning.visibility_kernels`` (numba, the numpy
           path's float32 arithmetic: the same answers bit for bit; without numba, numpy in
           300 k-pair chunks), and where every position holds the same
           rotations in each slot (prior-path stations) the frustum test is a look-up of the
           pair's downward direction (u, v) = (dx, dy) / -dz in a table of view bit masks
           (``_direction_lut``); pairs in table cells that a frustum edge may cross get the
           exact test.
  'fast'   'culled' plus probe-station occlusion (``ProbeParams``): rays are cast for the
           stations on a 40 m grid; another station takes the unanimous vote of its 4 nearest
           probes when at least 3 of them tested the sample, else casts; samples left unseen
           by the votes are re-checked with rays, so every sample observable under 'exact' is
           observable under 'fast'. About 99.8 % of the entries equal 'exact'.

Pure: arrays in, ``scipy.sparse.csr_matrix`` out (``PROBE_STATS`` keeps diagnostics of the
last 'fast' call for the benchmark).
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from planning.config import CameraConfig, PlanningConfig
from planning.view import ViewSet


@dataclass(frozen=True)
class VisibilityParams:
    """Limits of delta(s, v): range (m), incidence (deg), image margin (px)."""

    max_range: float = 300.0
    max_incidence_deg: float = 75.0
    margin_px: float = 0.0

    @classmethod
    def from_config(cls, planning: PlanningConfig) -> "VisibilityParams":
        return cls(planning.max_range_m, planning.max_incidence_deg, planning.image_margin_px)


def _check_inputs(points: np.ndarray, normals: np.ndarray, views: ViewSet) -> tuple[np.ndarray, np.ndarray]:
    pts = np.asarray(points, dtype=np.float64)
    nrm = np.asarray(normals, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"sample points must be (N, 3), got {pts.shape}")
    if nrm.shape != pts.shape:
        raise ValueError(f"sample normals {nrm.shape} must match points {pts.shape}")
    if not (np.isfinite(pts).all() and np.isfinite(nrm).all()):
        raise ValueError("sample points and normals must be finite")
    if not isinstance(views, ViewSet):
        raise TypeError(f"views must be a ViewSet, got {type(views).__name__}")
    if not np.isfinite(views.positions).all() or not np.isfinite(views.rotations).all():
        raise ValueError("view positions and rotations must be finite")
    return pts, nrm


def _position_groups(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Group views sharing a position (1 mm): ``(G, 3)`` group positions and ``(G, K)`` view
    indices (-1 padded)."""
    key = np.round(positions * 1000.0).astype(np.int64)
    _, first, inv = np.unique(key, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    order = np.argsort(inv, kind="stable")
    counts = np.bincount(inv)
    k = int(counts.max())
    slot = np.arange(len(inv)) - np.repeat(np.cumsum(counts) - counts, counts)
    table = np.full((len(counts), k), -1, np.int64)
    table[inv[order], slot] = order
    return positions[first], table


def _corner_rays(views: ViewSet, camera: CameraConfig, params: VisibilityParams) -> np.ndarray:
    """``(V, 4, 3)`` unit world directions of the rays through the four image corners (inset
    by ``margin_px``) of each view."""
    cx, cy = camera.principal
    m = params.margin_px
    us = np.array([-0.5 + m, camera.width - 0.5 - m])
    vs = np.array([-0.5 + m, camera.height - 0.5 - m])
    uu, vv = np.meshgrid(us, vs)
    d_cam = np.stack([(uu.ravel() - cx) / camera.focal_x, (vv.ravel() - cy) / camera.focal_y, np.ones(4)], axis=1)
    d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
    return np.einsum("vij,kj->vki", views.rotations, d_cam)


def _footprint_boxes(views: ViewSet, camera: CameraConfig, zlo: float, zhi: float, params: VisibilityParams) -> np.ndarray:
    """``(V, 4)`` xy boxes (xmin, ymin, xmax, ymax) holding every point of each frustum with
    z in [zlo, zhi] within range."""
    dirs = _corner_rays(views, camera, params)  # (V, 4, 3)
    c = views.positions
    r = params.max_range
    dz = dirs[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (zhi - c[:, None, 2]) / dz
        t_lo = (zlo - c[:, None, 2]) / dz
    reach = (dz < -1e-9) & (t_lo <= r)
    exact = reach.all(axis=1) & (c[:, 2] > zhi)
    p_hi = c[:, None, :2] + np.clip(t_hi, 0, r)[:, :, None] * dirs[:, :, :2]
    p_lo = c[:, None, :2] + np.clip(t_lo, 0, r)[:, :, None] * dirs[:, :, :2]
    pts = np.concatenate([p_hi, p_lo], axis=1)
    box = np.concatenate([pts.min(axis=1), pts.max(axis=1)], axis=1)
    # conservative where a corner ray does not reach the slab within range: the range disc
    disc = np.concatenate([c[:, :2] - r, c[:, :2] + r], axis=1)
    box[~exact] = disc[~exact]
    return box


def _footprint_edges(views: ViewSet, camera: CameraConfig, zlo: float, zhi: float,
                     params: VisibilityParams) -> tuple[np.ndarray, np.ndarray]:
    """The frustum of each view cut by the slab z in [zlo, zhi], as the xy projection of its 12
    edges: ``(V, 12, 2, 2)`` (edge, endpoint, xy), and ``(V,) bool`` where that polytope is exact
    (all four corner rays go down and reach zlo within range, camera above zhi); elsewhere the
    caller uses the conservative range box of ``_footprint_boxes``."""
    dirs = _corner_rays(views, camera, params)  # (V, 4, 3)
    c = views.positions
    dz = dirs[:, :, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_hi = (zhi - c[:, None, 2]) / dz
        t_lo = (zlo - c[:, None, 2]) / dz
    exact = ((dz < -1e-9) & (t_lo <= params.max_range)).all(axis=1) & (c[:, 2] > zhi)
    r = params.max_range
    p_hi = c[:, None, :2] + np.clip(np.nan_to_num(t_hi), 0, r)[:, :, None] * dirs[:, :, :2]
    p_lo = c[:, None, :2] + np.clip(np.nan_to_num(t_lo), 0, r)[:, :, None] * dirs[:, :, :2]
    ring = [(0, 1), (1, 3), (3, 2), (2, 0)]  # corner order of the meshgrid: (u0 v0) (u1 v0) (u0 v1) (u1 v1)
    a = [p_hi[:, i] for i, _ in ring] + [p_lo[:, i] for i, _ in ring] + [p_hi[:, k] for k in range(4)]
    b = [p_hi[:, j] for _, j in ring] + [p_lo[:, j] for _, j in ring] + [p_lo[:, k] for k in range(4)]
    return np.stack([np.stack(a, axis=1), np.stack(b, axis=1)], axis=2), exact


def _row_intervals(vbox: np.ndarray, edges: tuple[np.ndarray, np.ndarray], gviews: np.ndarray, seg_g: np.ndarray,
                   y0: np.ndarray, y1: np.ndarray, margin: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """x interval ``(S,), (S,)`` of the union of the footprints of the views of group
    ``seg_g[s]`` within the strip ``y0[s] <= y <= y1[s]`` (empty: x0 > x1). A convex polygon's
    extent in a strip is reached on its boundary, so the extent of the clipped projected edges
    of the frustum polytope is exact; views without an exact polytope use their box."""
    seg, exact = edges
    x0 = np.full(len(seg_g), np.inf)
    x1 = np.full(len(seg_g), -np.inf)
    for k in range(gviews.shape[1]):
        v = gviews[seg_g, k]
        has = np.flatnonzero(v >= 0)
        if len(has) == 0:
            continue
        v = v[has]
        ya, yb = y0[has, None], y1[has, None]
        e = seg[v]  # (S', 12, 2, 2)
        ax, ay, bx, by = e[:, :, 0, 0], e[:, :, 0, 1], e[:, :, 1, 0], e[:, :, 1, 1]
        dy = by - ay
        flat = np.abs(dy) < 1e-12
        with np.errstate(divide="ignore", invalid="ignore"):
            ta, tb = (ya - ay) / dy, (yb - ay) / dy
        tmin = np.where(flat, 0.0, np.maximum(0.0, np.minimum(ta, tb)))
        tmax = np.where(flat, 1.0, np.minimum(1.0, np.maximum(ta, tb)))
        ok = np.where(flat, (ay >= ya) & (ay <= yb), tmin <= tmax)
        xa, xb = ax + tmin * (bx - ax), ax + tmax * (bx - ax)
        ex0 = np.where(ok, np.minimum(xa, xb), np.inf).min(axis=1)
        ex1 = np.where(ok, np.maximum(xa, xb), -np.inf).max(axis=1)
        box = vbox[v]
        inb = (box[:, 1] <= y1[has]) & (box[:, 3] >= y0[has])
        bx0 = np.where(inb, box[:, 0], np.inf)
        bx1 = np.where(inb, box[:, 2], -np.inf)
        ex = exact[v]
        x0[has] = np.minimum(x0[has], np.where(ex, ex0 - margin, bx0))
        x1[has] = np.maximum(x1[has], np.where(ex, ex1 + margin, bx1))
    return x0, x1


def _direction_lut(rots: np.ndarray, bounds: tuple[float, float, float, float], half: float = 3.2,
                   step: float = 0.01) -> tuple[np.ndarray, float, float, int]:
    """Frustum membership of the K views of a station as a table over downward directions.

    A direction (u, v, -1) (u = dx / -dz, v = dy / -dz of sample - camera) is in the frustum of
    view k iff its camera coordinates (x, y, z) = R_k^T (u, v, -1) satisfy z > 0 and
    a_u z <= x <= b_u z, a_v z <= y <= b_v z: a convex polygon in the (u, v) plane. The table
    holds, per cell of ``step`` over [-half, half]^2, the bit mask of the views whose polygon
    holds the cell, or 255 where that is not certain: the four corners of the cell disagree, or
    the cell lies within two cells of a polygon vertex (a convex polygon that holds no corner
    of a cell meets it only near one of its vertices). Returns ``(code (L*L,) uint8, lo, 1 /
    step, L)``."""
    au, bu, av, bv = bounds
    nl = int(round(2 * half / step))
    g = -half + step * np.arange(nl + 1)
    uu, vv = np.meshgrid(g, g)  # corners, row = v
    d = np.stack([uu, vv, -np.ones_like(uu)], axis=-1)
    mask = np.zeros(uu.shape, np.uint8)
    near = np.zeros((nl, nl), bool)
    for k, r in enumerate(np.asarray(rots, dtype=np.float64)):
        c = d @ r  # camera coordinates R^T d, as row vectors
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        ins = (z > 0) & (x >= au * z) & (x <= bu * z) & (y >= av * z) & (y <= bv * z)
        mask |= (ins.astype(np.uint8) << np.uint8(k))
        # polygon vertices: camera corner rays with a downward world direction
        for cu in (au, bu):
            for cv in (av, bv):
                w = r @ np.array([cu, cv, 1.0])
                if w[2] < -1e-9:
                    iu, iv = int(np.floor((w[0] / -w[2] + half) / step)), int(np.floor((w[1] / -w[2] + half) / step))
                    near[max(iv - 2, 0):iv + 3, max(iu - 2, 0):iu + 3] = True
    a, b, c_, d_ = mask[:-1, :-1], mask[:-1, 1:], mask[1:, :-1], mask[1:, 1:]
    code = np.where((a == b) & (a == c_) & (a == d_) & ~near, a, np.uint8(255)).astype(np.uint8)
    return code.reshape(-1), float(-half), float(1.0 / step), nl


@functools.lru_cache(maxsize=16)
def _padded_direction_lut(rots: bytes, bounds: tuple[float, float, float, float]):
    """``_direction_lut`` of the ``(K, 3, 3)`` float64 rotations ``rots`` (bytes: a cache key; the
    online planner asks for the same five rotations at every step) with a border of 255 (not
    certain) around the table, so that clipped indices need no range test: ``(table, lo, 1 /
    step, L)``."""
    code, lo_uv, inv_h, nl = _direction_lut(np.frombuffer(rots, np.float64).reshape(-1, 3, 3), bounds)
    padded = np.full((nl + 2, nl + 2), 255, np.uint8)
    padded[1:-1, 1:-1] = code.reshape(nl, nl)
    padded.setflags(write=False)
    return padded.reshape(-1), np.float32(lo_uv), np.float32(inv_h), nl


def _mask_dtype(k: int):
    """Unsigned integer type holding one bit per view slot (at most 64)."""
    if k > 64:
        raise ValueError(f"at most 64 views may share one position, got {k}")
    return np.uint8 if k <= 8 else np.uint16 if k <= 16 else np.uint32 if k <= 32 else np.uint64


def _template_row_intervals(vbox: np.ndarray, edges: tuple[np.ndarray, np.ndarray], gviews: np.ndarray,
                            gpos: np.ndarray, seg_g: np.ndarray, y0: np.ndarray, cell: float,
                            step: float = 0.05) -> tuple[np.ndarray, np.ndarray] | None:
    """``_row_intervals`` for strips ``[y0, y0 + cell]`` when every position's footprint union is
    a translate of the first one's (same height, same rotations per slot, exact polytopes): the
    intervals of the first position over the strips ``[a_i, a_i + cell + step]``, ``a_i`` on a
    ``step`` grid, are tabulated once and looked up with the strip's offset from the position
    (each tabulated strip holds the strip it stands for, so the interval is the same or wider).
    ``None`` where the translation argument does not hold."""
    seg, exact = edges
    if not exact.all() or not np.allclose(gpos[:, 2], gpos[0, 2], rtol=0.0, atol=1e-9):
        return None
    slot_ok = gviews >= 0
    if not slot_ok.all():
        return None
    # the first position's polytope edges and boxes, relative to the position
    rel = seg[gviews] - gpos[:, None, None, None, :2]  # (G, K, 12, 2, 2)
    if not np.allclose(rel, rel[:1], rtol=0.0, atol=1e-6):
        return None
    rbox = vbox[gviews] - np.tile(gpos[:, :2], 2)[:, None, :]
    ylo, yhi = float(rbox[0, :, 1].min()), float(rbox[0, :, 3].max())
    a = np.arange(ylo - cell - 2 * step, yhi + 2 * step, step)
    g0 = gviews[:1]
    x0, x1 = _row_intervals(vbox - np.tile(gpos[0, :2], 2), (seg - gpos[0, :2], exact), g0,
                            np.zeros(len(a), np.int64), a, a + cell + step, margin=0.01 + 1e-6)
    i = np.floor((y0 - gpos[seg_g, 1] - a[0]) / step).astype(np.int64)
    inside = (i >= 0) & (i < len(a))
    ic = np.clip(i, 0, len(a) - 1)
    gx = gpos[seg_g, 0]
    return np.where(inside, x0[ic] + gx, np.inf), np.where(inside, x1[ic] + gx, -np.inf)


def _frustum_bits(rx, ry, rz, rot: np.ndarray, bounds) -> np.ndarray:
    """``(P,) bool``: the directions (rx, ry, rz) (sample - camera, world) in the frustum of a
    view of rotation ``rot`` (camera -> world): camera coordinates ``R^T r`` with z > 0 and
    a_u z <= x <= b_u z, a_v z <= y <= b_v z (no division)."""
    au, bu, av, bv = bounds
    R = rot
    cz = rx * R[0, 2] + ry * R[1, 2] + rz * R[2, 2]
    cx = rx * R[0, 0] + ry * R[1, 0] + rz * R[2, 0]
    cy = rx * R[0, 1] + ry * R[1, 1] + rz * R[2, 1]
    return (cz > 1e-6) & (cx >= au * cz) & (cx <= bu * cz) & (cy >= av * cz) & (cy <= bv * cz)


def _visible_blocks(points: np.ndarray, normals: np.ndarray, views: ViewSet, camera: CameraConfig,
                    params: VisibilityParams, scene, chunk_pairs: int, cull_rows: bool = False,
                    defer_occlusion: bool = False, ray_pairs: int = 2_000_000):
    """Generator over chunks: yields ``(gviews, samples (P,), groups (P,), mask (P,))`` -- each
    visible (sample, position) pair and the bit mask (``_mask_dtype``) of the position's K view
    slots that see it; ``gviews (G, K)`` maps slots to view indices (-1 padded). Pairs come in
    position order. Occlusion rays are cast ``ray_pairs`` at a time, sorted by sample (rays
    from one origin share the BVH nodes near the surface)."""
    pts, nrm = _check_inputs(points, normals, views)
    n, nv = len(pts), len(views)
    if n == 0 or nv == 0:
        return
    zlo, zhi = float(pts[:, 2].min()), float(pts[:, 2].max())
    gpos, gviews = _position_groups(views.positions)
    ng, k_slots = gviews.shape
    mdt = _mask_dtype(k_slots)
    vbox = _footprint_boxes(views, camera, zlo, zhi, params)
    valid = gviews >= 0
    safe = np.where(valid, gviews, 0)
    gbox = np.where(valid[:, :, None], vbox[safe], np.nan)
    gbox = np.concatenate([np.nanmin(gbox[:, :, :2], axis=1), np.nanmax(gbox[:, :, 2:], axis=1)], axis=1)

    # xy grid of samples, sorted by cell id (row-major)
    lo = pts[:, :2].min(axis=0)
    ext = np.maximum(pts[:, :2].max(axis=0) - lo, 1e-6)
    cell = float(np.clip(math.sqrt(ext[0] * ext[1] / n) * 2.0, 1.0, 10.0))  # fine cells: tight footprint rows
    cell = max(cell, math.sqrt(ext[0] * ext[1] / 4e6))  # at most ~4 M cells
    ncol = int(ext[0] // cell) + 1
    nrow = int(ext[1] // cell) + 1
    cidx = ((pts[:, :2] - lo) // cell).astype(np.int64)
    cid = cidx[:, 1] * ncol + cidx[:, 0]
    order = np.argsort(cid, kind="stable")
    cell_start = np.searchsorted(cid[order], np.arange(nrow * ncol + 1))
    pts_s, nrm_s = pts[order], nrm[order]

    ix0 = np.clip(np.floor((gbox[:, 0] - lo[0]) / cell), 0, ncol - 1).astype(np.int64)
    ix1 = np.clip(np.floor((gbox[:, 2] - lo[0]) / cell), 0, ncol - 1).astype(np.int64)
    iy0 = np.clip(np.floor((gbox[:, 1] - lo[1]) / cell), 0, nrow - 1).astype(np.int64)
    iy1 = np.clip(np.floor((gbox[:, 3] - lo[1]) / cell), 0, nrow - 1).astype(np.int64)
    outside = (gbox[:, 2] < lo[0]) | (gbox[:, 0] > lo[0] + ext[0]) | (gbox[:, 3] < lo[1]) | (gbox[:, 1] > lo[1] + ext[1])
    nrows_g = np.where(outside, 0, iy1 - iy0 + 1)
    seg_g = np.repeat(np.arange(ng), nrows_g)
    seg_y = iy0[seg_g] + (np.arange(len(seg_g)) - np.repeat(np.cumsum(nrows_g) - nrows_g, nrows_g))
    box_b = cell_start[seg_y * ncol + ix0[seg_g]]
    box_e = cell_start[seg_y * ncol + ix1[seg_g] + 1]
    # the compiled kernel tests a small problem's box rows faster than the row intervals are cut
    small = cull_rows and compiled_kernels_available() and int((box_e - box_b).sum()) < SMALL_BOX_PAIRS
    if cull_rows and len(seg_g) and not small:
        edges = _footprint_edges(views, camera, zlo, zhi, params)
        strip_y0 = lo[1] + seg_y * cell
        iv = _template_row_intervals(vbox, edges, gviews, gpos, seg_g, strip_y0, cell)
        sx0, sx1 = iv if iv is not None else _row_intervals(vbox, edges, gviews, seg_g, strip_y0, strip_y0 + cell)
        rx0 = np.clip(np.floor((sx0 - lo[0]) / cell), 0, ncol - 1).astype(np.int64)
        rx1 = np.clip(np.floor((sx1 - lo[0]) / cell), 0, ncol - 1).astype(np.int64)
        empty = ~(sx1 >= sx0) | (sx1 < lo[0]) | (sx0 > lo[0] + ext[0])
        seg_b = cell_start[seg_y * ncol + rx0]
        seg_e = np.where(empty, seg_b, cell_start[seg_y * ncol + rx1 + 1])
    else:
        seg_b, seg_e = box_b, box_e
    seg_n = seg_e - seg_b
    per_group = np.bincount(seg_g, weights=seg_n, minlength=ng)

    rot_key = np.round(views.rotations.reshape(nv, 9) * 1e6).astype(np.int64)
    urot_key, rot_id = np.unique(rot_key, axis=0, return_inverse=True)
    rot_id = rot_id.reshape(-1)
    n_rot = len(urot_key)
    urot = np.zeros((n_rot, 3, 3))
    urot[rot_id] = views.rotations

    # frustum as linear tests on camera coordinates (no division): a_u z <= x <= b_u z, same for y
    pcx, pcy = camera.principal
    m = params.margin_px
    au, bu = (-0.5 + m - pcx) / camera.focal_x, (camera.width - 0.5 - m - pcx) / camera.focal_x
    av, bv = (-0.5 + m - pcy) / camera.focal_y, (camera.height - 0.5 - m - pcy) / camera.focal_y
    bounds = (au, bu, av, bv)
    cos_inc = math.cos(math.radians(params.max_incidence_deg))
    r2 = params.max_range ** 2
    slot_rot = np.where(gviews >= 0, rot_id[np.maximum(gviews, 0)], -1)  # (G, K)
    # float32 coordinates relative to the grid corner (mm precision over kilometres)
    o3 = np.array([lo[0], lo[1], zlo])
    px, py, pz = (np.ascontiguousarray(pts_s[:, i] - o3[i], dtype=np.float32) for i in range(3))
    nx, ny, nz = (np.ascontiguousarray(nrm_s[:, i], dtype=np.float32) for i in range(3))
    gx, gy, gz = (np.ascontiguousarray(gpos[:, i] - o3[i], dtype=np.float32) for i in range(3))
    lut = None
    if cull_rows and k_slots <= 7 and (slot_rot >= 0).all() and (slot_rot == slot_rot[:1]).all():
        lut = _padded_direction_lut(np.ascontiguousarray(urot[slot_rot[0]], np.float64).tobytes(), bounds)
    urot = urot.astype(np.float32)
    bits = (np.ones(1, mdt) << np.arange(k_slots).astype(mdt)).astype(mdt)

    # per sorted sample, float32: the sample and its 1 cm normal offset (condition 4, the same
    # arithmetic as ``_occluded``)
    pts32 = pts_s.astype(np.float32)
    off32 = 0.01 * nrm_s.astype(np.float32)
    # the rays of the pairs that passed conditions 1-3, cast about ray_pairs at a time
    win = {"rays": np.empty((0, 6), np.float32), "ps": np.empty(0, np.int64), "pg": np.empty(0, np.int64),
           "mk": np.empty(0, mdt)}
    fill = 0

    def flush(m: int):
        ps = win["ps"][:m]
        if compiled:  # the same order and answers, without numpy's temporaries
            kern = _kernels()
            o = kern["sort_by_sample"](ps)
            occ = _cast_occlusions(scene, kern["rays_of"](o, ps, win["pg"], px, py, pz, gx, gy, gz, pts32, off32))
            return (gviews,) + kern["unoccluded"](occ, o, ps, win["pg"], win["mk"], order_i32)
        o = np.argsort(ps, kind="stable")  # runs of sorted samples, one per position: a cheap merge
        occ = np.empty(m, bool)
        occ[o] = _cast_occlusions(scene, win["rays"][o])
        keep = np.flatnonzero(~occ)
        return gviews, order[ps[keep]], win["pg"][keep], win["mk"][keep]

    compiled = cull_rows and compiled_kernels_available()
    order_i32 = order.astype(np.int32)
    # chunks of whole groups, about chunk_pairs candidate pairs each
    csum = np.cumsum(per_group)
    cuts = np.searchsorted(csum, np.arange(1, int(csum[-1] // chunk_pairs) + 1) * float(chunk_pairs)) + 1
    starts = np.unique(np.concatenate([[0], np.clip(cuts, 0, ng), [ng]]))
    seg_start_of_group = np.searchsorted(seg_g, np.arange(ng + 1))
    if compiled:
        kern = _kernels()
        lut_arr = lut[0] if lut is not None else np.zeros(0, np.uint8)
        lo_uv, inv_h, nl = (lut[1], lut[2], lut[3]) if lut is not None else (np.float32(0), np.float32(1), 0)
        consts = (np.float32(r2), np.float32(1e-12), np.float32(cos_inc), lut_arr, np.float32(lo_uv),
                  np.float32(inv_h), int(nl), slot_rot.astype(np.int64), np.ascontiguousarray(urot),
                  np.array(bounds, np.float32), int(k_slots))
        geo = (seg_start_of_group.astype(np.int64), seg_b.astype(np.int64), seg_e.astype(np.int64),
               px, py, pz, nx, ny, nz, gx, gy, gz)
        seg_n_group = np.rint(per_group).astype(np.int64)
    if compiled:
        yield from _compiled_blocks(starts, kern, geo, consts, seg_n_group, mdt, scene, defer_occlusion, ray_pairs,
                                    flush, win, gviews, gpos, order, pts_s, nrm_s)
        return
    for a, b in zip(starts[:-1], starts[1:]):
        s0, s1 = seg_start_of_group[a], seg_start_of_group[b]
        ln = seg_n[s0:s1]
        tot = int(ln.sum())
        if tot == 0:
            continue
        off = np.cumsum(ln) - ln
        ps = np.repeat(seg_b[s0:s1] - off, ln) + np.arange(tot)  # sorted sample index
        pg = np.repeat(seg_g[s0:s1], ln)
        # rel = sample - camera; conditions 2 (range) and 3 (incidence)
        rx, ry, rz = px[ps], py[ps], pz[ps]
        rx -= gx[pg]
        ry -= gy[pg]
        rz -= gz[pg]
        dist2 = rx * rx
        dist2 += ry * ry
        dist2 += rz * rz
        cosang = rx * nx[ps]
        cosang += ry * ny[ps]
        cosang += rz * nz[ps]
        np.negative(cosang, out=cosang)
        ok = dist2 <= r2
        ok &= dist2 > 1e-12
        lim = np.sqrt(dist2)
        lim *= cos_inc
        ok &= cosang >= lim
        if lut is not None:
            # condition 1 by the direction table: (u, v) = (dx, dy) / -dz, 255 where not certain
            table, lo_uv, inv_h, nl = lut
            down = rz < -1e-3
            inv = np.float32(-1.0) / np.where(down, rz, np.float32(-1.0))
            idx = []
            for rc in (rx, ry):
                t = rc * inv
                t -= lo_uv
                t *= inv_h
                np.floor(t, out=t)
                np.clip(t, -1, nl, out=t)
                idx.append(t.astype(np.int32))
            iu, iv = idx
            iv += 1
            iv *= nl + 2
            iv += iu
            iv += 1
            mask = np.where(down, table[iv], np.uint8(255)).astype(mdt, copy=False)
            mask *= ok
            todo = np.flatnonzero(mask == 255)  # exact test of the uncertain pairs only (uniform slots)
            if len(todo):
                t = np.zeros(len(todo), mdt)
                x_, y_, z_ = rx[todo], ry[todo], rz[todo]
                for k in range(k_slots):
                    t[_frustum_bits(x_, y_, z_, urot[slot_rot[0, k]], bounds)] |= bits[k]
                mask[todo] = t
            sel = np.flatnonzero(mask)
            if len(sel) == 0:
                continue
            ps, pg, rx, ry, rz, mask = ps[sel], pg[sel], rx[sel], ry[sel], rz[sel], mask[sel]
        else:
            sel = np.flatnonzero(ok)
            if len(sel) == 0:
                continue
            ps, pg, rx, ry, rz = ps[sel], pg[sel], rx[sel], ry[sel], rz[sel]
            mask = np.zeros(len(ps), mdt)
            for k in range(k_slots):
                rk = slot_rot[a:b, k]
                uniform = rk.min() == rk.max()
                rid = None if uniform else slot_rot[pg, k]
                for u in ([int(rk[0])] if uniform else np.unique(rid)):
                    if u < 0:
                        continue
                    s_ = slice(None) if uniform else np.flatnonzero(rid == u)
                    hit = _frustum_bits(rx[s_], ry[s_], rz[s_], urot[u], bounds)
                    if uniform:
                        mask[hit] |= bits[k]
                    else:
                        mask[s_[hit]] |= bits[k]
            anyin = np.flatnonzero(mask)
            if len(anyin) == 0:
                continue
            ps, pg, rx, ry, rz, mask = ps[anyin], pg[anyin], rx[anyin], ry[anyin], rz[anyin], mask[anyin]
        if defer_occlusion:  # the caller casts (sorted sample index, group, slots, sorted -> input index)
            yield gpos, ps, pg, mask, order, pts_s, nrm_s
            continue
        if scene is None:
            yield gviews, order[ps], pg, mask
            continue
        m = len(ps)
        if fill and fill + m > len(win["ps"]):
            yield flush(fill)
            fill = 0
        if m > len(win["ps"]):
            cap = max(m, int(ray_pairs) + int(chunk_pairs))
            win = {k: np.empty((cap,) + v.shape[1:], v.dtype) for k, v in win.items()}
        win["ps"][fill:fill + m] = ps
        win["pg"][fill:fill + m] = pg
        win["mk"][fill:fill + m] = mask
        rays = win["rays"][fill:fill + m]
        d = np.stack([rx, ry, rz], axis=1)
        np.negative(d, out=d)  # camera - sample
        step = d * (0.05 / np.sqrt(np.einsum("ij,ij->i", d, d)))[:, None]  # 5 cm toward the camera
        step += off32[ps]
        np.add(pts32[ps], step, out=rays[:, :3])
        np.subtract(d, step, out=rays[:, 3:])
        fill += m
        if fill >= ray_pairs:
            yield flush(fill)
            fill = 0
    if fill:
        yield flush(fill)


def _compiled_blocks(starts, kern, geo, consts, seg_n_group, mdt, scene, defer_occlusion, ray_pairs, flush, win,
                     gviews, gpos, order, pts_s, nrm_s):
    """The chunk loop of ``_visible_blocks`` on the compiled kernel: each chunk of positions
    ``starts[i]..starts[i+1]`` gives its pairs (conditions 1-3, position order); they are yielded
    as they come (no scene, or occlusion deferred) or gathered into windows of about
    ``ray_pairs`` whose rays ``flush`` casts (in sample order)."""
    parts: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    held = 0

    def cast_window():
        for k, i in (("ps", 0), ("pg", 1), ("mk", 2)):
            win[k] = np.concatenate([p[i] for p in parts])
        parts.clear()
        return flush(len(win["ps"]))

    for a, b in zip(starts[:-1], starts[1:]):
        cand = seg_n_group[a:b]  # each position's candidates: the room its pairs may need
        tot = int(cand.sum())
        if tot == 0:
            continue
        ps, pg, mk = np.empty(tot, np.int64), np.empty(tot, np.int64), np.empty(tot, mdt)
        start = np.cumsum(cand) - cand
        got = kern["fill"](int(a), int(b), start, *geo, *consts, ps, pg, mk)
        end = int(kern["pack"](start, got, 0, ps, pg, mk))
        if end == 0:
            continue
        ps, pg, mk = ps[:end], pg[:end], mk[:end]
        if defer_occlusion:
            yield gpos, ps, pg, mk, order, pts_s, nrm_s
        elif scene is None:
            yield gviews, order[ps], pg, mk
        else:
            parts.append((ps, pg, mk))
            held += end
            if held >= ray_pairs:
                yield cast_window()
                held = 0
    if parts:
        yield cast_window()


#: below this many box-footprint candidate pairs the compiled path skips the row intervals (their
#: numpy set-up costs more than testing the whole boxes); the matrix is the same either way
SMALL_BOX_PAIRS = 1_000_000

#: ray counts (pairs, probe_rays, undecided_rays, recheck_rays) and stage seconds (t_*) of the
#: last ``method="fast"`` call: a diagnostic for benchmarks/bench_prior.py only (not thread-safe, never read by the planner)
PROBE_STATS: dict[str, float] = {}
METHODS = ("exact", "culled", "fast")


@dataclass(frozen=True)
class ProbeParams:
    """Probe-station occlusion (``method="fast"``): stations on a ``spacing`` m grid (one per
    cell, the one nearest its centre) are probes and cast every ray; any other station takes,
    for each sample, the occlusion of its ``k`` nearest probes (within ``2 spacing``) when at
    least ``min_votes`` of them tested that sample and all agree, and casts its own ray
    otherwise (the visibility boundary). Samples that the votes leave seen by fewer than
    ``recheck_below`` stations get their voted-occluded pairs cast exactly (with the default 1,
    the samples observable under 'fast' are those observable under 'exact')."""

    spacing: float = 40.0
    k: int = 4
    min_votes: int = 3
    recheck_below: int = 1


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"visibility method must be one of {METHODS}, got {method!r}")


def _blocks(points, normals, views, camera, params, scene, chunk_pairs, method, probes):
    """``_visible_blocks`` for ``method``: 'exact' (box footprints, one ray per pair), 'culled'
    (row-interval footprints, one ray per pair: the same result), 'fast' (row intervals and
    probe-station occlusion)."""
    _check_method(method)
    if method == "exact" or scene is None:
        yield from _visible_blocks(points, normals, views, camera, params, scene, chunk_pairs, cull_rows=method != "exact")
        return
    if method == "culled":  # numpy's temporaries want cache-sized chunks, the compiled kernel does not
        chunk = chunk_pairs if compiled_kernels_available() else min(chunk_pairs, 300_000)
        yield from _visible_blocks(points, normals, views, camera, params, scene, chunk, cull_rows=True)
        return
    probes = probes or ProbeParams()
    if not (probes.spacing > 0 and probes.k >= 1 and probes.min_votes >= 1):
        raise ValueError(f"probe spacing, k and min_votes must be positive, got {probes}")
    yield from _probe_blocks(points, normals, views, camera, params, scene, chunk_pairs, probes)


def _probe_blocks(points, normals, views, camera, params, scene, chunk_pairs, probes: ProbeParams):
    """One block: frustum / range / incidence pairs of every chunk, then occlusion by probes."""
    from scipy.spatial import cKDTree

    import time

    clock = [time.perf_counter()]

    def lap() -> float:
        t, clock[0] = clock[0], time.perf_counter()
        return clock[0] - t

    ps_l, pg_l, in_l = [], [], []
    gpos = order = pts_s = nrm_s = None
    # small candidate chunks stay in cache; the rays are cast in chunks of chunk_pairs
    for gpos, ps, pg, mask, order, pts_s, nrm_s in _visible_blocks(points, normals, views, camera, params, scene,
                                                                     min(chunk_pairs, 300_000), cull_rows=True,
                                                                     defer_occlusion=True):
        ps_l.append(ps.astype(np.int32))
        pg_l.append(pg.astype(np.int32))
        in_l.append(mask)
    if not ps_l:
        return
    gviews = _position_groups(views.positions)[1]
    ps, pg, mask = np.concatenate(ps_l), np.concatenate(pg_l), np.concatenate(in_l)
    del ps_l, pg_l, in_l
    ng, n = len(gpos), len(order)
    t_cand = lap()
    # probes: per grid cell the station nearest the cell centre
    sp = float(probes.spacing)
    cell = np.floor(gpos[:, :2] / sp)
    dc = np.linalg.norm(gpos[:, :2] - (cell + 0.5) * sp, axis=1)
    ck = (cell[:, 0] - cell[:, 0].min()) * 1e6 + (cell[:, 1] - cell[:, 1].min())
    o = np.lexsort((dc, ck))
    first = np.ones(ng, bool)
    first[1:] = ck[o][1:] != ck[o][:-1]
    probe = np.zeros(ng, bool)
    probe[o[first]] = True
    pid = np.full(ng, -1, np.int64)
    pid[probe] = np.arange(int(probe.sum()))
    kk = min(int(probes.k), int(probe.sum()), 15)
    dist, nb = cKDTree(gpos[probe, :2]).query(gpos[:, :2], k=kk)
    nb = np.asarray(nb).reshape(ng, kk)
    nb[np.asarray(dist).reshape(ng, kk) > 2.0 * sp] = -1
    # dense table of probe results, one row per probe plus an empty row: 0 untested,
    # 1 visible, 16 occluded, so that the sum of k <= 15 votes counts both
    npr = int(probe.sum())
    if (npr + 1) * n > 3_000_000_000:  # the probe table would not fit: one ray per pair instead
        occ = _occluded_pairs(scene, pts_s, nrm_s, gpos, ps, pg, np.arange(len(ps)), chunk_pairs)
        keep = np.flatnonzero(~occ)
        yield gviews, order[ps[keep]], pg[keep].astype(np.int64), mask[keep]
        return
    table = np.zeros((npr + 1) * n, np.uint8)  # (probes + 1) x samples bytes
    at_probe = probe[pg]
    occ = np.zeros(len(ps), bool)
    i = np.flatnonzero(at_probe)
    occ[i] = _occluded_pairs(scene, pts_s, nrm_s, gpos, ps, pg, i, chunk_pairs)
    table[pid[pg[i]] * n + ps[i]] = np.where(occ[i], 16, 1).astype(np.uint8)
    t_probe = lap()
    j = np.flatnonzero(~at_probe)
    rowoff = np.where(nb >= 0, nb, npr).astype(np.int64) * n  # (G, k) row offsets
    psj = ps[j].astype(np.int64)
    pgj = pg[j]
    votes = np.zeros(len(j), np.uint8)
    for c in range(kk):
        votes += table[rowoff[pgj, c] + psj]
    nvis, nocc = votes & 15, votes >> 4
    decided = (nvis + nocc >= probes.min_votes) & ((nvis == 0) | (nocc == 0))
    occ[j[decided]] = nocc[decided] > 0
    cast = j[~decided]
    t_vote = lap()
    occ[cast] = _occluded_pairs(scene, pts_s, nrm_s, gpos, ps, pg, cast, chunk_pairs)
    t_undecided = lap()
    # samples the votes leave with few observing stations: check their voted-occluded pairs exactly,
    # so that no sample loses its coverage to a vote
    seen = np.bincount(ps[~occ], minlength=n)
    few = seen[ps[j]] < probes.recheck_below
    again = j[decided & few & occ[j]]
    if len(again):
        occ[again] = _occluded_pairs(scene, pts_s, nrm_s, gpos, ps, pg, again, chunk_pairs)
    PROBE_STATS.clear()
    PROBE_STATS.update(pairs=len(ps), probe_rays=len(i), undecided_rays=len(cast), recheck_rays=len(again),
                       t_candidates=t_cand, t_probe_rays=t_probe, t_votes=t_vote, t_undecided_rays=t_undecided,
                       t_recheck_rays=lap())
    keep = np.flatnonzero(~occ)
    yield gviews, order[ps[keep]], pg[keep].astype(np.int64), mask[keep]


def _occluded_pairs(scene, pts_s, nrm_s, gpos, ps, pg, idx, chunk: int) -> np.ndarray:
    """Occlusion of the pairs ``idx`` (sorted sample ``ps``, group ``pg``), in chunks."""
    out = np.zeros(len(idx), bool)
    for a in range(0, len(idx), chunk):
        sel = idx[a:a + chunk]
        s = pts_s[ps[sel]]
        out[a:a + chunk] = _occluded(scene, s, gpos[pg[sel]] - s, nrm_s[ps[sel]])
    return out


def visibility_pairs(points: np.ndarray, normals: np.ndarray, views: ViewSet, camera: CameraConfig,
                     params: VisibilityParams = VisibilityParams(), scene=None,
                     chunk_pairs: int = 2_000_000, method: str = "exact",
                     probes: ProbeParams | None = None) -> tuple[np.ndarray, np.ndarray]:
    """All visible (sample, view) pairs: two ``(P,) int64`` arrays (sample index, view index).

    ``scene``: an open3d ``RaycastingScene`` of the occluders (``Mesh.raycasting_scene()``);
    ``None`` skips the occlusion test (conditions 1-3 only)."""
    out_s: list[np.ndarray] = [np.zeros(0, np.int64)]
    out_v: list[np.ndarray] = [np.zeros(0, np.int64)]
    for gviews, ps, pg, mask in _blocks(points, normals, views, camera, params, scene, chunk_pairs, method, probes):
        k = gviews.shape[1]
        inside = np.unpackbits(mask.reshape(-1, 1).view(np.uint8), axis=1, bitorder="little")[:, :k]
        pi, ki = np.nonzero(inside)
        out_s.append(ps[pi])
        out_v.append(gviews[pg[pi], ki])
    return np.concatenate(out_s), np.concatenate(out_v)


def position_visibility(points: np.ndarray, normals: np.ndarray, views: ViewSet, camera: CameraConfig,
                        params: VisibilityParams = VisibilityParams(), scene=None,
                        chunk_pairs: int = 2_000_000, method: str = "exact",
                        probes: ProbeParams | None = None) -> tuple[sparse.csc_matrix, np.ndarray]:
    """Visibility per view *position* (the station of a five-camera rig).

    Returns ``mask (N, G)`` CSC whose entries are bit masks (``uint8``/``uint16``/...: bit k set
    when the k-th view at that position sees the sample; at most 64 views per position) and
    ``table (G, K)``, the view index of each slot (-1 padded; positions in ``np.unique`` order
    of the view positions). ``slot_counts`` turns it into observation counts, ``expand_slots``
    into the per-view matrix of any subset of views."""
    pts, _ = _check_inputs(points, normals, views)
    table = _position_groups(views.positions)[1] if len(views) else np.zeros((0, 1), np.int64)
    k = table.shape[1]
    dtype = _mask_dtype(k)
    idx = np.int32 if max(len(pts), len(table)) < 2 ** 31 - 1 else np.int64
    rows, cols, vals = [np.zeros(0, idx)], [np.zeros(0, idx)], [np.zeros(0, dtype)]
    for _, ps, pg, mask in _blocks(points, normals, views, camera, params, scene, chunk_pairs, method, probes):
        rows.append(ps.astype(idx, copy=False))
        cols.append(pg.astype(idx, copy=False))
        vals.append(mask.astype(dtype, copy=False))
    # blocks arrive in position order: the CSC structure is the pairs themselves
    cols_a = np.concatenate(cols)
    rows_a = np.concatenate(rows)
    vals_a = np.concatenate(vals)
    # each block's positions are sorted; blocks arrive in position order (checked at the seams)
    seams = np.cumsum([len(c) for c in cols])[:-1]
    seams = seams[(seams > 0) & (seams < len(cols_a))]
    if len(seams) and (cols_a[seams] < cols_a[seams - 1]).any():  # not expected; keep it correct anyway
        o = np.argsort(cols_a, kind="stable")
        cols_a, rows_a, vals_a = cols_a[o], rows_a[o], vals_a[o]
    indptr = np.searchsorted(cols_a, np.arange(len(table) + 1, dtype=cols_a.dtype)).astype(np.int64)  # cols_a is sorted
    return sparse.csc_matrix((vals_a, rows_a, indptr), shape=(len(pts), len(table))), table


def slot_counts(mask: sparse.spmatrix) -> sparse.csc_matrix:
    """Observation counts (popcount of each bit mask entry) with the structure of ``mask``."""
    m = sparse.csc_matrix(mask)
    data = np.ascontiguousarray(m.data)
    if data.dtype.kind != "u":
        data = data.astype(np.uint64)
    by = data.view(np.uint8).reshape(len(data), data.dtype.itemsize)
    counts = _POPCOUNT[by[:, 0]]
    for b in range(1, by.shape[1]):
        counts += _POPCOUNT[by[:, b]]
    return sparse.csc_matrix((counts, m.indices, m.indptr), shape=m.shape)


_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.int8)  #: set bits of each byte value


def view_matrix(mask: sparse.spmatrix, table: np.ndarray, n_views: int) -> sparse.csc_matrix:
    """``(N, n_views)`` bool CSC visibility of every view from a position mask matrix
    (``position_visibility``; ``table`` its slot table), without going through (sample, view)
    pair lists: the gimbal rig's removal matrix."""
    m = sparse.csc_matrix(mask)
    if m.shape[1] != len(table):
        raise ValueError(f"mask has {m.shape[1]} position columns, table {len(table)} rows")
    if not compiled_kernels_available():
        return sparse.csc_matrix(expand_slots(m, table, np.arange(int(n_views))))
    from planning.visibility_kernels import expand_slots_csc

    indptr, indices = expand_slots_csc(m.indptr.astype(np.int64), m.indices, m.data, np.asarray(table, np.int64),
                                       int(n_views))
    out = sparse.csc_matrix((np.ones(len(indices), bool), indices, indptr), shape=(m.shape[0], int(n_views)))
    out.sort_indices()  # rows in order, as the (sample, view) pair path gives them
    return out


def expand_slots(mask: sparse.spmatrix, table: np.ndarray, views: np.ndarray) -> sparse.csr_matrix:
    """``(N, len(views))`` bool visibility of the given view indices from a position mask
    matrix (``position_visibility``); columns in the order of ``views``."""
    views = np.asarray(views, dtype=np.int64).reshape(-1)
    valid = table >= 0
    pos_of = np.full(int(table[valid].max()) + 1 if valid.any() else 0, -1, np.int64)
    slot_of = np.full_like(pos_of, -1)
    pos_of[table[valid]] = np.nonzero(valid)[0]
    slot_of[table[valid]] = np.nonzero(valid)[1]
    if len(views) and (views.max() >= len(pos_of) or (pos_of[views] < 0).any()):
        raise ValueError("a view index is not in the position table")
    m = sparse.csc_matrix(mask)
    cols = pos_of[views]
    rows_out, cols_out = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)]
    for k in np.unique(slot_of[views]) if len(views) else []:
        sel = np.flatnonzero(slot_of[views] == k)  # the requested views in slot k
        sub = m[:, cols[sel]]
        hit = (sub.data >> sub.data.dtype.type(k)) & 1
        col = np.repeat(sel, np.diff(sub.indptr))
        keep = hit.astype(bool)
        rows_out.append(sub.indices[keep].astype(np.int64))
        cols_out.append(col[keep])
    r, c = np.concatenate(rows_out), np.concatenate(cols_out)
    return sparse.csr_matrix((np.ones(len(r), bool), (r, c)), shape=(mask.shape[0], len(views)))


def _cast_occlusions(scene, rays: np.ndarray) -> np.ndarray:
    """``(P,)`` True where the segment ``rays[:, :3]`` -> ``rays[:, :3] + rays[:, 3:]`` (``(P, 6)
    float32``) hits the scene."""
    import open3d as o3d

    return scene.test_occlusions(o3d.core.Tensor.from_numpy(np.ascontiguousarray(rays, np.float32)),
                                 tnear=0.0, tfar=1.0).numpy()


def occluded(scene, points: np.ndarray, normals: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """``(P,)`` condition 4 alone: True where the segment from each sample (``points``,
    ``normals (P, 3)``) to its camera centre (``centres (P, 3)``) is blocked, by the very
    rays the visibility matrix casts."""
    s = np.asarray(points, np.float32).reshape(-1, 3)
    return _occluded(scene, s, np.asarray(centres, np.float32).reshape(-1, 3) - s, np.asarray(normals).reshape(-1, 3))


def _occluded(scene, s: np.ndarray, d: np.ndarray, n: np.ndarray) -> np.ndarray:
    """``(P,)`` True where the segment from sample s toward the camera at s + d is blocked
    (the segment starts 5 cm toward the camera and 1 cm off the surface)."""
    d = d.astype(np.float32)
    step = d * (0.05 / np.sqrt(np.einsum("ij,ij->i", d, d)))[:, None] + 0.01 * n.astype(np.float32)
    rays = np.empty((len(s), 6), np.float32)
    rays[:, :3] = s
    rays[:, :3] += step
    rays[:, 3:] = d
    rays[:, 3:] -= step
    return _cast_occlusions(scene, rays)


def visibility_matrix(points: np.ndarray, normals: np.ndarray, views: ViewSet, camera: CameraConfig,
                      params: VisibilityParams = VisibilityParams(), scene=None, method: str = "exact",
                      probes: ProbeParams | None = None) -> sparse.csr_matrix:
    """delta as a ``(N samples, V views)`` boolean CSR matrix (see ``visibility_pairs``)."""
    si, vi = visibility_pairs(points, normals, views, camera, params, scene, method=method, probes=probes)
    return pairs_to_matrix(si, vi, len(points), len(views))


def pairs_to_matrix(si: np.ndarray, vi: np.ndarray, n_rows: int, n_cols: int, dtype=bool) -> sparse.csr_matrix:
    """CSR matrix with ones at (si, vi); duplicates are summed (``dtype`` int) or or-ed (bool)."""
    data = np.ones(len(si), np.int32)
    mat = sparse.csr_matrix((data, (si, vi)), shape=(n_rows, n_cols))
    mat.sum_duplicates()
    return mat.astype(dtype)


def compiled_kernels_available() -> bool:
    """True when numba imports (a core dependency; the numpy path stays as the 'exact' reference)."""
    try:
        import numba  # noqa: F401
    except ImportError:  # pragma: no cover - numba is a dependency
        return False
    return True


_PARALLEL = threading.Lock()


def _serialised(fn):
    """``fn`` (a parallel numba loop) called under one process-wide lock: numba's fallback
    threading layer (workqueue, where OpenMP and TBB are missing) aborts on concurrent parallel
    launches from two threads (the mission controller plans from worker threads)."""

    def call(*args):
        with _PARALLEL:
            return fn(*args)

    return call


def _kernels() -> dict:
    """The compiled loops (``planning.visibility_kernels``), imported on first use."""
    from planning import visibility_kernels as k

    return {"fill": _serialised(k.fill), "pack": k.pack, "sort_by_sample": k.sort_by_sample,
            "rays_of": _serialised(k.rays_of), "unoccluded": k.unoccluded}
