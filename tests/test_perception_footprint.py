"""A new building's footprint as the rectangle in T1's street grid (perception.footprint)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest


def _blocks(angles_deg, spacing=40.0, size=(24.0, 16.0, 18.0)):
    """A T1 of boxes labelled building on a 3 x 3 grid (the centre left empty), box k turned
    by ``angles_deg[k % len]`` about its centre, as the arrays ``WallField.of`` reads."""
    import trimesh

    from planning.config import LABEL_ID

    V, F = [], []
    k = 0
    for i in (-1, 0, 1):
        for j in (-1, 0, 1):
            if i == 0 and j == 0:
                continue
            b = trimesh.creation.box(size)
            a = np.radians(angles_deg[k % len(angles_deg)])
            b.apply_transform(trimesh.transformations.rotation_matrix(a, [0, 0, 1]))
            b.apply_translation((i * spacing, j * spacing, size[2] / 2))
            F.append(b.faces + sum(len(v) for v in V))
            V.append(b.vertices)
            k += 1
    faces = np.concatenate(F)
    return SimpleNamespace(vertices=np.concatenate(V), faces=faces,
                           face_labels=np.full(len(faces), LABEL_ID["building"], np.int8))


def _box(center, size, theta):
    """``(8, 3)`` corners of a box of plan ``size (2,)`` turned by ``theta``, 0-20 m high."""
    c, s = np.cos(theta), np.sin(theta)
    uv = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(size) / 2
    xy = uv @ np.array([[c, s], [-s, c]]) + center
    return np.vstack([np.c_[xy, np.zeros(4)], np.c_[xy, np.full(4, 20.0)]])


def _volume_iou(a, b, n=70):
    from scipy.spatial import ConvexHull

    lo, hi = np.minimum(a.min(0), b.min(0)), np.maximum(a.max(0), b.max(0))
    g = np.stack(np.meshgrid(*[np.linspace(lo[i], hi[i], n) for i in range(3)], indexing="ij"), -1).reshape(-1, 3)

    def inside(p):
        eq = ConvexHull(p).equations
        return (g @ eq[:, :3].T + eq[:, 3] <= 1e-9).all(axis=1)

    ia, ib = inside(a), inside(b)
    return (ia & ib).sum() / (ia | ib).sum()


@pytest.mark.parametrize("grid_deg", [0.0, 30.0, -20.0])
def test_the_grid_is_read_from_the_walls_and_bounds_a_partial_roof(grid_deg):
    from perception.footprint import WallField, grid_orientation, rectangular_footprint

    walls = WallField.of(_blocks([grid_deg]))
    theta, strength = grid_orientation(walls, np.zeros(2))
    assert np.degrees(theta) == pytest.approx(grid_deg, abs=0.5) and strength > 0.99
    # the evidence of a new 30 x 20 m building in that grid: its roof masked along one
    # diagonal only (two corners cut), so its hull holds about two thirds of the building
    truth = _box(np.zeros(2), (30.0, 20.0), np.radians(grid_deg))
    c, s = np.cos(np.radians(grid_deg)), np.sin(np.radians(grid_deg))
    band = np.array([[-15, -10], [-5, -10], [15, 3], [15, 10], [5, 10], [-15, -3]]) @ np.array([[c, s], [-s, c]])
    evidence = np.vstack([np.c_[band, np.zeros(len(band))], np.c_[band, np.full(len(band), 20.0)]])
    hull_iou = _volume_iou(evidence, truth)
    rect_iou = _volume_iou(rectangular_footprint(evidence, theta), truth)
    assert hull_iou < 0.75 and rect_iou > 0.95


def test_no_clear_grid_keeps_the_hull():
    from perception.footprint import WallField, grid_orientation

    # half the blocks turned by 30 degrees: exp(4i*0) and exp(4i*30deg) average to 0.5
    theta, strength = grid_orientation(WallField.of(_blocks([0.0, 30.0])), np.zeros(2))
    assert strength < 0.6
    # no walls within reach
    assert grid_orientation(WallField.of(_blocks([0.0])), np.array([500.0, 0.0]), radius_m=80.0) == (0.0, 0.0)


def test_only_new_structure_clear_of_t1_buildings_gets_the_rectangle():
    from perception.footprint import applies

    clear, over = np.zeros(50, bool), np.zeros(50, bool)
    over[:20] = True  # 40 % of it stands over a T1 building
    assert applies("added", clear, clear)
    assert not applies("added", over, clear)  # a raised building: its evidence on the old roof
    assert not applies("added", clear, over)  # an extension: beside its building, completed with it
    assert not applies("removed", clear, clear) and not applies("mixed", clear, clear)


def test_the_building_plan_knows_where_t1_has_buildings():
    from perception.footprint import BuildingPlan

    plan = BuildingPlan(_blocks([0.0]))
    # the empty centre of the grid, a block's roof, and 1.5 m / 0.5 m beside its wall (12 m from its centre)
    pts = np.array([[0.0, 0.0, 5.0], [40.0, 0.0, 18.0], [53.5, 0.0, 1.0], [52.5, 0.0, 1.0]])
    assert plan.over(pts).tolist() == [False, True, False, True]



def test_the_octagon_keeps_an_l_shaped_buildings_cut_corner_the_rectangle_fills():
    """An L-shaped new building (30 x 30 m, its 12 x 12 m north-east quarter missing): its
    ground truth is the L's convex hull. The octagon (the grid rectangle cut by the 45-degree
    rectangle) is that hull; the rectangle fills the missing quarter's triangle too. With
    evidence along one diagonal only (two corners unmasked), the rectangle recovers the
    building and the octagon cuts the corners the evidence does not reach."""
    from perception.footprint import octagonal_footprint, rectangular_footprint

    L = np.array([[0, 0], [30, 0], [30, 18], [18, 18], [18, 30], [0, 30]], float)
    ell = np.vstack([np.c_[L, np.zeros(6)], np.c_[L, np.full(6, 20.0)]])
    assert _volume_iou(octagonal_footprint(ell, 0.0), ell) > 0.97
    assert _volume_iou(rectangular_footprint(ell, 0.0), ell) < 0.93
    band = np.array([[-15, -10], [-5, -10], [15, 3], [15, 10], [5, 10], [-15, -3]], float)
    evidence = np.vstack([np.c_[band, np.zeros(6)], np.c_[band, np.full(6, 20.0)]])
    truth = _box(np.zeros(2), (30.0, 20.0), 0.0)
    rect, octa = _volume_iou(rectangular_footprint(evidence, 0.0), truth), _volume_iou(octagonal_footprint(evidence, 0.0), truth)
    assert rect > 0.95 and 0.65 < octa < 0.8


def test_stray_roof_points_past_a_wall_do_not_carry_the_octagons_side():
    """A 30 x 20 m roof's points (a 1 m grid, filled to the ground) and five stray roof points
    8 m past its east wall: the octagon's grid rectangle bounds the points' 1st-99th
    percentiles, so its east side stays at the wall; bounding the hull it goes to the strays."""
    from perception.footprint import octagonal_footprint

    xs, ys = np.meshgrid(np.arange(-15.0, 15.01), np.arange(-10.0, 10.01))
    roof = np.concatenate([np.c_[xs.ravel(), ys.ravel(), np.full(xs.size, z)] for z in (0.0, 10.0, 20.0)])
    strays = np.c_[np.full(5, 23.0), np.linspace(-3, 3, 5), np.full(5, 20.0)]
    pts = np.vstack([roof, strays])
    hull = np.vstack([box_corners_of(roof), strays])  # the evidence hull's vertices
    robust = octagonal_footprint(hull, 0.0, points=pts)
    plain = octagonal_footprint(hull, 0.0)
    assert robust[:, 0].max() < 15.01 and plain[:, 0].max() == pytest.approx(23.0)
    truth = _box(np.zeros(2), (30.0, 20.0), 0.0)
    assert _volume_iou(robust, truth) > 0.9 > _volume_iou(plain, truth)


def box_corners_of(p):
    lo, hi = p.min(0), p.max(0)
    return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
