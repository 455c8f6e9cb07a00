"""Compiled loops of ``planning.visibility`` (numba): the 'culled' and 'fast' methods' pair
generation -- conditions 1-3 of delta(s, v) (paper Eq. 2) for every (sample, position) pair of the
footprint rows, with the float32 arithmetic of the numpy reference path (``method='exact'``), so
that both give the same matrix bit for bit -- and the occlusion-ray batches (condition 4): a
stable counting sort by sample, the rays in that order, and the unoccluded pairs back in position
order.

Module-level functions with ``cache=True``: compiled once per machine into numba's cache
(``__pycache__``, else the user cache), loaded in later processes. Pure: arrays in, arrays out.
"""

from __future__ import annotations

import numpy as np
from numba import config, njit, prange

# OpenMP first: numba would try TBB first and warn where the system's TBB is too old
config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]


@njit(cache=True, nogil=True, inline="always")
def pair_mask(i, g, px, py, pz, nx, ny, nz, gx, gy, gz, r2, tiny, cos_inc, lut, lo_uv, inv_h, nl,
              slot_rot, urot, bounds, k_slots):
    """Bit mask of the slots of position ``g`` that see sorted sample ``i`` (conditions 1-3), with
    the float32 arithmetic of the numpy reference (``_visible_blocks``, ``method='exact'``)."""
    rx = px[i] - gx[g]
    ry = py[i] - gy[g]
    rz = pz[i] - gz[g]
    d2 = rx * rx
    d2 += ry * ry
    d2 += rz * rz
    c = rx * nx[i]
    c += ry * ny[i]
    c += rz * nz[i]
    c = -c
    if not (d2 <= r2 and d2 > tiny):
        return 0, rx, ry, rz
    lim = np.sqrt(d2) * cos_inc
    if not (c >= lim):
        return 0, rx, ry, rz
    m = 255
    if len(lut) > 0 and rz < np.float32(-1e-3):
        inv = np.float32(-1.0) / rz
        t = rx * inv
        t -= lo_uv
        t *= inv_h
        t = np.floor(t)
        iu = np.int32(min(max(t, np.float32(-1.0)), np.float32(nl)))
        t = ry * inv
        t -= lo_uv
        t *= inv_h
        t = np.floor(t)
        iv = np.int32(min(max(t, np.float32(-1.0)), np.float32(nl)))
        m = np.int64(lut[(iv + 1) * (nl + 2) + iu + 1])
    if m == 255 or len(lut) == 0:
        au, bu, av, bv = bounds[0], bounds[1], bounds[2], bounds[3]
        m = 0
        for k in range(k_slots):
            r = slot_rot[g, k]
            if r < 0:
                continue
            R = urot[r]
            cz = rx * R[0, 2] + ry * R[1, 2] + rz * R[2, 2]
            cx = rx * R[0, 0] + ry * R[1, 0] + rz * R[2, 0]
            cy = rx * R[0, 1] + ry * R[1, 1] + rz * R[2, 1]
            if cz > np.float32(1e-6) and cx >= au * cz and cx <= bu * cz and cy >= av * cz and cy <= bv * cz:
                m |= 1 << k
    return m, rx, ry, rz

@njit(cache=True, nogil=True, parallel=True)
def fill(g0, g1, start, seg_first, seg_b, seg_e, px, py, pz, nx, ny, nz, gx, gy, gz, r2, tiny, cos_inc, lut,
         lo_uv, inv_h, nl, slot_rot, urot, bounds, k_slots, ps_out, pg_out, mk_out):
    """The visible pairs (conditions 1-3) of positions g0..g1-1 (sorted sample, position, slot
    mask), each position's written from ``start[j]`` on; returns the count per position."""
    got = np.zeros(g1 - g0, np.int64)
    for j in prange(g1 - g0):
        g = g0 + j
        o = start[j]
        for s in range(seg_first[g], seg_first[g + 1]):
            for i in range(seg_b[s], seg_e[s]):
                m, _, _, _ = pair_mask(i, g, px, py, pz, nx, ny, nz, gx, gy, gz, r2, tiny, cos_inc, lut,
                                       lo_uv, inv_h, nl, slot_rot, urot, bounds, k_slots)
                if m:
                    ps_out[o] = i
                    pg_out[o] = g
                    mk_out[o] = m
                    o += 1
        got[j] = o - start[j]
    return got


@njit(cache=True, nogil=True)
def pack(start, got, base, ps, pg, mk):
    """Move each position's pairs down to follow the previous one's (in place: positions in
    order, so a pair never moves up); returns the end of the packed pairs."""
    o = base
    for j in range(len(start)):
        a = start[j]
        if a != o:
            for t in range(got[j]):
                ps[o + t] = ps[a + t]
                pg[o + t] = pg[a + t]
                mk[o + t] = mk[a + t]
        o += got[j]
    return o


@njit(cache=True, nogil=True)
def sort_by_sample(ps):
    """Stable counting sort of the pairs by sorted sample index (rays from one origin share
    the BVH nodes near the surface: open3d is ~1.5x faster on them in this order)."""
    m = len(ps)
    out = np.empty(m, np.int64)
    if m == 0:
        return out
    lo, hi = ps[0], ps[0]
    for i in range(m):
        lo = min(lo, ps[i])
        hi = max(hi, ps[i])
    cnt = np.zeros(hi - lo + 2, np.int64)
    for i in range(m):
        cnt[ps[i] - lo + 1] += 1
    for i in range(1, len(cnt)):
        cnt[i] += cnt[i - 1]
    for i in range(m):
        k = ps[i] - lo
        out[cnt[k]] = i
        cnt[k] += 1
    return out

@njit(cache=True, nogil=True, parallel=True)
def rays_of(o, ps, pg, px, py, pz, gx, gy, gz, pts32, off32):
    """``(P, 6) float32`` occlusion rays of the pairs ``o`` (the arithmetic of ``_occluded``):
    from 1 cm off the surface and 5 cm toward the camera, to the camera."""
    out = np.empty((len(o), 6), np.float32)
    for j in prange(len(o)):
        i = ps[o[j]]
        g = pg[o[j]]
        dx = -(px[i] - gx[g])  # camera - sample
        dy = -(py[i] - gy[g])
        dz = -(pz[i] - gz[g])
        nn = dx * dx + dy * dy + dz * dz
        f = np.float32(0.05) / np.sqrt(nn)
        sx = dx * f + off32[i, 0]
        sy = dy * f + off32[i, 1]
        sz = dz * f + off32[i, 2]
        out[j, 0] = pts32[i, 0] + sx
        out[j, 1] = pts32[i, 1] + sy
        out[j, 2] = pts32[i, 2] + sz
        out[j, 3] = dx - sx
        out[j, 4] = dy - sy
        out[j, 5] = dz - sz
    return out

@njit(cache=True, nogil=True)
def unoccluded(occ_sorted, o, ps, pg, mk, order):
    """The pairs whose ray hit nothing, in their original (position) order: input sample index
    (``order`` of the sorted index), position, slot mask."""
    m = len(o)
    occ = np.empty(m, np.bool_)
    for j in range(m):
        occ[o[j]] = occ_sorted[j]
    n = 0
    for j in range(m):
        if not occ[j]:
            n += 1
    rows = np.empty(n, np.int32)
    cols = np.empty(n, np.int32)
    vals = np.empty(n, mk.dtype)
    n = 0
    for j in range(m):
        if not occ[j]:
            rows[n] = order[ps[j]]
            cols[n] = pg[j]
            vals[n] = mk[j]
            n += 1
    return rows, cols, vals


@njit(cache=True, nogil=True)
def expand_slots_csc(indptr, indices, data, table, n_views):
    """Per-view CSC structure ``(indptr (V+1,), indices)`` from a per-position bit-mask CSC
    (``position_visibility``): column ``table[g, k]`` holds the rows of position g's column
    whose bit k is set, in that column's order. Views absent from ``table`` get empty columns."""
    g_n, k_n = table.shape
    counts = np.zeros(n_views + 1, np.int64)
    for g in range(g_n):
        for t in range(indptr[g], indptr[g + 1]):
            m = np.int64(data[t])
            for k in range(k_n):
                if (m >> k) & 1 and table[g, k] >= 0:
                    counts[table[g, k] + 1] += 1
    for v in range(n_views):
        counts[v + 1] += counts[v]
    out = np.empty(counts[n_views], indices.dtype)
    fill = counts[:n_views].copy()
    for g in range(g_n):
        for t in range(indptr[g], indptr[g + 1]):
            m = np.int64(data[t])
            for k in range(k_n):
                v = table[g, k]
                if (m >> k) & 1 and v >= 0:
                    out[fill[v]] = indices[t]
                    fill[v] += 1
    return counts, out
