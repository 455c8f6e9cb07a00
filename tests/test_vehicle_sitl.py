"""The vehicle adapter (mission.vehicle, MAVSDK 4 asyncio) against sitl-lite on loopback:
real MAVLink over UDP 127.0.0.1, one emulator per test on its own port, speed-up x25."""

from __future__ import annotations

import asyncio
import math
import os
import socket
import threading

import pytest

from mission.mission_items import (
    MISSION_TYPE_FENCE,
    gimbal_pitch_yaw,
    image_capture,
    waypoint,
)
from mission.sitl.emulator import SitlLite
from mission.vehicle import UploadRejected, Vehicle, VehicleError

SPEEDUP = 25.0


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def sitl():
    before = {t.name for t in threading.enumerate()}
    sim = SitlLite(free_udp_port(), speedup=SPEEDUP, takeoff_altitude_m=15.0).start()
    yield sim
    sim.stop()
    assert not sim.running and sim._sock is None
    leftover = {t.name for t in threading.enumerate()} - before
    assert not any(n.startswith("sitl-lite") for n in leftover), leftover


def _fds_and_native_threads() -> tuple[int, int]:
    """Open file descriptors, and OS threads that are not Python threads (MAVSDK's)."""
    return len(os.listdir("/proc/self/fd")), len(os.listdir("/proc/self/task")) - threading.active_count()


@pytest.fixture
async def vehicle(sitl):
    before = _fds_and_native_threads()
    v = await Vehicle.connect(f"udpin://127.0.0.1:{sitl.port}", timeout=10)
    await v.wait_healthy(10)
    yield v
    await v.close()
    for _ in range(100):                             # threads being torn down may take a moment (5 s)
        now = _fds_and_native_threads()
        if now[0] <= before[0] and now[1] <= before[1] + 1:
            break
        await asyncio.sleep(0.05)
    # MAVSDK's socket is gone (exact) and its threads are (one native thread of slack: in the
    # full suite a library's lazily started worker thread cannot be told apart by name)
    assert now[0] <= before[0] and now[1] <= before[1] + 1, (now, before)


def square(sim: SitlLite, side: float, alt: float = 20.0, n0: float = 0.0) -> list:
    """Waypoints of a square of ``side`` m north-east of home (lat/lon from the emulator's home)."""
    lat0, lon0, _ = sim.home
    k_lat = 1.0 / 111_320.0
    k_lon = 1.0 / (111_320.0 * math.cos(math.radians(lat0)))
    pts = [(n0 + side, 0.0), (n0 + side, side), (n0, side)]
    return [waypoint(lat0 + n * k_lat, lon0 + e * k_lon, alt) for n, e in pts]


async def test_fly_mission_to_the_end_then_rtl_lands_and_disarms(sitl, vehicle):
    s = vehicle.state()
    assert s.flight_mode == "HOLD" and not s.armed and not s.in_air and s.gps_fix == 3 and s.satellites >= 6
    assert abs(s.home_lat_deg - sitl.home[0]) < 1e-6 and abs(s.rel_alt_m) < 0.1
    wps = square(sitl, 60.0)
    items = [wps[0], gimbal_pitch_yaw(-60.0, 10.0), image_capture(1), wps[1], wps[2]]
    sent = await vehicle.upload_mission(items)
    assert [it.seq for it in sent] == [0, 1, 2, 3, 4] and sent[0].current == 1
    held = await vehicle.download_mission()
    assert [it.command for it in held] == [16, 1000, 2000, 16, 16]
    await vehicle.arm()
    await vehicle.takeoff(15.0)
    await vehicle.wait_for(lambda s: s.in_air and s.rel_alt_m > 14.0, 10, "take-off")
    assert sitl.state().mode in ("TAKEOFF", "HOLD")
    await vehicle.start_mission()
    seen = set()

    async for st in vehicle.states():
        seen.add(st.mission_current)
        if st.mission_finished:
            break
    assert {0, 3, 4, 5} <= seen, seen          # advanced item by item to the end (5 == total)
    em = sitl.state()
    assert em.mission_state == 5 and em.mode == "MISSION" and em.captures == 1
    assert em.gimbal_pitch_deg == pytest.approx(-60.0) and em.gimbal_yaw_deg == pytest.approx(10.0)
    assert abs(em.north_m) < 3.0 and abs(em.east_m - 60.0) < 3.0 and em.rel_alt_m == pytest.approx(20.0, abs=0.5)
    await vehicle.return_to_launch()
    await vehicle.wait_for(lambda s: s.flight_mode == "RETURN_TO_LAUNCH", 5, "RTL mode")
    await vehicle.wait_for(lambda s: not s.armed and not s.in_air, 20, "landed and disarmed")
    em = sitl.state()
    assert em.landed and math.hypot(em.north_m, em.east_m) < 1.0
    assert em.battery_pct < 100.0


async def test_upload_while_flying_replaces_mission_and_restarts_at_zero(sitl, vehicle):
    first = square(sitl, 150.0) + square(sitl, 150.0)[::-1]
    await vehicle.upload_mission(first)
    await vehicle.arm()
    await vehicle.start_mission()                       # from the ground: PX4 climbs first
    await vehicle.wait_for(lambda s: s.mission_current >= 1, 15, "item 1")
    assert sitl.state().rel_alt_m > 10.0
    second = square(sitl, 30.0, alt=25.0, n0=-40.0)
    await vehicle.upload_mission(second)                # no start call: flown at once from item 0
    await vehicle.wait_for(lambda s: s.mission_current == 0 and s.mission_total == 3, 5, "index restarted at 0")
    assert sitl.state().mode == "MISSION" and len(sitl.mission()) == 3
    await vehicle.wait_for(lambda s: s.mission_current >= 1, 15, "item 1 of the new mission")
    await vehicle.pause_mission()
    await vehicle.wait_for(lambda s: s.flight_mode == "HOLD", 5, "HOLD")
    held_at = sitl.state()
    await asyncio.sleep(0.4)                            # 10 s of sim time hovering
    assert math.hypot(sitl.state().north_m - held_at.north_m, sitl.state().east_m - held_at.east_m) < 2.0
    assert vehicle.state().mission_current == held_at.mission_current
    await vehicle.set_current(2)
    await vehicle.start_mission()                       # resume
    await vehicle.wait_for(lambda s: s.mission_finished, 15, "end of the new mission")
    em = sitl.state()
    assert abs(em.north_m + 40.0) < 3.0 and abs(em.east_m - 30.0) < 3.0 and em.rel_alt_m == pytest.approx(25.0, abs=0.5)


async def test_rejected_upload_raises_and_the_old_mission_keeps_flying(sitl, vehicle):
    old = square(sitl, 200.0)
    await vehicle.upload_mission(old)
    await vehicle.arm()
    await vehicle.start_mission()
    await vehicle.wait_for(lambda s: s.mission_current >= 1, 15, "item 1")
    sitl.reject_uploads(1)                               # MISSION_ACK DENIED at MISSION_COUNT
    with pytest.raises(UploadRejected) as err:
        await vehicle.upload_mission(square(sitl, 20.0))
    assert err.value.result == "DENIED"
    sitl.reject_uploads(3, result=1, after_items=2)      # MAV_MISSION_ERROR after 2 of 3 items, every attempt
    with pytest.raises(VehicleError):
        await vehicle.upload_mission(square(sitl, 20.0, alt=30.0))
    em = sitl.state()
    assert em.mode == "MISSION" and em.mission_current >= 1 and em.uploads_rejected == 4
    assert [it.x for it in sitl.mission()] == [it.x for it in old]   # never half-new
    held = await vehicle.download_mission()
    assert [it.z for it in held] == [20.0, 20.0, 20.0]
    cur = vehicle.state().mission_current
    await vehicle.wait_for(lambda s: s.mission_current > cur, 15, "the old mission advancing")
    await vehicle.set_current(0)                         # still possible after the failures
    await vehicle.wait_for(lambda s: s.mission_current == 0, 5, "set current 0")


async def test_lossy_link_still_completes_uploads(sitl, vehicle):
    await vehicle.arm()
    await vehicle.takeoff(15.0)
    sitl.set_loss(0.10)
    for k in range(2):
        items = square(sitl, 40.0 + 10 * k) * 3          # 9 items per upload
        sent = await vehicle.upload_mission(items)
        assert [it.x for it in sitl.mission()] == [it.x for it in sent]
    await vehicle.upload_geofence([(sitl.home[0] - 0.01, sitl.home[1] - 0.01), (sitl.home[0] - 0.01, sitl.home[1] + 0.01),
                                   (sitl.home[0] + 0.01, sitl.home[1] + 0.01), (sitl.home[0] + 0.01, sitl.home[1] - 0.01)],
                                  max_alt_m=120.0)
    assert len(sitl.mission(MISSION_TYPE_FENCE)) == 4 and sitl.param("GF_MAX_VER_DIST") == pytest.approx(120.0)
    sitl.set_loss(0.0)
    await vehicle.start_mission()
    await vehicle.wait_for(lambda s: s.mission_current >= 2, 15, "progress after lossy uploads")


async def test_link_drop_then_reconnect_and_keep_flying(sitl, vehicle):
    await vehicle.upload_mission(square(sitl, 200.0) * 2)
    await vehicle.arm()
    await vehicle.start_mission()
    await vehicle.wait_for(lambda s: s.mission_current >= 1, 15, "item 1")
    before = sitl.state().mission_current
    sitl.drop_link(3.6)                               # > MAVSDK's 3 s heartbeat timeout
    await vehicle.wait_for(lambda s: not s.connected, 8, "link loss detected")
    await vehicle.wait_connected(10)
    assert sitl.state().mission_current > before      # the autopilot flew on without the link
    await vehicle.wait_for(lambda s: s.mission_current == sitl.state().mission_current, 5, "telemetry resumed")
    await vehicle.upload_mission(square(sitl, 30.0))   # commands work again
    await vehicle.wait_for(lambda s: s.mission_total == 3, 5, "new mission")


async def test_low_battery_reported_and_goto_shows_hold(sitl, vehicle):
    await vehicle.arm()
    await vehicle.takeoff(15.0)
    await vehicle.wait_for(lambda s: s.rel_alt_m > 14.0, 10, "take-off")
    assert vehicle.state().battery_pct > 95.0
    sitl.set_battery(12.0)
    await vehicle.wait_for(lambda s: s.battery_pct < 13.0, 5, "low battery reported")
    lat, lon, alt = sitl.home
    await vehicle.goto_location(lat + 30 / 111_320.0, lon, alt + 18.0, 90.0)
    await vehicle.wait_for(lambda s: s.flight_mode == "HOLD" and abs(s.rel_alt_m - 18.0) < 0.5, 10, "goto")
    em = sitl.state()
    await vehicle.wait_for(lambda s: abs(sitl.state().north_m - 30.0) < 1.0, 10, "at the goto point")
    await vehicle.set_param_int("COM_LOW_BAT_ACT", 2)   # PX4: return at the critical level
    sitl.set_battery(6.0)
    await vehicle.wait_for(lambda s: s.flight_mode == "RETURN_TO_LAUNCH", 5, "battery failsafe RTL")
    assert em.mode == "HOLD"


async def test_bad_calls_raise_vehicle_error(sitl, vehicle):
    with pytest.raises(VehicleError):
        await vehicle.upload_mission([])
    with pytest.raises(VehicleError):
        await vehicle.upload_geofence([(0.0, 0.0), (0.0, 1.0)])
    with pytest.raises(VehicleError):
        await vehicle.start_mission()                   # no mission on the vehicle: denied
    await vehicle.upload_mission(square(sitl, 20.0))
    with pytest.raises(VehicleError):
        await vehicle.set_current(7)


async def test_connect_to_nobody_times_out():
    from mission.vehicle import VehicleTimeout

    with pytest.raises(VehicleTimeout):
        await Vehicle.connect(f"udpin://127.0.0.1:{free_udp_port()}", timeout=1.0)
    with pytest.raises(VehicleError, match="cannot open connection"):
        await Vehicle.connect("bogus://nowhere", timeout=0.5)
