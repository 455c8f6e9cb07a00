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


async def _first_frames(ground, req, timeout=10.0):
    """The first request right after start-up: the session is connected but the node's
    queryable may not have reached the requester yet (then no reply at all): ask again."""
    import asyncio

    for _ in range(5):
        frames = await ground.request_frames(req, timeout=timeout)
        if frames:
            return frames
        await asyncio.sleep(0.3)
    return []


async def test_sim_node_answers_every_view_of_a_stop_and_retries_a_dropped_one(buses, scene):
    node_bus, ground = buses
    cfg = _cfg()
    node = CameraNode(node_bus, SimBackend(scene, cfg), cfg.camera).start()
    assert await ground.wait_connected(5)
    rots = orientation_rotations(30.0)
    pos = (10.0, 5.0, 100.0)
    views = [RigView(view_id=20 + k, camera=str(k), pose_hint=_hint(pos, rots[k])) for k in range(5)]
    frames = await _first_frames(ground, CaptureRequest(view_id=20, seq=7, views=views))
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
    got = await _first_frames(ground, CaptureRequest(view_id=1, seq=1, pose_hint=_hint((48.0, 3.0, 100.0), rots[0])))
    f = got[0] if got else None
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


async def test_sim_node_renders_at_the_vehicle_pose_read_from_mavlink(buses, scene):
    """``revisit camera --mavlink``: sitl-lite streams its telemetry to a second port
    (``--extra-port``); the node renders T2 at the vehicle's pose from GLOBAL_POSITION_INT /
    ATTITUDE / the gimbal's attitude, not at the request's hint, says so in the frame, and
    falls back to the hint when the telemetry goes stale."""
    import asyncio
    import math

    from pymavlink.dialects.v20 import common as mav

    from mission.camera_node import MavlinkPose, camera_rotation
    from mission.sitl.emulator import sitl_from_config
    from test_sitl_protocol import RawGcs, free_udp_port

    node_bus, ground = buses
    cfg = _cfg()
    port, extra = free_udp_port(), free_udp_port()
    gcs = RawGcs(port)
    sim = sitl_from_config(cfg, scene=scene, port=port, speedup=25.0, extra_ports=[extra]).start()
    backend = SimBackend(scene, cfg)
    poses = MavlinkPose(f"udpin://127.0.0.1:{extra}", backend.geo, max_age_s=1.0).start()
    local = MavlinkPose(f"udpin://127.0.0.1:{extra}", backend.geo, prefer="local")  # not started: a second reader below
    node = CameraNode(node_bus, backend, cfg.camera, mavlink=poses, rig=cfg.rig).start()
    try:
        gcs.recv("HEARTBEAT")
        gcs.heartbeat()
        assert await asyncio.to_thread(poses.wait, 5.0)
        # fly to 30 m east, 40 m north of home, 80 m up, facing east
        lat0, lon0, alt0 = sim.home
        lat, lon = lat0 + 40.0 / 111_320.0, lon0 + 30.0 / (111_320.0 * math.cos(math.radians(lat0)))
        assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
        assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt0 + 20) == 0
        await asyncio.to_thread(sim.wait_until, lambda s: s.mode == "HOLD" and s.rel_alt_m > 19.5, 20)
        assert gcs.command(mav.MAV_CMD_DO_REPOSITION, -1, 1, 0, math.radians(90.0), lat, lon, alt0 + 80) == 0
        st = await asyncio.to_thread(sim.wait_until, lambda s: abs(s.rel_alt_m - 80) < 0.01 and abs(s.yaw_deg - 90) < 0.01
                                     and s.speed_m_s < 1e-6, 30)
        await asyncio.sleep(0.3)
        vp = poses.latest()
        truth = backend.geo.geodetic2enu(np.array([[st.lat_deg, st.lon_deg, st.abs_alt_m]]))[0]
        assert vp is not None and vp.position_from == "GLOBAL_POSITION_INT"
        assert np.linalg.norm(vp.position_enu - truth) < 0.02 and abs(vp.attitude_deg[2] - 90.0) < 0.01
        # the hint is deliberately elsewhere: 100 m away, looking north
        rots = orientation_rotations(30.0)
        hint_pos = (truth[0] - 60.0, truth[1] - 80.0, 100.0)
        views = [RigView(view_id=k, camera=name, pose_hint=_hint(hint_pos, rots[k]).model_copy(update={"orientation": name}))
                 for k, name in enumerate(["nadir", "+x", "-x", "+y", "-y"])]
        frames = {f.meta.view_id: f for f in await ground.request_frames(CaptureRequest(view_id=0, seq=1, views=views), timeout=10)}
        assert sorted(frames) == [0, 1, 2, 3, 4]
        for f in frames.values():
            assert f.meta.pose_source == "mavlink" and f.meta.pose_age_s < 1.0
            assert f.meta.pose.attitude_deg[2] == pytest.approx(90.0, abs=0.01)
            assert np.linalg.norm(f.meta.pose.position() - truth) < 6.0          # GNSS noise of the sim camera
            assert np.linalg.norm(f.meta.pose.position() - np.array(hint_pos)) > 80.0
        # the rig turned with the vehicle: "+x" (heading 90 at yaw 0) now looks south (180)
        assert abs(frames[1].meta.pose.heading_deg - 180.0) < 3.0 and abs(frames[3].meta.pose.heading_deg - 90.0) < 3.0
        # ... and the image is the T2 render at that pose (a fresh camera of the same seed)
        ref = SimBackend(scene, cfg).capture(vp.position_enu, camera_rotation(cfg.rig, "nadir", vp))
        assert ref.jpeg == frames[0].jpeg
        # the local frame (LOCAL_POSITION_NED from home) gives the same position
        poses.close()
        local.start()
        for _ in range(50):                                  # HOME_POSITION comes at 2 Hz
            lvp = local.latest()
            if lvp is not None and lvp.position_from == "LOCAL_POSITION_NED":
                break
            await asyncio.sleep(0.1)
        assert lvp.position_from == "LOCAL_POSITION_NED" and np.linalg.norm(lvp.position_enu - truth) < 0.3  # its flat-earth projection
        # a gimbal rig: the camera points where the gimbal reports (pitch -60 = tilt 30)
        node.mavlink, node.rig = local, cfg.rig.model_copy(update={"kind": "gimbal"})
        assert gcs.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -60, 0) == mav.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.5)
        g = await ground.request_frames(CaptureRequest(view_id=9, seq=2, pose_hint=_hint(hint_pos, rots[0])), timeout=10)
        assert g[0].meta.pose_source == "mavlink"
        assert abs(g[0].meta.pose.heading_deg - 90.0) < 3.0 and abs(g[0].meta.pose.tilt_deg - 30.0) < 3.0
        # telemetry silent for longer than max_age_s: the request's hint is the pose again
        sim.drop_link(3.0)
        await asyncio.sleep(1.5)
        f = (await ground.request_frames(CaptureRequest(view_id=10, seq=3, pose_hint=_hint(hint_pos, rots[0])), timeout=10))[0]
        assert f.meta.pose_source == "hint" and np.linalg.norm(f.meta.pose.position() - np.array(hint_pos)) < 6.0
        assert node.pose_sources == {"mavlink": 6, "hint": 1}
    finally:
        node.close()
        poses.close()
        local.close()
        sim.stop()
        gcs.close()


def test_mavlink_urls_are_checked():
    from mission.camera_node import MavlinkPose, parse_mavlink_url

    assert parse_mavlink_url("udpin://127.0.0.1:14601") == ("udpin", "127.0.0.1", 14601)
    assert parse_mavlink_url("udp://:14601") == ("udpin", "0.0.0.0", 14601)
    assert parse_mavlink_url("tcpout://10.0.0.2:5760") == ("tcpout", "10.0.0.2", 5760)
    with pytest.raises(RevisitError, match="mavlink-router"):
        parse_mavlink_url("serial:///dev/ttyUSB0:57600")
    with pytest.raises(RevisitError, match="expected udpin"):
        parse_mavlink_url("udpin://127.0.0.1")
    with pytest.raises(RevisitError, match="needs the scene bundle"):
        MavlinkPose("udpin://127.0.0.1:14601", None)


async def test_revisit_camera_with_mavlink_from_the_field_config(scene, tmp_path):
    """``run_camera`` (``revisit camera``) as the drone-side process: the field config's
    ``camera_node.mavlink`` names sitl-lite's second stream; the node joins the ground
    session and answers with frames posed from MAVLink."""
    import asyncio
    import threading

    import yaml

    from mission.camera_node import run_camera
    from mission.sitl.emulator import sitl_from_config
    from test_sitl_protocol import free_udp_port

    port, extra, bus_port = free_udp_port(), free_udp_port(), free_tcp_port()
    cfg = _cfg()
    cfg = cfg.model_copy(update={"bus": loopback_config(bus_port, listen=True, base=cfg.bus),
                                 "camera_node": cfg.camera_node.model_copy(update={"mavlink": f"udpin://127.0.0.1:{extra}"})})
    cfg_file = tmp_path / "node.yaml"
    cfg_file.write_text(yaml.safe_dump(cfg.model_dump(mode="json")))
    with sitl_from_config(cfg, scene=scene, port=port, speedup=10.0, extra_ports=[extra]), Bus(cfg.bus) as ground:
        t = threading.Thread(target=run_camera, args=(cfg_file, "sim", scene), kwargs={"duration_s": 6.0}, daemon=True)
        t.start()
        assert await ground.wait_connected(10)
        await asyncio.sleep(1.0)                                   # the node's MAVLink reader hears the vehicle
        hint = _hint((-40.0, -40.0, 90.0), orientation_rotations(30.0)[0]).model_copy(update={"orientation": "nadir"})
        frames = await _first_frames(ground, CaptureRequest(view_id=1, seq=1, pose_hint=hint))
        t.join(15)
    assert frames and frames[0].meta.pose_source == "mavlink"
    # on the ground at home (the scene centre), not at the hint
    assert np.linalg.norm(frames[0].meta.pose.position()[:2]) < 6.0
    with pytest.raises(RevisitError, match="mavlink-router"):
        run_camera(cfg_file, "sim", scene, mavlink="serial:///dev/ttyUSB0:57600", duration_s=0.1)
