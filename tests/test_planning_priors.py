import numpy as np
import pytest

from planning.config import LABEL_ID, LABELS, PriorsConfig
from planning.priors import building_heights, face_priors, label_priors
from planning.scene import load_bundle
from tests.conftest import write_box_bundle


def test_priors_per_label_and_building_height(tmp_path):
    # a 30 m (low) and a 50 m (high) building on a ground whose top is z = 0
    b = load_bundle(write_box_bundle(tmp_path / "s", [(0, 0, 20, 20, 30.0), (35, 30, 10, 10, 50.0)]))
    m = b.t1
    cfg = PriorsConfig()
    h = building_heights(m)
    names = np.array(m.object_names)[m.face_object]
    assert np.allclose(h[names == "building_00"], 30.0)
    assert np.allclose(h[names == "building_01"], 50.0)
    assert np.all(h[m.face_labels == LABEL_ID["terrain"]] == 0)
    p = face_priors(m, cfg)
    assert np.allclose(p[names == "building_00"], cfg.building_low)
    assert np.allclose(p[names == "building_01"], cfg.building_high)
    assert np.allclose(p[m.face_labels == LABEL_ID["terrain"]], cfg.terrain)


def test_label_table_and_overrides():
    cfg = PriorsConfig(water=0.5, building_split_m=10.0)
    labels = np.array([LABEL_ID[n] for n in LABELS])
    heights = np.full(len(labels), 20.0)
    p = label_priors(labels, heights, cfg)
    assert p[LABEL_ID["water"]] == 0.5
    assert p[LABEL_ID["vegetation"]] == pytest.approx(0.041211502)
    assert p[LABEL_ID["bridge"]] == pytest.approx(0.059790134)
    assert p[LABEL_ID["boat"]] == pytest.approx(0.002392529)
    assert p[LABEL_ID["building"]] == pytest.approx(cfg.building_high)  # 20 m > split 10 m
    assert label_priors(labels, None, cfg)[LABEL_ID["building"]] == pytest.approx(cfg.building_low)


def test_bad_labels_are_clear_errors():
    with pytest.raises(ValueError, match="label ids"):
        label_priors(np.array([0, 9]), None, PriorsConfig())
    with pytest.raises(ValueError, match="must match"):
        label_priors(np.array([0, 6]), np.zeros(3), PriorsConfig())


def test_building_groups_join_split_vertices_and_keep_objects_apart():
    """A building is a connected group of building faces of one object, vertices merged by
    position: a wall and a roof exported with their own (coincident) vertices are one
    building; a second box of the same object standing apart is another; a third object
    touching the first box stays apart; terrain faces belong to none."""
    import trimesh

    from planning.priors import building_groups
    from planning.scene import Mesh

    def box(c, e):
        b = trimesh.creation.box(e)
        b.apply_translation(c)
        return b

    walls = box((0, 0, 10), (10, 10, 20))
    roof = box((0, 0, 21), (10, 10, 2))  # touches the walls' top at z = 20 (own vertices)
    apart = box((40, 0, 5), (6, 6, 10))
    other = box((10, 0, 5), (10, 10, 10))  # shares the x = 5 face plane with the walls
    ground = box((0, 0, -0.5), (100, 100, 1))
    parts = [(walls, 0, "building"), (roof, 0, "building"), (apart, 0, "building"),
             (other, 1, "building"), (ground, 2, "terrain")]
    verts, faces, labels, objs, off = [], [], [], [], 0
    for g, obj, lab in parts:
        verts.append(g.vertices)
        faces.append(g.faces + off)
        off += len(g.vertices)
        labels.append(np.full(len(g.faces), LABEL_ID[lab], np.int8))
        objs.append(np.full(len(g.faces), obj, np.int32))
    V, F = np.concatenate(verts), np.concatenate(faces).astype(np.int32)
    m = Mesh(V, F, np.concatenate(labels), np.zeros(len(F), np.int32), np.full((len(V), 2), np.nan, np.float32),
             np.ones((len(V), 4), np.float32), [], np.concatenate(objs), ["a", "b", "ground"])
    g = building_groups(m)
    n = [len(p[0].faces) for p in parts]
    sl = np.split(g, np.cumsum(n)[:-1])
    assert all(len(np.unique(s)) == 1 for s in sl)
    w, r, a, o, t = (int(s[0]) for s in sl)
    assert w == r == 0  # the first face's building is numbered 0
    assert len({w, a, o}) == 3 and t == -1
    assert g.max() == 2
