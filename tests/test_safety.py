"""The safety envelope (mission.safety) on a tiny box scene: clearance by ray casting onto
T1, the padded geofence, the altitude limit, the battery model, and the report."""

from __future__ import annotations

import numpy as np
import pytest

from mission.config import VehicleConfig
from mission.safety import Envelope, SafetyError, check_route, fence_fits, geofence_polygon, track_clearance


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    from conftest import write_box_bundle
    from planning.scene import load_bundle

    root = write_box_bundle(tmp_path_factory.mktemp("safety") / "b", [(0.0, 0.0, 20.0, 20.0, 30.0)], size=120.0)
    t1 = load_bundle(root).t1
    v = VehicleConfig(min_clearance_m=20.0, geofence_margin_m=30.0, max_altitude_m=100.0, battery_reserve_pct=25.0,
                      battery_capacity_wh=90.0, power_w=360.0, cruise_speed_m_s=10.0)
    return Envelope.from_config(t1, v, home=np.array([0.0, -50.0, 0.0]))


def test_fence_is_the_footprint_padded_by_the_margin(env):
    fence = env.fence_xy
    assert 4 <= len(fence) <= 8
    assert np.allclose(fence.min(axis=0), [-90.0, -90.0], atol=0.6) and np.allclose(fence.max(axis=0), [90.0, 90.0], atol=0.6)
    assert fence_fits(env).ok
    inside = env.inside_fence(np.array([[0.0, 0.0, 50.0], [89.0, 89.0, 50.0], [95.0, 0.0, 50.0]]))
    assert inside.tolist() == [True, True, False]


def test_clearance_is_measured_above_the_t1_surface(env):
    c = env.clearance(np.array([[0.0, 0.0, 45.0], [40.0, 40.0, 45.0], [200.0, 200.0, 45.0]]))
    assert c[0] == pytest.approx(15.0, abs=0.05)          # above the 30 m box
    assert c[1] == pytest.approx(45.0, abs=0.05)          # above the ground (z = 0)
    assert c[2] == pytest.approx(46.0, abs=0.05)          # nothing below: the lowest T1 point (-1)


def test_track_clearance_over_a_world_finds_the_low_pass_and_leaves_home_out(tmp_path):
    """The rehearsal's check of the flown track over T2: a 30 m box under a track flown at 45
    m is a 15 m pass, under a 20 m limit; the climb and the landing over home do not count."""
    from conftest import write_box_bundle
    from planning.scene import load_bundle

    world = load_bundle(write_box_bundle(tmp_path / "w", [(0.0, 0.0, 20.0, 20.0, 30.0)], size=120.0)).t1
    home = np.array([0.0, -50.0, 0.0])
    track = np.array([home, [0.0, -50.0, 45.0], [0.0, 40.0, 45.0], [0.0, -50.0, 45.0], home])
    wc = track_clearance(world, track, home, limit_m=20.0, step_m=1.0)
    assert wc.min_m == pytest.approx(15.0, abs=0.05) and abs(wc.at_enu[0]) <= 10.0 and abs(wc.at_enu[1]) <= 10.0
    # the box is 20 m across, crossed twice: about 2 x 21 one-metre samples under the limit
    assert 38 <= wc.below <= 46 and wc.samples > 150
    rec = wc.to_record()
    assert rec["below_limit"] == wc.below and rec["limit_m"] == 20.0
    # a track that keeps to the ground's side of the box clears it: the take-off column is left out
    side = np.array([home, [0.0, -50.0, 45.0], [40.0, -50.0, 45.0], [0.0, -50.0, 45.0], home])
    clear = track_clearance(world, side, home, limit_m=20.0, step_m=1.0)
    assert clear.min_m == pytest.approx(45.0, abs=0.05) and clear.below == 0
    assert track_clearance(world, np.array([home]), home, limit_m=20.0) is None


def test_a_route_over_the_box_too_low_fails_with_the_waypoint_named(env):
    wps = np.array([[-40.0, 0.0, 45.0], [0.0, 0.0, 45.0], [40.0, 0.0, 45.0]])
    rep = check_route(env, wps, start=np.array([0.0, -50.0, 45.0]), battery_pct=100.0, captures=3,
                      labels=["a", "b", "c"])
    failed = {c.name: c for c in rep.failures()}
    assert set(failed) == {"clearance above T1 (waypoints)", "clearance above T1 (legs)"}
    assert "b" in failed["clearance above T1 (waypoints)"].detail and "a" not in failed["clearance above T1 (waypoints)"].detail
    with pytest.raises(SafetyError, match="NOT FEASIBLE"):
        rep.raise_if_failed()
    ok = check_route(env, wps + [0, 0, 20.0], start=np.array([0.0, -50.0, 65.0]), battery_pct=100.0, captures=3)
    assert ok.ok, ok.text()


def test_fence_altitude_and_battery_limits(env):
    start = np.array([0.0, -50.0, 60.0])
    out = check_route(env, np.array([[100.0, 0.0, 60.0]]), start=start, battery_pct=100.0, captures=1)
    assert [c.name for c in out.failures()] == ["inside the geofence"]
    high = check_route(env, np.array([[10.0, 10.0, 120.0]]), start=start, battery_pct=100.0, captures=1)
    assert [c.name for c in high.failures()] == ["below the altitude limit"]
    # energy: 360 W on 90 Wh = 1 % per 9 s; a short hop needs about its flight time plus the reserve
    hop = check_route(env, np.array([[50.0, 50.0, 60.0]]), start=start, battery_pct=100.0, captures=1)
    seg, back = env.flight_time(start, np.array([[50.0, 50.0, 60.0]]), 1)
    assert hop.needed_pct == pytest.approx(100.0 * 360.0 * (seg + back) / 3600.0 / 90.0 + 25.0)
    assert 25.0 < hop.needed_pct < 50.0
    low = check_route(env, np.array([[50.0, 50.0, 60.0]]), start=start, battery_pct=hop.needed_pct - 1.0, captures=1)
    assert [c.name for c in low.failures()] == ["battery for the segment, the way home and the reserve"]
    assert env.home_reserve_pct(np.array([0.0, -50.0, 0.0])) == pytest.approx(25.0)


def test_report_text_and_png(env, tmp_path):
    rep = check_route(env, np.array([[0.0, 0.0, 45.0], [40.0, 0.0, 60.0]]), start=np.array([0.0, -50.0, 0.0]),
                      battery_pct=90.0, captures=2, what="pre-flight", start_is_airborne=False)
    text = rep.text()
    assert text.startswith("Feasibility report: pre-flight") and "[FAIL] clearance above T1 (waypoints)" in text
    png = rep.write_png(tmp_path / "f.png")
    from PIL import Image

    img = Image.open(png)
    assert img.size[0] > 800 and img.size[1] > 400
    assert np.asarray(img.convert("L")).std() > 10   # a drawing, not a blank page
    rec = rep.to_record()
    assert rec["ok"] is False and rec["min_clearance_m"] == pytest.approx(15.0, abs=0.1)


def test_geofence_polygon_of_an_irregular_footprint():
    class M:
        vertices = np.array([[0, 0, 0], [100, 0, 0], [100, 50, 0], [0, 80, 0], [50, 60, 10]], float)

    poly = geofence_polygon(M, 10.0)
    from shapely.geometry import Point, Polygon

    p = Polygon(poly)
    assert p.is_valid and len(poly) <= 8
    assert p.contains(Point(-9.0, 40.0)) and not p.contains(Point(-11.0, 40.0))
