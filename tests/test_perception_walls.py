"""A T1 building's walls from a wobbly reconstruction, and change hulls cut at them
(``perception.walls``, ``ChangePerception.fit_to_walls``): the removal of a wobbly box is
reported at its true walls, an extension's annex and a neighbour the hull holds are kept,
a raised top's spill past the walls is cut."""

from __future__ import annotations

import numpy as np
import pytest

from perception.extract import BuildingObjects
from perception.track import Target, convex_hull
from perception.walls import cut_hull, wall_cuts, walls_of
from perception_scenes import box_corners, wobbly_box_mesh

# (cx, cy, sx, sy, h): three buildings, so BuildingObjects keeps them apart
BOXES = [(0.0, 0.0, 20.0, 14.0, 18.0), (40.0, 0.0, 16.0, 16.0, 10.0), (-40.0, 10.0, 12.0, 20.0, 24.0)]


@pytest.fixture(scope="module")
def t1():
    return wobbly_box_mesh(BOXES, amplitude_m=0.5)


@pytest.fixture(scope="module")
def buildings(t1):
    return BuildingObjects(t1)


def _group_at(buildings, x: float, y: float) -> np.ndarray:
    d = np.linalg.norm(buildings.points[:, :2] - [x, y], axis=1)
    return buildings.group == buildings.group[np.argmin(d)]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    """Exact volume IoU of the convex hulls of point sets ``a`` and ``b`` (manifold3d)."""
    import trimesh

    A, B = trimesh.convex.convex_hull(a), trimesh.convex.convex_hull(b)
    inter = abs(trimesh.boolean.intersection([A, B], engine="manifold").volume)
    return inter / (A.volume + B.volume - inter)


def _iou_with_box(vertices: np.ndarray, box) -> float:
    return _iou(box_corners(*box), np.asarray(vertices))


def test_walls_of_a_wobbly_box_are_its_true_walls_not_the_wobble_crest(buildings):
    m = _group_at(buildings, 0.0, 0.0)
    P, N = buildings.points[m], buildings.normals[m]
    walls = walls_of(P, N)
    assert len(walls) == 4
    true = {(1, 0): 10.0, (-1, 0): 10.0, (0, 1): 7.0, (0, -1): 7.0}
    for w in walls:
        key = tuple(int(round(c)) for c in w.normal)
        assert key in true
        # the crest stands out, the plane does not
        assert w.outer - true[key] > 0.25
        assert abs(w.offset - true[key]) < 0.15, (key, w.offset)


def test_a_removed_wobbly_box_is_cut_to_its_true_walls(buildings):
    m = _group_at(buildings, 0.0, 0.0)
    P = buildings.points[m]
    held = [(P, walls_of(P, buildings.normals[m]))]
    before = _iou_with_box(P, BOXES[0])
    cuts = wall_cuts(convex_hull(P)[0], P, held)
    assert len(cuts) == 4
    after = _iou_with_box(cut_hull(convex_hull(P)[0], cuts), BOXES[0])
    assert before < 0.92 and after > 0.94 and after > before + 0.04, (before, after)  # the top and base wobble stay


def test_an_annex_no_taller_than_its_building_is_kept_and_a_raised_tops_spill_is_cut(buildings):
    m = _group_at(buildings, 0.0, 0.0)
    P = buildings.points[m]
    held = [(P, walls_of(P, buildings.normals[m]))]
    # an extension: a 6 m annex east of the building, 12 m tall (the building is 18 m)
    annex = box_corners(13.0, 0.0, 6.0, 10.0, 12.0)
    X = np.vstack([P, annex])
    cuts = wall_cuts(convex_hull(X)[0], X, held)
    assert not any(n[0] > 0.9 for n, _ in cuts)  # the east wall does not cut
    W = cut_hull(convex_hull(X)[0], cuts)
    assert W[:, 0].max() > 15.9  # the annex is all there
    assert W[:, 1].max() < 7.2  # the north wall still cuts the wobble
    # a raised building's new top, 8 m up, whose mask extent spills 3 m past the east wall
    top = box_corners(1.5, 0.0, 23.0, 14.0, 26.0)
    top = top[top[:, 2] > 1.0]
    Y = np.vstack([P, top, box_corners(0.0, 0.0, 20.0, 14.0, 26.0)[::2]])
    cuts = wall_cuts(convex_hull(Y)[0], Y, held)
    assert any(n[0] > 0.9 for n, _ in cuts)
    assert cut_hull(convex_hull(Y)[0], cuts)[:, 0].max() < 10.2


def test_the_wall_between_two_held_buildings_does_not_cut_either_away():
    t1b = wobbly_box_mesh([(0.0, 0.0, 20.0, 14.0, 18.0), (16.0, 0.0, 12.0, 14.0, 12.0), (-40.0, 30.0, 10.0, 10.0, 9.0)],
                          amplitude_m=0.5)
    b = BuildingObjects(t1b)
    a, c = _group_at(b, 0.0, 0.0), _group_at(b, 16.0, 0.0)
    assert not (a & c).any()
    held = [(b.points[a], walls_of(b.points[a], b.normals[a])), (b.points[c], walls_of(b.points[c], b.normals[c]))]
    X = b.points[a | c]
    W = cut_hull(convex_hull(X)[0], wall_cuts(convex_hull(X)[0], X, held))
    assert W[:, 0].min() < -9.8 and W[:, 0].max() > 21.8  # both buildings kept
    truth = np.vstack([box_corners(0.0, 0.0, 20.0, 14.0, 18.0), box_corners(16.0, 0.0, 12.0, 14.0, 12.0)])
    assert _iou(truth, W) > _iou(truth, X) + 0.03


def test_cut_hull_refuses_a_cut_that_leaves_nothing():
    V = box_corners(0.0, 0.0, 10.0, 10.0, 10.0)
    assert cut_hull(V, [(np.array([1.0, 0.0]), -4.8)]) is None  # 0.2 m left
    kept = cut_hull(V, [(np.array([1.0, 0.0]), 2.0)])
    assert kept is not None and abs(kept[:, 0].max() - 2.0) < 1e-6


def test_fit_to_walls_cuts_a_completed_removal_and_leaves_new_structure_alone(t1, buildings):
    from perception.pipeline import ChangePerception
    from planning.config import CameraConfig

    cp = ChangePerception(t1, CameraConfig(width=160, height=120), {"detect_scale": 1.0})
    m = _group_at(cp.buildings, 0.0, 0.0)
    P = cp.buildings.points[m]
    V, F, vol = convex_hull(P)
    removal = Target(points=P, hull_vertices=V, hull_faces=F, kind="removed", volume=vol)
    # a new building on open ground: no T1 building inside its hull
    nb = box_corners(0.0, 40.0, 12.0, 12.0, 15.0)
    Vn, Fn, voln = convex_hull(nb)
    added = Target(points=nb, hull_vertices=Vn, hull_faces=Fn, kind="added", volume=voln)
    out = cp.fit_to_walls([removal, added])
    assert out[1] is added
    assert out[0].walls == {"walls": 4, "buildings": 1, "volume_before_m3": round(vol, 1)}
    assert _iou_with_box(out[0].hull_vertices, BOXES[0]) > 0.94 > 0.92 > _iou_with_box(V, BOXES[0])
    assert out[0].properties()["walls"]["walls"] == 4
    # the report's line for the change says what the fit did
    from mission.report import change_checks

    assert "cut at 4 wall planes of 1 T1 building(s)" in change_checks(out[0].properties())


def test_a_removal_is_cut_at_its_buildings_top_unless_much_of_its_evidence_stands_over_it(t1):
    from perception.pipeline import ChangePerception
    from planning.config import CameraConfig

    cp = ChangePerception(t1, CameraConfig(width=160, height=120), {"detect_scale": 1.0})
    m = _group_at(cp.buildings, 0.0, 0.0)
    P = cp.buildings.points[m]
    top = float(P[:, 2].max())
    rng = np.random.default_rng(5)

    def removal_with(over: np.ndarray) -> Target:
        """A removal of the building, its evidence a sample of its points and ``over``."""
        X = np.vstack([P, over])
        V, F, vol = convex_hull(X)
        return Target(points=X, hull_vertices=V, hull_faces=F, kind="removed", volume=vol,
                      core=np.vstack([P[:: max(1, len(P) // 300)], over]))

    # a dozen points triangulated 6 m over the cleared lot
    cut = cp.fit_to_walls([removal_with(np.c_[rng.uniform(-8, 8, (12, 2)), np.full(12, top + 6.0)])])[0]
    assert cut.walls["ceiling_m"] == pytest.approx(top + 0.5, abs=0.01)
    assert cut.hull_vertices[:, 2].max() <= top + 0.51
    # a raise read as a removal (its old roof hidden under the new top): a third of the
    # evidence stands over the roof, which keeps its height
    kept = cp.fit_to_walls([removal_with(np.c_[rng.uniform(-9, 9, (200, 2)), np.full(200, top + 8.0)])])[0]
    assert "ceiling_m" not in (kept.walls or {})
    assert kept.hull_vertices[:, 2].max() > top + 7.9


def test_a_raised_buildings_plan_is_lifted_to_its_new_roof_seen_in_part(t1):
    from perception.walls import fit_hull

    b = BuildingObjects(t1)
    m = _group_at(b, 0.0, 0.0)
    P = b.points[m]
    held = [(P, walls_of(P, b.normals[m]))]
    # two storeys added (18 -> 25 m), the new roof seen over its western 60 % only
    rng = np.random.default_rng(9)
    roof = np.c_[rng.uniform(-10.0, 2.0, 300), rng.uniform(-7.0, 7.0, 300), np.full(300, 25.0)]
    X = np.vstack([P, roof])
    truth = box_corners(0.0, 0.0, 20.0, 14.0, 25.0)
    before = _iou(truth, X)
    # the evidence: the new roof and the old walls' points it took in
    fit = fit_hull(convex_hull(X)[0], X, np.vstack([P[::20], roof]), "modified", held)
    assert fit is not None and fit.raised_to == (pytest.approx(25.0),)
    assert fit.walls >= 3
    after = _iou(truth, fit.vertices)
    assert before < 0.9 and after > 0.94, (before, after)
    # an extension no taller than its building is not lifted
    annex = box_corners(13.0, 0.0, 6.0, 10.0, 12.0)
    Y = np.vstack([P, annex])
    fit = fit_hull(convex_hull(Y)[0], Y, np.vstack([P[::20], annex]), "modified", held)
    assert fit is not None and fit.raised_to == ()
    assert fit.vertices[:, 2].max() < 18.6
