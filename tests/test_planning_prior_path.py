import numpy as np
import pytest
from scipy import sparse

from mission.config import load_config
from planning.changeability import (changeability_sv, coverage, prior_changeability, prior_importance, realtime_gain,
                                    redundancy, visited_count)
from planning.prior_path import greedy_removal, plan_prior_path
from planning.scene import load_bundle
from planning.tour import closed_tour, open_path
from planning.visibility import VisibilityParams, visibility_matrix


def test_changeability_equations():
    # samples x views: v0 sees s0, s1; v1 sees s1, s2; v2 sees s2
    vis = sparse.csr_matrix(np.array([[1, 0, 0], [1, 1, 0], [0, 1, 1]], bool))
    q = np.array([0.1, 0.2, 1.0])
    assert np.array_equal(coverage(vis), [1, 2, 2])
    f = prior_changeability(q, coverage(vis), omega=3.0)  # Eq. 6
    assert np.allclose(f, [0.3, 0.3, 1.5])
    assert np.allclose(prior_importance(vis, f), [0.6, 1.8, 1.5])  # Eq. 7
    assert np.allclose(redundancy(vis, q), [-0.6, -1.8, -1.5])
    assert np.allclose(changeability_sv(q, [1, 1, 0], visited=False), [0.3, 0.6, 0.0])  # Eq. 4
    assert np.allclose(changeability_sv(q, [1, 1, 0], visited=True, gamma=2.0), [-2, -2, 0])
    # Eqs. 8-9 as read: v0 visited; the gain of v1 counts s1 (seen once) and s2 (never)
    n = visited_count(vis, [0])
    assert np.array_equal(n, [1, 1, 0])
    g = realtime_gain(vis, q, n, omega=3.0, gamma=2.0)
    assert np.allclose(g, [(0.3 - 2) + (0.6 - 2), (0.6 - 2) + 3.0, 3.0])
    assert g[2] > g[1] > g[0]  # the never-seen sample ranks v2 first, the visited view v0 last
    with pytest.raises(ValueError, match="one entry per sample"):
        realtime_gain(vis, q[:2], n[:2])


def test_greedy_removal_keeps_coverage_and_drops_redundant_views():
    # A {0,1}, B {1,2}, C {2,3}, D {0,1,2,3}; sample 4 unobservable
    a = np.zeros((5, 4), bool)
    a[[0, 1], 0] = a[[1, 2], 1] = a[[2, 3], 2] = True
    a[:4, 3] = True
    res = greedy_removal(sparse.csr_matrix(a), np.full(5, 0.05), omega=3.0)
    assert res.keep.tolist() == [False, False, False, True]
    assert np.array_equal(res.cover, [1, 1, 1, 1, 0])
    assert res.reverts == 1
    # a view that alone sees a sample is never removed
    b = np.array([[1, 1], [0, 1]], bool)
    assert greedy_removal(sparse.csr_matrix(b), np.ones(2)).keep.tolist() == [False, True]


@pytest.mark.parametrize("rig", ["five", "gimbal"])
def test_prior_path_keeps_full_coverage_and_removes_views(box_bundle, rig):
    cfg = load_config()
    cfg.rig.kind = rig
    cfg.planning.sample_spacing_m = 4.0
    cfg.planning.removal_spacing_m = None  # the full-resolution removal (coarse-to-fine: test_planning_coverage.py)
    cfg.planning.min_observers = 1  # the strict rule: every observable sample stays covered
    m = load_bundle(box_bundle).t1
    path = plan_prior_path(m, cfg.planning, cfg.camera, cfg.rig)
    st = path.stats
    assert 0 < len(path.views) < path.candidates / 5
    assert st["observable"] > 0.9 * st["samples"]
    assert st["covered"] == st["observable"] and st["coverage_of_observable"] == 1.0
    # independent check: recompute the chosen views' visibility from scratch
    vis = visibility_matrix(path.samples.points, path.samples.normals, path.views, cfg.camera,
                            VisibilityParams.from_config(cfg.planning), m.raycasting_scene())
    assert (coverage(vis) > 0).sum() == st["observable"]
    assert (vis != path.vis).nnz == 0
    # the tour visits every stop exactly once; stops in flying order
    assert np.all(np.diff(path.stop) >= 0) and path.stop.max() + 1 == len(path.stop_positions)
    if rig == "five":
        assert len(path.views) == 5 * len(path.stop_positions)
        assert len(np.unique(path.views.station)) == len(path.stop_positions)
    else:
        assert len(path.views) == len(path.stop_positions)
    route = np.vstack([path.home, path.stop_positions, path.home])
    assert path.length == pytest.approx(np.linalg.norm(np.diff(route, axis=0), axis=1).sum())
    assert set(path.timings) >= {"priors", "samples", "candidates", "visibility", "removal", "tour", "total"}


def test_tour_visits_every_stop_once():
    rng = np.random.default_rng(2)
    ang = rng.permutation(np.linspace(0, 2 * np.pi, 40, endpoint=False))
    pts = np.c_[100 * np.cos(ang), 100 * np.sin(ang), np.full(40, 120.0)]
    home = np.array([100.0, 0.0, 120.0])
    t = closed_tour(pts, home, time_limit_s=0.3)
    assert sorted(t.order.tolist()) == list(range(40))
    assert t.length < 2 * np.pi * 100 * 1.01  # the circle, not a zig-zag
    # open path from one end of a line: visits in order, no return leg
    line = np.c_[rng.permutation(np.arange(1, 21)) * 10.0, np.zeros(20), np.zeros(20)]
    p = open_path(line, np.zeros(3), None, time_limit_s=0.2)
    assert np.array_equal(line[p.order, 0], np.arange(1, 21) * 10.0)
    assert p.length == pytest.approx(200.0)
    q = open_path(line, np.zeros(3), np.zeros(3), time_limit_s=0.2)
    assert sorted(q.order.tolist()) == list(range(20)) and q.length == pytest.approx(400.0)
    assert closed_tour(np.zeros((0, 3)), home).length == 0.0
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        closed_tour(np.zeros((3, 2)), home)


def test_descent_tour_is_a_two_opt_local_optimum_and_repeats_exactly():
    """The default search stops at a local optimum: no 2-opt move shortens the tour, and the
    same stops give the same order again (the rehearsal's path does not depend on the clock)."""
    rng = np.random.default_rng(5)
    pts = np.c_[rng.uniform(0, 600, (120, 2)), np.full(120, 120.0)]
    home = np.array([0.0, 0.0, 0.0])
    a = closed_tour(pts, home)
    b = closed_tour(pts, home)
    assert np.array_equal(a.order, b.order) and a.length == b.length
    route = np.vstack([home, pts[a.order], home])
    d = lambda i, j: np.linalg.norm(route[i] - route[j])  # noqa: E731
    best = 0.0
    for i in range(len(route) - 3):
        for j in range(i + 2, len(route) - 1):
            best = max(best, d(i, i + 1) + d(j, j + 1) - d(i, j) - d(i + 1, j + 1))
    assert best < 0.02  # centimetre costs: at most rounding left
    g = closed_tour(pts, home, time_limit_s=0.3, search="guided")
    assert sorted(g.order.tolist()) == list(range(120))
    with pytest.raises(ValueError, match="descent, guided"):
        closed_tour(pts, home, search="fast")


def test_default_home_is_open_ground(box_bundle):
    from planning.prior_path import default_home

    m = load_bundle(box_bundle).t1  # a 20 x 20 m building stands on the scene centre
    home = default_home(m)
    assert abs(home[2]) < 1e-3
    assert max(abs(home[0]), abs(home[1])) > 10.0 - 1e-6  # outside the building's footprint
    assert np.hypot(home[0], home[1]) < 20.0  # but next to the centre


def test_greedy_removal_constrains_only_the_given_samples():
    # sample 2 is seen only by view 1; unconstrained, view 1 may go
    a = np.array([[1, 1], [1, 1], [0, 1]], bool)
    strict = greedy_removal(sparse.csr_matrix(a), np.ones(3))
    assert strict.keep.tolist() == [False, True]
    loose = greedy_removal(sparse.csr_matrix(a), np.ones(3), constrained=np.array([True, True, False]))
    assert loose.keep.sum() == 1 and (loose.cover[:2] > 0).all()


@pytest.mark.parametrize("rig", ["five", "gimbal"])
def test_min_observers_relaxes_only_fragile_samples(tmp_path, rig):
    """Samples glimpsed by few candidate stations (a narrow gap between tall buildings) no
    longer pin a station each; every sample that >= min_observers stations see stays covered."""
    from conftest import write_box_bundle

    boxes = [(-30.0, 0.0, 20.0, 40.0, 60.0), (-4.0, 0.0, 20.0, 40.0, 60.0), (30.0, 30.0, 12.0, 12.0, 20.0)]
    m = load_bundle(write_box_bundle(tmp_path / "gap", boxes, size=160.0)).t1
    cfg = load_config()
    cfg.rig.kind = rig
    cfg.planning.sample_spacing_m = 4.0
    cfg.planning.removal_spacing_m = None  # the full-resolution removal (coarse-to-fine: test_planning_coverage.py)
    cfg.planning.min_observers = 1
    strict = plan_prior_path(m, cfg.planning, cfg.camera, cfg.rig, improve=True)
    cfg.planning.min_observers = 5
    loose = plan_prior_path(m, cfg.planning, cfg.camera, cfg.rig, improve=True)
    assert strict.stats["coverage_of_observable"] == 1.0
    assert loose.stats["coverage_of_constrained"] == 1.0
    assert loose.stats["constrained"] <= loose.stats["observable"]
    assert len(loose.stop_positions) <= len(strict.stop_positions)
    assert loose.stats["coverage_of_observable"] >= 0.9
    for p in (strict, loose):  # the local improvement (step 6) never adds units
        assert p.stats["units_kept"] <= p.stats["units_kept_removal"]


def test_observing_stations_counts_distinct_stations():
    from planning.prior_path import observing_stations

    rng = np.random.default_rng(4)
    dense = (rng.random((300, 40)) < 0.2) * rng.integers(1, 6, (300, 40))
    units = sparse.csc_matrix(dense)
    # one station per unit (five-camera rig): distinct stations = nonzero units of the row
    views = np.repeat(np.arange(40), 5)
    assert np.array_equal(observing_stations(units, views, views), (dense > 0).sum(axis=1))
    # units (views) sharing stations: stations 0..9, four views each
    assert np.array_equal(observing_stations(units, np.arange(40) // 4, np.arange(40)),
                          (dense.reshape(300, 10, 4) > 0).any(axis=2).sum(axis=1))
    # a column storing a sample twice still counts one station
    dup = sparse.csc_matrix((np.ones(4), np.array([0, 1, 1, 2]), np.array([0, 3, 4])), shape=(3, 2))
    assert observing_stations(dup, np.arange(2), np.arange(2)).tolist() == [1, 1, 1]
    # a column storing a sample twice still counts the station once
    dup = sparse.csc_matrix((np.ones(5), np.array([0, 0, 1, 2, 0]), np.array([0, 2, 4, 5])), shape=(3, 3))
    assert dup.nnz == 5
    assert list(observing_stations(dup, np.arange(3), np.arange(3))) == [2, 1, 1]


def test_improve_removal_swaps_two_units_for_one_and_keeps_coverage():
    from planning.prior_path import improve_removal

    # kept A {0,1,4}, B {2,3}; removed C {0,1,2,3,4}, D {0,1,2,3}: one 2-for-1 swap -> C
    a = np.zeros((6, 4), bool)
    a[[0, 1, 4], 0] = a[[2, 3], 1] = a[[0, 1, 2, 3, 4], 2] = a[[0, 1, 2, 3], 3] = True
    keep, swaps, drops = improve_removal(sparse.csc_matrix(a), np.array([1, 1, 0, 0], bool), np.zeros(4))
    assert keep.tolist() == [False, False, True, False] and (swaps, drops) == (1, 0)
    # sample 4 only in A: D alone would lose it, so with C absent no swap applies
    keep, swaps, _ = improve_removal(sparse.csc_matrix(a[:, [0, 1, 3]]), np.array([1, 1, 0], bool), np.zeros(3))
    assert keep.tolist() == [True, True, False] and swaps == 0
    # ... unless sample 4 is not constrained
    hard = np.array([1, 1, 1, 1, 0, 1], bool)
    keep, swaps, _ = improve_removal(sparse.csc_matrix(a[:, [0, 1, 3]]), np.array([1, 1, 0], bool), np.zeros(3), hard)
    assert keep.tolist() == [False, False, True] and swaps == 1
    # changeability picks among admissible candidates: the higher g of C and D wins
    keep, _, _ = improve_removal(sparse.csc_matrix(a), np.array([1, 1, 0, 0], bool), np.array([0, 0, 1.0, 2.0]), hard)
    assert keep.tolist() == [False, False, False, True]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_improve_removal_on_random_covers_keeps_constrained_samples(seed):
    """Random count matrices (a five-camera station stores how many of its views see a sample):
    the improved set never uncovers a constrained sample, is no larger than the removal's and
    is irreducible (every kept unit is the only kept observer of some constrained sample)."""
    from planning.changeability import prior_changeability
    from planning.prior_path import improve_removal

    rng = np.random.default_rng(seed)
    n, u = 600, 120
    dense = (rng.random((n, u)) < 0.04) * rng.integers(1, 6, (n, u))
    a = sparse.csc_matrix(dense)
    q = rng.uniform(0.01, 0.08, n)
    hard = (dense > 0).sum(axis=1) >= 2
    res = greedy_removal(a, q, 3.0, hard)
    g = np.asarray(a.T @ prior_changeability(q, np.asarray(a.sum(axis=1)).ravel())).ravel()
    keep, swaps, drops = improve_removal(a, res.keep, g, hard)
    cover = (dense[:, keep] > 0).sum(axis=1)
    assert (cover[hard] > 0).all()
    assert keep.sum() == res.keep.sum() - swaps - drops and swaps + drops > 0
    for j in np.flatnonzero(keep):
        seen = hard & (dense[:, j] > 0)
        assert (cover[seen] == 1).any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_compiled_removal_equals_the_python_reference(seed):
    """planning/removal_kernel.py (numba) keeps the same units, with the same coverage, pops and
    reverts, as the Python loop of greedy_removal: columns long enough for numpy's pairwise
    summation to split (> 128 entries), counts 1-5, bool and int matrices, ties in q."""
    rng = np.random.default_rng(seed)
    n, u = 4000, 150
    dense = (rng.random((n, u)) < 0.08) * rng.integers(1, 6, (n, u))
    q = rng.choice([0.02, 0.05, 0.3], n)
    hard = (dense > 0).sum(axis=1) >= 3
    for a in (sparse.csc_matrix(dense), sparse.csc_matrix(dense > 0)):
        assert np.diff(a.indptr).max() > 300
        ref = greedy_removal(a, q, 3.0, hard, compiled=False)
        got = greedy_removal(a, q, 3.0, hard)
        assert 0 < ref.keep.sum() < u
        assert np.array_equal(got.keep, ref.keep) and np.array_equal(got.cover, ref.cover)
        assert (got.pops, got.reverts) == (ref.pops, ref.reverts)


def test_pairwise_sum_is_numpys():
    from planning.removal_kernel import pairwise_sum

    rng = np.random.default_rng(4)
    for n in (0, 1, 7, 8, 9, 127, 128, 129, 1000, 4099, 70001):
        a = rng.standard_normal(n) * 10.0 ** rng.integers(-8, 8, n)
        assert pairwise_sum(a, n) == a.sum()
