"""Benchmark of perception (paper Sec. 5) on rehearsal cities with the realism profile.

For every ground-truth change of a synthetic city, fly a small grid of views around it
(120 m above the ground, nadir, 20 m apart; one unscored capture a grid step before the
grid plays the previous stop of a flight, ``--no-lead-in`` starts cold), capture with ``mission.world.realism``
(default profile: another sun, blur, noise, JPEG, reported pose off by ~1 m / 0.5 deg),
run ``ChangePerception`` + ``TargetTracker`` and measure

- per-frame mask precision / recall / F1 against ground truth: pixels whose label or
  depth (> 1.5 m) differs between T1 and T2 renders at the true pose, on a ray through a
  ground-truth change volume (the perception notes' definition); water, sky, vehicles
  and boats are 'don't care' (at the detection scale). The same figures against the raw
  difference (every pixel whose label or depth differs: T1's 0.3 m reconstruction jitter
  at every building edge, tree growth, T2-only roof details) are printed as 'raw GT';
- per-change hull volume IoU of the best-matching target against the ground-truth hull;
- time per frame split into render, matching, geometry, extraction (detection +
  extraction; the simulated capture itself is not counted).

Usage: ``.venv/bin/python benchmarks/bench_perception.py [--size 300] [--seeds 3]
[--profile default] [--width 1280 --height 960]``. Prints a table; the targets are
mask F1 >= 0.7, hull IoU >= 0.7 added / >= 0.5 removed, <= 1.0 s per 1-MP frame.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from rich.console import Console  # noqa: E402
from rich.table import Table  # noqa: E402

from mission.config import SimulationConfig  # noqa: E402
from mission.world.realism import SimulatedCamera, get_profile  # noqa: E402
from perception.detect import dont_care_mask  # noqa: E402
from perception.pipeline import ChangePerception, FrameInput  # noqa: E402
from perception.render import Renderer  # noqa: E402
from perception.track import TargetTracker, hull_iou  # noqa: E402
from planning.config import CameraConfig  # noqa: E402
from planning.scene import load_bundle  # noqa: E402
from planning.view import rotation_from_heading_tilt  # noqa: E402


def change_volume_scene(changes):
    """open3d ray-casting scene of the ground-truth change volumes (closed hull meshes)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    for ch in changes:
        scene.add_triangles(o3d.core.Tensor(np.asarray(ch.vertices, np.float32)),
                            o3d.core.Tensor(np.asarray(ch.faces, np.uint32)))
    return scene


def ground_truth_mask(r1, r2, pos, rot, camera, scale, volumes=None):
    """``(gt, raw, dont)``: ``raw`` = pixels whose label or depth (> 1.5 m) differs between
    the T1 and T2 renders at the true pose; ``gt`` = those of them on a ray through a
    ground-truth change volume (the perception notes' definition: the 0.3 m reconstruction
    jitter of T1 at every building edge, tree growth and T2-only roof details are not
    changes); ``dont`` = water, sky, vehicles, boats."""
    a = r1.render(camera, pos, rot, scale=scale, with_rgb=False)
    b = r2.render(camera, pos, rot, scale=scale, with_rgb=False)
    da = np.where(np.isfinite(a.depth), a.depth, 1e5)
    db = np.where(np.isfinite(b.depth), b.depth, 1e5)
    raw = (np.abs(da - db) > 1.5) | (a.label != b.label)
    dont = dont_care_mask(a.label) | dont_care_mask(b.label)
    gt = raw
    if volumes is not None:
        import open3d as o3d

        _, rays = r1.rays(camera, pos, rot, scale=scale)
        hit = volumes.cast_rays(o3d.core.Tensor(rays.reshape(-1, 6)))["t_hit"].numpy().reshape(rays.shape[:2])
        gt = raw & np.isfinite(hit)
    return gt & ~dont, raw & ~dont, dont


def views_around(centre: np.ndarray, ground_z: float, height: float, spacing: float, tilt: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """A serpentine 3 x 2 grid of nadir views over ``centre``, optionally the four
    oblique views at the middle row."""
    out = []
    for j, dy in enumerate((-0.75 * spacing, 0.75 * spacing)):
        xs = (-spacing, 0.0, spacing) if j == 0 else (spacing, 0.0, -spacing)
        for dx in xs:
            p = np.array([centre[0] + dx, centre[1] + dy, ground_z + height])
            out.append((p, rotation_from_heading_tilt(0.0, 0.0)[0]))
    if tilt > 0:
        for heading, off in ((0.0, (0, -1)), (90.0, (-1, 0)), (180.0, (0, 1)), (270.0, (1, 0))):
            d = height * np.tan(np.radians(tilt))
            p = np.array([centre[0] + off[0] * d, centre[1] + off[1] * d, ground_z + height])
            out.append((p, rotation_from_heading_tilt(heading, tilt)[0]))
    return out


def run_city(bundle_dir: Path, camera: CameraConfig, profile: str, height: float, spacing: float, tilt: float,
             console: Console, params=None, lead_in: bool = True) -> dict:
    bundle = load_bundle(bundle_dir)
    sim = SimulationConfig(realism_profile=profile)
    cam_sim = SimulatedCamera(bundle.t2, camera, get_profile(profile), sim)
    t0 = time.perf_counter()
    cp = ChangePerception(bundle.t1, camera, params, t1_lighting=bundle.t1_lighting)
    init_s = time.perf_counter() - t0
    r1 = cp.renderer
    r2 = Renderer(bundle.t2, "none")
    scale = cp.scale
    volumes = change_volume_scene(bundle.changes)
    frames, changes = [], []
    for ch in bundle.changes:
        centre = ch.vertices.mean(axis=0)
        gz = float(cp.ground.height(centre[None])[0])
        tracker = TargetTracker(phi=0.3)
        views = views_around(centre, gz, height, spacing, tilt)
        if lead_in:  # the capture before the grid, as in a flight (scored: no)
            p0, r0 = views[0]
            views = [(p0 + (p0 - views[1][0]), r0, False)] + [(p, r, True) for p, r in views]
        else:
            views = [(p, r, True) for p, r in views]
        for pos, rot, scored in views:
            cap = cam_sim.capture(pos, rot)
            res = cp.process(FrameInput(cap.index, cap.rgb, cap.reported_position, cap.reported_rotation, cap.timestamp))
            tracker.update(res.clusters, pos)
            if not scored:
                continue
            gt, raw, dont = ground_truth_mask(r1, r2, pos, rot, camera, scale, volumes)
            import cv2

            pred = cv2.resize(res.diff_mask.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            geo = cv2.resize(res.geometry_mask.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            app = cv2.resize(res.appearance_mask.astype(np.uint8), gt.shape[::-1], interpolation=cv2.INTER_NEAREST) > 0
            rec = {"gt": int(gt.sum()), "raw_gt": int(raw.sum()), "area": gt.size,
                   "what": bundle.manifest["changes"][len(changes)].get("what", ch.kind)}
            for name, m in (("fused", pred), ("geometry", geo), ("appearance", app)):
                m = m & ~dont
                rec[name] = (int((m & gt).sum()), int(m.sum()))
                rec["raw_" + name] = (int((m & raw).sum()), int(m.sum()))
            rec["timings"] = res.timings
            rec["pos_err"] = float(np.linalg.norm(res.refined_position - pos))
            rec["rep_err"] = float(np.linalg.norm(cap.reported_position - pos))
            rec["aligned"] = bool(res.stats.get("aligned"))
            frames.append(rec)
        targets = ([tracker.current] if tracker.current else []) + tracker.queue
        truth = ch.vertices
        false = sum(1 for t in targets if max(hull_iou(t.points, c.vertices) for c in bundle.changes) < 0.1)
        ious = [hull_iou(t.points, truth) for t in targets]
        best = int(np.argmax(ious)) if ious else -1
        what = bundle.manifest["changes"][len(changes)].get("what", ch.kind)
        changes.append({"id": ch.id, "kind": ch.kind, "what": what, "iou": ious[best] if ious else 0.0,
                        "target_kind": targets[best].kind if ious else "-", "targets": len(targets), "false": false,
                        "gt_volume": ch.volume, "volume": targets[best].volume if ious else 0.0})
        console.print(f"  {ch.id} {what:9s} IoU {changes[-1]['iou']:.2f}  targets {len(targets)} (false {false})")
    return {"frames": frames, "changes": changes, "init_s": init_s}


def prf(tp, pred, gt):
    p = tp / pred if pred else (1.0 if gt == 0 else 0.0)
    r = tp / gt if gt else 1.0
    f = 2 * p * r / (p + r) if p + r else 0.0
    return p, r, f


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", type=float, default=300.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[3])
    ap.add_argument("--changes", type=int, default=5)
    ap.add_argument("--profile", default="default")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=960)
    ap.add_argument("--altitude", type=float, default=120.0)
    ap.add_argument("--spacing", type=float, default=20.0)
    ap.add_argument("--tilt", type=float, default=0.0, help="add four oblique views at this tilt (0 = none)")
    ap.add_argument("--no-lead-in", action="store_true",
                    help="start each change's grid cold (its first capture has no earlier partner); by default one "
                         "unscored capture a grid step before it precedes it, as the previous stop does in a flight")
    ap.add_argument("--cache", type=Path, default=ROOT / "out" / "bench")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                    help="override perception.config.DetectionParams fields, e.g. ncc_threshold=0.5")
    args = ap.parse_args()
    console = Console()
    camera = CameraConfig(width=args.width, height=args.height)
    from dataclasses import fields as dc_fields

    from perception.config import DetectionParams

    params = DetectionParams()
    types = {f.name: type(getattr(params, f.name)) for f in dc_fields(DetectionParams)}
    for kv in args.set:
        key, _, value = kv.partition("=")
        if key not in types:
            raise SystemExit(f"--set {kv}: no DetectionParams field {key!r}")
        cast = types[key]
        setattr(params, key, (value.lower() in ("1", "true", "yes")) if cast is bool else (value if cast is type(None) else cast(value)))
    from mission.world.synth import synth_bundle

    all_frames, all_changes = [], []
    for seed in args.seeds:
        d = args.cache / f"city{int(args.size)}-s{seed}-c{args.changes}"
        if not (d / "scene.yaml").is_file():
            console.print(f"generating {d} ...")
            synth_bundle(d, size=args.size, n_changes=args.changes, seed=seed, quiet=True)
        console.print(f"[bold]{d.name}[/] profile {args.profile}, {args.width}x{args.height}")
        out = run_city(d, camera, args.profile, args.altitude, args.spacing, args.tilt, console, params,
                       lead_in=not args.no_lead_in)
        all_frames += out["frames"]
        all_changes += out["changes"]

    t = Table(title="per-frame masks (frames with ground-truth change; 'aligned': frames with an overlapping earlier "
                    "capture). GT: label/depth differs on a ray through a change volume; 'raw GT': label/depth differs")
    for c in ("cue", "ground truth", "precision", "recall", "F1 mean", "F1 mean (aligned)", "F1 pooled"):
        t.add_column(c)
    for gt_name, pre in (("GT", ""), ("raw GT", "raw_")):
        gk = pre + "gt"
        with_gt = [f for f in all_frames if f[gk] > 0.002 * f["area"]]
        for cue in ("fused", "geometry", "appearance"):
            ck = pre + cue
            f1s = [prf(f[ck][0], f[ck][1], f[gk])[2] for f in with_gt]
            f1a = [prf(f[ck][0], f[ck][1], f[gk])[2] for f in with_gt if f["aligned"]]
            tp = sum(f[ck][0] for f in all_frames)
            pr = sum(f[ck][1] for f in all_frames)
            g = sum(f[gk] for f in all_frames)
            p, r, f1 = prf(tp, pr, g)
            t.add_row(cue, gt_name, f"{p:.2f}", f"{r:.2f}", f"{np.mean(f1s):.2f}" if f1s else "-",
                      f"{np.mean(f1a):.2f}" if f1a else "-", f"{f1:.2f}")
    console.print(t)
    whats = sorted({f["what"] for f in all_frames})
    console.print("fused mask F1 mean by change (GT): " + ", ".join(
        f"{w} {np.mean([prf(*f['fused'], f['gt'])[2] for f in all_frames if f['what'] == w and f['gt'] > 0.002 * f['area']] or [0]):.2f}"
        for w in whats))
    t = Table(title="per-change hull volume IoU")
    for c in ("change", "kind", "what", "IoU", "target kind", "targets", "false", "GT m3", "hull m3"):
        t.add_column(c)
    for c in all_changes:
        t.add_row(c["id"], c["kind"], c["what"], f"{c['iou']:.2f}", c["target_kind"], str(c["targets"]), str(c["false"]),
                  f"{c['gt_volume']:.0f}", f"{c['volume']:.0f}")
    console.print(t)
    for kind in ("added", "removed", "modified"):
        v = [c["iou"] for c in all_changes if c["kind"] == kind]
        if v:
            console.print(f"mean IoU {kind}: {np.mean(v):.2f} over {len(v)}")
    keys = ("render", "matching", "geometry", "extraction", "total")
    tm = {k: np.mean([f["timings"].get(k, 0.0) for f in all_frames]) for k in keys}
    console.print("time per frame (s): " + ", ".join(f"{k} {tm[k]:.3f}" for k in keys)
                  + f"  (max total {max(f['timings']['total'] for f in all_frames):.2f}, {len(all_frames)} frames)")
    import os

    console.print(f"load average during the run (1/5/15 min): {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    al = [f for f in all_frames if f["aligned"]]
    console.print(f"pose: aligned {len(al)}/{len(all_frames)}; position error reported {np.median([f['rep_err'] for f in all_frames]):.2f} m"
                  f" -> refined {np.median([f['pos_err'] for f in al]) if al else float('nan'):.2f} m (median)")


if __name__ == "__main__":
    main()
