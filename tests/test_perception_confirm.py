"""The flight's confirmation of change areas (perception.confirm) on rendered T1 geometry
with exact masks: a change every view masks is kept, an artefact masked by one view only
is dropped, what no view could judge is kept, and new structure another area found
hides what lies behind it."""

from __future__ import annotations

import numpy as np

from perception.confirm import ConfirmParams, FlightView, confirm_areas
from perception.detect import hull_silhouettes
from perception.extract import Occluder
from perception.geometry import Pose
from perception.render import Renderer
from perception_scenes import box_corners, box_mesh
from planning.config import CameraConfig
from planning.view import intrinsics_matrix, rotation_from_heading_tilt

CAM = CameraConfig(width=240, height=180, hfov_deg=70.0)
K = intrinsics_matrix(CAM)
SHAPE = (CAM.height, CAM.width)
# three stations, each a nadir and a tilted view: six views that see the whole block
POSES = [(x, y, heading, tilt) for (x, y) in [(0.0, 0.0), (-35.0, 10.0), (35.0, -10.0)]
         for heading, tilt in [(0.0, 0.0), (90.0 if x <= 0 else 270.0, 30.0)]]
REMOVED = box_corners(-25, 0, 16, 16, 12)   # T1 building gone in T2: every view masks it
STANDING = box_corners(25, 0, 16, 16, 12)   # T1 building unchanged: one view masks its roof


def _roof(corners, step=2.0):
    lo, hi = corners.min(0), corners.max(0)
    xs, ys = np.meshgrid(np.arange(lo[0] + 1, hi[0] - 1 + 1e-9, step), np.arange(lo[1] + 1, hi[1] - 1 + 1e-9, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, hi[2])], 1)


def _flight(artefact_view: int = 0, judged=None):
    t1 = box_mesh([(-25, 0, 16, 16, 12), (25, 0, 16, 16, 12)])
    r = Renderer(t1, lighting="none")
    views = []
    for i, (x, y, heading, tilt) in enumerate(POSES):
        pos = np.array([x, y, 120.0])
        rot = rotation_from_heading_tilt(heading, tilt)[0]
        pose = Pose(pos, rot)
        sets = [REMOVED] + ([STANDING] if i == artefact_view else [])
        mask = hull_silhouettes(sets, K, pos, rot, SHAPE)
        views.append(FlightView.of(i, pose, mask, None if judged is None else judged(i)))
    return t1, r.scene, views


def test_a_change_every_view_masks_is_kept_an_artefact_of_one_view_is_not():
    t1, scene, views = _flight()
    removed, standing = confirm_areas([_roof(REMOVED), _roof(STANDING)], views, K, scene)
    assert removed.kept and removed.share > 0.9 and removed.views >= 5
    assert not standing.kept and standing.voted >= 10 and standing.share < 0.1
    assert standing.views >= 5  # (nearly) all saw it; one masked it
    # masked by two views of six, a third: confirmed
    t1, scene, views2 = _flight(artefact_view=-1)
    views2[0] = _flight(artefact_view=0)[2][0]
    views2[1] = _flight(artefact_view=1)[2][1]
    (two,) = confirm_areas([_roof(STANDING)], views2, K, scene)
    assert two.kept and two.share > 0.9


def test_points_no_view_could_judge_are_kept_as_they_are():
    # the views compared only the image's left quarter (partners overlapped no more): the
    # standing building's artefact stands right of it in every image
    uu = np.arange(CAM.width)[None, :].repeat(CAM.height, 0)
    t1, scene, views = _flight(judged=lambda i: uu < CAM.width // 4)
    (standing,) = confirm_areas([_roof(STANDING)], views, K, scene)
    assert standing.kept and standing.voted < ConfirmParams().min_voted
    # far outside every image: no vote at all
    (far,) = confirm_areas([_roof(STANDING) + [500.0, 0.0, 0.0]], views, K, scene)
    assert far.kept and far.voted == 0 and far.views == 0


def test_a_view_through_new_structure_does_not_vote():
    t1, scene, views = _flight(artefact_view=-1)  # no view masks the standing building
    target = _roof(STANDING) - [0.0, 0.0, 11.0]  # points 1 m over the ground beside it ...
    target[:, 0] -= 15.0  # ... in the street west of it, which no view masks
    (plain,) = confirm_areas([target], views, K, scene)
    assert not plain.kept
    # a tall new tower over that street (another area's find) hides it from every view:
    # nothing votes, so nothing refutes it
    tower = Occluder.from_points(box_corners(target[:, 0].mean(), 0, 14, 18, 60))
    (hidden,) = confirm_areas([target], views, K, scene, occluders=[(1, tower)])
    assert hidden.voted < plain.voted
    # the area's own new structure does not hide it
    (own,) = confirm_areas([target], views, K, scene, occluders=[(0, tower)])
    assert own.voted == plain.voted


def test_flight_view_packs_its_masks():
    mask = np.zeros(SHAPE, bool)
    mask[10:20, 7:131] = True
    fv = FlightView.of(3, Pose(np.zeros(3), np.eye(3)), mask, ~mask)
    assert fv.mask_bits.nbytes * 8 >= mask.size and fv.mask_bits.nbytes < mask.size / 7
    assert np.array_equal(fv.mask(), mask) and np.array_equal(fv.judged(), ~mask)
    assert FlightView.of(4, Pose(np.zeros(3), np.eye(3)), mask, None).judged() is None


def test_the_area_being_explored_is_refuted_mid_flight_only_by_evidence():
    """``perception.track.refute_current``: after ``refute_after_views`` explore stops the
    captures so far vote on the current area; an artefact of one view is refuted, a real
    change is not, and nothing is checked before the threshold or with the check off."""
    from types import SimpleNamespace

    from perception.pipeline import ChangePerception
    from perception.track import Target, refute_current

    t1, scene, views = _flight()
    perception = SimpleNamespace(flight_views=views, K_s=K, scene=scene)
    perception.confirm_targets = lambda ts, params, first=None: ChangePerception.confirm_targets(perception, ts, params, first)
    cfg = SimpleNamespace(refute_after_views=4, flight_confirmation=True, confirm_point_support=0.33, confirm_min_share=0.25)

    def area(corners, tid, kind):
        roof = _roof(corners)
        return Target(points=roof, hull_vertices=corners, hull_faces=np.zeros((0, 3), int), kind=kind, id=tid, core=roof)

    real, artefact = area(REMOVED, 1, "removed"), area(STANDING, 2, "removed")
    tracker = SimpleNamespace(current=artefact, done=[real], queue=[])
    conf = refute_current(tracker, perception, cfg, explore_views=4)
    assert conf is not None and not conf.kept and conf.voted >= 10 and conf.share < 0.1
    assert refute_current(tracker, perception, cfg, explore_views=3) is None  # too early
    assert refute_current(tracker, perception, SimpleNamespace(**{**vars(cfg), "refute_after_views": 0}), 9) is None
    tracker = SimpleNamespace(current=real, done=[artefact], queue=[])
    assert refute_current(tracker, perception, cfg, explore_views=6) is None
