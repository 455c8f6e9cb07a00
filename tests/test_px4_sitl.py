"""Against a real PX4 SITL (v1.16: ``make px4_sitl sihsim_quadx`` or ``make px4_sitl gz_x500``),
named by ``REVISIT_PX4_SITL`` (e.g. ``udpin://0.0.0.0:14540``); skipped otherwise.
The same adapter calls the controller makes: fence, mission upload verified by download,
arm, mission flown to the end with PX4's own climb, an in-flight replacement restarting
at item 0, return, land and disarm. See docs/vehicle.md."""

from __future__ import annotations

import math
import os

import pytest

from mission.mission_items import waypoint
from mission.vehicle import Vehicle

URL = os.environ.get("REVISIT_PX4_SITL")

pytestmark = [pytest.mark.px4, pytest.mark.skipif(not URL, reason="set REVISIT_PX4_SITL to a PX4 SITL URL to run")]


def _offset(lat0: float, lon0: float, n: float, e: float) -> tuple[float, float]:
    return lat0 + n / 111_320.0, lon0 + e / (111_320.0 * math.cos(math.radians(lat0)))


async def test_px4_sitl_flies_a_tiny_mission():
    v = await Vehicle.connect(URL, timeout=30)
    try:
        s = await v.wait_healthy(60)
        lat0, lon0 = s.home_lat_deg, s.home_lon_deg
        fence = [_offset(lat0, lon0, n, e) for n, e in ((-200, -200), (-200, 200), (200, 200), (200, -200))]
        await v.upload_geofence(fence, max_alt_m=120.0)
        assert len(await v.download_geofence()) == 4
        wps = [waypoint(*_offset(lat0, lon0, n, e), 15.0, accept_radius_m=2.0) for n, e in ((40, 0), (40, 40), (0, 40))]
        sent = await v.upload_mission(wps)
        assert [it.command for it in await v.download_mission()] == [it.command for it in sent]
        await v.wait_for(lambda st: st.armable, 60, "PX4 pre-flight checks")
        await v.arm()
        await v.start_mission()
        await v.wait_for(lambda st: st.mission_current >= 1, 120, "first waypoint")
        again = [waypoint(*_offset(lat0, lon0, n, e), 18.0) for n, e in ((-30, 0), (-30, -30))]
        await v.upload_mission(again)              # in flight: PX4 flies the new one from item 0
        await v.wait_for(lambda st: st.mission_total == 2 and st.mission_current in (0, 1), 30, "replacement")
        await v.wait_for(lambda st: st.mission_finished, 180, "end of mission")
        await v.return_to_launch()
        await v.wait_for(lambda st: not st.armed and not st.in_air, 240, "landed and disarmed")
    finally:
        await v.close()
