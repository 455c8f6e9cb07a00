"""mission.bus on a loopback zenoh bus (peer mode, tcp/127.0.0.1, scouting off)."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from mission.bus import (Bus, BusError, CaptureRequest, Command, CommandAck, Event, Frame, FrameMeta,
                         Intrinsics, Keys, MessageError, PlannerState, PoseAtExposure, PoseHint, RigView,
                         SiteInfo, Telemetry, free_tcp_port, loopback_config)
from mission.config import BusConfig
from planning.config import CameraConfig
from planning.view import rotation_from_heading_tilt


@pytest.fixture
def buses():
    port = free_tcp_port()
    a = Bus(loopback_config(port, listen=True))
    b = Bus(loopback_config(port, listen=False))
    deadline = time.time() + 5
    while not b.session.info.peers_zid() and time.time() < deadline:
        time.sleep(0.02)
    assert b.session.info.peers_zid(), "loopback peers did not connect"
    yield a, b
    b.close()
    a.close()


def _image(seed: int = 0, h: int = 48, w: int = 64) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (200, 30, 30)
    img[:, w // 2:] = (20, 40, 220)
    return np.clip(img.astype(int) + rng.integers(0, 5, img.shape), 0, 255).astype(np.uint8)


def _meta(req: CaptureRequest, view_id: int | None = None, camera=None) -> FrameMeta:
    hint = req.pose_hint
    r = rotation_from_heading_tilt(hint.heading_deg, hint.tilt_deg)[0]
    pose = PoseAtExposure.from_arrays(np.array(hint.position_enu) + 0.3, r, lla=np.array([60.17, 24.94, 132.0]))
    return FrameMeta(view_id=req.view_id if view_id is None else view_id, seq=req.seq, timestamp=time.time(),
                     pose=pose, intrinsics=Intrinsics.from_camera(CameraConfig(width=64, height=48)),
                     camera=camera, source="test")


def test_schemas_round_trip_and_reject_garbage():
    req = CaptureRequest(view_id=3, seq=7, pose_hint=PoseHint(position_enu=(1, 2, 120), heading_deg=90, tilt_deg=30))
    back = CaptureRequest.from_bytes(req.to_bytes())
    assert back == req
    r = rotation_from_heading_tilt(90.0, 30.0)[0]
    pose = PoseAtExposure.from_arrays(np.array([1.0, 2.0, 3.0]), r)
    assert pose.heading_deg == pytest.approx(90.0) and pose.tilt_deg == pytest.approx(30.0)
    np.testing.assert_allclose(pose.rotation(), r)
    k = Intrinsics.from_camera(CameraConfig())
    assert k.matrix()[0, 0] == pytest.approx(CameraConfig().focal_x)
    with pytest.raises(MessageError):
        Telemetry.from_bytes(b"{not json")
    with pytest.raises(MessageError):
        Command.from_bytes(b'{"command": "selfdestruct"}')
    # unknown keys survive (add keys, never rename)
    t = Telemetry.from_bytes(b'{"state": "flying", "wind_m_s": 4.5}')
    assert t.state == "flying" and t.model_extra["wind_m_s"] == 4.5


def test_keys_and_bad_config():
    k = Keys("revisit", "uav7")
    assert k.capture == "revisit/uav7/camera/capture" and k.command_ack == "revisit/uav7/command/ack"
    with pytest.raises(BusError, match="vehicle_name"):
        Keys("revisit", "uav*")
    with pytest.raises(BusError, match="client"):
        Bus(BusConfig(mode="client"))
    with pytest.raises(BusError, match="locator"):
        Bus(BusConfig(listen=["127.0.0.1:7447"]))


async def test_capture_query_reply_with_retry_and_republish(buses):
    cam, ground = buses
    calls: list[CaptureRequest] = []

    def handler(req: CaptureRequest):
        calls.append(req)
        if req.attempt == 0:  # the first try is lost: the controller must retry
            return None
        return Frame.from_image(_image(req.seq), _meta(req))

    cam.serve_captures(handler)
    frames_q, _ = ground.subscribe_queue("camera/frames")
    await asyncio.sleep(0.2)
    req = CaptureRequest(view_id=12, seq=ground.next_seq(),
                         pose_hint=PoseHint(position_enu=(10, -5, 120), heading_deg=180, tilt_deg=30))
    frame = await ground.request_capture(req, timeout=2.0, retries=2)
    assert frame is not None
    assert [c.attempt for c in calls] == [0, 1]
    assert frame.meta.view_id == 12 and frame.meta.seq == req.seq
    assert frame.meta.pose.position_enu == pytest.approx((10.3, -4.7, 120.3))
    assert frame.meta.pose.heading_deg == pytest.approx(180.0)
    img = frame.image()
    assert img.shape == (48, 64, 3) and img[10, 5, 0] > 150 and img[10, 60, 2] > 150  # RGB order kept
    seen = await asyncio.wait_for(frames_q.get(), 2.0)
    assert isinstance(seen, Frame) and seen.meta.seq == req.seq


async def test_capture_multi_camera_rig_and_timeout(buses):
    cam, ground = buses

    def handler(req: CaptureRequest):
        if req.view_id == 99:
            time.sleep(1.5)  # slower than the requester's timeout
            return None
        return [Frame.from_image(_image(i), _meta(req, v.view_id, v.camera)) for i, v in enumerate(req.views)]

    cam.serve_captures(handler)
    await asyncio.sleep(0.2)
    hint = PoseHint(position_enu=(0, 0, 100))
    req = CaptureRequest(view_id=20, seq=1, pose_hint=hint,
                         views=[RigView(view_id=20 + i, camera=name) for i, name in enumerate(["nadir", "+x", "-x", "+y", "-y"])])
    frames = await ground.request_frames(req, timeout=2.0)
    assert sorted(f.meta.view_id for f in frames) == [20, 21, 22, 23, 24]
    assert {f.meta.camera for f in frames} == {"nadir", "+x", "-x", "+y", "-y"}
    t0 = time.monotonic()
    lost = await ground.request_capture(CaptureRequest(view_id=99, seq=2, pose_hint=hint), timeout=0.5, retries=0)
    assert lost is None and time.monotonic() - t0 < 2.0


async def test_pubsub_latched_and_commands(buses):
    ctrl, console = buses
    got: list = []
    console.subscribe("telemetry", got.append)
    events_q, _ = console.subscribe_queue("events")
    await asyncio.sleep(0.2)
    ctrl.publish_telemetry(state="flying", battery_pct=81.5, position_enu=(1, 2, 3))
    ctrl.publish_event("view 3 skipped", level="warning", kind="capture", view_id=3)
    ctrl.publish_planner_state(PlannerState(prior_path=[(0, 0, 100), (50, 0, 100)], decisions=["go"]))
    ctrl.publish_site(SiteInfo(bounds_enu=(-60, -60, 60, 60), footprints=[[(0, 0), (10, 0), (10, 10)]]))
    ev = await asyncio.wait_for(events_q.get(), 2.0)
    assert isinstance(ev, Event) and ev.fields == {"view_id": 3} and ev.level == "warning"
    await asyncio.sleep(0.1)
    assert got and got[-1].battery_pct == 81.5
    # a late joiner reads the latched values
    st = await console.fetch_latest("planner/state", timeout=1.0)
    assert st is not None and st.prior_path[1] == (50, 0, 100)
    site = await console.fetch_latest("site", timeout=1.0)
    assert site.bounds_enu == (-60, -60, 60, 60)

    received: list[Command] = []

    def handle(cmd: Command) -> CommandAck:
        received.append(cmd)
        return CommandAck(id=cmd.id, command=cmd.command, accepted=cmd.command != "start", state="paused")

    ctrl.on_command(handle)
    await asyncio.sleep(0.2)
    cmd, ack = await console.command("pause", token="s3cret", timeout=2.0)
    assert received and received[0].command == "pause" and received[0].token == "s3cret"
    assert ack is not None and ack.id == cmd.id and ack.accepted and ack.state == "paused"
    _, nack = await console.command("start", timeout=2.0)
    assert nack is not None and not nack.accepted


def test_joining_config_and_clear_open_errors():
    from mission.bus import joining_config

    cfg = BusConfig(listen=["tcp/0.0.0.0:7447"])
    j = joining_config(cfg)
    assert j.connect == ["tcp/127.0.0.1:7447"] and j.listen == []
    assert joining_config(BusConfig(mode="client", connect=["tcp/10.0.0.2:7447"])).connect == ["tcp/10.0.0.2:7447"]
    port = free_tcp_port()
    first = Bus(loopback_config(port, listen=True))
    try:
        with pytest.raises(BusError, match="already listens") as exc:
            Bus(loopback_config(port, listen=True))
        assert ".rs:" not in str(exc.value)
        second = Bus(joining_config(loopback_config(port, listen=True)))  # the console's way in
        second.close()
    finally:
        first.close()
    with pytest.raises(BusError, match="router"):
        Bus(BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{free_tcp_port()}"]))


def test_send_operator_command_from_a_script(buses):
    from mission.bus import send_operator_command

    ctrl, _ = buses
    port = int(ctrl.config.listen[0].rsplit(":", 1)[1])
    seen: list[Command] = []
    ctrl.on_command(lambda c: (seen.append(c), CommandAck(id=c.id, command=c.command, accepted=True, state="returning"))[1])
    cmd, ack = send_operator_command(loopback_config(port, listen=True), "abort", timeout=3.0)
    assert seen and seen[0].source == "cli" and seen[0].id == cmd.id
    assert ack is not None and ack.state == "returning"
    with pytest.raises(BusError, match="unknown command"):
        send_operator_command(loopback_config(port, listen=False), "land-now")
