"""Coarse-to-fine coverage for the prior path (supplementary B's hard constraint, kept for every
constrained sample while the greedy removal runs on fewer samples).

The removal (``planning.prior_path.greedy_removal``) needs the visibility of every sample
from every candidate station: at 3 m spacing on 0.8 km^2 that is ~59 M occlusion rays, most
of the planning time. Neighbouring samples are seen by nearly the same stations, so:

  1. ``thin_samples``: the removal runs on a subset of S_prior about ``coarse`` metres apart
     (one sample per voxel of that side and per dominant normal direction, so walls keep
     their samples beside roofs), with the visibility of all candidates to that subset;
  2. the visibility of *all* samples from the chosen units only (~7 % of the stations on city-900)
     shows which samples the chosen set leaves unobserved;
  3. a sample counts as constrained when its representative (the kept sample of its voxel
     and axis) was: seen by >= ``min_observers`` stations, the removal's rule. Only the
     unobserved samples whose representative is constrained are examined further (most
     unobserved samples are hidden -- under trees and overhangs, low in narrow streets --
     and so are their representatives; casting for them cost as much as the removal's own
     visibility). Of these, a sample with no clear line to any of 8 stations that observe
     its representative (``glimpse_hidden``) is taken as hidden; the rest get rays from
     every candidate, and those seen by >= ``min_observers`` stations stay constrained;
  4. ``greedy_cover``: units are added, most uncovered constrained samples first (ties:
     the higher summed prior q, i.e. changeability), until every one is observed;
  5. the greedy removal once more, over the kept and added units and all samples (an added
     unit can make kept ones redundant).

Every constrained sample is observed. The rule differs from the full-resolution one only where
a sample's observer count falls on the other side of ``min_observers`` from its
representative's (measured in docs/planning.md). Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy import sparse

_AXES = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], np.float64)


def thin_samples(points: np.ndarray, normals: np.ndarray, coarse: float) -> tuple[np.ndarray, np.ndarray]:
    """One sample per ``coarse``-metre voxel and dominant normal axis (the first in input
    order: the area-uniform samples stay area-uniform at the coarser density). Returns the
    kept indices ``(M,)`` (sorted) and each sample's *representative* ``(N,)``: the position
    in the kept subset of the sample kept for its voxel and axis."""
    if not (coarse > 0 and np.isfinite(coarse)):
        raise ValueError(f"coarse spacing must be > 0, got {coarse}")
    pts = np.asarray(points, np.float64).reshape(-1, 3)
    nrm = np.asarray(normals, np.float64).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    vox = np.floor((pts - pts.min(axis=0)) / coarse).astype(np.int64)
    axis = np.argmax(nrm @ _AXES.T, axis=1).astype(np.int64)
    dims = vox.max(axis=0) + 1
    key = ((vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]) * 6 + axis
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    order = np.argsort(first, kind="stable")  # voxels in the order of their kept sample
    rank = np.empty(len(first), np.int64)
    rank[order] = np.arange(len(first))
    return first[order].astype(np.int64), rank[inverse.reshape(-1)]


def glimpse_hidden(points: np.ndarray, normals: np.ndarray, rep: np.ndarray, rep_mask: sparse.csr_matrix,
                   station_xyz: np.ndarray, occluded, probes: int = 8) -> np.ndarray:
    """Step 3's shortcut: ``(P,) bool`` True for the samples from which the segments to up to
    ``probes`` stations observing their representative (``rep (P,)`` rows of ``rep_mask``,
    spread over its observers) are all blocked: taken as hidden, no ray to the other stations.
    ``occluded(points, normals, centres) -> (Q,) bool`` is condition 4 of the visibility."""
    m = sparse.csr_matrix(rep_mask)
    rep = np.asarray(rep, np.int64).reshape(-1)
    start, count = m.indptr[rep], np.diff(m.indptr)[rep]
    k = np.minimum(count, probes)
    owner = np.repeat(np.arange(len(rep)), k)
    if len(owner) == 0:
        return np.ones(len(rep), bool)
    j = np.arange(len(owner)) - np.repeat(np.cumsum(k) - k, k)  # 0..k-1 within each sample
    pick = start[owner] + (j * count[owner]) // np.maximum(k[owner], 1)  # spread over the observers
    blocked = occluded(points[owner], normals[owner], station_xyz[m.indices[pick]])
    seen = np.bincount(owner[~blocked], minlength=len(rep)) > 0
    return ~seen


def greedy_cover(units: sparse.spmatrix, prior: np.ndarray | None = None) -> np.ndarray:
    """Units (columns of ``units (R, U)``, any nonzero = observes) that together observe every
    row a unit observes: repeatedly the unit observing the most rows not yet observed (ties:
    the larger summed ``prior``). Rows no unit observes are skipped. Returns unit indices in
    the order they were added."""
    a = sparse.csr_matrix(units, dtype=np.float64)
    a.data[:] = 1.0
    a.eliminate_zeros()
    r, u = a.shape
    q = np.zeros(r) if prior is None else np.asarray(prior, np.float64).reshape(r)
    w = 1.0 + 1e-6 * q / max(float(q.max()) if r else 1.0, 1e-12)  # counts first, prior breaks ties
    at = a.T.tocsr()
    gain = np.asarray(at @ w).ravel()
    open_ = np.diff(a.indptr) > 0  # rows still to observe (observable ones only)
    added: list[int] = []
    while open_.any():
        j = int(np.argmax(gain))
        if gain[j] <= 0:
            break
        added.append(j)
        rows = at.indices[at.indptr[j]:at.indptr[j + 1]]
        rows = rows[open_[rows]]
        open_[rows] = False
        gain -= np.asarray(a[rows].T @ w[rows]).ravel()
        gain[j] = 0.0
    return np.asarray(added, np.int64)


@dataclass
class FineCoverage:
    """What the check found: ``vis (N, V)`` bool CSC visibility of all samples from the views
    ``views (V,)`` (candidate indices) of the final units; ``constrained (N,)`` the samples
    that are a hard constraint (step 3); counts of samples left unobserved by the removal,
    of those checked against every candidate, of units added and dropped."""

    vis: sparse.csc_matrix
    views: np.ndarray
    constrained: np.ndarray
    uncovered: int
    checked: int
    added: int
    dropped: int

    def chosen_vis(self, index: np.ndarray) -> sparse.csr_matrix:
        """``(N, len(index))`` bool CSR visibility of the candidate views ``index``."""
        col = np.full(int(max(self.views.max(initial=-1), np.max(index, initial=-1))) + 1, -1, np.int64)
        col[self.views] = np.arange(len(self.views))
        if (col[index] < 0).any():
            raise ValueError("a chosen view is not among the checked units' views")
        return sparse.csr_matrix(self.vis[:, col[index]]).astype(bool)


def check_coverage(keep: np.ndarray, unit_of_view: np.ndarray, samples, rep: np.ndarray, rep_seeing: np.ndarray,
                   rep_mask: sparse.csr_matrix, station_xyz: np.ndarray, min_observers: int, omega: float, *,
                   visibility: Callable, removal_units: Callable, per_view: Callable,
                   occluded: Callable) -> tuple[np.ndarray, FineCoverage]:
    """Steps 2-5 of the module docstring on the units ``keep (U,) bool`` the coarse removal
    kept; returns the new ``keep`` and the ``FineCoverage``.

    ``unit_of_view (V,)``; ``samples`` all of S_prior (``planning.sample.Samples``);
    ``rep (N,)`` each sample's representative, ``rep_seeing (N,)`` the number of stations
    observing it, ``rep_mask`` the coarse position-mask matrix (representatives x positions),
    ``station_xyz (G, 3)`` the positions. Callables (the visibility of ``planning.visibility``
    bound to the scene): ``visibility(sample_idx, view_idx | None) -> (mask, table)`` (None:
    every candidate), ``removal_units(mask, table)`` (the removal's unit matrix),
    ``per_view(mask, table, n_views)`` (``view_matrix``), ``occluded(points, normals, centres)``."""
    from planning.prior_path import greedy_removal

    everything = np.arange(len(samples))
    views_k = np.flatnonzero(keep[unit_of_view])
    mk, tk = visibility(everything, views_k)
    parts, views = [per_view(mk, tk, len(views_k))], [views_k]
    min_obs = max(int(min_observers), 1)
    con = np.asarray(rep_seeing) >= min_obs  # step 3: constrained where the representative is
    unc = np.flatnonzero((np.diff(sparse.csr_matrix(mk).indptr) == 0) & con)
    n_unc = len(unc)
    add = np.zeros(0, np.int64)
    if len(unc):  # most are hidden
        hidden = glimpse_hidden(samples.points[unc], samples.normals[unc], rep[unc], rep_mask, station_xyz, occluded)
        con[unc[hidden]] = False
        unc = unc[~hidden]
    if len(unc):
        mu, tu = visibility(unc, None)
        seeing = np.diff(sparse.csr_matrix(mu).indptr)  # observing stations (= positions)
        con[unc[seeing < min_obs]] = False
        need = np.flatnonzero(seeing >= min_obs)
        if len(need):  # step 4
            add = greedy_cover(sparse.csr_matrix(removal_units(mu, tu))[need], samples.prior[unc][need])
            keep[add] = True
            views_a = np.flatnonzero(np.isin(unit_of_view, add))
            ma, ta = visibility(everything, views_a)
            parts.append(per_view(ma, ta, len(views_a)))
            views.append(views_a)
    # step 5: the removal again over the kept and added units and all samples
    vis_f, views_f = sparse.hstack(parts, format="csc"), np.concatenate(views)
    units_f, col = np.unique(unit_of_view[views_f], return_inverse=True)
    col = col.reshape(-1)
    onehot = sparse.csr_matrix((np.ones(len(views_f)), (np.arange(len(views_f)), col)), shape=(len(views_f), len(units_f)))
    again = greedy_removal(sparse.csc_matrix(vis_f.astype(np.float64) @ onehot), samples.prior, omega, con)
    keep[units_f[~again.keep]] = False
    sel = np.flatnonzero(again.keep[col])
    return keep, FineCoverage(sparse.csc_matrix(vis_f[:, sel]), views_f[sel], con, int(n_unc), int(len(unc)),
                              int(len(add)), int((~again.keep).sum()))
