"""Benchmark of the Zenoh bus and the journal on loopback (issue 6, 'Zenoh protocol' and
'Nothing lost').

Prints, for full-size camera frames (1280 x 960 JPEG, quality 90):
- capture round trip: ``Bus.request_capture`` -> camera node queryable -> reply with the
  frame, median and 95th percentile, against a bare zenoh ``get`` of the same bytes measured
  in the same run (the ratio is the cost of the schemas and the asyncio bridge);
- telemetry: messages per second through ``publish_telemetry`` -> ``subscribe``;
- journal: ``Journal.record`` (fsync per record) and ``write_frame`` per call, against
  a plain unsynced ``write`` of the same lines.

    .venv/bin/python benchmarks/bench_bus.py [--n 50]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mission.bus import (Bus, CaptureRequest, Frame, FrameMeta, Intrinsics, PoseAtExposure, PoseHint,  # noqa: E402
                         encode_jpeg, free_tcp_port, loopback_config)
from mission.journal import Journal  # noqa: E402
from planning.config import CameraConfig  # noqa: E402


def _image() -> np.ndarray:
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    import cv2

    return cv2.resize(base, (1280, 960), interpolation=cv2.INTER_CUBIC)


def _pct(a: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(a) * 1000.0, q))


async def bench_capture(n: int) -> None:
    port = free_tcp_port()
    cam = Bus(loopback_config(port, listen=True))
    ground = Bus(loopback_config(port, listen=False))
    await ground.wait_connected()
    jpeg = encode_jpeg(_image(), 90)
    intr = Intrinsics.from_camera(CameraConfig())
    pose = PoseAtExposure.from_arrays(np.zeros(3), np.diag([1.0, -1.0, -1.0]))

    def handler(req: CaptureRequest) -> Frame:
        return Frame(jpeg, FrameMeta(view_id=req.view_id, seq=req.seq, timestamp=time.time(), pose=pose, intrinsics=intr))

    cam.serve_captures(handler)
    raw_key = cam.keys.key("bench/raw")
    rq = cam.session.declare_queryable(raw_key, lambda q: (q.reply(raw_key, jpeg), q.drop()))
    await asyncio.sleep(0.3)
    t_bus, t_raw = [], []
    for i in range(n):
        t0 = time.perf_counter()
        f = await ground.request_capture(CaptureRequest(view_id=i, seq=i + 1, pose_hint=PoseHint(position_enu=(0, 0, 100))),
                                         timeout=5.0, retries=0, republish=False)
        t_bus.append(time.perf_counter() - t0)
        assert f is not None and len(f.jpeg) == len(jpeg)
        t0 = time.perf_counter()
        got = [r.ok.payload.to_bytes() for r in ground.session.get(raw_key, timeout=5.0)]
        t_raw.append(time.perf_counter() - t0)
        assert got and len(got[0]) == len(jpeg)
    print(f"frame: {len(jpeg) / 1e3:.0f} kB JPEG 1280x960")
    print(f"capture round trip (Bus.request_capture): median {_pct(t_bus, 50):.2f} ms, p95 {_pct(t_bus, 95):.2f} ms")
    print(f"bare zenoh get, same bytes:               median {_pct(t_raw, 50):.2f} ms, p95 {_pct(t_raw, 95):.2f} ms")
    print(f"ratio Bus / bare get (median): {np.median(t_bus) / np.median(t_raw):.2f}")

    got: list = []
    ground.subscribe("telemetry", got.append)
    await asyncio.sleep(0.2)
    m = 2000
    t0 = time.perf_counter()
    for k in range(m):
        cam.publish_telemetry(state="flying", position_enu=(k, 0, 100), battery_pct=80.0)
    while len(got) < m and time.perf_counter() - t0 < 10:
        await asyncio.sleep(0.01)
    dt = time.perf_counter() - t0
    print(f"telemetry: {len(got)}/{m} delivered, {len(got) / dt:.0f} msg/s through publish -> subscribe (asyncio)")
    rq.undeclare()
    ground.close()
    cam.close()


def bench_journal(n: int) -> None:
    with tempfile.TemporaryDirectory() as d:
        j = Journal(Path(d) / "out")
        t0 = time.perf_counter()
        for i in range(n):
            j.record("view", view_id=i, pending=list(range(10)), position=[1.0, 2.0, 3.0])
        t_rec = (time.perf_counter() - t0) / n
        jpeg = encode_jpeg(_image(), 90)
        mask = np.zeros((960, 1280), bool)
        render = _image()
        t0 = time.perf_counter()
        for i in range(max(5, n // 10)):
            j.write_frame(i, i, jpeg, {"pose": {"position_enu": [0, 0, 100]}}, diff_mask=mask, t1_render=render)
        t_frame = (time.perf_counter() - t0) / max(5, n // 10)
        j.close()
        p = Path(d) / "plain.jsonl"
        t0 = time.perf_counter()
        with open(p, "w") as fh:
            for i in range(n):
                fh.write('{"t":1.0,"kind":"view","view_id":%d}\n' % i)
        t_plain = (time.perf_counter() - t0) / n
    print(f"journal record (flush + fsync): {t_rec * 1e3:.3f} ms; unsynced write {t_plain * 1e6:.1f} us "
          f"(ratio {t_rec / max(t_plain, 1e-9):.0f}x)")
    print(f"journal write_frame (JPEG + mask PNG + T1 JPEG + sidecar, atomic): {t_frame * 1e3:.1f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=50)
    args = ap.parse_args()
    asyncio.run(bench_capture(args.n))
    bench_journal(args.n)


if __name__ == "__main__":
    main()
