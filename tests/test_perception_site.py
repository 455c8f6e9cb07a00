"""The reported hulls are cut to the site's plan (perception.site): a hull reaching past T1's
edge loses exactly the part outside, one inside is untouched, one wholly outside is gone."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from perception.pipeline import ChangePerception
from perception.site import SitePlan, clip_halfspace, clip_to_plan
from perception.track import Target, TargetTracker, convex_hull, reported_targets
from mission.config import PerceptionConfig
from planning.config import CameraConfig
from perception_scenes import box_corners, box_mesh

SQUARE = SitePlan.of_vertices(np.array([[-50.0, -50.0, 0.0], [50.0, -50.0, 3.0], [50.0, 50.0, 0.0],
                                        [-50.0, 50.0, 1.0], [0.0, 0.0, 9.0]]))


def _closed_convex(V, F) -> trimesh.Trimesh:
    m = trimesh.Trimesh(V, F, process=False)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0
    return m


def test_the_site_plan_is_the_hull_of_t1_in_plan():
    assert len(SQUARE.polygon) == 4  # the centre vertex is inside
    d = SQUARE.outside_m(np.array([[0.0, 0.0, 0.0], [60.0, 0.0, 5.0], [-50.0, 10.0, 0.0]]))
    np.testing.assert_allclose(d, [-50.0, 10.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="no area"):
        SitePlan.of_vertices(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 0.0], [2.0, 2.0, 5.0]]))


def test_a_hull_past_the_edge_loses_exactly_the_part_outside():
    V = box_corners(45.0, 0.0, 20.0, 10.0, 12.0)  # x 35..55: 15 of its 20 m inside
    cut = clip_to_plan(V, SQUARE)
    assert cut is not None
    V2, F2, vol = cut
    assert vol == pytest.approx(15.0 * 10.0 * 12.0, rel=1e-9)
    assert V2[:, 0].max() == pytest.approx(50.0) and V2[:, 0].min() == pytest.approx(35.0)
    m = _closed_convex(V2, F2)
    assert m.volume == pytest.approx(vol)


def test_a_slanted_edge_cuts_a_box_corner_off():
    site = SitePlan.of_vertices(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]))  # x + y <= 10
    cut = clip_to_plan(box_corners(5.0, 5.0, 10.0, 10.0, 4.0), site)
    assert cut is not None
    assert cut[2] == pytest.approx(0.5 * 100.0 * 4.0)
    assert (site.outside_m(cut[0]) <= 1e-9).all()
    _closed_convex(cut[0], cut[1])


def test_a_hull_inside_is_untouched_and_one_outside_is_gone():
    V = box_corners(0.0, 0.0, 30.0, 20.0, 8.0)
    V2, _, vol = clip_to_plan(V, SQUARE)
    assert vol == pytest.approx(30 * 20 * 8) and {tuple(p) for p in V2} == {tuple(p) for p in V}
    assert clip_to_plan(box_corners(80.0, 0.0, 10.0, 10.0, 5.0), SQUARE) is None
    half = np.array([0.0, 0.0, 1.0])
    assert len(clip_halfspace(V, half, -100.0)) == 8 and len(clip_halfspace(V, half, 100.0)) == 0


def _target(tid: int, corners: np.ndarray, kind: str = "added") -> Target:
    V, F, vol = convex_hull(corners)
    return Target(points=corners, hull_vertices=V, hull_faces=F, kind=kind, id=tid, volume=vol, core=corners)


@pytest.mark.parametrize("site_clip", [True, False])
def test_the_flight_reports_its_hulls_cut_to_t1(site_clip):
    """Through ``reported_targets`` with a flight's perception: T1 is the 160 m ground of
    ``box_mesh`` (x, y in -80..80); a new building's hull reaching 6 m past the edge is cut
    there, one inside is reported as it is, one almost wholly outside is dropped."""
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 30.0)])
    cp = ChangePerception(t1, CameraConfig(width=160, height=120), {"detect_scale": 1.0})
    tracker = TargetTracker(phi=0.3)
    edge = _target(1, box_corners(71.0, 30.0, 30.0, 16.0, 14.0))  # x 56..86
    inside = _target(2, box_corners(-30.0, -30.0, 18.0, 18.0, 10.0))
    beyond = _target(3, box_corners(-88.0, 0.0, 18.0, 18.0, 10.0))  # x -97..-79: 1 m inside
    tracker._done.extend([edge, inside, beyond])
    cfg = PerceptionConfig(site_clip=site_clip, flight_confirmation=False, roof_trim=False, split_by_building=False,
                           apart_excavations=False, new_building_footprint="hull", occlusion_check=False,
                           min_change_volume_m3=500.0)
    out = {t.id: t for t in reported_targets(tracker, cfg, cp)}
    if not site_clip:
        assert set(out) == {1, 2, 3} and out[1].volume == pytest.approx(30 * 16 * 14)
        return
    assert set(out) == {1, 2}
    assert out[1].volume == pytest.approx(24 * 16 * 14, rel=1e-6)
    assert out[1].hull_vertices[:, 0].max() == pytest.approx(80.0, abs=1e-6)
    assert out[1].properties()["site_clip"] == {"outside_m": 6.0, "volume_before_m3": 6720.0}
    assert out[2] is inside and "site_clip" not in out[2].properties()
