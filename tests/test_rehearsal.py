"""Closed-loop rehearsal end to end on a tiny generated scene: a box added at T2 is found,
explored and written into a result folder that ``evaluate`` scores."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

KEPT = (0.0, 0.0, 20.0, 20.0, 30.0)
ADDED = (-30.0, 25.0, 18.0, 14.0, 25.0)


@pytest.fixture(scope="module")
def scene_and_config(tmp_path_factory):
    from pathlib import Path

    from rehearsal_scenes import write_textured_bundle

    d = tmp_path_factory.mktemp("rehearsal")
    root = write_textured_bundle(d / "scene", [KEPT], [KEPT, ADDED], size=120.0, changes=[("c01", "added", ADDED)])
    base = yaml.safe_load((Path(__file__).resolve().parent.parent / "field_configs" / "rehearsal.yaml").read_text())
    base["camera"].update(width=320, height=240)  # low resolution: a fast test
    base["planning"].update(safe_height_m=70.0, sample_spacing_m=3.0)
    base["perception"].update(detect_scale=1.0)
    cfg = d / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(base))
    return root, cfg, d


@pytest.fixture(scope="module")
def flown(scene_and_config):
    from mission.rehearsal import run_rehearsal
    from planning.online import OnlineOptions

    root, cfg, d = scene_and_config
    out = d / "out"
    summary = run_rehearsal(root, cfg, out, options=OnlineOptions(bridge_spacing_m=15.0), quiet=True)
    return out, summary


def test_rehearsal_finds_the_added_box(scene_and_config, flown):
    from mission.evaluate import run_evaluate
    from mission.journal import SUMMARY_KEYS

    root, cfg, d = scene_and_config
    out, summary = flown
    for key in SUMMARY_KEYS:
        assert key in summary
    for name in ("summary.json", "changes.geojson", "path.geojson", "log.jsonl", "report.html", "report/top_down.png",
                 "config.resolved.yaml", "planner_state.json"):
        assert (out / name).is_file(), name
    assert len(list((out / "frames").glob("*.jpg"))) == summary["views_flown"]
    assert len(summary["changes"]) >= 1 and (out / summary["changes"][0]["hull"]).is_file()
    kinds = [json.loads(line)["kind"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert "target_done" in kinds and kinds[-1] == "end"
    # the flight's captures confirmed the reported area's evidence (perception.confirm)
    (conf,) = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()
               if json.loads(line)["kind"] == "confirmation"]
    kept = [a for a in conf["areas"] if a["kept"]]
    assert len(kept) >= len(summary["changes"]) and all(a["views"] >= 3 for a in kept)
    props = [f["properties"] for f in json.loads((out / "changes.geojson").read_text())["features"]]
    assert all(p["confirmation"]["kept"] and p["confirmation"]["voted"] >= 10 for p in props)
    # the new box stands clear of T1's building: its footprint is the octagon in the grid
    # of that building's walls (perception.footprint), about its evidence's hull in size
    # (the octagon bounds the points' 1st-99th percentiles: a few stray points left out)
    added = [p for p in props if p["kind"] == "added"]
    assert added and all(p["footprint"]["shape"] == "octagon" and abs(p["footprint"]["grid_deg"]) < 1.0
                         and p["volume_m3"] >= 0.9 * p["footprint"]["hull_volume_m3"] for p in added)
    # the flight's roof trim looked at it (perception.confirm.trim_roof), and the report says what the checks did
    assert all(p["roof_trim"]["cells"] >= 20 and not p["roof_trim"]["reverted"] for p in added)
    page = (out / "report.html").read_text()
    assert page.count("voted points from") == len(props) and "footprint: octagon" in page and "roof trim" in page
    assert summary["planner"]["modes"]["explore"] >= 1
    assert summary["planner"]["prior_seen_fraction"] == 1.0
    ev = run_evaluate(out, root)
    assert ev.detected == 1 and ev.matches[0].iou >= 0.3
    assert (out / "evaluation.json").is_file()
    # the flight took off from home, climbed and came back
    path = json.loads((out / "path.geojson").read_text())
    coords = np.array(path["features"][0]["geometry"]["coordinates"])
    assert np.allclose(coords[0], coords[-1])
    assert summary["flight_time_s"] > summary["path_length_m"] / 10.0
    # the flown track's clearance over the T2 world (the added 25 m box included): flown at
    # the 70 m plane, and logged
    cl = summary["t2_clearance"]
    assert 40.0 <= cl["min_m"] <= 70.5 and cl["below_limit"] == 0 and cl["samples"] > 100
    assert "t2_clearance" in kinds and "clearance_violation" not in kinds


def test_baseline_runs_through_the_same_loop(scene_and_config):
    from mission.rehearsal import run_rehearsal

    root, cfg, d = scene_and_config
    out = d / "rd3"
    s = run_rehearsal(root, cfg, out, method="rd3", max_stops=2, quiet=True, report=False)
    assert s["method"] == "rd3" and s["views_flown"] == 8  # 2 cells x 4 obliques
    assert s["prior_views"] % 4 == 0


def test_a_view_plane_too_low_for_the_scene_is_raised_and_reported(scene_and_config, tmp_path):
    """A site whose highest point (the 30 m box) the configured 40 m plane clears by less than
    vehicle.min_clearance_m (20 m) is flown at 50 m, said in summary.json, the log and the
    resolved config; a plane that would then exceed vehicle.max_altitude_m is refused."""
    from mission.errors import RevisitError
    from mission.rehearsal import run_rehearsal

    root, cfg, d = scene_and_config
    base = yaml.safe_load(cfg.read_text())
    base["planning"]["safe_height_m"] = 40.0
    base["vehicle"]["min_clearance_m"] = 20.0
    low = tmp_path / "low.yaml"
    low.write_text(yaml.safe_dump(base))
    out = tmp_path / "raised"
    s = run_rehearsal(root, low, out, method="rd3", max_stops=2, quiet=True, report=False)
    assert s["view_plane"] == {"configured_m": 40.0, "flown_m": 50.0, "scene_top_m": 30.0, "raised": True}
    assert yaml.safe_load((out / "config.resolved.yaml").read_text())["planning"]["safe_height_m"] == s["view_plane"]["flown_m"]
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert any(r["kind"] == "view_plane" for r in log)
    stops = [r for r in log if r["kind"] == "view"]
    assert stops and all(abs(r["position_enu"][2] - s["view_plane"]["flown_m"]) < 0.5 for r in stops)
    # the configured plane is kept where it clears the scene
    s2 = run_rehearsal(root, cfg, tmp_path / "kept", method="rd3", max_stops=1, quiet=True, report=False)
    assert s2["view_plane"]["raised"] is False and s2["view_plane"]["flown_m"] == 70.0
    base["vehicle"]["max_altitude_m"] = 45.0
    low.write_text(yaml.safe_dump(base))
    with pytest.raises(RevisitError, match="max_altitude_m"):
        run_rehearsal(root, low, tmp_path / "too-high", method="rd3", max_stops=1, quiet=True, report=False)


def test_rehearsal_user_errors(scene_and_config, tmp_path):
    from conftest import write_box_bundle
    from mission.errors import RevisitError
    from mission.rehearsal import run_rehearsal

    root, cfg, d = scene_and_config
    with pytest.raises(RevisitError, match="--method"):
        run_rehearsal(root, cfg, tmp_path / "x", method="nope")
    t1_only = write_box_bundle(tmp_path / "t1only", [KEPT], size=120.0)
    with pytest.raises(RevisitError, match="T2"):
        run_rehearsal(t1_only, cfg, tmp_path / "y")
    (tmp_path / "flight").mkdir()
    (tmp_path / "flight" / "log.jsonl").write_text("{}\n")
    with pytest.raises(RevisitError, match="not a rehearsal"):
        run_rehearsal(root, cfg, tmp_path / "flight")


def _records(out, kind):
    return [r for r in map(json.loads, (out / "log.jsonl").read_text().splitlines()) if r["kind"] == kind]


def test_a_fault_on_one_frame_does_not_end_the_rehearsal(scene_and_config, tmp_path, monkeypatch):
    """Perception raising something other than FrameError on one frame (a bug, a library
    edge case on an unseen scene): that frame is journalled with its traceback and the
    flight goes on to write every result."""
    from mission.rehearsal import run_rehearsal
    from perception.pipeline import ChangePerception

    original = ChangePerception.process

    def process(self, frame):
        if frame.view_id == 2:
            raise IndexError("index 7 is out of bounds for axis 0 with size 7")
        return original(self, frame)

    monkeypatch.setattr(ChangePerception, "process", process)
    root, cfg, _ = scene_and_config
    out = tmp_path / "out"
    s = run_rehearsal(root, cfg, out, max_stops=3, quiet=True, report=False)
    assert s["frame_faults"] == 1 and "aborted" not in s
    assert s["stops_flown"] == 3 and s["views_flown"] > 2  # the faulty frame among them
    err = _records(out, "frame_error")
    assert [e["view_id"] for e in err] == [2] and "IndexError" in err[0]["error"] and "process" in err[0]["traceback"]
    assert len(list((out / "frames").glob("*.jpg"))) == s["views_flown"] == len(_records(out, "frame"))
    assert json.loads((out / "summary.json").read_text())["frame_faults"] == 1


def test_a_fault_in_planning_lands_and_keeps_the_results(scene_and_config, tmp_path, monkeypatch):
    """The planner raising at the third stop ends the flight, but the result folder is
    whole (summary.json says why it ended), and the error names the folder."""
    from mission.errors import RevisitError
    from mission.rehearsal import run_rehearsal
    from planning.online import OnlinePlanner

    original = OnlinePlanner.observe
    calls = []

    def observe(self, *a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise ZeroDivisionError("boom")
        return original(self, *a, **k)

    monkeypatch.setattr(OnlinePlanner, "observe", observe)
    root, cfg, _ = scene_and_config
    out = tmp_path / "out"
    with pytest.raises(RevisitError, match=r"stopped at stop 2 .*ZeroDivisionError: boom.*" + str(out.name)):
        run_rehearsal(root, cfg, out, quiet=True, report=False)
    s = json.loads((out / "summary.json").read_text())
    assert s["aborted"] == {"reason": "ZeroDivisionError: boom", "at_stop": 2}
    assert s["stops_flown"] == 3 and s["path_length_m"] > 0  # the third stop was flown, then planning failed
    assert len(list((out / "frames").glob("*.jpg"))) == s["views_flown"]
    for name in ("path.geojson", "changes.geojson", "log.jsonl"):
        assert (out / name).is_file(), name
    err = _records(out, "rehearsal_error")
    assert len(err) == 1 and "observe" in err[0]["traceback"]
    assert _records(out, "end")  # the journal was closed properly


def test_replay_reproduces_the_flight_and_applies_a_new_config(scene_and_config, flown, tmp_path):
    """``revisit replay``: the flight's frames through perception and the tracker again.
    With the flight's own config it gives the flight's hulls; a config that changes
    perception changes them (here: a minimum change volume above the box's)."""
    from mission.evaluate import evaluate_result
    from mission.journal import validate_summary
    from mission.replay import run_replay

    root, cfg, d = scene_and_config
    src, summary = flown
    same = run_replay(src, tmp_path / "same", quiet=True)  # scene and config: the source's
    validate_summary(same)
    assert same["replay_of"] == str(src) and same["replay"]["frames"] == summary["views_flown"]
    assert same["views_flown"] == summary["views_flown"] and same["path_length_m"] == summary["path_length_m"]
    assert [c["volume_m3"] for c in same["changes"]] == pytest.approx([c["volume_m3"] for c in summary["changes"]], rel=1e-6)
    assert evaluate_result(tmp_path / "same", root).matches[0].iou == pytest.approx(
        evaluate_result(src, root).matches[0].iou, abs=1e-6)
    out = tmp_path / "same"
    assert len(list((out / "frames").glob("*_mask.png"))) == summary["views_flown"]
    assert (out / "report" / "top_down.png").is_file() and (out / "path.geojson").read_bytes() == (src / "path.geojson").read_bytes()
    log = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    src_log = [json.loads(line) for line in (src / "log.jsonl").read_text().splitlines()]
    kinds, src_kinds = [r["kind"] for r in log], [r["kind"] for r in src_log]
    assert kinds[0] == "replay_start" and kinds.count("target_done") == src_kinds.count("target_done") >= 1
    # the flight's log says where each closed area lay; the replay closed its own area there,
    # the same one (same id) with the same code and configuration
    done_src = [r for r in src_log if r["kind"] == "target_done"]
    done_rep = [r for r in log if r["kind"] == "target_done"]
    assert all(len(r["centroid_enu"]) == 3 for r in done_src)
    assert [r["closed"] for r in done_rep] == [r["target_id"] for r in done_src]

    strict = yaml.safe_load(cfg.read_text())
    strict["perception"]["min_change_volume_m3"] = 1.0e6
    strict_path = tmp_path / "strict.yaml"
    strict_path.write_text(yaml.safe_dump(strict))
    none = run_replay(src, tmp_path / "strict", scene_dir=root, config=strict_path, quiet=True, report=False)
    assert none["changes"] == [] and summary["changes"]


def test_replay_user_errors(scene_and_config, flown, tmp_path):
    from mission.errors import RevisitError
    from mission.replay import run_replay

    root, cfg, d = scene_and_config
    src, _ = flown
    with pytest.raises(RevisitError, match="not a finished result folder"):
        run_replay(tmp_path, tmp_path / "o1", quiet=True)
    with pytest.raises(RevisitError, match="source folder"):
        run_replay(src, src, quiet=True)
    (tmp_path / "taken").mkdir()
    (tmp_path / "taken" / "log.jsonl").write_text("{}\n")
    with pytest.raises(RevisitError, match="already holds"):
        run_replay(src, tmp_path / "taken", quiet=True)
    bad = tmp_path / "bad.yaml"
    bad.write_text("perception:\n  min_change_volume_m3: lots\n")
    from mission.config import ConfigError

    with pytest.raises(ConfigError, match="min_change_volume_m3"):
        run_replay(src, tmp_path / "o2", config=bad, quiet=True)
    # a frame image gone half-way: a clear error, and the partial folder's log says why
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    images = sorted((broken / "frames").glob("view_*_s*[0-9].jpg"))
    images[len(images) // 2].unlink()
    with pytest.raises(RevisitError, match="frame image missing"):
        run_replay(broken, tmp_path / "o3", scene_dir=root, quiet=True)
    last = json.loads((tmp_path / "o3" / "log.jsonl").read_text().splitlines()[-1])
    assert last["kind"] == "replay_failed" and last["frames"] == len(images) // 2
