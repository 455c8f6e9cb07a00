"""3D change extraction (perception.extract) on rendered T1 geometry with exact masks:
the roof extent of a new structure from the masks, T2 evidence refuting a T1 'removal',
completion with a building only when the change involves it, trees are not evidence."""

from __future__ import annotations

import numpy as np
import pytest

from perception.config import DetectionParams
from perception.detect import hull_silhouettes
from perception.extract import (BuildingObjects, GroundModel, Occluder, ViewRecord, extract_changes, roof_plane_points,
                                view_consistency)
from perception.geometry import Pose
from perception.render import Renderer
from perception_scenes import box_corners, box_mesh
from planning.config import LABEL_ID, CameraConfig
from planning.view import intrinsics_matrix, rotation_from_heading_tilt

CAM = CameraConfig(width=240, height=180, hfov_deg=70.0)
K = intrinsics_matrix(CAM)
# a station over the origin and two beside it, each with a nadir and a tilted view
POSES = [(x, y, heading, tilt) for (x, y) in [(0.0, 0.0), (-35.0, 10.0), (35.0, -10.0)]
         for heading, tilt in [(0.0, 0.0), (90.0 if x <= 0 else 270.0, 30.0)]]


def _views(t1, masks_of, t2_changed=None, t2_same=None, poses=POSES):
    r = Renderer(t1, lighting="none")
    out = []
    for i, (x, y, heading, tilt) in enumerate(poses):
        pos = np.array([x, y, 120.0])
        rot = rotation_from_heading_tilt(heading, tilt)[0]
        res = r.render(CAM, pos, rot, with_rgb=False)
        pose = Pose(pos, rot)
        mask = masks_of(pose) & np.isfinite(res.depth)
        changed = np.zeros((0, 3)) if t2_changed is None else t2_changed
        out.append(ViewRecord(i, pose, K, mask, res.depth, changed, np.ones(len(changed), int),
                              np.zeros((0, 3)) if t2_same is None else t2_same, res.label))
    return out


def _silhouette(*corner_sets):
    return lambda pose: hull_silhouettes(list(corner_sets), K, pose.position, pose.rotation, (CAM.height, CAM.width))


def _roof_grid(x0, x1, y0, y1, z, step=2.0):
    xs, ys = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step))
    return np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, z)], 1)


def test_new_roof_takes_its_extent_from_the_masks():
    t1 = box_mesh([])  # open ground; T2 adds a 20 x 20 x 15 m building at the origin
    new = box_corners(0, 0, 20, 20, 15)
    partial = _roof_grid(-9, -3, -9, 9, 15.0)  # triangulated on the west third of the roof only
    views = _views(t1, _silhouette(new), t2_changed=partial)
    ground = GroundModel(t1)
    with_extent = extract_changes(views, ground, DetectionParams(min_cluster_points=10))
    without = extract_changes(views, ground, DetectionParams(min_cluster_points=10, roof_extent=False))
    assert len(with_extent) == 1 and len(without) == 1
    assert with_extent[0].kind == "added"
    assert without[0].points[:, 0].max() < 0  # the sparse points alone: a third of the roof
    lo, hi = with_extent[0].points.min(0), with_extent[0].points.max(0)
    assert lo[0] < -8 and hi[0] > 8 and lo[1] < -8 and hi[1] > 8  # the whole roof
    assert hi[0] < 12 and hi[1] < 12 and lo[0] > -12  # not beyond it (2 m of mask tolerance)
    assert 0.8 * 6000 < with_extent[0].volume < 1.3 * 6000


def test_swept_roof_points_alone_give_a_new_building_its_roof_extent():
    """The roof sweep's points (``ViewRecord.t2_swept``, no triangulated point at all) on a
    third of a new roof: an added change with the whole roof from the masks, as the
    triangulated points give it; without them, the masks alone over open ground give
    nothing (T1 ground in a mask is no evidence)."""
    from dataclasses import replace

    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 15)
    views = _views(t1, _silhouette(new))
    ground = GroundModel(t1)
    params = DetectionParams(min_cluster_points=10)
    assert extract_changes(views, ground, params) == []
    swept = [replace(v, t2_swept=_roof_grid(-9, -3, -9, 9, 15.0)) for v in views]
    out = extract_changes(swept, ground, params)
    assert len(out) == 1 and out[0].kind == "added" and out[0].evidence["t2_added"] > 30
    lo, hi = out[0].points.min(0), out[0].points.max(0)
    assert lo[0] < -8 and hi[0] > 8 and lo[1] < -8 and hi[1] > 8 and hi[0] < 12 and lo[0] > -12


@pytest.mark.parametrize("merge", [True, False])
def test_a_new_roof_triangulated_in_two_patches_is_one_change(merge):
    """Two patches of triangulated roof points 6 m apart (two DBSCAN groups) each take the
    masks' extent, the whole roof: one change, not two overlapping halves for the tracker
    to take one after the other."""
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 15)
    patches = np.concatenate([_roof_grid(-9, -3, -9, 9, 15.0), _roof_grid(3, 9, -9, 9, 15.0)])
    views = _views(t1, _silhouette(new), t2_changed=patches)
    out = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10, merge_roofs=merge))
    if not merge:
        assert len(out) == 2  # each patch with the whole roof
        return
    assert len(out) == 1 and out[0].kind == "added"
    lo, hi = out[0].points.min(0), out[0].points.max(0)
    assert lo[0] < -8 and hi[0] > 8 and lo[1] < -8 and hi[1] > 8 and hi[0] < 12 and lo[0] > -12
    assert out[0].evidence["t2_added"] >= len(patches)


@pytest.mark.parametrize("replaced", [True, False])
def test_a_new_roof_over_cleared_trees_takes_its_whole_extent(replaced):
    """A 20 x 20 x 15 m building put up on a lot whose east half held 14 m trees in
    T1: the roof stands as high as the canopy, so the dense check finds it consistent there
    and the masks hold only the west half (open ground in T1), where its points were
    triangulated. With the trees the captures no longer show (``ViewRecord.replaced``) the
    change takes the whole roof; without, the west part only."""
    from dataclasses import replace as dc_replace

    t1 = box_mesh([(4.5, 0.0, 11.0, 20.0, 14.0, "vegetation")])  # x -1 .. 10
    new = box_corners(0, 0, 20, 20, 15)
    west = box_corners(-5.5, 0, 9, 20, 15)  # x -10 .. -1
    partial = _roof_grid(-9, -2, -9, 9, 15.0)  # within roof_reach_m (12 m) of the east wall
    views = _views(t1, _silhouette(west), t2_changed=partial)
    if replaced:  # T1 shows trees where the capture shows the new roof
        views = [dc_replace(v, replaced=(v.label == LABEL_ID["vegetation"]) & _silhouette(new)(v.pose)) for v in views]
    out = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10))
    assert len(out) == 1 and out[0].kind == "added"
    hi = out[0].points.max(0)
    if replaced:
        assert 8 < hi[0] < 12  # the east wall
    else:
        assert hi[0] < 0


def test_roof_plane_skips_pixels_where_t1_is_at_that_height():
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0)])  # an existing roof at 15 m
    views = _views(t1, _silhouette(box_corners(0, 0, 20, 20, 15)))
    pts = roof_plane_points(views, 15.0, np.zeros((1, 2)), 30.0)
    # the mask is the existing building: no plane point on its roof (the plane is on T1
    # there); wall pixels give points in the air beside it (the consistency check's job)
    assert len(pts) > 0
    over_roof = (np.abs(pts[:, 0]) < 9.5) & (np.abs(pts[:, 1]) < 9.5)
    assert not over_roof.any()
    assert np.all(np.abs(pts[:, 2] - 15.0) < 1e-6)


def test_t2_points_on_the_t1_surface_refute_a_removal():
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0)])
    mask = _silhouette(box_corners(0, 0, 20, 20, 15))
    ground = GroundModel(t1)
    params = DetectionParams(min_cluster_points=10)
    removed = extract_changes(_views(t1, mask), ground, params)
    assert len(removed) == 1 and removed[0].kind == "removed"
    # T2 triangulated points lie on the building: it is still there
    still_there = np.concatenate([_roof_grid(-9, 9, -9, 9, 15.0, 3.0)] +
                                 [_roof_grid(x, x, -9, 9, z, 3.0) for x in (-10.0, 10.0) for z in (4.0, 8.0, 12.0)])
    assert extract_changes(_views(t1, mask, t2_same=still_there), ground, params) == []


def test_completion_needs_the_roof_not_a_facade():
    # A is removed; the masks spill onto the facade of B, 6 m east of it, up to its roof
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0), (22.0, 0.0, 10.0, 24.0, 18.0), (-60.0, 60.0, 10.0, 10.0, 9.0)])
    spill = box_corners(16.6, 0.0, 0.8, 20.0, 18.0)
    views = _views(t1, _silhouette(box_corners(0, 0, 20, 20, 15), spill))
    buildings = BuildingObjects(t1)
    clusters = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10), buildings=buildings)
    assert clusters
    roof_b = np.array([24.0, 0.0])
    for c in clusters:
        lo, hi = c.points.min(0), c.points.max(0)
        assert not (lo[0] < roof_b[0] < hi[0] and lo[1] < roof_b[1] < hi[1] and hi[2] > 16), \
            "building B was taken into a change it only touches with a facade"
    a = [c for c in clusters if c.points[:, 0].min() < -8]
    assert a and a[0].evidence["completed"]  # A itself is completed with its T1 object


@pytest.mark.parametrize("label, box, flag", [
    ("vegetation", (0.0, 0.0, 12.0, 12.0, 10.0), "vegetation_evidence"),  # trees differ anyway
    # a 30 x 8 m deck 6 m over the terrain (a river bed under it): flagged pixels on it (a
    # vehicle, the water beside it) must not read as a removed structure
    ("bridge", (0.0, 0.0, 30.0, 8.0, 6.0), "bridge_evidence"),
])
def test_trees_and_bridge_decks_in_a_mask_are_not_removal_evidence(label, box, flag):
    t1 = box_mesh([box])
    t1.face_labels[t1.face_object == 1] = LABEL_ID[label]
    views = _views(t1, _silhouette(box_corners(*box)))
    ground = GroundModel(t1)
    assert extract_changes(views, ground, DetectionParams(min_cluster_points=10)) == []
    kept = extract_changes(views, ground, DetectionParams(min_cluster_points=10, **{flag: True}))
    assert len(kept) == 1 and kept[0].kind == "removed"


@pytest.mark.parametrize("n", [0, 5])
def test_roof_plane_needs_enough_new_points(n):
    t1 = box_mesh([])
    pts = _roof_grid(-9, -9 + 2 * max(n - 1, 0), 0, 0, 15.0)[:n]
    views = _views(t1, _silhouette(box_corners(0, 0, 20, 20, 15)), t2_changed=pts)
    clusters = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=3))
    # too few triangulated points: no roof extent is inferred from the masks alone
    assert all(c.points[:, 0].max() < 0 for c in clusters)


def test_new_roof_does_not_spread_over_a_neighbour_the_mask_spills_onto():
    # a new 20 x 20 x 15 m building at the origin; the masks also cover a strip of the roof
    # of an existing 10 m building 4 m east of it (x 14..30), in every view
    t1 = box_mesh([(22.0, 0.0, 16.0, 20.0, 10.0), (-60.0, 60.0, 10.0, 10.0, 9.0), (60.0, -60.0, 10.0, 10.0, 9.0)])
    spill = box_corners(17.0, 0.0, 6.0, 18.0, 15.0)
    spill[:, 2] = np.where(spill[:, 2] > 0, 15.0, 10.0)
    # the neighbour's roof is unchanged: T2 triangulates it where T1 has it
    views = _views(t1, _silhouette(box_corners(0, 0, 20, 20, 15), spill), t2_changed=_roof_grid(-3, 9, -9, 9, 15.0),
                   t2_same=_roof_grid(15, 29, -9, 9, 10.0, 3.0))
    clusters = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10),
                               buildings=BuildingObjects(t1))
    new = [c for c in clusters if c.kind == "added"]
    assert len(new) == 1
    lo, hi = new[0].points.min(0), new[0].points.max(0)
    assert lo[0] < -8 and hi[0] > 8  # the whole new roof
    assert hi[0] < 13, "the new roof was carried over the neighbour's"
    assert not new[0].evidence["completed"]


def _segment_hits_box(c, pts, lo, hi):
    """``(N,) bool``: the segment from ``c`` to each point crosses the box [lo, hi] (slabs)."""
    d = pts - c
    with np.errstate(divide="ignore", invalid="ignore"):
        t0 = (np.asarray(lo) - c) / d
        t1 = (np.asarray(hi) - c) / d
    tmin = np.nanmax(np.minimum(t0, t1), axis=1)
    tmax = np.nanmin(np.maximum(t0, t1), axis=1)
    return (tmax >= tmin) & (tmax > 0) & (tmin < 1)


def test_points_seen_under_the_roof_plane_carve_it():
    # T2: a new 20 x 20 x 15 m building at the origin and, 6 m east of it, a 4 m deep pit
    # (both in the masks); the pit's dug points were triangulated (seen from the cameras)
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 15)
    pit = np.array([[x, y, z] for x in (16.0, 30.0) for y in (-10.0, 10.0) for z in (-4.0, 0.0)])
    roof_xy = _roof_grid(-9, 9, -9, 9, 15.0)[:, :2]
    dug = _roof_grid(16.5, 29.5, -9.5, 9.5, -3.0, step=1.0)
    views = _views(t1, _silhouette(new, pit))
    phantom = roof_plane_points(views, 15.0, roof_xy, 12.0)
    for rec in views:  # each camera triangulated the dug points the new building does not hide
        rec.t2_changed = dug[~_segment_hits_box(rec.pose.position, dug, (-10, -10, 0), (10, 10, 15))]
    carved = roof_plane_points(views, 15.0, roof_xy, 12.0)
    # without the sight lines the pit's mask pixels back-project onto the roof plane beside
    # the building; the cameras saw the dug points through that plane, so it is carved
    assert (phantom[:, 0] > 12.0).sum() > 50
    assert (carved[:, 0] > 12.0).sum() <= 0.05 * (phantom[:, 0] > 12.0).sum()
    on_roof = lambda p: ((np.abs(p[:, 0]) < 9) & (np.abs(p[:, 1]) < 9)).sum()  # noqa: E731
    assert on_roof(carved) >= 0.95 * on_roof(phantom) > 100  # the roof itself is kept


def test_occluder_hides_only_segments_through_it():
    occ = Occluder.from_points(box_corners(0, 0, 10, 10, 50), grow_m=0.0)
    cam = np.array([-40.0, 0.0, 120.0])
    X = np.array([[30.0, 0.0, 10.0],     # behind the tower seen from the camera
                  [30.0, 40.0, 10.0],    # beside it
                  [-20.0, 0.0, 10.0],    # in front of it
                  [-5.0, 0.0, 20.0]])    # on the wall facing the camera (the last metre)
    assert occ.hides(cam, X).tolist() == [True, False, False, False]
    assert occ.under(X).tolist() == [False, False, False, True]


def test_new_structure_hides_a_neighbour_roof_without_removing_it():
    # T2 adds a 70 m tower west of an unchanged 15 m building B; from the cameras west of
    # the tower its silhouette covers B's roof, which T1 shows there
    t1 = box_mesh([(30.0, 0.0, 20.0, 20.0, 15.0)])
    tower = box_corners(0, 0, 12, 12, 70)
    poses = [(x, y, heading, tilt) for x in (-45.0, -30.0) for y in (-4.0, 4.0) for heading, tilt in [(90.0, 30.0), (0.0, 0.0)]]
    views = _views(t1, _silhouette(tower), t2_changed=_roof_grid(-5, 5, -5, 5, 70.0), poses=poses)
    ground = GroundModel(t1)
    blind = extract_changes(views, ground, DetectionParams(min_cluster_points=10, new_structure_occludes=False))
    assert any(c.kind == "removed" and c.points[:, 0].min() > 15 for c in blind)  # B 'removed' without the rule
    clusters = extract_changes(views, ground, DetectionParams(min_cluster_points=10))
    assert [c.kind for c in clusters] == ["added"]
    assert clusters[0].points[:, 0].max() < 10  # the tower only


def _split_roof(t1):
    """The building faces facing up become an object of their own (a roof exported apart
    from its walls, as many city models are)."""
    tri = t1.vertices[t1.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    up = (t1.face_labels == LABEL_ID["building"]) & (n[:, 2] > 0.9 * np.linalg.norm(n, axis=1))
    t1.face_object = t1.face_object.copy()
    t1.face_object[up] = t1.face_object.max() + 1 + t1.face_object[up]
    return t1


def test_building_units_join_a_roof_and_its_walls_not_a_neighbour():
    from perception.extract import building_units

    g = np.mgrid[-10:10.1:1.0, -10:10.1:1.0].reshape(2, -1).T
    roof_a = np.c_[g, np.full(len(g), 8.0)]
    walls_a = np.concatenate([np.c_[np.full(21, x), np.arange(-10, 11.0), np.full(21, z)]
                              for x in (-10.0, 10.0) for z in (0.0, 4.0, 8.0)])
    b = roof_a + [20.0, 0.0, 4.0]  # a taller neighbour wall to wall in a row
    walls_b = np.concatenate([walls_a, walls_a[walls_a[:, 2] == 8.0] + [0, 0, 4.0]]) + [20.0, 0.0, 0.0]
    pts = np.concatenate([roof_a, walls_a, b, walls_b])
    grp = np.repeat([5, 9, 2, 7], [len(roof_a), len(walls_a), len(b), len(walls_b)])
    unit = building_units(pts, grp)
    u = [np.unique(unit[grp == k]) for k in (5, 9, 2, 7)]
    assert all(len(x) == 1 for x in u)
    assert u[0][0] == u[1][0] and u[2][0] == u[3][0] and u[0][0] != u[2][0]
    assert sorted(np.unique(unit)) == [0, 1]


@pytest.mark.parametrize("heights", [(15.0, 19.0), (15.0, 15.0)])
def test_a_merged_mesh_comes_apart_at_its_roofs_and_walls(heights):
    # a reconstruction's mesh (one object): two row neighbours share the wall x = 10 and its
    # vertices, so their faces are one connected piece. Their roofs come apart at the step
    # between them, or at the shared wall where they are of one height; a per-object export
    # of the same buildings keeps its objects (not a merged mesh)
    ha, hb = heights
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, ha), (20.0, 0.0, 20.0, 20.0, hb), (-60.0, 60.0, 10.0, 10.0, 9.0),
                   (60.0, -60.0, 10.0, 10.0, 9.0)])
    own = BuildingObjects(t1)
    assert not own.merged and len(np.unique(own.group)) == 4
    t1.face_object = np.zeros_like(t1.face_object)
    merged = BuildingObjects(t1)
    assert merged.merged and len(np.unique(merged.group)) == 4
    # a city model whose one object holds three rooftop units of a building stays per object
    few = box_mesh([(0.0, 0.0, 20.0, 20.0, ha), (20.0, 0.0, 20.0, 20.0, hb), (-60.0, 60.0, 10.0, 10.0, 9.0),
                    (60.0, -60.0, 10.0, 10.0, 9.0), (55.0, 55.0, 2.0, 2.0, 1.0), (58.0, 55.0, 2.0, 2.0, 1.0),
                    (61.0, 55.0, 2.0, 2.0, 1.0)])
    few.face_object = np.where(few.face_object >= 5, 5, few.face_object)
    assert not BuildingObjects(few).merged
    for x, h in ((0.0, ha), (20.0, hb)):  # each roof is one building, with the walls it rises to
        (g,) = np.unique(merged.group[(np.abs(merged.points[:, 0] - x) < 8) & (np.abs(merged.points[:, 1]) < 8)])
        pts = merged.points_of(g)
        assert pts[:, 2].max() == pytest.approx(h, abs=0.01)
        assert (np.abs(pts[:, 0] - (20.0 - x)) < 8).mean() < 0.02  # none of the neighbour's roof


def test_roof_segments_keep_a_gabled_roof_and_its_stairwell_and_a_continuous_envelope():
    from perception.extract import roof_segments

    g = np.mgrid[-10:10.1:1.0, -10:10.1:1.0].reshape(2, -1).T
    gable = np.c_[g, 20.0 - np.abs(g[:, 1])]  # 45°, eaves 10 m, ridge 20 m
    seg = roof_segments(gable, np.zeros(len(gable), int), np.full(len(gable), 0.707))
    assert len(np.unique(seg)) == 1
    roof = np.c_[g, np.full(len(g), 15.0)]
    s = np.mgrid[-1:1.1:1.0, -1:1.1:1.0].reshape(2, -1).T
    stair = np.c_[s, np.full(len(s), 18.0)]  # 3 x 3 m, 3 m over the roof
    walls = np.concatenate([np.c_[np.full(3, x), np.full(3, y), [15.5, 16.5, 17.5]] for x in (-1.0, 1.0) for y in (-1.0, 1.0)])
    pts = np.concatenate([roof, stair, walls])
    nz = np.r_[np.ones(len(roof) + len(stair)), np.zeros(len(walls))]
    assert len(np.unique(roof_segments(pts, np.zeros(len(pts), int), nz))) == 1
    # two neighbours of one height under one continuous envelope (no wall between them):
    # one building, the rule's stated limit; a step of a storey between them: two
    wide = np.mgrid[-10:30.1:1.0, -10:10.1:1.0].reshape(2, -1).T
    flat = np.c_[wide, np.full(len(wide), 15.0)]
    assert len(np.unique(roof_segments(flat, np.zeros(len(flat), int), np.ones(len(flat))))) == 1
    step = flat + np.c_[np.zeros((len(flat), 2)), np.where(flat[:, 0] > 10, 3.0, 0.0)]
    seg = roof_segments(step, np.zeros(len(step), int), np.ones(len(step)))
    assert len(np.unique(seg)) == 2 and len(np.unique(seg[step[:, 0] < 9])) == 1


@pytest.mark.parametrize("merged", [False, True])
def test_an_extension_completes_its_building(merged):
    # A (20 x 20 x 8 m, roof and walls two objects) gets a 10 m annex on its east wall,
    # 1.4 m short of its neighbour B; T2 triangulates only the middle of the annex roof.
    # merged: the whole T1 is one object (a photogrammetry mesh): its pieces still count
    t1 = _split_roof(box_mesh([(0.0, 0.0, 20.0, 20.0, 8.0), (26.4, 0.0, 10.0, 20.0, 10.0),
                               (-60.0, 60.0, 10.0, 10.0, 9.0), (60.0, -60.0, 10.0, 10.0, 9.0)]))
    if merged:
        t1.face_object = np.zeros_like(t1.face_object)
    buildings = BuildingObjects(t1)
    assert len(np.unique(buildings.group)) == 4
    annex = box_corners(15.0, 0.0, 10.0, 20.0, 8.0)
    views = _views(t1, _silhouette(annex), t2_changed=_roof_grid(14, 17, -9, 9, 8.0))
    clusters = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10), buildings=buildings)
    new = [c for c in clusters if c.kind == "added"]
    assert len(new) == 1
    assert len(new[0].evidence["completed"]) == 1, "the extension was not completed with its building (alone)"
    lo, hi = new[0].points.min(0), new[0].points.max(0)
    assert lo[0] < -9 and hi[0] > 18 and lo[1] < -9 and hi[1] > 9  # A and the annex
    assert hi[2] < 9.5 and hi[0] < 21.5  # not B
    for c in clusters:  # A's east wall, hidden behind the annex at T2, is inside it
        assert np.all(c.points.min(0) >= lo - 0.5) and np.all(c.points.max(0) <= hi + 0.5)


def test_an_annex_seen_at_its_far_edge_completes_its_own_building_not_the_neighbour_across_the_gap():
    # A (12 m) with a 10 m wide, 8 m high annex on its east wall; B (10 m) stands 1.4 m
    # beyond the annex. A view that saw the annex's far edge: its mask's roof extent spills
    # to B's wall, while the few triangulated roof points stand against A's wall
    t1 = _split_roof(box_mesh([(0.0, 0.0, 20.0, 20.0, 12.0), (26.4, 0.0, 10.0, 20.0, 10.0),
                               (-60.0, 60.0, 10.0, 10.0, 9.0), (60.0, -60.0, 10.0, 10.0, 9.0)]))
    buildings = BuildingObjects(t1)
    a = int(buildings.group[np.argmin(np.linalg.norm(buildings.points - [0.0, 0.0, 12.0], axis=1))])
    b = int(buildings.group[np.argmin(np.linalg.norm(buildings.points - [26.4, 0.0, 10.0], axis=1))])
    assert a != b
    annex = np.random.default_rng(0).uniform([10.2, -10, 0.5], [20, 10, 8], (400, 3))
    spilled = _roof_grid(19.0, 20.8, -9, 9, 8.0, step=0.6)  # 1.2-0.6 m short of B's wall
    near_a = _roof_grid(11.0, 11.6, -1, 1, 8.0, step=0.6)
    roof = np.concatenate([spilled, near_a])
    against_a = _roof_grid(10.6, 11.2, -2, 2, 8.0, step=0.6)  # 0.6-1.2 m from A's wall
    assert len(spilled) > 3 * len(near_a)
    got = buildings.touching(annex, new_structure=against_a, roof_extent=roof)
    assert a in got and b not in got
    # without triangulated points against a wall, the masks' extent decides as before
    mid = _roof_grid(14.0, 16.0, -2, 2, 8.0)
    assert b in buildings.touching(annex, new_structure=mid, roof_extent=roof)
    # and the rule reads the distance: within 0.5 m of a wall none of those points abut it
    assert b in buildings.touching(annex, new_structure=against_a, roof_extent=roof, abut_m=0.5)
    # triangulated points between the two, 1.6-1.9 m from each wall: neither is completed
    between = np.concatenate([_roof_grid(11.7, 11.7, -0.3, 0.3, 8.0, step=0.3),  # three by each
                              _roof_grid(19.6, 19.6, -0.3, 0.3, 8.0, step=0.3)])
    got = buildings.touching(annex, new_structure=between, roof_extent=roof)
    assert a not in got and b not in got


def test_a_roof_seen_from_one_side_does_not_spill_in_front_of_its_facade():
    """All views on the building's west side: the west facade's mask pixels back-project
    onto the roof plane in a strip in front of it, masked in every one of them. The foot
    check drops the strip: the ground under it is seen unchanged by the same views."""
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 25)  # x, y -10..10, 25 m high
    roof = _roof_grid(-8, 8, -8, 8, 25.0)
    west = [(-45.0, -12.0, 90.0, 30.0), (-45.0, 12.0, 90.0, 30.0), (-35.0, 0.0, 90.0, 30.0), (-40.0, 0.0, 0.0, 0.0)]
    views = _views(t1, _silhouette(new), t2_changed=roof, poses=west)
    ground = GroundModel(t1)
    lo = {}
    for check in (False, True):
        (c,) = extract_changes(views, ground, DetectionParams(min_cluster_points=10, roof_foot_check=check))
        assert c.kind == "added"
        top = c.points[c.points[:, 2] > 20.0]
        lo[check] = float(top[:, 0].min())
        assert top[:, 0].max() > 8.0  # the whole roof, to the east edge, either way
    assert lo[False] < -13.0  # the strip in front of the west facade
    assert lo[True] > -11.5


@pytest.mark.parametrize("what", ["no_pair", "no_overlap"])
def test_views_that_could_not_compare_do_not_vote_against_a_change(what):
    """Three more views show the new building but could tell nothing about it: one had no
    aligned partner (the whole frame unjudged), or its partners' images did not reach the
    building. Their empty masks are no evidence of 'unchanged': counted as votes they sink
    the roof extent under its 80 % mask support and the removal check's 60 %."""
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 15)
    partial = _roof_grid(-9, -3, -9, 9, 15.0)
    views = _views(t1, _silhouette(new), t2_changed=partial)
    blind = _views(t1, lambda pose: np.zeros((CAM.height, CAM.width), bool),
                   poses=[(0.0, -20.0, 0.0, 0.0), (-20.0, 0.0, 0.0, 0.0), (20.0, 5.0, 0.0, 0.0)])
    for rec in blind:
        rec.judged = np.zeros_like(rec.mask)
        if what == "no_overlap":  # partners overlapped only the image's left quarter (open ground there)
            uu = np.arange(CAM.width)[None, :].repeat(CAM.height, 0)
            rec.judged = uu < CAM.width // 8
    ground = GroundModel(t1)
    out = {}
    for judged_only in (False, True):
        (c,) = extract_changes(views + blind, ground, DetectionParams(min_cluster_points=10, judged_only=judged_only))
        out[judged_only] = c
    assert out[False].points[:, 0].max() < 0  # the sparse points alone: the west third
    hi, lo = out[True].points.max(0), out[True].points.min(0)
    assert hi[0] > 8 and hi[1] > 8 and lo[1] < -8 and hi[0] < 12  # the whole roof


@pytest.mark.parametrize("split", [True, False])
def test_neighbours_sharing_a_wall_are_one_change_each(split):
    # a perimeter block: A (removed) and B (15 m, as tall) share the wall x = 10; B gets a
    # 12 m deep wing on its south side that reaches 2 m along A's south wall; A's removal
    # mask spills 2 m across the shared wall onto B's roof. T2 triangulates the wing's roof.
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0), (20.0, 0.0, 20.0, 20.0, 15.0), (-60.0, 60.0, 10.0, 10.0, 9.0)])
    wing = box_corners(19.0, -16.0, 22.0, 12.0, 12.0)
    spill = box_corners(11.0, 0.0, 2.0, 20.0, 15.2)[1::2]  # a strip at roof height
    views = _views(t1, _silhouette(box_corners(0.0, 0.0, 20.0, 20.0, 15.0), wing, spill),
                   t2_changed=_roof_grid(10, 28, -20, -12, 12.0))
    params = DetectionParams(min_cluster_points=10, split_by_building=split)
    clusters = extract_changes(views, GroundModel(t1), params, buildings=BuildingObjects(t1))

    def over(c, x0, x1):  # the cluster's points over that part of the row's roofs
        P = c.points
        return ((P[:, 0] > x0) & (P[:, 0] < x1) & (np.abs(P[:, 1]) < 9) & (P[:, 2] > 14)).any()

    both = [c for c in clusters if over(c, -9, -1) and over(c, 21, 29)]
    if not split:  # the behaviour before: A's hull took B in
        assert both
        return
    assert not both, "one change took in both neighbours"
    (a,) = [c for c in clusters if over(c, -9, -1)]
    assert a.kind == "removed" and len(a.evidence["completed"]) == 1 and a.points[:, 0].max() < 12.5
    wings = [c for c in clusters if c.evidence["t2_added"] > 100]
    assert len(wings) == 1 and over(wings[0], 21, 29)  # the wing with its building B
    assert wings[0].points[:, 1].min() < -20 and wings[0].points[:, 0].max() > 29


@pytest.mark.parametrize("drop", [True, False])
def test_a_lone_roof_extent_point_does_not_move_the_hull(drop):
    # a new 20 x 20 x 15 m building, and a 0.8 m speck at its roof height 7 m off its east
    # wall that every view masks (a mask artefact): its roof-plane points are a few, alone
    t1 = box_mesh([])
    speck = box_corners(18.0, 0.0, 0.8, 0.8, 15.0)[1::2]
    views = _views(t1, _silhouette(box_corners(0, 0, 20, 20, 15), speck), t2_changed=_roof_grid(-9, 9, -9, 9, 15.0))
    params = DetectionParams(min_cluster_points=10, roof_foot_check=False, drop_strays=drop)
    (c,) = extract_changes(views, GroundModel(t1), params)
    assert c.kind == "added" and c.points[:, 0].min() < -8 and c.points[:, 1].max() > 8
    if drop:
        assert c.points[:, 0].max() < 12.0
    else:  # the behaviour before: the hull reached out to the speck
        assert c.points[:, 0].max() > 16.0


def test_an_excavation_is_marked_and_its_floor_is_not_set_by_noise():
    # T2: a 30 x 30 m pit at the origin, its floor 5 m down (triangulated on a 16 x 16 m
    # grid) and eight mismatched features 2.5-3 m under it; the masks hold the pit
    t1 = box_mesh([])
    floor = _roof_grid(-8, 8, -8, 8, -5.0, step=2.0)
    noise = np.column_stack([np.arange(8) - 4.0, np.arange(8) % 3 - 1.0, -7.5 - 0.06 * np.arange(8)])
    views = _views(t1, _silhouette(box_corners(0.0, 0.0, 30.0, 30.0, 0.0)[::2]),
                   t2_changed=np.concatenate([floor, noise]))
    for rec in views:
        rec.t2_sign = -np.ones(len(rec.t2_changed), int)
    (c,) = extract_changes(views, GroundModel(t1), DetectionParams(min_cluster_points=10))
    assert c.kind == "removed" and c.evidence["excavation"]
    assert -5.5 < c.points[:, 2].min() < -4.5 and c.points[:, 2].max() > -0.5
    # a removed building is no excavation
    t1b = box_mesh([(0.0, 0.0, 20.0, 20.0, 15.0)])
    viewsb = _views(t1b, _silhouette(box_corners(0.0, 0.0, 20.0, 20.0, 15.0)))
    (b,) = extract_changes(viewsb, GroundModel(t1b), DetectionParams(min_cluster_points=10))
    assert b.kind == "removed" and not b.evidence["excavation"]


def test_a_pit_beside_a_new_building_gives_its_roof_no_extent():
    # as above, but the pit is 26 m wide, 5 m east of the building, its floor weakly
    # textured (a few dug points, 4 m apart, triangulated behind T1: too sparse for the sight
    # lines to carve the plane), and the recent captures are four nadir views west of it
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 15)
    pit = np.array([[x, y, z] for x in (15.0, 41.0) for y in (-13.0, 13.0) for z in (-4.0, 0.0)])
    roof = _roof_grid(-9, 9, -9, 9, 15.0, step=3.0)
    dug = _roof_grid(16.0, 40.0, -12.0, 12.0, -3.0, step=4.0)
    poses = [(x, y, 0.0, 0.0) for (x, y) in [(-20.0, -10.0), (-20.0, 10.0), (0.0, -10.0), (0.0, 10.0)]]
    views = _views(t1, _silhouette(new, pit), poses=poses)
    for rec in views:  # what each camera triangulated: the roof, and the dug points it sees
        seen = dug[~_segment_hits_box(rec.pose.position, dug, (-10, -10, 0), (10, 10, 15))]
        rec.t2_changed = np.concatenate([roof, seen])
        rec.t2_sign = np.r_[np.ones(len(roof), int), -np.ones(len(seen), int)]
    ghost = lambda p: (p[:, 0] > 12.0).sum()  # noqa: E731
    on_roof = lambda p: ((np.abs(p[:, 0]) < 9) & (np.abs(p[:, 1]) < 9)).sum()  # noqa: E731

    def extent():  # the plane points the views support (extract._extract's check)
        R = roof_plane_points(views, 15.0, roof[:, :2], 12.0)
        v, h = view_consistency(R, np.zeros(len(R), bool), views, roof_masks=True)
        return R[(v >= 2) & (h >= 0.8 * v) & (h >= 1)]

    before = extent()
    assert ghost(before) > 50  # the pit's pixels on the roof plane, supported
    for rec in views:
        rec.receded = rec.receded_regions(min_points=5, max_front=0.2)
    # the two views over the building see it and the pit apart; from the two further west,
    # the building's silhouette joins the pit's: one region, mostly in front, not receded
    assert [rec.receded is not None for rec in views] == [False, False, True, True]
    after = extent()
    assert ghost(after) == 0
    assert on_roof(after) == on_roof(before) > 500  # the roof's own pixels stay


def test_receded_regions_are_the_mask_components_behind_t1():
    from perception.detect import receded_regions

    mask = np.zeros((60, 90), bool)
    mask[5:25, 5:25] = True     # a pit: points behind T1
    mask[5:25, 35:55] = True    # a new roof: points in front
    mask[35:55, 5:25] = True    # a replacement: both
    mask[35:55, 60:80] = True   # no points at all
    grid = lambda u0, v0, n=4: np.array([[u0 + 4 * i, v0 + 4 * j] for i in range(n) for j in range(n)], float)  # noqa: E731
    behind = np.concatenate([grid(7, 7), grid(7, 37, 3)])
    front = np.concatenate([grid(37, 7), grid(7, 37, 3), [[np.nan, np.nan], [500.0, 5.0]]])
    r = receded_regions(mask, front, behind)
    assert r[5:25, 5:25].all() and r.sum() == 400  # only the pit
    assert not receded_regions(mask, front, behind[:4], min_points=5).any()  # too few points
    assert receded_regions(mask, front, behind, max_front=0.5)[35:55, 5:25].all()  # half and half


def test_a_shadow_in_the_mask_keeps_a_ghost_strip_unless_the_foot_check_reads_the_geometric_cue():
    """As above, and the building's shadow falls west of it, where the strip lies: the
    appearance cue extended the fused mask over that ground (its look changed, its
    geometry did not), so the strip's feet read masked. Read in the geometric cue's mask
    (``roof_foot_geometric``), they are open ground again; the shadow's own pixels put
    more points on the plane, further out, which hide the feet nearer the wall from the
    lines through them, so the check takes a second round (``roof_foot_passes``)."""
    t1 = box_mesh([])
    new = box_corners(0, 0, 20, 20, 25)
    shadow = box_corners(-15.0, 0.0, 10.0, 20.0, 0.5)  # x -20..-10, on the ground
    roof = _roof_grid(-8, 8, -8, 8, 25.0)
    west = [(-45.0, -12.0, 90.0, 30.0), (-45.0, 12.0, 90.0, 30.0), (-35.0, 0.0, 90.0, 30.0), (-40.0, 0.0, 0.0, 0.0)]
    views = _views(t1, _silhouette(new, shadow), t2_changed=roof, poses=west)
    for rec in views:  # the geometric cue: the building alone
        rec.geometric = _silhouette(new)(rec.pose) & np.isfinite(rec.depth)
    ground = GroundModel(t1)
    lo, on_roof = {}, {}
    for geometric, passes in [(False, 3), (True, 1), (True, 3)]:
        params = DetectionParams(min_cluster_points=10, roof_foot_geometric=geometric, roof_foot_passes=passes)
        (c,) = extract_changes(views, ground, params)
        top = c.points[c.points[:, 2] > 20.0]
        lo[geometric, passes] = float(top[:, 0].min())
        on_roof[geometric, passes] = int(((np.abs(top[:, 0]) < 8) & (np.abs(top[:, 1]) < 8)).sum())
        assert c.kind == "added" and top[:, 0].max() > 8.0
    assert lo[False, 3] < -19.0  # the strip stays, out over the shadow
    assert -17.0 < lo[True, 1] < -13.0  # its outer part goes
    assert lo[True, 3] > -11.5
    assert on_roof[False, 3] == on_roof[True, 3] > 250  # the roof is kept


def _with_prism(t1, polygon, height):
    """``t1`` with one more building object: the ``polygon`` (plan, metres) extruded to ``height``."""
    import trimesh
    from shapely.geometry import Polygon

    from planning.scene import Mesh

    m = trimesh.creation.extrude_polygon(Polygon(polygon), height)
    v = np.asarray(m.vertices, float)
    f = np.asarray(m.faces) + len(t1.vertices)
    uv = np.stack([v[:, 0] / 160.0 + 0.5, v[:, 1] / 160.0 + 0.5], axis=1).astype(np.float32)
    return Mesh(vertices=np.concatenate([t1.vertices, v]), faces=np.concatenate([t1.faces, f]).astype(np.int32),
                face_labels=np.concatenate([t1.face_labels, np.full(len(f), LABEL_ID["building"], np.int8)]),
                face_material=np.concatenate([t1.face_material, np.ones(len(f), np.int32)]),
                uv=np.concatenate([t1.uv, uv]), vertex_colors=np.ones((len(v) + len(t1.vertices), 4), np.float32),
                materials=t1.materials, face_object=np.concatenate([t1.face_object, np.full(len(f), t1.face_object.max() + 1,
                                                                                            np.int32)]),
                object_names=t1.object_names + ["prism"])


L_SHAPE = [(-10.0, -15.0), (10.0, -15.0), (10.0, 0.0), (0.0, 0.0), (0.0, 15.0), (-10.0, 15.0)]


def test_an_annex_in_an_l_shaped_buildings_notch_short_of_its_walls_completes_that_building():
    # the annex fills the notch (x 0..10, y 0..15) and stands 2 m out of it, but its points
    # stop 3-4 m short of the notch's inner walls: nothing touches the L within 2 m. A
    # neighbour across an 8 m street (x 20..30) holds none of it
    t1 = _with_prism(box_mesh([(25.0, 5.0, 10.0, 20.0, 12.0), (-60.0, 60.0, 10.0, 10.0, 9.0), (60.0, -60.0, 10.0, 10.0, 9.0)]), L_SHAPE, 15.0)
    buildings = BuildingObjects(t1)
    ell = int(buildings.group[np.argmin(np.linalg.norm(buildings.points - [-5.0, 10.0, 15.0], axis=1))])
    annex = _roof_grid(3.0, 12.0, 4.0, 14.0, 12.0, step=1.0)
    assert not buildings._contacts(annex, 2.0)
    assert buildings.notch_of(annex) == ell
    assert buildings.touching(annex, new_structure=annex) == [ell]
    # a tower put up in the notch, over the L's top: not an extension of it
    assert buildings.notch_of(annex + [0.0, 0.0, 30.0]) is None
    # new structure out in the street, off the rectangle, or a handful of points: nothing
    assert buildings.notch_of(_roof_grid(14.0, 18.0, -10.0, 10.0, 8.0)) is None
    assert buildings.notch_of(annex[:4]) is None


def test_new_structure_beside_a_box_building_is_no_notch():
    # the same points beside a plain box (the L's west half): its rectangle is its plan, so
    # points 3-12 m off its wall are a building of their own
    t1 = _with_prism(box_mesh([(25.0, 5.0, 10.0, 20.0, 12.0), (-60.0, 60.0, 10.0, 10.0, 9.0), (60.0, -60.0, 10.0, 10.0, 9.0)]), [(-10.0, -15.0), (0.0, -15.0), (0.0, 15.0), (-10.0, 15.0)],
                     15.0)
    buildings = BuildingObjects(t1)
    annex = _roof_grid(3.0, 12.0, 4.0, 14.0, 12.0, step=1.0)
    assert buildings.notch_of(annex) is None
    assert buildings.touching(annex, new_structure=annex) == []
