"""Renderer against geometry: depth and label of a box at known pixels, texture REPEAT
wrap and bilinear lookup, sun shading, scale, radial distortion."""

from __future__ import annotations

import numpy as np
import pytest

from planning.config import LABEL_ID, CameraConfig
from planning.scene import Material, Mesh, load_bundle
from planning.view import project, rotation_from_heading_tilt
from perception.render import Renderer, Sun, scaled_camera

NADIR = rotation_from_heading_tilt(0.0, 0.0)[0]
CAM = CameraConfig(width=320, height=240, hfov_deg=70.0)


def _quad_mesh(size: float, uv_per_m: float, texture: np.ndarray, base=(1.0, 1.0, 1.0, 1.0), vcol=None) -> Mesh:
    v = np.array([[0, 0, 0], [size, 0, 0], [size, size, 0], [0, size, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]], np.int32)
    uv = (v[:, :2] * uv_per_m).astype(np.float32)
    col = np.ones((4, 4), np.float32) if vcol is None else np.asarray(vcol, np.float32)
    return Mesh(v, f, np.zeros(2, np.int8), np.zeros(2, np.int32), uv, col,
                [Material("terrain", np.asarray(base, np.float32), texture)], np.zeros(2, np.int32), ["terrain"])


def test_box_depth_and_label_at_known_pixels(box_bundle):
    b = load_bundle(box_bundle)
    r = Renderer(b.t1, lighting="none")
    pos = np.array([0.0, 0.0, 100.0])
    res = r.render(CAM, pos, NADIR)
    assert res.rgb.shape == (240, 320, 3) and res.rgb.dtype == np.uint8
    assert res.depth.dtype == np.float32 and res.label.dtype == np.int8 and res.face.dtype == np.int32
    cx, cy = CAM.principal
    c = (int(round(cy)), int(round(cx)))
    # the 30 m box under the camera: its roof is 70 m away, labelled building, normal up
    assert res.depth[c] == pytest.approx(70.0, abs=1e-3)
    assert res.label[c] == LABEL_ID["building"]
    np.testing.assert_allclose(res.normal[c], [0, 0, 1], atol=1e-5)
    # a ground point beside the box: z-depth 100 m (top of the 1 m ground slab at z = 0)
    ((u, v),), _ = project(np.array([[-25.0, 15.0, 0.0]]), pos, NADIR, CAM)
    px = (int(round(v)), int(round(u)))
    assert res.depth[px] == pytest.approx(100.0, abs=1e-3)
    assert res.label[px] == LABEL_ID["terrain"]
    # the second box (50 m tall at (30, 25)) is at 50 m depth where it projects
    ((u, v),), _ = project(np.array([[30.0, 25.0, 50.0]]), pos, NADIR, CAM)
    assert res.depth[int(round(v)), int(round(u))] == pytest.approx(50.0, abs=1e-3)
    # z-depth, not range: off-axis ground pixels also read 100
    ground = (res.label == LABEL_ID["terrain"]) & np.isfinite(res.depth)
    assert np.allclose(res.depth[ground], 100.0, atol=1e-2)
    # looking at the sky: nothing hit
    up = rotation_from_heading_tilt(0.0, 180.0)[0]
    sky = r.render(CAM, np.array([0.0, 0.0, 200.0]), up, scale=0.25)
    assert (sky.label == -1).all() and np.isinf(sky.depth).all() and (sky.face == -1).all()


def test_texture_repeat_wrap_and_bilinear():
    tex = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)  # 2 x 2 texels
    mesh = _quad_mesh(30.0, 0.1, tex)  # uv 0..3: the texture repeats 3 x 3 times
    r = Renderer(mesh, lighting="baked")
    pos = np.array([15.0, 15.0, 40.0])
    res = r.render(CAM, pos, NADIR)
    # texel (row 0, col 0) centre at u = 0.25, v = 0.75 -> x = 2.5 + 10 k, y = 7.5 + 10 k
    for k in range(3):
        for (dx, dy), want in (((2.5, 7.5), (255, 0, 0)), ((7.5, 7.5), (0, 255, 0)),
                               ((2.5, 2.5), (0, 0, 255)), ((7.5, 2.5), (255, 255, 255))):
            ((u, v),), _ = project(np.array([[dx + 10 * k, dy + 10 * (2 - k), 0.0]]), pos, NADIR, CAM)
            got = res.rgb[int(round(v)), int(round(u))].astype(int)
            assert np.abs(got - want).max() <= 12, (k, dx, dy, got, want)
    # halfway between the red and green texel centres: their bilinear mean
    ((u, v),), _ = project(np.array([[15.0, 17.5, 0.0]]), pos, NADIR, CAM)
    got = res.rgb[int(round(v)), int(round(u))].astype(int)
    assert np.abs(got - [128, 128, 0]).max() <= 20, got
    # negative uvs wrap the same way (uv offset by -7 periods)
    mesh2 = _quad_mesh(30.0, 0.1, tex)
    mesh2.uv = mesh2.uv - 7.0
    res2 = Renderer(mesh2, lighting="baked").render(CAM, pos, NADIR)
    assert np.abs(res2.rgb.astype(int) - res.rgb.astype(int)).max() <= 2


def test_colour_model_and_sun_shading():
    tex = np.full((4, 4, 3), 200, np.uint8)
    vcol = np.tile([0.5, 1.0, 1.0, 1.0], (4, 1))
    mesh = _quad_mesh(30.0, 0.1, tex, base=(1.0, 0.5, 1.0, 1.0), vcol=vcol)
    pos = np.array([15.0, 15.0, 40.0])
    c = (120, 160)
    baked = Renderer(mesh, lighting="baked").render(CAM, pos, NADIR)
    # glTF: base factor x texture x COLOR_0
    np.testing.assert_allclose(baked.rgb[c], [100, 100, 200], atol=1)
    sun = Sun(azimuth_deg=90.0, elevation_deg=30.0, ambient=0.2, intensity=0.6)
    lit = Renderer(mesh, lighting="none", sun=sun).render(CAM, pos, NADIR)
    shade = 0.2 + 0.6 * np.sin(np.radians(30.0))
    np.testing.assert_allclose(lit.rgb[c], np.array([100, 100, 200]) * shade, atol=1.5)


def test_shadow_ray_darkens_the_ground_behind_a_box(box_bundle):
    b = load_bundle(box_bundle)
    sun = Sun(azimuth_deg=90.0, elevation_deg=45.0, shadows=True)  # sun in the east
    r = Renderer(b.t1, lighting="none", sun=sun)
    pos = np.array([0.0, 0.0, 120.0])
    res = r.render(CAM, pos, NADIR)
    (pw, ph), _ = project(np.array([[-15.0, 0.0, 0.0], [15.0, 0.0, 0.0]]), pos, NADIR, CAM)
    west = res.rgb[int(round(pw[1])), int(round(pw[0]))].astype(float).mean()  # in the box's shadow
    east = res.rgb[int(round(ph[1])), int(round(ph[0]))].astype(float).mean()
    assert west < 0.6 * east


def test_scale_keeps_the_field_of_view(box_bundle):
    b = load_bundle(box_bundle)
    r = Renderer(b.t1)
    pos = np.array([0.0, 0.0, 100.0])
    full = r.render(CAM, pos, NADIR)
    half = r.render(CAM, pos, NADIR, scale=0.5)
    assert half.depth.shape == (120, 160)
    cam2 = scaled_camera(CAM, 0.5)
    assert cam2.hfov == pytest.approx(CAM.hfov, rel=1e-9)
    ((u, v),), _ = project(np.array([[30.0, 25.0, 50.0]]), pos, NADIR, cam2)
    assert half.depth[int(round(v)), int(round(u))] == pytest.approx(50.0, abs=1e-3)
    frac_full = (full.label == LABEL_ID["building"]).mean()
    frac_half = (half.label == LABEL_ID["building"]).mean()
    assert frac_half == pytest.approx(frac_full, abs=0.01)


def test_radial_distortion_bends_rays_as_opencv_projects(box_bundle):
    import cv2

    b = load_bundle(box_bundle)
    cam = CAM.model_copy(update={"k1": -0.25, "k2": 0.05})
    r = Renderer(b.t1)
    pos = np.array([50.0, 5.0, 100.0])
    res = r.render(cam, pos, NADIR)
    k = np.array([[cam.focal_x, 0, cam.principal[0]], [0, cam.focal_y, cam.principal[1]], [0, 0, 1]])
    rvec, _ = cv2.Rodrigues(NADIR.T)
    tvec = -NADIR.T @ pos
    # points just inside and just outside the 50 m box's east roof edge (x = 37.5)
    inside = np.array([[36.8, 28.0, 50.0]])
    outside = np.array([[38.6, 28.0, 0.0]])
    for p, want in ((inside, 50.0), (outside, 100.0)):
        uv, _ = cv2.projectPoints(p, rvec, tvec, k, np.array([cam.k1, cam.k2, 0, 0]))
        u, v = uv.reshape(2)
        assert res.depth[int(round(v)), int(round(u))] == pytest.approx(want, abs=1e-2)
    # without distortion handling the same pixel would see the other surface
    ((u0, v0),), _ = project(inside, pos, NADIR, cam)
    uv, _ = cv2.projectPoints(inside, rvec, tvec, k, np.array([cam.k1, cam.k2, 0, 0]))
    assert np.hypot(*(uv.reshape(2) - [u0, v0])) > 5.0
