"""Baselines: Region-Division grids and the full re-exploration coverage flight."""

from __future__ import annotations

import math

import numpy as np
import pytest

from planning.config import CameraConfig, RigConfig


def test_region_division_grid_counts_and_order():
    from planning.baselines import footprint_epsilon, region_division

    cam, rig = CameraConfig(), RigConfig()
    eps = footprint_epsilon(cam, 120.0)
    assert eps == pytest.approx(2 * 120 * math.tan(cam.vfov / 2))
    bounds = np.array([[-150.0, -150.0], [150.0, 150.0]])
    for k in (2, 3):
        plan = region_division(bounds, cam, rig, 120.0, 0.0, k)
        n = math.ceil(300.0 / (eps / k))
        assert plan.n_stops == n * n and plan.n_views == 4 * n * n
        assert plan.cell_m == pytest.approx(eps / k)
        legs = np.linalg.norm(np.diff(plan.positions, axis=0), axis=1)
        assert np.allclose(legs, eps / k)  # boustrophedon: every leg is one cell
        assert np.all(plan.positions[:, 2] == 120.0)
        # the four images of a cell are tilted obliques in four directions
        fwd = plan.rotations[0][:, :, 2]
        assert np.allclose(np.degrees(np.arccos(-fwd[:, 2])), rig.tilt_deg)
    rd2 = region_division(bounds, cam, rig, 120.0, 0.0, 2)
    rd3 = region_division(bounds, cam, rig, 120.0, 0.0, 3)
    assert rd3.n_views > rd2.n_views and rd3.length() > rd2.length()


def test_coverage_flight_sees_the_whole_region_and_hulls_are_cheaper():
    from planning.baselines import coverage_flight, reconstruction_lengths

    cam, rig = CameraConfig(), RigConfig()
    bounds = np.array([[-200.0, -200.0], [200.0, 200.0]])
    plan = coverage_flight(bounds, cam, rig, 120.0, 0.0)
    xy = plan.positions[:, :2]
    # every point of the region lies inside some nadir footprint
    w, h = 2 * 120 * math.tan(cam.hfov / 2), 2 * 120 * math.tan(cam.vfov / 2)
    g = np.stack(np.meshgrid(np.linspace(-200, 200, 21), np.linspace(-200, 200, 21)), -1).reshape(-1, 2)
    inside = (np.abs(g[:, None, 0] - xy[None, :, 0]) <= w / 2) & (np.abs(g[:, None, 1] - xy[None, :, 1]) <= h / 2)
    assert inside.any(axis=1).all()
    import trimesh

    hull = trimesh.creation.box((30, 30, 30)).vertices + [50, 50, 15]
    cmp_ = reconstruction_lengths([hull], bounds, cam, rig, 0.0, np.zeros(3), scene_top_z=40.0)
    assert cmp_.hulls_length_m < 0.5 * cmp_.scene_length_m
    assert cmp_.hulls_views < cmp_.scene_views


def test_bad_inputs():
    from planning.baselines import coverage_flight, region_division

    with pytest.raises(ValueError, match="k must be"):
        region_division(np.zeros((2, 2)), CameraConfig(), RigConfig(), 120.0, 0.0, 0)
    with pytest.raises(ValueError, match="overlaps"):
        coverage_flight(np.zeros((2, 2)), CameraConfig(), RigConfig(), 120.0, 0.0, front_overlap=1.2)
