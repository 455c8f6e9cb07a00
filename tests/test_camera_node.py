"""The camera node (mission.camera_node) over a loopback Zenoh bus: the sim back end renders
T2 at the pose of the request, replay serves the nearest geotagged image, opencv reads a
video stream, and a dropped request is answered on the retry."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mission.bus import Bus, CaptureRequest, PoseHint, RigView, free_tcp_port, loopback_config
from mission.camera_node import CameraNode, OpenCVBackend, ReplayBackend, SimBackend, make_backend
from mission.config import load_config
from mission.errors import RevisitError
from planning.view import heading_tilt_of, orientation_rotations


@pytest.fixture
def buses():
    port = free_tcp_port()
    node_bus = Bus(loopback_config(port, listen=True))
    ground = Bus(loopback_config(port, listen=False))
    yield node_bus, ground
    ground.close()
    node_bus.close()


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from rehearsal_scenes import write_textured_bundle

    return write_textured_bundle(tmp_path_factory.mktemp("cam") / "s", [(0, 0, 20, 20, 30)],
                                 [(0, 0, 20, 20, 30), (30, 20, 16, 12, 25)], size=120.0)


def _cfg(width=160):
    cfg = load_config(None)
    return cfg.model_copy(update={"camera": cfg.camera.model_copy(update={"width": width, "height": width * 3 // 4})})


def _hint(pos, rot):
    h, t = heading_tilt_of(rot)
    return PoseHint(position_enu=tuple(pos), heading_deg=float(h[0]), tilt_deg=float(t[0]), rotation_cam2world=rot.tolist())


async def test_sim_node_answers_every_view_of_a_stop_and_retries_a_dropped_one(buses, scene):
    node_bus, ground = buses
    cfg = _cfg()
    node = CameraNode(node_bus, SimBackend(scene, cfg), cfg.camera).start()
    assert await ground.wait_connected(5)
    rots = orientation_rotations(30.0)
    pos = (10.0, 5.0, 100.0)
    views = [RigView(view_id=20 + k, camera=str(k), pose_hint=_hint(pos, rots[k])) for k in range(5)]
    frames = await ground.request_frames(CaptureRequest(view_id=20, seq=7, views=views), timeout=5)
    assert sorted(f.meta.view_id for f in frames) == [20, 21, 22, 23, 24]
    f0 = next(f for f in frames if f.meta.view_id == 20)
    assert f0.meta.seq == 7 and f0.meta.source == "sim" and f0.image().shape == (120, 160, 3)
    assert f0.meta.intrinsics.width == 160
    # the reported pose is the true one plus GNSS / attitude noise (~1 m, ~0.5 deg)
    assert np.linalg.norm(f0.meta.pose.position() - np.array(pos)) < 5.0
    assert np.degrees(np.arccos(np.clip((np.trace(f0.meta.pose.rotation().T @ rots[0]) - 1) / 2, -1, 1))) < 3.0
    assert f0.meta.pose.lla is not None and abs(f0.meta.pose.lla[0] - 60.1699) < 0.01
    # a nadir and an oblique view see different images
    f1 = next(f for f in frames if f.meta.view_id == 21)
    assert np.abs(f0.image().astype(int) - f1.image().astype(int)).mean() > 5
    node.drop_next(1)
    req = CaptureRequest(view_id=30, seq=8, pose_hint=_hint(pos, rots[0]))
    assert await ground.request_frames(req, timeout=2) == []
    got = await ground.request_capture(req, timeout=3, retries=1)
    assert got is not None and got.meta.view_id == 30 and node.dropped == 1
    node.close()


async def test_replay_node_serves_the_nearest_geotagged_image(buses, tmp_path):
    import cv2

    node_bus, ground = buses
    rots = orientation_rotations(30.0)
    for k, (x, y) in enumerate([(0, 0), (50, 0), (0, 50)]):
        img = np.full((60, 80, 3), 40 * (k + 1), np.uint8)
        cv2.imwrite(str(tmp_path / f"img{k}.jpg"), img)
        (tmp_path / f"img{k}.json").write_text(json.dumps({"position_enu": [x, y, 100.0], "rotation_cam2world": rots[0].tolist()}))
    (tmp_path / "stray.jpg").write_bytes((tmp_path / "img0.jpg").read_bytes())   # no sidecar: ignored
    cfg = _cfg(80)
    node = CameraNode(node_bus, ReplayBackend(tmp_path), cfg.camera).start()
    assert await ground.wait_connected(5)
    f = await ground.request_capture(CaptureRequest(view_id=1, seq=1, pose_hint=_hint((48.0, 3.0, 100.0), rots[0])), timeout=5)
    assert f is not None and f.meta.source == "replay"
    assert f.meta.pose.position_enu == pytest.approx((50.0, 0.0, 100.0))
    assert abs(float(f.image().mean()) - 80) < 6
    node.close()
    (tmp_path / "empty").mkdir()
    with pytest.raises(RevisitError, match="no JPEG with a JSON sidecar"):
        ReplayBackend(tmp_path / "empty")


def test_opencv_backend_reads_a_stream_and_bad_sources_are_clear(tmp_path):
    import cv2

    path = str(tmp_path / "clip.avi")
    w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 48))
    for k in range(12):
        w.write(np.full((48, 64, 3), 10 * k, np.uint8))
    w.release()
    cfg = _cfg(64)
    be = OpenCVBackend(path, cfg)
    shot = be.capture(np.array([1.0, 2.0, 3.0]), np.eye(3))
    img = cv2.imdecode(np.frombuffer(shot.jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (48, 64, 3) and shot.position.tolist() == [1.0, 2.0, 3.0]
    be.close()
    with pytest.raises(RevisitError, match="cannot open"):
        OpenCVBackend(str(tmp_path / "missing.avi"), cfg)
    with pytest.raises(RevisitError, match="--backend must be one of"):
        make_backend("thermal", cfg, None, None)
    with pytest.raises(RevisitError, match="needs --source"):
        make_backend("opencv", cfg, None, None)
