"""``revisit fly`` on the demo scene against a real PX4 SITL (SIH, ``make px4_sitl
sihsim_quadx``), with the camera node's sim back end over a loopback Zenoh bus.
``REVISIT_PX4_SITL`` names the MAVSDK URL (``udpin://0.0.0.0:14540``); skipped otherwise.

The SITL must stand at the demo scene (its origin 60.1699 N, 24.9384 E, 12 m AMSL) and
keep its battery for a few minutes: in the PX4 shell, once (saved with the parameters),
``param set SIH_LOC_LAT0 60.1699; param set SIH_LOC_LON0 24.9384; param set SIH_LOC_H0 12;
param set SIM_BAT_DRAIN 1200`` and restart PX4 (SIM_BAT_DRAIN = 60 s by default empties the
simulated battery to 50 % within a minute of flight, below Revisit's reserve). Flown in
about 5 min of wall time (PX4 SIH runs at real time). See docs/vehicle.md."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

URL = os.environ.get("REVISIT_PX4_SITL")

pytestmark = [pytest.mark.px4, pytest.mark.slow,
              pytest.mark.skipif(not URL, reason="set REVISIT_PX4_SITL to a PX4 SITL URL to run")]


async def test_fly_demo_scene_against_px4_sitl(tmp_path):
    from mission.bus import Bus, free_tcp_port, loopback_config
    from mission.camera_node import CameraNode, SimBackend
    from mission.config import load_config
    from mission.controller import FlyOptions, fly_async
    from mission.journal import replay, validate_summary
    from mission.world.synth import demo_bundle

    scene = Path(demo_bundle())
    base = load_config(Path(__file__).resolve().parent.parent / "field_configs" / "px4-sitl.yaml")
    port = free_tcp_port()
    cfg = base.model_copy(update={"vehicle": base.vehicle.model_copy(update={"connection_url": URL}),
                                  "camera": base.camera.model_copy(update={"width": 480, "height": 360}),
                                  "bus": loopback_config(port, listen=True, base=base.bus)})
    node_bus = Bus(loopback_config(port, listen=False, base=base.bus))
    node = CameraNode(node_bus, SimBackend(scene, cfg), cfg.camera).start()
    try:
        out = tmp_path / "px4"
        s = await fly_async(scene, cfg, out, yes=True, options=FlyOptions(max_stops=6, connect_timeout_s=60,
                                                                          leg_timeout_s=300), quiet=True)
    finally:
        node.close()
        node_bus.close()
    validate_summary(s)
    kinds = [r["kind"] for r in replay(out)]
    assert s["stops_flown"] == 6 and "landed" in kinds and kinds.count("upload") >= 2
