"""Algorithm 1's target tracking: the IoU rule (phi = 0.3), association, queue, done."""

from __future__ import annotations

import json

import numpy as np
import pytest

from perception.extract import ChangeCluster
from perception.track import TargetTracker, convex_hull, hull_iou


OVER = np.array([10.0, 10.0, 120.0])  # the drone over the test areas (120 m up)


def box_points(lo, hi, n=400, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo, hi, (n, 3))


def test_hull_iou_of_boxes():
    a = box_points([0, 0, 0], [10, 10, 10])
    assert hull_iou(a, a) == pytest.approx(1.0)
    half = box_points([5, 0, 0], [15, 10, 10], seed=1)
    assert 0.25 < hull_iou(a, half) < 0.40  # exact value 1/3 for the two boxes
    far = box_points([50, 0, 0], [60, 10, 10])
    assert hull_iou(a, far) == 0.0


def test_convex_hull_faces_point_outward():
    pts = box_points([0, 0, 0], [4, 6, 8])
    V, F, vol = convex_hull(pts)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, tri.mean(1) - V.mean(0)) > 0)
    assert 150 < vol <= 192


def test_partial_view_is_merged_and_fresh_view_replaces():
    tr = TargetTracker(phi=0.3, min_updates=1)
    west = ChangeCluster(box_points([0, 0, 0], [10, 20, 15]), "added")
    t = tr.update([west], OVER)
    assert t is not None and t.kind == "added"
    # the east half of the same building, touching the west half: IoU 0 < phi, associated -> union
    east = ChangeCluster(box_points([10.5, 0, 0], [20, 20, 15], seed=2), "added")
    t = tr.update([east], OVER)
    assert t.points[:, 0].min() < 1 and t.points[:, 0].max() > 19
    assert "union" in t.history[-1]
    # a full, overlapping reconstruction (IoU >= phi) replaces the target
    full = ChangeCluster(box_points([0, 0, 0], [20, 20, 16], seed=3), "added")
    t = tr.update([full], OVER)
    assert "replace" in t.history[-1] and t.points[:, 2].max() > 15.5
    assert len(tr.queue) == 0 and t.id == 1


def test_disjoint_far_cluster_is_queued_not_merged():
    tr = TargetTracker(phi=0.3, min_updates=1)
    near = ChangeCluster(box_points([0, 0, 0], [10, 10, 10]), "added")
    far = ChangeCluster(box_points([100, 0, 0], [110, 10, 10], seed=1), "removed")
    t = tr.update([far, near], np.array([0.0, 0.0, 100.0]))
    assert np.linalg.norm(t.centroid[:2] - [5, 5]) < 1  # the nearest becomes current
    assert len(tr.queue) == 1 and tr.queue[0].kind == "removed"
    assert t.points[:, 0].max() < 11  # not merged with the far one
    # explored: the queued area becomes current, the first is done
    tr.finish_current()
    assert tr.current is not None and tr.current.kind == "removed" and len(tr.done) == 1
    # seeing the explored area again does not bring it back
    t = tr.update([ChangeCluster(box_points([0, 0, 0], [10, 10, 10], seed=5), "added")], OVER)
    assert t.kind == "removed" and not tr.queue
    tr.finish_current()
    assert tr.current is None and len(tr.done) == 2


def test_a_replay_closes_the_area_the_flight_closed_not_whatever_it_has_current():
    """``finish_nearest`` (``revisit replay``): the flight's log says which area it closed by
    its centroid; the replay closes its own area there, current or queued, and nothing when
    it tracks no area near it."""
    tr = TargetTracker(phi=0.3, min_updates=1)
    near = ChangeCluster(box_points([0, 0, 0], [10, 10, 10]), "added")
    far = ChangeCluster(box_points([100, 0, 0], [110, 10, 10], seed=1), "removed")
    mid = ChangeCluster(box_points([200, 0, 0], [210, 10, 10], seed=2), "added")
    tr.update([far, near, mid], np.array([0.0, 0.0, 100.0]))
    cur = tr.current
    assert cur.kind == "added" and cur.centroid[0] < 11 and len(tr.queue) == 2
    # the flight closed the area at x ~ 205: the replay's second queued one; its current stays
    t = tr.finish_nearest([204.0, 6.0, 4.0])
    assert t is not None and t.centroid[0] > 199 and len(tr.done) == 1 and tr.done[0] is t
    assert tr.current is cur and [q.kind for q in tr.queue] == ["removed"]
    # nothing the replay tracks lies near: nothing is closed
    assert tr.finish_nearest([400.0, 0.0, 0.0]) is None
    assert tr.current is cur and len(tr.done) == 1 and len(tr.queue) == 1
    # the current one: closed, and the nearest queued area becomes current
    assert tr.finish_nearest(cur.centroid) is cur
    assert tr.done[-1] is cur and tr.current.kind == "removed" and not tr.queue


def test_new_area_is_confirmed_by_a_second_frame_and_one_offs_are_forgotten():
    tr = TargetTracker(phi=0.3, min_updates=2, tentative_frames=2)
    real = lambda seed: ChangeCluster(box_points([0, 0, 0], [10, 10, 10], seed=seed), "added")
    ghost = ChangeCluster(box_points([60, 0, 0], [70, 10, 10], seed=9), "removed")
    assert tr.update([real(0), ghost], OVER) is None
    assert len(tr.tentative) == 2 and not tr.queue
    t = tr.update([real(1)], OVER)
    assert t is not None and t.kind == "added" and t.updates == 2
    tr.update([], OVER)
    assert not tr.tentative  # the ghost was seen once only
    tr.finish_current()
    assert tr.current is None and len(tr.done) == 1


def test_bad_phi_is_rejected():
    with pytest.raises(ValueError, match="phi"):
        TargetTracker(phi=1.5)


def test_an_explored_area_is_refined_by_a_larger_view_but_never_reopened_or_grown_by_neighbours():
    tr = TargetTracker(phi=0.3, min_updates=1)
    part = ChangeCluster(box_points([0, 0, 0], [12, 20, 15]), "added")
    part.volume = 12 * 20 * 15
    tr.update([part], OVER)
    tr.finish_current()
    assert tr.current is None and len(tr.done) == 1
    # later views see the whole building (IoU 0.6 >= phi, larger): the explored hull grows
    whole = ChangeCluster(box_points([0, 0, 0], [20, 20, 15], seed=4), "added")
    whole.volume = 20 * 20 * 15
    assert tr.update([whole], OVER) is None and not tr.queue
    assert tr.done[0].points[:, 0].max() > 19 and "refine" in tr.done[0].history[-1]
    # a smaller partial view does not shrink it
    tr.update([part], OVER)
    assert tr.done[0].points[:, 0].max() > 19
    # a neighbour of its kind touching it (IoU 0) is neither merged into it nor queued
    beside = ChangeCluster(box_points([21, 0, 0], [40, 20, 10], seed=6), "added")
    beside.volume = 19 * 20 * 10
    tr.update([beside], OVER)
    assert tr.done[0].points[:, 0].max() < 21 and tr.current is None and not tr.queue
    # a demolition touching it is another change area (the opposite kind: cross_kind_gap_m)
    beside.kind = "removed"
    t = tr.update([beside], OVER)
    assert tr.done[0].points[:, 0].max() < 21 and t is not None and t.kind == "removed"


def test_final_targets_drop_small_and_contained_duplicates():
    from perception.track import Target, containment, convex_hull, final_targets

    def target(lo, hi, seed):
        pts = box_points(lo, hi, seed=seed)
        V, F, vol = convex_hull(pts)
        return Target(pts, V, F, "added", seed, vol)

    big = target([0, 0, 0], [20, 20, 15], 1)
    inside = target([2, 2, 0], [10, 12, 10], 2)      # a second track of the same building
    beside = target([25, 0, 0], [40, 20, 10], 3)     # another change next to it
    straddle = target([15, 0, 0], [30, 20, 5], 4)    # a third inside big, a third inside beside
    tiny = target([100, 0, 0], [103, 3, 3], 5)
    assert containment(inside.points, big.points) > 0.95 and containment(big.points, inside.points) < 0.3
    kept = final_targets([inside, big, beside, straddle, tiny], min_volume_m3=100.0)
    assert [t.id for t in kept] == [1, 3, 4]  # order kept; the contained and the tiny one go
    # a facade sliver: 20 m long, 18 m tall, 1 m thick (a 45-degree one too), 360 m^3
    sliver = target([60, 0, 0], [80, 1, 18], 6)
    turned = target([0, 0, 0], [20, 1, 18], 7)
    turned.hull_vertices = turned.hull_vertices @ np.array([[0.7071, 0.7071, 0], [-0.7071, 0.7071, 0], [0, 0, 1]])
    kept = final_targets([big, sliver, turned], min_volume_m3=100.0, min_width_m=4.0)
    assert [t.id for t in kept] == [1]
    assert [t.id for t in final_targets([big, sliver], min_volume_m3=100.0)] == [1, 6]  # off by default


def test_an_explored_partial_track_is_replaced_by_a_view_that_contains_it():
    tr = TargetTracker(phi=0.3, min_updates=1)
    corner = ChangeCluster(box_points([0, 0, 0], [5, 5, 8]), "added")   # a first glimpse
    corner.volume = 200.0
    tr.update([corner], OVER)
    tr.finish_current()
    whole = ChangeCluster(box_points([0, 0, 0], [25, 30, 14], seed=3), "added")  # IoU ~0.02
    whole.volume = 25 * 30 * 14
    tr.update([whole], OVER)
    assert tr.done[0].points[:, 0].max() > 24 and "refine" in tr.done[0].history[-1]
    assert tr.current is None and not tr.queue


def _explored(points, volume, support):
    """A tracker whose one area (an 'added' cluster of ``support`` evidence points, seen
    from overhead) has been explored."""
    tr = TargetTracker(phi=0.3, min_updates=1)
    c = ChangeCluster(points, "added", evidence={"points": support})
    c.volume = volume
    tr.update([c], OVER)
    tr.finish_current()
    return tr


def test_an_explored_area_is_replaced_by_an_overlapping_cluster_with_clearly_more_evidence():
    # first explored from far, oblique views: a hull shifted 10 m east and too low
    tr = _explored(box_points([10, 0, 0], [30, 20, 12]), 20 * 20 * 12, 360)
    # a later pass overhead: the building where it is (IoU with the first hull ~0.3 > 0,
    # under phi once the heights differ, and it holds under half of the first hull)
    near = ChangeCluster(box_points([0, 0, 0], [18, 20, 25], seed=2), "added", evidence={"points": 300})
    near.volume = 18 * 20 * 25
    tr.update([near], OVER)  # not clearly more evidence: the explored hull stays
    assert tr.done[0].points[:, 0].min() > 9
    near.evidence = {"points": 600}
    tr.update([near], OVER)
    assert tr.done[0].points[:, 0].min() < 1 and tr.done[0].points[:, 0].max() < 19
    assert "stronger" in tr.done[0].history[-1] and tr.done[0].support == 600
    assert tr.current is None and not tr.queue  # never re-opened


def test_an_explored_area_is_not_refined_from_far_low_views():
    tr = _explored(box_points([0, 0, 0], [20, 20, 25]), 20 * 20 * 25, 400)
    # seen from 150 m away at 120 m (about 50 deg off nadir): the roof plus a facade strip
    strip = ChangeCluster(box_points([0, 0, 0], [20, 31, 25], seed=5), "added", evidence={"points": 700})
    strip.volume = 20 * 31 * 25
    assert tr.update([strip], np.array([10.0, 160.0, 120.0])) is None and not tr.queue
    assert tr.done[0].points[:, 1].max() < 21  # kept, and absorbed (not queued)
    tr.update([strip], OVER)  # the same cluster seen from above refines it
    assert tr.done[0].points[:, 1].max() > 30


def test_a_partial_view_on_less_evidence_does_not_replace_the_current_target():
    tr = TargetTracker(phi=0.3, min_updates=1)
    whole = ChangeCluster(box_points([0, 0, 0], [20, 20, 15]), "added", evidence={"points": 500})
    whole.volume = 20 * 20 * 15
    tr.update([whole], OVER)
    # the footprint's edge sees a third of it (IoU ~0.3 >= phi) on fewer points: kept
    edge = ChangeCluster(box_points([0, 0, 0], [20, 7, 15], seed=2), "added", evidence={"points": 200})
    edge.volume = 20 * 7 * 15
    t = tr.update([edge], OVER)
    assert t.points[:, 1].max() > 19 and "keep" in t.history[-1] and t.updates == 2
    # the same partial extent on more evidence is the newer reconstruction: it replaces
    edge.evidence = {"points": 800}
    t = tr.update([edge], OVER)
    assert t.points[:, 1].max() < 8 and "replace" in t.history[-1]


def test_views_that_no_longer_see_the_new_roof_do_not_wear_a_raised_building_down():
    # a raised building: the roof at 25 m seen from overhead (T2 points and the old building)
    tr = TargetTracker(phi=0.3, min_updates=1)
    raised = ChangeCluster(box_points([0, 0, 0], [30, 30, 25]), "mixed", evidence={"points": 1400})
    raised.volume = 30 * 30 * 25
    tr.update([raised], OVER)
    # views further off see only the old building inside the diff masks, each cluster above
    # half the volume of the last (IoU >= phi) and on fewer points: none replaces it
    for seed, (top, n) in enumerate([(17.0, 800), (13.0, 700), (10.0, 600)], start=1):
        lower = ChangeCluster(box_points([0, 0, 0], [30, 30, top], seed=seed), "removed", evidence={"points": n})
        lower.volume = 30 * 30 * top
        t = tr.update([lower], OVER)
        assert t.points[:, 2].max() > 24 and "keep" in t.history[-1], t.history
    # a lower hull on more evidence is the newer reconstruction: it replaces (a roof that was
    # a facade's spill, seen for what it is from overhead)
    lower.evidence = {"points": 2000}
    t = tr.update([lower], OVER)
    assert t.points[:, 2].max() < 10.5 and "replace" in t.history[-1]
    # a cluster reaching out of the hull is not a partial view of it: it replaces as before
    wider = ChangeCluster(box_points([0, 0, 0], [36, 30, 10], seed=9), "removed", evidence={"points": 900})
    wider.volume = 36 * 30 * 10
    t = tr.update([wider], OVER)
    assert t.points[:, 0].max() > 35 and "replace" in t.history[-1]
    # a cluster that reproduces the hull on fewer points keeps it and its evidence count
    same = ChangeCluster(box_points([0, 0, 0], [36, 30, 10], seed=10), "removed", evidence={"points": 500})
    same.volume = 36 * 30 * 10
    t = tr.update([same], OVER)
    assert "keep" in t.history[-1] and t.support == 900, t.history
    with pytest.raises(ValueError, match="partial_inside"):
        TargetTracker(partial_inside=1.5)


def _cams(x, n=4):
    return np.array([[x, y, 120.0] for y in np.linspace(-10.0, 20.0, n)])


@pytest.mark.parametrize("side, dropped", [("west", True), ("east", False)])
def test_a_removal_seen_only_through_new_structure_is_dropped(side, dropped):
    """A 60 m tall added block at x 0..10; a T1 building behind it (x 20..30) read as
    'removed' by views from the west, whose sight lines to it pass through the block (the
    block was not yet found when they were processed), is an occlusion artefact; the same
    removal seen from the east, where nothing stands between, is reported."""
    from perception.track import final_targets

    tr = TargetTracker(phi=0.3, min_updates=1)
    cams = _cams(-40.0) if side == "west" else _cams(70.0)
    for seed in range(2):
        tr.update([ChangeCluster(box_points([20, 0, 0], [30, 10, 15], seed=seed), "removed", cameras=cams)], cams[0])
    tr.finish_current()
    tower = ChangeCluster(box_points([0, 0, 0], [10, 10, 60], seed=7), "added", cameras=_cams(5.0))
    tr.update([tower], np.array([5.0, 5.0, 120.0]))
    tr.finish_current()
    removed = next(t for t in tr.done if t.kind == "removed")
    assert len(removed.seen_from) == 4  # the two frames' views, once each
    kept = final_targets(tr.done, min_volume_m3=10.0)
    assert any(t is removed for t in kept) is not dropped
    assert any(t.kind == "added" for t in kept)
    assert [id(t) for t in final_targets(tr.done, min_volume_m3=10.0, occlusion_check=False)] == [id(t) for t in tr.done]


def test_the_new_structure_standing_on_a_removal_does_not_hide_it():
    """A building replaced by a taller one on the same footprint: the old one's points lie
    under the new one, which is the change there, not an occluder of it."""
    from perception.extract import Occluder
    from perception.track import hidden_by_new_structure

    tr = TargetTracker(phi=0.3, min_updates=1)
    tr.update([ChangeCluster(box_points([0, 0, 0], [10, 10, 15], seed=1), "removed", cameras=_cams(-40.0))], OVER)
    old = tr.current
    new = Occluder.from_points(box_points([0, 0, 0], [12, 12, 40], seed=2))
    assert not hidden_by_new_structure(old, [new])


def test_targets_keep_their_evidence_apart_from_the_completion():
    """``Target.core``: the clusters' evidence before the fill and the completion, united
    and replaced with the hull by the same rule; what the flight's confirmation tests."""
    tr = TargetTracker(phi=0.3, min_updates=1)
    roof = box_points([0, 0, 14], [10, 10, 15])  # the evidence: a roof patch ...
    whole = np.concatenate([roof, box_points([0, 0, 0], [20, 20, 15], seed=4)])  # ... completed with its building
    tr.update([ChangeCluster(whole, "added", core=roof)], OVER)
    t = tr.current
    assert len(t.core) and t.core[:, 2].min() >= 14 and t.points[:, 2].min() < 1
    # a partial view of the other half (IoU < phi): both evidence sets
    other = box_points([10, 0, 14], [20, 10, 15], seed=5)
    tr.update([ChangeCluster(np.concatenate([other, box_points([10, 0, 0], [20, 10, 15], seed=6)]), "added",
                             core=other)], OVER)
    assert tr.current.core[:, 0].min() < 1 and tr.current.core[:, 0].max() > 19
    # a cluster without a separate core: its points are the evidence
    tr2 = TargetTracker(phi=0.3, min_updates=1)
    tr2.update([ChangeCluster(roof, "added")], OVER)
    assert len(tr2.current.core) == len(tr2.current.points)


def test_final_targets_drop_what_the_flight_refutes():
    from perception.confirm import Confirmation
    from perception.track import Target, final_targets

    def target(lo, hi, seed):
        pts = box_points(lo, hi, seed=seed)
        V, F, vol = convex_hull(pts)
        return Target(pts, V, F, "added", seed, vol)

    real, ghost = target([0, 0, 0], [20, 20, 15], 1), target([40, 0, 0], [60, 20, 15], 2)
    asked = []

    def confirm(ts):
        asked.append([t.id for t in ts])
        return [Confirmation(100, 90, 40, 0.9, True) if t.id == 1 else Confirmation(100, 2, 40, 0.02, False) for t in ts]

    kept = final_targets([real, ghost], min_volume_m3=100.0, confirm=confirm)
    assert [t.id for t in kept] == [1] and asked == [[1, 2]]
    assert kept[0].properties()["confirmation"]["share"] == 0.9 and ghost.confirmation["kept"] is False
    assert [t.id for t in final_targets([real, ghost], min_volume_m3=100.0)] == [1, 2]  # unchecked without it


def test_a_tracked_area_over_two_neighbours_is_reported_as_one_change_each():
    # a perimeter block (tests/perception_scenes): A and B share the wall x = 10. A was
    # removed (its roof in the masks), B got a wing on its south side; the tracker's union
    # branch joined the two touching areas. At the end each becomes its own change.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from perception_scenes import box_mesh

    from perception.config import DetectionParams
    from perception.extract import BuildingObjects, GroundModel, area_building_changes
    from perception.track import confirmation_log, split_areas_by_building

    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0), (20.0, 0.0, 20.0, 20.0, 15.0), (-60.0, 60.0, 10.0, 10.0, 9.0)])
    ground, buildings, params = GroundModel(t1), BuildingObjects(t1), DetectionParams()
    g = np.mgrid[-9:9.1:1.0, -9:9.1:1.0].reshape(2, -1).T
    roof_a = np.c_[g, np.full(len(g), 15.0)]  # T1's roof of A, seen gone
    w = np.mgrid[10:29.1:1.0, -20.5:-10.4:1.0].reshape(2, -1).T
    wing = np.concatenate([np.c_[w, np.full(len(w), 12.0)], np.c_[w[::3], np.full(len(w[::3]), 6.0)]])
    core = np.concatenate([roof_a, wing])
    assert area_building_changes(roof_a, ground, buildings, params) is None  # one building: one change
    parts = area_building_changes(core, ground, buildings, params)
    assert parts is not None and len(parts) == 2
    a, b = sorted(parts, key=lambda c: c.points[:, 0].mean())
    assert a.kind == "removed" and a.points[:, 0].max() < 10.5 and a.points[:, 2].max() == pytest.approx(15.0, abs=0.6)
    assert b.kind == "added" and b.points[:, 0].min() > 9.5 and b.points[:, 1].min() < -20 and b.points[:, 1].max() > 9
    assert a.evidence["completed"] != b.evidence["completed"]

    tr = TargetTracker(phi=0.3, min_updates=1)
    tr.update([ChangeCluster(core, "mixed", evidence={"points": len(core)})], OVER)
    tr.update([ChangeCluster(core + 0.1, "mixed", evidence={"points": len(core)})], OVER)
    (t,) = tr.queue + ([tr.current] if tr.current else [])
    out = split_areas_by_building([t], lambda c: area_building_changes(c, ground, buildings, params), tr)
    assert len(out) == 2 and {o.split_of for o in out} == {t.id}
    assert t.id in {o.id for o in out} and len({o.id for o in out}) == 2
    assert hull_iou(out[0].points, out[1].points) < 0.05  # two volumes side by side
    tr.checked = out
    for o in out:
        o.confirmation = {"kept": True}
    assert [r["split_of"] for r in confirmation_log(tr)] == [t.id, t.id]
    again = split_areas_by_building([t], lambda c: area_building_changes(c, ground, buildings, params), tr)
    assert [o.id for o in again] == [o.id for o in out]  # written twice, numbered once
    # an area of one building stays as it was (the same object)
    (same,) = split_areas_by_building([t], lambda c: None, tr)
    assert same is t


@pytest.mark.parametrize("apart", [True, False])
def test_new_structure_standing_apart_from_a_removed_building_is_a_change_of_its_own(apart):
    # a perimeter block: A (x -10..10) was removed and a new annex went up on the lot south
    # of it, 3 m clear of A's wall (y = -10) and of every other building; the union branch
    # tracked them as one area. The annex is not A's change: it is reported on its own,
    # with no T1 building, and A's removal with A alone.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from perception_scenes import box_mesh

    from perception.config import DetectionParams
    from perception.extract import BuildingObjects, GroundModel, area_building_changes, area_kind

    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0), (-50.0, 50.0, 10.0, 10.0, 9.0), (50.0, 50.0, 12.0, 12.0, 6.0)])
    ground, buildings, params = GroundModel(t1), BuildingObjects(t1), DetectionParams(split_by_building=True)
    g = np.mgrid[-9:9.1:1.0, -9:9.1:1.0].reshape(2, -1).T
    roof_a = np.c_[g, np.full(len(g), 15.0)]  # T1's roof of A, seen gone
    w = np.mgrid[-6:8.1:1.0, -25:-13.1:1.0].reshape(2, -1).T
    annex = np.c_[w, np.full(len(w), 12.0)]  # the annex's roof, 12 m up
    core = np.concatenate([roof_a, annex])
    assert area_kind(roof_a, ground, buildings, params) == "removed" and area_kind(annex, ground, buildings, params) == "added"
    if not apart:
        # the same annex against A's wall (within 2 m) is A's: one change, as before
        touching = annex + [0.0, 2.5, 0.0]
        assert area_building_changes(np.concatenate([roof_a, touching]), ground, buildings, params) is None
        return
    parts = area_building_changes(core, ground, buildings, params)
    assert parts is not None and len(parts) == 2
    a, b = sorted(parts, key=lambda c: -c.points[:, 1].mean())
    assert a.kind == "removed" and len(a.evidence["completed"]) == 1 and a.points[:, 1].min() > -10.5
    assert b.kind == "added" and b.evidence["completed"] == [] and b.points[:, 1].max() < -12.5
    assert b.points[:, 2].min() < 0.5  # filled down to the terrain
    # a piece of new structure too small to be a change (under min_cluster_points) stays with A
    few = annex[np.linalg.norm(annex[:, :2] - annex[:, :2].mean(0), axis=1) < 2.5]
    assert len(few) < params.min_cluster_points
    assert area_building_changes(np.concatenate([roof_a, few]), ground, buildings, params) is None


@pytest.mark.parametrize("wall", ["taller", "lower"])
def test_an_annex_cut_short_of_a_taller_wall_is_completed_with_that_building(wall):
    # the annex of the test above, 2.5 m from a third building C to its south: its roof
    # extent was cut 1.5 m from C (not known to be involved), so the completion rule does not
    # name C (no point within 2 m). A wall at least as tall as the annex's roof is the
    # building it extends; a lower one is a neighbour it was built beside.
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from perception_scenes import box_mesh

    from perception.config import DetectionParams
    from perception.extract import BuildingObjects, GroundModel, area_building_changes

    h = 18.0 if wall == "taller" else 9.0
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0), (1.0, -37.5, 20.0, 20.0, h), (50.0, 50.0, 12.0, 12.0, 6.0)])
    ground, buildings, params = GroundModel(t1), BuildingObjects(t1), DetectionParams(split_by_building=True)
    g = np.mgrid[-9:9.1:1.0, -9:9.1:1.0].reshape(2, -1).T
    roof_a = np.c_[g, np.full(len(g), 15.0)]
    w = np.mgrid[-6:8.1:1.0, -25:-13.1:1.0].reshape(2, -1).T
    annex = np.c_[w, np.full(len(w), 12.0)]
    parts = area_building_changes(np.concatenate([roof_a, annex]), ground, buildings, params)
    assert parts is not None and len(parts) == 2
    a, b = sorted(parts, key=lambda c: -c.points[:, 1].mean())
    (own_a,) = a.evidence["completed"]
    assert b.kind == "added" and own_a not in b.evidence["completed"]
    c = buildings.against_wall(annex, 3.5)
    if wall == "taller":
        assert c is not None and b.evidence["completed"] == [c]
        assert b.points[:, 1].min() < -47 and b.points[:, 2].max() == pytest.approx(h, abs=0.6)  # the whole of C
        assert buildings.against_wall(annex, 2.0) is None  # nothing within the completion's 2 m
    else:
        assert c is None and b.evidence["completed"] == [] and b.points[:, 1].min() > -25.5


def test_a_second_track_of_the_same_evidence_is_not_reported():
    """An area split off at the end (an annex completed with its building) and the area that
    tracked the same annex on its own: the lone track's hull reaches 3 m past the part's, so
    it is not mostly inside it, but its evidence is the same roof (within 2 m): one change.
    A neighbour whose evidence lies 6 m away stays; without the evidence test the lone track
    stays too."""
    from perception.track import Target, containment, final_targets, shared_evidence

    def target(points, core, tid):
        V, F, vol = convex_hull(points)
        return Target(points, V, F, "added", tid, vol, core=core)

    # the lone track's roof (x -18..-7, y -2..12); the part kept its inner cells (the extent
    # was cut short of the wall) and took in the building east of it
    g = np.mgrid[-18:-6.1:1.0, -2:12.1:1.0].reshape(2, -1).T
    lone_roof = np.c_[g, np.full(len(g), 22.5)]
    roof = lone_roof[(lone_roof[:, 0] >= -14) & (lone_roof[:, 1] >= 1) & (lone_roof[:, 1] <= 9)] - [0, 0, 0.5]
    building = box_points([-6, -2, 0], [20, 12, 26], seed=4)
    part = target(np.concatenate([roof, roof * [1, 1, 0], building]), roof, 1)
    lone = target(np.concatenate([lone_roof, lone_roof * [1, 1, 0]]), lone_roof, 2)
    g = np.mgrid[-18:-6.1:1.0, 15:22.1:1.0].reshape(2, -1).T
    beside = np.c_[g, np.full(len(g), 22.0)]
    neighbour = target(np.concatenate([beside, beside * [1, 1, 0]]), beside, 3)
    assert containment(lone.points, part.points) < 0.5 and shared_evidence(lone.core, part.core) >= 0.5
    assert shared_evidence(neighbour.core, part.core) == 0.0
    assert [t.id for t in final_targets([part, lone, neighbour], 100.0)] == [1, 3]
    assert [t.id for t in final_targets([part, target(lone.points, lone.points[:4], 2), neighbour], 100.0)] == [1, 2, 3]


def test_an_area_that_took_in_an_excavation_gives_the_pit_back():
    """The union branch joined a pit's cluster to the new building beside it, and the pit's
    own area then lies mostly inside that hull: ``final_targets`` would drop it as a second
    track. ``apart_from_excavations`` takes the pit's plan out of the building's area, so
    both are reported; an area that was only the pit is dropped, and one that holds no
    excavation stays the same object."""
    from perception.track import Target, apart_from_excavations, containment, final_targets

    def target(points, tid, excavation=False, kind="added"):
        V, F, vol = convex_hull(points)
        return Target(points, V, F, kind, tid, vol, core=points.copy(), excavation=excavation)

    pit = box_points([0, 0, -5], [20, 20, 0], seed=1)
    house = box_points([24, 0, 0], [44, 20, 16], seed=2)
    e = target(pit, 1, excavation=True, kind="removed")
    joined = target(np.concatenate([house, pit + 0.3]), 2, kind="mixed")
    twin = target(pit + [0.5, 0.5, 0.2], 3, kind="mixed")  # a second, non-excavation track of the pit
    other = target(box_points([60, 60, 0], [70, 70, 10], seed=3), 4)
    assert containment(e.points, joined.points) > 0.9
    assert [t.id for t in final_targets([joined, e, other], 100.0)] == [2, 4]  # the pit was lost
    out = apart_from_excavations([joined, e, twin, other])
    assert [t.id for t in out] == [2, 1, 4]
    b = out[0]
    assert b.points[:, 0].min() > 19.5 and b.core[:, 0].min() > 19.5 and b.volume < 0.75 * joined.volume
    assert b.points[:, 2].max() == pytest.approx(16.0, abs=0.01) and "apart from excavation [1]" in b.history[-1]
    assert out[1] is e and out[2] is other
    assert [t.id for t in final_targets(out, 100.0)] == [2, 1, 4]
    # the 'mixed' area (a pit's 'removed' clusters joined to 'added' ones) takes the kind of
    # what it keeps (ChangePerception.area_kind reads it from the geometry); others keep theirs
    asked = []
    kept = apart_from_excavations([joined, e, other], kind_of=lambda core: asked.append(len(core)) or "added")
    assert kept[0].kind == "added" and asked == [len(b.core)] and kept[2].kind == "added"


@pytest.mark.parametrize("union", [True, False])
def test_an_excavation_grows_by_union_of_its_views(union):
    """A pit's clusters each reach part of its rim: two overlapping ones (IoU >= phi), the
    pit's north-west and south-east parts. An excavation's target is their union, while it
    is explored and once it is done; anything else takes the paper's replace branch."""
    tr = TargetTracker(phi=0.3, min_updates=1, union_excavations=union)

    def pit(lo, hi, seed):
        c = ChangeCluster(box_points([lo[0], lo[1], -5], [hi[0], hi[1], 0], seed=seed), "removed",
                          evidence={"excavation": True, "points": 400})
        c.volume = float(np.prod(np.subtract(hi, lo))) * 5
        return c

    tr.update([pit((0, 4), (26, 30), 1)], OVER)
    t = tr.update([pit((4, 0), (30, 26), 2)], OVER)
    assert hull_iou(box_points([0, 4, -5], [26, 30, 0]), box_points([4, 0, -5], [30, 26, 0])) >= 0.3
    lo, hi = t.points.min(0), t.points.max(0)
    if not union:
        assert "replace" in t.history[-1] and lo[0] > 3.5 and hi[1] < 26.5
        return
    assert "union" in t.history[-1] and t.excavation
    assert lo[0] < 0.5 and lo[1] < 0.5 and hi[0] > 29.5 and hi[1] > 29.5
    tr.finish_current()
    (d,) = tr.done
    # explored: a later view of another corner still grows it, but a building cluster beside
    # it does not (not an excavation: the replace-only rule of explored areas)
    tr.update([pit((-3, -3), (20, 20), 3)], OVER)
    assert tr.done[0].points[:, :2].min() < -2.5 and tr.done[0].points[:, 0].max() > 29.5
    tr.update([ChangeCluster(box_points([31, 0, 0], [45, 20, 12], seed=5), "added")], OVER)
    assert tr.done[0].points[:, 0].max() < 31 and tr.done[0].excavation


def test_an_excavation_survives_the_journal_round_trip():
    """A resumed flight (``mission.flight_state.tracker_from_dict``) keeps an excavation's flag
    and the tracker's setting, so the pit keeps growing by union after a restart."""
    import json

    from mission.flight_state import tracker_from_dict, tracker_to_dict

    tr = TargetTracker(phi=0.3, min_updates=1, union_excavations=False)
    c = ChangeCluster(box_points([0, 0, -5], [20, 20, 0]), "removed", evidence={"excavation": True, "points": 400})
    c.volume = 2000.0
    tr.update([c], OVER)
    back = tracker_from_dict(json.loads(json.dumps(tracker_to_dict(tr))))
    (t,) = back.queue + ([back.current] if back.current else [])
    assert t.excavation and back.union_excavations is False
    assert tracker_from_dict(tracker_to_dict(TargetTracker())).union_excavations is True


def test_a_resumed_tracker_goes_on_as_the_one_it_was_saved_from():
    """The journal round trip (``mission.flight_state.tracker_to_dict`` / ``tracker_from_dict``)
    keeps the tracker's settings, each target's evidence core, confirmation, footprint and
    split, and the frame bookkeeping: after the same further frames, the resumed tracker holds
    the same targets as the one that never stopped."""
    import json

    from mission.flight_state import tracker_from_dict, tracker_to_dict

    tr = TargetTracker(phi=0.3, min_updates=2, tentative_frames=2, stronger=1.5, refine_off_nadir_deg=30.0,
                      partial_inside=0.8, cross_kind_gap_m=1.0)
    roof = box_points([0, 0, 14], [10, 10, 15])
    whole = lambda seed: np.concatenate([roof, box_points([0, 0, 0], [20, 20, 15], seed=seed)])
    ghost = ChangeCluster(box_points([60, 0, 0], [70, 10, 10], seed=9), "removed")
    tr.update([ChangeCluster(whole(1), "added", core=roof), ghost], OVER)
    tr.update([ChangeCluster(whole(2), "added", core=roof)], OVER)  # confirms the area, not the ghost
    t = tr.current
    t.confirmation = {"voted": 10, "confirmed": 9, "views": 4, "share": 0.9, "kept": True}
    t.footprint = {"shape": "rectangle", "grid_deg": 12.5, "grid_strength": 0.9, "hull_volume_m3": 321.0}
    t.split_of = 7
    t.trim = {"height_m": 12.0, "cells": 90, "voted": 80, "trimmed": 12, "area_m2": 12.0, "reverted": False}
    split = tr.split_ids(t.id, 2)

    back = tracker_from_dict(json.loads(json.dumps(tracker_to_dict(tr))))
    assert (back.min_updates, back.tentative_frames, back.stronger, back.refine_off_nadir_deg,
            back.partial_inside, back.cross_kind_gap_m) == (2, 2, 1.5, 30.0, 0.8, 1.0)
    r = back.current
    np.testing.assert_allclose(r.core, t.core, atol=1e-3)
    assert r.confirmation == t.confirmation and r.footprint == t.footprint and r.split_of == 7 and r.trim == t.trim
    assert back.split_ids(t.id, 2) == split  # the parts keep their ids when the result is written again

    legacy = json.loads(json.dumps(tracker_to_dict(tr)))  # a log written before these keys existed
    for k in ("min_updates", "tentative_frames", "stronger", "refine_off_nadir_deg", "partial_inside",
              "cross_kind_gap_m", "frame", "seen", "split_ids"):
        del legacy[k]
    for k in ("core", "confirmation", "split_of", "footprint", "trim"):
        del legacy["current"][k]
    old = tracker_from_dict(legacy)
    assert old.current.id == t.id and len(old.current.core) == 0 and old.current.confirmation is None
    assert old.current.trim is None
    assert old.min_updates == TargetTracker().min_updates and old._frame == 0
    assert old.partial_inside == TargetTracker().partial_inside
    assert old.cross_kind_gap_m == TargetTracker().cross_kind_gap_m == 0.0

    for k in (tr, back):  # the ghost, seen once two frames ago, is forgotten by both
        k.update([], OVER)
        k.update([ChangeCluster(box_points([100, 0, 0], [110, 10, 10], seed=3), "added")], OVER)
    assert len(back.tentative) == len(tr.tentative) == 1
    assert [x.id for x in back.tentative] == [x.id for x in tr.tentative]
    assert back.current.id == tr.current.id and back._next_id == tr._next_id


def test_the_journal_writes_each_version_of_a_target_once():
    """``journal_targets``: at every stop the controller journals the tracker; a target that
    did not change since is named by its digest, not written again, and ``resolve_targets``
    gives back the whole state."""
    from mission.flight_state import journal_targets, resolve_targets, tracker_from_dict, tracker_to_dict
    from mission.errors import RevisitError

    tr = TargetTracker(phi=0.3, min_updates=1)
    tr.update([ChangeCluster(box_points([0, 0, 0], [10, 10, 10]), "added")], OVER)
    tr.finish_current()
    tr.update([ChangeCluster(box_points([100, 0, 0], [110, 10, 10], seed=1), "removed")], OVER)
    seen: set[str] = set()
    log: dict[str, dict] = {}
    states = []
    for far_end in (111.0, 111.0, 113.0):  # the current area grows at the third stop only
        if far_end > 111:
            tr.update([ChangeCluster(box_points([100, 0, 0], [far_end, 10, 10], seed=2), "removed")], OVER)
        state, new = journal_targets(tracker_to_dict(tr), seen)
        log.update({r["digest"]: r["target"] for r in new})
        states.append((state, len(new)))
    assert [n for _, n in states] == [2, 0, 1]  # the explored area is written once
    back = tracker_from_dict(resolve_targets(states[-1][0], log))
    assert back.current.points[:, 0].max() > 112 and len(back.done) == 1
    np.testing.assert_allclose(back.done[0].points, tr.done[0].points, atol=1e-3)
    with pytest.raises(RevisitError, match="damaged"):
        resolve_targets(states[-1][0], {})


def test_the_journal_writes_the_growing_columns_once():
    """``journal_columns``: the stops made online, the visited list and the step times only
    grow; each ``planner_state`` record holds their new entries and ``planner_states`` gives
    back every state whole, also where a column changed inside (then it is rewritten from
    the first difference)."""
    from mission.flight_state import journal_columns, planner_states
    from mission.errors import RevisitError

    def state(n, visited):
        return {"planner": {"stops": {"positions": [[float(i), 0.0, 90.0] for i in range(n)],
                                      "orientations": ["01234"] * n, "sources": "r" * n, "targets": [7] * n},
                            "visited": list(visited), "pending": [3, 1]},
                "step_times": [0.01] * len(visited), "frame_times": [], "tracker": {"current": None, "queue": [], "done": []}}

    whole = [state(40, [0, 1]), state(40, [0, 1, 2]), state(90, [0, 1, 2, 5]), state(90, [0, 9, 2, 5, 6])]
    records, last = [], None
    for w in whole:
        records.append({"kind": "planner_state", **journal_columns(w, last)})
        last = w
    visited = [r["planner"]["visited"] for r in records]
    assert [v["keep"] for v in visited] == [0, 2, 3, 1]            # the change at index 1 is rewritten from there
    assert [len(r["planner"]["stops"]["positions"]["add"]) for r in records] == [40, 0, 50, 0]
    assert records[2]["planner"]["stops"]["sources"] == {"keep": 40, "add": "r" * 50}
    assert [{k: v for k, v in r.items() if k != "kind"} for r in planner_states(records)] == whole
    assert len(json.dumps(records[3])) < len(json.dumps(whole[3])) / 5
    with pytest.raises(RevisitError, match="damaged"):
        planner_states(records[1:])                                 # the first record is lost


@pytest.mark.parametrize("kind, joined", [("added", False), ("removed", True), ("mixed", True)])
def test_a_removal_and_a_new_building_beside_it_stay_two_areas(kind, joined):
    """A demolished building (x 0..10, 'removed') and a cluster 0.5 m east of it: of the same
    kind (or 'mixed') it is a partial view of the same area (within ``gap_m``, the union
    branch), an 'added' one next to a 'removed' area is a new building on the next lot:
    a second area, unless their volumes overlap."""
    tr = TargetTracker(phi=0.3, min_updates=1)
    tr.update([ChangeCluster(box_points([0, 0, 0], [10, 10, 12]), "removed")], OVER)
    east = ChangeCluster(box_points([10.5, 0, 0], [20, 10, 40], seed=4), kind)
    t = tr.update([east], OVER)
    if joined:
        assert t.points[:, 0].max() > 19 and "union" in t.history[-1] and not tr.queue
    else:
        assert t.points[:, 0].max() < 10.5 and [q.kind for q in tr.queue] == ["added"]
        # overlapping volumes still join whatever the kinds (a building rebuilt on its lot)
        over = ChangeCluster(box_points([8, 0, 0], [18, 10, 30], seed=5), "added")
        t = tr.update([over], OVER)
        assert t.points[:, 0].max() > 17 and "union" in t.history[-1]
    with pytest.raises(ValueError, match="cross_kind_gap_m"):
        TargetTracker(gap_m=2.0, cross_kind_gap_m=3.0)


def test_the_cross_kind_gap_comes_from_the_config(tmp_path):
    """``perception.cross_kind_gap_m`` reaches the flight's tracker; 2.0 gives the old
    association (the demolition and the building beside it are one area)."""
    from mission.config import ConfigError, load_config

    f = tmp_path / "c.yaml"
    f.write_text("perception:\n  cross_kind_gap_m: 2.0\n")
    cfg = load_config(f)
    tr = TargetTracker.from_config(0.3, cfg.perception)
    assert tr.cross_kind_gap_m == 2.0 and tr.union_excavations is True
    tr.min_updates = 1
    tr.update([ChangeCluster(box_points([0, 0, 0], [10, 10, 12]), "removed")], OVER)
    t = tr.update([ChangeCluster(box_points([10.5, 0, 0], [20, 10, 40], seed=4), "added")], OVER)
    assert t.kind == "mixed" and not tr.queue
    assert TargetTracker.from_config(0.3, load_config(None).perception).cross_kind_gap_m == 0.0
    f.write_text("perception:\n  cross_kind_gap_m: 5\n")
    with pytest.raises(ConfigError, match="cross_kind_gap_m"):
        load_config(f)


@pytest.mark.parametrize("guard", [False, True])
def test_a_partial_view_does_not_take_the_neighbour_into_the_extension(guard):
    """``guard_completion``: an extension area (its building 22 completed, 300 evidence
    points) is joined by a cluster from a partial view of the annex's far edge (40 points)
    that completed the neighbour 27 across the gap. Without the guard the union takes in the
    whole neighbour; with it only the view's own points join, the area keeps only building
    22 -- and a later cluster with more evidence than the area still brings 27 in. The
    setting and each area's buildings survive the journal round trip."""
    import json

    from mission.flight_state import tracker_from_dict, tracker_to_dict

    tr = TargetTracker(phi=0.3, min_updates=1, guard_completion=guard)
    building = box_points([0, 0, 0], [20, 20, 11])
    annex = box_points([20.5, 0, 0], [30, 10, 8], seed=1)
    ext = ChangeCluster(np.concatenate([annex, building]), "mixed", evidence={"points": 300, "completed": [22]},
                        core=annex, uncompleted=annex)
    ext.volume = 5000.0
    t = tr.update([ext], OVER)
    assert t.completed == frozenset({22})
    edge = box_points([28.0, 0, 0], [30, 10, 8], seed=2)
    neighbour = box_points([31.4, 0, 0], [45, 20, 11], seed=3)
    partial = ChangeCluster(np.concatenate([edge, neighbour]), "mixed", evidence={"points": 40, "completed": [27]},
                            core=edge, uncompleted=edge)
    partial.volume = 3000.0
    t = tr.update([partial], OVER)
    assert "union" in t.history[-1]
    if guard:
        assert t.points[:, 0].max() < 30.5 and t.completed == frozenset({22})
        assert "without building [27]" in t.history[-1]
    else:
        assert t.points[:, 0].max() > 44 and t.completed == frozenset({22, 27})
    back = tracker_from_dict(json.loads(json.dumps(tracker_to_dict(tr))))
    assert back.guard_completion is guard and back.current.completed == t.completed
    strong = ChangeCluster(np.concatenate([edge, neighbour]), "mixed", evidence={"points": 900, "completed": [27]},
                           core=edge, uncompleted=edge)
    strong.volume = 3000.0
    t = back.update([strong], OVER)
    assert t.points[:, 0].max() > 44 and 27 in t.completed
