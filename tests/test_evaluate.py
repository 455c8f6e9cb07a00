"""Evaluation: volume IoU, one-to-one matching, result-folder scoring."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh


def _box(c, s):
    b = trimesh.creation.box(s)
    b.apply_translation(c)
    return b


def test_volume_iou_identity_disjoint_and_half():
    from mission.evaluate import volume_iou

    a = _box((0, 0, 5), (10, 10, 10))
    assert volume_iou(a.vertices, a.faces, a.vertices, a.faces) == pytest.approx(1.0, abs=1e-9)
    b = _box((30, 0, 5), (10, 10, 10))
    assert volume_iou(a.vertices, a.faces, b.vertices, b.faces) == 0.0
    c = _box((5, 0, 5), (10, 10, 10))  # overlap 500 of 1000 + 1000 - 500
    assert volume_iou(a.vertices, a.faces, c.vertices, c.faces) == pytest.approx(1.0 / 3.0, rel=1e-6)
    # unshared vertices (a PLY as written per face) still count as a closed mesh
    tri = a.vertices[a.faces].reshape(-1, 3)
    faces = np.arange(len(tri)).reshape(-1, 3)
    assert volume_iou(tri, faces, a.vertices, a.faces) == pytest.approx(1.0, abs=1e-9)


def test_matching_is_one_to_one():
    from mission.evaluate import match_changes

    ious = np.array([[0.9, 0.8], [0.85, 0.0], [0.0, 0.05]])
    pairs = match_changes(ious, iou_min=0.1)
    assert sorted(pairs) == [(0, 1), (1, 0)]  # total 1.65 beats 0.9 + 0.0


def test_evaluate_result_folder(tmp_path):
    from conftest import write_box_bundle
    from mission.evaluate import run_evaluate
    from mission.journal import Journal

    scene = write_box_bundle(tmp_path / "scene", [(0, 0, 20, 20, 30)], size=200.0)
    import yaml

    (scene / "changes").mkdir()
    gt1, gt2 = _box((40, 40, 10), (20, 20, 20)), _box((-50, -50, 5), (16, 16, 10))
    gt1.export(scene / "changes" / "c01.ply")
    gt2.export(scene / "changes" / "c02.ply")
    m = yaml.safe_load((scene / "scene.yaml").read_text())
    m["changes"] = [{"id": "c01", "kind": "added", "hull": "changes/c01.ply"},
                    {"id": "c02", "kind": "removed", "hull": "changes/c02.ply"}]
    (scene / "scene.yaml").write_text(yaml.safe_dump(m))
    from planning.scene import Geo

    out = tmp_path / "out"
    j = Journal(out)
    far = _box((80, -80, 5), (10, 10, 10))  # a false detection
    recs = j.write_hulls([(gt1.vertices, gt1.faces), (far.vertices, far.faces)], Geo(60.1699, 24.9384, 12.0))
    j.write_summary({"scene": "tiny", "views_flown": 12, "path_length_m": 900.0, "flight_time_s": 120.0, "prior_views": 10,
                     "changes": [r.summary_entry() for r in recs],
                     "timing_s": {"prior_planning": 1.0, "nbv_step_mean": 0.01, "perception_frame_mean": 0.5}})
    j.close()
    ev = run_evaluate(out, scene)
    assert (ev.n_gt, ev.detected, ev.missed, ev.false) == (2, 1, 1, 1)
    assert ev.matches[0].iou == pytest.approx(1.0, abs=1e-6) and ev.matches[1].iou == 0.0
    assert ev.mean_iou == pytest.approx(0.5, abs=1e-6)
    data = json.loads((out / "evaluation.json").read_text())
    assert data["detected"] == 1 and data["views"] == 12


def test_evaluate_errors(tmp_path):
    from mission.errors import RevisitError
    from mission.evaluate import evaluate_result

    with pytest.raises(RevisitError, match="not a result folder"):
        evaluate_result(tmp_path, tmp_path)
