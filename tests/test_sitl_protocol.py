"""sitl-lite on the wire: a raw pymavlink ground station on 127.0.0.1 checks the MAVLink
mission protocol rules (requests re-sent, ACK results, repeated last item, transfer
timeout, MISSION_CURRENT), PX4's in-flight upload behaviour, parameters, the geofence
failsafe, the home position from a scene bundle, and the ``revisit sitl-lite`` CLI."""

from __future__ import annotations

import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from mission.mission_items import MISSION_TYPE_FENCE, fence_polygon, renumber, waypoint
from mission.sitl.emulator import SitlLite, _home_from, px4_custom_mode

ROOT = Path(__file__).resolve().parent.parent


class RawGcs:
    """A minimal ground station: listens on 127.0.0.1:port like MAVSDK's udpin."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.enc = mav.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = mav.MAVLink(None)
        self.peer: tuple[str, int] | None = None

    def close(self) -> None:
        self.sock.close()

    def send(self, msg) -> None:
        assert self.peer is not None, "no vehicle heard yet"
        self.sock.sendto(msg.pack(self.enc), self.peer)

    def recv(self, kind: str, timeout: float = 3.0, where=lambda m: True):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            self.peer = addr
            for m in self.dec.parse_buffer(data) or []:
                if m.get_type() == kind and where(m):
                    return m
        raise AssertionError(f"no {kind} within {timeout} s")

    def heartbeat(self) -> None:
        self.send(self.enc.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0))

    def command(self, cmd: int, *p: float) -> int:
        p = list(p) + [0.0] * (7 - len(p))
        self.send(self.enc.command_long_encode(1, 1, cmd, 0, *p))
        return self.recv("COMMAND_ACK", where=lambda m: m.command == cmd).result

    def send_item(self, it) -> None:
        self.send(self.enc.mission_item_int_encode(1, 1, it.seq, it.frame, it.command, it.current, it.autocontinue,
                                                   it.param1, it.param2, it.param3, it.param4, it.x, it.y, it.z,
                                                   it.mission_type))

    def upload(self, items, mission_type: int = 0) -> int:
        self.send(self.enc.mission_count_encode(1, 1, len(items), mission_type))
        while True:
            m = self.recv_any(("MISSION_REQUEST_INT", "MISSION_ACK"))
            if m.get_type() == "MISSION_ACK":
                return m.type
            self.send_item(items[m.seq])

    def recv_any(self, kinds, timeout: float = 3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except socket.timeout:
                continue
            for m in self.dec.parse_buffer(data) or []:
                if m.get_type() in kinds:
                    return m
        raise AssertionError(f"none of {kinds} within {timeout} s")


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def link():
    port = free_udp_port()
    gcs = RawGcs(port)
    sim = SitlLite(port, speedup=25.0, takeoff_altitude_m=10.0).start()
    gcs.recv("HEARTBEAT")
    gcs.heartbeat()
    yield sim, gcs
    sim.stop()
    gcs.close()


def square(sim: SitlLite, side: float, alt: float = 20.0) -> list:
    lat0, lon0, _ = sim.home
    k = 1.0 / 111_320.0
    kl = k / math.cos(math.radians(lat0))
    return renumber([waypoint(lat0 + n * k, lon0 + e * kl, alt) for n, e in [(side, 0), (side, side), (0, side)]])


def test_heartbeat_is_a_px4_quadrotor_and_says_what_it_is():
    port = free_udp_port()
    gcs = RawGcs(port)
    with SitlLite(port, speedup=25.0):
        text = gcs.recv("STATUSTEXT")
        assert "not a flight controller" in text.text
        _check_streams(gcs)
    gcs.close()


def _check_streams(gcs: RawGcs) -> None:
    hb = gcs.recv("HEARTBEAT")
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED and hb.custom_mode == px4_custom_mode("HOLD")
    assert (hb.custom_mode >> 16) & 0xFF == 4 and hb.custom_mode >> 24 == 3        # AUTO.LOITER
    for kind in ("GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS", "BATTERY_STATUS", "GPS_RAW_INT", "HOME_POSITION",
                 "EXTENDED_SYS_STATE", "MOUNT_ORIENTATION", "GIMBAL_DEVICE_ATTITUDE_STATUS"):
        gcs.recv(kind)


def test_upload_rules_requests_resent_results_and_repeated_last_item(link):
    sim, gcs = link
    items = square(sim, 50.0)
    gcs.send(gcs.enc.mission_count_encode(1, 1, 3, 0))
    first = gcs.recv("MISSION_REQUEST_INT")
    t0 = time.monotonic()
    again = gcs.recv("MISSION_REQUEST_INT")          # we stay silent: the vehicle asks again
    assert first.seq == again.seq == 0 and 0.15 < time.monotonic() - t0 < 1.0
    for it in items:
        gcs.send_item(it)
        if it.seq < 2:
            assert gcs.recv("MISSION_REQUEST_INT").seq == it.seq + 1
    assert gcs.recv("MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
    gcs.send_item(items[-1])                          # our ACK "was lost": the vehicle ACKs again
    assert gcs.recv("MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
    assert sim.state().mission_count == 3 and sim.state().uploads_accepted == 1
    # bad frame and bad latitude are refused with their MAV_MISSION_RESULT; the mission stands
    bad = [items[0].__class__(**{**items[0].__dict__, "frame": 8})]
    assert gcs.upload(bad) == mav.MAV_MISSION_UNSUPPORTED_FRAME
    bad = [items[0].__class__(**{**items[0].__dict__, "x": 1_000_000_000})]
    assert gcs.upload(bad) == mav.MAV_MISSION_INVALID_PARAM5_X
    assert [it.x for it in sim.mission()] == [it.x for it in items]
    # download: count, items, current flag marks the vehicle's current item
    gcs.send(gcs.enc.mission_request_list_encode(1, 1, 0))
    assert gcs.recv("MISSION_COUNT").count == 3
    gcs.send(gcs.enc.mission_request_int_encode(1, 1, 1, 0))
    got = gcs.recv("MISSION_ITEM_INT")
    assert (got.seq, got.x, got.y, got.z, got.current) == (1, items[1].x, items[1].y, 20.0, 0)


def test_abandoned_upload_times_out_and_keeps_the_old_mission(link, monkeypatch):
    import mission.sitl.emulator as emu

    monkeypatch.setattr(emu, "TRANSFER_TIMEOUT_S", 0.6)
    sim, gcs = link
    items = square(sim, 50.0)
    assert gcs.upload(items) == mav.MAV_MISSION_ACCEPTED
    gcs.send(gcs.enc.mission_count_encode(1, 1, 3, 0))
    gcs.recv("MISSION_REQUEST_INT")
    gcs.send_item(square(sim, 10.0)[0])
    ack = gcs.recv("MISSION_ACK", timeout=3.0)
    assert ack.type == mav.MAV_MISSION_OPERATION_CANCELLED
    assert [it.x for it in sim.mission()] == [it.x for it in items]


def test_in_flight_upload_keeps_flying_then_restarts_at_item_zero(link):
    """PX4 (issue 14981): the current item is flown during the transfer; on the final
    ACK the new mission replaces the old at once and is flown from item 0."""
    sim, gcs = link
    long_leg = renumber([waypoint(*_offset(sim, 400.0 * (i + 1), 0.0), 20.0) for i in range(3)])
    assert gcs.upload(long_leg) == mav.MAV_MISSION_ACCEPTED
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == mav.MAV_RESULT_ACCEPTED        # AUTO.MISSION
    sim.wait_until(lambda s: s.rel_alt_m > 19.0 and s.north_m > 30.0, 10)
    assert gcs.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 1) == mav.MAV_RESULT_ACCEPTED
    assert gcs.recv("MISSION_CURRENT", where=lambda m: m.seq == 1).total == 3
    new = square(sim, 30.0, alt=25.0)
    gcs.send(gcs.enc.mission_count_encode(1, 1, 3, 0))
    for it in new[:2]:
        gcs.recv("MISSION_REQUEST_INT", where=lambda m: m.seq == it.seq)
        gcs.send_item(it)
    n_mid = sim.state().north_m
    time.sleep(0.3)                                   # mid-transfer: still flying the old item 1
    mid = sim.state()
    assert mid.mission_current == 1 and mid.north_m > n_mid + 20 and mid.mission_count == 3
    gcs.recv("MISSION_REQUEST_INT", where=lambda m: m.seq == 2)
    gcs.send_item(new[2])
    assert gcs.recv("MISSION_ACK").type == mav.MAV_MISSION_ACCEPTED
    cur = gcs.recv("MISSION_CURRENT")
    assert cur.seq == 0 and cur.mission_state == mav.MISSION_STATE_ACTIVE
    assert sim.state().mode == "MISSION"
    reached = gcs.recv("MISSION_ITEM_REACHED", timeout=10)
    assert reached.seq == 0
    assert gcs.command(mav.MAV_CMD_DO_SET_MISSION_CURRENT, 9) == mav.MAV_RESULT_DENIED


def _offset(sim: SitlLite, n: float, e: float) -> tuple[float, float]:
    lat0, lon0, _ = sim.home
    return lat0 + n / 111_320.0, lon0 + e / (111_320.0 * math.cos(math.radians(lat0)))


def test_params_geofence_breach_and_commands(link):
    sim, gcs = link
    gcs.send(gcs.enc.param_set_encode(1, 1, b"GF_ACTION", _int_as_float(3), mav.MAV_PARAM_TYPE_INT32))
    pv = gcs.recv("PARAM_VALUE", where=lambda m: m.param_id == "GF_ACTION")
    assert pv.param_type == mav.MAV_PARAM_TYPE_INT32 and _float_as_int(pv.param_value) == 3
    fence = fence_polygon([_offset(sim, -50, -50), _offset(sim, -50, 50), _offset(sim, 50, 50), _offset(sim, 50, -50)])
    assert gcs.upload(fence, MISSION_TYPE_FENCE) == mav.MAV_MISSION_ACCEPTED
    assert len(sim.mission(MISSION_TYPE_FENCE)) == 4
    assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == mav.MAV_RESULT_DENIED
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_ACCEPTED
    assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == mav.MAV_RESULT_ACCEPTED
    sim.wait_until(lambda s: s.mode == "HOLD" and s.rel_alt_m > 9.5, 10)          # PX4: take-off, then HOLD
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_DENIED   # no disarm in the air
    assert gcs.command(mav.MAV_CMD_DO_MOUNT_CONTROL, -45, 0, 20) == mav.MAV_RESULT_ACCEPTED
    mo = gcs.recv("MOUNT_ORIENTATION", where=lambda m: abs(m.pitch + 45) < 1e-3)
    assert mo.yaw == pytest.approx(20.0)
    lat, lon = _offset(sim, 120.0, 0.0)                                          # outside the fence
    gcs.send(gcs.enc.command_int_encode(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION, 0, 0,
                                        -1, 1, 0, math.nan, int(lat * 1e7), int(lon * 1e7), 10.0))
    assert gcs.recv("COMMAND_ACK", where=lambda m: m.command == mav.MAV_CMD_DO_REPOSITION).result == 0
    s = sim.wait_until(lambda s: s.mode == "RTL", 10)                            # GF_ACTION 3 = return
    assert 45.0 < s.north_m < 60.0
    sim.wait_until(lambda s: not s.armed and s.landed, 20)
    assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED


def _int_as_float(v: int) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<i", v))[0]


def _float_as_int(v: float) -> int:
    import struct

    return struct.unpack("<i", struct.pack("<f", v))[0]


def _count_messages(gcs, seconds: float) -> int:
    """MAVLink messages the ground side receives in ``seconds``."""
    t_end = time.monotonic() + seconds
    n = 0
    while time.monotonic() < t_end:
        try:
            data, _ = gcs.sock.recvfrom(4096)
            n += len(gcs.dec.parse_buffer(data) or [])
        except socket.timeout:
            pass
    return n


def test_lossy_link_drops_the_set_share(link):
    sim, gcs = link
    sim.set_loss(0.5)
    time.sleep(0.1)
    _drain(gcs)
    n = _count_messages(gcs, 1.0)
    sim.set_loss(0.0)
    time.sleep(0.1)
    _drain(gcs)
    full = _count_messages(gcs, 1.0)
    assert 0.3 < n / full < 0.7, (n, full)


def _drain(gcs: RawGcs) -> None:
    gcs.sock.setblocking(False)
    try:
        while True:
            gcs.sock.recvfrom(4096)
    except BlockingIOError:
        pass
    finally:
        gcs.sock.settimeout(0.05)


def test_home_from_scene_bundle_and_config(box_bundle):
    from mission.config import RevisitConfig
    from planning.scene import load_bundle

    geo = load_bundle(box_bundle, with_t2=False, with_changes=False).geo
    lat, lon, alt = _home_from(None, box_bundle)
    assert abs(lat - geo.lat) < 1e-4 and abs(lon - geo.lon) < 1e-4   # scene centre ~ origin here
    cfg = RevisitConfig.model_validate({"vehicle": {"home_enu": [100.0, 0.0, 0.0]}})
    lat2, lon2, _ = _home_from(cfg, box_bundle)
    e, n, _ = geo.geodetic2enu([[lat2, lon2, alt]])[0]
    assert e == pytest.approx(100.0, abs=0.05) and n == pytest.approx(0.0, abs=0.05)


def test_cli_sitl_lite_serves_heartbeats_and_stops_on_sigint():
    port = free_udp_port()
    gcs = RawGcs(port)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "mission.cli", "sitl-lite", "--port", str(port), "--speedup", "5"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        hb = gcs.recv("HEARTBEAT", timeout=20)
        assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
    finally:
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
        gcs.close()
    assert proc.returncode == 0, out
    assert "not a flight" in out and "sitl-lite stopped" in out


def test_extra_port_gets_telemetry_and_replies_go_to_the_asker():
    port, extra = free_udp_port(), free_udp_port()
    gcs, cam = RawGcs(port), RawGcs(extra)
    try:
        with SitlLite(port, speedup=25.0, extra_ports=[extra]) as sim:
            gcs.recv("HEARTBEAT")
            assert cam.recv("GLOBAL_POSITION_INT").lat == int(round(sim.home[0] * 1e7))
            _drain(cam)
            assert gcs.command(mav.MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, -30, 5) == mav.MAV_RESULT_ACCEPTED
            assert cam.recv("MOUNT_ORIENTATION", where=lambda m: abs(m.pitch + 30) < 1e-3).yaw == pytest.approx(5.0)
            with pytest.raises(AssertionError):
                cam.recv("COMMAND_ACK", timeout=0.3)
    finally:
        gcs.close()
        cam.close()


@pytest.mark.parametrize("policy, expected", [("reset", 0), ("keep_if_same", 1)])
def test_index_after_identical_reupload(policy, expected):
    """PX4 PR 28775: every upload restarts at 0; before it an identical re-upload kept the index."""
    port = free_udp_port()
    gcs = RawGcs(port)
    try:
        with SitlLite(port, speedup=25.0, index_after_upload=policy) as sim:
            gcs.recv("HEARTBEAT")
            gcs.heartbeat()
            items = square(sim, 50.0)
            assert gcs.upload(items) == mav.MAV_MISSION_ACCEPTED
            gcs.send(gcs.enc.mission_set_current_encode(1, 1, 1))
            gcs.recv("MISSION_CURRENT", where=lambda m: m.seq == 1)
            assert gcs.upload(items) == mav.MAV_MISSION_ACCEPTED
            assert sim.state().mission_current == expected
            assert gcs.upload(square(sim, 60.0)) == mav.MAV_MISSION_ACCEPTED     # a different mission: always 0
            assert sim.state().mission_current == 0
    finally:
        gcs.close()
