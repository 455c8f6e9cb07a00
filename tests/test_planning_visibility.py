import numpy as np
import pytest
from scipy import sparse

from planning.config import CameraConfig
from planning.scene import Material, Mesh, load_bundle
from planning.view import ViewSet, orientation_rotations, project, rotation_from_heading_tilt
from planning.visibility import VisibilityParams, visibility_matrix
from planning.sample import sample_mesh
from planning.candidate_views import candidate_views

CAM = CameraConfig()


def wall_mesh() -> Mesh:
    """Ground square of 200 m and a wall 2 m thick, 60 m tall, along x = 0."""
    v = [[-100, -100, 0], [100, -100, 0], [100, 100, 0], [-100, 100, 0]]
    f = [[0, 1, 2], [0, 2, 3]]
    x0, x1, y0, y1, h = -1.0, 1.0, -60.0, 60.0, 60.0
    b = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, h], [x1, y0, h], [x1, y1, h], [x0, y1, h]])
    bf = np.array([[4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]]) + 4
    verts = np.vstack([v, b]).astype(float)
    faces = np.vstack([f, bf]).astype(np.int32)
    n = len(faces)
    return Mesh(verts, faces, np.r_[np.zeros(2), np.full(10, 6)].astype(np.int8), np.zeros(n, np.int32),
                np.full((len(verts), 2), np.nan, np.float32), np.ones((len(verts), 4), np.float32),
                [Material("m", np.ones(4, np.float32))], np.r_[np.zeros(2), np.ones(10)].astype(np.int32), ["terrain", "building"])


def nadir_views(positions):
    pos = np.asarray(positions, float)
    return ViewSet(pos, np.repeat(orientation_rotations(30.0)[:1], len(pos), axis=0), np.zeros(len(pos)),
                   np.arange(len(pos)), np.zeros(len(pos)))


def test_sample_hidden_behind_a_wall_is_not_visible():
    mesh = wall_mesh()
    pts = np.array([[-5.0, 0.0, 0.0], [60.0, 0.0, 0.0]])
    nrm = np.array([[0, 0, 1.0], [0, 0, 1.0]])
    views = nadir_views([[40.0, 0.0, 120.0], [-40.0, 0.0, 120.0]])
    vis = visibility_matrix(pts, nrm, views, CAM, VisibilityParams(), mesh.raycasting_scene()).toarray()
    assert vis.dtype == bool and vis.shape == (2, 2)
    # west of the wall: hidden from the east camera (ray passes x = 0 at z = 13 m < 60 m), seen from the west
    assert not vis[0, 0] and vis[0, 1]
    assert vis[1, 0]
    # without occluders both are in the frustum of the east camera
    assert visibility_matrix(pts, nrm, views, CAM, VisibilityParams()).toarray()[0, 0]


def brute_force(points, normals, views, cam, params):
    out = np.zeros((len(points), len(views)), bool)
    for j in range(len(views)):
        uv, z = project(points, views.positions[j], views.rotations[j], cam)
        m = params.margin_px
        ok = (z > 0) & (uv[:, 0] >= -0.5 + m) & (uv[:, 0] <= cam.width - 0.5 - m) & (uv[:, 1] >= -0.5 + m) & (uv[:, 1] <= cam.height - 0.5 - m)
        d = views.positions[j] - points
        dist = np.linalg.norm(d, axis=1)
        cosang = np.einsum("ij,ij->i", d, normals) / dist
        ok &= (dist <= params.max_range) & (cosang >= np.cos(np.radians(params.max_incidence_deg)))
        out[:, j] = ok
    return out


@pytest.mark.parametrize("method", ["exact", "culled"])
def test_footprint_culling_matches_brute_force(box_bundle, method):
    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 4.0)
    rng = np.random.default_rng(0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0)
    # prior views plus free orientations (the general path)
    free = ViewSet(rng.uniform([-80, -80, 60], [80, 80, 130], (40, 3)),
                   rotation_from_heading_tilt(rng.uniform(0, 360, 40), rng.uniform(0, 60, 40)), -np.ones(40), np.arange(40) + 10**6,
                   np.ones(40))
    views = ViewSet.concat([v.subset(np.arange(0, len(v), 7)), free])
    params = VisibilityParams(max_range=170.0, max_incidence_deg=70.0, margin_px=20.0)
    got = visibility_matrix(s.points, s.normals, views, CAM, params, method=method).toarray()
    ref = brute_force(s.points, s.normals, views, CAM, params)
    assert got.sum() > 1000
    assert np.array_equal(got, ref)


def test_bad_inputs():
    views = nadir_views([[0, 0, 100.0]])
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        visibility_matrix(np.zeros((4, 2)), np.zeros((4, 2)), views, CAM)
    with pytest.raises(ValueError, match="must match"):
        visibility_matrix(np.zeros((4, 3)), np.zeros((3, 3)), views, CAM)
    with pytest.raises(ValueError, match="finite"):
        visibility_matrix(np.full((1, 3), np.nan), np.zeros((1, 3)), views, CAM)
    assert visibility_matrix(np.zeros((0, 3)), np.zeros((0, 3)), views, CAM).shape == (0, 1)


def test_position_masks_match_view_matrix(box_bundle):
    from planning.visibility import expand_slots, position_visibility, slot_counts

    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 5.0)
    v = candidate_views(s.points, 120.0, 25.0, 30.0)
    scene = m.raycasting_scene()
    full = visibility_matrix(s.points, s.normals, v, CAM, VisibilityParams(), scene)
    mask, table = position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene)
    assert table.shape == (len(v) // 5, 5) and mask.shape == (len(s), len(table))
    counts = slot_counts(mask).toarray()
    per_position = np.zeros_like(counts)
    for g, row in enumerate(table):
        per_position[:, g] = full[:, row].toarray().sum(axis=1)
    assert np.array_equal(counts, per_position) and counts.max() >= 2
    pick = np.array([7, 3, 12, len(v) - 1])
    assert (expand_slots(mask, table, pick) != full[:, pick]).nnz == 0


def boxes_mesh(boxes, size: float = 200.0) -> Mesh:
    """Ground square of side ``size`` and closed boxes ``(x0, y0, x1, y1, height)``."""
    h = size / 2.0
    verts = [np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], float)]
    faces = [np.array([[0, 1, 2], [0, 2, 3]])]
    bf = np.array([[4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    for i, (x0, y0, x1, y1, z) in enumerate(boxes):
        verts.append(np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], float))
        faces.append(bf + 4 + 8 * i)
    v, f = np.vstack(verts), np.vstack(faces).astype(np.int32)
    n = len(f)
    labels = np.r_[np.zeros(2), np.full(n - 2, 6)].astype(np.int8)
    return Mesh(v, f, labels, np.zeros(n, np.int32), np.full((len(v), 2), np.nan, np.float32), np.ones((len(v), 4), np.float32),
                [Material("m", np.ones(4, np.float32))], np.r_[np.zeros(2), np.ones(n - 2)].astype(np.int32), ["terrain", "building"])


def test_fast_visibility_agrees_with_exact():
    from planning.visibility import PROBE_STATS, position_visibility

    rng = np.random.default_rng(3)
    boxes = []
    for bx in range(-80, 80, 40):
        for by in range(-80, 80, 40):
            sx, sy = rng.uniform(10, 25, 2)
            boxes.append((bx + 5, by + 5, bx + 5 + sx, by + 5 + sy, rng.uniform(8, 70)))
    mesh = boxes_mesh(boxes)
    s = sample_mesh(mesh, np.zeros(mesh.n_faces), 4.0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0, seed=0)
    scene = mesh.raycasting_scene()
    exact, table = position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="exact")
    fast, table_f = position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="fast")
    assert np.array_equal(table, table_f)
    a, b = exact.tocsr(), fast.tocsr()
    union = (a.astype(bool) + b.astype(bool)).nnz
    identical = 1.0 - (a != b).nnz / union
    assert union > 100_000 and identical >= 0.98, identical
    # the probes really replaced rays, and the votes lose no observable sample (re-checked)
    rays = PROBE_STATS["probe_rays"] + PROBE_STATS["undecided_rays"] + PROBE_STATS["recheck_rays"]
    assert rays < 0.8 * PROBE_STATS["pairs"]
    obs_a, obs_b = np.diff(a.indptr) > 0, np.diff(b.indptr) > 0
    assert not (obs_a & ~obs_b).any() and (obs_b & ~obs_a).sum() <= 0.001 * obs_a.sum()


def test_culled_matches_exact_with_occlusion(box_bundle):
    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 3.0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0, seed=2)
    scene = m.raycasting_scene()
    exact = visibility_matrix(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="exact")
    culled = visibility_matrix(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="culled")
    assert exact.nnz > 10_000 and (exact != culled).nnz == 0
    with pytest.raises(ValueError, match="method"):
        visibility_matrix(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="quick")


@pytest.mark.parametrize("small_box_pairs", [0, 10 ** 9])
def test_compiled_kernel_matches_the_numpy_reference(box_bundle, monkeypatch, small_box_pairs):
    """'culled' runs the numba loops (planning/visibility_kernels.py): on both footprint paths
    (row intervals, whole boxes), in small windows, it gives the numpy reference's position
    masks bit for bit, occlusion included."""
    from planning import visibility as V

    assert V.compiled_kernels_available()
    monkeypatch.setattr(V, "SMALL_BOX_PAIRS", small_box_pairs)
    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 2.0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0, seed=3)
    scene = m.raycasting_scene()
    ref, table = V.position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="exact")
    blocks = list(V._visible_blocks(s.points, s.normals, v, CAM, VisibilityParams(), scene, 5_000, cull_rows=True,
                                    ray_pairs=7_000))
    assert len(blocks) > 5
    rows = np.concatenate([b[1] for b in blocks])
    cols = np.concatenate([b[2] for b in blocks])
    got = sparse.csc_matrix((np.concatenate([b[3] for b in blocks]), (rows, cols)), shape=ref.shape)
    assert ref.nnz > 20_000 and (got != ref).nnz == 0
    assert (np.diff(cols) >= 0).all()  # position order, as position_visibility's CSC needs
    culled, _ = V.position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="culled")
    assert (culled != ref).nnz == 0 and culled.indices.dtype == np.int32


def test_view_matrix_from_position_masks_matches_the_pairs(box_bundle):
    from planning import visibility as V

    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 3.0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0, seed=2)
    scene = m.raycasting_scene()
    mask, table = V.position_visibility(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="culled")
    got = V.view_matrix(mask, table, len(v))
    want = visibility_matrix(s.points, s.normals, v, CAM, VisibilityParams(), scene, method="exact").tocsc()
    assert want.nnz > 10_000 and got.shape == want.shape and (got != want).nnz == 0
    assert got.has_sorted_indices and np.array_equal(got.indices, want.indices)
    with pytest.raises(ValueError, match="position columns"):
        V.view_matrix(mask[:, :3], table, len(v))


def test_slot_counts_are_popcounts():
    from planning.visibility import slot_counts

    rng = np.random.default_rng(0)
    for dt in (np.uint8, np.uint16, np.uint64):
        vals = rng.integers(1, np.iinfo(dt).max, 500, dtype=dt, endpoint=True)
        m = sparse.csc_matrix((vals, (rng.integers(0, 40, 500), rng.integers(0, 9, 500))), shape=(40, 9))
        m.sum_duplicates()
        want = np.array([bin(int(x)).count("1") for x in m.data])
        assert (slot_counts(m).data == want).all()


@pytest.mark.parametrize("method", ["exact", "culled", "fast"])
def test_samples_behind_a_wall_stay_hidden(method):
    from planning.visibility import position_visibility

    mesh = boxes_mesh([(-1.0, -60.0, 1.0, 60.0, 60.0)])
    gx, gy = np.meshgrid(np.arange(-60.0, -3.0, 3.0), np.arange(-45.0, 46.0, 3.0))
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=1)
    nrm = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    v = candidate_views(np.vstack([pts, pts * [-1, 1, 1]]), 120.0, 15.0, 30.0, seed=1)
    mask, table = position_visibility(pts, nrm, v, CAM, VisibilityParams(), mesh.raycasting_scene(), method=method)
    m = mask.tocoo()
    stations = v.positions[table[:, 0]]
    s, c = pts[m.row], stations[m.col]
    # where the segment sample -> station crosses the wall's west face x = -1
    t = (-1.0 - s[:, 0]) / (c[:, 0] - s[:, 0])
    z = s[:, 2] + t * (c[:, 2] - s[:, 2])
    y = s[:, 1] + t * (c[:, 1] - s[:, 1])
    behind = (c[:, 0] > -1.0) & (z < 59.0) & (np.abs(y) < 59.0)
    assert m.nnz > 1000 and (c[:, 0] > 5.0).any()  # stations east of the wall do see some samples
    assert not behind.any()


def test_template_row_intervals_hold_each_positions_intervals():
    """The tabulated strip intervals of one station, translated, contain every station's own."""
    from planning import visibility as V
    from planning.candidate_views import views_at

    rng = np.random.default_rng(5)
    xy = rng.uniform(-300, 300, (60, 2))
    v = views_at(np.column_stack([xy, np.full(60, 120.0)]), 30.0)
    params = VisibilityParams()
    gpos, gviews = V._position_groups(v.positions)
    vbox = V._footprint_boxes(v, CAM, -3.0, 80.0, params)
    edges = V._footprint_edges(v, CAM, -3.0, 80.0, params)
    seg_g = np.repeat(np.arange(len(gpos)), 200)
    y0 = gpos[seg_g, 1] + rng.uniform(-400, 400, len(seg_g))
    t0, t1 = V._template_row_intervals(vbox, edges, gviews, gpos, seg_g, y0, 3.7)
    r0, r1 = V._row_intervals(vbox, edges, gviews, seg_g, y0, y0 + 3.7)
    has = r1 >= r0
    assert has.sum() > 1000 and (~has).sum() > 1000  # strips through and beside the footprints
    assert (t0[has] <= r0[has]).all() and (t1[has] >= r1[has]).all()
    assert np.max(r0[has] - t0[has]) < 0.1 and np.max(t1[has] - r1[has]) < 0.1  # a 5 cm wider strip
    # stations at two heights have footprints of two sizes: no template
    v2 = views_at(np.column_stack([xy, 120.0 + np.arange(60) % 2]), 30.0)
    g2, gv2 = V._position_groups(v2.positions)
    assert V._template_row_intervals(V._footprint_boxes(v2, CAM, -3.0, 80.0, params),
                                     V._footprint_edges(v2, CAM, -3.0, 80.0, params), gv2, g2,
                                     np.zeros(3, np.int64), np.zeros(3), 3.7) is None


def test_sorted_ray_batches_match_one_ray_per_pair(box_bundle):
    """Rays cast in small windows, sorted by sample, give each pair its own ray's answer."""
    from scipy import sparse

    from planning import visibility as V

    m = load_bundle(box_bundle).t1
    s = sample_mesh(m, np.zeros(m.n_faces), 3.0)
    v = candidate_views(s.points, 120.0, 15.0, 30.0, seed=2)
    scene = m.raycasting_scene()
    params = VisibilityParams()
    blocks = list(V._visible_blocks(s.points, s.normals, v, CAM, params, scene, 20_000, cull_rows=True, ray_pairs=30_000))
    assert len(blocks) > 5
    table = blocks[0][0]
    got = sparse.csr_matrix((np.concatenate([b[3] for b in blocks]).astype(np.int64),
                             (np.concatenate([b[1] for b in blocks]), np.concatenate([b[2] for b in blocks]))),
                            shape=(len(s), len(table)))
    # reference: conditions 1-3 without a scene, then one unsorted ray per pair
    free = list(V._visible_blocks(s.points, s.normals, v, CAM, params, None, 20_000, cull_rows=True))
    si, gi = np.concatenate([b[1] for b in free]), np.concatenate([b[2] for b in free])
    mk = np.concatenate([b[3] for b in free]).astype(np.int64)
    gpos = v.positions[table[:, 0]]
    occ = V._occluded(scene, s.points[si], gpos[gi] - s.points[si], s.normals[si])
    assert 0.1 < occ.mean() < 0.9
    ref = sparse.csr_matrix((mk[~occ], (si[~occ], gi[~occ])), shape=got.shape)
    assert ref.nnz > 10_000
    # the reference takes camera - sample in float64, the planner in float32: a grazing ray may flip
    assert (got != ref).nnz <= 1e-4 * ref.nnz
