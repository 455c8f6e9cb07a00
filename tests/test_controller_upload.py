"""The mid-flight replacement transaction (mission.upload) against sitl-lite over real
MAVLink on loopback: rolling segments, release by set-current, in-flight replacement,
rejected / partial uploads leaving the old segment flying, a lossy link, and PX4's two
index behaviours after an upload (reset to 0 -- PX4 PR 28775 -- or, before it, an
identical re-upload keeping the old index)."""

from __future__ import annotations

import socket

import numpy as np
import pytest

from mission.sitl.emulator import SitlLite
from mission.upload import HOLD_S, SegmentStop, SegmentUploader, build_segment
from mission.vehicle import Vehicle
from planning.scene import Geo

GEO = Geo(47.397742, 8.545594, 488.0)
HOME = np.zeros(3)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class KeepIndexSitl(SitlLite):
    """PX4 before PR 28775: re-uploading the mission it already holds leaves the index."""

    def _commit(self, mtype, items, sysid):
        same = mtype == 0 and [(i.x, i.y, i.z, i.command) for i in items] == \
            [(i.x, i.y, i.z, i.command) for i in self.missions[0]]
        keep = self.current
        super()._commit(mtype, items, sysid)
        if same:
            self.current = keep
            self._send_mission_current()


def stops(*pts, yaw=0.0):
    return [SegmentStop(i, np.array(p, float), yaw) for i, p in enumerate(pts)]


async def _connect(sim):
    v = await Vehicle.connect(f"udpin://127.0.0.1:{sim.port}", timeout=10, call_timeout_s=5)
    await v.wait_healthy(10)
    return v


async def _airborne(v, sim, seg, up):
    out = await up.replace(seg, in_flight=False)
    assert out.ok
    await v.arm()
    await v.takeoff(15.0)
    await v.wait_for(lambda s: s.in_air and s.rel_alt_m > 14.0, 10, "take-off")
    await v.start_mission()


def test_segment_items_per_rig():
    five = build_segment(stops([10, 0, 40], [20, 0, 40]), GEO, HOME, climb_to=40.0)
    assert [it.command for it in five.items] == [16, 16, 2000, 16, 2000]
    assert five.wp_index == [1, 3] and five.release_index == [2, 4]
    # altitudes AMSL (MAV_FRAME_GLOBAL_INT): PX4 re-sets home when it arms, a relative
    # altitude computed from the home read before would put every stop that far off
    alt40 = float(GEO.enu2geodetic(np.array([[10.0, 0.0, 40.0]]))[0][2])
    assert five.items[1].frame == 5 and five.items[1].z == pytest.approx(alt40, abs=1e-4)
    assert five.items[1].param1 == HOLD_S and five.items[0].param1 == 0.0
    assert [it.seq for it in five.items] == list(range(5)) and five.items[0].current == 1
    gim = build_segment([SegmentStop(3, np.array([0, 10, 30.0]), 270.0, -60.0)], GEO, HOME)
    assert [it.command for it in gim.items] == [1000, 16, 2000]
    assert gim.items[0].param1 == -60.0 and gim.items[1].param4 == pytest.approx(-90.0)
    lat, lon, _ = GEO.enu2geodetic(np.array([[0, 10, 30.0]]))[0]
    assert gim.items[1].x == round(lat * 1e7) and gim.items[1].y == round(lon * 1e7)
    assert gim.position_of(3) == 0 and gim.position_of(4) is None


async def test_in_flight_replacement_hold_release_and_failures():
    sim = SitlLite(free_udp_port(), home=GEO_T, speedup=25.0, takeoff_altitude_m=15.0).start()
    v = await _connect(sim)
    try:
        log = []
        up = SegmentUploader(v, lambda kind, **kw: log.append((kind, kw)), backoff_s=0.05)
        seg1 = build_segment(stops([0, 40, 20], [40, 40, 20], [40, 0, 20]), GEO, HOME)
        await _airborne(v, sim, seg1, up)
        # the stop holds until released
        await v.wait_for(lambda s: s.mission_current == seg1.wp_index[0], 5, "first stop current")
        sim.wait_until(lambda s: abs(s.north_m - 40) < 0.5 and abs(s.east_m) < 0.5, 10)
        await __import__("asyncio").sleep(0.5)             # 12 s of sim time: still holding
        assert v.state().mission_current == seg1.wp_index[0] and abs(sim.state().north_m - 40) < 0.5
        await v.set_current(seg1.release_index[0])          # release: capture item, then on to stop 1
        await v.wait_for(lambda s: s.mission_current == seg1.wp_index[1], 5, "second stop")
        assert sim.state().captures == 1
        # replace while flying towards stop 1: index 0 of the new segment is flown at once
        seg2 = build_segment([SegmentStop(7, np.array([-30.0, 20.0, 25.0]), 0.0)] + stops([40, 0, 20]), GEO, HOME, uid=2)
        out = await up.replace(seg2)
        assert out.ok and out.attempts == 1 and up.active is seg2
        assert v.state().mission_current == 0 and v.state().mission_total == len(seg2.items)
        sim.wait_until(lambda s: abs(s.north_m - 20) < 0.5 and abs(s.east_m + 30) < 0.5 and abs(s.rel_alt_m - 25) < 0.5, 15)
        # a rejected upload (DENIED twice) is retried; the old segment keeps flying meanwhile
        sim.reject_uploads(2)
        seg3 = build_segment(stops([0, 0, 30]), GEO, HOME, uid=3)
        out = await up.replace(seg3)
        assert out.ok and out.attempts == 3 and sum(1 for k, _ in log if k == "upload_failed") == 2
        # a partial upload (failed after 1 of 2 items, every attempt): abandoned, old stays
        sim.reject_uploads(10, result=1, after_items=1)
        before = sim.mission()
        out = await up.replace(build_segment(stops([5, 5, 30]), GEO, HOME, uid=4))
        assert not out.ok and up.active is seg3 and sim.mission() == before
        assert ("upload_abandoned" in [k for k, _ in log])
        assert sim.state().mode == "MISSION"
    finally:
        await v.close()
        sim.stop()


async def test_lossy_link_in_flight_uploads_verified():
    sim = SitlLite(free_udp_port(), home=GEO_T, speedup=25.0, takeoff_altitude_m=15.0).start()
    v = await _connect(sim)
    try:
        up = SegmentUploader(v, backoff_s=0.05)
        await _airborne(v, sim, build_segment(stops([0, 80, 20], [80, 80, 20]), GEO, HOME), up)
        sim.set_loss(0.10)
        for k in range(3):
            seg = build_segment(stops(*[[10.0 * j, 10.0 * k, 20.0 + j] for j in range(4)]), GEO, HOME, uid=10 + k)
            out = await up.replace(seg)
            assert out.ok
            assert [(i.x, i.y, i.z, i.command) for i in sim.mission()] == [(i.x, i.y, i.z, i.command) for i in seg.items]
            assert sim.state().mission_current == 0
        sim.set_loss(0.0)
    finally:
        await v.close()
        sim.stop()


async def test_identical_reupload_keeping_the_index_is_switched_to_zero():
    sim = KeepIndexSitl(free_udp_port(), home=GEO_T, speedup=25.0, takeoff_altitude_m=15.0).start()
    v = await _connect(sim)
    try:
        up = SegmentUploader(v, backoff_s=0.05)
        seg = build_segment(stops([0, 30, 20], [30, 30, 20], [30, 0, 20]), GEO, HOME)
        await _airborne(v, sim, seg, up)
        await v.set_current(seg.release_index[0])
        await v.wait_for(lambda s: s.mission_current == seg.wp_index[1], 5, "flying to stop 1")
        same = build_segment(stops([0, 30, 20], [30, 30, 20], [30, 0, 20]), GEO, HOME, uid=2)
        out = await up.replace(same)
        assert out.ok and out.index_was == seg.wp_index[1]   # the autopilot kept the old index ...
        assert out.switched                                  # ... so the controller set item 0
        assert sim.state().mission_current == 0
    finally:
        await v.close()
        sim.stop()


GEO_T = (GEO.lat, GEO.lon, GEO.alt)
