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
