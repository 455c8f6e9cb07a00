"""mission.journal: the result folder contract (shared/design/scene-bundle.md), written as
the flight goes and readable after a crash."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from mission.bus import encode_jpeg
from mission.journal import (SUMMARY_KEYS, Journal, JournalError, read_result, repair_log, replay)
from planning.scene import Geo

GEO = Geo(60.1699, 24.9384, 12.0)


def _box(center, size):
    b = trimesh.creation.box(size)
    b.apply_translation(center)
    return np.asarray(b.vertices), np.asarray(b.faces)


def _summary(changes):
    return {"scene": "tiny", "views_flown": 12, "path_length_m": 812.5, "flight_time_s": 301.0, "prior_views": 9,
            "changes": changes, "timing_s": {"prior_planning": 1.2, "nbv_step_mean": 0.03, "perception_frame_mean": 0.4}}


def test_result_folder_contract(tmp_path: Path):
    out = tmp_path / "out"
    j = Journal(out)
    j.record("start", scene="tiny", n_prior=9)
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(40, 3)) * [4, 3, 2] + [30, -20, 8]  # a point cloud: hull taken
    hulls = [_box((10.0, 5.0, 7.5), (10.0, 8.0, 15.0)), (pts, None)]
    recs = j.write_hulls(hulls, GEO)
    assert [r.id for r in recs] == ["change_001", "change_002"]
    assert recs[0].volume_m3 == pytest.approx(1200.0)
    assert recs[0].centroid_enu == pytest.approx((10.0, 5.0, 7.5))
    for r in recs:
        m = trimesh.load(out / r.hull, force="mesh")
        assert m.is_watertight and m.is_volume and m.volume == pytest.approx(r.volume_m3, rel=1e-6)
    # a later, smaller set replaces the earlier one (stale PLYs removed)
    recs = j.write_hulls(hulls[:1], GEO)
    assert sorted(p.name for p in (out / "changes").glob("*.ply")) == ["change_001.ply"]

    gj = json.loads((out / "changes.geojson").read_text())
    assert gj["type"] == "FeatureCollection" and len(gj["features"]) == 1
    f = gj["features"][0]
    assert f["geometry"]["type"] == "Polygon"
    assert set(f["properties"]) >= {"id", "volume_m3", "centroid_enu", "height_range_m"}
    assert f["properties"]["height_range_m"] == pytest.approx([0.0, 15.0])
    from shapely.geometry import shape
    poly = shape(f["geometry"])
    assert poly.is_valid and poly.exterior.is_ccw
    lon, lat = poly.centroid.x, poly.centroid.y
    back = GEO.geodetic2enu(np.array([[lat, lon, 12.0]]))[0]
    assert back[:2] == pytest.approx([10.0, 5.0], abs=0.05)

    path = np.array([[0, 0, 20], [100, 0, 120], [100, 50, 120]], float)
    length = j.write_path(path, GEO)
    assert length == pytest.approx(np.hypot(100, 100) + 50)
    pj = json.loads((out / "path.geojson").read_text())
    ls = shape(pj["features"][0]["geometry"])
    assert ls.geom_type == "LineString" and len(ls.coords) == 3
    lon, lat, alt = pj["features"][0]["geometry"]["coordinates"][1]
    assert GEO.geodetic2enu(np.array([[lat, lon, alt]]))[0] == pytest.approx([100, 0, 120], abs=1e-3)

    summary = j.write_summary({**_summary([r.summary_entry() for r in recs]), "extra_key": np.float32(2.5)})
    s = json.loads((out / "summary.json").read_text())
    assert set(SUMMARY_KEYS) <= set(s) and s["extra_key"] == 2.5 and s == summary
    assert s["changes"][0]["hull"] == "changes/change_001.ply"
    with pytest.raises(JournalError, match="timing_s.nbv_step_mean"):
        j.write_summary({**_summary([]), "timing_s": {"prior_planning": 1.0, "perception_frame_mean": 0.1}})
    with pytest.raises(JournalError, match="changes\\[0\\].volume_m3"):
        j.write_summary(_summary([{"id": "c", "hull": "x", "centroid_enu": [0, 0, 0]}]))
    with pytest.raises(JournalError, match="flat"):
        j.write_hulls([(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float), None)], GEO)
    j.close()
    kinds = [r["kind"] for r in replay(out)]
    assert kinds == ["start", "hulls", "hulls", "summary"]
    assert not list(out.glob("**/.*.tmp"))  # no temporary left behind


def test_write_frame_files(tmp_path: Path):
    j = Journal(tmp_path / "out")
    img = np.zeros((24, 32, 3), np.uint8)
    img[:, 16:] = (0, 255, 0)
    mask = np.zeros((24, 32), bool)
    mask[5:10, 5:10] = True
    meta = {"pose": {"position_enu": [1.0, 2.0, 120.0], "rotation_cam2world": np.eye(3)}, "match": {"inliers": np.int64(57)}}
    files = j.write_frame(4, 11, encode_jpeg(img), meta, diff_mask=mask, t1_render=img)
    import cv2
    m = cv2.imread(str(tmp_path / "out" / files.mask), cv2.IMREAD_UNCHANGED)
    assert m.shape == (24, 32) and m[7, 7] == 255 and m[0, 0] == 0
    assert cv2.imread(str(tmp_path / "out" / files.t1_render)).shape == (24, 32, 3)
    side = json.loads((tmp_path / "out" / files.meta).read_text())
    assert side["view_id"] == 4 and side["match"]["inliers"] == 57 and side["pose"]["rotation_cam2world"][1][1] == 1.0
    rec = list(replay(tmp_path / "out"))[-1]
    assert rec["kind"] == "frame" and rec["image"] == "frames/view_00004_s00011.jpg"
    with pytest.raises(JournalError, match="not JPEG"):
        j.write_frame(5, 12, b"PNG....", {})
    res = read_result(tmp_path / "out")
    assert res["frames"][0]["seq"] == 11 and res["summary"] is None
    j.close()
    # a second run into the same folder (make demo twice) starts clean, keeping foreign files
    (tmp_path / "out" / "notes.txt").write_text("mine")
    j2 = Journal(tmp_path / "out", overwrite=True)
    assert list(replay(tmp_path / "out")) == [] and not list((tmp_path / "out" / "frames").iterdir())
    assert (tmp_path / "out" / "notes.txt").read_text() == "mine"
    j2.close()


def test_truncated_log_after_a_crash_and_resume(tmp_path: Path):
    out = tmp_path / "out"
    # a real crash: a child process journals, then dies by SIGKILL mid-way through a line
    code = f"""
import os, sys
sys.path.insert(0, {str(Path(__file__).resolve().parent.parent)!r})
from mission.journal import Journal
j = Journal({str(out)!r})
for i in range(5):
    j.record("view", view_id=i, pending=[i + 1, i + 2])
j._fh.write(b'{{"t": 1.0, "kind": "view", "view_id": 5, "pend')
j._fh.flush()
os.kill(os.getpid(), 9)
"""
    proc = subprocess.run([sys.executable, "-c", code], timeout=60)
    assert proc.returncode == -9
    recs = list(replay(out))
    assert [r["view_id"] for r in recs] == [0, 1, 2, 3, 4]
    with pytest.raises(JournalError, match="resume"):
        Journal(out)
    j = Journal(out, resume=True)  # cuts the torn line, appends after it
    j.record("resume", from_view=5)
    j.close()
    recs = list(replay(out))
    assert [r["kind"] for r in recs] == ["view"] * 5 + ["resume"]
    # a record cut just before its newline is kept, not thrown away
    with open(out / "log.jsonl", "ab") as fh:
        fh.write(b'{"t": 2.0, "kind": "end"}')
    assert repair_log(out / "log.jsonl") == 0
    assert list(replay(out))[-1]["kind"] == "end"
    # corruption in the middle is not silently skipped
    lines = (out / "log.jsonl").read_bytes().split(b"\n")
    lines[2] = b"garbage"
    (out / "log.jsonl").write_bytes(b"\n".join(lines))
    with pytest.raises(JournalError, match=":3: corrupt"):
        list(replay(out))
