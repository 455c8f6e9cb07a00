"""The synthetic city generator writes valid scene bundles: loadable, labelled, textured,
T1 a reconstruction, ground-truth hulls closed and containing the changed buildings."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from planning.config import LABEL_ID, CameraConfig
from planning.scene import SceneError, load_bundle
from planning.view import rotation_from_heading_tilt
from perception.render import Renderer

NADIR = rotation_from_heading_tilt(0.0, 0.0)[0]


@pytest.fixture(scope="module")
def city(tmp_path_factory) -> Path:
    from mission.world.synth import synth_bundle

    return synth_bundle(tmp_path_factory.mktemp("w") / "city", size=170.0, n_changes=5, seed=1, texture_px=128, quiet=True)


def _object_vertices(mesh, name_prefix: str) -> np.ndarray:
    objs = [i for i, n in enumerate(mesh.object_names) if n.startswith(name_prefix)]
    faces = mesh.faces[np.isin(mesh.face_object, objs)]
    return mesh.vertices[np.unique(faces)]


def _inside(hull_v: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Largest signed distance of each point outside the convex hull (<= 0 inside)."""
    from scipy.spatial import ConvexHull

    eq = ConvexHull(hull_v).equations
    return (pts @ eq[:, :3].T + eq[:, 3]).max(axis=1)


def test_bundle_follows_the_contract(city):
    m = yaml.safe_load((city / "scene.yaml").read_text())
    assert m["frame"] == "enu" and m["t1"] == "t1.glb" and m["t2"] == "t2.glb"
    assert m["t1_lighting"] == "baked" and m["t2_lighting"] == "none"
    assert m["labels"]["from"] == "names"
    assert {"lat", "lon", "alt"} <= set(m["origin"])
    kinds = [c["kind"] for c in m["changes"]]
    assert len(kinds) == 5 and set(kinds) == {"added", "removed", "modified"}
    for c in m["changes"]:
        assert (city / c["hull"]).is_file()
    b = load_bundle(city)
    assert b.t1_lighting == "baked" and b.t2 is not None
    for mesh in (b.t1, b.t2):
        present = set(np.unique(mesh.face_labels).tolist())
        for label in ("terrain", "vegetation", "vehicle", "building"):
            assert LABEL_ID[label] in present, label
        assert all(mat.texture is not None for mat in mesh.materials)  # a few shared atlases, not per face
        assert len(mesh.materials) <= 20
        assert np.isfinite(mesh.uv).all()
    # buildings below and above the 40 m split exist somewhere in T1 or T2
    # T1 is a reconstruction: half-resolution textures, light baked into COLOR_0
    t1_tex = {m.name: m.texture.shape[0] for m in b.t1.materials}
    t2_tex = {m.name: m.texture.shape[0] for m in b.t2.materials}
    assert all(t1_tex[k] * 2 == t2_tex[k] for k in t1_tex)
    assert b.t1.vertex_colors[:, :3].std() > 0.05
    # T1's geometry is simplified + noisy: T1 building vertices are not on T2's planes
    assert b.t1.n_faces != b.t2.n_faces


def test_hulls_are_closed_and_contain_the_changed_buildings(city):
    import trimesh

    b = load_bundle(city)
    m = yaml.safe_load((city / "scene.yaml").read_text())
    whats = set()
    for entry, ch in zip(m["changes"], b.changes):
        hull = trimesh.Trimesh(ch.vertices, ch.faces, process=True)
        assert hull.is_watertight and hull.is_volume, ch.id
        assert ch.volume > 100.0
        whats.add(entry["what"])
        obj = entry.get("object")
        if entry["what"] == "added":
            assert not _object_vertices(b.t1, obj).size
            pts = _object_vertices(b.t2, obj)
            assert len(pts) and _inside(ch.vertices, pts).max() < 1e-3
        elif entry["what"] == "removed":
            assert not _object_vertices(b.t2, obj).size
            pts = _object_vertices(b.t1, obj)  # the reconstruction: 0.2-0.5 m noise
            assert len(pts) and np.quantile(_inside(ch.vertices, pts), 0.95) < 0.8
        elif entry["what"] in ("raised", "extended"):
            t1p, t2p = _object_vertices(b.t1, obj), _object_vertices(b.t2, obj)
            assert _inside(ch.vertices, t2p).max() < 1e-3
            assert np.quantile(_inside(ch.vertices, t1p), 0.95) < 0.8
            if entry["what"] == "raised":
                assert t2p[:, 2].max() > t1p[:, 2].max() + 8.0
            else:
                area = lambda p: np.ptp(p[:, 0]) * np.ptp(p[:, 1])  # noqa: E731
                assert area(t2p) > area(t1p) * 1.1
        else:  # excavated: T2 ground inside the pit is below T1's, and inside the hull
            assert entry["kind"] == "removed"
            hv = ch.vertices
            terr = b.t2.face_labels == LABEL_ID["terrain"]
            v2 = b.t2.vertices[np.unique(b.t2.faces[terr])]
            lo, hi = hv.min(0), hv.max(0)
            inpit = v2[(v2[:, 0] > lo[0] + 6) & (v2[:, 0] < hi[0] - 6) & (v2[:, 1] > lo[1] + 6) & (v2[:, 1] < hi[1] - 6)]
            assert len(inpit) and _inside(hv, inpit).max() < 1e-3
            assert inpit[:, 2].max() < hi[2] - 3.0
    assert whats == {"added", "removed", "raised", "extended", "excavated"}


def test_renders_show_the_change_and_different_appearance(city):
    b = load_bundle(city)
    cam = CameraConfig(width=320, height=240, hfov_deg=70.0)
    m = yaml.safe_load((city / "scene.yaml").read_text())
    added = next(c for c in m["changes"] if c["what"] == "added")
    pts = _object_vertices(b.t2, added["object"])
    centre = pts.mean(axis=0)
    pos = np.array([centre[0], centre[1], 120.0])
    r1 = Renderer(b.t1, lighting="baked").render(cam, pos, NADIR)
    r2 = Renderer(b.t2, lighting="none").render(cam, pos, NADIR)
    c = (120, 160)
    assert r2.label[c] == LABEL_ID["building"] and r1.label[c] != LABEL_ID["building"]
    assert r1.depth[c] - r2.depth[c] > 5.0
    # both worlds render textured detail (not flat colour)
    for r in (r1, r2):
        g = r.rgb.astype(float).mean(axis=2)
        assert np.abs(np.diff(g, axis=1)).mean() > 1.0


def test_generation_is_deterministic(tmp_path):
    from mission.world.synth import synth_bundle

    a = synth_bundle(tmp_path / "a", size=90.0, n_changes=2, seed=5, texture_px=64, quiet=True)
    c = synth_bundle(tmp_path / "c", size=90.0, n_changes=2, seed=5, texture_px=64, quiet=True)
    assert (a / "scene.yaml").read_text() == (c / "scene.yaml").read_text()
    ba, bc = load_bundle(a), load_bundle(c)
    np.testing.assert_array_equal(ba.t2.vertices, bc.t2.vertices)
    np.testing.assert_array_equal(ba.t1.vertex_colors, bc.t1.vertex_colors)
    d = synth_bundle(tmp_path / "d", size=90.0, n_changes=2, seed=6, texture_px=64, quiet=True)
    assert load_bundle(d).t2.n_faces != ba.t2.n_faces or not np.array_equal(load_bundle(d).t2.vertices, ba.t2.vertices)


def test_each_excavation_has_its_own_pit_and_hull(tmp_path):
    # ten changes cycle through the five kinds twice: two excavations on two lots (the
    # generator once kept one pit, so both ground truths named the last one)
    from mission.world.synth import synth_bundle
    from planning.prior_path import ground_below

    root = synth_bundle(tmp_path / "c", size=200.0, n_changes=10, seed=0, texture_px=64, quiet=True)
    dug = {c["id"] for c in yaml.safe_load((root / "scene.yaml").read_text())["changes"] if c["what"] == "excavated"}
    b = load_bundle(root)
    pits = [c for c in b.changes if c.id in dug]
    assert len(pits) == 2
    (lo0, hi0), (lo1, hi1) = [(c.vertices.min(0), c.vertices.max(0)) for c in pits]
    assert np.any(lo0[:2] > hi1[:2]) or np.any(lo1[:2] > hi0[:2])  # disjoint in plan
    for c in pits:
        xy = c.vertices[:, :2].mean(axis=0)[None]
        assert ground_below(b.t1, xy)[0] - ground_below(b.t2, xy)[0] > 3.0  # dug in T2


def test_a_hillside_site_rises_and_its_buildings_stand_on_it(tmp_path):
    # real city data is seldom flat or at the origin: --relief 30 --base-z 20
    from scipy.spatial import cKDTree

    from mission.world.synth import synth_bundle

    root = synth_bundle(tmp_path / "hill", size=170.0, n_changes=5, seed=1, texture_px=64, quiet=True,
                        relief_m=30.0, base_z=20.0)
    m = yaml.safe_load((root / "scene.yaml").read_text())
    assert m["synth"]["relief_m"] == 30.0 and m["synth"]["base_z_m"] == 20.0
    b = load_bundle(root)
    terr = b.t1.vertices[np.unique(b.t1.faces[b.t1.face_labels == LABEL_ID["terrain"]])]
    assert terr[:, 2].min() > 15.0 and np.ptp(terr[:, 2]) > 10.0  # lifted, and a slope over 170 m
    assert not any(LABEL_ID["water"] == lab for lab in np.unique(b.t1.face_labels))  # no river on a slope
    ground = cKDTree(terr[:, :2])  # the terrain grid runs under the buildings too

    def ground_at(xy):
        _, i = ground.query(xy, k=4)
        return float(terr[i, 2].mean())

    for name in sorted({n for n in b.t1.object_names if n.startswith("building_") and n.endswith("_facade")})[:6]:
        v = _object_vertices(b.t1, name)
        g = ground_at(v[:, :2].mean(0))
        assert v[:, 2].min() < g + 0.5 and v[:, 2].max() > g + 3.0  # walls reach down to the slope
    for ch in b.changes:  # every ground-truth hull reaches the ground it stands on
        assert ch.vertices[:, 2].min() < ground_at(ch.vertices[:, :2].mean(0)) + 1.0, ch.id
    with pytest.raises(SceneError, match="relief"):
        synth_bundle(tmp_path / "x", size=100.0, relief_m=-1.0)


def test_bad_arguments_are_clear_errors(tmp_path):
    from mission.world.synth import footprints_bundle, synth_bundle

    with pytest.raises(SceneError, match="size"):
        synth_bundle(tmp_path / "x", size=10.0)
    with pytest.raises(SceneError, match="changes"):
        synth_bundle(tmp_path / "x", size=100.0, n_changes=-1)
    with pytest.raises(SceneError, match="not found"):
        footprints_bundle(tmp_path / "missing.geojson", tmp_path / "y")
    (tmp_path / "bad.geojson").write_text(json.dumps({"type": "Feature"}))
    with pytest.raises(SceneError, match="FeatureCollection"):
        footprints_bundle(tmp_path / "bad.geojson", tmp_path / "y")


def test_footprints_bundle(tmp_path):
    from mission.world.synth import footprints_bundle

    lat0, lon0 = 60.17, 24.94
    feats = []
    for i, (cx, cy, w, h, height) in enumerate([(-30, -20, 18, 12, 9.0), (25, 10, 22, 16, 55.0), (0, 35, 14, 14, 15.0), (-35, 30, 12, 20, 7.0)]):
        c = np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2], [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]])
        lon = lon0 + c[:, 0] / (111320 * np.cos(np.radians(lat0)))
        lat = lat0 + c[:, 1] / 110540
        ring = np.column_stack([lon, lat]).tolist()
        feats.append({"type": "Feature", "properties": {"height": height},
                      "geometry": {"type": "Polygon", "coordinates": [ring + [ring[0]]]}})
    src = tmp_path / "fp.geojson"
    src.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    out = footprints_bundle(src, tmp_path / "fp", n_changes=3, seed=0, texture_px=64, quiet=True)
    b = load_bundle(out)
    assert abs(b.geo.lat - lat0) < 1e-3 and abs(b.geo.lon - lon0) < 1e-3
    assert len(b.changes) == 3
    tall = _object_vertices(b.t1, "building_0001")  # T1 holds every footprint
    assert tall[:, 2].max() == pytest.approx(55.0, abs=3.5)
    ext = tall[:, :2].max(0) - tall[:, :2].min(0)
    assert ext == pytest.approx([22, 16], abs=2.0)  # T1 geometric noise


def test_perimeter_blocks_share_walls_and_build_a_bundle(tmp_path):
    import shapely.geometry as sg

    from mission.world.footprints import layout_from_footprints, perimeter_blocks
    from mission.world.synth import blocks_bundle

    fc = perimeter_blocks(2, np.random.default_rng(0))
    assert 30 <= len(fc["features"]) <= 48
    src = tmp_path / "b.geojson"
    src.write_text(json.dumps(fc))
    lay, _ = layout_from_footprints(src, np.random.default_rng(0))
    polys = [sg.Polygon(b.footprint) for b in lay.buildings]
    # a common wall: the footprints grown by 0.2 m overlap over 0.4 m x 5 m or more
    walls = [sum(a.buffer(0.2).intersection(b.buffer(0.2)).area > 2.0 for b in polys if b is not a) for a in polys]
    assert min(walls) >= 1 and np.mean(walls) >= 1.8  # a ring: each against its neighbours
    assert all(p.area > 120 for p in polys)
    with pytest.raises(SceneError, match="blocks must be at least 1"):
        perimeter_blocks(0, np.random.default_rng(0))
    out = blocks_bundle(tmp_path / "blocks", n_blocks=1, n_changes=2, seed=1, texture_px=64, quiet=True)
    b = load_bundle(out)
    assert len(b.changes) == 2 and (out / "footprints.geojson").is_file()


@pytest.mark.parametrize("seed", [34, 37, 40])
def test_an_extension_is_never_built_into_a_removed_neighbours_lot(tmp_path, seed):
    """Perimeter blocks of seeds that did so (the annex filled the old volume the removal's
    ground truth holds): every annex stays clear of the removed buildings' footprints."""
    import shapely.geometry as sg

    from mission.world.footprints import layout_from_footprints, perimeter_blocks
    from mission.world.synth import plan_changes

    src = tmp_path / "b.geojson"
    src.write_text(json.dumps(perimeter_blocks(3, np.random.default_rng(seed))))
    rng = np.random.default_rng(seed)
    lay, _ = layout_from_footprints(src, rng)
    t1 = {b.id: b for b in lay.buildings}
    t2, changes = plan_changes(lay, 6, rng)
    removed = [sg.Polygon(t1[c.building].footprint) for c in changes if c.what == "removed"]
    annexes = [sg.Polygon(b.annex) for b in t2 if b.annex is not None]
    assert removed and len(changes) == 6
    assert all(a.intersection(r).area < 0.5 for a in annexes for r in removed)


def test_layout_has_low_and_high_buildings_and_varied_roofs():
    from mission.world.synth import make_layout

    lay = make_layout(600.0, np.random.default_rng(0))
    heights = np.array([b.height for b in lay.buildings])
    assert (heights < 40).sum() >= 10 and (heights > 40).sum() >= 2
    assert {b.roof for b in lay.buildings} == {"flat", "gable", "hip", "stepped"}
    assert any(len(b.footprint) == 6 for b in lay.buildings)  # L shapes
    assert lay.river is not None and lay.roads_x and lay.roads_y and len(lay.trees) > 100 and lay.parking


def test_trees_are_cleared_where_a_building_goes_up():
    from mission.world.synth import _clear_of

    l_shape = np.array([[0, 0], [20, 0], [20, 10], [10, 10], [10, 20], [0, 20]], float)
    trees = [(5.0, 5.0, 3.0, 10.0),    # inside
             (22.0, 5.0, 3.0, 10.0),   # outside, its crown over the wall: cleared
             (16.5, 16.5, 1.0, 8.0),   # in the notch: inside the bounding box
             (25.0, 5.0, 3.0, 10.0),   # crown 2 m off the wall, beyond the 1 m margin: kept
             (30.0, 30.0, 3.0, 10.0)]  # far away
    assert _clear_of(trees, [l_shape]) == [trees[3], trees[4]]
    assert _clear_of(trees, []) == trees


def test_a_building_added_on_a_park_has_no_tree_through_its_roof(tmp_path):
    """Seed 3's added building goes up where T1 has a park: T1 keeps the trees, T2 has none
    inside the new building (before 2026-12-22 they stood on through its roof)."""
    from mission.world.synth import synth_bundle

    root = synth_bundle(tmp_path / "park", size=170.0, n_changes=5, seed=3, texture_px=128, quiet=True)
    b = load_bundle(root)
    m = yaml.safe_load((root / "scene.yaml").read_text())
    (ch,) = [c for e, c in zip(m["changes"], b.changes) if e["what"] == "added"]

    def trees_inside(mesh) -> int:
        veg = mesh.vertices[np.unique(mesh.faces[mesh.face_labels == LABEL_ID["vegetation"]])]
        return int((_inside(ch.vertices, veg) < 0).sum()) if len(veg) else 0

    assert trees_inside(b.t1) > 100
    assert trees_inside(b.t2) == 0


def test_t1_geometry_is_a_noisy_reconstruction(city):
    import open3d as o3d

    b = load_bundle(city)
    m = yaml.safe_load((city / "scene.yaml").read_text())
    changed = {c.get("object") for c in m["changes"]}
    scene = b.t2.raycasting_scene()
    names = [n for n in b.t1.object_names if n.startswith("building_") and n[:13] not in changed and n.endswith("_facade")]
    assert names
    pts = np.concatenate([_object_vertices(b.t1, n) for n in names])
    pts = pts[pts[:, 2] > 1.0]  # above ground
    d = scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    rms = float(np.sqrt((d ** 2).mean()))
    assert 0.15 < rms < 0.6, rms


def test_a_rebuilt_building_stands_on_a_shifted_footprint_and_its_hull_holds_both(tmp_path):
    """``kinds=('rebuilt',)``: the T2 building keeps its id, overlaps part of its old
    footprint and stands partly beside it, clear of every other building; the change is
    'modified' and its ground-truth hull holds both the old and the new volume."""
    import shapely.geometry as sg
    import trimesh
    import yaml

    from mission.world.synth import make_layout, plan_changes, synth_bundle
    from planning.scene import SceneError

    rng = np.random.default_rng(15)
    lay = make_layout(300.0, rng)
    t1 = {b.id: b.footprint.copy() for b in lay.buildings}
    t2, changes = plan_changes(lay, 3, rng, ("rebuilt",))
    assert [c.what for c in changes] == ["rebuilt"] * 3 and {c.kind for c in changes} == {"modified"}
    by2 = {b.id: b for b in t2}
    for c in changes:
        old, new = sg.Polygon(t1[c.building]), sg.Polygon(by2[c.building].footprint)
        assert 0.3 * new.area < old.intersection(new).area < new.area - 20.0  # overlaps, and stands partly beside
        assert all(not new.intersects(sg.Polygon(b.footprint)) for b in t2 if b.id != c.building)

    root = synth_bundle(tmp_path / "r", size=170.0, n_changes=2, seed=1, texture_px=64, quiet=True,
                        kinds=("rebuilt", "added"))
    entries = yaml.safe_load((root / "scene.yaml").read_text())["changes"]
    assert [e["what"] for e in entries] == ["rebuilt", "added"]
    hull = trimesh.load(root / entries[0]["hull"])
    assert hull.is_watertight and hull.volume > 300.0
    rng = np.random.default_rng(1)  # the same draws as synth_bundle's
    lay = make_layout(170.0, rng)
    old = {b.id: b.footprint.copy() for b in lay.buildings}
    t2, ch = plan_changes(lay, 2, rng, ("rebuilt", "added"))
    new = next(b.footprint for b in t2 if b.id == ch[0].building)
    for fp in (old[ch[0].building], new):  # every corner of both footprints, drawn 0.5 m in, 1.5 m up
        c = fp.mean(0)
        pts = fp + 0.5 * (c - fp) / np.linalg.norm(c - fp, axis=1, keepdims=True)
        z = np.full((len(pts), 1), hull.bounds[0, 2] + 1.5)
        p = np.hstack([pts, z])  # inside the convex hull: behind every face's plane
        n, v0 = hull.face_normals, hull.triangles[:, 0]
        assert (np.einsum("fk,pk->pf", n, p) - np.einsum("fk,fk->f", n, v0) <= 1e-6).all()
    with pytest.raises(SceneError, match="--kinds: unknown change kind.*rebuilt"):
        synth_bundle(tmp_path / "x", size=100.0, kinds=("razed",))
    from mission.world.synth import blocks_bundle

    with pytest.raises(SceneError, match="--kinds: unknown change kind"):
        blocks_bundle(tmp_path / "y", kinds=("added", "razed"))
