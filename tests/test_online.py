"""Online planner (Algorithms 1-2) on a tiny T1 with a synthetic target (a box hull)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from planning.config import CameraConfig, PlanningConfig, RigConfig


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from conftest import write_box_bundle
    from planning.prior_path import plan_prior_path
    from planning.scene import load_bundle

    root = write_box_bundle(tmp_path_factory.mktemp("online") / "b", [(0, 0, 20, 20, 30), (50, 40, 20, 15, 40)], size=240.0)
    bundle = load_bundle(root)
    cfg = PlanningConfig(sample_spacing_m=4.0, removal_spacing_m=None)  # the full-resolution prior path
    cam = CameraConfig(width=320, height=240)
    out = {}
    for kind in ("five", "gimbal"):
        rig = RigConfig(kind=kind)
        out[kind] = (plan_prior_path(bundle.t1, cfg, cam, rig), rig)
    return bundle, cfg, cam, out


def _box_target(center=(-50.0, 50.0), size=(22.0, 22.0, 25.0), tid=1):
    import trimesh

    from planning.online import TargetArrays

    b = trimesh.creation.box(size)
    b.apply_translation((center[0], center[1], size[2] / 2))
    return TargetArrays(points=b.vertices, hull_vertices=b.vertices, id=tid)


def _planner(world, kind="gimbal", **opt):
    from planning.online import OnlineOptions, OnlinePlanner

    bundle, cfg, cam, paths = world
    path, rig = paths[kind]
    return OnlinePlanner(path, bundle.t1.raycasting_scene(), cfg, cam, rig, OnlineOptions(**opt))


def _fly(planner, target, detect_after=1, limit=400):
    """Mission loop: the target is 'detected' after ``detect_after`` stops and handed to
    the planner until it reports it done."""
    flown, events = [], []
    done = False
    while len(flown) < limit:
        v = planner.next_view()
        events += planner.pop_events()
        if v is None:
            break
        flown.append(v)
        hand = target if (len(flown) >= detect_after and not done) else None
        ev = planner.observe(v, hand)
        events += ev
        if ev:
            done = True
            planner.set_target(None)
    return flown, events


def test_prior_only_flies_tour_and_sees_every_sample(world):
    p = _planner(world, bridge_spacing_m=None)
    flown, events = _fly(p, None, detect_after=10**9)
    assert not events
    assert all(v.mode == "prior" for v in flown)
    stops = [v.stop for v in flown]
    assert stops == sorted(stops)  # tour order, some erased (they saw nothing new)
    assert len(set(stops)) == len(stops)
    assert p.prior_seen_fraction == 1.0


def test_explores_target_until_all_samples_seen_then_final_tsp(world):
    p = _planner(world, "gimbal", bridge_spacing_m=None)
    target = _box_target()
    flown, events = _fly(p, target, detect_after=2)
    assert len(events) == 1 and events[0].reason == "all_seen" and events[0].seen_fraction == 1.0
    modes = [v.mode for v in flown]
    first_explore = modes.index("explore")
    last_explore = len(modes) - 1 - modes[::-1].index("explore")
    assert first_explore == 2
    assert all(m == "explore" for m in modes[first_explore:last_explore + 1])
    assert all(m == "final" for m in modes[last_explore + 1:])  # resumed prior views, re-toured
    assert any(v.source == "realtime" for v in flown if v.mode == "explore")
    assert p.prior_seen_fraction == 1.0
    assert p.explored[0]["seen_fraction"] == 1.0


def test_eq10_filter_gain_and_k_nearest_rule(world):
    from planning.changeability import realtime_gain  # noqa: F401  (same reading of Eqs. 8-9)

    p = _planner(world, "five", bridge_spacing_m=None, prior_gain_pool=10**6, prior_gain_stride=1, require_unseen=False)
    target = _box_target()
    v = p.next_view()
    p.observe(v, target)
    t = p.target
    cand, gains = p._top_k_candidates()
    assert len(cand) == p.cfg.top_k
    # Eq. 10: every candidate sees a target sample
    assert all(t.cols[s].nnz > 0 for s in cand)
    # the gains are Eqs. 8-9 summed over S_rt u S_prior
    for s, g in zip(cand, gains):
        idx = t.cols[s].indices
        cnt = t.cols[s].data
        gt = float(np.dot(cnt, p.cfg.omega - p.cfg.gamma * t.n[idx]))
        p._prior_rows([int(s)])
        pi, pc = p.stop_rows[int(s)]
        gp = float(np.dot(pc, p.cfg.omega * p.q_prior[pi] - p.cfg.gamma * p.n_prior[pi]))
        assert g == pytest.approx(gt + gp, rel=1e-6, abs=1e-6)
    # top K: no Eq.-10 candidate outside it has a larger gain (checked on target term bound)
    assert np.all(np.diff(gains) <= 1e-9)
    nxt = p.next_view()
    d = [np.linalg.norm(p.stop_pos[s] - v.position) for s in cand]
    assert nxt.stop == int(cand[int(np.argmin(d))])  # the one nearest the current view


def test_five_rig_stop_captures_five_views(world):
    p = _planner(world, "five", bridge_spacing_m=None)
    v = p.next_view()
    p.observe(v, _box_target())
    saved = p.to_dict()                      # the controller keeps the last journalled state
    frozen = json.loads(json.dumps(saved))
    flown, events = _fly(p, _box_target(), detect_after=1)
    assert events and events[0].seen_fraction == 1.0
    assert all(v.n_views == 5 for v in flown)
    assert p.explored and saved == frozen    # a saved state shares no list with the planner


def test_bridges_give_overlapping_pairs(world):
    p = _planner(world, "five", bridge_spacing_m=40.0)
    flown, _ = _fly(p, None, detect_after=10**9)
    pos = np.array([v.position for v in flown])
    legs = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    assert legs.max() <= 40.0 + 1e-6
    assert sum(v.mode == "bridge" for v in flown) > 0
    assert all(v.n_views == 1 for v in flown if v.mode == "bridge")


def test_state_round_trip_mid_exploration(world):
    from planning.online import OnlinePlanner

    bundle, cfg, cam, paths = world
    path, rig = paths["gimbal"]
    p = _planner(world, "gimbal", bridge_spacing_m=None)
    target = _box_target(size=(40.0, 30.0, 25.0))
    for _ in range(2):
        v = p.next_view()
        p.observe(v, target)
    assert p.target is not None and v.mode == "explore"
    state = json.loads(json.dumps(p.to_dict()))
    q = OnlinePlanner.from_dict(state, path, bundle.t1.raycasting_scene(), cfg, cam, rig, p.opt)
    assert q.visited == p.visited and q.pending == p.pending
    assert np.array_equal(q.n_prior, p.n_prior)
    assert np.array_equal(q.target.n, p.target.n)
    a, b = p.next_view(), q.next_view()
    assert a.stop == b.stop and np.allclose(a.position, b.position, atol=1e-3)
    with pytest.raises(ValueError, match="different prior path"):
        OnlinePlanner.from_dict({**state, "n_prior_stops": 999}, path, bundle.t1.raycasting_scene(), cfg, cam, rig)


def test_bad_target_is_a_clear_error():
    from planning.online import TargetArrays

    with pytest.raises(ValueError, match="at least 4"):
        TargetArrays(points=np.zeros((2, 3)), hull_vertices=np.zeros((2, 3)))


def test_a_prior_stop_is_flown_only_for_samples_the_prior_path_must_cover(world):
    """Algorithm 1's 'unseen samples' are the prior path's hard coverage constraint
    (``PriorPath.constrained``, min_observers): a stop whose constrained samples were all seen
    is erased even if it would glimpse some unconstrained sample first."""
    import dataclasses

    from planning.online import OnlineOptions, OnlinePlanner

    bundle, cfg, cam, paths = world
    path, rig = paths["five"]
    # constrain only the western half: eastern stops have nothing they must see
    west = dataclasses.replace(path, constrained=path.samples.points[:, 0] < 0.0)
    flown = {}
    for only in (True, False):
        p = OnlinePlanner(west, bundle.t1.raycasting_scene(), cfg, cam, rig,
                          OnlineOptions(bridge_spacing_m=None, unseen_constrained_only=only))
        stops, _ = _fly(p, None, detect_after=10**9)
        flown[only] = {v.stop for v in stops}
        assert p.prior_seen_fraction == 1.0  # every sample the rule keeps flying for was seen
        if only:
            seen_all = p.prior_seen_fraction_all
    assert flown[True] < flown[False]  # a strict subset: fewer stops, none new
    assert seen_all < 1.0  # what it skipped: unconstrained samples only the erased stops saw
    assert p.prior_seen_fraction_all == 1.0  # the old rule (any unseen sample) saw them all


def test_an_abandoned_target_ends_its_exploration_and_the_flight_goes_on(world):
    """``abandon_target`` (the mission's mid-flight refutation): the target ends with reason
    'refuted' after the explore stops spent on it, and the remaining prior path is flown."""
    p = _planner(world, "gimbal", bridge_spacing_m=None)
    assert p.abandon_target() == [] and p.target_views == 0  # no target: nothing to end
    target = _box_target()
    flown, spent = [], 0
    while len(flown) < 400:
        v = p.next_view()
        if v is None:
            break
        flown.append(v)
        p.observe(v, target if spent < 1 else None)
        if p.target is not None and v.mode == "explore":
            spent = p.target_views
            (ev,) = p.abandon_target("refuted")
            assert ev.reason == "refuted" and ev.views == 1 and ev.seen_fraction < 1.0
            assert p.target is None
    modes = [v.mode for v in flown]
    assert modes.count("explore") == 1
    assert p.explored[0]["reason"] == "refuted"
    assert modes[-1] == "final" and p.prior_seen_fraction == 1.0


def _crowd_last_stop(p, target):
    """Fly one stop, hand the target, then put a visited stop 2 m from the nearest top-K
    candidate (the drone there): that candidate's capture would have no partner at >= 6 m."""
    v = p.next_view()
    p.observe(v, target)
    cand, _ = p._top_k_candidates()
    d = np.linalg.norm(np.array([p.stop_pos[s] for s in cand]) - p.position, axis=1)
    c0 = int(cand[int(np.argmin(d))])
    here = p.stop_pos[c0] + np.array([2.0, 0.0, 0.0])
    s = p._add_stop(here, p.stop_rot[c0], p.stop_ori[c0], "realtime", -1)
    p.visited.append(s)
    p.visited_set.add(s)
    p.position = here.copy()
    return c0, cand


def test_the_explore_stop_has_a_stereo_partner_when_the_top_k_allows(world):
    target = _box_target()
    paper = _planner(world, "five", bridge_spacing_m=None)
    c0, _ = _crowd_last_stop(paper, target)
    assert paper.next_view().stop == c0  # the paper's rule: the nearest, 2 m away

    p = _planner(world, "five", bridge_spacing_m=None, pair_baseline_m=(6.0, 80.0), pair_history=1)
    c0, cand = _crowd_last_stop(p, target)
    nxt = p.next_view()
    assert nxt.mode == "explore" and nxt.stop != c0
    d = np.linalg.norm(np.array([p.stop_pos[s] for s in cand]) - p.position, axis=1)
    assert 6.0 <= np.linalg.norm(nxt.position - p.position) <= 80.0
    # the nearest of those with a partner
    ok = (d >= 6.0) & (d <= 80.0)
    assert nxt.stop == int(cand[np.flatnonzero(ok)[np.argmin(d[ok])]])


def test_the_mission_passes_the_perception_pair_rule_to_the_planner():
    from mission.config import RevisitConfig
    from planning.online import OnlineOptions

    cfg = RevisitConfig()
    opts = cfg.planner_options()
    assert opts.pair_baseline_m == (6.0, 80.0)
    assert opts.pair_history == 10  # 48 captures of a five-camera rig
    assert opts.pad_limit_m == cfg.view_pad_limit
    kept = cfg.planner_options(OnlineOptions(pair_baseline_m=(1.0, 2.0), pad_limit_m=5.0))
    assert kept.pair_baseline_m == (1.0, 2.0) and kept.pad_limit_m == 5.0


def test_a_far_target_gets_a_bridged_leg_so_its_first_capture_has_a_partner(world):
    def first_explore(pair):
        p = _planner(world, "five", bridge_spacing_m=40.0, pair_baseline_m=pair, pair_history=10)
        flown, events = _fly(p, _box_target(), detect_after=1)
        i = next(k for k, v in enumerate(flown) if v.mode == "explore")
        return flown, i, events

    flown, i, _ = first_explore(None)  # the paper's rule: straight there
    assert flown[i - 1].mode != "bridge"
    assert np.linalg.norm(flown[i].position - flown[i - 1].position) > 80.0

    flown, i, events = first_explore((6.0, 80.0))
    assert flown[i - 1].mode == "bridge" and flown[i - 1].n_views == 1
    assert 6.0 <= np.linalg.norm(flown[i].position - flown[i - 1].position) <= 40.0 + 1e-6
    assert events and events[0].seen_fraction == 1.0  # the target is still explored to the end
    assert events[0].views == sum(v.mode == "explore" for v in flown)  # the bridged stop counted as explore


def test_state_round_trip_on_a_bridged_explore_leg(world):
    """A planner restored in the middle of the bridges to a far target flies the rest of
    them, then the stop over the target as an exploration stop."""
    from planning.online import OnlinePlanner

    bundle, cfg, cam, paths = world
    path, rig = paths["five"]
    p = _planner(world, "five", bridge_spacing_m=40.0, pair_baseline_m=(6.0, 80.0), pair_history=10)
    target = _box_target()
    v = p.next_view()
    p.observe(v, target)
    v = p.next_view()
    assert v.mode == "bridge"
    p.observe(v, target)
    state = json.loads(json.dumps(p.to_dict()))
    assert state["leg_target"] == target.id
    q = OnlinePlanner.from_dict(state, path, bundle.t1.raycasting_scene(), cfg, cam, rig, p.opt)
    for _ in range(10):
        a, b = p.next_view(), q.next_view()
        assert a.stop == b.stop and a.mode == b.mode and np.allclose(a.position, b.position, atol=1e-3)
        if a.mode == "explore":
            break
        p.observe(a, target)
        q.observe(b, target)
    assert a.mode == "explore"


def test_the_bridges_to_a_target_are_dropped_when_it_ends_on_the_way(world):
    p = _planner(world, "five", bridge_spacing_m=40.0, pair_baseline_m=(6.0, 80.0), pair_history=10)
    target = _box_target()
    v = p.next_view()
    p.observe(v, target)
    v = p.next_view()
    assert v.mode == "bridge" and p._leg and p._leg_goal is not None
    goal, old_leg = p._leg_goal, list(p._leg)
    p.observe(v, target)
    assert p.abandon_target()  # refuted on the way
    nxt = p.next_view()
    assert nxt.mode != "explore" and nxt.stop != goal and nxt.stop not in old_leg
    assert p._leg_target is None and not set(old_leg) & set(p._leg)


def test_exploration_views_stand_over_the_site_unless_told_otherwise(world):
    """A change at the site's edge: with ``explore_site_margin_m`` 0 every real-time view
    stands over the plan hull of T1's samples; with null (the paper's padded hull alone)
    the same flight puts some of them beyond the edge."""
    import shapely

    from planning.online import OnlineOptions, OnlinePlanner

    bundle, cfg, cam, paths = world
    path, rig = paths["five"]
    site = shapely.convex_hull(shapely.multipoints(path.samples.points[:, :2]))
    outside = {}
    for margin in (0.0, None):
        c = cfg.model_copy(update={"explore_site_margin_m": margin})
        p = OnlinePlanner(path, bundle.t1.raycasting_scene(), c, cam, rig, OnlineOptions(bridge_spacing_m=None))
        flown, events = _fly(p, _box_target(center=(-100.0, 0.0)), detect_after=1)
        assert events and events[0].reason == "all_seen"
        rt = np.array([v.position[:2] for v in flown if v.source == "realtime"])
        assert len(rt)
        d = shapely.distance(site, shapely.points(rt)) * ~shapely.contains_xy(site, rt[:, 0], rt[:, 1])
        outside[margin] = float(d.max())
    assert outside[0.0] <= 1e-6
    assert outside[None] > 5.0
