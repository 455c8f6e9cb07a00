"""``revisit plan SCENE_DIR --config CFG --out OUT_DIR``: the prior path of a T1 scene, exported.

Stages (with a rich progress display): load config and scene bundle, then
``planning.prior_path.plan_prior_path`` (priors, samples, candidate views, visibility,
greedy removal, tour), then the exports of ``mission.exports``. Writes into OUT_DIR:

    views.json            chosen views (ENU + WGS84, heading, tilt, stop) and the tour
    mission.plan          QGroundControl plan (mission, geofence, rally point, home)
    mission.waypoints     QGC WPL 110 (loads in pymavlink's mavwp and QGC)
    path.geojson          WGS84 LineString of the tour + one Point per view
    prior_path.png        top-down plot: samples by prior, views, tour, geofence
    config.resolved.yaml  the configuration actually used
    log.jsonl             append-only: one JSON record per stage / event
"""

from __future__ import annotations

import datetime as _dt
import json
import time
from pathlib import Path

import numpy as np

from mission.config import RevisitConfig, dump_config, load_config
from mission.errors import RevisitError
from mission.exports import mission_items, path_geojson, plot_topdown, qgc_plan, views_json, wpl_text, write_json


class _Log:
    """Append-only JSON-lines log."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __call__(self, event: str, **data) -> None:
        rec = {"t": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds"), "event": event, **data}
        with self.path.open("a") as f:
            f.write(json.dumps(rec, default=float) + "\n")


def geofence_polygon(xy: np.ndarray, margin: float) -> np.ndarray:
    """``(K, 2)`` ENU corners of the convex hull of ``xy (N, 2)`` buffered by ``margin`` m."""
    import shapely

    hull = shapely.convex_hull(shapely.multipoints(np.asarray(xy, dtype=np.float64))).buffer(margin, quad_segs=4)
    return np.asarray(hull.exterior.coords)[:-1]


def clearing_plane(cfg: RevisitConfig, top_z: float) -> float:
    """The lowest view plane (whole metres, ENU z) that clears the scene's highest point
    ``top_z`` by ``vehicle.min_clearance_m``."""
    return float(np.ceil(top_z + cfg.vehicle.min_clearance_m))


def check_envelope(cfg: RevisitConfig, home: np.ndarray, top_z: float) -> None:
    """The view plane must clear the scene by min_clearance and stay under max_altitude."""
    v, p = cfg.vehicle, cfg.planning
    rel = p.safe_height_m - float(home[2])
    if rel > v.max_altitude_m:
        raise RevisitError(f"planning.safe_height_m ({p.safe_height_m} m) is {rel:.1f} m above home, over "
                           f"vehicle.max_altitude_m ({v.max_altitude_m} m)")
    if p.safe_height_m - top_z < v.min_clearance_m:
        raise RevisitError(f"planning.safe_height_m ({p.safe_height_m} m) clears the scene's highest point "
                           f"({top_z:.1f} m) by less than vehicle.min_clearance_m ({v.min_clearance_m} m): "
                           f"set it to at least {clearing_plane(cfg, top_z):.0f} m")


def run_plan(scene_dir: Path, config: Path | None, out: Path) -> dict:
    """Plan and export the prior path of the bundle at ``scene_dir``; returns the views JSON."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from planning.prior_path import default_home, plan_prior_path
    from planning.scene import load_bundle

    cfg = load_config(config)
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RevisitError(f"{out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    log = _Log(out / "log.jsonl")
    log("plan_start", scene=str(scene_dir), config=str(config) if config else "embedded rehearsal.yaml")
    dump_config(cfg, out / "config.resolved.yaml")

    stages = ["load", "priors", "samples", "candidates", "visibility", "removal", "exports"]
    console = Console(stderr=True)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), console=console, transient=False) as progress:
        task = progress.add_task("loading scene", total=len(stages))
        t0 = time.perf_counter()
        bundle = load_bundle(scene_dir, with_t2=False, with_changes=False, with_textures=False)
        mesh = bundle.t1
        log("scene_loaded", name=bundle.name, faces=mesh.n_faces, labels=mesh.label_shares(),
            seconds=round(time.perf_counter() - t0, 3))
        if bundle.label_warning:
            console.print(f"[yellow]{bundle.label_warning}[/yellow]")
            log("label_warning", warning=bundle.label_warning)

        home = np.asarray(cfg.vehicle.home_enu, dtype=np.float64) if cfg.vehicle.home_enu is not None else default_home(mesh)
        check_envelope(cfg, home, float(mesh.bounds[1, 2]))
        fence = geofence_polygon(mesh.vertices[:, :2], cfg.vehicle.geofence_margin_m)
        progress.update(task, completed=1)

        def on_stage(name: str) -> None:
            # a sub-stage (the coverage check inside the removal) keeps the count
            progress.update(task, description=name, **({"completed": stages.index(name)} if name in stages else {}))
            log("stage", name=name)

        try:
            path = plan_prior_path(mesh, cfg.planning, cfg.camera, cfg.rig, home=home,
                                   pad_limit=cfg.view_pad_limit, on_stage=on_stage)
        except ValueError as exc:
            raise RevisitError(f"{scene_dir}: cannot plan a prior path: {exc}") from None
        log("planned", views=len(path.views), stops=len(path.stop_positions), candidates=path.candidates,
            length_m=round(path.length, 2), l_pad_m=round(path.l_pad, 2), timings_s=path.timings, stats=path.stats)

        progress.update(task, description="exports", completed=stages.index("exports"))
        items = mission_items(path.views, path.stop, path.rig, bundle.geo, path.home,
                              takeoff_alt_m=cfg.vehicle.takeoff_altitude_m, hold_s=cfg.vehicle.capture_time_s)
        doc = views_json(path, bundle.geo, bundle.name)
        write_json(out / "views.json", doc)
        write_json(out / "mission.plan", qgc_plan(items, bundle.geo, path.home, fence, cruise_speed=cfg.vehicle.cruise_speed_m_s,
                                                  hover_speed=min(5.0, cfg.vehicle.cruise_speed_m_s)))
        (out / "mission.waypoints").write_text(wpl_text(items, bundle.geo, path.home))
        write_json(out / "path.geojson", path_geojson(path.views, path.stop, path.stop_positions, path.home, bundle.geo, path.length))
        plot_topdown(path, out / "prior_path.png", fence)
        progress.update(task, description="done", completed=len(stages))
    log("plan_done", files=sorted(p.name for p in out.iterdir()), mission_items=len(items))
    console.print(f"[bold green]prior path[/]: {len(path.views)} views at {len(path.stop_positions)} stops "
                  f"(of {path.candidates} candidates), {path.length:.0f} m, planned in {path.timings['total']:.2f} s -> {out}")
    return doc
