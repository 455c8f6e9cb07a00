"""Perception on tiny scenes: an added box is found where it is, a removed box's hull
overlaps its old volume, an unchanged scene yields no change cluster, bad frames raise
FrameError and leave the state untouched."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.geometry import Pose, project_points
from perception.pipeline import ChangePerception, FrameError, FrameInput, decode_jpeg
from perception.render import Renderer, Sun
from perception.track import TargetTracker, hull_iou
from planning.config import CameraConfig
from planning.view import rotation_from_heading_tilt
from perception_scenes import box_corners, box_mesh

CAM = CameraConfig(width=320, height=240)
KEPT = (0.0, 0.0, 20.0, 20.0, 30.0)
REMOVED = (30.0, -25.0, 16.0, 12.0, 20.0)
ADDED = (-25.0, 25.0, 18.0, 14.0, 25.0)
PARAMS = {"detect_scale": 1.0, "max_features": 3000}


def _views(n_rows: int = 2) -> list[np.ndarray]:
    ys = (-15.0, 15.0)[:n_rows]
    return [np.array([x, y, 70.0]) for y in ys for x in (-30.0, -15.0, 0.0, 15.0, 30.0)]


def fly(t1, t2, views, seed: int = 0, params=None):
    """Capture T2 along ``views`` (nadir), report noisy poses, run perception + tracking."""
    rng = np.random.default_rng(seed)
    world = Renderer(t2, "none", Sun(azimuth_deg=200, elevation_deg=40, shadows=True))
    cp = ChangePerception(t1, CAM, PARAMS if params is None else params)
    tracker = TargetTracker(phi=0.3)
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    results = []
    for i, p in enumerate(views):
        rgb = world.render(CAM, p, R).rgb
        dR = cv2.Rodrigues(rng.normal(0, np.radians(0.5), 3).reshape(3, 1))[0]
        res = cp.process(FrameInput(i, rgb, p + rng.normal(0, 1.0, 3), dR @ R, float(i)))
        tracker.update(res.clusters, p)
        results.append((p, res))
    return cp, tracker, results


@pytest.fixture(scope="module")
def changed_flight():
    t1 = box_mesh([KEPT, REMOVED], size=120, jitter=0.2)
    t2 = box_mesh([KEPT, ADDED], size=120, seed=3)
    return fly(t1, t2, _views(2))


def _targets(tracker):
    return ([tracker.current] if tracker.current is not None else []) + tracker.queue + tracker.done


def test_added_box_is_found_where_it_is(changed_flight):
    _, tracker, _ = changed_flight
    truth = box_corners(*ADDED)
    best = max(_targets(tracker), key=lambda t: hull_iou(t.points, truth))
    assert best.kind == "added"
    assert np.linalg.norm(best.centroid[:2] - np.array(ADDED[:2])) < 5.0
    assert hull_iou(best.points, truth) > 0.6


def test_removed_box_hull_overlaps_the_old_volume(changed_flight):
    _, tracker, _ = changed_flight
    truth = box_corners(*REMOVED)
    best = max(_targets(tracker), key=lambda t: hull_iou(t.points, truth))
    assert best.kind == "removed"
    assert hull_iou(best.points, truth) > 0.7


def test_kept_box_is_not_a_target(changed_flight):
    _, tracker, _ = changed_flight
    kept = box_corners(*KEPT)
    assert all(hull_iou(t.points, kept) < 0.05 for t in _targets(tracker))
    assert len(_targets(tracker)) == 2


def test_geometry_refines_the_pose_and_masks_the_changes(changed_flight):
    _, _, results = changed_flight
    aligned = [r for _, r in results if r.stats.get("aligned")]
    assert len(aligned) >= len(results) - 2
    assert all(r.stats["fitness"] > 0.85 for r in aligned)
    err = [np.linalg.norm(r.refined_position - p) for p, r in results if r.stats.get("aligned")]
    assert np.median(err) < 1.5
    # the frame looking straight at the added box masks it, and the masks stay small
    p, last = results[5]
    assert last.diff_mask.shape == (CAM.height, CAM.width) and last.diff_mask.dtype == bool
    assert max(r.diff_mask.mean() for _, r in results) < 0.3


def test_unchanged_scene_gives_no_change_cluster():
    t1 = box_mesh([KEPT, REMOVED], size=120, jitter=0.2)
    t2 = box_mesh([KEPT, REMOVED], size=120, seed=3)
    _, tracker, results = fly(t1, t2, _views(1), seed=1)
    assert all(not r.clusters for _, r in results)
    assert tracker.current is None and not tracker.queue
    assert all(r.diff_mask.mean() < 0.02 for _, r in results)


def _good_frame(view_id=0):
    t2 = box_mesh([KEPT], size=120, seed=3)
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    p = np.array([0.0, 0.0, 70.0])
    rgb = Renderer(t2, "none").render(CAM, p, R).rgb
    return FrameInput(view_id, rgb, p, R, 0.0)


def test_bad_frames_raise_frame_error_and_keep_the_state():
    t1 = box_mesh([KEPT], size=120, jitter=0.2)
    cp = ChangePerception(t1, CAM, PARAMS)
    good = _good_frame()
    cp.process(good)
    n = len(cp.frames)
    ok, buf = cv2.imencode(".jpg", good.rgb)
    jpeg = buf.tobytes()
    assert decode_jpeg(jpeg).shape == good.rgb.shape
    with pytest.raises(FrameError, match="truncated|decode"):
        FrameInput.from_jpeg(1, jpeg[: len(jpeg) // 2], good.position, good.rotation)
    with pytest.raises(FrameError, match="decode"):
        FrameInput.from_jpeg(1, b"\xff\xd8 not a jpeg at all" * 10, good.position, good.rotation)
    with pytest.raises(FrameError, match="camera is 320x240"):
        cp.process(FrameInput(2, cv2.resize(good.rgb, (160, 120)), good.position, good.rotation))
    with pytest.raises(FrameError, match="outside the scene"):
        cp.process(FrameInput(3, good.rgb, np.array([5000.0, 0.0, 70.0]), good.rotation))
    with pytest.raises(FrameError, match="rotation"):
        cp.process(FrameInput(4, good.rgb, good.position, 2.0 * good.rotation))
    with pytest.raises(FrameError, match="position"):
        cp.process(FrameInput(5, good.rgb, np.array([np.nan, 0.0, 70.0]), good.rotation))
    assert len(cp.frames) == n
    # the flight goes on
    res = cp.process(FrameInput(6, good.rgb, good.position + np.array([12.0, 0.0, 0.0]), good.rotation))
    assert res.view_id == 6 and len(cp.frames) == n + 1


CARS = [(x, y, 4.5, 2.2, 1.5, "vehicle") for x in (-32.0, -27.0, -22.0, -17.0) for y in (19.5, 22.5, 25.5, 28.5, 31.5)]


@pytest.mark.parametrize("tall_m, found", [(6.0, True), (float("inf"), False)])
def test_a_building_on_a_former_car_park_is_found_whole(tall_m, found):
    """T1 vehicles are 'don't care' (they move), but not under a new building: T2 points
    25 m in front of a T1 car are no parked car. With the exemption off (inf), the car
    pixels cut the roof's masks and its triangulated points apart."""
    t1 = box_mesh([KEPT] + CARS, size=120, jitter=0.2)
    t2 = box_mesh([KEPT, ADDED], size=120, seed=3)
    _, tracker, _ = fly(t1, t2, _views(2), params={**PARAMS, "vehicle_tall_m": tall_m})
    truth = box_corners(*ADDED)
    best = max(_targets(tracker), key=lambda t: hull_iou(t.points, truth), default=None)
    iou = 0.0 if best is None else hull_iou(best.points, truth)
    assert (iou > 0.6) is found


def test_a_view_judges_only_where_a_partner_overlaps(changed_flight):
    """``ViewRecord.judged``: the first frame has no partner and judges nothing beyond its
    (empty) mask; a later one judges where its partners' images reach, the mask included."""
    cp, _, _ = changed_flight
    rec = cp.frames[-1].record
    assert rec.judged is not None and rec.judged.shape == rec.mask.shape
    assert not (rec.mask & ~rec.judged).any()
    assert 0.5 < rec.judged.mean() < 0.95  # not the strips beyond the partners' footprints
    t1 = box_mesh([KEPT], size=120, jitter=0.2)
    first = ChangePerception(t1, CAM, PARAMS)
    first.process(_good_frame())
    r0 = first.frames[-1].record
    assert not r0.judged.any() and not r0.mask.any()


def test_the_stereo_cue_is_off_by_default_and_quiet_where_nothing_changed():
    """The experimental dense-stereo cue (``stereo_cue``, docs/perception.md step 5b): off by
    default; on, it matches the nadir pairs and marks (almost) nothing of an unchanged scene."""
    t1 = box_mesh([KEPT, REMOVED], size=120, jitter=0.2)
    t2 = box_mesh([KEPT, REMOVED], size=120, seed=3)
    _, _, plain = fly(t1, t2, _views(1)[:3], seed=1)
    assert all("stereo_fraction" not in r.stats for _, r in plain)
    _, _, quiet = fly(t1, t2, _views(1), seed=1, params={**PARAMS, "stereo_cue": True})
    assert all(not r.clusters for _, r in quiet)
    stereo = [r.stats["stereo_fraction"] for _, r in quiet if "stereo_fraction" in r.stats]
    assert len(stereo) >= 3 and max(stereo) < 0.02


def test_the_roof_sweep_finds_the_added_roof_and_nothing_where_nothing_changed():
    """The experimental roof sweep (``roof_sweep``, docs/perception.md step 5c) in the
    pipeline: its points lie on the added box's roof (25 m) and the box is still found
    where it is; over an unchanged scene it adds no cluster."""
    params = {**PARAMS, "roof_sweep": True}
    t1 = box_mesh([KEPT, REMOVED], size=120, jitter=0.2)
    cp, tracker, results = fly(t1, box_mesh([KEPT, ADDED], size=120, seed=3), _views(2), params=params)
    swept = np.concatenate([f.record.t2_swept for f in cp.frames])
    assert sum(r.stats.get("sweep_points", 0) for _, r in results) == len(swept) > 20
    assert np.mean(np.abs(swept[:, 2] - ADDED[4]) < 1.5) > 0.8
    x, y, sx, sy, _ = ADDED
    assert np.mean((np.abs(swept[:, 0] - x) < sx / 2 + 1) & (np.abs(swept[:, 1] - y) < sy / 2 + 1)) > 0.8
    best = max(hull_iou(t.points, box_corners(*ADDED)) for t in _targets(tracker))
    assert best > 0.5
    _, quiet_tracker, quiet = fly(t1, box_mesh([KEPT, REMOVED], size=120, seed=3), _views(1), seed=1, params=params)
    assert all(not r.clusters for _, r in quiet) and quiet_tracker.current is None


def test_pair_partners_come_from_further_back_when_the_latest_captures_cannot_pair():
    """``partner_history``: captures are kept for pairing up to that many; the newest valid
    partner is taken, and one far back is used when the latest are too close (an
    exploration stop a few metres from the last one) -- with 16 kept it was gone."""
    from types import SimpleNamespace

    from perception.geometry import Pose

    t1 = box_mesh([KEPT], size=120, jitter=0.2)
    cp, _, _ = fly(t1, t1, _views(1), params={**PARAMS, "partner_history": 3})
    assert cp.history == 3 and len(cp.frames) == 3  # five processed, three kept
    cp = ChangePerception(t1, CAM, PARAMS)
    assert cp.history == 48
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    old = SimpleNamespace(view_id=0, pose=Pose(np.array([15.0, 0.0, 70.0]), R))
    near = [SimpleNamespace(view_id=i, pose=Pose(np.array([2.0, 0.0, 70.0]), R)) for i in range(1, 31)]
    cp.frames = [old] + near
    got = cp._partners(Pose(np.array([0.0, 0.0, 70.0]), R))
    assert [f.view_id for f in got] == [0]  # 2 m baselines are below min_baseline_m
    cp.frames = [SimpleNamespace(view_id=40, pose=Pose(np.array([-12.0, 0.0, 70.0]), R))] + near + [old]
    assert [f.view_id for f in cp._partners(Pose(np.array([0.0, 0.0, 70.0]), R))] == [0, 40]  # newest first


def test_vegetation_replaced_marks_cleared_trees_not_standing_ones():
    """T1 shows trees (green, labelled vegetation) across the image; the capture shows them
    on the left, a grey roof in the middle and a red one on the right, with specks of grey
    among the standing trees. Only the roofs over T1 trees are 'replaced'; grey ground T1
    labels terrain is not, nor what the dense check found inconsistent with T1 (cleared
    ground under the canopy); a T1 whose trees are not green (a winter reconstruction)
    gives nothing."""
    from perception.detect import excess_green, vegetation_replaced
    from planning.config import LABEL_ID

    veg = LABEL_ID["vegetation"]
    h, w = 60, 90
    rng = np.random.default_rng(0)
    t1 = np.zeros((h, w, 3), np.uint8)
    t1[...] = (60, 120, 45)  # foliage
    t1 = np.clip(t1 + rng.integers(-15, 15, (h, w, 3)), 0, 255).astype(np.uint8)
    label = np.full((h, w), veg, np.int8)
    label[:, 80:] = LABEL_ID["terrain"]
    cap = t1.copy()
    cap[:, 30:55] = (120, 120, 125)  # grey roof
    cap[:, 55:80] = (150, 70, 60)  # red roof
    cap[:, 80:] = (110, 110, 110)  # T1 terrain, grey in both
    cap[10, 10] = cap[40, 20] = (120, 120, 120)  # specks in the standing trees
    assert excess_green(t1)[:, :30].min() > 0.2 and abs(excess_green(cap)[:, 40].mean()) < 0.03
    out = vegetation_replaced(cap, t1, label, veg)
    assert out[:, 32:78].mean() > 0.95  # both roofs
    assert not out[:, :28].any() and not out[:, 82:].any()
    inconsistent = np.zeros((h, w), bool)
    inconsistent[:, 55:80] = True  # the dense check: that surface lies metres off T1's canopy
    out = vegetation_replaced(cap, t1, label, veg, inconsistent=inconsistent)
    assert out[:, 32:53].mean() > 0.95 and not out[:, 55:].any()
    brown = np.full_like(t1, (110, 90, 70))
    assert not vegetation_replaced(cap, brown, label, veg).any()


def test_an_uncovered_partner_checks_what_the_newest_partners_cannot_see():
    """``uncovered_partner``: the two newest captures lie east of the capture and their
    images do not hold the added roof to its west; an older capture over the roof does.
    Without the option the roof has no dense vote and is not masked; with it the older
    capture is paired for those pixels only -- the roof is masked, and every pixel the
    geometric cue found with the newest partners stays found (it speaks for no pixel they
    voted on)."""
    t1 = box_mesh([KEPT], size=120, jitter=0.2)
    t2 = box_mesh([KEPT, ADDED], size=120, seed=3)
    world = Renderer(t2, "none", Sun(azimuth_deg=200, elevation_deg=40, shadows=True))
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    views = [np.array(v) for v in [(-25.0, 25.0, 70.0), (20.0, -10.0, 70.0), (24.0, 4.0, 70.0), (-6.0, 14.0, 70.0)]]
    frames = [FrameInput(i, world.render(CAM, p, R).rgb, p, R, float(i)) for i, p in enumerate(views)]
    x, y, sx, sy, h = ADDED
    g = np.stack(np.meshgrid(np.linspace(x - sx / 2 + 1, x + sx / 2 - 1, 20),
                             np.linspace(y - sy / 2 + 1, y + sy / 2 - 1, 20)), -1).reshape(-1, 2)
    masks, geo, stats = {}, {}, {}
    for on in (False, True):
        cp = ChangePerception(t1, CAM, {**PARAMS, "uncovered_partner": on})
        for f in frames:
            res = cp.process(f)
        masks[on], geo[on], stats[on] = res.diff_mask, res.geometry_mask, res.stats
        u, v, _ = project_points(np.c_[g, np.full(len(g), h)], cp.K, Pose(views[-1], R))
        assert ((u >= 0) & (u < CAM.width) & (v >= 0) & (v < CAM.height)).all()  # the roof is in view
        roof = masks[on][np.round(v).astype(int), np.round(u).astype(int)]
        stats[on]["roof"] = roof.mean()
    assert stats[False]["partners"] == stats[True]["partners"] == 2
    assert "uncovered_partner" not in stats[False] and stats[False]["roof"] < 0.2
    assert stats[True]["uncovered_partner"]["view"] == 0 and stats[True]["uncovered_partner"]["aligned"]
    assert stats[True]["roof"] > 0.9
    assert not (geo[False] & ~geo[True]).any()
