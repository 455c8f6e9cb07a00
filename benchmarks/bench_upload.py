"""In-flight segment replacement latency (mission.upload.SegmentUploader.replace: MissionRaw
upload + download verification + switch to item 0) against sitl-lite on loopback, by
segment size, on a clean link (the baseline) and with 10 % of MAVLink messages lost.
Prints median / max seconds and the ratio to the clean-link median of the same size.

    .venv/bin/python benchmarks/bench_upload.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from mission.sitl.emulator import SitlLite  # noqa: E402
from mission.upload import SegmentStop, SegmentUploader, build_segment  # noqa: E402
from mission.vehicle import Vehicle  # noqa: E402
from planning.scene import Geo  # noqa: E402

GEO = Geo(47.397742, 8.545594, 488.0)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def main(repeats: int) -> None:
    sim = SitlLite(free_udp_port(), home=(GEO.lat, GEO.lon, GEO.alt), speedup=20.0, takeoff_altitude_m=15.0).start()
    v = await Vehicle.connect(f"udpin://127.0.0.1:{sim.port}", timeout=10, call_timeout_s=5)
    try:
        await v.wait_healthy(10)
        up = SegmentUploader(v, backoff_s=0.05)
        first = build_segment([SegmentStop(0, np.array([0.0, 200.0, 30.0]), 0.0)], GEO, np.zeros(3))
        await up.replace(first, in_flight=False)
        await v.arm()
        await v.takeoff(15.0)
        await v.wait_for(lambda s: s.in_air and s.rel_alt_m > 14.0, 10, "take-off")
        await v.start_mission()
        uid = 1
        base: dict[int, float] = {}
        print(f"{'stops':>5} {'items':>5} {'loss':>5} {'median s':>9} {'max s':>7} {'x clean':>8}")
        for loss in (0.0, 0.10):
            sim.set_loss(loss)
            for n in (1, 4, 16):
                times = []
                for r in range(repeats):
                    uid += 1
                    stops = [SegmentStop(k, np.array([10.0 * k, 200.0 - 5.0 * r, 30.0]), 0.0) for k in range(n)]
                    seg = build_segment(stops, GEO, np.zeros(3), uid=uid)
                    t0 = time.perf_counter()
                    out = await up.replace(seg)
                    times.append(time.perf_counter() - t0)
                    assert out.ok, out.errors
                med = statistics.median(times)
                base.setdefault(n, med)
                print(f"{n:5d} {len(seg.items):5d} {loss:5.0%} {med:9.3f} {max(times):7.3f} {med / base[n]:8.2f}")
        sim.set_loss(0.0)
    finally:
        await v.close()
        sim.stop()


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    asyncio.run(main(ap.parse_args().repeats))
