"""Against a real PX4 SITL (v1.16: ``make px4_sitl sihsim_quadx`` or ``make px4_sitl gz_x500``),
named by ``REVISIT_PX4_SITL`` (e.g. ``udpin://0.0.0.0:14540``); skipped otherwise.
The same adapter calls the controller makes: fence, mission upload verified by download,
arm, mission flown to the end with PX4's own climb, an in-flight replacement restarting
at item 0, return, land and disarm. See docs/vehicle.md."""

from __future__ import annotations

import asyncio
import math
import os

import pytest

from mission.mission_items import image_capture, waypoint
from mission.vehicle import Vehicle

URL = os.environ.get("REVISIT_PX4_SITL")

pytestmark = [pytest.mark.px4, pytest.mark.skipif(not URL, reason="set REVISIT_PX4_SITL to a PX4 SITL URL to run")]


def _offset(lat0: float, lon0: float, n: float, e: float) -> tuple[float, float]:
    return lat0 + n / 111_320.0, lon0 + e / (111_320.0 * math.cos(math.radians(lat0)))


def _dist_m(st, lat: float, lon: float) -> float:
    dn = (st.lat_deg - lat) * 111_320.0
    de = (st.lon_deg - lon) * 111_320.0 * math.cos(math.radians(lat))
    return math.hypot(dn, de)


async def test_px4_sitl_flies_a_tiny_mission():
    v = await Vehicle.connect(URL, timeout=30)
    try:
        s = await v.wait_healthy(60)
        lat0, lon0 = s.home_lat_deg, s.home_lon_deg
        fence = [_offset(lat0, lon0, n, e) for n, e in ((-200, -200), (-200, 200), (200, 200), (200, -200))]
        await v.upload_geofence(fence, max_alt_m=120.0)   # PX4 downloads the vertices in frame GLOBAL_INT
        held = await v.download_geofence()
        assert [(it.x, it.y) for it in held] == [(round(a * 1e7), round(b * 1e7)) for a, b in fence]
        a, b, c = (_offset(lat0, lon0, n, e) for n, e in ((40, 0), (40, 40), (0, 40)))
        # A holds 60 s; item 1 is a DO item that PX4 runs at once when made current
        wps = [waypoint(*a, 15.0, hold_s=60.0, accept_radius_m=2.0), image_capture(1),
               waypoint(*b, 15.0, accept_radius_m=2.0), waypoint(*c, 15.0, accept_radius_m=2.0)]
        sent = await v.upload_mission(wps)
        assert [it.command for it in await v.download_mission()] == [it.command for it in sent]
        await v.wait_for(lambda st: st.armable, 60, "PX4 pre-flight checks")
        await v.arm()
        await v.start_mission()                    # PX4 climbs to 15 m first, then flies to A
        await v.wait_for(lambda st: st.mission_current == 0 and _dist_m(st, *a) < 3.0, 120, "holding at A")
        await v.set_current(1)                     # release the hold: the capture, then on to B
        await v.wait_for(lambda st: st.mission_current == 2, 3, "B current")  # PX4 ran the DO item at once
        await asyncio.sleep(2.5)                   # no re-sent MISSION_SET_CURRENT drags it back
        assert v.state().mission_current == 2
        await v.wait_for(lambda st: st.mission_current >= 3, 120, "B reached")
        again = [waypoint(*_offset(lat0, lon0, n, e), 18.0) for n, e in ((-30, 0), (-30, -30))]
        await v.upload_mission(again)              # in flight: PX4 flies the new one from item 0
        assert (v.state().mission_total, v.state().mission_current) == (2, 0)
        await v.wait_for(lambda st: st.mission_finished, 180, "end of mission")
        await v.wait_for(lambda st: st.flight_mode == "HOLD", 10, "PX4 'Mission finished, loitering'")
        await v.set_return_altitude(30.0)          # below the 120 m ceiling: above it PX4's fence holds the RTL
        await v.return_to_launch()
        await v.wait_for(lambda st: st.flight_mode == "RETURN_TO_LAUNCH", 10, "RTL mode")
        await v.wait_for(lambda st: not st.armed and not st.in_air, 240, "landed and disarmed")
    finally:
        await v.close()
