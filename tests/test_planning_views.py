import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from planning.candidate_views import candidate_positions, candidate_views, padding_margin, poisson_disk
from planning.view import ORIENTATIONS, SOURCE_REALTIME


def test_poisson_radius_respected_and_maximal():
    pts = poisson_disk(np.array([0.0, 0.0]), np.array([300.0, 200.0]), 15.0, seed=1)
    tree = cKDTree(pts)
    d, _ = tree.query(pts, k=2)
    assert d[:, 1].min() >= 15.0
    # maximal: no interior location is farther than the radius from every point
    gx, gy = np.meshgrid(np.linspace(5, 295, 120), np.linspace(5, 195, 80))
    dq, _ = tree.query(np.c_[gx.ravel(), gy.ravel()])
    assert dq.max() < 15.0 * 1.05
    assert np.array_equal(pts, poisson_disk(np.array([0.0, 0.0]), np.array([300.0, 200.0]), 15.0, seed=1))
    assert not np.array_equal(pts, poisson_disk(np.array([0.0, 0.0]), np.array([300.0, 200.0]), 15.0, seed=2))
    with pytest.raises(ValueError, match="radius"):
        poisson_disk(np.zeros(2), np.ones(2), -1.0)


def test_five_orientations_per_position():
    target = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0], [100, 100, 20.0]])
    v = candidate_views(target, safe_height=120.0, radius=15.0, tilt_deg=30.0, seed=0)
    n = len(v) // 5
    assert len(v) == 5 * n and n > 20
    assert np.allclose(v.positions[:, 2], 120.0)
    heading, tilt = v.heading_tilt()
    for k, name in enumerate(ORIENTATIONS):
        sel = v.orientation == k
        assert sel.sum() == n
        assert np.allclose(tilt[sel], 0.0 if name == "nadir" else 30.0, atol=1e-6)
    fwd = v.forward
    expect = {1: [1, 0], 2: [-1, 0], 3: [0, 1], 4: [0, -1]}
    for k, xy in expect.items():
        f = fwd[v.orientation == k][0]
        assert np.allclose(f[:2] / np.linalg.norm(f[:2]), xy, atol=1e-9) and f[2] < 0
    assert np.array_equal(np.bincount(v.station), np.full(n, 5))


def test_padding_margin_and_region():
    assert padding_margin(120.0, 30.0, 15.0) == pytest.approx(120 * math.tan(math.radians(30)) + 15)
    pts = np.array([[0, 0, 0], [50, 0, 0], [0, 50, 0], [50, 50, 0.0]])
    pos, pad = candidate_positions(pts, 120.0, 15.0, 30.0)
    assert pad == pytest.approx(padding_margin(120.0, 30.0, 15.0))
    assert pos[:, 0].min() < -0.8 * pad and pos[:, 0].max() > 50 + 0.8 * pad
    assert pos[:, 0].min() >= -pad - 1e-6 and pos[:, 1].max() <= 50 + pad + 1e-6
    pos2, pad2 = candidate_positions(pts, 120.0, 15.0, 30.0, pad_limit=20.0)
    assert pad2 == 20.0 and pos2[:, 0].min() >= -20.0 - 1e-6
    with pytest.raises(ValueError, match="above the target"):
        padding_margin(-5.0, 30.0, 15.0)


def test_realtime_views_over_a_small_hull():
    rng = np.random.default_rng(0)
    hull = rng.uniform([10, 10, 0], [25, 20, 18], (30, 3))
    v = candidate_views(hull, 120.0, 5.0, 30.0, seed=4, station_offset=1000, source=SOURCE_REALTIME)
    assert len(v) % 5 == 0 and len(v) > 5 * 50
    assert v.station.min() >= 1000 and np.all(v.source == SOURCE_REALTIME)
    d, _ = cKDTree(v.positions[::5, :2]).query(v.positions[::5, :2], k=2)
    assert d[:, 1].min() >= 5.0
