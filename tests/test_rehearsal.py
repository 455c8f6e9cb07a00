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


def test_rehearsal_finds_the_added_box(scene_and_config):
    from mission.evaluate import run_evaluate
    from mission.journal import SUMMARY_KEYS
    from mission.rehearsal import run_rehearsal
    from planning.online import OnlineOptions

    root, cfg, d = scene_and_config
    out = d / "out"
    summary = run_rehearsal(root, cfg, out, options=OnlineOptions(bridge_spacing_m=15.0), quiet=True)
    for key in SUMMARY_KEYS:
        assert key in summary
    for name in ("summary.json", "changes.geojson", "path.geojson", "log.jsonl", "report.html", "report/top_down.png",
                 "config.resolved.yaml", "planner_state.json"):
        assert (out / name).is_file(), name
    assert len(list((out / "frames").glob("*.jpg"))) == summary["views_flown"]
    assert len(summary["changes"]) >= 1 and (out / summary["changes"][0]["hull"]).is_file()
    kinds = [json.loads(line)["kind"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert "target_done" in kinds and kinds[-1] == "end"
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


def test_baseline_runs_through_the_same_loop(scene_and_config):
    from mission.rehearsal import run_rehearsal

    root, cfg, d = scene_and_config
    out = d / "rd3"
    s = run_rehearsal(root, cfg, out, method="rd3", max_stops=2, quiet=True, report=False)
    assert s["method"] == "rd3" and s["views_flown"] == 8  # 2 cells x 4 obliques
    assert s["prior_views"] % 4 == 0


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
