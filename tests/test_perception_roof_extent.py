"""A new roof's extent grown by the whole flight's votes (``perception.roof_extent``): a roof
whose footprint covers its western 60 % grows to its walls and no further, though the
captures from the east mask its east facade too; cells over a T1 roof of the same height
get no votes; a seed no capture judged gives no growth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from perception.confirm import FlightView
from perception.geometry import Pose, project_points
from perception.roof_extent import RoofGrowthParams, grow_roof, roof_votes
from planning.config import CameraConfig
from planning.view import intrinsics_matrix, rotation_from_heading_tilt

CAM = CameraConfig(width=320, height=240)
K = intrinsics_matrix(CAM)
H = 15.0  # the new roof's height; it spans x in [-10, 10], y in [-7, 7]
ROOF = np.array([[-10.0, -7.0, H], [10.0, -7.0, H], [10.0, 7.0, H], [-10.0, 7.0, H]])
EAST_FACADE = np.array([[10.0, -7.0, 0.0], [10.0, 7.0, 0.0], [10.0, 7.0, H], [10.0, -7.0, H]])


def _ground_scene(boxes=()):
    """An open3d ray-casting scene of T1: flat ground, and ``boxes`` (x0, y0, x1, y1, h)."""
    import open3d as o3d
    import trimesh

    parts = [trimesh.creation.box((400.0, 400.0, 1.0), trimesh.transformations.translation_matrix((0, 0, -0.5)))]
    for x0, y0, x1, y1, h in boxes:
        parts.append(trimesh.creation.box((x1 - x0, y1 - y0, h),
                                          trimesh.transformations.translation_matrix(((x0 + x1) / 2, (y0 + y1) / 2, h / 2))))
    m = trimesh.util.concatenate(parts)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(m.vertices, np.float32)), o3d.core.Tensor(np.asarray(m.faces, np.uint32)))
    return scene


def _fill(mask: np.ndarray, pose: Pose, quad: np.ndarray) -> None:
    u, v, _ = project_points(quad, K, pose)
    cv2.fillPoly(mask, [np.round(np.c_[u, v]).astype(np.int32)], 1)


def _views() -> list[FlightView]:
    """Nadir captures on a 3 x 3 grid 80 m up, each masking the roof; those east of the
    building also mask its east facade (its pixels land past the east wall on the roof's
    plane: the ghost the flight must not grow into)."""
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    out = []
    for i, (x, y) in enumerate([(x, y) for x in (-25.0, 0.0, 25.0) for y in (-25.0, 0.0, 25.0)]):
        pose = Pose(np.array([x, y, 80.0]), R)
        mask = np.zeros((CAM.height, CAM.width), np.uint8)
        _fill(mask, pose, ROOF)
        if x > 0:
            _fill(mask, pose, EAST_FACADE)
        out.append(FlightView.of(i, pose, mask.astype(bool), np.ones_like(mask, bool)))
    return out


def test_a_partly_seen_roof_grows_to_its_walls_and_not_into_its_facades_ghost():
    views, scene = _views(), _ground_scene()
    # the footprint so far: the western 60 % (growth reaches 10 m past it: to x = 12)
    seed = np.array([[-10.0, -7.0], [2.0, -7.0], [2.0, 7.0], [-10.0, 7.0]])
    g = grow_roof(seed, H, views, K, scene, params=RoofGrowthParams(min_votes=3))
    assert g is not None and g.seed_share > 0.9 and g.threshold == pytest.approx(0.7 * g.seed_share)
    xs, ys = g.cells[:, 0], g.cells[:, 1]
    # the roof's east half joined, to its wall (cells are 1 m; their centres 0.5 m in)
    assert xs.max() == pytest.approx(9.5, abs=1.01) and xs.min() == pytest.approx(-9.5, abs=1.01)
    assert abs(ys).max() <= 7.5 + 1.01
    assert g.added >= 0.9 * 8 * 14
    # the facade's ghost, masked by the three eastern captures only, stays out
    assert xs.max() < 11.0
    # a band east of the roof that every capture masks joins: the rule reads the votes
    band = np.array([[10.0, -7.0, H], [13.0, -7.0, H], [13.0, 7.0, H], [10.0, 7.0, H]])
    masked = []
    for fv in views:
        mask = fv.mask().astype(np.uint8)
        _fill(mask, fv.pose, band)
        masked.append(FlightView.of(fv.view_id, fv.pose, mask.astype(bool), np.ones_like(mask, bool)))
    g2 = grow_roof(seed, H, masked, K, scene, params=RoofGrowthParams(min_votes=3))
    assert g2.cells[:, 0].max() > 11.0


def test_cells_over_a_t1_roof_of_that_height_get_no_votes():
    views = _views()
    pts = np.array([[-5.0, 0.0, H - 0.3], [30.0, 0.0, H - 0.3]])
    open_votes, _ = roof_votes(pts, views, K, _ground_scene())
    assert open_votes[0] >= 3 and open_votes[1] >= 3
    # a T1 building 14 m tall under the second point: within the 2.5 m clearance
    votes, _ = roof_votes(pts, views, K, _ground_scene([(25.0, -5.0, 35.0, 5.0, 14.0)]))
    assert votes[0] == open_votes[0] and votes[1] == 0


def test_a_seed_no_capture_sees_gives_no_growth():
    views, scene = _views(), _ground_scene()
    far = np.array([[300.0, 300.0], [310.0, 300.0], [310.0, 310.0], [300.0, 310.0]])
    assert grow_roof(far, H, views, K, scene) is None


def test_the_report_says_how_much_a_roof_grew():
    from mission.report import change_checks

    line = change_checks({"kind": "added", "roof_growth": {"cells_added": 96, "area_added_m2": 96.0,
                                                            "threshold": 0.42, "seed_share": 0.6}})
    assert "roof grown by the flight: 96 m²" in line
