"""Prior path planning (paper Sec. 4, supplementary B): greedy redundant-view removal, then a
TSP tour from and back to the take-off point.

Greedy removal (supplementary B, steps 1-5). All views are unvisited, so a view's importance is
Eq. 7, g(v) = sum_i f(s_i, V^o_i) delta(s_i, v) with Eq. 6 f = omega q_i / |V^o_i|, and its
redundancy r(v) = -g(v). Repeatedly:
  (1-2) take the view of highest r (lowest g) from a lazy priority queue (heapq of
        (g, view); a popped entry is recomputed from the current |V^o_i| and pushed back if
        it grew -- removals only ever shrink |V^o_i|, so g only grows and stored values are
        lower bounds: the first entry that is still exact is the true minimum);
  (3)   if removing it would leave a sample that some candidate observed without any
        remaining view, revert (keep the view for good: coverage only shrinks, so it stays
        essential) and consider the next;
  (4)   otherwise remove it: |V^o_i| -= 1 for its samples, which raises f (Eq. 6) of those
        samples and hence g of every view that sees them (picked up lazily at their next pop);
  (5)   repeat until the queue is empty: every remaining view is essential for coverage.
  (6)   local improvement (ours, after step 5; ``improve_removal``): the removal's result is
        irreducible but not minimal (on synthetic cities 1.5x the set-cover LP bound with
        min_observers = 5). Repeatedly try 2-for-1 swaps -- remove two kept units and add one
        removed candidate that alone covers every constrained sample the pair leaves
        unobserved -- then drop kept units that became redundant, until no move applies.
        Changeability still orders the moves: pairs are tried in increasing g0(a) + g0(b)
        (Eq. 7 over all candidates, i.e. most redundant first, as in step 1), the added unit is
        the admissible candidate of highest g0, and redundant units are dropped lowest g0
        first; every move is checked exactly against the current constrained coverage.
        Off unless ``planning.local_improvement`` (or ``plan_prior_path(improve=True)``): with
        fewer, farther-apart stations the rehearsal's two-view perception can miss a change
        that the step-5 path finds (tests/test_rehearsal.py: 10 -> 6 prior stops on its
        120 m scene, the added box is no longer detected), although every constrained sample
        stays covered; see docs/planning.md.
Samples no candidate can see (hidden courtyards, faces under overhangs) are not constrained.
The hard constraint covers the samples that at least ``planning.min_observers`` candidate
stations observe (default 20). This is our reading of the paper's stop 'or further removal
would ... significantly reduce the overall changeability': a sample that only a few candidate
positions glimpse (through a gap between buildings, under a canopy edge, low on a wall in a
narrow street) would each pin a station of its own. At the safe height of 120 m and the
15 m Poisson radius the median observable sample is seen by ~126-129 candidate stations.
Measured (same visibility matrices; docs/planning.md): on the demo scene full coverage of
every observable sample keeps 205 stations, min_observers = 5 keeps 75 and 20 keeps 39
(98.6 % -> 97.7 % of the observable samples covered, 99.3 % -> 98.3 % prior-weighted); on
the 0.81 km^2 city 508 -> 266 stations, tour 20.1 -> 13.5 km. Live closed loops flew 22-38 %
fewer views; on the 0.81 km^2 city they lost its weakest change (docs/planning.md).
``min_observers`` counts candidate stations, so it scales with their density: lower it with
the safe height (the footprint shrinks as h^2) or raise it with a finer Poisson radius.
``min_observers = 1`` is the strict rule.

Rigs. 'gimbal': the unit of removal is a view and each chosen view is its own stop (the
gimbal turns between views at one position; such stops are 0 m apart in the tour).
'five': one stop captures all five orientations, so removing a single view saves no flight.
The unit of removal is the *station*: its column is the sum of its five views' columns
(entries = how many of its views see the sample, |V^o_i| counts views), g(station) = the sum
of its views' g, and a station is removed only if no sample loses its last observing view;
i.e. a station is kept iff any of its views is needed. All five views of a kept station are
flown.

Coarse-to-fine (``planning.removal_spacing_m``, off by default, e.g. 6 m): the removal runs on a thinned
subset of the samples and ``plan_prior_path`` then checks the kept units against all samples,
adds units until every constrained sample is observed and runs the removal once more
(``planning.coverage``); the path's samples, ``vis`` and ``constrained`` are the full ones.

Pure and synchronous; stage timings are measured with ``time.perf_counter`` for reports.
"""

from __future__ import annotations

import heapq
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
from scipy import sparse

from planning.candidate_views import candidate_positions, views_at
from planning.changeability import prior_changeability
from planning.config import CameraConfig, PlanningConfig, RigConfig
from planning.coverage import FineCoverage, check_coverage, thin_samples
from planning.priors import face_priors
from planning.sample import Samples, sample_mesh, sample_triangles
from planning.scene import Mesh
from planning.tour import closed_tour
from planning.view import ViewSet
from planning.visibility import (METHODS, VisibilityParams, compiled_kernels_available, expand_slots, occluded,
                                 position_visibility, slot_counts, view_matrix)


@dataclass
class RemovalResult:
    """``keep (U,) bool`` units kept; ``cover (N,)`` views per sample among the kept units;
    ``pops`` queue pops, ``reverts`` removals refused for coverage."""

    keep: np.ndarray
    cover: np.ndarray
    pops: int
    reverts: int


@dataclass
class PriorPath:
    """The prior path.

    ``views``: chosen views in flying order (``ViewSet``, M views); ``stop (M,)``: stop index of
    each view (0..S-1, increasing); ``stop_positions (S, 3)`` in flying order; ``home (3,)``;
    ``length`` metres home -> stops -> home; ``samples`` S_prior; ``vis`` the ``(N, M)`` bool
    CSR visibility of the chosen views (columns in ``views`` order); ``candidates`` the
    number of candidate views; ``timings`` seconds per stage; ``stats`` coverage figures;
    ``l_pad`` the padding margin used; ``candidate_index (M,)`` each chosen view's index in the
    candidate set; ``units`` the ``(N, U)`` observation-count matrix the removal ran on (U =
    candidate stations for 'five', candidate views for 'gimbal'); ``constrained (N,) bool`` the
    samples whose coverage was a hard constraint (seen by >= ``min_observers`` stations)."""

    views: ViewSet
    stop: np.ndarray
    stop_positions: np.ndarray
    home: np.ndarray
    length: float
    samples: Samples
    vis: sparse.csr_matrix
    rig: Literal["five", "gimbal"]
    candidates: int
    timings: dict[str, float] = field(default_factory=dict)
    stats: dict[str, float] = field(default_factory=dict)
    l_pad: float = 0.0
    candidate_index: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    units: sparse.spmatrix | None = None
    constrained: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


def greedy_removal(units: sparse.spmatrix, q: np.ndarray, omega: float = 3.0,
                   constrained: np.ndarray | None = None, compiled: bool = True) -> RemovalResult:
    """Supplementary B greedy removal on a ``(N samples, U units)`` sparse matrix of observation
    counts (bool or int; a view or a station per column; no duplicate entries) with priors
    ``q (N,)``. ``constrained (N,) bool``: the samples whose coverage is a hard constraint
    (default: all); the others still count in g (Eqs. 6-7) but may lose their last view.

    ``compiled`` runs the loop in ``planning.removal_kernel`` (numba; the same result bit for
    bit, about 1.6x faster on a 0.8 km^2 city); ``compiled=False`` runs the Python loop below, the
    reference it is tested against."""
    a = units.tocsc() if sparse.issparse(units) else sparse.csc_matrix(units)
    n, u = a.shape
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (n,):
        raise ValueError(f"q must have one value per sample ({n}), got {q.shape}")
    if compiled and compiled_kernels_available():
        from planning.removal_kernel import greedy_removal_loop

        hard = np.ones(n, bool) if constrained is None else np.asarray(constrained, bool).reshape(n)
        state, cover, pops, reverts = greedy_removal_loop(a.indptr.astype(np.int64), a.indices.astype(np.int64),
                                                          a.data.astype(np.float64), q, hard, float(omega))
        return RemovalResult(state != 1, cover, int(pops), int(reverts))
    indptr = a.indptr
    indices = a.indices.astype(np.int64)  # gathers with intp indices skip a conversion per pop
    data = a.data.astype(np.float64)
    col = np.repeat(np.arange(u), np.diff(indptr))
    cover = np.bincount(indices, weights=data, minlength=n)
    w = omega * q
    f = np.where(cover > 0, w / np.maximum(cover, 1.0), 0.0)
    g0 = np.bincount(col, weights=data * f[indices], minlength=u)
    wd = data * w[indices]  # a_ij * omega * q_i, aligned with the column entries
    hard = np.ones(n, bool) if constrained is None else np.asarray(constrained, bool).reshape(n)
    hard_d = hard[indices]  # aligned with the column entries
    inv = _reciprocal(cover)  # g = sum wd / |V^o| as sum wd * (1 / |V^o|): a product per entry per pop
    heap = list(zip(g0.tolist(), range(u)))
    heapq.heapify(heap)
    state = np.zeros(u, np.int8)  # 0 active, 1 removed, 2 kept for good
    pops = reverts = 0
    while heap:
        g_stored, j = heapq.heappop(heap)
        pops += 1
        if state[j]:
            continue
        lo, hi = indptr[j], indptr[j + 1]
        if lo == hi:
            state[j] = 1
            continue
        idx = indices[lo:hi]
        cj = cover[idx]
        g_now = float((wd[lo:hi] * inv[idx]).sum())  # not np.dot: threaded BLAS stalls on busy cores
        if g_now > g_stored + 1e-12 * max(1.0, abs(g_stored)):
            heapq.heappush(heap, (g_now, j))
            continue
        aj = data[lo:hi]
        if ((cj <= aj) & hard_d[lo:hi]).any():
            state[j] = 2
            reverts += 1
            continue
        cover[idx] = cj - aj
        inv[idx] = _reciprocal(cover[idx])
        state[j] = 1
    return RemovalResult(state != 1, cover, pops, reverts)


def _reciprocal(c: np.ndarray) -> np.ndarray:
    """1 / c where c > 0, else 0 (a sample no unit sees adds nothing to g)."""
    return np.divide(1.0, c, out=np.zeros_like(c), where=c > 0)


def improve_removal(units: sparse.spmatrix, keep: np.ndarray, g: np.ndarray, constrained: np.ndarray | None = None,
                    max_rounds: int = 30) -> tuple[np.ndarray, int, int]:
    """Step (6) of the module docstring: 2-for-1 swaps and redundant-unit drops on the kept
    units ``keep (U,) bool`` of ``units (N, U)`` (no duplicate entries), keeping every
    ``constrained`` sample that the kept units cover covered. ``g (U,)``: the Eq. 7 importance
    that orders the moves. Returns the new ``keep``, the number of swaps and of drops."""
    a = units.tocsc() if sparse.issparse(units) else sparse.csc_matrix(units)
    n, u = a.shape
    hard = np.ones(n, bool) if constrained is None else np.asarray(constrained, bool).reshape(n)
    # b: the binary pattern of the constrained rows (other rows simply have no entries)
    ent = hard[a.indices]
    ip = np.concatenate([[0], np.cumsum(ent, dtype=np.int64)])[a.indptr]
    ix = a.indices[ent].astype(np.int64)
    b = sparse.csc_matrix((np.ones(len(ix)), ix, ip), shape=(n, u))
    mark = np.zeros(n, bool)
    keep = np.asarray(keep, bool).copy()
    g = np.asarray(g, np.float64).reshape(u)
    c = np.bincount(b[:, np.flatnonzero(keep)].indices, minlength=n)
    n_swaps = n_drops = 0
    for _ in range(max_rounds):
        moved = 0
        kept = np.flatnonzero(keep)
        # the samples seen by exactly one kept unit, as an (N, K) indicator of that unit
        bk = b[:, kept]
        kcol = np.repeat(np.arange(len(kept)), np.diff(bk.indptr))
        one = c[bk.indices] == 1
        if one.any():
            own = sparse.csr_matrix((np.ones(int(one.sum())), (bk.indices[one], kcol[one])), shape=(n, len(kept)))
            n_own = np.bincount(kcol[one], minlength=len(kept))
            # full[x, k]: candidate x sees every sample that only kept unit k covers
            full = (b.T @ own).tocsr()
            full.data = (full.data == n_own[full.indices]).astype(np.float64)
            full.eliminate_zeros()
            full = full.tocsc()
            pairs = (full.T @ full).tocoo()
            m = pairs.row < pairs.col
            order = np.argsort(g[kept[pairs.row[m]]] + g[kept[pairs.col[m]]], kind="stable")
            for k1, k2 in zip(pairs.row[m][order], pairs.col[m][order]):
                j1, j2 = kept[k1], kept[k2]
                if not (keep[j1] and keep[j2]):
                    continue
                cand = np.intersect1d(full.indices[full.indptr[k1]:full.indptr[k1 + 1]],
                                      full.indices[full.indptr[k2]:full.indptr[k2 + 1]], assume_unique=True)
                cand = cand[~keep[cand]]
                if not len(cand):
                    continue
                i1, i2 = ix[ip[j1]:ip[j1 + 1]], ix[ip[j2]:ip[j2 + 1]]
                c[i1] -= 1
                c[i2] -= 1
                need = np.unique(np.concatenate([i1[c[i1] <= 0], i2[c[i2] <= 0]]))
                if len(need):  # exact check: the candidate must see every sample the pair leaves
                    mark[need] = True
                    cand = cand[[int(mark[ix[ip[x]:ip[x + 1]]].sum()) == len(need) for x in cand]]
                    mark[need] = False
                if not len(cand):
                    c[i1] += 1
                    c[i2] += 1
                    continue
                j3 = cand[np.argmax(g[cand])]
                c[ix[ip[j3]:ip[j3 + 1]]] += 1
                keep[j1] = keep[j2] = False
                keep[j3] = True
                n_swaps += 1
                moved += 1
        kept = np.flatnonzero(keep)
        for j in kept[np.argsort(g[kept], kind="stable")]:
            idx = ix[ip[j]:ip[j + 1]]
            if (c[idx] >= 2).all():
                c[idx] -= 1
                keep[j] = False
                n_drops += 1
                moved += 1
        if not moved:
            break
    return keep, n_swaps, n_drops


def observing_stations(units: sparse.spmatrix, station_of_view: np.ndarray, unit_of_view: np.ndarray) -> np.ndarray:
    """``(N,)`` number of distinct candidate *stations* (capture positions) that observe each
    sample, whatever the unit of removal (a station for the five-camera rig, a view for the
    gimbal)."""
    unit_of_view = np.asarray(unit_of_view, np.int64).reshape(-1)
    n_units = units.shape[1]
    station_of_unit = np.zeros(n_units, np.int64)
    station_of_unit[unit_of_view] = np.asarray(station_of_view, np.int64).reshape(-1)
    _, st = np.unique(station_of_unit, return_inverse=True)
    if len(st) == 0 or int(st.max()) + 1 == n_units:
        # one station per unit (the five-camera rig): a sample's stations are its stored entries,
        # when no column stores a sample twice (checked in one compiled pass; without numba the
        # general count below)
        m = units if sparse.isspmatrix_csc(units) else sparse.csc_matrix(units)
        if compiled_kernels_available() and _distinct_rows(m):
            return np.bincount(m.indices, minlength=m.shape[0])
    a = sparse.csr_matrix(units, dtype=np.float64)
    a.data[:] = 1.0
    onehot = sparse.csr_matrix((np.ones(a.shape[1]), (np.arange(a.shape[1]), st.reshape(-1))),
                               shape=(a.shape[1], int(st.max()) + 1 if a.shape[1] else 0))
    m = (a @ onehot).tocsr()
    return np.diff(m.indptr)


def _distinct_rows(m: sparse.csc_matrix) -> bool:
    from planning.removal_kernel import columns_have_distinct_rows

    return bool(columns_have_distinct_rows(m.indptr.astype(np.int64), m.indices, m.shape[0]))


def select_and_tour(samples: Samples, candidates: ViewSet, units: sparse.spmatrix, unit_of_view: np.ndarray,
                    rig: Literal["five", "gimbal"], home: np.ndarray, omega: float = 3.0,
                    tsp_time_limit_s: float = 2.0, min_observers: int = 1, improve: bool = False,
                    stations_seeing: np.ndarray | None = None, tsp_search: str = "descent",
                    refine: Callable[[np.ndarray], np.ndarray] | None = None) -> PriorPath:
    """Greedy removal over the ``units (N, U)`` observation-count matrix (a column per view for
    the gimbal, per station for the five-camera rig; ``unit_of_view (V,)`` maps candidate views
    to units), the local improvement when ``improve`` (step 6), then the tour.
    ``stations_seeing (N,)``: how many candidate stations observe each sample, when the caller
    already knows it (else ``observing_stations``). ``refine(keep) -> keep``: called on the
    kept units before the tour (``plan_prior_path``'s fine coverage check may add units).
    ``vis`` of the result is left empty (``plan_prior_path`` fills it)."""
    if rig not in ("five", "gimbal"):
        raise ValueError(f"rig must be 'five' or 'gimbal', got {rig!r}")
    unit_of_view = np.asarray(unit_of_view, dtype=np.int64).reshape(-1)
    if units.shape[0] != len(samples) or len(unit_of_view) != len(candidates):
        raise ValueError(f"units is {units.shape} for {len(samples)} samples; unit_of_view has {len(unit_of_view)} "
                         f"entries for {len(candidates)} views")
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    if stations_seeing is None:
        stations_seeing = observing_stations(units, candidates.station, unit_of_view)
    constrained = stations_seeing >= max(int(min_observers), 1)
    res = greedy_removal(units, samples.prior, omega, constrained)
    removal_kept = int(res.keep.sum())
    timings["removal"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_swaps = n_drops = 0
    if improve:
        a = sparse.csc_matrix(units)
        cover0 = np.asarray(a.sum(axis=1)).ravel()
        g0 = np.asarray(a.T @ prior_changeability(samples.prior, cover0, omega)).ravel()  # Eq. 7
        keep, n_swaps, n_drops = improve_removal(a, res.keep, g0, constrained)
        res = RemovalResult(keep, np.asarray(a[:, keep].sum(axis=1)).ravel().astype(np.float64), res.pops, res.reverts)
    timings["improvement"] = time.perf_counter() - t0
    if refine is not None:
        t0 = time.perf_counter()
        keep = np.asarray(refine(res.keep.copy()), bool)
        if not np.array_equal(keep, res.keep):
            a = sparse.csc_matrix(units)
            res = RemovalResult(keep, np.asarray(a[:, keep].sum(axis=1)).ravel().astype(np.float64), res.pops, res.reverts)
        timings["coverage_check"] = time.perf_counter() - t0
    chosen = np.flatnonzero(res.keep[unit_of_view])

    t0 = time.perf_counter()
    stop_unit, stop_of_view = np.unique(unit_of_view[chosen], return_inverse=True)
    stop_of_view = stop_of_view.reshape(-1)
    first = np.zeros(len(stop_unit), np.int64)
    first[stop_of_view[::-1]] = chosen[::-1]
    stop_pos = candidates.positions[first]
    tour = closed_tour(stop_pos, home, tsp_time_limit_s, tsp_search)
    rank = np.empty(len(stop_unit), np.int64)
    rank[tour.order] = np.arange(len(stop_unit))
    view_stop = rank[stop_of_view]
    seq = np.lexsort((candidates.orientation[chosen], view_stop))
    chosen = chosen[seq]
    timings["tour"] = time.perf_counter() - t0

    cand_cover = np.asarray(units.sum(axis=1)).ravel()
    observable = cand_cover > 0
    cov = res.cover
    stats = {
        "samples": int(len(samples)),
        "observable": int(observable.sum()),
        "covered": int((cov > 0).sum()),
        "coverage_of_observable": float((cov[observable] > 0).mean()) if observable.any() else 1.0,
        "constrained": int(constrained.sum()),
        "coverage_of_constrained": float((cov[constrained] > 0).mean()) if constrained.any() else 1.0,
        "prior_weighted_coverage": float((samples.prior * (cov > 0))[observable].sum()
                                         / max(samples.prior[observable].sum(), 1e-12)) if observable.any() else 1.0,
        "min_observers": int(min_observers),
        "mean_views_per_sample_candidates": float(cand_cover[observable].mean()) if observable.any() else 0.0,
        "mean_views_per_sample_chosen": float(cov[observable].mean()) if observable.any() else 0.0,
        "units_candidates": int(units.shape[1]),
        "units_kept": int(res.keep.sum()),
        "units_kept_removal": removal_kept,
        "swaps": int(n_swaps),
        "drops": int(n_drops),
        "queue_pops": int(res.pops),
        "reverts": int(res.reverts),
    }
    return PriorPath(
        views=candidates.subset(chosen),
        stop=view_stop[seq],
        stop_positions=stop_pos[tour.order],
        home=np.asarray(home, dtype=np.float64).reshape(3),
        length=tour.length,
        samples=samples,
        vis=sparse.csr_matrix((len(samples), len(chosen)), dtype=bool),
        rig=rig,
        candidates=len(candidates),
        timings=timings,
        stats=stats,
        candidate_index=chosen,
        constrained=constrained,
    )


def _fine_stats(path: PriorPath, samples: Samples, fine: FineCoverage, n_removal: int) -> None:
    """Coverage figures of a coarse-to-fine plan over all samples (``planning.coverage``).
    'observable' here counts the samples the chosen views observe plus the constrained ones
    (the check did not cast rays for the others)."""
    cov = np.diff(path.vis.indptr)
    covered = cov > 0
    con = fine.constrained
    observable = covered | con
    q = samples.prior
    path.samples = samples
    path.constrained = con
    path.stats.update({
        "samples": int(len(samples)),
        "removal_samples": int(n_removal),
        "observable": int(observable.sum()),
        "covered": int(covered.sum()),
        "coverage_of_observable": float(covered[observable].mean()) if observable.any() else 1.0,
        "constrained": int(con.sum()),
        "coverage_of_constrained": float(covered[con].mean()) if con.any() else 1.0,
        "prior_weighted_coverage": float(q[covered].sum() / max(q[observable].sum(), 1e-12)) if observable.any() else 1.0,
        "mean_views_per_sample_chosen": float(cov[observable].mean()) if observable.any() else 0.0,
        "uncovered_after_removal": fine.uncovered,
        "checked_after_removal": fine.checked,
        "units_added_by_check": fine.added,
        "units_dropped_by_check": fine.dropped,
    })


def ground_below(mesh: Mesh, xy: np.ndarray) -> np.ndarray:
    """``(K,)`` z of the highest mesh surface below each xy ``(K, 2)`` (NaN where none)."""
    import open3d as o3d

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    z0 = float(mesh.vertices[:, 2].max()) + 10.0
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2] = xy
    rays[:, 2] = z0
    rays[:, 5] = -1.0
    t = mesh.raycasting_scene().cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.where(np.isfinite(t), z0 - t, np.nan)


def default_home(mesh: Mesh, spacing: float = 4.0) -> np.ndarray:
    """Take-off point: the open-sky terrain point nearest the scene's xy centre (terrain
    sampled at ``spacing`` m; a point is open sky when a vertical ray up from it hits
    nothing). Falls back to the centre on the lowest surface when the scene has no terrain."""
    import open3d as o3d

    from planning.config import LABEL_ID

    c = mesh.bounds[:, :2].mean(axis=0)
    terrain = np.flatnonzero(mesh.face_labels == LABEL_ID["terrain"])
    normals = mesh.face_normals[terrain]
    terrain = terrain[normals[:, 2] > 0.5]
    if len(terrain):
        pts, _ = sample_triangles(mesh.triangles[terrain], spacing, seed=0)
        if len(pts) == 0:
            pts = mesh.triangles[terrain].mean(axis=1)
        pts = pts[np.argsort(np.linalg.norm(pts[:, :2] - c, axis=1))[:5000]]
        rays = np.zeros((len(pts), 6), np.float32)
        rays[:, :3] = pts + [0.0, 0.0, 0.05]
        rays[:, 5] = 1.0
        hit = mesh.raycasting_scene().test_occlusions(o3d.core.Tensor(rays)).numpy()
        free = np.flatnonzero(~hit)
        if len(free):
            return pts[free[0]].astype(np.float64)
    z = ground_below(mesh, c[None])[0]
    return np.array([c[0], c[1], float(z) if np.isfinite(z) else float(mesh.bounds[0, 2])])


def plan_prior_path(mesh: Mesh, planning: PlanningConfig, camera: CameraConfig, rig: RigConfig,
                    home: np.ndarray | None = None, pad_limit: float | None = None,
                    on_stage: Callable[[str], None] | None = None, visibility_method: str = "culled",
                    improve: bool | None = None) -> PriorPath:
    """All stages from a T1 mesh: priors, samples, candidate views, visibility, removal, tour.

    ``on_stage(name)`` is called as each stage starts (progress display). ``visibility_method``
    (``planning.visibility.METHODS``): 'culled' (default) and 'exact' give the same matrix
    ('culled' with tighter footprints and a direction table for the frustum test), 'fast' adds
    probe-station occlusion (about 99.8 % identical entries, see docs/planning.md). ``improve``:
    run the local improvement (step 6); None reads ``planning.local_improvement`` (off when the
    config has no such key: see the module docstring for why it is not yet the default)."""
    timings: dict[str, float] = {}

    def stage(name: str) -> float:
        if on_stage is not None:
            on_stage(name)
        return time.perf_counter()

    top = float(mesh.bounds[1, 2])
    if planning.safe_height_m <= top:
        raise ValueError(f"safe height {planning.safe_height_m} m is not above the scene's highest point ({top:.1f} m)")
    if visibility_method not in METHODS:
        raise ValueError(f"visibility_method must be one of {METHODS}, got {visibility_method!r}")
    t = stage("priors")
    prior = face_priors(mesh, planning.priors)
    timings["priors"] = time.perf_counter() - t

    t = stage("samples")
    samples = sample_mesh(mesh, prior, planning.sample_spacing_m, seed=planning.seed)
    if len(samples) == 0:
        raise ValueError("the scene has no upward-facing surface to sample")

    # coarse-to-fine (planning.coverage): the removal runs on a thinned subset of the samples
    coarse_m = getattr(planning, "removal_spacing_m", None)
    coarse = coarse_m is not None and float(coarse_m) > float(planning.sample_spacing_m)
    if coarse:
        kept, rep = thin_samples(samples.points, samples.normals, float(coarse_m))
        rs = samples.subset(kept)
    else:
        rs = samples
    timings["samples"] = time.perf_counter() - t

    t = stage("candidates")
    pos, l_pad = candidate_positions(samples.points, planning.safe_height_m, planning.prior_radius_m, rig.tilt_deg,
                                     seed=planning.seed, pad_limit=pad_limit)
    candidates = views_at(pos, rig.tilt_deg)
    timings["candidates"] = time.perf_counter() - t

    t = stage("visibility")
    scene = mesh.raycasting_scene()
    params = VisibilityParams.from_config(planning)

    def visibility(pts: np.ndarray, nrm: np.ndarray, views: ViewSet) -> tuple[sparse.csc_matrix, np.ndarray]:
        return position_visibility(pts, nrm, views, camera, params, scene, method=visibility_method)

    def removal_units(mask: sparse.spmatrix, table: np.ndarray) -> sparse.csc_matrix:
        # five: one column per position = station (views_at gives each station its own
        # position); gimbal: one per view, straight from the position masks
        return slot_counts(mask) if rig.kind == "five" else view_matrix(mask, table, len(candidates))

    mask, table = visibility(rs.points, rs.normals, candidates)
    units = removal_units(mask, table)
    if rig.kind == "five":
        unit_of_view = np.empty(len(candidates), np.int64)
        valid = table >= 0
        unit_of_view[table[valid]] = np.nonzero(valid)[0]
    else:
        unit_of_view = np.arange(len(candidates))
    timings["visibility"] = time.perf_counter() - t
    # one mask entry per (sample, position): where each position is one station, a sample's
    # observing stations are its mask entries
    slot_station = candidates.station[np.where(table >= 0, table, table[:, :1])]
    one_station = bool((slot_station == slot_station[:, :1]).all()) and len(np.unique(slot_station[:, 0])) == len(table)
    seeing = np.bincount(mask.indices, minlength=len(rs)) if one_station else None
    fine: list[FineCoverage] = []
    if coarse:
        rep_seeing = seeing if seeing is not None else observing_stations(units, candidates.station, unit_of_view)
        station_xyz = candidates.positions[np.where(table >= 0, table, table[:, :1])[:, 0]]

        def check_fine(keep: np.ndarray) -> np.ndarray:
            stage("coverage check")
            keep, result = check_coverage(
                keep, unit_of_view, samples, rep, rep_seeing[rep], sparse.csr_matrix(mask), station_xyz,
                planning.min_observers, planning.omega,
                visibility=lambda idx, views: visibility(samples.points[idx], samples.normals[idx],
                                                         candidates if views is None else candidates.subset(views)),
                removal_units=removal_units, per_view=view_matrix,
                occluded=lambda p, n, c: occluded(scene, p, n, c))
            fine.append(result)
            return keep
    if home is None:
        home = default_home(mesh)
    stage("removal")
    path = select_and_tour(rs, candidates, units, unit_of_view, rig.kind, np.asarray(home, dtype=np.float64),
                           planning.omega, planning.tsp_time_limit_s, planning.min_observers,
                           bool(getattr(planning, "local_improvement", False)) if improve is None else bool(improve),
                           stations_seeing=seeing, tsp_search=getattr(planning, "tsp_search", "descent"),
                           refine=check_fine if coarse else None)
    timings.update(path.timings)
    t = time.perf_counter()
    index = path.candidate_index
    if coarse:
        path.vis = fine[-1].chosen_vis(index)
        _fine_stats(path, samples, fine[-1], len(rs))
    elif rig.kind == "five":
        path.vis = expand_slots(mask, table, index)
    else:
        path.vis = sparse.csr_matrix(sparse.csc_matrix(units)[:, index]).astype(bool)
    timings["chosen_visibility"] = time.perf_counter() - t
    timings["total"] = float(sum(timings.values()))
    path.timings = timings
    path.l_pad = l_pad
    path.stats["visible_pairs"] = int(units.nnz)
    path.units = units
    return path
