"""``revisit fly`` end to end on the demo scene (issue 6): sitl-lite (real MAVLink over
UDP 127.0.0.1, x30) + the camera node (sim back end, reading the vehicle's pose from the
emulator's second MAVLink stream) + the controller, then ``revisit rehearse`` of the same
scene with the same configuration in this process. The result folder is complete,
waypoints were replaced mid-flight, and the rehearsal finds the same changes: the same
stops in the same order, the same hulls.

Equal inputs, equal results: the flight's camera renders T2 where the vehicle really
holds, the stop as a MAVLink mission item carries it (1e-7 deg, float32 altitude) and as
GLOBAL_POSITION_INT reports it (1e-7 deg, mm): a few millimetres from the planned stop.
The rehearsal's kinematic vehicle holds at the planned stop exactly. The T2 textures
are sampled once per pixel, so those millimetres change single pixels by up to 60 grey
levels (measured at 320 px: 7-20 % of the pixels differ by > 2), change detection is not
smooth in its input, and the two runs used to part after ~40 stops. Here the rehearsal
runs with ``simulation.vehicle_pose: mavlink``: its vehicle holds where the flight's pose
chain puts it (``mission.sitl.emulator.reported_hold_enu``), so every frame is
bit-identical and so is everything downstream.

The other difference between two runs of the same inputs used to be OR-Tools' guided local
search (``planning.tour``): it ran for a wall-clock budget, so it made more or fewer moves as
the machine was loaded (measured: 90 stops, 0.235 s, tours of 2150.3 m and 2098.6 m from the
same input), and this test gave both runs a deterministic solver. Since 2026-12-18 the
product's default search (``planning.tsp_search: descent``) is that solver: greedy descent to
a local optimum, the same tour under any load, so both runs use the product's own tours.

A reduced camera (320 x 240, same five-camera rig, full-scale feature detection), a
prior path of ``min_observers`` 10 and the rehearsal run beside the flight in its own
process keep the test at ~3 minutes on 2 cores (2026-12-24: 298 views, 3 changes, both done
in 176 s; flown one after the other with ``min_observers`` 5, as before: 468 views, 393 s).
2026-12-25, after the default perception found more at 320 px: with the third pair partner
324 s; without it (below) 268 s, 424 views, 5 changes.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from test_fly_e2e_support import check_result_folder, harness, records

ROOT = Path(__file__).resolve().parent.parent
WIDTH = 320

# ~3 min on 2 cores, more on a loaded machine; the suite's 600 s per test leaves too little margin
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    """The demo bundle (``mission.world.synth.demo_bundle``, cached in out/scenes/demo) and
    field_configs/demo.yaml at 320 px with the rehearsal's home written out."""
    from mission.world.synth import demo_bundle
    from planning.prior_path import default_home
    from planning.scene import load_bundle

    scene = Path(demo_bundle())
    c = yaml.safe_load((ROOT / "field_configs" / "demo.yaml").read_text())
    c["camera"].update(width=WIDTH, height=WIDTH * 3 // 4)
    c["perception"]["detect_scale"] = 1.0
    # the third pair partner (perception.uncovered_partner, off by default again since the
    # live flights of 2026-12-25) cost this test 324 s instead of 268 s while it was on; it
    # tests fly = rehearse, and both runs share this config. The partner itself:
    # tests/test_perception.py
    c["perception"]["uncovered_partner"] = False
    # the comparison below needs several changes to compare (it tests fly = rehearse, not
    # recall). Measured 2026-12-24 at 320 px, rehearsal alone: min_observers 5 (the old
    # setting) 468 views, 6 changes; 20 (the default) 437 views, 6 changes; 10: 298 views,
    # 3 changes, the shortest flight that still gives several
    c["planning"]["min_observers"] = 10
    # the rehearsal's take-off point, so both start from the same home (sitl-lite puts its
    # home there too: mission.sitl.emulator._home_from)
    c["vehicle"]["home_enu"] = [float(v) for v in default_home(load_bundle(scene, with_t2=False).t1)]
    # sitl-lite runs x30 while the ground station works in wall time: ~30x the hover time
    c["vehicle"]["battery_capacity_wh"] = 5000.0
    # no capture may time out on a loaded machine: a retry renders a frame the rehearsal does not
    c["bus"].update(capture_timeout_s=60.0, capture_retries=1)
    # the rehearsal's vehicle holds where sitl-lite reports the stop (1e-7 deg, float32 alt)
    c.setdefault("simulation", {})["vehicle_pose"] = "mavlink"
    cfg = tmp_path_factory.mktemp("demo") / "demo320.yaml"
    cfg.write_text(yaml.safe_dump(c, sort_keys=False))
    return scene, cfg


def _stops(out: Path) -> list[tuple[int, str]]:
    return [(r["planned"]["stop"], r["planned"]["mode"]) for r in records(out, "view")]


def _hulls(out: Path) -> list[tuple[np.ndarray, np.ndarray]]:
    from mission.evaluate import load_result_hulls

    return [(v, f) for _, v, f in load_result_hulls(out)[1]]


async def test_fly_the_demo_scene_finds_what_the_rehearsal_finds(demo, tmp_path):
    from mission.controller import fly_async
    from mission.evaluate import evaluate_result, iou_matrix, match_changes
    from mission.journal import validate_summary

    scene, cfg_path = demo
    out, out_r = tmp_path / "flight", tmp_path / "rehearsal"
    # the rehearsal needs nothing from the flight (its vehicle holds where sitl-lite's pose
    # chain puts each stop, computed from the plan), so it runs beside it in its own process:
    # the flight waits on the vehicle and the camera for part of its wall time
    code = ("import sys, mission.rehearsal as r; "
            "r.run_rehearsal(sys.argv[1], sys.argv[2], sys.argv[3], quiet=True, report=False)")
    err_log = tmp_path / "rehearsal.stderr"
    t0 = time.monotonic()
    with err_log.open("wb") as err:
        rehearse = subprocess.Popen([sys.executable, "-c", code, str(scene), str(cfg_path), str(out_r)],
                                    stdout=subprocess.DEVNULL, stderr=err)
    try:
        async with harness(scene, cfg_path, speedup=30.0, camera_mavlink=True) as h:
            s = await fly_async(scene, h.cfg, out, yes=True, quiet=True)
            check_result_folder(out, h.sim)
            sources = dict(h.node.pose_sources)
        t_fly = time.monotonic() - t0
        assert s["end_reason"] == "complete" and s["views_skipped"] == 0
        # the camera node took every pose from MAVLink, and the frames say so
        assert sources == {"mavlink": s["views_flown"]}
        assert {json.loads((out / r["meta"]).read_text())["pose_source"] for r in records(out, "frame")} == {"mavlink"}
        # waypoints replaced mid-flight: the held segment swapped while airborne, flying or holding
        assert s["uploads"]["in_flight"] >= 1 and s["uploads"]["failed_attempts"] == 0
        replaced = [d for d in records(out, "decision") if d["upload"]]
        assert replaced and any(d["moving"] for d in replaced)
        await asyncio.to_thread(rehearse.wait, timeout=900)
    finally:
        if rehearse.poll() is None:
            rehearse.kill()
            rehearse.wait()
    assert rehearse.returncode == 0, err_log.read_text(errors="replace")[-3000:]
    t_reh = time.monotonic() - t0
    r = json.loads((out_r / "summary.json").read_text())
    print(f"\ndemo at {WIDTH} px: flight {t_fly:.0f} s, rehearsal beside it {t_reh:.0f} s wall; "
          f"{s['views_flown']} views, {len(s['changes'])} changes, {s['uploads']}")
    validate_summary(r)
    for name in ("log.jsonl", "path.geojson", "changes.geojson", "config.resolved.yaml", "planner_state.json"):
        assert (out_r / name).is_file(), name
    assert len(records(out_r, "frame")) == r["views_flown"]

    # equal inputs: the first stop's frames are the same bytes
    ff = sorted(records(out, "frame"), key=lambda x: x["view_id"])[:5]
    rf = sorted(records(out_r, "frame"), key=lambda x: x["view_id"])[:5]
    assert [(out / a["image"]).read_bytes() == (out_r / b["image"]).read_bytes() for a, b in zip(ff, rf)] == [True] * 5
    # ... equal decisions: the same stops in the same order, the same planner modes
    assert _stops(out) == _stops(out_r)
    assert s["views_flown"] == r["views_flown"] and s["planner"]["modes"] == r["planner"]["modes"]
    # ... and the same changes: as many, matched one to one (volume IoU), at the same places
    assert len(s["changes"]) == len(r["changes"]) >= 2
    hf, hr = _hulls(out), _hulls(out_r)
    iou = iou_matrix(hf, hr)
    pairs = match_changes(iou, iou_min=0.999)
    assert pairs == [(k, k) for k in range(len(hf))], np.round(iou, 3)
    for a, b in zip(s["changes"], r["changes"]):
        assert np.allclose(a["centroid_enu"], b["centroid_enu"], atol=1e-3) and a["volume_m3"] == pytest.approx(b["volume_m3"])
    # ... confirmed at the end by the same captures (perception.confirm), with the same votes
    (cf,), (cr,) = records(out, "confirmation"), records(out_r, "confirmation")
    assert [(a["target_id"], a["kept"], a["voted"]) for a in cf["areas"]] == \
        [(a["target_id"], a["kept"], a["voted"]) for a in cr["areas"]]
    assert sum(a["kept"] for a in cf["areas"]) >= len(s["changes"])
    ev_f, ev_r = evaluate_result(out, scene), evaluate_result(out_r, scene)
    assert [(m.gt_id, m.change_id) for m in ev_f.matches] == [(m.gt_id, m.change_id) for m in ev_r.matches]
    assert ev_f.detected == ev_r.detected >= 1
