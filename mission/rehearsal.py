"""The closed-loop rehearsal (``revisit rehearse``): Algorithm 1 end to end in one process.

Plan the prior path on T1 (``planning.prior_path``), then fly a kinematic vehicle
(``mission.kinematics``: take-off at home, climb to the safe height, fly to each stop,
capture) with the simulated camera in the T2 world (``mission.world.realism``), run the
real perception on every frame (``perception.pipeline.ChangePerception``), feed the
tracker (``perception.track.TargetTracker``) and hand its current target to the online
planner (``planning.online.OnlinePlanner``, Algorithms 1-2). Baselines (``method`` rd2,
rd3, full; ``planning.baselines``) fly their fixed plans through the same perception.

Writes the result folder of ``shared/design/scene-bundle.md`` through ``mission.journal``
(summary.json, changes/*.ply, changes.geojson, path.geojson, frames/, log.jsonl), the
resolved configuration, the planner state (``planner_state.json``) and ``report.html``.
"""

from __future__ import annotations

import json
import shutil
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mission.config import RevisitConfig, dump_config, load_config
from mission.errors import RevisitError
from mission.flight_state import finish_target, target_arrays
from mission.kinematics import KinematicVehicle

METHODS = ("revisit", "rd2", "rd3", "full")
MARKER = "rehearsal.json"


@dataclass
class StopPlan:
    """A stop the vehicle flies to (adapter over ``PlannedView`` and baseline plans)."""

    index: int
    position: np.ndarray
    rotations: np.ndarray
    mode: str
    planned: object | None = None


def _prepare_out(out: Path) -> None:
    out = Path(out)
    if (out / "log.jsonl").exists():
        if not (out / MARKER).exists():
            raise RevisitError(f"{out} holds a flight's result folder that is not a rehearsal: pick another --out")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def _heading_of(rotation: np.ndarray) -> float:
    from planning.view import heading_tilt_of

    h, _ = heading_tilt_of(rotation)
    return float(h[0])


class _FallbackCamera:
    """Simulated camera used only while ``mission.world.realism`` is unavailable: the T2
    render at the true pose, a reported pose with GNSS / attitude noise, JPEG."""

    def __init__(self, world, camera, lighting: str, sim_cfg) -> None:
        from perception.render import Renderer

        self.r = Renderer(world, lighting=lighting)
        self.camera = camera
        self.rng = np.random.default_rng(sim_cfg.seed)
        self.sim = sim_cfg

    def capture(self, position, rotation, timestamp=0.0):
        import cv2
        from scipy.spatial.transform import Rotation

        rgb = self.r.render(self.camera, position, rotation).rgb
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
        dpos = self.rng.normal(0.0, self.sim.gnss_sigma_m, 3)
        drot = Rotation.from_rotvec(np.radians(self.rng.normal(0.0, self.sim.attitude_sigma_deg, 3))).as_matrix()
        return {"rgb": rgb, "jpeg": buf.tobytes(), "reported_position": np.asarray(position) + dpos,
                "reported_rotation": drot @ np.asarray(rotation), "true_position": np.asarray(position),
                "true_rotation": np.asarray(rotation)}


def _camera_for(bundle, cfg: RevisitConfig):
    try:
        from mission.world.realism import SimulatedCamera, get_profile
    except ImportError:
        return _FallbackCamera(bundle.t2, cfg.camera, bundle.t2_lighting, cfg.simulation)
    return SimulatedCamera(bundle.t2, cfg.camera, get_profile(cfg.simulation.realism_profile), cfg.simulation,
                           lighting=bundle.t2_lighting)


def _cap_field(cap, *names):
    for n in names:
        if isinstance(cap, dict) and n in cap:
            return cap[n]
        if hasattr(cap, n):
            return getattr(cap, n)
    raise RevisitError(f"simulated camera capture has none of {names}")


def _world_clearance(bundle, track: np.ndarray, home: np.ndarray, cfg: RevisitConfig, journal, console) -> dict | None:
    """The flown track's clearance over the T2 world (``mission.safety.track_clearance``):
    the field envelope checks every segment against T1 only, and a change can be a new tower
    under the view plane. Logged (``t2_clearance``; ``clearance_violation`` and a warning
    when under ``vehicle.min_clearance_m``); a failure here costs the figure, not the results."""
    from mission.safety import track_clearance

    try:
        wc = track_clearance(bundle.t2, track, home, cfg.vehicle.min_clearance_m)
    except Exception as exc:  # the results are written; this figure is an addition
        journal.record("t2_clearance_error", error=repr(exc))
        return None
    if wc is None:
        return None
    rec = wc.to_record()
    journal.record("t2_clearance", **rec)
    if wc.below:
        journal.record("clearance_violation", **rec)
        console.print(f"[bold red]the flown path passed {wc.min_m:.1f} m over the T2 world near "
                      f"({wc.at_enu[0]:.0f}, {wc.at_enu[1]:.0f}) ENU, under vehicle.min_clearance_m "
                      f"{wc.limit_m:g} m ({wc.below} of {wc.samples} track samples): in the field this is a "
                      f"collision risk the T1 envelope cannot see[/bold red]")
    return rec


def _demo_bundle() -> Path:
    try:
        from mission.world.synth import demo_bundle
    except ImportError:
        raise RevisitError("no SCENE_DIR given and the bundled demo scene (mission.world.synth) is not available") from None
    return Path(demo_bundle())


def rehearsal_view_plane(cfg: RevisitConfig, top_z: float, home: np.ndarray) -> tuple[RevisitConfig, dict]:
    """``(cfg, plane)``: a rehearsal flies the view plane ``planning.safe_height_m`` (paper
    Sec. 4, h), raised where it would clear the T1 scene's highest point ``top_z`` by less
    than ``vehicle.min_clearance_m`` (a site with taller towers, or whose ground lies well
    above the bundle's origin) to ``plan_cmd.clearing_plane``; ``plane`` says what was
    configured and what is flown (summary.json ``view_plane``). A raised plane must pass
    ``plan_cmd.check_envelope`` (over ``vehicle.max_altitude_m`` above home: a
    ``RevisitError``). Field commands (``plan``, ``fly``) never raise the plane: they refuse."""
    from mission.plan_cmd import check_envelope, clearing_plane

    configured = float(cfg.planning.safe_height_m)
    need = clearing_plane(cfg, top_z)
    raised = configured < need
    if raised:
        cfg = cfg.model_copy(update={"planning": cfg.planning.model_copy(update={"safe_height_m": need})})
        try:
            check_envelope(cfg, home, top_z)
        except RevisitError as exc:
            raise RevisitError(f"the scene's highest point is {top_z:.1f} m, so the {configured:g} m view plane "
                               f"was raised to {need:g} m to clear it by vehicle.min_clearance_m, but: {exc}") from None
    return cfg, {"configured_m": configured, "flown_m": float(cfg.planning.safe_height_m),
                 "scene_top_m": round(float(top_z), 2), "raised": bool(raised)}


def run_rehearsal(scene_dir: Path | None, config: Path | None, out: Path, method: str = "revisit",
                  *, options=None, max_stops: int | None = None, quiet: bool = False, report: bool = True,
                  watch: bool = False) -> dict:
    """Fly the closed loop in the rehearsal world; returns the written ``summary.json``.

    ``method``: revisit (prior path + online planner) | rd2 | rd3 (Region-Division grids)
    | full (whole-scene coverage flight). ``options``: ``planning.online.OnlineOptions``.
    ``max_stops`` bounds the flight (tests)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mission.journal import Journal
    from mission.refutation import refute_step
    from perception.pipeline import ChangePerception, FrameError, FrameInput
    from perception.track import TargetTracker
    from planning.online import OnlinePlanner
    from planning.prior_path import default_home, plan_prior_path
    from planning.scene import load_bundle

    if method not in METHODS:
        raise RevisitError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    console = Console(stderr=True, quiet=quiet)
    cfg = load_config(config)
    scene_dir = Path(scene_dir) if scene_dir is not None else _demo_bundle()
    bundle = load_bundle(scene_dir, texture_budget_mb=cfg.perception.texture_budget_mb)
    if bundle.t2 is None:
        raise RevisitError(f"{scene_dir}: a rehearsal needs the T2 world (t2 in scene.yaml)")
    out = Path(out)
    home = np.asarray(cfg.vehicle.home_enu, dtype=np.float64) if cfg.vehicle.home_enu is not None else default_home(bundle.t1)
    cfg, plane = rehearsal_view_plane(cfg, float(bundle.t1.vertices[:, 2].max()), home)
    _prepare_out(out)
    (out / MARKER).write_text(json.dumps({"scene": str(scene_dir), "method": method}))
    dump_config(cfg, out / "config.resolved.yaml")
    journal = Journal(out)
    journal.record("start", scene=bundle.name, method=method, scene_dir=str(scene_dir), labels=bundle.t1.label_shares())
    if bundle.label_warning:
        console.print(f"[yellow]{bundle.label_warning}[/yellow]")
        journal.record("label_warning", warning=bundle.label_warning)
    for note in bundle.texture_notes:  # planning.texture_budget: the scene's textures did not fit
        console.print(f"[yellow]textures {note}[/yellow]")
        journal.record("textures_reduced", note=note)
    if plane["raised"]:
        console.print(f"[yellow]planning.safe_height_m {plane['configured_m']:g} m clears the scene's highest point "
                      f"({plane['scene_top_m']:.1f} m) by less than vehicle.min_clearance_m: this rehearsal flies "
                      f"at {plane['flown_m']:g} m[/yellow]")
        journal.record("view_plane", **plane)
    P, cam, rig = cfg.planning, cfg.camera, cfg.rig
    ground_z = float(np.percentile(bundle.t1.vertices[:, 2], 5))

    # ---------------------------------------------------------------- plan
    t0 = time.perf_counter()
    planner = None
    prior_path = None
    plan_stops: list[StopPlan] = []
    with console.status(f"planning ({method}) on {bundle.name} ..."):
        if method == "revisit":
            # views stay inside the geofence: the padding margin is clipped to its margin
            pad = cfg.view_pad_limit
            prior_path = plan_prior_path(bundle.t1, P, cam, rig, home=home, pad_limit=pad)
            opts = cfg.planner_options(options)
            planner = OnlinePlanner(prior_path, bundle.t1.raycasting_scene(), P, cam, rig, opts, start=home)
            prior_views = int(len(prior_path.views))
        else:
            from planning.baselines import coverage_flight, region_division

            bxy = bundle.extent_xy
            plan = coverage_flight(bxy, cam, rig, P.safe_height_m, ground_z, double_grid=False) if method == "full" \
                else region_division(bxy, cam, rig, P.safe_height_m, ground_z, int(method[2]))
            plan_stops = [StopPlan(i, plan.positions[i], plan.rotations[i], method) for i in range(plan.n_stops)]
            prior_views = plan.n_views
    prior_time = time.perf_counter() - t0
    journal.record("plan", method=method, prior_views=prior_views, seconds=round(prior_time, 3),
                   stops=(int(prior_path.stop_positions.shape[0]) if prior_path is not None else len(plan_stops)))
    console.print(f"[bold]{method}[/]: {prior_views} planned views, planning {prior_time:.1f} s")

    # ---------------------------------------------------------------- fly
    # watch: publish on the config's bus so `revisit console` can follow the rehearsal
    from mission.rehearsal_feed import RehearsalFeed

    feed = RehearsalFeed(cfg.bus, warn=console.print) if watch else None
    if feed is not None and feed.enabled:
        console.print(f"console feed on {cfg.bus.listen or cfg.bus.connect}: run `revisit console --config ...` to watch")
        feed.site(Path(bundle.root))
        feed.plan(prior_path.stop_positions if prior_path is not None else np.array([sp_.position for sp_ in plan_stops]))
    perception = ChangePerception(bundle.t1, cam, cfg.perception, t1_lighting=bundle.t1_lighting)
    tracker = TargetTracker.from_config(P.phi, cfg.perception)
    simcam = _camera_for(bundle, cfg)
    vehicle = KinematicVehicle(cfg.vehicle, home)
    if cfg.simulation.vehicle_pose == "mavlink":  # the hold as a MAVLink vehicle reports it (see SimulationConfig)
        from mission.sitl.emulator import reported_hold_enu

        def held(p):
            return reported_hold_enu(bundle.geo, home, p)
    else:
        def held(p):
            return p
    vehicle.take_off(P.safe_height_m)
    frame_times: list[float] = []
    views_flown = 0
    stops_flown = 0
    view_id = 0
    flown_stops: list[dict] = []
    est_total = (int(prior_path.stop_positions.shape[0]) if prior_path is not None else len(plan_stops)) or 1

    def next_stop(i: int) -> StopPlan | None:
        if planner is None:
            return plan_stops[i] if i < len(plan_stops) else None
        pv = planner.next_view()
        for ev in planner.pop_events():
            _target_done(ev)
        if pv is None:
            return None
        return StopPlan(i, pv.position, pv.rotations, pv.mode, pv)

    def _target_done(ev) -> None:
        finish_target(ev, tracker, planner, journal.record)
        if feed is not None:
            feed.event(f"target {ev.target_id} explored ({ev.reason})", kind="decision")

    progress = Progress(TextColumn("[bold blue]{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total} stops"),
                        TextColumn("{task.fields[info]}"), TimeElapsedColumn(), console=console, transient=False)
    aborted: str | None = None  # why the flight ended early (the results are written all the same)
    frame_faults = 0
    with progress:
        task = progress.add_task(f"{method} flight", total=est_total, info="")
        i = 0
        try:
            while True:
                if max_stops is not None and i >= max_stops:
                    journal.record("stop_limit", max_stops=max_stops)
                    break
                sp = next_stop(i)
                if sp is None:
                    break
                rots = np.asarray(sp.rotations).reshape(-1, 3, 3)
                vehicle.fly_to(sp.position, _heading_of(rots[0]))
                clusters_all = []
                for k, rot in enumerate(rots):
                    if k > 0 and rig.kind == "gimbal":
                        vehicle.turn_to(_heading_of(rot))
                    if k == 0 or rig.kind == "gimbal":
                        vehicle.capture()
                    cap = simcam.capture(held(sp.position), rot, vehicle.time_s)
                    rgb = _cap_field(cap, "rgb", "image")
                    jpeg = _cap_field(cap, "jpeg")
                    rpos = np.asarray(_cap_field(cap, "reported_position", "position"), dtype=np.float64)
                    rrot = np.asarray(_cap_field(cap, "reported_rotation", "rotation"), dtype=np.float64)
                    tf = time.perf_counter()
                    try:
                        res = perception.process(FrameInput(view_id, rgb, rpos, rrot, vehicle.time_s))
                    except FrameError as exc:
                        journal.record("frame_error", view_id=view_id, error=str(exc))
                        res = None
                    except Exception as exc:  # a fault on one frame must not end the flight
                        frame_faults += 1
                        journal.record("frame_error", view_id=view_id, error=repr(exc),
                                       traceback=traceback.format_exc(limit=12))
                        if frame_faults == 1:
                            console.print(f"[yellow]perception failed on view {view_id} ({exc!r}); the flight goes on, "
                                          f"every such frame is in log.jsonl (frame_error)[/yellow]")
                        res = None
                    frame_times.append(time.perf_counter() - tf)
                    meta = {"stop": sp.index, "mode": sp.mode, "reported_position": rpos, "reported_rotation": rrot,
                            "true_position": sp.position, "true_rotation": rot, "flight_time_s": vehicle.time_s}
                    if res is not None:
                        meta.update({"refined_position": res.refined_position, "refined_rotation": res.refined_rotation,
                                     "stats": {k2: v for k2, v in res.stats.items() if isinstance(v, (int, float, str, bool))},
                                     "timings": res.timings, "clusters": len(res.clusters)})
                        clusters_all.extend(res.clusters)
                    journal.write_frame(view_id, views_flown, jpeg, meta, None if res is None else res.diff_mask)
                    if feed is not None:
                        feed.frame(view_id, views_flown, jpeg, sp.position, rot, cam, None,
                                   None if res is None else res.diff_mask, meta.get("stats", {}))
                    tracker.update(res.clusters if res is not None else [], sp.position)
                    view_id += 1
                    views_flown += 1
                stops_flown += 1
                target = tracker.current
                rec = {"stop": sp.index, "mode": sp.mode, "position_enu": [round(float(c), 2) for c in sp.position],
                       "views": int(len(rots)), "clusters": len(clusters_all), "target": None if target is None else int(target.id),
                       "queue": len(tracker.queue), "flight_time_s": round(vehicle.time_s, 2)}
                if planner is not None:
                    events = planner.observe(sp.planned, target_arrays(target))
                    rec["nbv_ms"] = round(planner.step_times[-1] * 1000.0, 2)
                    rec["planned"] = sp.planned.to_record()
                    journal.record("view", **rec)
                    for ev in events:
                        _target_done(ev)
                    for ev in refute_step(tracker, planner, perception, cfg.perception, journal.record):
                        _target_done(ev)
                else:
                    journal.record("view", **rec)
                flown_stops.append(rec)
                if feed is not None:
                    feed.stop(sp.position, _heading_of(rots[0]), i, progress.tasks[0].total)
                    if target is not None and (not feed.decisions or not feed.decisions[-1].startswith(f"stop {i}:")):
                        feed.decisions.append(f"stop {i}: {sp.mode}, target {int(target.id)}")
                    feed.state([], target, tracker.done + tracker.queue,
                               {"perception_frame": float(np.mean(frame_times)) if frame_times else 0.0,
                                "nbv_step": float(rec.get("nbv_ms") or 0.0) / 1000.0})
                i += 1
                if i > progress.tasks[0].total:
                    progress.update(task, total=i + 1)
                progress.update(task, advance=1, info=f"views {views_flown}  targets {len(tracker.done) + (tracker.current is not None) + len(tracker.queue)}")
        except KeyboardInterrupt:  # the operator stopped it: keep what was flown
            aborted = "interrupted by the operator"
            journal.record("rehearsal_aborted", reason=aborted, stop=i)
        except Exception as exc:  # a fault in planning or tracking: land, keep the results, then say so
            aborted = f"{type(exc).__name__}: {exc}"
            journal.record("rehearsal_error", stop=i, error=repr(exc), traceback=traceback.format_exc(limit=12))
    vehicle.return_home()
    if feed is not None:
        feed.stop(home, 0.0, i, i, state="landed")
        feed.close()

    # ---------------------------------------------------------------- results
    from perception.track import confirmation_log, reported_targets

    try:
        targets = reported_targets(tracker, cfg.perception, perception)
        journal.record("confirmation", areas=confirmation_log(tracker))
    except Exception as exc:  # the areas as tracked, unconfirmed, rather than no result at all
        targets = [t for t in tracker.done + ([tracker.current] if tracker.current is not None else []) + tracker.queue
                   if getattr(t, "hull_vertices", None) is not None and len(t.hull_vertices) >= 4]
        journal.record("confirmation_error", error=repr(exc), traceback=traceback.format_exc(limit=12),
                       reported="tracked areas, unconfirmed")
    hulls = [(t.hull_vertices, t.hull_faces) for t in targets]
    records = journal.write_hulls(hulls, bundle.geo, properties=[t.properties() for t in targets])
    track = vehicle.track_array
    length = journal.write_path(track[:, 1:], bundle.geo, record=True)
    clearance = _world_clearance(bundle, track[:, 1:], home, cfg, journal, console)
    nbv = planner.step_times if planner is not None else []
    summary = {
        "scene": bundle.name,
        "method": method,
        "views_flown": int(views_flown),
        "stops_flown": int(stops_flown),
        "path_length_m": round(float(length), 2),
        "flight_time_s": round(float(vehicle.time_s), 2),
        "prior_views": int(prior_views),
        "changes": [r.summary_entry() for r in records],
        "timing_s": {"prior_planning": round(prior_time, 4),
                     "nbv_step_mean": round(float(np.mean(nbv)), 5) if nbv else 0.0,
                     "nbv_step_max": round(float(np.max(nbv)), 5) if nbv else 0.0,
                     "perception_frame_mean": round(float(np.mean(frame_times)), 4) if frame_times else 0.0},
        "rig": rig.kind,
        "home_enu": [round(float(c), 3) for c in home],
        "view_plane": plane,
    }
    if clearance is not None:
        summary["t2_clearance"] = clearance
    if aborted is not None:
        summary["aborted"] = {"reason": aborted, "at_stop": int(i)}
    if frame_faults:
        summary["frame_faults"] = int(frame_faults)
    if planner is not None:
        summary["planner"] = {"modes": planner.mode_counts, "explored": [{k: v for k, v in e.items() if k != "hull"} for e in planner.explored],
                              "prior_seen_fraction": round(planner.prior_seen_fraction, 4),
                              "prior_seen_fraction_all": round(planner.prior_seen_fraction_all, 4),
                              "prior_path_length_m": round(float(prior_path.length), 2),
                              "prior_stops": int(prior_path.stop_positions.shape[0])}
        (out / "planner_state.json").write_text(json.dumps(planner.to_dict()))
    summary = journal.write_summary(summary)
    plan_xy = prior_path.stop_positions if prior_path is not None else np.array([s.position for s in plan_stops]).reshape(-1, 3)
    journal.record("end", views_flown=views_flown, path_length_m=round(float(length), 2))
    journal.close()
    if report:
        from mission.report import write_report

        try:
            write_report(out, bundle, summary, plan_positions=plan_xy, home=home, track=track[:, 1:],
                         stops=flown_stops, hulls=hulls, properties=[t.properties() for t in targets])
        except Exception as exc:  # the figures are a view of the results, which are written
            console.print(f"[yellow]the HTML report could not be written ({exc!r}); the results are in {out}[/yellow]")
    if aborted == "interrupted by the operator":
        console.print(f"[yellow]interrupted at stop {i}[/]: {views_flown} views, {len(records)} changes so far -> {out}")
        raise KeyboardInterrupt
    if aborted is not None:
        raise RevisitError(f"the rehearsal stopped at stop {i} after an error ({aborted}); what it had flown and "
                           f"found is in {out} (summary.json 'aborted', the traceback in log.jsonl)")
    console.print(f"[green]done[/]: {views_flown} views, {length:.0f} m, {vehicle.time_s:.0f} s flight, "
                  f"{len(records)} changes -> {out}")
    return summary
