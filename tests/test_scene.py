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
