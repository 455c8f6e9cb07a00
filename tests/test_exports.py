import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from mission.cli import app
from mission.errors import RevisitError
from mission.exports import mission_items
from mission.plan_cmd import run_plan
from planning.scene import Geo, SceneError
from planning.view import ViewSet, orientation_rotations


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    from tests.conftest import write_box_bundle

    root = tmp_path_factory.mktemp("exp")
    bundle = write_box_bundle(root / "tiny", [(0.0, 0.0, 20.0, 20.0, 30.0), (30.0, 25.0, 15.0, 10.0, 50.0)])
    out = root / "out"
    doc = run_plan(bundle, None, out)
    return out, doc


def test_plan_outputs_parse(planned):
    out, doc = planned
    names = {p.name for p in out.iterdir()}
    assert names >= {"views.json", "mission.plan", "mission.waypoints", "path.geojson", "prior_path.png",
                     "config.resolved.yaml", "log.jsonl"}
    views = json.loads((out / "views.json").read_text())
    assert views["rig"] == "five" and len(views["views"]) == len(doc["views"]) > 0
    assert len(views["tour_enu"]) * 5 == len(views["views"])
    events = [json.loads(line)["event"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert events[0] == "plan_start" and events[-1] == "plan_done" and "planned" in events
    assert (out / "prior_path.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert yaml.safe_load((out / "config.resolved.yaml").read_text())["rig"]["kind"] == "five"


def test_qgc_plan_schema(planned):
    out, doc = planned
    plan = json.loads((out / "mission.plan").read_text())
    assert plan["fileType"] == "Plan" and plan["version"] == 1 and plan["groundStation"] == "QGroundControl"
    mis = plan["mission"]
    assert mis["version"] == 2 and mis["firmwareType"] == 12 and len(mis["plannedHomePosition"]) == 3
    items = mis["items"]
    assert all(it["type"] == "SimpleItem" and len(it["params"]) == 7 for it in items)
    cmds = [it["command"] for it in items]
    assert cmds[0] == 22 and cmds[-1] == 20
    stops = len(doc["tour_enu"])
    assert cmds.count(16) == stops and cmds.count(2000) == stops
    assert [it["doJumpId"] for it in items] == list(range(1, len(items) + 1))
    wp = [it for it in items if it["command"] == 16]
    assert all(it["frame"] == 3 and it["Altitude"] == pytest.approx(120.0 - doc["home_enu"][2]) for it in wp)
    lat0, lon0 = mis["plannedHomePosition"][:2]
    assert all(abs(it["params"][4] - lat0) < 0.01 and abs(it["params"][5] - lon0) < 0.01 for it in wp)
    fence = plan["geoFence"]["polygons"][0]
    assert fence["inclusion"] and len(fence["polygon"]) >= 3
    assert len(plan["rallyPoints"]["points"]) == 1


def test_waypoints_load_with_pymavlink(planned):
    from pymavlink import mavwp

    out, _ = planned
    plan = json.loads((out / "mission.plan").read_text())["mission"]["items"]
    loader = mavwp.MAVWPLoader()
    n = loader.load(str(out / "mission.waypoints"))
    assert n == len(plan) + 1  # home + items
    w = [loader.wp(i) for i in range(n)]
    assert w[0].current == 1 and w[1].command == 22 and w[-1].command == 20
    for it, m in zip(plan, w[1:]):
        assert m.command == it["command"] and m.frame == it["frame"]
        if it["frame"] == 3:
            assert m.x == pytest.approx(it["params"][4], abs=1e-7) and m.z == pytest.approx(it["params"][6], abs=1e-3)


def test_geojson_is_wgs84(planned):
    out, doc = planned
    gj = json.loads((out / "path.geojson").read_text())
    line = gj["features"][0]
    assert line["geometry"]["type"] == "LineString"
    coords = np.array(line["geometry"]["coordinates"])
    assert np.allclose(coords[0], coords[-1])  # back home
    assert np.all(np.abs(coords[:, 0] - 24.9384) < 0.01) and np.all(np.abs(coords[:, 1] - 60.1699) < 0.01)  # lon, lat
    points = [f for f in gj["features"] if f["geometry"]["type"] == "Point"]
    assert len(points) == len(doc["views"])


def test_gimbal_mission_items_point_the_camera():
    geo = Geo(60.0, 25.0, 10.0)
    rot = orientation_rotations(30.0)
    views = ViewSet(np.tile([[10.0, 20.0, 120.0]], (5, 1)), rot, np.arange(5), np.zeros(5), np.zeros(5))
    items = mission_items(views, np.arange(5), "gimbal", geo, np.zeros(3), takeoff_alt_m=15.0)
    gimbal = [it for it in items if it.command == 1000]
    wps = [it for it in items if it.command == 16]
    assert [round(it.params[0]) for it in gimbal] == [-90, -60, -60, -60, -60]
    assert [round(it.params[3]) % 360 for it in wps] == [0, 90, 270, 0, 180]
    assert sum(it.command == 2000 for it in items) == 5
    with pytest.raises(ValueError, match="rig"):
        mission_items(views, np.arange(5), "three", geo, np.zeros(3))


def test_bad_inputs_give_clear_errors(tmp_path, box_bundle):
    runner = CliRunner()
    r = runner.invoke(app, ["plan", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "not found" in r.output and "Traceback" not in r.output
    bad = tmp_path / "bad.yaml"
    bad.write_text("planning:\n  safe_hieght_m: 100\n")
    r = runner.invoke(app, ["plan", str(box_bundle), "--config", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "safe_hieght_m" in r.output
    low = tmp_path / "low.yaml"
    low.write_text("planning:\n  safe_height_m: 55\n")
    with pytest.raises(RevisitError, match=r"min_clearance_m .*: set it to at least \d+ m"):
        run_plan(box_bundle, low, tmp_path / "o2")
    with pytest.raises(SceneError):
        run_plan(tmp_path, None, tmp_path / "o3")
