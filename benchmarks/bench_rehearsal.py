"""Benchmark of the online planner, the closed-loop rehearsal and the baselines.

Prints one table: scene, method, detected/GT, mean IoU, views, path length, flight time,
prior planning time, mean NBV step time -- and the targets of issue 5 as ratios measured in
the same run:

- >= 95 % of ground-truth changes detected with mean IoU >= 0.7 (rehearsal rows);
- views <= half of RD-eps/3; path length <= RD-eps/2;
- mean next-best-view step <= 50 ms on the 0.8 km^2 city;
- update flight (change detection + reconstruction over the detected hulls) >= 50 %
  shorter than full re-exploration (a reconstruction flight over the whole scene, Table 3).

Rows:
- ``oracle``: the online planner with ground-truth changes revealed as soon as a flown view
  sees them (an ideal perception; isolates planning: views, path, NBV step time; runs on the
  0.8 km^2 city in seconds);
- ``revisit`` / ``rd2`` / ``rd3``: the full rehearsal (simulated camera, real perception,
  evaluation against ground truth) on the demo scene;
- ``full``: the whole-scene reconstruction flight (planned, not flown: its length and views).

``--quick``: oracle rows on demo + city and planned baselines only (no perception), a few
minutes on 2 cores. Without it the rehearsal rows are flown too (tens of minutes).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def city_bundle() -> Path:
    """The ~0.8 km^2 rehearsal city (900 x 900 m, 12 changes), generated once and cached."""
    from mission.world.synth import synth_bundle

    out = ROOT / "out" / "scenes" / "city-900"
    if not (out / "scene.yaml").is_file():
        synth_bundle(out, size=900.0, n_changes=12, seed=7, name="city-900m", quiet=True)
    return out


def cached_prior_path(bundle, cfg, home):
    """The prior path (and its planning time), cached under out/bench/cache per scene and
    planning / camera / rig configuration."""
    import hashlib
    import json
    import pickle

    from planning.prior_path import plan_prior_path

    key = json.dumps([bundle.name, str(bundle.root), cfg.planning.model_dump(mode="json"), cfg.camera.model_dump(mode="json"),
                      cfg.rig.model_dump(mode="json"), cfg.vehicle.geofence_margin_m, list(map(float, home))], sort_keys=True)
    path = ROOT / "out" / "bench" / "cache" / f"prior-{hashlib.sha1(key.encode()).hexdigest()[:16]}.pkl"
    if path.is_file():
        return pickle.loads(path.read_bytes())
    t0 = time.perf_counter()
    prior = plan_prior_path(bundle.t1, cfg.planning, cfg.camera, cfg.rig, home=home, pad_limit=cfg.vehicle.geofence_margin_m)
    dt = time.perf_counter() - t0
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps((prior, dt)))
    return prior, dt


def oracle_run(bundle, cfg, options=None, label="oracle") -> dict:
    """Fly the online planner with ground truth revealed by visibility (ideal perception)."""
    from mission.kinematics import KinematicVehicle
    from planning.online import OnlinePlanner, TargetArrays
    from planning.prior_path import default_home
    from planning.sample import sample_hull
    from planning.visibility import VisibilityParams, visibility_pairs
    from planning.view import ViewSet

    P, cam, rig = cfg.planning, cfg.camera, cfg.rig
    home = default_home(bundle.t1)
    path, prior_time = cached_prior_path(bundle, cfg, home)
    options = cfg.planner_options(options)
    planner = OnlinePlanner(path, bundle.t1.raycasting_scene(), P, cam, rig, options, start=home)
    params = VisibilityParams.from_config(P)
    gts = [c for c in bundle.changes]
    gt_samples = [sample_hull(c.vertices, 4.0) for c in gts]
    detected: set[int] = set()
    queue: list[int] = []
    current: int | None = None
    done: set[int] = set()
    vehicle = KinematicVehicle(cfg.vehicle, home)
    vehicle.take_off(P.safe_height_m)
    views = 0
    while True:
        v = planner.next_view()
        for _ev in planner.pop_events():
            if current is not None:
                done.add(current)
            current = queue.pop(0) if queue else None
            planner.set_target(None if current is None else TargetArrays(gts[current].vertices, gts[current].vertices, current))
        if v is None:
            break
        vehicle.fly_to(v.position)
        vehicle.capture()
        views += v.n_views
        vs = ViewSet(np.repeat(v.position[None], v.n_views, 0), v.rotations, v.orientation, np.zeros(v.n_views), np.zeros(v.n_views))
        for i, s in enumerate(gt_samples):
            if i in detected or len(s) == 0:
                continue
            si, _ = visibility_pairs(s.points + s.normals, s.normals, vs, cam, params, None)
            if len(np.unique(si)) >= max(10, 0.05 * len(s)):
                detected.add(i)
                queue.append(i)
        if current is None and queue:
            d = [np.linalg.norm(gts[i].vertices.mean(0)[:2] - v.position[:2]) for i in queue]
            current = queue.pop(int(np.argmin(d)))
        evs = planner.observe(v, None if current is None else TargetArrays(gts[current].vertices, gts[current].vertices, current))
        if evs:
            done.add(current)
            current = None
            if queue:
                d = [np.linalg.norm(gts[i].vertices.mean(0)[:2] - v.position[:2]) for i in queue]
                current = queue.pop(int(np.argmin(d)))
            planner.set_target(None if current is None else TargetArrays(gts[current].vertices, gts[current].vertices, current))
    vehicle.return_home()
    return {"scene": bundle.name, "method": label, "detected": len(detected), "gt": len(gts), "iou": float("nan"),
            "views": views, "path_m": vehicle.distance_m, "time_s": vehicle.time_s, "prior_s": prior_time,
            "nbv_ms": 1000 * float(np.mean(planner.step_times)), "nbv_max_ms": 1000 * float(np.max(planner.step_times)),
            "prior_stops": int(len(path.stop_positions)), "explored": len(planner.explored)}


def planned_baselines(bundle, cfg) -> list[dict]:
    from planning.baselines import coverage_flight, region_division
    from planning.prior_path import default_home

    P, cam, rig = cfg.planning, cfg.camera, cfg.rig
    home = default_home(bundle.t1)
    ground = float(np.percentile(bundle.t1.vertices[:, 2], 5))
    rows = []
    for name, plan in (("rd2 (plan)", region_division(bundle.extent_xy, cam, rig, P.safe_height_m, ground, 2)),
                       ("rd3 (plan)", region_division(bundle.extent_xy, cam, rig, P.safe_height_m, ground, 3)),
                       ("full (plan)", coverage_flight(bundle.extent_xy, cam, rig, P.safe_height_m, ground))):
        rows.append({"scene": bundle.name, "method": name, "detected": None, "gt": len(bundle.changes), "iou": float("nan"),
                     "views": plan.n_views, "path_m": plan.length(home), "time_s": float("nan"), "prior_s": 0.0,
                     "nbv_ms": float("nan")})
    return rows


def rehearsal_row(scene: Path, method: str, out: Path, config: Path | None, options=None) -> dict:
    from mission.evaluate import evaluate_result
    from mission.rehearsal import run_rehearsal

    s = run_rehearsal(scene, config, out, method=method, quiet=True, options=options)
    ev = evaluate_result(out, scene)
    return {"scene": s["scene"], "method": method, "detected": ev.detected, "gt": ev.n_gt, "iou": ev.mean_iou,
            "views": s["views_flown"], "path_m": s["path_length_m"], "time_s": s["flight_time_s"],
            "prior_s": s["timing_s"]["prior_planning"], "nbv_ms": 1000 * s["timing_s"]["nbv_step_mean"], "out": out,
            "false": ev.false}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="oracle + planned baselines only (no perception)")
    ap.add_argument("--config", type=Path, default=None, help="field config (default: rehearsal.yaml)")
    ap.add_argument("--no-city", action="store_true", help="skip the 0.8 km^2 city")
    ap.add_argument("--min-unseen", type=int, default=None, help="OnlineOptions.min_unseen_samples (default: the planner's)")
    ap.add_argument("--rehearsal-scene", type=Path, default=None, help="scene of the rehearsal rows (default: the demo)")
    ap.add_argument("--methods", default="revisit,rd2,rd3", help="rehearsal rows to fly (comma separated)")
    ap.add_argument("--bridge", type=float, default=None, help="OnlineOptions.bridge_spacing_m (<= 0: off)")
    args = ap.parse_args()

    from rich.console import Console
    from rich.table import Table

    from mission.config import load_config
    from mission.world.synth import demo_bundle
    from planning.baselines import reconstruction_lengths
    from planning.prior_path import default_home
    from planning.scene import load_bundle

    from planning.online import OnlineOptions

    con = Console(width=150)
    cfg = load_config(args.config)
    opt = OnlineOptions()
    if args.min_unseen is not None:
        opt.min_unseen_samples = args.min_unseen
    if args.bridge is not None:
        opt.bridge_spacing_m = args.bridge if args.bridge > 0 else None
    scenes = [demo_bundle()] + ([] if args.no_city else [city_bundle()])
    rows: list[dict] = []
    for sd in scenes:
        b = load_bundle(sd)
        con.print(f"[bold]{b.name}[/]: oracle planner ...")
        rows.append(oracle_run(b, cfg, opt))
        # the explore-stop partner rule (docs/online.md): (0, inf) makes every recent stop a
        # partner, i.e. the paper's nearest of the top K, explore legs never bridged
        rows.append(oracle_run(b, cfg, dataclasses.replace(opt, pair_baseline_m=(0.0, 1e12)), "oracle, no partner rule"))
        if sd == scenes[0]:  # what the perception-overlap choice costs, and the paper-exact variants
            for label, change in (("oracle, no bridges", {"bridge_spacing_m": None}),
                                  ("oracle, nearest", {"prior_order": "nearest"}),
                                  ("oracle, min-unseen 50", {"min_unseen_samples": 50})):
                rows.append(oracle_run(b, cfg, dataclasses.replace(opt, **change), label))
        rows += planned_baselines(b, cfg)
    if not args.quick:
        rscene = args.rehearsal_scene or scenes[0]
        if args.rehearsal_scene is not None:
            b = load_bundle(rscene)
            rows += planned_baselines(b, cfg)
            scenes.append(rscene)
        for method in args.methods.split(","):
            con.print(f"[bold]rehearsal[/] {method} on {rscene} (real perception) ...")
            rows.append(rehearsal_row(Path(rscene), method, ROOT / "out" / "bench" / method, args.config, opt))

    t = Table(title="bench_rehearsal")
    for c in ("scene", "method", "detected/GT", "mean IoU", "views", "path m", "flight s", "prior plan s", "NBV step ms"):
        t.add_column(c, justify="right")

    def f(x, fmt):
        return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else format(x, fmt)

    for r in rows:
        det = "-" if r["detected"] is None else f"{r['detected']}/{r['gt']}"
        t.add_row(r["scene"], r["method"], det, f(r["iou"], ".3f"), str(r["views"]), f(r["path_m"], ".0f"),
                  f(r["time_s"], ".0f"), f(r["prior_s"], ".1f"), f(r["nbv_ms"], ".1f"))
    con.print(t)

    # targets, as ratios within this run
    for sd in scenes:
        b = load_bundle(sd)
        by = {r["method"]: r for r in rows if r["scene"] == b.name}
        if "revisit" not in by and "oracle" not in by:
            continue
        main_row = by.get("revisit", by.get("oracle"))
        rd2, rd3 = by["rd2 (plan)"], by["rd3 (plan)"]
        con.print(f"[bold]{b.name}[/] ({main_row['method']}): views / RD-eps/3 = {main_row['views'] / rd3['views']:.2f} "
                  f"(target <= 0.5); path / RD-eps/2 = {main_row['path_m'] / rd2['path_m']:.2f} (target <= 1.0); "
                  f"NBV step {main_row['nbv_ms']:.1f} ms (target <= 50 on the 0.8 km² city)")
        hulls = [c.vertices for c in b.changes]
        ground = float(np.percentile(b.t1.vertices[:, 2], 5))
        rec = reconstruction_lengths(hulls, b.extent_xy, cfg.camera, cfg.rig, ground, default_home(b.t1),
                                     float(b.t1.bounds[1, 2]))
        update = main_row["path_m"] + rec.hulls_length_m
        con.print(f"  update flight (CD {main_row['path_m']:.0f} m + reconstruction over {len(hulls)} hulls "
                  f"{rec.hulls_length_m:.0f} m) = {update:.0f} m vs full re-exploration {rec.scene_length_m:.0f} m: "
                  f"{100 * (1 - update / rec.scene_length_m):.0f} % shorter (target >= 50 %)")
        if "revisit" in by:
            r = by["revisit"]
            con.print(f"  detection: {r['detected']}/{r['gt']} ({100 * r['detected'] / max(1, r['gt']):.0f} %, target >= 95 %), "
                      f"mean IoU {r['iou']:.3f} (target >= 0.7), false {r['false']}")


if __name__ == "__main__":
    main()
