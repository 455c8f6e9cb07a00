"""The asyncio mission controller (``revisit fly``): Algorithm 1 on a real (or SITL) vehicle.

The real-vehicle twin of ``mission.rehearsal``: the same prior path
(``planning.prior_path``), perception (``perception.pipeline.ChangePerception``),
tracker (``perception.track.TargetTracker``) and online planner
(``planning.online.OnlinePlanner``, Algorithms 1-2), wired the same way (next_view ->
fly -> capture every view of the stop -> perception per frame -> tracker per frame ->
observe -> TargetDone events -> finish_current / set_target), so a flight of the
rehearsal world finds the changes the rehearsal finds. What differs is the I/O:

- the vehicle through ``mission.vehicle`` (MAVSDK 4), missions as rolling segments
  with the replacement transaction of ``mission.upload`` (docs/controller.md);
- frames from the camera node over Zenoh (``mission.bus``), with the autopilot's pose at
  exposure in the request, retried, skipped and logged when the camera stays silent;
- perception and the planner in a one-thread executor (``loop.run_in_executor``), so
  telemetry, operator commands and the link watch keep running;
- the safety envelope (``mission.safety``) before arming and before every upload, and
  a feasibility report (text + PNG) the operator confirms (``--yes`` skips the prompt);
- failsafes: battery below what the way home needs plus the reserve -> the current view
  is finished and the vehicle returns; link loss -> state kept, wait for the link, check
  what the vehicle holds, continue, or, when the autopilot's own failsafe took over,
  let it act and write the results; operator pause / resume / abort over Zenoh
  (``command``) and Ctrl-C (pause, then continue / abort);
- nothing lost: the result folder (``mission.journal``) is written as the flight goes,
  and each decision journals the planner's state (``OnlinePlanner.to_dict``) with the
  tracker's, so ``revisit fly --resume OUT_DIR`` rebuilds planner, tracker and the
  perception history (the last frames are fed again) and flies on from the decided stop.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import pickle
import signal
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mission.errors import RevisitError
from mission.flight_state import (finish_target, journal_columns, journal_targets, planner_states, target_arrays,
                                  tracker_from_dict, tracker_to_dict)
from mission.refutation import refute_step
from mission.upload import SegmentStop, SegmentUploader, build_segment, gimbal_pitch, yaw_error

log = logging.getLogger("revisit.controller")

MARKER = "flight.json"
PRIOR_PICKLE = "prior_path.pkl"
FLYING_MODES = ("MISSION", "HOLD")


class FlightAborted(RevisitError):
    """The flight ended early (operator abort, failsafe); results are written."""


@dataclass
class FlyOptions:
    """Controller choices (docs/controller.md)."""

    lookahead_stops: int = 3              #: stops of the prior path after the next one in a segment
    pipeline: bool = False                #: release a stop before the decision (fly on towards the
    #: segment's next stop while perception runs; saves the decision time, but flies towards a
    #: stop the planner may not pick)
    arrival_tolerance_m: float = 1.0      #: capture when this close to the stop
    yaw_tolerance_deg: float = 3.0
    settle_s: float = 0.2                 #: hold still this long (wall) before the capture ...
    settle_m: float = 0.1                 #: ... moving at most this much,
    settle_yaw_deg: float = 0.5           #: ... turning at most this much,
    level_tolerance_deg: float = 3.0      #: ... with roll and pitch within this
    connect_timeout_s: float = 20.0
    call_timeout_s: float = 5.0
    link_loss_timeout_s: float = 30.0     #: wait this long for a lost link before giving up
    leg_timeout_s: float = 180.0          #: wall seconds to reach a stop before the view is given up
    landing_timeout_s: float = 300.0
    telemetry_hz: float = 4.0
    max_stops: int | None = None          #: bound the flight (tests)
    capture_timeout_s: float | None = None  #: default: bus.capture_timeout_s
    capture_retries: int | None = None      #: default: bus.capture_retries
    planner_options: Any = None           #: planning.online.OnlineOptions


# --------------------------------------------------------------------------- controller


@dataclass
class _Stop:
    """The planner's decision being flown: a ``PlannedView`` and its segment stop."""

    planned: Any
    seg: SegmentStop


@dataclass
class FlightState:
    view_id: int = 0
    seq: int = 0
    views_flown: int = 0
    stops_flown: int = 0
    skipped: int = 0
    frame_times: list[float] = field(default_factory=list)
    track: list[list[float]] = field(default_factory=list)      # ENU, this session
    old_track: list[list[list[float]]] = field(default_factory=list)  # earlier sessions (resume)
    recent_frames: list[dict] = field(default_factory=list)     # frame records fed to perception
    flight_wall_s: float = 0.0


class MissionController:
    """One flight (or the resumption of one). ``await run()`` returns the summary."""

    def __init__(self, cfg, bundle, scene_dir: Path, out: Path, *, resume: bool = False, yes: bool = False,
                 options: FlyOptions | None = None, quiet: bool = False) -> None:
        from rich.console import Console

        self.cfg = cfg
        self.bundle = bundle
        self.scene_dir = Path(scene_dir)
        self.out = Path(out)
        self.resume = resume
        self.yes = yes
        self.opt = options or FlyOptions()
        self.console = Console(stderr=True, quiet=quiet)
        self.fs = FlightState()
        self.vehicle = None
        self.bus = None
        self.uploader: SegmentUploader | None = None
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="revisit-core")
        self.paused = asyncio.Event()
        self.abort_reason: str | None = None
        self.return_reason: str | None = None
        self.autopilot_failsafe: str | None = None
        self.status = "idle"
        self._seg_uid = 0
        self._tasks: list[asyncio.Task] = []
        self._takeoff_wall: float | None = None
        self._sigint = 0
        self.home = None
        self._jlock = threading.RLock()
        self._journalled_targets: set[str] = set()  #: digests of the tracker's targets in the log (``journal_targets``)
        self._last_state: dict | None = None  #: the append-only columns as last journalled (``journal_columns``)
        self._track_mark = 0
        self._resyncing = False
        self.current: _Stop | None = None

    # ------------------------------------------------------------------ journal + bus
    def record(self, kind: str, *, publish: bool = True, **fields: Any) -> dict:
        """Journal a record (thread-safe: the core thread journals too) and mirror it on
        the bus ``events`` topic."""
        with self._jlock:
            rec = self.journal.record(kind, **fields)
        if publish and self.bus is not None and kind not in ("planner_state", "frame"):
            try:
                small = {k: v for k, v in rec.items() if k not in ("t", "kind") and len(json.dumps(v)) < 2000}
                self.bus.publish_event(f"{kind}", kind=kind, level="warning" if kind in _WARN_KINDS else "info", **small)
            except Exception as exc:  # the bus is best effort; the journal is the record
                log.debug("event not published: %s", exc)
        return rec

    def _say(self, text: str) -> None:
        self.console.print(text)

    async def _core(self, fn, *args):
        """Run CPU work (perception, planner) off the event loop, in order."""
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    # ------------------------------------------------------------------ geometry
    def enu_of_state(self, s) -> np.ndarray:
        return self.bundle.geo.geodetic2enu(np.array([[s.lat_deg, s.lon_deg, s.abs_alt_m]]))[0]

    def _seg_stop(self, pv) -> SegmentStop:
        """Segment stop of a ``PlannedView``: yaw 0 for the five-camera rig (its cameras
        face the compass directions of ``planning.view.ORIENTATIONS``), the view's heading
        and a gimbal item for the gimbal rig."""
        from planning.view import heading_tilt_of

        rots = np.asarray(pv.rotations).reshape(-1, 3, 3)
        if self.cfg.rig.kind == "gimbal":
            h, t = heading_tilt_of(rots[0])
            return SegmentStop(int(pv.stop), np.asarray(pv.position, float), float(h[0]), gimbal_pitch(float(t[0])), pv.mode)
        return SegmentStop(int(pv.stop), np.asarray(pv.position, float), 0.0, None, pv.mode)

    def _prior_seg_stop(self, s: int) -> SegmentStop:
        from planning.online import PlannedView

        p = self.planner
        pv = PlannedView(s, p.stop_pos[s], p.stop_rot[s], p.stop_ori[s], p.stop_src[s], str(p.stop_src[s]))
        return self._seg_stop(pv)

    def _continuation(self, after: int) -> list[SegmentStop]:
        """The plan ahead of stop ``after``: the bridge captures and the goal of the leg
        the planner is on, then its pending prior stops, in order (the prior path)."""
        p = self.planner
        leg = list(getattr(p, "_leg", []) or [])
        goal = getattr(p, "_leg_goal", None)
        ids = leg + ([goal] if goal is not None else []) + list(p.pending)
        out: list[int] = []
        for s in ids:
            if s != after and s not in p.visited_set and s not in p.erased and s not in out:
                out.append(int(s))
        return [self._prior_seg_stop(s) for s in out[: self.opt.lookahead_stops]]

    # ------------------------------------------------------------------ vehicle helpers
    async def _vcall(self, what: str, fn, *args, attempts: int = 3, **kw):
        """A vehicle call that survives a lost link: on failure wait for the link, retry."""
        from mission.vehicle import UploadRejected, VehicleError

        last = None
        for _ in range(attempts):
            try:
                return await fn(*args, **kw)
            except UploadRejected:
                raise
            except VehicleError as exc:
                last = exc
                self.record("vehicle_call_failed", call=what, error=str(exc))
                await self._link_watch()
        raise last

    async def _link_watch(self) -> None:
        """If the link is down: keep state, wait for it, then resynchronise."""
        v = self.vehicle
        if v.state().connected:
            return
        self.record("link_lost", status=self.status)
        self._say("[yellow]link lost[/]: state kept, waiting for the vehicle")
        try:
            await v.wait_connected(self.opt.link_loss_timeout_s)
        except Exception:
            self.record("link_not_regained", waited_s=self.opt.link_loss_timeout_s)
            raise FlightAborted(f"the link did not come back within {self.opt.link_loss_timeout_s:g} s; "
                                "the autopilot's failsafe acts; resume with revisit fly --resume") from None
        await asyncio.sleep(0.5)
        self.record("link_regained", flight_mode=v.state().flight_mode, mission_current=v.state().mission_current)
        self._say("[green]link regained[/]")
        await self._resync()

    async def _resync(self) -> None:
        """After a link loss: does the vehicle still hold the active segment?"""
        from mission.mission_items import same_mission
        from mission.vehicle import VehicleError

        s = self.vehicle.state()
        self._check_autopilot_mode(s)
        seg = self.uploader.active if self.uploader else None
        if seg is None:
            return
        try:
            held = await self.vehicle.download_mission()
        except VehicleError as exc:
            self.record("resync_failed", error=str(exc))
            return
        same = same_mission(held, seg.items)
        self.record("resync", holds_active_segment=same, segment=seg.uid, mission_current=s.mission_current)
        if not same and getattr(self, "current", None) is not None and not self._resyncing:
            # the vehicle lost or changed its mission: give it the current decision again
            self._resyncing = True
            try:
                cur = self.current.seg
                await self.uploader.replace(self._segment([cur] + self._continuation(cur.stop)))
            finally:
                self._resyncing = False

    def _check_autopilot_mode(self, s) -> None:
        if self.autopilot_failsafe is None and self.status in ("flying",) and s.flight_mode in ("RETURN_TO_LAUNCH", "LAND"):
            self.autopilot_failsafe = s.flight_mode
            self.record("autopilot_failsafe", flight_mode=s.flight_mode, battery_pct=s.battery_pct)
            self._say(f"[yellow]the autopilot switched to {s.flight_mode}[/]: letting its failsafe act")

    # ------------------------------------------------------------------ background tasks
    async def _telemetry_task(self) -> None:
        period = 1.0 / self.opt.telemetry_hz
        last_track = None
        while True:
            await asyncio.sleep(period)
            try:
                self._telemetry_once(last_track)
            except Exception as exc:  # never let the telemetry task die
                log.debug("telemetry step failed: %s", exc)
            last_track = np.asarray(self.fs.track[-1]) if self.fs.track else None

    def _telemetry_once(self, last_track) -> None:
        """Track the flown path, watch the autopilot's mode, publish ``telemetry``."""
        from mission.bus import Telemetry

        s = self.vehicle.state()
        if not s.has_position:
            return
        p = self.enu_of_state(s)
        if s.in_air and (last_track is None or np.linalg.norm(p - last_track) > 0.5):
            self.fs.track.append([round(float(c), 3) for c in p])
        self._check_autopilot_mode(s)
        if self.bus is not None:
            try:
                fix = {0: "no_gps", 1: "no_fix", 2: "2d", 3: "3d", 4: "dgps", 5: "rtk_float", 6: "rtk_fixed"}.get(s.gps_fix)
                self.bus.publish_telemetry(Telemetry(state=self.status, armed=s.armed, in_air=s.in_air,
                                                     flight_mode=s.flight_mode, position_enu=tuple(map(float, p)),
                                                     lla=(s.lat_deg, s.lon_deg, s.abs_alt_m), heading_deg=s.yaw_deg,
                                                     battery_pct=s.battery_pct, battery_v=s.battery_v, gnss_fix=fix,
                                                     gnss_sats=s.satellites, link_quality=1.0 if s.connected else 0.0,
                                                     mission_index=s.mission_current, mission_count=s.mission_total))
            except Exception as exc:
                log.debug("telemetry not published: %s", exc)

    async def _on_command(self, cmd):
        from mission.bus import CommandAck

        token = self.cfg.console.token
        if token is not None and cmd.token != token:
            return CommandAck(id=cmd.id, command=cmd.command, accepted=False, state=self.status, message="bad token")
        ok, msg = await self.operator(cmd.command, source=cmd.source)
        return CommandAck(id=cmd.id, command=cmd.command, accepted=ok, state=self.status, message=msg)

    async def operator(self, command: str, source: str = "cli") -> tuple[bool, str]:
        """pause | resume | abort | start (resume) from the console, the bus or Ctrl-C."""
        self.record("command", command=command, source=source, status=self.status)
        try:
            if command == "pause":
                if self.status != "flying":
                    return False, f"not flying ({self.status})"
                self.paused.set()
                await self._vcall("pause_mission", self.vehicle.pause_mission)
                self.status_set("paused")
                return True, "holding position"
            if command in ("resume", "start"):
                if not self.paused.is_set():
                    return False, "not paused"
                self.paused.clear()
                await self._vcall("start_mission", self.vehicle.start_mission)
                self.status_set("flying")
                return True, "mission resumed"
            if command == "abort":
                self.abort_reason = f"operator abort ({source})"
                self.paused.clear()
                return True, "returning to launch"
        except Exception as exc:
            return False, str(exc)
        return False, f"unknown command {command!r}"

    def status_set(self, status: str) -> None:
        self.status = status

    def _install_sigint(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            loop.add_signal_handler(signal.SIGINT, self._on_sigint)
        except (NotImplementedError, RuntimeError, ValueError):  # not the main thread (tests)
            pass

    def _on_sigint(self) -> None:
        """Ctrl-C: pause and ask continue / abort (a terminal); abort at once without a
        terminal, or on a second Ctrl-C while the question is open."""
        self._sigint += 1
        self.record("ctrl_c", count=self._sigint, status=self.status, interactive=_interactive())
        if self._sigint > 1 or not _interactive():
            self.abort_reason = "Ctrl-C"
            self.paused.clear()
            return
        self._tasks.append(asyncio.ensure_future(self._sigint_prompt()))

    async def _sigint_prompt(self) -> None:
        paused = False
        if self.status == "flying":
            paused, _ = await self.operator("pause", source="ctrl-c")
        what = "paused" if paused else self.status
        answer = await _ask(f"{what}: [c]ontinue or [a]bort (return and land)? ")
        self._sigint = 0
        if answer.strip().lower().startswith("a"):
            await self.operator("abort", source="ctrl-c")
        elif self.paused.is_set():
            await self.operator("resume", source="ctrl-c")

    # ------------------------------------------------------------------ setup
    async def _plan(self):
        from planning.prior_path import plan_prior_path

        P, cam, rig = self.cfg.planning, self.cfg.camera, self.cfg.rig
        pkl = self.out / PRIOR_PICKLE
        if self.resume:
            if not pkl.is_file():
                raise RevisitError(f"{self.out}: no {PRIOR_PICKLE}; this folder cannot be resumed")
            with open(pkl, "rb") as fh:
                return pickle.load(fh), 0.0
        t0 = time.perf_counter()
        with self.console.status(f"planning the prior path on {self.bundle.name} ..."):
            # views stay inside the geofence: the padding is limited to its margin
            path = await self._core(lambda: plan_prior_path(self.bundle.t1, P, cam, rig, home=self.home,
                                                            pad_limit=self.cfg.view_pad_limit))
        dt = time.perf_counter() - t0
        from mission.journal import atomic_write_bytes

        atomic_write_bytes(pkl, pickle.dumps(path))
        return path, dt

    def _planner_options(self):
        """``planning.online.OnlineOptions`` as ``revisit rehearse`` builds them: the real-time
        views' padding is limited to the geofence margin (``RevisitConfig.view_pad_limit``),
        so the flight plans the views the rehearsal plans, all inside the fence."""
        return self.cfg.planner_options(self.opt.planner_options)

    def _restore(self) -> dict | None:
        """Planner, tracker and counters from the last ``planner_state`` record of the log."""
        from mission.journal import replay
        from planning.online import OnlinePlanner

        records = list(replay(self.out))
        states = planner_states(records)
        frames = [r for r in records if r["kind"] == "frame"]
        views = [r for r in records if r["kind"] == "view"]
        tracks = [r for r in records if r["kind"] == "track"]
        if not states:
            raise RevisitError(f"{self.out}: the log holds no planner state yet; start a new flight instead")
        st = states[-1]
        if st.get("decision") is None:
            raise RevisitError(f"{self.out}: the journalled flight has flown its whole plan; nothing to resume")
        P, cam, rig = self.cfg.planning, self.cfg.camera, self.cfg.rig
        self.planner = OnlinePlanner.from_dict(st["planner"], self.prior, self.bundle.t1.raycasting_scene(), P, cam, rig,
                                               self._planner_options())
        self.planner.step_times = list(st.get("step_times", []))
        self._journalled_targets = {r["digest"] for r in records if r["kind"] == "target"}
        self._last_state = {k: st[k] for k in ("planner", "step_times", "frame_times") if k in st}
        self.tracker = tracker_from_dict(st["tracker"])
        c = st["counters"]
        self.fs.views_flown, self.fs.stops_flown, self.fs.skipped = c["views_flown"], c["stops_flown"], c.get("skipped", 0)
        self.fs.frame_times = list(st.get("frame_times", []))
        self.fs.flight_wall_s = float(c.get("flight_wall_s", 0.0))
        used_views = max([r["view_id"] for r in frames] + [c["view_id"] - 1]) + 1
        used_seq = max([r["seq"] for r in frames] + [c["seq"] - 1]) + 1
        self.fs.view_id, self.fs.seq = used_views, used_seq
        old = [p for r in tracks for p in r.get("points", [])]
        self.fs.old_track = [old] if old else []
        fed = [fid for v in views for fid in v.get("frame_files", [])]
        self.fs.recent_frames = [{"meta": m} for m in fed[-self.cfg.perception.recent_views:]]
        orphans = [r["view_id"] for r in frames if r["view_id"] >= c["view_id"]]
        self.record("resume", from_record=len(records), decision=st.get("decision"), orphan_frames=orphans,
                    explored=len(self.planner.explored), pending=len(self.planner.pending),
                    visited=len(self.planner.visited), tracker_done=len(self.tracker.done))
        return st.get("decision")

    def _warm_perception(self) -> None:
        """Feed the last journalled frames to perception again (its recent-view history)."""
        from perception.pipeline import FrameError, FrameInput

        n = 0
        for fr in self.fs.recent_frames:
            meta_path = self.out / fr["meta"]
            try:
                meta = json.loads(meta_path.read_text())
                jpeg = (self.out / meta["files"]["image"]).read_bytes()
                pose = meta["pose_at_exposure"]
                self.perception.process(FrameInput.from_jpeg(int(meta["view_id"]), jpeg, pose["position_enu"],
                                                             pose["rotation_cam2world"], 0.0))
                n += 1
            except (OSError, KeyError, ValueError, FrameError) as exc:
                log.warning("could not re-feed %s: %s", meta_path, exc)
        self.record("perception_warmed", frames=n)

    def _planned_from_decision(self, d: dict):
        from planning.online import PlannedView

        p = self.planner
        s = int(d["stop"])
        return PlannedView(s, p.stop_pos[s].copy(), p.stop_rot[s].copy(), p.stop_ori[s].copy(), p.stop_src[s], d["mode"],
                           d.get("target_id"), d.get("gain"))

    # ------------------------------------------------------------------ run
    async def run(self) -> dict:
        from mission.bus import Bus, SiteInfo
        from mission.config import dump_config
        from mission.journal import Journal
        from mission.vehicle import Vehicle

        out = self.out
        if self.resume:
            if not (out / MARKER).is_file():
                raise RevisitError(f"{out}: not a flight result folder (no {MARKER}); nothing to resume")
        elif (out / "log.jsonl").exists() and (out / "log.jsonl").stat().st_size > 0:
            raise RevisitError(f"{out} already holds a flight's log: pick another --out, or resume it with --resume {out}")
        out.mkdir(parents=True, exist_ok=True)
        self.journal = Journal(out, resume=self.resume)
        if not self.resume:
            (out / MARKER).write_text(json.dumps({"scene": str(self.scene_dir), "config": self.cfg.name}))
            dump_config(self.cfg, out / "config.resolved.yaml")
        self.record("start" if not self.resume else "resume_start", scene=self.bundle.name, scene_dir=str(self.scene_dir),
                    url=self.cfg.vehicle.connection_url, rig=self.cfg.rig.kind, publish=False)
        for note in self.bundle.texture_notes:  # planning.texture_budget: T1's textures did not fit
            self.record("textures_reduced", note=note, publish=False)
        try:
            self.bus = Bus(self.cfg.bus)
        except Exception as exc:
            self.journal.close()
            raise RevisitError(f"cannot open the Zenoh bus: {exc}") from None
        self.bus.on_command(self._on_command)
        self._install_sigint()
        if not await self.bus.wait_connected(5.0):
            self.record("bus_alone", publish=False, note="no camera node or console on the bus yet")
        try:
            self.status_set("connecting")
            url = self.cfg.vehicle.connection_url
            with self.console.status(f"connecting to {url} ..."):
                self.vehicle = await Vehicle.connect(url, timeout=self.opt.connect_timeout_s,
                                                     call_timeout_s=self.opt.call_timeout_s)
                s = await self.vehicle.wait_healthy(self.opt.connect_timeout_s)
            self.uploader = SegmentUploader(self.vehicle, lambda kind, **kw: self.record(kind, **kw),
                                            before_attempt=self._link_watch)
            self._tasks.append(asyncio.create_task(self._telemetry_task(), name="telemetry"))
            self._set_home(s)
            self.bus.publish_site(SiteInfo(name=self.bundle.name, bounds_enu=tuple(map(float, self.bundle.extent_xy.ravel())),
                                           origin={"lat": self.bundle.geo.lat, "lon": self.bundle.geo.lon,
                                                   "alt": self.bundle.geo.alt}, home_enu=tuple(map(float, self.home))))
            return await self._fly()
        finally:
            for t in self._tasks:
                t.cancel()
            await asyncio.gather(*self._tasks, return_exceptions=True)
            if self.vehicle is not None:
                await self.vehicle.close()
            if self.bus is not None:
                self.bus.close()
            self.pool.shutdown(wait=True)
            if not self.journal.closed:
                self.journal.close()

    def _set_home(self, s) -> None:
        home_v = self.bundle.geo.geodetic2enu(np.array([[s.home_lat_deg, s.home_lon_deg, s.home_abs_alt_m]]))[0]
        cfg_home = self.cfg.vehicle.home_enu
        if cfg_home is not None:
            ch = np.asarray(cfg_home, float)
            if np.linalg.norm(ch[:2] - home_v[:2]) <= 5.0:
                home_v = ch
            else:
                self.record("home_mismatch", vehicle_home_enu=home_v.round(2), config_home_enu=ch)
        self.home = np.asarray(home_v, float)
        self.record("home", home_enu=self.home.round(3), lat=s.home_lat_deg, lon=s.home_lon_deg, alt=s.home_abs_alt_m)

    async def _fly(self) -> dict:
        from mission.safety import Envelope, check_route, fence_fits
        from perception.pipeline import ChangePerception
        from perception.track import TargetTracker
        from planning.online import OnlinePlanner

        cfg = self.cfg
        self.prior, prior_time = await self._plan()
        self.prior_time = prior_time
        self.perception = ChangePerception(self.bundle.t1, cfg.camera, cfg.perception, t1_lighting=self.bundle.t1_lighting)
        decision = None
        if self.resume:
            decision = await self._core(self._restore)
            await self._core(self._warm_perception)
            nxt = self._planned_from_decision(decision)
        else:
            self.planner = OnlinePlanner(self.prior, self.bundle.t1.raycasting_scene(), cfg.planning, cfg.camera, cfg.rig,
                                         self._planner_options(), start=self.home)
            self.tracker = TargetTracker.from_config(cfg.planning.phi, cfg.perception)
            self.record("plan", prior_views=int(len(self.prior.views)), stops=int(self.prior.stop_positions.shape[0]),
                        seconds=round(prior_time, 3), length_m=round(float(self.prior.length), 2))
            nxt = await self._core(self._next_view)
        self.env = Envelope.from_config(self.bundle.t1, cfg.vehicle, self.home)
        s = self.vehicle.state()
        # ---------------------------------------------------------- pre-flight
        self.status_set("preflight")
        if nxt is None:
            self.record("nothing_to_fly")
            return await self._finish(landed_already=not s.in_air)
        if self.resume:
            route = np.array([nxt.position] + [st.position for st in self._continuation(nxt.stop)])
        else:
            route = np.vstack([np.asarray(nxt.position)[None],
                               self.prior.stop_positions[[k for k in self.planner.pending if k != nxt.stop]].reshape(-1, 3)])
        start = self.enu_of_state(s) if s.in_air else self.home
        rep = check_route(self.env, route, start=start, battery_pct=s.battery_pct, captures=len(route),
                          what="pre-flight: the prior path" if not self.resume else "resume: the next stop",
                          start_is_airborne=s.in_air)
        pre = [fence_fits(self.env)]
        pre.append(_check("GNSS 3D fix", s.gps_fix >= 3 and s.satellites >= 6, f"fix {s.gps_fix}, {s.satellites} satellites"))
        pre.append(_check("global position and home", s.global_position_ok and s.home_position_ok,
                          f"global {s.global_position_ok}, home {s.home_position_ok}"))
        pre.append(_check("battery", s.battery_pct > cfg.vehicle.battery_reserve_pct,
                          f"{s.battery_pct:.0f}% (reserve {cfg.vehicle.battery_reserve_pct:.0f}%)"))
        rep.checks[:0] = pre
        # energy: the first segment (what the vehicle will hold) must be flyable with the way
        # home and the reserve; the whole path is an estimate (battery swaps + --resume)
        first = np.array([nxt.position] + [st.position for st in self._continuation(nxt.stop)])
        seg_rep = check_route(self.env, first, start=start, battery_pct=s.battery_pct, captures=len(first),
                              start_is_airborne=s.in_air)
        whole = rep.needed_pct - self.env.reserve_pct
        usable = max(1e-6, 100.0 - self.env.reserve_pct)
        rep.checks = [c for c in rep.checks if not c.name.startswith("battery for")] + [
            seg_rep.checks[-1],
            _check("whole prior path energy (info)", True,
                   f"about {whole:.0f}% of a battery: {max(0, math.ceil(whole / usable) - 1)} battery swap(s) "
                   "(land, swap, revisit fly --resume)")]
        rep.needed_pct = seg_rep.needed_pct
        (self.out / "feasibility.txt").write_text(rep.text() + "\n")
        await self._core(rep.write_png, self.out / "feasibility.png")
        self.record("preflight", **rep.to_record(), report="feasibility.txt", png="feasibility.png")
        self._say(rep.text())
        if not rep.ok:
            self.status_set("refused")
            if s.in_air:  # a resumed flight that cannot go on: bring the vehicle home
                self.return_reason = "not feasible"
                await self._finish()
            else:
                self.record("end", reason="not feasible")
            raise RevisitError("the mission is outside the safety envelope (see feasibility.txt / feasibility.png):\n"
                               + "\n".join(f"  {c.name}: {c.detail}" for c in rep.failures()))
        if not self.yes:
            await self._confirm()
        if self.abort_reason and not s.in_air:  # Ctrl-C or an abort before take-off: nothing is flown
            self.record("flight_aborted", reason=self.abort_reason, before="take-off")
            return await self._finish(landed_already=True)
        # ---------------------------------------------------------- fence, first segment, take-off
        fence_lla = self.bundle.geo.enu2geodetic(np.column_stack([self.env.fence_xy, np.zeros(len(self.env.fence_xy))]))
        await self._vcall("upload_geofence", self.vehicle.upload_geofence, [(float(a), float(b)) for a, b, _ in fence_lla],
                          max_alt_m=cfg.vehicle.max_altitude_m)
        self.record("geofence", vertices=len(fence_lla), max_alt_m=cfg.vehicle.max_altitude_m)
        # PX4 climbs about 1 m above its return altitude, keeps it across restarts, and an RTL
        # above the fence ceiling trips the fence failsafe (HOLD in the air): stay 3 m under it
        cruise_rel = min(float(nxt.position[2] - self.home[2]), float(cfg.vehicle.max_altitude_m) - 3.0)
        await self._vcall("set_return_altitude", self.vehicle.set_return_altitude, cruise_rel)
        self.current = _Stop(nxt, self._seg_stop(nxt))
        on_ground = not s.in_air
        seg = self._segment([self.current.seg] + self._continuation(nxt.stop), climb=on_ground)
        ok = await self._upload(seg, in_flight=not on_ground)
        if not ok:
            raise RevisitError("the first segment could not be uploaded; nothing was flown")
        try:
            if on_ground:
                self.status_set("takeoff")
                await self._vcall("arm", self.vehicle.arm)
                await self._vcall("takeoff", self.vehicle.takeoff, cfg.vehicle.takeoff_altitude_m)
                await self.vehicle.wait_for(lambda st: st.in_air and st.rel_alt_m > cfg.vehicle.takeoff_altitude_m - 1.0,
                                            120, "take-off")
                self.record("takeoff", rel_alt_m=round(self.vehicle.state().rel_alt_m, 2))
            self._takeoff_wall = time.monotonic()
            await self._vcall("start_mission", self.vehicle.start_mission)
            self.status_set("flying")
            self.record("mission_started", segment=seg.uid)
            # ------------------------------------------------------ the loop
            await self._loop()
        except FlightAborted as exc:
            self.record("flight_aborted", reason=str(exc))
            self._say(f"[yellow]{exc}[/]")
        except Exception as exc:  # a controller fault: bring the vehicle home, keep the results
            self.abort_reason = f"controller error: {exc}"
            self.record("controller_error", error=repr(exc))
            await self._finish()
            raise RevisitError(f"the flight was ended (return to launch) after an error: {exc}") from exc
        return await self._finish()

    async def _confirm(self) -> None:
        if not _interactive():
            raise RevisitError("take-off needs the operator's confirmation: run in a terminal, or pass --yes")
        answer = await _ask("Take off and fly this mission? [y/N] ")
        if answer.strip().lower() not in ("y", "yes"):
            self.record("end", reason="operator declined take-off")
            raise RevisitError("take-off declined by the operator")
        self.record("confirmed", by="operator")

    def _segment(self, stops: list[SegmentStop], climb: bool = False):
        self._seg_uid += 1
        return build_segment(stops, self.bundle.geo, self.home, uid=self._seg_uid,
                             climb_to=float(stops[0].position[2]) if climb else None)

    async def _upload(self, seg, *, in_flight: bool) -> bool:
        """Envelope check, then the transaction; True when the vehicle flies ``seg``."""
        from mission.safety import check_route
        from mission.vehicle import VehicleError

        s = self.vehicle.state()
        start = self.enu_of_state(s) if s.in_air else self.home
        rep = check_route(self.env, seg.waypoints, start=start, battery_pct=s.battery_pct, captures=len(seg.stops),
                          what=f"segment {seg.uid}", labels=[f"stop {st.stop}" for st in seg.stops],
                          start_is_airborne=s.in_air)
        geometry_ok = all(c.ok for c in rep.checks if not c.name.startswith("battery"))
        if not geometry_ok:
            self.record("segment_refused", segment=seg.uid, **rep.to_record())
            raise RevisitError(f"segment {seg.uid} is outside the safety envelope:\n{rep.text()}")
        if not rep.ok:  # battery only: fly the segment's first stop and return
            self.record("battery_short", segment=seg.uid, needed_pct=round(rep.needed_pct, 2), battery_pct=s.battery_pct)
        for _ in range(3):
            try:
                out = await self.uploader.replace(seg, in_flight=in_flight)
            except VehicleError as exc:
                self.record("switch_failed", segment=seg.uid, error=str(exc))
                await self._link_watch()
                continue
            if out.ok:
                return True
            await self._link_watch()
        return False

    def _next_view(self):
        """``planner.next_view`` plus the TargetDone events it raised (as in the rehearsal)."""
        pv = self.planner.next_view()
        for ev in self.planner.pop_events():
            self._target_done(ev)
        return pv

    def _target_done(self, ev) -> None:
        finish_target(ev, self.tracker, self.planner, self.record)

    # ------------------------------------------------------------------ the loop
    async def _loop(self) -> None:
        while self.current is not None:
            if self.abort_reason:
                raise FlightAborted(self.abort_reason)
            if self.autopilot_failsafe:
                raise FlightAborted(f"autopilot failsafe {self.autopilot_failsafe}")
            if self.opt.max_stops is not None and self.fs.stops_flown >= self.opt.max_stops:
                self.record("stop_limit", max_stops=self.opt.max_stops)
                self.return_reason = "stop limit"
                return
            cur = self.current
            arrived = await self._arrive(cur)
            frames = await self._capture(cur) if arrived else []
            if arrived and not frames:
                self.fs.skipped += 1
                self.record("view_skipped", stop=int(cur.planned.stop), reason="camera did not answer")
            battery_low = self._battery_low()
            if battery_low:
                self.return_reason = battery_low
            released = False
            if arrived and not battery_low and self.opt.pipeline:
                await self._release(cur)    # fly on towards the segment's next stop at once
                released = True
            nxt = await self._core(self._process_stop, cur, frames)
            self._write_progress()
            if battery_low:
                self.record("battery_return", reason=battery_low)
                self._say(f"[yellow]{battery_low}[/]: view finished, returning")
                return
            if nxt is None:
                self.record("plan_complete", stops=self.fs.stops_flown, views=self.fs.views_flown)
                return
            await self._wait_unpaused()
            self.current = _Stop(nxt, self._seg_stop(nxt))
            await self._steer(cur, self.current, released=released or not arrived)

    def _battery_low(self) -> str | None:
        s = self.vehicle.state()
        if not (s.has_position and math.isfinite(s.battery_pct)):
            return None
        need = self.env.home_reserve_pct(self.enu_of_state(s))
        if s.battery_pct < need:
            return f"battery {s.battery_pct:.1f}% below the {need:.1f}% needed to fly home with the reserve"
        return None

    async def _wait_unpaused(self) -> None:
        while self.paused.is_set() and not self.abort_reason:
            await asyncio.sleep(0.1)
        if self.abort_reason:
            raise FlightAborted(self.abort_reason)

    async def _arrive(self, cur: _Stop) -> bool:
        """Wait until the vehicle holds at ``cur``'s stop, level and turned to the yaw."""
        target = cur.seg.position
        tol = self.opt.arrival_tolerance_m
        end = time.monotonic() + self.opt.leg_timeout_s
        since = time.monotonic()
        recent: list[tuple] = []   # (wall, ENU, yaw, telemetry time) over the last settle_s
        while True:
            if self.abort_reason:
                raise FlightAborted(self.abort_reason)
            if self.autopilot_failsafe:
                raise FlightAborted(f"autopilot failsafe {self.autopilot_failsafe}")
            s = self.vehicle.state()
            if not s.connected:
                await self._link_watch()
                end = time.monotonic() + self.opt.leg_timeout_s
                continue
            if self.paused.is_set():  # the operator holds the vehicle: the leg's clock waits too
                end = time.monotonic() + self.opt.leg_timeout_s
                await asyncio.sleep(0.05)
                continue
            seg = self.uploader.active
            k = seg.position_of(cur.seg.stop) if seg is not None else None
            if s.has_position and k is not None and s.mission_current == seg.wp_index[k]:
                p = self.enu_of_state(s)
                now = time.monotonic()
                recent.append((now, p, float(s.yaw_deg), s.time_s))
                while recent and recent[0][0] < now - self.opt.settle_s:
                    recent.pop(0)
                if np.linalg.norm(p - target) <= tol and yaw_error(s.yaw_deg, cur.seg.yaw_deg) <= self.opt.yaw_tolerance_deg \
                        and self._still(s, recent, since):
                    return True
            else:
                recent.clear()
            if time.monotonic() > end:
                self.record("arrival_timeout", stop=int(cur.planned.stop), mission_current=s.mission_current)
                return False
            await asyncio.sleep(0.05)

    def _still(self, s, recent: list, since: float) -> bool:
        """The vehicle holds still: level (roll and pitch within ``level_tolerance_deg``; a
        multicopter tilts to move) and, over the last ``settle_s`` of telemetry, its position
        moved at most ``settle_m`` and its yaw at most ``settle_yaw_deg`` across at least two
        telemetry updates. A capture then sees the hold's pose, whoever reads it (this
        controller for the request's hint, the camera node from MAVLink): with sitl-lite the
        exact point of the mission item (``mission.sitl.emulator.reported_hold_enu``), not
        the last sample of the approach."""
        o = self.opt
        if time.monotonic() - since < o.settle_s or not recent or recent[0][0] > time.monotonic() - o.settle_s + 0.06:
            return False                                # not yet a whole window at the stop
        if len({r[3] for r in recent}) < 2:
            return False                                # no fresh telemetry in the window
        for a in (s.roll_deg, s.pitch_deg):
            if math.isfinite(a) and abs(a) > o.level_tolerance_deg:
                return False
        p, yaw = recent[-1][1], recent[-1][2]
        return all(np.linalg.norm(q - p) <= o.settle_m and (not math.isfinite(y) or yaw_error(y, yaw) <= o.settle_yaw_deg)
                   for _, q, y, _ in recent)

    async def _release(self, cur: _Stop) -> None:
        seg = self.uploader.active
        k = seg.position_of(cur.seg.stop)
        await self._vcall("set_current(release)", self.vehicle.set_current, seg.release_index[k])

    async def _steer(self, prev: _Stop, nxt: _Stop, released: bool) -> None:
        """Keep the vehicle's segment in line with the decision.

        The decided stop is the segment's next one: release the hold (if not yet) and,
        when fewer than two stops are left ahead, upload the refilled segment while the
        vehicle flies to it. Otherwise upload ``[decided stop] + prior path ahead``: the
        vehicle, holding at ``prev`` (or flying on, ``pipeline``), turns to it at once."""
        seg = self.uploader.active
        k = seg.position_of(prev.seg.stop)
        ahead = seg.stops[k + 1:] if k is not None else []
        cont = self._continuation(nxt.seg.stop)
        same = bool(ahead) and ahead[0].stop == nxt.seg.stop
        if same and not released:
            await self._release(prev)
        if same and (len(ahead) >= 2 or not cont):
            self.record("decision", stop=int(nxt.planned.stop), mode=nxt.planned.mode, upload=False, segment=seg.uid,
                        moving=True)
            return
        new = self._segment([nxt.seg] + cont)
        moving = bool(ahead) and (same or released)
        self.record("decision", stop=int(nxt.planned.stop), mode=nxt.planned.mode, upload=True, segment=new.uid,
                    replaces=seg.uid, moving=moving, vehicle_heading_to=int(ahead[0].stop) if moving else None)
        if not await self._upload(new, in_flight=True):
            raise FlightAborted("the new segment could not be uploaded after retries")

    # ------------------------------------------------------------------ capture + core
    async def _capture(self, cur: _Stop) -> list:
        """Request every view of the stop; missing ones are requested again."""
        from mission.bus import CaptureRequest, PoseHint, RigView
        from planning.view import ORIENTATIONS, heading_tilt_of, rotation_from_heading_tilt

        s = self.vehicle.state()
        pos = self.enu_of_state(s)
        dyaw = float(s.yaw_deg) - cur.seg.yaw_deg if math.isfinite(s.yaw_deg) else 0.0
        rots = np.asarray(cur.planned.rotations).reshape(-1, 3, 3)
        h, t = heading_tilt_of(rots)
        actual = rotation_from_heading_tilt(h + dyaw, t)
        ori = list(np.asarray(cur.planned.orientation).reshape(-1))
        views = []
        for k in range(len(rots)):
            name = ORIENTATIONS[int(ori[k])] if k < len(ori) and int(ori[k]) >= 0 else "free"
            hint = PoseHint(position_enu=tuple(map(float, pos)), heading_deg=float(h[k] + dyaw) % 360.0, tilt_deg=float(t[k]),
                            orientation=name, rotation_cam2world=actual[k].tolist())
            views.append(RigView(view_id=self.fs.view_id + k, camera=name, pose_hint=hint))
        base = self.fs.view_id
        self.fs.view_id += len(views)
        seq = self.fs.seq
        self.fs.seq += 1
        got: dict[int, Any] = {}
        retries = self.cfg.bus.capture_retries if self.opt.capture_retries is None else self.opt.capture_retries
        timeout = self.cfg.bus.capture_timeout_s if self.opt.capture_timeout_s is None else self.opt.capture_timeout_s
        for attempt in range(retries + 1):
            want = [v for v in views if v.view_id not in got]
            req = CaptureRequest(view_id=want[0].view_id, seq=seq, attempt=attempt, pose_hint=want[0].pose_hint,
                                 views=want if len(views) > 1 else [])
            try:
                frames = await self.bus.request_frames(req, timeout)
            except Exception as exc:
                frames = []
                self.record("capture_error", seq=seq, attempt=attempt, error=str(exc))
            for f in frames:
                if base <= f.meta.view_id < base + len(views):
                    got[f.meta.view_id] = f
            self.record("capture", stop=int(cur.planned.stop), seq=seq, attempt=attempt, requested=[v.view_id for v in want],
                        received=sorted(got), pose_enu=np.round(pos, 3), yaw_deg=s.yaw_deg)
            if len(got) == len(views):
                break
        return [got[v.view_id] for v in views if v.view_id in got]

    def _process_stop(self, cur: _Stop, frames: list):
        """Core thread: perception per frame, tracker, planner observe + next_view."""
        from mission.bus import decode_jpeg
        from perception.pipeline import FrameError, FrameInput

        pv = cur.planned
        clusters_all = []
        frame_files = []
        for f in frames:
            meta = f.meta
            vid = int(meta.view_id)
            tf = time.perf_counter()
            res, t1 = None, None
            try:
                rgb = decode_jpeg(f.jpeg)
                res = self.perception.process(FrameInput(vid, rgb, meta.pose.position(), meta.pose.rotation(), meta.timestamp))
            except (FrameError, Exception) as exc:  # a bad frame must not stop the flight
                self.record("frame_error", view_id=vid, seq=int(meta.seq), error=str(exc))
            self.fs.frame_times.append(time.perf_counter() - tf)
            side = {"stop": int(pv.stop), "mode": pv.mode, "pose_at_exposure": meta.pose.model_dump(mode="json"),
                    "intrinsics": meta.intrinsics.model_dump(mode="json"), "timestamp": meta.timestamp,
                    "camera": meta.camera, "source": meta.source, "pose_source": getattr(meta, "pose_source", "hint"),
                    "planned_position": pv.position,
                    "flight_time_s": round(self._flight_s(), 2)}
            if res is not None:
                try:
                    r = self.perception.renderer.render(self.cfg.camera, res.refined_position, res.refined_rotation,
                                                        scale=self.perception.scale, with_rgb=True)
                    t1 = None if r.rgb is None else np.ascontiguousarray(r.rgb, dtype=np.uint8)
                except Exception as exc:
                    log.debug("T1 render for provenance failed: %s", exc)
                side.update({"refined_position": res.refined_position, "refined_rotation": res.refined_rotation,
                             "stats": {k: v for k, v in res.stats.items() if isinstance(v, (int, float, str, bool))},
                             "timings": res.timings, "clusters": len(res.clusters)})
                clusters_all.extend(res.clusters)
            with self._jlock:
                files = self.journal.write_frame(vid, int(meta.seq), f.jpeg, side,
                                                 None if res is None else res.diff_mask, t1)
            frame_files.append(files.meta)
            try:
                self.bus.publish_perception(vid, int(meta.seq), t1, None if res is None else res.diff_mask,
                                            side.get("stats", {}))
            except Exception:
                pass
            self.tracker.update(res.clusters if res is not None else [], pv.position)
            self.fs.views_flown += 1
        self.fs.stops_flown += 1
        target = self.tracker.current
        rec = {"stop": int(pv.stop), "mode": pv.mode, "position_enu": [round(float(c), 2) for c in pv.position],
               "views": int(len(frames)), "clusters": len(clusters_all), "target": None if target is None else int(target.id),
               "queue": len(self.tracker.queue), "flight_time_s": round(self._flight_s(), 2), "frame_files": frame_files}
        events = self.planner.observe(pv, target_arrays(target))
        rec["nbv_ms"] = round(self.planner.step_times[-1] * 1000.0, 2) if self.planner.step_times else None
        rec["planned"] = pv.to_record()
        self.record("view", publish=False, **rec)
        for ev in events:
            self._target_done(ev)
        for ev in refute_step(self.tracker, self.planner, self.perception, self.cfg.perception, self.record):
            self._target_done(ev)
        nxt = self._next_view()  # also on the way home: a resumed flight starts there
        self._write_hulls()
        self.record("track", publish=False, points=self.fs.track[self._track_mark:])
        self._track_mark = len(self.fs.track)
        tracker_state, new_targets = journal_targets(tracker_to_dict(self.tracker), self._journalled_targets)
        for t in new_targets:
            self.record("target", publish=False, **t)
        whole = {"planner": self.planner.to_dict(), "step_times": [round(x, 6) for x in self.planner.step_times],
                 "frame_times": [round(x, 5) for x in self.fs.frame_times]}
        columns = journal_columns(whole, self._last_state)
        self._last_state = whole
        self.record("planner_state", publish=False, **columns, tracker=tracker_state,
                            decision=None if nxt is None else {"stop": int(nxt.stop), "mode": nxt.mode,
                                                                "target_id": nxt.target_id, "gain": nxt.gain},
                            counters={"view_id": self.fs.view_id, "seq": self.fs.seq, "views_flown": self.fs.views_flown,
                                      "stops_flown": self.fs.stops_flown, "skipped": self.fs.skipped,
                                      "flight_wall_s": round(self._flight_s(), 3)})
        self._publish_planner(nxt)
        return nxt

    def _flight_s(self) -> float:
        return self.fs.flight_wall_s + (time.monotonic() - self._takeoff_wall if self._takeoff_wall else 0.0)

    def _targets(self, final: bool = False):
        from perception.track import confirmation_log, reported_targets

        if not final:  # mid-flight: unconfirmed (the confirmation runs once, at the end)
            return reported_targets(self.tracker, self.cfg.perception)
        targets = reported_targets(self.tracker, self.cfg.perception, self.perception)
        self.record("confirmation", publish=False, areas=confirmation_log(self.tracker))
        return targets

    def _write_hulls(self, final: bool = False):
        targets = self._targets(final)
        sig = [(int(x.id), round(float(x.volume), 3)) for x in targets]
        if getattr(self, "_hull_sig", None) == sig:
            return getattr(self, "_hull_records", [])
        self._hull_sig = sig
        with self._jlock:
            self._hull_records = self.journal.write_hulls([(x.hull_vertices, x.hull_faces) for x in targets], self.bundle.geo,
                                                          properties=[x.properties() for x in targets])
        return self._hull_records

    def _publish_planner(self, nxt) -> None:
        from mission.bus import HullMsg, PlannerState

        try:
            seg = self.uploader.active
            t = self.tracker.current
            self.bus.publish_planner_state(PlannerState(
                prior_path=[tuple(map(float, p)) for p in self.prior.stop_positions],
                planned_path=[tuple(map(float, p)) for p in (seg.waypoints if seg is not None else [])],
                target=None if t is None else HullMsg(id=f"target_{t.id}", vertices=[tuple(map(float, v)) for v in t.hull_vertices],
                                                      faces=[tuple(map(int, f)) for f in t.hull_faces], volume_m3=float(t.volume)),
                timings={"nbv_step": float(self.planner.step_times[-1]) if self.planner.step_times else 0.0,
                         "perception_frame": float(self.fs.frame_times[-1]) if self.fs.frame_times else 0.0},
                decisions=[f"next stop {nxt.stop} ({nxt.mode})" if nxt is not None else "plan complete"]))
        except Exception as exc:
            log.debug("planner state not published: %s", exc)

    def _write_progress(self) -> None:
        try:
            self._write_summary(final=False)
        except Exception as exc:  # a partial summary must not stop the flight
            log.warning("progress summary not written: %s", exc)

    # ------------------------------------------------------------------ the end
    async def _finish(self, landed_already: bool = False) -> dict:
        s = self.vehicle.state()
        if s.in_air and not landed_already:
            self.status_set("returning")
            if s.flight_mode not in ("RETURN_TO_LAUNCH", "LAND"):
                try:
                    await self._vcall("return_to_launch", self.vehicle.return_to_launch)
                    self.record("rtl", reason=self.abort_reason or self.return_reason or self.autopilot_failsafe or "mission complete")
                except Exception as exc:
                    self.record("rtl_failed", error=str(exc))
            try:
                await self.vehicle.wait_for(lambda st: not st.armed and not st.in_air, self.opt.landing_timeout_s,
                                            "landed and disarmed")
                self.record("landed", battery_pct=self.vehicle.state().battery_pct)
            except Exception as exc:
                self.record("landing_not_confirmed", error=str(exc))
        self.status_set("landed")
        summary = self._write_summary(final=True)
        self.record("end", views_flown=self.fs.views_flown, stops=self.fs.stops_flown,
                    reason=self.abort_reason or self.return_reason or self.autopilot_failsafe or "complete")
        self.journal.close()
        self._say(f"[green]flight done[/]: {self.fs.views_flown} views, {len(summary['changes'])} changes -> {self.out}")
        return summary

    def _write_summary(self, final: bool) -> dict:
        segments = [np.asarray(t, float) for t in self._track_segments() if len(t)]
        if not segments:
            segments = [np.asarray([self.home, self.home])]
        with self._jlock:
            length = self.journal.write_path(segments, self.bundle.geo)
        records = self._write_hulls(final)
        nbv = self.planner.step_times
        ft = self.fs.frame_times
        summary = {
            "scene": self.bundle.name,
            "method": "revisit",
            "vehicle": "mavsdk",
            "status": "complete" if final else "in_flight",
            "end_reason": self.abort_reason or self.return_reason or self.autopilot_failsafe or ("complete" if final else None),
            "views_flown": int(self.fs.views_flown),
            "stops_flown": int(self.fs.stops_flown),
            "views_skipped": int(self.fs.skipped),
            "path_length_m": round(float(length), 2),
            "flight_time_s": round(self._flight_s(), 2),
            "flight_time_clock": "ground-station wall clock",
            "prior_views": int(len(self.prior.views)),
            "changes": [r.summary_entry() for r in records],
            "timing_s": {"prior_planning": round(self.prior_time, 4),
                         "nbv_step_mean": round(float(np.mean(nbv)), 5) if nbv else 0.0,
                         "nbv_step_max": round(float(np.max(nbv)), 5) if nbv else 0.0,
                         "perception_frame_mean": round(float(np.mean(ft)), 4) if ft else 0.0},
            "uploads": {"ok": self.uploader.uploads_ok, "failed_attempts": self.uploader.uploads_failed,
                        "in_flight": self.uploader.in_flight_uploads} if self.uploader else {},
            "rig": self.cfg.rig.kind,
            "home_enu": [round(float(c), 3) for c in self.home],
            "planner": {"modes": self.planner.mode_counts,
                        "explored": [{k: v for k, v in e.items() if k != "hull"} for e in self.planner.explored],
                        "prior_seen_fraction": round(self.planner.prior_seen_fraction, 4),
                        "prior_seen_fraction_all": round(self.planner.prior_seen_fraction_all, 4),
                        "prior_path_length_m": round(float(self.prior.length), 2),
                        "prior_stops": int(self.prior.stop_positions.shape[0])},
        }
        if final:
            from mission.journal import atomic_write_json

            atomic_write_json(self.out / "planner_state.json", self.planner.to_dict())
        with self._jlock:
            return self.journal.write_summary(summary, record=final)

    def _track_segments(self) -> list:
        old = [seg for seg in self.fs.old_track if seg]
        return old + [self.fs.track]


_WARN_KINDS = {"link_lost", "upload_failed", "upload_abandoned", "view_skipped", "battery_return", "autopilot_failsafe",
               "flight_aborted", "segment_refused", "arrival_timeout", "capture_error", "vehicle_call_failed"}


def _interactive() -> bool:
    """Is there an operator at a terminal (stdin a TTY)?"""
    try:
        return sys.stdin is not None and sys.stdin.isatty()
    except (ValueError, OSError):  # closed stdin
        return False


async def _ask(prompt: str) -> str:
    """``input(prompt)`` without blocking the event loop, on a daemon thread: a question
    left open when the flight ends (the vehicle landed, a second Ctrl-C) must not keep the
    process alive the way a pending executor job does at ``asyncio.run``'s shutdown."""
    loop = asyncio.get_running_loop()
    fut = loop.create_future()

    def read() -> None:
        try:
            answer = input(prompt)
        except (EOFError, OSError, ValueError):
            answer = ""
        try:
            loop.call_soon_threadsafe(lambda: None if fut.done() else fut.set_result(answer))
        except RuntimeError:  # the loop is gone: the flight ended meanwhile
            pass

    threading.Thread(target=read, name="revisit-prompt", daemon=True).start()
    return await fut


def _check(name: str, ok: bool, detail: str):
    from mission.safety import Check

    return Check(name, bool(ok), detail)


# --------------------------------------------------------------------------- entry point


def fly(scene_dir: Path | None, cfg, out: Path, *, resume: bool = False, yes: bool = False,
        options: FlyOptions | None = None, quiet: bool = False) -> dict:
    """Synchronous wrapper of ``MissionController(...).run()`` (its own event loop)."""
    return asyncio.run(fly_async(scene_dir, cfg, out, resume=resume, yes=yes, options=options, quiet=quiet))


async def fly_async(scene_dir: Path | None, cfg, out: Path, *, resume: bool = False, yes: bool = False,
                    options: FlyOptions | None = None, quiet: bool = False) -> dict:
    """The controller on the running loop (tests run it beside sitl-lite and a camera node)."""
    from planning.scene import load_bundle

    if scene_dir is None:
        from mission.world.synth import demo_bundle

        scene_dir = Path(demo_bundle())
    bundle = load_bundle(scene_dir, with_t2=False, with_changes=False, texture_budget_mb=cfg.perception.texture_budget_mb)
    ctl = MissionController(cfg, bundle, Path(scene_dir), Path(out), resume=resume, yes=yes, options=options, quiet=quiet)
    return await ctl.run()


def run_fly(scene_dir: Path | None, config: Path | None, out: Path, resume: Path | None = None, yes: bool = False) -> dict:
    """``revisit fly SCENE_DIR --config ... [--out DIR] [--resume OUT_DIR] [--yes]``.

    With ``--resume OUT_DIR`` the scene and the configuration are those the flight
    journalled (``flight.json``, ``config.resolved.yaml``) unless given again."""
    from mission.config import load_config

    if resume is not None:
        resume = Path(resume)
        marker = resume / MARKER
        if not marker.is_file():
            raise RevisitError(f"--resume {resume}: not a flight result folder (no {MARKER})")
        info = json.loads(marker.read_text())
        scene_dir = Path(scene_dir) if scene_dir is not None else Path(info["scene"])
        config = config if config is not None else resume / "config.resolved.yaml"
        out = resume
    cfg = load_config(config)
    return fly(scene_dir, cfg, Path(out), resume=resume is not None, yes=yes)
