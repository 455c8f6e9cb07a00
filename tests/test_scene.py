import numpy as np
import pytest

from planning.config import LABEL_ID
from planning.scene import SceneError, load_bundle


def test_bundle_loads_labels_and_textures(box_bundle):
    b = load_bundle(box_bundle)
    m = b.t1
    assert m.n_faces == 12 * 3
    labels = m.face_labels
    assert (labels == LABEL_ID["building"]).sum() == 24
    assert (labels == LABEL_ID["terrain"]).sum() == 12
    tex = [mat for mat in m.materials if mat.texture is not None]
    assert tex and tex[0].texture.shape == (64, 64, 3)
    assert np.isfinite(m.uv[m.faces[labels == LABEL_ID["terrain"]]]).all()


def test_enu_geodetic_round_trip(box_bundle):
    b = load_bundle(box_bundle)
    rng = np.random.default_rng(0)
    enu = rng.uniform(-500, 500, (20, 3))
    back = b.geo.geodetic2enu(b.geo.enu2geodetic(enu))
    assert np.abs(back - enu).max() < 1e-6
    lla0 = b.geo.enu2geodetic(np.zeros((1, 3)))[0]
    assert abs(lla0[0] - 60.1699) < 1e-9 and abs(lla0[2] - 12.0) < 1e-6


def test_missing_and_corrupt_files(tmp_path, box_bundle):
    with pytest.raises(SceneError, match="manifest not found"):
        load_bundle(tmp_path)
    (box_bundle / "t1.glb").write_bytes(b"glTF garbage")
    with pytest.raises(SceneError, match="cannot be read"):
        load_bundle(box_bundle)
    with pytest.raises(SceneError, match="not found"):
        load_bundle(tmp_path / "nope")


def test_unknown_label_names_and_empty_scene(tmp_path, box_bundle):
    import trimesh
    import yaml

    man = yaml.safe_load((box_bundle / "scene.yaml").read_text())
    man["labels"] = {"from": "face_property", "ids": {0: "terrain", 1: "skyscraper"}}
    (box_bundle / "scene.yaml").write_text(yaml.safe_dump(man))
    with pytest.raises(SceneError, match="unknown label 'skyscraper'"):
        load_bundle(box_bundle)

    empty = tmp_path / "empty"
    empty.mkdir()
    trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=np.zeros((0, 3), int)).export(empty / "t1.ply")
    (empty / "scene.yaml").write_text(yaml.safe_dump({"name": "e", "origin": {"lat": 0, "lon": 0}, "t1": "t1.ply"}))
    with pytest.raises(SceneError, match="no faces"):
        load_bundle(empty)


def test_face_property_and_point_labels(tmp_path):
    import trimesh
    import yaml

    root = tmp_path / "ply"
    root.mkdir()
    box = trimesh.creation.box((10, 10, 10))
    labels = np.array([6] * 6 + [2] * 6)
    ply = trimesh.exchange.ply.export_ply(box, encoding="ascii")
    # append a per-face 'label' property to an ASCII PLY
    head, body = ply.decode().split("end_header\n")
    head = head.replace("property list uchar int vertex_indices", "property list uchar int vertex_indices\nproperty uchar label")
    lines = body.strip().split("\n")
    nv = len(box.vertices)
    faces = [f"{ln} {labels[i]}" for i, ln in enumerate(lines[nv:])]
    (root / "t1.ply").write_text(head + "end_header\n" + "\n".join(lines[:nv] + faces) + "\n")
    man = {"name": "p", "origin": {"lat": 1, "lon": 2}, "t1": "t1.ply",
           "labels": {"from": "face_property", "ids": {2: "water", 6: "building"}}}
    (root / "scene.yaml").write_text(yaml.safe_dump(man))
    m = load_bundle(root).t1
    assert (m.face_labels == LABEL_ID["building"]).sum() == 6 and (m.face_labels == LABEL_ID["water"]).sum() == 6

    # labelled points: every face takes the label of the points nearest to it
    pts = np.concatenate([box.triangles_center, np.full((12, 1), 0.0)], axis=1)
    pts[box.triangles_center[:, 2] > 4.9, 3] = 1  # top faces -> vegetation
    np.savetxt(root / "labels.txt", pts)
    man["labels"] = {"from": "points", "path": "labels.txt", "ids": {0: "terrain", 1: "vegetation"}}
    (root / "scene.yaml").write_text(yaml.safe_dump(man))
    m = load_bundle(root).t1
    top = m.triangles.mean(axis=1)[:, 2] > 4.9
    assert (m.face_labels[top] == LABEL_ID["vegetation"]).all() and (m.face_labels[~top] == LABEL_ID["terrain"]).all()
