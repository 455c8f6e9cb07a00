import numpy as np
import pytest

from planning.sample import LABEL_TARGET, Samples, convex_hull, sample_hull, sample_mesh, sample_triangles
from planning.scene import load_bundle


def test_area_uniform_density_on_triangles():
    tri = np.array([[[0, 0, 0], [100, 0, 0], [100, 100, 0]], [[0, 0, 0], [100, 100, 0], [0, 100, 0]]], float)
    pts, face = sample_triangles(tri, 2.0, seed=3)
    assert abs(len(pts) - 2500) < 5  # 10 000 m^2 / 4 m^2
    hist, _, _ = np.histogram2d(pts[:, 0], pts[:, 1], bins=4, range=[[0, 100], [0, 100]])
    assert hist.min() > 0.7 * hist.mean()  # no region starved
    assert np.all((pts[face == 0, 0] >= pts[face == 0, 1] - 1e-9))  # each point on its own triangle
    with pytest.raises(ValueError, match="spacing"):
        sample_triangles(tri, 0.0)


def test_sample_mesh_carries_label_prior_normal(box_bundle):
    m = load_bundle(box_bundle).t1
    prior = np.linspace(0, 1, m.n_faces)
    s = sample_mesh(m, prior, 3.0, seed=0)
    assert isinstance(s, Samples) and len(s) > 500
    assert np.allclose(s.prior, prior[s.face])
    assert np.array_equal(s.labels, m.face_labels[s.face])
    assert np.allclose(np.linalg.norm(s.normals, axis=1), 1.0)
    assert (s.normals[:, 2] >= -0.5).all()  # downward faces (ground underside, box bottoms) skipped
    expected = m.face_areas[m.face_normals[:, 2] >= -0.5].sum() / 9.0
    assert abs(len(s) - expected) < 0.05 * expected
    with pytest.raises(ValueError, match="one value per face"):
        sample_mesh(m, prior[:-1], 3.0)


def test_hull_samples_have_q_one():
    rng = np.random.default_rng(0)
    pts = rng.uniform([0, 0, 0], [20, 10, 15], (200, 3))
    s = sample_hull(pts, 1.0)
    assert len(s) > 100 and np.all(s.prior == 1.0) and np.all(s.labels == LABEL_TARGET)
    v, f = convex_hull(pts)
    c = v[np.unique(f)].mean(axis=0)
    assert np.all(np.einsum("ij,ij->i", s.normals, s.points - c) > 0)  # outward
    with pytest.raises(ValueError, match="coplanar"):
        sample_hull(np.c_[rng.random((10, 2)), np.zeros(10)], 1.0)
    with pytest.raises(ValueError, match="at least 4"):
        sample_hull(pts[:3], 1.0)
