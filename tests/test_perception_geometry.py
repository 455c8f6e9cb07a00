"""Two-view geometry, scaled point-to-plane alignment, ray-range comparison, the
appearance cue, on small synthetic inputs (points projected into known cameras)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.detect import appearance_mask
from perception.features import Features
from perception.geometry import (Pose, Similarity, align_to_mesh, photo_consistency, ray_range_compare,
                                 relative_pose, triangulate, two_view)
from perception.render import Renderer
from planning.config import CameraConfig
from planning.view import intrinsics_matrix, rotation_from_heading_tilt
from perception_scenes import box_mesh

CAM = CameraConfig(width=640, height=480)
K = intrinsics_matrix(CAM)


def _visible_points(mesh, pose: Pose, stride=8):
    r = Renderer(mesh, "baked").render(CAM, pose.position, pose.rotation, with_rgb=False)
    v, u = np.mgrid[0:CAM.height:stride, 0:CAM.width:stride]
    z = r.depth[v, u]
    ok = np.isfinite(z)
    xc = np.stack([(u[ok] - K[0, 2]) / K[0, 0] * z[ok], (v[ok] - K[1, 2]) / K[1, 1] * z[ok], z[ok]], 1)
    return xc @ pose.rotation.T + pose.position


def _px(points, pose: Pose):
    pc = pose.world2cam(points)
    return (pc[:, :2] / pc[:, 2:3]) * [K[0, 0], K[1, 1]] + K[:2, 2]


def test_relative_pose_and_triangulation_recover_the_structure():
    mesh = box_mesh([(0, 0, 20, 20, 30)], size=120)
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-8.0, 0, 70]), R), Pose(np.array([8.0, 2, 70]), R)
    X = _visible_points(mesh, a)
    x1, x2 = _px(X, a), _px(X, b)
    inside = (x2[:, 0] > 0) & (x2[:, 0] < CAM.width) & (x2[:, 1] > 0) & (x2[:, 1] < CAM.height)
    X, x1, x2 = X[inside], x1[inside], x2[inside]
    rng = np.random.default_rng(0)
    x1n, x2n = x1 + rng.normal(0, 0.3, x1.shape), x2 + rng.normal(0, 0.3, x2.shape)
    Rr, t, inl = relative_pose(x1n, x2n, K)
    R_true = b.rotation.T @ a.rotation
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(Rr @ R_true.T)[0])) < 0.1
    t_true = b.rotation.T @ (a.position - b.position)
    assert np.degrees(np.arccos(t @ t_true / np.linalg.norm(t_true))) < 1.0
    Xl, ok = triangulate(x1n, x2n, K, Rr, t)
    assert ok.mean() > 0.9
    base = np.linalg.norm(b.position - a.position)
    Xw = base * Xl[ok] @ a.rotation.T + a.position
    assert np.median(np.linalg.norm(Xw - X[ok], axis=1)) < 0.5


def test_scaled_alignment_fixes_scale_shift_and_tilt_with_a_gnss_prior():
    mesh = box_mesh([(0, 0, 20, 20, 30), (-30, 25, 16, 12, 20)], size=120)
    scene = mesh.raycasting_scene()
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-8.0, 0, 70]), R), Pose(np.array([8.0, 0, 70]), R)
    X = _visible_points(mesh, a)
    base = 16.0
    local = (X - a.position) @ a.rotation / base
    centres = np.stack([np.zeros(3), (b.position - a.position) @ a.rotation / base])
    dR = cv2.Rodrigues(np.radians([0.6, -0.5, 0.3]).reshape(3, 1))[0]
    init = Similarity(base * 1.06, dR @ a.rotation, a.position + [0.8, -0.9, 1.2])
    gnss = np.stack([a.position, b.position]) + np.random.default_rng(1).normal(0, 0.5, (2, 3))
    S, st = align_to_mesh(scene, local, centres, gnss, init)
    assert st["fitness"] > 0.95
    assert abs(S.s / base - 1) < 0.01
    assert np.linalg.norm(S.apply(centres[:1])[0] - a.position) < 0.8
    # without alignment the initial guess misses by metres
    q = init.apply(local)
    d, _ = ray_range_compare(scene, q, init.t, mesh.face_labels)
    assert np.median(np.abs(d)) > 2.0


def _three_box_pair():
    """Three boxes on textured ground and two nadir captures 20 m apart, 80 m up: the mesh,
    the poses, the pixels of capture a's visible T1 points in both images and which of them
    fall inside image b."""
    mesh = box_mesh([(0, 0, 20, 20, 30), (-30, 25, 16, 12, 20), (30, -30, 14, 14, 12)], size=160)
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-10.0, 0, 80]), R), Pose(np.array([10.0, 3, 80]), R)
    X = _visible_points(mesh, a, stride=6)
    x1, x2 = _px(X, a), _px(X, b)
    inside = (x2[:, 0] > 0) & (x2[:, 0] < CAM.width) & (x2[:, 1] > 0) & (x2[:, 1] < CAM.height)
    return mesh, a, b, x1, x2, inside


def test_two_view_rejects_an_alignment_far_from_the_reported_attitude():
    mesh, a, b, x1, x2, inside = _three_box_pair()
    x1, x2 = x1[inside], x2[inside]
    tilt = cv2.Rodrigues(np.radians([3.0, 0.0, 0.0]).reshape(3, 1))[0]  # the attitude reported 3 deg off
    ra, rb = Pose(a.position, tilt @ a.rotation), Pose(b.position, tilt @ b.rotation)

    def dev(A, B):
        return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))

    loose = two_view(x1, x2, K, ra, rb, mesh.raycasting_scene(), attitude_sigma_deg=2.0)
    assert loose.aligned and dev(loose.poses[0].rotation, a.rotation) < 0.5  # the points fix the attitude
    tight = two_view(x1, x2, K, ra, rb, mesh.raycasting_scene(), attitude_sigma_deg=0.5)
    # a 0.5 deg sigma allows 2 deg: the correction it would need is refused, never applied
    assert tight.stats["attitude_change_deg"] > 2.0 and not tight.aligned
    assert dev(tight.poses[0].rotation, ra.rotation) < 0.5


def test_a_pair_with_few_matches_is_used_down_to_min_inliers():
    """45 matched points of one structure: a pair that the old floor of 60 inliers refused
    aligns with the floor of 30 (``perception.min_inliers``) and recovers the poses; the
    mission config's default reaches the perception core."""
    from mission.config import PerceptionConfig
    from perception.config import DetectionParams

    mesh, a, b, x1, x2, inside = _three_box_pair()
    pick = np.random.default_rng(0).choice(np.flatnonzero(inside), 45, replace=False)
    x1, x2 = x1[pick], x2[pick]
    ra, rb = Pose(a.position + [0.6, -0.4, 0.5], a.rotation), Pose(b.position + [-0.5, 0.3, -0.4], b.rotation)
    with pytest.raises(ValueError, match="inliers"):
        two_view(x1, x2, K, ra, rb, mesh.raycasting_scene(), min_inliers=60)
    tv = two_view(x1, x2, K, ra, rb, mesh.raycasting_scene(), min_inliers=30)
    assert tv.aligned and tv.stats["inliers"] >= 40
    assert np.linalg.norm(tv.poses[0].position - a.position) < 0.3 and np.linalg.norm(tv.poses[1].position - b.position) < 0.3
    assert DetectionParams.from_config(PerceptionConfig()).min_inliers == PerceptionConfig().min_inliers
    assert DetectionParams.from_config(PerceptionConfig(min_inliers=45)).min_inliers == 45
    assert DetectionParams.from_config(PerceptionConfig(pair_partners=3)).pair_partners == 3
    assert DetectionParams().pair_partners == PerceptionConfig().pair_partners
    assert DetectionParams.from_config(PerceptionConfig(ratio=0.85)).ratio == 0.85
    assert DetectionParams().ratio == PerceptionConfig().ratio


def test_ray_range_compare_signs_added_and_removed():
    t1 = box_mesh([(20, 0, 10, 10, 20)], size=120)
    scene = t1.raycasting_scene()
    centre = np.array([0.0, 0.0, 80.0])
    added = np.array([[-20.0, 0.0, 15.0]])   # T2 roof over T1 ground
    removed = np.array([[20.0, 0.0, 0.0]])   # T2 ground under the old T1 roof
    same = np.array([[-20.0, 10.0, 0.0]])
    d, dont = ray_range_compare(scene, np.concatenate([added, removed, same]), centre, t1.face_labels)
    assert d[0] > 10 and d[1] < -10 and abs(d[2]) < 0.1
    assert not dont.any()


def test_appearance_mask_flags_cells_whose_features_find_no_match():
    rng = np.random.default_rng(0)
    kp = rng.uniform([0, 0], [320, 240], (2000, 2))
    t2 = Features(kp, np.zeros((2000, 128), np.float32), (240, 320))
    t1 = Features(kp + rng.normal(0, 1.0, kp.shape), np.zeros((2000, 128), np.float32), (240, 320))
    changed = (kp[:, 0] < 96) & (kp[:, 1] < 96)
    idx = np.flatnonzero(~changed)
    matches = np.stack([idx, idx], 1)
    m = appearance_mask(t2, t1, matches, (120, 160), 0.5, cell_px=32)
    assert m[:40, :40].mean() > 0.9  # the unmatched corner
    assert m[60:, 60:].mean() == 0.0


def test_hull_silhouette_covers_the_projected_box():
    from perception.detect import hull_silhouettes
    from perception_scenes import box_corners

    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    box = box_corners(0.0, 0.0, 20.0, 20.0, 30.0)
    m = hull_silhouettes([box], K, np.array([0.0, 0.0, 100.0]), R, (CAM.height, CAM.width))
    # the roof (70 m away) spans 20 / 70 * f px; the footprint (100 m) is inside it
    half = 10.0 / 70.0 * K[0, 0]
    c = K[:2, 2]
    assert m[int(c[1]), int(c[0])] and m[int(c[1] + 0.9 * half), int(c[0] - 0.9 * half)]
    assert not m[int(c[1]), int(c[0] + 1.2 * half)]
    assert abs(m.sum() - (2 * half) ** 2) < 0.1 * (2 * half) ** 2


def test_detection_params_from_the_mission_config():
    from mission.config import PerceptionConfig
    from perception.config import DetectionParams

    p = DetectionParams.from_config(PerceptionConfig(detect_scale=0.25, cluster_eps_m=4.0, recent_views=6))
    assert p.detect_scale == 0.25 and p.cluster_eps_m == 4.0 and p.recent_views == 6
    assert p.range_threshold_m == 2.5 and p.ratio == 0.8  # defaults kept


def test_dense_check_tolerates_a_common_pose_error_but_not_a_change():
    """Both captures' refined poses 1.2 m too low (the relative pose exact, as the essential
    matrix gives it): without the depth sweep the warp through T1 misregisters by
    f B delta / Z^2 px and an unchanged tall roof reads 'inconsistent'; with it the roof
    and the ground agree while the added box (20 m above T1) still disagrees."""
    from perception.features import to_gray

    cam = CameraConfig(width=320, height=240)
    k = intrinsics_matrix(cam)
    t1 = box_mesh([(0, 0, 20, 20, 35)], size=140)
    t2 = box_mesh([(0, 0, 20, 20, 35), (-28, 22, 16, 12, 20)], size=140)
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-15.0, 5, 70]), R), Pose(np.array([15.0, 5, 70]), R)
    world = Renderer(t2, "none")
    ga, gb = (to_gray(world.render(cam, p.position, R).rgb, 1.0) for p in (a, b))
    err = np.array([0.0, 0.0, -1.2])
    ea, eb = Pose(a.position + err, R), Pose(b.position + err, R)
    da, db = (Renderer(t1, "none").render(cam, p.position, R, with_rgb=False) for p in (ea, eb))
    z1 = np.where(np.isfinite(da.depth), da.depth, 1e9)
    roof = z1 < 38.0
    z2 = world.render(cam, ea.position, R, with_rgb=False).depth
    added = np.isfinite(z2) & (z2 < z1 - 5.0)
    ground = ~roof & ~added
    frac = {}
    for tol in (0.0, 1.5):
        ncc, valid = photo_consistency(ga, gb, da.depth, db.depth, k, ea, eb, min_texture=4.0, normal_j=da.normal,
                                       depth_tolerance_m=tol)
        bad = valid & (ncc < 0.5)
        assert valid[roof].sum() > 5000 and valid[added].sum() > 1000
        frac[tol] = {name: bad[m].sum() / valid[m].sum() for name, m in (("roof", roof), ("added", added), ("ground", ground))}
    assert frac[0.0]["roof"] > 0.5 and frac[0.0]["ground"] > 0.2          # the misregistration
    assert frac[1.5]["roof"] < 0.05 and frac[1.5]["ground"] < 0.05        # tolerated
    assert frac[1.5]["added"] > 0.5                                       # the change is not


def _added_box_pair(blur_px: float, grey: tuple[int, int]):
    """T1: a 35 m tower on textured ground; T2 adds a 24 x 20 x 20 m box whose texture is
    blurred noise (``blur_px``) over the grey levels ``grey = (lowest, span)``. Two nadir
    captures 90 m up on a diagonal baseline. Returns ``(camera, K, t1, T2 renderer, (a, b)
    poses, (ga, gb) grey T2 images, (da, db) T1 renders)``."""
    from perception.features import to_gray
    from planning.scene import Material

    cam = CameraConfig(width=320, height=240)
    k = intrinsics_matrix(cam)
    t1 = box_mesh([(0, 0, 20, 20, 35)], size=140)
    t2 = box_mesh([(0, 0, 20, 20, 35), (-30, 20, 24, 20, 20)], size=140)
    weak = cv2.GaussianBlur(np.random.default_rng(5).random((256, 256)).astype(np.float32), (0, 0), blur_px)
    weak = (grey[0] + grey[1] * (weak - weak.min()) / (weak.max() - weak.min())).astype(np.uint8)
    t2.materials.append(Material("weak", np.ones(4, np.float32), np.repeat(weak[:, :, None], 3, 2)))
    t2.face_material[t2.face_object == 2] = len(t2.materials) - 1
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-12.0, 4, 90]), R), Pose(np.array([6.0, 18, 90]), R)
    world = Renderer(t2, "none")
    ga, gb = (to_gray(world.render(cam, p.position, R).rgb, 1.0) for p in (a, b))
    da, db = (Renderer(t1, "none").render(cam, p.position, R, with_rgb=False) for p in (a, b))
    return cam, k, t1, world, (a, b), (ga, gb), (da, db)


def test_dense_stereo_sees_a_textureless_roof_the_ncc_check_cannot():
    """An added box with a uniform roof (20 m above T1 ground): the NCC check abstains on
    its textureless interior, the semi-global stereo carries the roof's depth in from its
    edges; unchanged ground and the standing textured tower agree with T1; the stereo mask
    covers the roof; a pair with no baseline gives nothing."""
    from perception.detect import stereo_mask
    from perception.geometry import stereo_range_compare

    # the added box gets a weak texture: grey levels within +-5 of 150, under the NCC
    # check's texture floor (std 4) in a 7 px window
    cam, k, t1, world, (a, b), (ga, gb), (da, db) = _added_box_pair(blur_px=1.5, grey=(145, 10))
    R = a.rotation
    z1 = np.where(np.isfinite(da.depth), da.depth, 1e9)
    z2 = world.render(cam, a.position, R, with_rgb=False).depth
    added = np.isfinite(z2) & (z2 < z1 - 5.0)
    inner = cv2.erode(added.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # the roof off its edges
    same = cv2.erode((np.abs(z2 - z1) < 0.5).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert inner.sum() > 1500 and ga[inner].std() < 4.0  # the roof is (nearly) textureless

    ncc, valid = photo_consistency(ga, gb, da.depth, db.depth, k, a, b, min_texture=4.0, normal_j=da.normal)
    ncc_bad = (valid & (ncc < 0.5))[inner].mean()
    assert ncc_bad < 0.5  # abstains on most of it (votes only where the warp reaches textured ground)

    diff, res = stereo_range_compare(ga, gb, da.depth, k, a, b)
    known = np.isfinite(diff)
    assert known[inner].mean() > 0.8 and known[same].mean() > 0.5  # (the rest: outside b, or hidden from it)
    tol = np.maximum(2.5, 1.5 * res)
    assert (diff[inner & known] > tol[inner & known]).mean() > 0.85            # in front of T1: added
    assert (np.abs(diff[same & known]) <= tol[same & known]).mean() > 0.95     # ground and tower agree
    m = stereo_mask([(diff, res)], 2.5, 1.5, np.zeros_like(added))
    assert m[inner].mean() > 0.85 and m[same].mean() < 0.03
    # T2 behind T1 (a removal, or pixels j cannot see) counts only when asked for
    gone = [(np.where(known, -10.0, np.nan).astype(np.float32), res)]
    assert not stereo_mask(gone, 2.5, 1.5, np.zeros_like(added)).any()
    assert stereo_mask(gone, 2.5, 1.5, np.zeros_like(added), behind=True)[known].mean() > 0.9
    # matched at half the size: the same finding
    half, hres = stereo_range_compare(ga, gb, da.depth, k, a, b, scale=0.5)
    assert half.shape == diff.shape and (half[inner] > np.maximum(2.5, 1.5 * hres[inner])).mean() > 0.8
    # no baseline, along the optical axis, or a tilted partner: nothing
    assert np.isnan(stereo_range_compare(ga, ga, da.depth, k, a, a)[0]).all()
    up = Pose(a.position + [0.0, 0.0, 20.0], R)
    assert np.isnan(stereo_range_compare(ga, gb, da.depth, k, a, up)[0]).all()
    tilted = Pose(b.position, rotation_from_heading_tilt(90.0, 30.0)[0])
    assert np.isnan(stereo_range_compare(ga, gb, da.depth, k, a, tilted)[0]).all()


def test_the_roof_sweep_puts_a_weakly_textured_new_roof_at_its_height():
    """An added box (20 m) with a weak texture, where the NCC check finds the pair
    inconsistent: the sweep of horizontal planes gives points on its roof, at its height
    and inside its plan; unchanged ground offered as candidates gives none (its best
    plane is T1 itself), and a partner that does not see the roof gives none either."""
    from perception.features import to_gray
    from perception.geometry import roof_sweep

    cam, k, t1, world, (a, b), (ga, gb), (da, db) = _added_box_pair(blur_px=6.0, grey=(130, 40))
    R = a.rotation
    ncc, valid = photo_consistency(ga, gb, da.depth, db.depth, k, a, b, min_texture=4.0, normal_j=da.normal)
    cand = valid & (ncc < 0.5)
    z1 = np.where(np.isfinite(da.depth), da.depth, 1e9)
    z2 = world.render(cam, a.position, R, with_rgb=False).depth
    added = np.isfinite(z2) & (z2 < z1 - 5.0)
    assert cand[added].mean() > 0.3
    X, uv = roof_sweep(ga, gb, da.depth, k, a, b, cand)
    assert len(X) >= 20
    assert np.mean(np.abs(X[:, 2] - 20.0) < 1.0) > 0.9
    inside = (np.abs(X[:, 0] + 30) < 13) & (np.abs(X[:, 1] - 20) < 11)
    assert inside.mean() > 0.9
    assert added[uv[:, 1].astype(int), uv[:, 0].astype(int)].mean() > 0.9
    same = cv2.erode((np.abs(z2 - z1) < 0.5).astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    assert len(roof_sweep(ga, gb, da.depth, k, a, b, same)[0]) < 10
    far = Pose(np.array([60.0, -40, 90]), R)   # its image ends before the new box
    gf, df = to_gray(world.render(cam, far.position, R).rgb, 1.0), Renderer(t1, "none").render(cam, far.position, R, with_rgb=False)
    assert len(roof_sweep(ga, gf, da.depth, k, a, far, cand | same)[0]) < 10


def _tower_pair(t1_boxes):
    """A new 40 m tower (40 x 30 m) fills much of two nadir captures 20 m apart at 80 m;
    T1 (``t1_boxes`` beside two low buildings) does not have it. Reported poses 0.5-0.9 m off."""
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    a, b = Pose(np.array([-10.0, 0, 80]), R), Pose(np.array([10.0, 3, 80]), R)
    base = [(-45, 30, 14, 12, 12), (40, -30, 12, 16, 9)]
    t2, t1 = box_mesh(base + [(5, 0, 40, 30, 40)], size=200), box_mesh(base + list(t1_boxes), size=200)
    X = _visible_points(t2, a, stride=6)
    x1, x2 = _px(X, a), _px(X, b)
    inside = (x2[:, 0] > 0) & (x2[:, 0] < CAM.width) & (x2[:, 1] > 0) & (x2[:, 1] < CAM.height)
    ra, rb = Pose(a.position + [0.6, -0.4, 0.5], a.rotation), Pose(b.position + [-0.5, 0.3, -0.4], b.rotation)
    return x1[inside], x2[inside], a, b, ra, rb, t1.raycasting_scene()


def test_a_view_a_new_tower_dominates_is_aligned_on_its_unchanged_part():
    x1, x2, a, b, ra, rb, scene = _tower_pair([])
    plain = two_view(x1, x2, K, ra, rb, scene)
    assert not plain.aligned and 0.3 < plain.stats["fitness"] < 0.6  # the tower's points do not fit T1
    tv = two_view(x1, x2, K, ra, rb, scene, change_min_fit=0.15)
    assert tv.aligned and tv.stats["aligned_on"] == "unchanged part" and tv.stats["one_sided"] >= 0.95
    assert np.linalg.norm(tv.poses[0].position - a.position) < 0.1 and np.linalg.norm(tv.poses[1].position - b.position) < 0.1
    # the tower's points then stand in front of T1 by tens of metres: the change cue's evidence
    diff, _ = ray_range_compare(scene, tv.points, tv.poses[0].position, np.zeros(10**6, int))
    assert (diff > 20).mean() > 0.3
    # points off T1 on both sides (a building gone where another stands new) are no
    # unchanged part to align on: refused as before
    mx1, mx2, _, _, _, _, mscene = _tower_pair([(-25, -15, 40, 30, 35)])
    mixed = two_view(mx1, mx2, K, ra, rb, mscene, change_min_fit=0.15)
    assert not mixed.aligned and mixed.stats["one_sided"] < 0.8


def _noisy_tower_pair():
    """``_tower_pair`` with 40 % of its ground matches shifted 1.5-3.5 px in the second
    capture (0.7-1.6 m of depth): ``(x1, x2, noisy x2, b, ra, rb, scene)``."""
    x1, x2, a, b, ra, rb, scene = _tower_pair([])
    ground = two_view(x1, x2, K, ra, rb, scene, change_min_fit=0.15).points[:, 2] < 2.0
    rng = np.random.default_rng(0)
    sel = rng.choice(np.flatnonzero(ground), int(0.4 * ground.sum()), replace=False)
    noisy = x2.copy()
    noisy[sel, 0] += rng.choice([-1, 1], len(sel)) * rng.uniform(1.5, 3.5, len(sel))
    return x1, x2, noisy, b, ra, rb, scene


def test_a_tower_pair_over_noisy_ground_is_aligned_as_a_fallback():
    """Synth 71's 63 m tower: the ground triangulated at twice the roof's range stands 1-3 m
    off T1 on both sides, and the pair fails the one-sided share (0.73-0.79 there); of the
    points clearly off T1 all are on the tower's side, so the fallback aligns it."""
    x1, x2, noisy, b, ra, rb, scene = _noisy_tower_pair()
    strict = two_view(x1, noisy, K, ra, rb, scene, change_min_fit=0.15)
    assert not strict.aligned and 0.6 < strict.stats["one_sided"] < 0.8
    tv = two_view(x1, noisy, K, ra, rb, scene, change_min_fit=0.15, change_fallback=0.95)
    assert tv.aligned and tv.stats["aligned_on"] == "fallback" and tv.stats["one_sided_clear"] > 0.99
    assert np.linalg.norm(tv.poses[1].position - b.position) < 0.5 < np.linalg.norm(rb.position - b.position)
    # a building gone where another stands new: clearly off on both sides, no fallback either
    mx1, mx2, _, _, _, _, mscene = _tower_pair([(-25, -15, 40, 30, 35)])
    mixed = two_view(mx1, mx2, K, ra, rb, mscene, change_min_fit=0.15, change_fallback=0.95)
    assert not mixed.aligned and mixed.stats["one_sided_clear"] < 0.85


def test_a_fallback_pair_serves_only_a_capture_with_no_other_aligned_pair():
    from perception.pipeline import settle_pairs

    x1, x2, noisy, b, ra, rb, scene = _noisy_tower_pair()

    def fallback():
        return two_view(x1, noisy, K, ra, rb, scene, change_min_fit=0.15, change_fallback=0.95)

    # alone, the fallback is the capture's best pair
    fb = fallback()
    best, dropped = settle_pairs([fb])
    assert best is fb and fb.aligned and dropped == 0
    # beside a pair on the unchanged part (or a plainly aligned one), it is dropped
    other = two_view(x1, x2, K, ra, rb, scene, change_min_fit=0.15)
    assert other.stats["aligned_on"] == "unchanged part"
    fb = fallback()
    best, dropped = settle_pairs([fb, other])
    assert best is other and not fb.aligned and dropped == 1
    # nothing aligned: no best
    plain = two_view(x1, x2, K, ra, rb, scene)
    assert settle_pairs([plain]) == (None, 0)


def test_one_sided_share_counts_the_points_off_t1_on_their_side():
    from perception.geometry import one_sided_share

    dist = np.array([0.1, 0.2, 5.0, 6.0, 7.0, 8.0, 2.0, np.inf])
    ahead = np.array([0.1, -0.2, 12.0, 15.0, 20.0, -9.0, 1.5, np.nan])
    # off T1 with a surface on the ray: 5 points; 3 in front by > 3 m, 1 behind, 1 near
    assert one_sided_share(dist, ahead, fit_m=1.0, off_m=3.0) == pytest.approx(3 / 5)
    assert one_sided_share(dist[:2], ahead[:2], fit_m=1.0, off_m=3.0) == 0.0
    # of the points clearly off T1 only: 3 of 4 (the one 1.5 m off does not count)
    assert one_sided_share(dist, ahead, fit_m=1.0, off_m=3.0, near_counts=False) == pytest.approx(3 / 4)
