"""Compiled loop of the prior path's greedy redundant-view removal (supplementary B, steps 1-5;
``planning.prior_path.greedy_removal`` documents the algorithm and keeps the Python reference).

The same lazy heap of (g, unit), the same float64 arithmetic -- g (Eq. 7 over Eq. 6,
``g_j = sum_i a_ij omega q_i / |V^o_i|``) as ``sum_i (a_ij omega q_i) * (1 / |V^o_i|)`` with the
reciprocal kept per sample and refreshed when a removal changes ``|V^o_i|`` -- and numpy's
pairwise summation, so the kept units and the final coverage equal the reference bit for bit. What makes it faster is memory, not arithmetic:
samples are renumbered in the order they first appear in the columns (a station's samples lie
in one footprint, so its gathers of ``|V^o_i|`` touch a few cache lines instead of the whole
array), and ``|V^o_i|`` -- integer counts -- is held in float32 (exact up to 2^24).

Module-level functions with ``cache=True`` (compiled once per machine). Pure: arrays in, arrays
out. Not recursive (numba cannot cache a recursive function safely).
"""

from __future__ import annotations

import heapq

import numpy as np
from numba import njit


@njit(cache=True, nogil=True, inline="always")
def _block_sum(a, lo, n):
    """numpy's pairwise summation of ``a[lo:lo+n]`` for n <= 128 (eight accumulators)."""
    if n < 8:
        r = 0.0
        for i in range(lo, lo + n):
            r += a[i]
        return r
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    end = n - (n % 8)
    while i < end:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    r = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        r += a[lo + i]
        i += 1
    return r


@njit(cache=True, nogil=True)
def pairwise_sum(a, n):
    """``a[:n].sum()`` exactly as numpy computes it (``pairwise_sum`` in
    numpy/_core/src/umath/loops_utils.h: halves rounded down to a multiple of 8 until a block has
    at most 128 items), with an explicit stack instead of recursion."""
    if n <= 128:
        return _block_sum(a, 0, n)
    seg_lo = np.empty(64, np.int64)
    seg_n = np.empty(64, np.int64)
    stage = np.empty(64, np.int8)
    vals = np.empty(64, np.float64)
    top = 0
    nv = 0
    seg_lo[0], seg_n[0], stage[0] = 0, n, 0
    while top >= 0:
        lo, m = seg_lo[top], seg_n[top]
        if m <= 128:
            vals[nv] = _block_sum(a, lo, m)
            nv += 1
            top -= 1
            continue
        h = m // 2
        h -= h % 8
        if stage[top] == 0:
            stage[top] = 1
            top += 1
            seg_lo[top], seg_n[top], stage[top] = lo, h, 0
        elif stage[top] == 1:
            stage[top] = 2
            top += 1
            seg_lo[top], seg_n[top], stage[top] = lo + h, m - h, 0
        else:
            nv -= 1
            vals[nv - 1] = vals[nv - 1] + vals[nv]
            top -= 1
    return vals[0]


@njit(cache=True, nogil=True)
def greedy_removal_loop(indptr, indices, data, q, hard, omega):
    """Steps 1-5 on a CSC ``(N, U)`` count matrix (``indptr (U+1,)``, ``indices``, ``data``), priors
    ``q (N,)``, hard-constraint flags ``hard (N,)``. Returns ``state (U,) int8`` (1 removed, 2 kept
    as essential, 0 never popped: an empty heap leaves none), ``cover (N,) float64`` (views per
    sample among the kept units, original numbering), queue pops, reverts."""
    n = len(q)
    u = len(indptr) - 1
    nnz = indptr[u]
    # renumber samples by first appearance (cache locality of the per-pop gathers)
    new_of = np.full(n, -1, np.int64)
    nxt = 0
    for t in range(nnz):
        i = indices[t]
        if new_of[i] < 0:
            new_of[i] = nxt
            nxt += 1
    for i in range(n):  # samples in no column keep a slot after the others
        if new_of[i] < 0:
            new_of[i] = nxt
            nxt += 1
    idx = np.empty(nnz, np.int32)
    for t in range(nnz):
        idx[t] = new_of[indices[t]]
    # cover = bincount(indices, weights=data) (integers: exact in any order)
    cover64 = np.zeros(n, np.float64)
    for t in range(nnz):
        cover64[idx[t]] += np.float64(data[t])
    w = np.empty(n, np.float64)
    hard_new = np.empty(n, np.bool_)
    for i in range(n):
        w[new_of[i]] = omega * q[i]
        hard_new[new_of[i]] = hard[i]
    f = np.empty(n, np.float64)
    for i in range(n):
        f[i] = w[i] / max(cover64[i], 1.0) if cover64[i] > 0 else 0.0
    # g0 = bincount(col, weights=data * f[indices]): sequential in entry order, as bincount adds
    g0 = np.zeros(u, np.float64)
    wd = np.empty(nnz, np.float64)
    dat = np.empty(nnz, np.float32)
    hard_d = np.empty(nnz, np.bool_)
    for j in range(u):
        for t in range(indptr[j], indptr[j + 1]):
            d = np.float64(data[t])
            g0[j] += d * f[idx[t]]
            wd[t] = d * w[idx[t]]
            dat[t] = data[t]
            hard_d[t] = hard_new[idx[t]]
    cover = cover64.astype(np.float32)
    inv = np.empty(n, np.float64)
    for i in range(n):
        inv[i] = 1.0 / cover64[i] if cover64[i] > 0 else 0.0

    heap = [(g0[j], j) for j in range(u)]
    heapq.heapify(heap)
    state = np.zeros(u, np.int8)  # 0 active, 1 removed, 2 kept for good
    width = 1
    for j in range(u):
        width = max(width, indptr[j + 1] - indptr[j])
    buf = np.empty(width, np.float64)
    pops = 0
    reverts = 0
    while len(heap):
        g_stored, j = heapq.heappop(heap)
        pops += 1
        if state[j]:
            continue
        lo, hi = indptr[j], indptr[j + 1]
        if lo == hi:
            state[j] = 1
            continue
        for t in range(lo, hi):
            buf[t - lo] = wd[t] * inv[idx[t]]
        g_now = pairwise_sum(buf, hi - lo)
        if g_now > g_stored + 1e-12 * max(1.0, abs(g_stored)):
            heapq.heappush(heap, (g_now, j))
            continue
        essential = False
        for t in range(lo, hi):
            if cover[idx[t]] <= dat[t] and hard_d[t]:
                essential = True
                break
        if essential:
            state[j] = 2
            reverts += 1
            continue
        for t in range(lo, hi):
            c = cover[idx[t]] - dat[t]
            cover[idx[t]] = c
            inv[idx[t]] = 1.0 / np.float64(c) if c > 0 else 0.0
        state[j] = 1
    out = np.empty(n, np.float64)
    for i in range(n):
        out[i] = cover[new_of[i]]
    return state, out, pops, reverts


@njit(cache=True, nogil=True)
def columns_have_distinct_rows(indptr, indices, n):
    """True when no column of the CSC structure stores a row twice (one pass, a stamp per row)."""
    stamp = np.full(n, -1, np.int64)
    for j in range(len(indptr) - 1):
        for t in range(indptr[j], indptr[j + 1]):
            i = indices[t]
            if stamp[i] == j:
                return False
            stamp[i] = j
    return True
