"""The simulated camera: seeded, bounded degradations, reported pose errors of the
configured size, and a T2 capture that naive per-pixel differencing against the T1
render cannot use."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from mission.config import SimulationConfig
from mission.world.realism import Capture, SimulatedCamera, get_profile, move_vehicles
from planning.config import LABEL_ID, CameraConfig
from planning.scene import load_bundle
from planning.view import rotation_from_heading_tilt
from perception.render import Renderer, Sun

CAM = CameraConfig(width=320, height=240, hfov_deg=70.0)
NADIR = rotation_from_heading_tilt(0.0, 0.0)[0]


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    from mission.world.synth import synth_bundle

    root = synth_bundle(tmp_path_factory.mktemp("r") / "city", size=160.0, n_changes=3, seed=2, texture_px=256, quiet=True)
    return load_bundle(root)


def _angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    c = (np.trace(r_a.T @ r_b) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def test_profiles():
    for name in ("default", "none", "harsh"):
        assert get_profile(name).name == name
    assert get_profile("harsh").jpeg_quality < get_profile("default").jpeg_quality
    with pytest.raises(ValueError, match="unknown realism profile"):
        get_profile("sunny")


def test_capture_is_seeded(bundle):
    pos = np.array([0.0, 0.0, 120.0])
    sim = SimulationConfig(seed=7)
    a = SimulatedCamera(bundle.t2, CAM, get_profile("default"), sim).capture(pos, NADIR, 1.5)
    b = SimulatedCamera(bundle.t2, CAM, get_profile("default"), sim).capture(pos, NADIR, 1.5)
    assert isinstance(a, Capture) and a.index == 0 and a.timestamp == 1.5
    assert a.rgb.shape == (240, 320, 3) and a.rgb.dtype == np.uint8 and a.jpeg[:2] == b"\xff\xd8"
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.reported_position, b.reported_position)
    c = SimulatedCamera(bundle.t2, CAM, get_profile("default"), SimulationConfig(seed=8)).capture(pos, NADIR)
    assert np.abs(c.rgb.astype(int) - a.rgb.astype(int)).mean() > 1.0
    assert not np.allclose(c.reported_position, a.reported_position)
    np.testing.assert_array_equal(a.true_position, pos)


def test_ideal_profile_is_the_plain_render(bundle):
    pos = np.array([10.0, -5.0, 120.0])
    cap = SimulatedCamera(bundle.t2, CAM, get_profile("none"), SimulationConfig(gnss_sigma_m=0.0, attitude_sigma_deg=0.0)).capture(pos, NADIR)
    ref = Renderer(bundle.t2, lighting="none", sun=Sun()).render(CAM, pos, NADIR)
    assert np.abs(cap.rgb.astype(float) - ref.rgb).mean() < 3.0  # JPEG q95 only
    np.testing.assert_allclose(cap.reported_position, pos)
    np.testing.assert_allclose(cap.reported_rotation, NADIR, atol=1e-12)


def test_default_degradation_is_bounded(bundle):
    pos = np.array([0.0, 10.0, 120.0])
    sim = SimulationConfig(seed=3)
    ideal = SimulatedCamera(bundle.t2, CAM, get_profile("none"), sim).capture(pos, NADIR)
    for name, lo, hi in (("default", 6.0, 60.0), ("harsh", 10.0, 90.0)):
        cap = SimulatedCamera(bundle.t2, CAM, get_profile(name), sim).capture(pos, NADIR)
        d = np.abs(cap.rgb.astype(float) - ideal.rgb).mean()
        assert lo < d < hi, (name, d)
        clipped = ((cap.rgb == 0) | (cap.rgb == 255)).all(axis=2).mean()
        assert clipped < 0.05, (name, clipped)
        assert 40 < cap.rgb.mean() < 200
    # water changes every capture, the rest of the frame much less
    cam = SimulatedCamera(bundle.t2, CAM, get_profile("default"), sim)
    river = bundle.t2.vertices[np.unique(bundle.t2.faces[bundle.t2.face_labels == LABEL_ID["water"]])].mean(axis=0)
    p = np.array([river[0], river[1], 120.0])
    c1, c2 = cam.capture(p, NADIR), cam.capture(p, NADIR)
    wat = (c1.label == LABEL_ID["water"])
    assert wat.mean() > 0.1
    dw = np.abs(c1.rgb.astype(float) - c2.rgb)[wat].mean()
    assert dw > 5.0


def test_reported_pose_errors_match_the_configuration(bundle):
    cam = SimulatedCamera(bundle.t2, CameraConfig(width=32, height=24), get_profile("none"), SimulationConfig(seed=11))
    errs, angs = [], []
    for i in range(200):
        pos = np.array([i * 5.0 - 500.0, 0.0, 120.0])
        rot = rotation_from_heading_tilt(i * 7.0, 30.0)[0]
        rp, rr = cam.reported_pose(pos, rot, np.random.default_rng([11, i]))
        errs.append(rp - pos)
        angs.append(_angle_deg(rr, rot))
        assert np.allclose(rr.T @ rr, np.eye(3), atol=1e-9)
    errs = np.asarray(errs)
    rms = np.sqrt((errs ** 2).mean(axis=0))
    assert np.all((rms > 0.5) & (rms < 1.6)), rms
    # per-axis sigma 0.5 deg -> mean total angle ~ 0.8 deg
    assert 0.4 < np.mean(angs) < 1.3


def test_vehicles_are_moved(bundle):
    t2 = bundle.t2
    moved = move_vehicles(t2, np.random.default_rng(0), 20.0, 0.5)
    veh_v = np.unique(t2.faces[t2.face_labels == LABEL_ID["vehicle"]])
    other_v = np.setdiff1d(np.arange(len(t2.vertices)), veh_v)
    np.testing.assert_array_equal(moved.vertices[other_v], t2.vertices[other_v])
    shift = np.linalg.norm(moved.vertices[veh_v] - t2.vertices[veh_v], axis=1)
    assert (shift > 1.0).mean() > 0.5
    assert shift.max() <= 20.0 + 1e-9
    assert np.abs(moved.vertex_colors[veh_v] - t2.vertex_colors[veh_v]).max() > 0.05


def test_naive_per_pixel_difference_flags_unchanged_pixels(bundle):
    """Under the default profile a per-pixel difference between the T1 render and the T2
    capture flags a large share of UNCHANGED pixels: differencing cannot be the detector."""
    r1 = Renderer(bundle.t1, lighting="baked")
    cam = SimulatedCamera(bundle.t2, CAM, get_profile("default"), SimulationConfig(seed=0))
    shares = []
    for pos, rot in ((np.array([0.0, 0.0, 120.0]), NADIR),
                     (np.array([-20.0, -60.0, 120.0]), rotation_from_heading_tilt(0.0, 30.0)[0])):
        cap = cam.capture(pos, rot)
        t1 = r1.render(CAM, pos, rot)
        with np.errstate(invalid="ignore"):  # sky: inf - inf
            same_depth = np.abs(t1.depth - cap.depth) < 1.5
        unchanged = ((t1.label == cap.label) & same_depth
                     & ~np.isin(cap.label, [-1, LABEL_ID["water"], LABEL_ID["vehicle"]]))
        assert unchanged.mean() > 0.4
        g1 = t1.rgb.astype(float).mean(axis=2)
        g2 = cap.rgb.astype(float).mean(axis=2)
        flagged = np.abs(g1 - g2) > 20.0  # the naive detector: |grey difference| > 8 %
        shares.append(flagged[unchanged].mean())
    print("naive-difference share of unchanged pixels flagged:", [round(float(s), 3) for s in shares])
    assert min(shares) > 0.3, shares
