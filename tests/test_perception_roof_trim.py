"""The flight's trim of a new roof (perception.confirm.trim_roof) on T1 ground with exact
masks of a new building: a ghost band the extraction put beside its wall goes, the roof
stays; a roof the masks never show is not trimmed away; what no view judged is not
touched; an unmasked patch inside the roof is not punched out."""

from __future__ import annotations

import numpy as np

from perception.confirm import FlightView, RoofTrimParams, trim_roof
from perception.detect import hull_silhouettes
from perception.extract import GroundModel
from perception.geometry import Pose
from perception.render import Renderer
from perception_scenes import box_corners, box_mesh
from planning.config import CameraConfig
from planning.view import intrinsics_matrix, rotation_from_heading_tilt

CAM = CameraConfig(width=240, height=180, hfov_deg=70.0)
K = intrinsics_matrix(CAM)
SHAPE = (CAM.height, CAM.width)
NEW = box_corners(0.0, 0.0, 20.0, 16.0, 15.0)  # x -10..10, y -8..8: not in T1
# rig stations (nadir + four 30 deg tilts) 25 m apart at 120 m: the building from all sides
STATIONS = [(x, y) for x in np.arange(-50.0, 51.0, 25.0) for y in np.arange(-50.0, 51.0, 25.0)]


def _columns(x0, x1, y0, y1, top, step=1.0):
    """Points of a roof at ``top`` filled to the ground, on cell centres of ``step``."""
    xs, ys = np.meshgrid(np.arange(x0 + step / 2, x1, step), np.arange(y0 + step / 2, y1, step))
    return np.concatenate([np.c_[xs.ravel(), ys.ravel(), np.full(xs.size, z)] for z in np.arange(0.0, top + 1e-9, 3.0)])


def _silhouette(pose, corners=NEW, K=K, shape=SHAPE):
    return hull_silhouettes([corners], K, pose.position, pose.rotation, shape)


def _flight(masked=_silhouette, judged=None, verified=lambda pose: ~_silhouette(pose)):
    """T1 ground, the rig's views of the new building: their masks (``masked``), judged
    pixels, and the pixels the dense check verified unchanged (``verified``: by default
    the open ground around the building, textured)."""
    t1 = box_mesh([])
    scene = Renderer(t1, lighting="none").scene
    views = []
    for i, (x, y) in enumerate(STATIONS):
        for heading, tilt in [(0.0, 0.0), (0.0, 30.0), (90.0, 30.0), (180.0, 30.0), (270.0, 30.0)]:
            pose = Pose(np.array([x, y, 120.0]), rotation_from_heading_tilt(heading, tilt)[0])
            views.append(FlightView.of(len(views), pose, masked(pose), judged, verified(pose)))
    return GroundModel(t1), scene, views


def test_a_ghost_band_beside_the_wall_is_trimmed_the_roof_is_not():
    ground, scene, views = _flight()
    roof = _columns(-10, 10, -8, 8, 15.0)
    ghost = _columns(-17, -10, -8, 8, 15.0)  # 7 m in front of the west facade
    trim = trim_roof(np.vstack([roof, ghost]), ground, views, K, scene)
    assert trim is not None and not trim.reverted and abs(trim.height - 15.0) < 0.1
    assert trim.cells == 27 * 16
    # all but the metre or two next to the wall, which the masks (dilated by a pixel) hold
    assert trim.trimmed >= 5 * 16 and trim.voted >= trim.trimmed
    keep = trim.keeps(np.vstack([roof, ghost]))
    assert keep[: len(roof)].all() and keep[len(roof):].mean() < 0.3
    # without the band there is nothing to trim
    clean = trim_roof(roof, ground, views, K, scene)
    assert clean.trimmed == 0 and clean.voted > 0


def test_a_roof_no_mask_shows_is_not_trimmed_away():
    # nothing verified the building's pixels unchanged: its feet are not refuted at all
    ground, scene, views = _flight(masked=lambda pose: np.zeros(SHAPE, bool))
    trim = trim_roof(_columns(-10, 10, -8, 8, 15.0), ground, views, K, scene)
    assert trim.trimmed == 0 and not trim.reverted and trim.voted > 100
    # counting every unmasked vote, the rule would take most of the roof: it reverts
    loose = trim_roof(_columns(-10, 10, -8, 8, 15.0), ground, views, K, scene, params=RoofTrimParams(min_verified=0))
    assert loose.reverted and loose.trimmed == 0 and loose.keeps(np.zeros((5, 3))).all()


def test_a_roof_edge_the_masks_miss_stays_unless_its_feet_are_verified_unchanged():
    # the masks cover the roof but its 3 m west strip (weak texture there); the dense check
    # verified nothing of the building (its pixels do not match T1's ground)
    inner = box_corners(1.5, 0.0, 17.0, 16.0, 15.0)
    ground, scene, views = _flight(masked=lambda pose: _silhouette(pose, inner))
    roof = _columns(-10, 10, -8, 8, 15.0)
    kept = trim_roof(roof, ground, views, K, scene)
    assert kept.trimmed == 0
    # were only the unmasked votes counted, the strip would go
    cut = trim_roof(roof, ground, views, K, scene, params=RoofTrimParams(min_verified=0))
    assert cut.trimmed >= 16 and not cut.reverted


def test_feet_no_view_judged_get_no_vote():
    ground, scene, views = _flight(judged=np.zeros(SHAPE, bool))
    trim = trim_roof(np.vstack([_columns(-10, 10, -8, 8, 15.0), _columns(-17, -10, -8, 8, 15.0)]), ground, views, K, scene)
    assert trim.voted == 0 and trim.trimmed == 0
    # the same band, judged everywhere but only by views that count unjudged pixels out
    _, _, judged_views = _flight()
    loose = trim_roof(_columns(-17, 10, -8, 8, 15.0), ground, views, K, scene, params=RoofTrimParams(judged_only=False))
    strict = trim_roof(_columns(-17, 10, -8, 8, 15.0), ground, judged_views, K, scene)
    assert loose.trimmed > 0 and loose.trimmed == strict.trimmed


def test_cells_refuted_inside_the_roof_are_not_punched_out():
    # the extraction found no roof points in a 4 x 4 m patch of the roof's middle, and the
    # masks miss it (weak texture): views see the feet of the cells around it through the
    # gap, unmasked, and refute them -- but they are not connected to the outside through
    # refuted cells, and a trim only peels the roof from its edge
    hole = box_corners(0.0, 0.0, 4.0, 4.0, 15.0)

    def masked(pose):
        return hull_silhouettes([NEW], K, pose.position, pose.rotation, SHAPE) & \
            ~hull_silhouettes([hole], K, pose.position, pose.rotation, SHAPE)

    roof = _columns(-10, 10, -8, 8, 15.0)
    gap = (np.abs(roof[:, 0]) < 2) & (np.abs(roof[:, 1]) < 2)
    ground, scene, views = _flight(masked=masked)
    trim = trim_roof(roof[~gap], ground, views, K, scene)
    _, _, plain = _flight()
    whole = trim_roof(roof[~gap], ground, plain, K, scene)
    assert trim.trimmed == 0 and whole.trimmed == 0
    assert trim.voted > whole.voted - 2  # the cells around the gap had their votes


def test_the_flight_reports_the_trimmed_hull_of_a_new_building_only():
    from dataclasses import replace

    from perception.pipeline import ChangePerception
    from perception.track import Target, convex_hull

    t1 = box_mesh([])
    perception = ChangePerception(t1, CAM)
    Ks, shape = perception.K_s, (perception.cam_s.height, perception.cam_s.width)  # the detection scale
    _, _, views = _flight(masked=lambda pose: _silhouette(pose, K=Ks, shape=shape),
                          verified=lambda pose: ~_silhouette(pose, K=Ks, shape=shape))
    perception.flight_views = views
    pts = np.vstack([_columns(-10, 10, -8, 8, 15.0), _columns(-17, -10, -8, 8, 15.0)])
    V, F, vol = convex_hull(pts)
    added = Target(pts, V, F, kind="added", id=3, volume=vol, core=pts)
    removed = replace(added, kind="removed", id=4)
    out_added, out_removed = perception.trim_roofs([added, removed])
    assert out_removed is removed  # only new structure gets a roof trim
    # at the detection scale (120 x 90 px) the dilated masks hold up to 3 m by the wall
    assert out_added.trim["trimmed"] >= 4 * 16 and out_added.trim["height_m"] == 15.0
    assert out_added.hull_vertices[:, 0].min() > -13.5 and out_added.points[:, 0].min() > -13.5
    assert out_added.volume < 0.85 * vol and len(out_added.core) < len(pts)
    assert out_added.properties()["roof_trim"] == out_added.trim and "roof trimmed" in out_added.history[-1]


def test_roof_points_past_the_site_are_left_out_before_the_trim():
    """A new building 13 m from the site's west edge (T1 ends at x = -23): the roof points
    the extraction put past the edge (nothing there to compare with: no capture verifies
    them) are left out with ``within_site``, so the hull ends where the trim leaves the
    roof; without it they stand and the hull runs past the edge."""
    from perception.pipeline import ChangePerception
    from perception.track import Target, convex_hull

    t1 = box_mesh([], size=46.0)
    perception = ChangePerception(t1, CAM)
    Ks, shape = perception.K_s, (perception.cam_s.height, perception.cam_s.width)

    def verified(pose):  # the dense check verifies open ground only where T1 has some
        depth = perception.renderer.render(CAM, pose.position, pose.rotation, scale=perception.scale).depth
        return ~_silhouette(pose, K=Ks, shape=shape) & np.isfinite(depth)

    _, _, views = _flight(masked=lambda pose: _silhouette(pose, K=Ks, shape=shape), verified=verified)
    perception.flight_views = views
    pts = np.vstack([_columns(-10, 10, -8, 8, 15.0), _columns(-28, -10, -8, 8, 15.0)])
    V, F, vol = convex_hull(pts)
    added = Target(pts, V, F, kind="added", id=3, volume=vol, core=pts)
    (inside,) = perception.trim_roofs([added], within_site=True)
    (plain,) = perception.trim_roofs([added], within_site=False)
    assert inside.points[:, 0].min() > -13.5 and inside.hull_vertices[:, 0].min() > -13.5
    assert plain.points[:, 0].min() < -27.0  # the cells past the edge are never refuted
    assert inside.volume < 0.8 * plain.volume


def _hidden_from(C: np.ndarray, pose: Pose, box=((-10.0, -8.0, 0.0), (10.0, 8.0, 15.0))) -> np.ndarray:
    """``(h, w) bool``: the pixels of ``pose`` whose ground point (T1: the plane z = 0) the
    camera at ``C`` sees through the new building ``box``: a dense check against that
    partner finds them inconsistent (it shows the building where T1 predicts ground)."""
    h, w = SHAPE
    uu, vv = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    d = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], -1) @ pose.rotation.T
    t = -pose.position[2] / np.where(d[..., 2] < -1e-9, d[..., 2], -1e-9)
    X = pose.position + t[..., None] * d  # the ground point of each pixel
    seg = X - C
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(box[0]) - C) / seg
        t1 = (np.asarray(box[1]) - C) / seg
    tmin = np.nanmax(np.minimum(t0, t1), axis=-1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=-1)
    return (tmax >= tmin) & (tmax > 0) & (tmin < 1) & (d[..., 2] < 0)


def test_feet_a_partner_saw_through_the_building_do_not_keep_a_ghost():
    from dataclasses import replace

    # each capture was compared with a camera 75 m east or west of it (every other one);
    # a partner east of the building sees the ground by its west wall through the
    # building, so the capture's mask holds a band of that ground -- the ghost's feet
    ground, scene, views = _flight()
    for i, fv in enumerate(views):
        C = fv.pose.position
        partner = C + [75.0 if i % 2 else -75.0, 0.0, 0.0]
        mask = _silhouette(fv.pose) | _hidden_from(partner, fv.pose)
        views[i] = FlightView.of(fv.view_id, fv.pose, mask, None, ~mask, partners=partner)
    roof = _columns(-10, 10, -8, 8, 15.0)
    ghost = _columns(-17, -10, -8, 8, 15.0)
    pts = np.vstack([roof, ghost])
    blind = trim_roof(pts, ground, views, K, scene, params=RoofTrimParams(partner_sight=False))
    trim = trim_roof(pts, ground, views, K, scene)
    # counting the votes of captures whose partner saw a foot through the building, the
    # band's feet read masked in half of them: most of it stays
    assert blind.trimmed <= 2 * 16
    assert trim.trimmed >= 2 * 16 + blind.trimmed and not trim.reverted
    keep = trim.keeps(pts)
    assert keep[: len(roof)].all() and keep[len(roof):].mean() < 0.55
    # views that kept no partners vote as before
    views = [replace(fv, partners=None) for fv in views]
    assert trim_roof(pts, ground, views, K, scene).trimmed == blind.trimmed


def test_a_shadow_the_appearance_cue_masked_does_not_keep_a_ghost():
    # the new building's shadow falls on the ground west of it, where the ghost band lies;
    # in every other capture the appearance cue extended the mask over it (the dense check
    # verified nothing there), in the others the dense check verified it unchanged
    shadow = box_corners(-14.0, 0.0, 8.0, 16.0, 0.5)  # x -18..-10, on the ground
    ground, scene, views = _flight()
    for i, fv in enumerate(views):
        geometric = _silhouette(fv.pose)
        mask = geometric | (_silhouette(fv.pose, shadow) if i % 2 else np.zeros(SHAPE, bool))
        views[i] = FlightView.of(fv.view_id, fv.pose, mask, None, ~mask, geometric=geometric)
    roof = _columns(-10, 10, -8, 8, 15.0)
    pts = np.vstack([roof, _columns(-17, -10, -8, 8, 15.0)])
    fused = trim_roof(pts, ground, views, K, scene, params=RoofTrimParams(geometric_feet=False))
    trim = trim_roof(pts, ground, views, K, scene)
    assert fused.trimmed == 0  # the band's feet masked in half the votes: it stays
    assert trim.trimmed >= 5 * 16 and not trim.reverted  # all but the metre or two by the wall
    keep = trim.keeps(pts)
    assert keep[: len(roof)].all() and keep[len(roof):].mean() < 0.3
