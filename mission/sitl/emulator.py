"""sitl-lite: a MAVLink autopilot emulator that behaves like a PX4 multicopter.

A TEST AND REHEARSAL TOOL, NOT A FLIGHT CONTROLLER. It speaks real MAVLink 2 over UDP
(pymavlink encodes and decodes; the protocol state machines are written out here so
that the tests can inject faults into them) to a ground station listening on
``udp://<gcs_host>:<port>`` (MAVSDK ``udpin://0.0.0.0:<port>``, like PX4 SITL on 14540).

What it reproduces, and where the behaviour comes from:

- HEARTBEAT as MAV_TYPE_QUADROTOR / MAV_AUTOPILOT_PX4 with PX4 custom modes
  (``custom_mode = main << 16 | sub << 24``: AUTO.MISSION, AUTO.LOITER (= HOLD),
  AUTO.RTL, AUTO.TAKEOFF, AUTO.LAND, POSCTL).
- The MAVLink mission protocol (mavlink.io/en/services/mission.html), vehicle side,
  for mission_type MISSION / FENCE / RALLY: MISSION_COUNT -> MISSION_REQUEST_INT(seq)
  re-sent every ``REQUEST_RETRY_S`` until MISSION_ITEM_INT(seq) arrives, the whole
  transfer abandoned after ``TRANSFER_TIMEOUT_S`` without progress, MISSION_ACK with a
  MAV_MISSION_RESULT (invalid frame, parameters, sequence, denied...), a repeated last
  item answered with the ACK again, downloads (MISSION_REQUEST_LIST / MISSION_COUNT /
  MISSION_ITEM_INT), MISSION_CLEAR_ALL, MISSION_SET_CURRENT and DO_SET_MISSION_CURRENT,
  MISSION_CURRENT (seq, total, mission_state) and MISSION_ITEM_REACHED.
- PX4 mission semantics: a vehicle armed on the ground in MISSION climbs to
  MIS_TAKEOFF_ALT (or the first item's altitude, if higher) before the first item; the
  uploaded ``current`` flag is ignored and the index restarts at 0; an upload keeps the
  old mission flying until the last item is acknowledged, then the new one replaces it
  at once and, in MISSION mode, is flown from item 0 without a new start command (PX4
  issue 14981); a failed or partial upload leaves the old mission and index untouched.
  A finished mission hovers at the last waypoint (mode stays MISSION).
- Commands (COMMAND_LONG / COMMAND_INT, COMMAND_ACK results): arm / disarm (PX4 auto
  disarm after landing and before take-off), NAV_TAKEOFF (to MIS_TAKEOFF_ALT, then HOLD),
  DO_SET_MODE, MISSION_START, DO_PAUSE_CONTINUE, DO_REPOSITION (goto: HOLD at the new
  point), NAV_RETURN_TO_LAUNCH (climb to RTL_RETURN_ALT, fly home, land, disarm),
  NAV_LAND, DO_CHANGE_SPEED, DO_SET_HOME, DO_MOUNT_CONTROL / DO_GIMBAL_MANAGER_PITCHYAW,
  IMAGE_START_CAPTURE (CAMERA_TRIGGER is sent per image), REQUEST_MESSAGE,
  SET_MESSAGE_INTERVAL; anything else is answered MAV_RESULT_UNSUPPORTED.
- Parameters (PARAM_REQUEST_READ / _LIST / PARAM_SET, PX4 byte-wise int32 encoding):
  MIS_TAKEOFF_ALT, RTL_RETURN_ALT, MPC_XY_CRUISE, GF_MAX_VER_DIST, GF_ACTION, NAV_DLL_ACT,
  COM_LOW_BAT_ACT ... (see ``DEFAULT_PARAMS``).
- Telemetry: GLOBAL_POSITION_INT, LOCAL_POSITION_NED (origin at home), ATTITUDE,
  ATTITUDE_QUATERNION (10 Hz), SYS_STATUS,
  BATTERY_STATUS (drains with ``power_w`` over ``battery_capacity_wh`` in sim time),
  GPS_RAW_INT, EXTENDED_SYS_STATE, HOME_POSITION, MISSION_CURRENT, and the camera pose:
  MOUNT_ORIENTATION and GIMBAL_DEVICE_ATTITUDE_STATUS (gimbal pitch / yaw set by the
  gimbal items), HEARTBEAT at 1 Hz. STATUSTEXT says what the emulator is.
- Failsafes as PX4 parameters select: geofence breach (GF_ACTION), data-link loss
  (NAV_DLL_ACT after COM_DL_LOSS_T), low battery (COM_LOW_BAT_ACT at BAT_CRIT_THR).
- Fault injection: ``drop_link(seconds)``, ``set_loss(fraction)``, ``set_battery(pct)``,
  ``reject_uploads(...)`` (denied at MISSION_COUNT or failed after some items).

Time: kinematics, battery, hold times and the landing auto-disarm run in sim time =
wall time x ``speedup``; protocol timers (retries, link-loss detection, the pre-take-off
auto-disarm) run in wall time, as they concern the link, not the flight.
Kinematics: a point mass flying straight at the cruise speed horizontally and the
climb speed vertically, decelerating within ``v^2 / 2a`` of the target, yaw turning
at ``yaw_rate_deg_s`` towards the course.
"""

from __future__ import annotations

import math
import random
import select
import socket
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

from pymavlink.dialects.v20 import common as mav

from mission.mission_items import (
    CONDITION_YAW,
    DO_CHANGE_SPEED,
    DO_GIMBAL_MANAGER_PITCHYAW,
    DO_MOUNT_CONTROL,
    FRAME_GLOBAL,
    FRAME_GLOBAL_INT,
    FRAME_GLOBAL_RELATIVE_ALT,
    FRAME_GLOBAL_RELATIVE_ALT_INT,
    FRAME_MISSION,
    IMAGE_START_CAPTURE,
    MISSION_TYPE_FENCE,
    MISSION_TYPE_MISSION,
    MISSION_TYPE_RALLY,
    NAV_DELAY,
    NAV_FENCE_CIRCLE_INCLUSION,
    NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
    NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    NAV_LAND,
    NAV_LOITER_TIME,
    NAV_LOITER_UNLIM,
    NAV_RETURN_TO_LAUNCH,
    NAV_TAKEOFF,
    NAV_WAYPOINT,
    MissionItem,
)

BANNER = "sitl-lite: MAVLink autopilot emulator for tests and rehearsal - not a flight controller"
STATUS_BANNER = "sitl-lite test emulator: not a flight controller"  # STATUSTEXT: <= 50 chars

DEFAULT_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)
EARTH_R = 6378137.0

REQUEST_RETRY_S = 0.25      # PX4 MAVLINK_MISSION_RETRY_TIMEOUT_DEFAULT
TRANSFER_TIMEOUT_S = 5.0    # PX4 MAVLINK_MISSION_PROTOCOL_TIMEOUT_DEFAULT
LAST_ITEM_ACK_WINDOW_S = 3.0

# PX4 custom modes: main mode (bits 16-23), AUTO sub mode (bits 24-31)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6

MODE_HOLD, MODE_MISSION, MODE_RTL, MODE_TAKEOFF, MODE_LAND, MODE_POSCTL = "HOLD", "MISSION", "RTL", "TAKEOFF", "LAND", "POSCTL"
_MODE_CODES = {
    MODE_HOLD: (MAIN_AUTO, SUB_LOITER),
    MODE_MISSION: (MAIN_AUTO, SUB_MISSION),
    MODE_RTL: (MAIN_AUTO, SUB_RTL),
    MODE_TAKEOFF: (MAIN_AUTO, SUB_TAKEOFF),
    MODE_LAND: (MAIN_AUTO, SUB_LAND),
    MODE_POSCTL: (MAIN_POSCTL, 0),
}


def px4_custom_mode(mode: str) -> int:
    """PX4 custom_mode word of a mode name (HEARTBEAT.custom_mode)."""
    main, sub = _MODE_CODES[mode]
    return (main << 16) | (sub << 24)


def mode_from_px4(main: int, sub: int) -> str | None:
    """Mode name of a PX4 (main, sub) pair; None for a mode the emulator does not fly."""
    if main == MAIN_AUTO:
        return {SUB_LOITER: MODE_HOLD, SUB_MISSION: MODE_MISSION, SUB_RTL: MODE_RTL, SUB_TAKEOFF: MODE_TAKEOFF,
                SUB_LAND: MODE_LAND, SUB_READY: MODE_HOLD}.get(sub)
    if main in (MAIN_POSCTL, MAIN_ALTCTL, MAIN_MANUAL, MAIN_STABILIZED):
        return MODE_POSCTL
    return None


#: name -> (value, MAV_PARAM_TYPE). PX4 names and meanings; defaults noted where they differ.
DEFAULT_PARAMS: dict[str, tuple[float, int]] = {
    "MIS_TAKEOFF_ALT": (2.5, mav.MAV_PARAM_TYPE_REAL32),   # overwritten with the config's take-off altitude
    "RTL_RETURN_ALT": (60.0, mav.MAV_PARAM_TYPE_REAL32),
    "MPC_XY_CRUISE": (10.0, mav.MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_UP": (3.0, mav.MAV_PARAM_TYPE_REAL32),
    "MPC_Z_VEL_MAX_DN": (1.5, mav.MAV_PARAM_TYPE_REAL32),
    "MPC_LAND_SPEED": (0.7, mav.MAV_PARAM_TYPE_REAL32),
    "MPC_ACC_HOR": (3.0, mav.MAV_PARAM_TYPE_REAL32),
    "NAV_ACC_RAD": (2.0, mav.MAV_PARAM_TYPE_REAL32),
    "GF_MAX_VER_DIST": (0.0, mav.MAV_PARAM_TYPE_REAL32),   # 0 = no ceiling
    "GF_MAX_HOR_DIST": (0.0, mav.MAV_PARAM_TYPE_REAL32),
    "GF_ACTION": (2, mav.MAV_PARAM_TYPE_INT32),             # 0 none, 1 warn, 2 hold, 3 return, 5 land
    "NAV_DLL_ACT": (0, mav.MAV_PARAM_TYPE_INT32),           # 0 off, 1 hold, 2 return, 3 land
    "COM_DL_LOSS_T": (10.0, mav.MAV_PARAM_TYPE_REAL32),     # wall seconds
    "COM_LOW_BAT_ACT": (0, mav.MAV_PARAM_TYPE_INT32),       # 0 warn, 2 return at critical, 3 land at critical
    "BAT_LOW_THR": (0.15, mav.MAV_PARAM_TYPE_REAL32),
    "BAT_CRIT_THR": (0.07, mav.MAV_PARAM_TYPE_REAL32),
    "BAT_EMERGEN_THR": (0.05, mav.MAV_PARAM_TYPE_REAL32),
    "COM_DISARM_LAND": (2.0, mav.MAV_PARAM_TYPE_REAL32),    # sim seconds
    "COM_DISARM_PRFLT": (10.0, mav.MAV_PARAM_TYPE_REAL32),  # wall seconds
}

_ACCEPTED_FRAMES = {FRAME_GLOBAL, FRAME_GLOBAL_INT, FRAME_GLOBAL_RELATIVE_ALT, FRAME_GLOBAL_RELATIVE_ALT_INT,
                    FRAME_MISSION, 10, 11}  # 10/11: terrain frames, flown as relative
_KNOWN_COMMANDS = {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH, NAV_LAND, NAV_TAKEOFF,
                   NAV_DELAY, CONDITION_YAW, DO_CHANGE_SPEED, DO_MOUNT_CONTROL, DO_GIMBAL_MANAGER_PITCHYAW,
                   IMAGE_START_CAPTURE, 2001, 206, 201, 195, 197, 203, 530, 531, 177, 82, 84, 189, 112, 115,
                   NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION,
                   NAV_FENCE_CIRCLE_INCLUSION, 5004, 5100}
_NAV_POSITION = {NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_TAKEOFF, NAV_LAND, 82}


def _wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@dataclass
class Capture:
    """One image the emulated camera trigger took (CAMERA_TRIGGER was sent)."""

    index: int
    sim_time_s: float
    mission_seq: int
    lat_deg: float
    lon_deg: float
    abs_alt_m: float
    yaw_deg: float
    gimbal_pitch_deg: float
    gimbal_yaw_deg: float


@dataclass(frozen=True)
class SitlState:
    """A consistent snapshot of the emulated vehicle (for tests and the rehearsal)."""

    sim_time_s: float
    mode: str
    armed: bool
    landed: bool
    lat_deg: float
    lon_deg: float
    abs_alt_m: float
    rel_alt_m: float
    north_m: float
    east_m: float
    yaw_deg: float
    speed_m_s: float
    mission_current: int
    mission_count: int
    mission_state: int
    battery_pct: float
    gimbal_pitch_deg: float
    gimbal_yaw_deg: float
    link_up: bool
    captures: int
    uploads_accepted: int
    uploads_rejected: int


@dataclass
class _Transfer:
    """An upload in progress (vehicle side of MISSION_COUNT ... MISSION_ACK)."""

    mission_type: int
    count: int
    sysid: int
    compid: int
    items: list[MissionItem] = field(default_factory=list)
    last_request_wall: float = 0.0
    last_progress_wall: float = 0.0
    fail_after: int | None = None
    fail_result: int = mav.MAV_MISSION_ERROR
    addr: tuple[str, int] | None = None


@dataclass
class _Reject:
    remaining: int
    result: int
    after_items: int
    mission_type: int


def _home_from(config: Any = None, scene: Path | None = None) -> tuple[float, float, float]:
    """Home (lat, lon, alt AMSL): the scene bundle's origin moved to ``vehicle.home_enu``
    (default: the scene centre on the ground), else PX4 SITL's default home."""
    if scene is None:
        return DEFAULT_HOME
    from planning.scene import load_bundle

    bundle = load_bundle(scene, with_t2=False, with_changes=False)
    enu = getattr(getattr(config, "vehicle", None), "home_enu", None)
    if enu is None:
        c = bundle.extent_xy.mean(axis=0)
        enu = (float(c[0]), float(c[1]), 0.0)
    lla = bundle.geo.enu2geodetic([enu])[0]
    return float(lla[0]), float(lla[1]), float(lla[2])


def reported_hold_enu(geo: Any, home_enu: Sequence[float], position: Sequence[float]):
    """The scene-ENU position sitl-lite reports (GLOBAL_POSITION_INT) while it holds at the
    NAV_WAYPOINT that ``mission.upload.build_segment`` makes of the ENU stop ``position``,
    with home at ``home_enu`` (``geo``: the scene bundle's ``planning.scene.Geo``).

    The chain, each step as the wire carries it: latitude / longitude rounded to the
    mission item's 1e-7 deg (MISSION_ITEM_INT x, y), the altitude AMSL (the waypoints'
    MAV_FRAME_GLOBAL_INT) to its float32 ``z``; the emulator flies there exactly (``_fly_to`` lands on the target once it is
    within one step) and reports 1e-7 deg and millimetres AMSL. The camera node reading the
    pose from MAVLink (``mission.camera_node.MavlinkPose``) gets exactly this point, a few
    millimetres from ``position``; a rehearsal that renders at it sees the flight's frames
    bit for bit (``tests/test_fly_demo_e2e.py``)."""
    import numpy as np

    p = np.asarray(position, np.float64).reshape(3)
    lat, lon, alt = geo.enu2geodetic(p[None])[0]
    z = float(np.float32(alt))                                    # MISSION_ITEM_INT z (float32, AMSL)
    lat_r, lon_r = int(round(lat * 1e7)) * 1e-7, int(round(lon * 1e7)) * 1e-7
    alt_r = int(round(z * 1000)) * 1e-3                           # GLOBAL_POSITION_INT alt (mm)
    return geo.geodetic2enu(np.array([[lat_r, lon_r, alt_r]]))[0]


class SitlLite:
    """The emulator: ``start()`` runs it on a daemon thread, ``stop()`` joins it and
    closes the socket (also a context manager). Thread-safe public methods.

    ``port`` is where the ground station listens (it sends to ``gcs_host:port`` from
    an ephemeral port and answers whoever writes to it)."""

    def __init__(self, port: int = 14540, *, home: tuple[float, float, float] = DEFAULT_HOME, speedup: float = 1.0,
                 gcs_host: str = "127.0.0.1", system_id: int = 1, cruise_speed_m_s: float = 10.0,
                 climb_speed_m_s: float = 3.0, max_accel_m_s2: float = 3.0, yaw_rate_deg_s: float = 60.0,
                 takeoff_altitude_m: float = 20.0, battery_capacity_wh: float = 90.0, power_w: float = 350.0,
                 rate_hz: float = 50.0, seed: int = 0, extra_ports: Sequence[int] = (),
                 index_after_upload: str = "reset", log: Callable[[str], None] | None = None) -> None:
        if speedup <= 0:
            raise ValueError(f"speedup must be > 0, got {speedup}")
        if index_after_upload not in ("reset", "keep_if_same"):
            raise ValueError(f"index_after_upload must be 'reset' or 'keep_if_same', got {index_after_upload!r}")
        # "reset": PX4 with PR 28775, every accepted mission upload restarts at item 0;
        # "keep_if_same": older PX4, re-uploading the mission it holds keeps the index
        self.index_after_upload = index_after_upload
        if not (-90 <= home[0] <= 90 and -180 <= home[1] <= 180):
            raise ValueError(f"home lat/lon out of range: {home}")
        self.port = int(port)
        self.gcs = (gcs_host, self.port)
        # telemetry goes to every destination (PX4 SITL has several MAVLink instances, e.g.
        # one for the ground station and one for a camera node); replies go to the asker
        self.destinations = [self.gcs] + [(gcs_host, int(p)) for p in extra_ports]
        self._reply_addr: tuple[str, int] | None = None
        self.speedup = float(speedup)
        self.system_id = int(system_id)
        self.rate_hz = float(rate_hz)
        self._log = log
        self._rng = random.Random(seed)
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._enc = mav.MAVLink(None, srcSystem=self.system_id, srcComponent=mav.MAV_COMP_ID_AUTOPILOT1)
        self._dec = mav.MAVLink(None)
        self._dec.robust_parsing = True
        self.params: dict[str, tuple[float, int]] = dict(DEFAULT_PARAMS)
        self.params["MIS_TAKEOFF_ALT"] = (float(takeoff_altitude_m), mav.MAV_PARAM_TYPE_REAL32)
        self.params["MPC_XY_CRUISE"] = (float(cruise_speed_m_s), mav.MAV_PARAM_TYPE_REAL32)
        self.params["MPC_Z_VEL_MAX_UP"] = (float(climb_speed_m_s), mav.MAV_PARAM_TYPE_REAL32)
        self.params["MPC_ACC_HOR"] = (float(max_accel_m_s2), mav.MAV_PARAM_TYPE_REAL32)
        self.yaw_rate = float(yaw_rate_deg_s)
        self.capacity_wh = float(battery_capacity_wh)
        self.power_w = float(power_w)
        # vehicle state (local NED-ish: north, east metres from home; up = metres above home)
        self.home = tuple(float(v) for v in home)
        self.n = self.e = self.u = 0.0
        self.vn = self.ve = self.vu = 0.0
        self.yaw = 0.0
        self.speed_override: float | None = None
        self.armed = False
        self.landed = True
        self.mode = MODE_HOLD
        self.sim_t = 0.0
        self.battery = 1.0
        self.gimbal_pitch = 0.0
        self.gimbal_yaw = 0.0
        self.captures: list[Capture] = []
        self.events: list[str] = []
        # missions by type; the flown one is self.missions[0]
        self.missions: dict[int, list[MissionItem]] = {MISSION_TYPE_MISSION: [], MISSION_TYPE_FENCE: [], MISSION_TYPE_RALLY: []}
        self.current = 0
        self.mission_state = mav.MISSION_STATE_NO_MISSION
        self.uploads_accepted = 0
        self.uploads_rejected = 0
        self._phase: str | None = None      # mission: "climb" before the first item; rtl: climb/cruise/descend
        self._hold_until: float | None = None
        self._target: tuple[float, float, float] | None = None  # HOLD / TAKEOFF / goto point (n, e, u)
        self._target_yaw: float | None = None
        self._landed_since: float | None = None
        self._armed_wall: float | None = None
        self._transfer: _Transfer | None = None
        self._last_done: tuple[int, int, int, float] | None = None  # (type, count, sysid, wall) of the last accepted upload
        self._rejects: list[_Reject] = []
        self._loss = 0.0
        self._link_down_until = 0.0
        self._last_gcs_hb: float | None = None
        self._dll_failsafe = False
        self._bat_warned: set[str] = set()
        self._fence_breached = False
        self._next: dict[str, float] = {}
        self._t0_wall = 0.0
        self._rx_count = 0
        self._tx_count = 0

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "SitlLite":
        if self._thread is not None:
            raise RuntimeError("sitl-lite already started")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.bind((self.gcs[0] if self.gcs[0] in ("127.0.0.1", "localhost") else "0.0.0.0", 0))
        self._sock.setblocking(False)
        self._stop.clear()
        self._t0_wall = time.monotonic()
        self._event(BANNER)
        self._thread = threading.Thread(target=self._run, name=f"sitl-lite:{self.port}", daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                raise RuntimeError("sitl-lite thread did not stop")
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> "SitlLite":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ faults
    def drop_link(self, seconds: float) -> None:
        """Silence the link both ways for ``seconds`` (wall); the vehicle flies on."""
        with self._lock:
            self._link_down_until = time.monotonic() + float(seconds)
            self._event(f"fault: link dropped for {seconds:.1f} s")

    def set_loss(self, fraction: float) -> None:
        """Drop each MAVLink message, either way, with probability ``fraction``."""
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f"loss fraction must be in [0, 1), got {fraction}")
        with self._lock:
            self._loss = float(fraction)
            self._event(f"fault: lossy link {fraction:.0%}")

    def set_battery(self, percent: float) -> None:
        """Set the remaining charge (low-battery fault); draining continues from there."""
        with self._lock:
            self.battery = max(0.0, min(1.0, percent / 100.0))
            self._bat_warned.clear()
            self._event(f"fault: battery set to {percent:.0f}%")

    def reject_uploads(self, count: int = 1, *, result: int = mav.MAV_MISSION_DENIED, after_items: int = 0,
                       mission_type: int = MISSION_TYPE_MISSION) -> None:
        """Fail the next ``count`` uploads of ``mission_type``: with ``result`` at
        MISSION_COUNT (``after_items=0``) or after that many items were received."""
        with self._lock:
            self._rejects.append(_Reject(int(count), int(result), int(after_items), int(mission_type)))
            self._event(f"fault: next {count} upload(s) rejected with {result} after {after_items} item(s)")

    def set_param(self, name: str, value: float) -> None:
        with self._lock:
            if name not in self.params:
                raise KeyError(name)
            self.params[name] = (value, self.params[name][1])

    # ------------------------------------------------------------------ inspection
    def state(self) -> SitlState:
        with self._lock:
            lat, lon, alt = self._geodetic()
            return SitlState(self.sim_t, self.mode, self.armed, self.landed, lat, lon, alt, self.u, self.n, self.e,
                             self.yaw, math.hypot(self.vn, self.ve), self.current,
                             len(self.missions[MISSION_TYPE_MISSION]), self.mission_state, self.battery * 100.0,
                             self.gimbal_pitch, self.gimbal_yaw, time.monotonic() >= self._link_down_until,
                             len(self.captures), self.uploads_accepted, self.uploads_rejected)

    def mission(self, mission_type: int = MISSION_TYPE_MISSION) -> list[MissionItem]:
        with self._lock:
            return list(self.missions[mission_type])

    def param(self, name: str) -> float:
        with self._lock:
            return self.params[name][0]

    def wait_until(self, predicate: Callable[[SitlState], bool], timeout: float) -> SitlState:
        """Block until ``predicate(state())`` (for synchronous tests); TimeoutError otherwise."""
        end = time.monotonic() + timeout
        while True:
            s = self.state()
            if predicate(s):
                return s
            if time.monotonic() > end:
                raise TimeoutError(f"sitl-lite: condition not met within {timeout} s; state {s}")
            time.sleep(0.02)

    # ------------------------------------------------------------------ geometry
    def _geodetic(self, n: float | None = None, e: float | None = None, u: float | None = None) -> tuple[float, float, float]:
        n = self.n if n is None else n
        e = self.e if e is None else e
        u = self.u if u is None else u
        lat0, lon0, alt0 = self.home
        lat = lat0 + math.degrees(n / EARTH_R)
        lon = lon0 + math.degrees(e / (EARTH_R * math.cos(math.radians(lat0))))
        return lat, lon, alt0 + u

    def _local(self, lat: float, lon: float) -> tuple[float, float]:
        lat0, lon0, _ = self.home
        n = math.radians(lat - lat0) * EARTH_R
        e = math.radians(lon - lon0) * EARTH_R * math.cos(math.radians(lat0))
        return n, e

    def _item_target(self, it: MissionItem) -> tuple[float, float, float]:
        """(n, e, up) of a position item; lat = lon = 0 means "here"."""
        if it.x == 0 and it.y == 0:
            n, e = self.n, self.e
        else:
            n, e = self._local(it.x * 1e-7, it.y * 1e-7)
        if it.frame in (FRAME_GLOBAL, FRAME_GLOBAL_INT):
            up = it.z - self.home[2]
        else:
            up = it.z
        return n, e, up

    # ------------------------------------------------------------------ I/O
    def _event(self, text: str) -> None:
        self.events.append(f"{self.sim_t:9.2f} {text}")
        if self._log is not None:
            self._log(text)

    def _send(self, msg: Any, to: tuple[str, int] | None = None) -> None:
        """Send to ``to``, or to every destination; lost when the link is down or by chance."""
        sock = self._sock
        if sock is None:
            return
        if time.monotonic() < self._link_down_until or (self._loss and self._rng.random() < self._loss):
            return
        data = msg.pack(self._enc)
        for dest in ([to] if to is not None else self.destinations):
            try:
                sock.sendto(data, dest)
                self._tx_count += 1
            except OSError:
                pass  # nobody listening yet (ICMP unreachable): keep going, like a radio

    def _reply(self, msg: Any) -> None:
        self._send(msg, self._reply_addr)

    def _statustext(self, text: str, severity: int = mav.MAV_SEVERITY_INFO) -> None:
        self._send(self._enc.statustext_encode(severity, text[:50].encode()))

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        last = time.monotonic()
        self._statustext(STATUS_BANNER, mav.MAV_SEVERITY_NOTICE)
        while not self._stop.is_set():
            now = time.monotonic()
            wait = max(0.0, period - (now - last))
            try:
                r, _, _ = select.select([self._sock], [], [], wait)
            except (OSError, ValueError):
                break
            if r:
                self._receive()
            now = time.monotonic()
            if now - last >= period:
                dt = now - last
                last = now
                with self._lock:
                    self._step(dt * self.speedup, now)
                    self._telemetry(now)
                    self._protocol_timers(now)

    def _receive(self) -> None:
        sock = self._sock
        while sock is not None:
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            if time.monotonic() < self._link_down_until:
                continue
            try:
                msgs = self._dec.parse_buffer(data) or []
            except mav.MAVError:
                continue
            for m in msgs:
                if self._loss and self._rng.random() < self._loss:
                    continue
                self._rx_count += 1
                with self._lock:
                    self._reply_addr = addr
                    try:
                        self._handle(m)
                    except Exception as exc:  # a bad packet must never kill the vehicle
                        self._event(f"error handling {m.get_type()}: {exc!r}")

    # ------------------------------------------------------------------ dispatch
    def _handle(self, m: Any) -> None:
        t = m.get_type()
        if t == "HEARTBEAT":
            if m.type == mav.MAV_TYPE_GCS or m.autopilot == mav.MAV_AUTOPILOT_INVALID:
                if self._last_gcs_hb is None:
                    self._statustext(STATUS_BANNER, mav.MAV_SEVERITY_NOTICE)
                    self._next.clear()  # a ground station appeared: send every stream now
                self._last_gcs_hb = time.monotonic()
                if self._dll_failsafe:
                    self._dll_failsafe = False
                    self._event("data link regained")
            return
        target = getattr(m, "target_system", None)
        if target not in (None, 0, self.system_id):
            return
        handler = getattr(self, "_on_" + t.lower(), None)
        if handler is not None:
            handler(m)

    # ------------------------------------------------------------------ mission protocol (vehicle side)
    def _ack(self, m: Any, result: int, mission_type: int) -> None:
        self._reply(self._enc.mission_ack_encode(m.get_srcSystem(), m.get_srcComponent(), result, mission_type))

    def _request(self, tr: _Transfer, seq: int) -> None:
        tr.last_request_wall = time.monotonic()
        self._send(self._enc.mission_request_int_encode(tr.sysid, tr.compid, seq, tr.mission_type), tr.addr)

    def _on_mission_count(self, m: Any) -> None:
        mtype = int(getattr(m, "mission_type", 0))
        if mtype not in self.missions:
            self._ack(m, mav.MAV_MISSION_UNSUPPORTED, mtype)
            return
        tr = self._transfer
        if tr is not None and tr.mission_type == mtype and tr.count == m.count and not tr.items \
                and tr.sysid == m.get_srcSystem():
            self._request(tr, 0)  # the ground station repeated MISSION_COUNT: our request was lost
            return
        if tr is not None:
            self._event(f"upload of type {tr.mission_type} superseded by a new MISSION_COUNT")
        self._transfer = None
        rej = next((r for r in self._rejects if r.mission_type == mtype and r.remaining > 0), None)
        if rej is not None and rej.after_items <= 0:
            rej.remaining -= 1
            self.uploads_rejected += 1
            self._event(f"upload rejected at MISSION_COUNT ({m.count} items) with result {rej.result}")
            self._ack(m, rej.result, mtype)
            return
        if m.count > 10000:
            self._ack(m, mav.MAV_MISSION_NO_SPACE, mtype)
            return
        if m.count == 0:
            self._commit(mtype, [], m.get_srcSystem())
            self._ack(m, mav.MAV_MISSION_ACCEPTED, mtype)
            return
        now = time.monotonic()
        tr = _Transfer(mtype, int(m.count), m.get_srcSystem(), m.get_srcComponent(), last_progress_wall=now,
                       addr=self._reply_addr)
        if rej is not None:
            rej.remaining -= 1
            tr.fail_after, tr.fail_result = rej.after_items, rej.result
        self._transfer = tr
        self._request(tr, 0)

    def _on_mission_item(self, m: Any) -> None:  # float MISSION_ITEM: accept as INT
        self._item_received(m, int(round(m.x * 1e7)) if m.frame != FRAME_MISSION else int(m.x),
                            int(round(m.y * 1e7)) if m.frame != FRAME_MISSION else int(m.y))

    def _on_mission_item_int(self, m: Any) -> None:
        self._item_received(m, int(m.x), int(m.y))

    def _item_received(self, m: Any, x: int, y: int) -> None:
        mtype = int(getattr(m, "mission_type", 0))
        tr = self._transfer
        if tr is None or tr.mission_type != mtype:
            last = self._last_done
            if last and last[0] == mtype and m.seq == last[1] - 1 and time.monotonic() - last[3] < LAST_ITEM_ACK_WINDOW_S:
                self._ack(m, mav.MAV_MISSION_ACCEPTED, mtype)  # our ACK was lost: say it again
            return
        expected = len(tr.items)
        if m.seq < expected:
            return  # a duplicate (answer to a repeated request): ignore, as PX4 does
        if m.seq > expected:
            self._request(tr, expected)  # out of order: ask for the one we need
            return
        item = MissionItem(int(m.seq), int(m.frame), int(m.command), int(m.current), int(m.autocontinue),
                           float(m.param1), float(m.param2), float(m.param3), float(m.param4), x, y, float(m.z), mtype)
        err = self._validate(item)
        if err is not None:
            self._transfer = None
            self.uploads_rejected += 1
            self._event(f"upload rejected at item {m.seq}: result {err}")
            self._ack(m, err, mtype)
            return
        tr.items.append(item)
        tr.last_progress_wall = time.monotonic()
        if tr.fail_after is not None and len(tr.items) >= tr.fail_after:
            self._transfer = None
            self.uploads_rejected += 1
            self._event(f"upload failed after {len(tr.items)} of {tr.count} items (injected, result {tr.fail_result})")
            self._ack(m, tr.fail_result, mtype)
            return
        if len(tr.items) == tr.count:
            self._transfer = None
            self._commit(mtype, tr.items, tr.sysid)
            self._ack(m, mav.MAV_MISSION_ACCEPTED, mtype)
        else:
            self._request(tr, len(tr.items))

    def _validate(self, it: MissionItem) -> int | None:
        if it.frame not in _ACCEPTED_FRAMES:
            return mav.MAV_MISSION_UNSUPPORTED_FRAME
        if it.command not in _KNOWN_COMMANDS:
            return mav.MAV_MISSION_UNSUPPORTED
        if it.frame != FRAME_MISSION and it.command in _NAV_POSITION | {NAV_FENCE_POLYGON_VERTEX_INCLUSION, 5100}:
            if not -900_000_000 <= it.x <= 900_000_000:
                return mav.MAV_MISSION_INVALID_PARAM5_X
            if not -1_800_000_000 <= it.y <= 1_800_000_000:
                return mav.MAV_MISSION_INVALID_PARAM6_Y
            if not math.isfinite(it.z):
                return mav.MAV_MISSION_INVALID_PARAM7
        if it.command == NAV_WAYPOINT and (it.param1 < 0 or it.param2 < 0):
            return mav.MAV_MISSION_INVALID_PARAM1 if it.param1 < 0 else mav.MAV_MISSION_INVALID_PARAM2
        return None

    def _commit(self, mtype: int, items: list[MissionItem], sysid: int) -> None:
        """Replace a stored list at once (the mission is never half new)."""
        unchanged = mtype == MISSION_TYPE_MISSION and len(items) == len(self.missions[mtype]) and all(
            a.same_as(b) for a, b in zip(items, self.missions[mtype]))
        self.missions[mtype] = list(items)
        self._last_done = (mtype, len(items), sysid, time.monotonic())
        self.uploads_accepted += 1
        self._event(f"upload accepted: type {mtype}, {len(items)} items")
        if mtype != MISSION_TYPE_MISSION:
            self._fence_breached = False
            return
        if unchanged and self.index_after_upload == "keep_if_same" and items:
            self._event("identical mission re-uploaded: index kept (PX4 before PR 28775)")
            self._send_mission_current()
            return
        # PX4: a new mission restarts at item 0; in MISSION mode it is flown at once.
        self.current = 0
        self._hold_until = None
        if not items:
            self.mission_state = mav.MISSION_STATE_NO_MISSION
            if self.mode == MODE_MISSION:
                self._enter_hold()
        elif self.mode == MODE_MISSION:
            self.mission_state = mav.MISSION_STATE_ACTIVE
            self._phase = "climb" if self.landed and self.armed else None
        else:
            self.mission_state = mav.MISSION_STATE_NOT_STARTED
        self._send_mission_current()

    def _on_mission_request_list(self, m: Any) -> None:
        mtype = int(getattr(m, "mission_type", 0))
        if mtype not in self.missions:
            self._ack(m, mav.MAV_MISSION_UNSUPPORTED, mtype)
            return
        self._reply(self._enc.mission_count_encode(m.get_srcSystem(), m.get_srcComponent(), len(self.missions[mtype]), mtype))

    def _send_item(self, m: Any, seq: int) -> None:
        mtype = int(getattr(m, "mission_type", 0))
        items = self.missions.get(mtype, [])
        if not 0 <= seq < len(items):
            self._ack(m, mav.MAV_MISSION_INVALID_SEQUENCE, mtype)
            return
        it = items[seq]
        cur = int(mtype == MISSION_TYPE_MISSION and seq == min(self.current, len(items) - 1))
        self._reply(self._enc.mission_item_int_encode(m.get_srcSystem(), m.get_srcComponent(), it.seq, it.frame, it.command,
                                                     cur, it.autocontinue, it.param1, it.param2, it.param3, it.param4,
                                                     it.x, it.y, it.z, mtype))

    def _on_mission_request_int(self, m: Any) -> None:
        self._send_item(m, int(m.seq))

    def _on_mission_request(self, m: Any) -> None:
        self._send_item(m, int(m.seq))

    def _on_mission_ack(self, m: Any) -> None:
        pass  # end of a download

    def _on_mission_clear_all(self, m: Any) -> None:
        mtype = int(getattr(m, "mission_type", 0))
        if mtype == mav.MAV_MISSION_TYPE_ALL:
            for k in self.missions:
                self._commit(k, [], m.get_srcSystem())
        elif mtype in self.missions:
            self._commit(mtype, [], m.get_srcSystem())
        self._ack(m, mav.MAV_MISSION_ACCEPTED, mtype)

    def _set_current(self, seq: int) -> bool:
        items = self.missions[MISSION_TYPE_MISSION]
        if not 0 <= seq < len(items):
            self._statustext(f"set current: {seq} out of range", mav.MAV_SEVERITY_WARNING)
            return False
        self.current = seq
        self._hold_until = None
        if self.mission_state == mav.MISSION_STATE_COMPLETE or self.mode == MODE_MISSION:
            self.mission_state = mav.MISSION_STATE_ACTIVE if self.mode == MODE_MISSION else mav.MISSION_STATE_PAUSED
        self._event(f"current item set to {seq}")
        self._send_mission_current()
        return True

    def _on_mission_set_current(self, m: Any) -> None:
        self._set_current(int(m.seq))

    def _protocol_timers(self, now: float) -> None:
        tr = self._transfer
        if tr is None:
            return
        if now - tr.last_progress_wall > TRANSFER_TIMEOUT_S:
            self._transfer = None
            self._event(f"upload of type {tr.mission_type} timed out after {len(tr.items)}/{tr.count} items")
            self._send(self._enc.mission_ack_encode(tr.sysid, tr.compid, mav.MAV_MISSION_OPERATION_CANCELLED,
                                                    tr.mission_type), tr.addr)
        elif now - tr.last_request_wall > REQUEST_RETRY_S:
            self._request(tr, len(tr.items))

    def _send_mission_current(self) -> None:
        items = self.missions[MISSION_TYPE_MISSION]
        seq = min(self.current, max(len(items) - 1, 0))
        self._send(self._enc.mission_current_encode(seq, len(items), self.mission_state, 0))

    # ------------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> Any:
        value, ptype = self.params[name]
        index = list(self.params).index(name)
        if ptype == mav.MAV_PARAM_TYPE_INT32:  # PX4 packs int32 byte-wise into the float field
            fval = struct.unpack("<f", struct.pack("<i", int(value)))[0]
        else:
            fval = float(value)
        return self._enc.param_value_encode(name.encode(), fval, ptype, len(self.params), index)

    def _on_param_request_read(self, m: Any) -> None:
        name = m.param_id.decode() if isinstance(m.param_id, bytes) else m.param_id
        name = name.rstrip("\x00")
        if m.param_index >= 0:
            names = list(self.params)
            if m.param_index < len(names):
                self._reply(self._param_value(names[m.param_index]))
            return
        if name in self.params:
            self._reply(self._param_value(name))

    def _on_param_request_list(self, m: Any) -> None:
        for name in self.params:
            self._reply(self._param_value(name))

    def _on_param_set(self, m: Any) -> None:
        name = m.param_id.decode() if isinstance(m.param_id, bytes) else m.param_id
        name = name.rstrip("\x00")
        if name not in self.params:
            self._statustext(f"unknown parameter {name}", mav.MAV_SEVERITY_WARNING)
            return
        _, ptype = self.params[name]
        if ptype == mav.MAV_PARAM_TYPE_INT32:
            if m.param_type == mav.MAV_PARAM_TYPE_INT32:
                value: float = struct.unpack("<i", struct.pack("<f", m.param_value))[0]
            else:
                value = int(round(m.param_value))
        else:
            value = float(m.param_value)
        self.params[name] = (value, ptype)
        self._event(f"param {name} = {value}")
        self._send(self._param_value(name))

    # ------------------------------------------------------------------ commands
    def _cmd_ack(self, m: Any, command: int, result: int) -> None:
        self._reply(self._enc.command_ack_encode(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()))

    def _on_command_long(self, m: Any) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7)
        self._cmd_ack(m, m.command, self._command(m, int(m.command), p, mav.MAV_FRAME_GLOBAL, m.param5, m.param6))

    def _on_command_int(self, m: Any) -> None:
        p = (m.param1, m.param2, m.param3, m.param4, m.x * 1e-7, m.y * 1e-7, m.z)
        self._cmd_ack(m, m.command, self._command(m, int(m.command), p, int(m.frame), m.x * 1e-7, m.y * 1e-7))

    def _on_set_mode(self, m: Any) -> None:
        main, sub = (m.custom_mode >> 16) & 0xFF, (m.custom_mode >> 24) & 0xFF
        mode = mode_from_px4(main, sub)
        if mode is not None:
            self._set_mode(mode)

    def _command(self, m: Any, cmd: int, p: tuple, frame: int, lat: float, lon: float) -> int:
        A, D, U = mav.MAV_RESULT_ACCEPTED, mav.MAV_RESULT_DENIED, mav.MAV_RESULT_UNSUPPORTED
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                if self.battery < self.params["BAT_EMERGEN_THR"][0]:
                    self._statustext("Arming denied: battery", mav.MAV_SEVERITY_CRITICAL)
                    return D
                if not self.armed:
                    self.armed = True
                    self._armed_wall = time.monotonic()
                    self._landed_since = None
                    self._event("armed")
                    if self.mode == MODE_MISSION and self.missions[MISSION_TYPE_MISSION]:
                        self._phase = "climb"
                        self.mission_state = mav.MISSION_STATE_ACTIVE
                return A
            if not self.landed and int(p[1]) != 21196:
                return D
            self._disarm("commanded")
            return A
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            mode = mode_from_px4(int(p[1]), int(p[2]))
            if mode is None:
                return D
            return A if self._set_mode(mode) else D
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return D
            alt = p[6] - self.home[2] if math.isfinite(p[6]) else None
            return A if self._set_mode(MODE_TAKEOFF, takeoff_alt=alt) else D
        if cmd == mav.MAV_CMD_MISSION_START:
            if not self.missions[MISSION_TYPE_MISSION]:
                return D
            if p[0] > 0 and not self._set_current(int(p[0])):
                return D
            return A if self._set_mode(MODE_MISSION) else D
        if cmd == mav.MAV_CMD_DO_PAUSE_CONTINUE:
            return A if self._set_mode(MODE_MISSION if p[0] >= 0.5 else MODE_HOLD) else D
        if cmd == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return A if self._set_mode(MODE_RTL) else D
        if cmd == mav.MAV_CMD_NAV_LAND:
            return A if self._set_mode(MODE_LAND) else D
        if cmd == mav.MAV_CMD_DO_REPOSITION:
            if not self.armed or self.landed:
                return D
            if not (math.isfinite(lat) and math.isfinite(lon)) or (lat == 0 and lon == 0):
                n, e = self.n, self.e
            else:
                n, e = self._local(lat, lon)
            up = self.u
            if math.isfinite(p[6]):
                up = p[6] - self.home[2] if frame in (mav.MAV_FRAME_GLOBAL, mav.MAV_FRAME_GLOBAL_INT) else p[6]
            if p[0] > 0:
                self.speed_override = float(p[0])
            self._set_mode(MODE_HOLD)
            self._target = (n, e, up)
            self._target_yaw = math.degrees(p[3]) if math.isfinite(p[3]) else None
            self._event(f"reposition to n={n:.1f} e={e:.1f} up={up:.1f}")
            return A
        if cmd == mav.MAV_CMD_DO_SET_MISSION_CURRENT:
            return A if self._set_current(int(p[0])) else D
        if cmd == mav.MAV_CMD_DO_CHANGE_SPEED:
            if p[1] > 0:
                self.speed_override = float(p[1])
            return A
        if cmd == mav.MAV_CMD_DO_SET_HOME:
            if p[0] >= 0.5:
                lat_c, lon_c, alt_c = self._geodetic()
            else:
                lat_c, lon_c, alt_c = p[4], p[5], p[6]
            self._rehome(lat_c, lon_c, alt_c)
            return A
        if cmd in (mav.MAV_CMD_DO_MOUNT_CONTROL, DO_GIMBAL_MANAGER_PITCHYAW):
            self._gimbal(cmd, p)
            return A
        if cmd == mav.MAV_CMD_IMAGE_START_CAPTURE:
            self._capture(-1)
            return A
        if cmd in (mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAV_CMD_IMAGE_STOP_CAPTURE):
            return A
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            return A if self._send_requested(int(p[0])) else D
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            self._send_requested(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            return A
        if cmd == mav.MAV_CMD_GET_HOME_POSITION:
            self._send_requested(mav.MAVLINK_MSG_ID_HOME_POSITION)
            return A
        return U

    def _send_requested(self, msg_id: int) -> bool:
        if msg_id == mav.MAVLINK_MSG_ID_HOME_POSITION:
            self._send_home()
        elif msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | mav.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
                    | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
                    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT)
            self._send(self._enc.autopilot_version_encode(caps, (1 << 24) | (16 << 16) | (0 << 8) | 255, 0, 0, 0,
                                                          list(b"sitllite"), [0] * 8, [0] * 8, 0, 0,
                                                          zlib.crc32(f"sitl-lite:{self.port}".encode()), [0] * 18))
        elif msg_id == mav.MAVLINK_MSG_ID_MISSION_CURRENT:
            self._send_mission_current()
        elif msg_id in (mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                        mav.MAVLINK_MSG_ID_BATTERY_STATUS, mav.MAVLINK_MSG_ID_SYS_STATUS):
            self._next.clear()  # everything due now
        else:
            return False
        return True

    # ------------------------------------------------------------------ modes
    def _set_mode(self, mode: str, takeoff_alt: float | None = None) -> bool:
        if mode == MODE_MISSION:
            if not self.missions[MISSION_TYPE_MISSION]:
                self._statustext("Mission start denied: no mission", mav.MAV_SEVERITY_WARNING)
                return False
            self._phase = "climb" if (self.landed and self.armed) else None
            self._hold_until = None
            if self.current >= len(self.missions[MISSION_TYPE_MISSION]):
                self.mission_state = mav.MISSION_STATE_COMPLETE
            elif self.mission_state != mav.MISSION_STATE_COMPLETE:
                self.mission_state = mav.MISSION_STATE_ACTIVE
        elif mode == MODE_TAKEOFF:
            if not self.armed:
                return False
            alt = takeoff_alt if takeoff_alt is not None else self.params["MIS_TAKEOFF_ALT"][0]
            self._target = (self.n, self.e, max(self.u, float(alt)))
        elif mode == MODE_HOLD:
            self._enter_hold()
        elif mode == MODE_RTL:
            if self.landed:
                return False
            self._phase = "rtl_climb"
        if self.mode == MODE_MISSION and mode != MODE_MISSION and self.mission_state == mav.MISSION_STATE_ACTIVE:
            self.mission_state = mav.MISSION_STATE_PAUSED
        if mode != self.mode:
            self._event(f"mode {self.mode} -> {mode}")
        self.mode = mode
        self._next.pop("hb", None)  # announce the mode at once
        return True

    def _enter_hold(self) -> None:
        self._target = (self.n, self.e, self.u)
        self._target_yaw = None
        self.mode = MODE_HOLD

    def _disarm(self, why: str) -> None:
        if self.armed:
            self.armed = False
            self._event(f"disarmed ({why})")
        self.vn = self.ve = self.vu = 0.0
        if self.mode in (MODE_RTL, MODE_LAND, MODE_TAKEOFF):
            self._set_mode(MODE_HOLD)

    def _rehome(self, lat: float, lon: float, alt: float) -> None:
        n, e = self._local(lat, lon)
        up = alt - self.home[2]
        self.home = (float(lat), float(lon), float(alt))
        self.n -= n
        self.e -= e
        self.u -= up
        self._send_home()

    def _gimbal(self, cmd: int, p: tuple) -> None:
        if cmd == DO_GIMBAL_MANAGER_PITCHYAW:
            pitch, yaw = p[0], p[1]
        else:  # DO_MOUNT_CONTROL: param1 pitch, param3 yaw (degrees)
            pitch, yaw = p[0], p[2]
        if math.isfinite(pitch):
            self.gimbal_pitch = max(-90.0, min(30.0, float(pitch)))
        if math.isfinite(yaw):
            self.gimbal_yaw = _wrap180(float(yaw))
        self._next.pop("gimbal", None)

    def _capture(self, seq: int) -> None:
        lat, lon, alt = self._geodetic()
        cap = Capture(len(self.captures), self.sim_t, seq, lat, lon, alt, self.yaw, self.gimbal_pitch, self.gimbal_yaw)
        self.captures.append(cap)
        self._send(self._enc.camera_trigger_encode(int(self.sim_t * 1e6), cap.index))

    # ------------------------------------------------------------------ kinematics
    def _cruise(self) -> float:
        return self.speed_override if self.speed_override else float(self.params["MPC_XY_CRUISE"][0])

    def _fly_to(self, n: float, e: float, u: float, dt: float, *, vertical_first: bool = False,
                v_down: float | None = None) -> float:
        """Move towards (n, e, u) for ``dt`` sim seconds; returns the remaining distance."""
        dn, de, du = n - self.n, e - self.e, u - self.u
        dh = math.hypot(dn, de)
        acc = float(self.params["MPC_ACC_HOR"][0])
        if vertical_first and abs(du) > 0.5:
            dh_step = 0.0
        else:
            v = min(self._cruise(), math.sqrt(2.0 * acc * dh) + 0.5)
            dh_step = min(dh, v * dt)
        v_up = float(self.params["MPC_Z_VEL_MAX_UP"][0])
        v_dn = float(self.params["MPC_Z_VEL_MAX_DN"][0]) if v_down is None else v_down
        du_step = max(-v_dn * dt, min(v_up * dt, du))
        if dh > 1e-9 and dh_step > 0:
            self.vn, self.ve = dn / dh * dh_step / dt, de / dh * dh_step / dt
            self.n += dn / dh * dh_step
            self.e += de / dh * dh_step
            if dh > 0.5:
                self._turn(math.degrees(math.atan2(de, dn)), dt)
        else:
            self.vn = self.ve = 0.0
        self.vu = du_step / dt
        self.u += du_step
        return math.hypot(math.hypot(n - self.n, e - self.e), u - self.u)

    def _turn(self, yaw_deg: float, dt: float) -> None:
        d = _wrap180(yaw_deg - self.yaw)
        step = self.yaw_rate * dt
        self.yaw = _wrap180(self.yaw + max(-step, min(step, d)))

    def _hover(self, dt: float) -> None:
        if self._target is not None:
            self._fly_to(*self._target, dt)
        else:
            self.vn = self.ve = self.vu = 0.0
        if self._target_yaw is not None:
            self._turn(self._target_yaw, dt)

    def _step(self, dt: float, now: float) -> None:
        self.sim_t += dt
        # battery: full power in the air, a tenth armed on the ground
        if self.armed:
            p = self.power_w if not self.landed else 0.1 * self.power_w
            self.battery = max(0.0, self.battery - p * dt / (self.capacity_wh * 3600.0))
        if not self.armed:
            self.vn = self.ve = self.vu = 0.0
            return
        if self.landed and self._armed_wall is not None and self.mode not in (MODE_MISSION, MODE_TAKEOFF) \
                and now - self._armed_wall > float(self.params["COM_DISARM_PRFLT"][0]):
            self._disarm("no take-off (COM_DISARM_PRFLT)")
            return
        if self.mode == MODE_TAKEOFF:
            self.landed = False
            if self._target is None or self._fly_to(*self._target, dt) < 0.3:
                self._set_mode(MODE_HOLD)
        elif self.mode == MODE_HOLD or self.mode == MODE_POSCTL:
            if not self.landed:
                self._hover(dt)
        elif self.mode == MODE_MISSION:
            self._mission_step(dt)
        elif self.mode == MODE_RTL:
            self._rtl_step(dt)
        elif self.mode == MODE_LAND:
            self._land_step(dt)
        self._failsafes(now)

    def _land_step(self, dt: float, n: float | None = None, e: float | None = None) -> None:
        if self.landed:
            self._landed_check(dt)
            return
        v_land = float(self.params["MPC_LAND_SPEED"][0])
        v_down = float(self.params["MPC_Z_VEL_MAX_DN"][0]) if self.u > 10.0 else max(v_land, 1.0)
        tn, te = (self.n, self.e) if n is None else (n, e)
        self._fly_to(tn, te, -1.0, dt, v_down=v_down)
        if self.u <= 0.0:
            self.u = 0.0
            self.vn = self.ve = self.vu = 0.0
            self.landed = True
            self._landed_since = self.sim_t
            self._event("landed")

    def _landed_check(self, dt: float) -> None:
        if self._landed_since is None:
            self._landed_since = self.sim_t
        if self.sim_t - self._landed_since >= float(self.params["COM_DISARM_LAND"][0]):
            self._disarm("landed (COM_DISARM_LAND)")

    def _rtl_step(self, dt: float) -> None:
        ret_alt = max(float(self.params["RTL_RETURN_ALT"][0]), self.u)
        if self._phase == "rtl_climb":
            if self._fly_to(self.n, self.e, ret_alt, dt) < 0.5 or math.hypot(self.n, self.e) < 2.0:
                self._phase = "rtl_cruise"
        elif self._phase == "rtl_cruise":
            if self._fly_to(0.0, 0.0, self.u, dt) < 0.5:
                self._phase = "rtl_land"
        else:
            self._land_step(dt, 0.0, 0.0)

    def _mission_step(self, dt: float) -> None:
        items = self.missions[MISSION_TYPE_MISSION]
        if self.mission_state == mav.MISSION_STATE_COMPLETE or self.current >= len(items):
            if not self.landed:
                self._hover(dt)
            return
        if self._phase == "climb":  # PX4's own take-off before the first item
            # PX4 calculate_takeoff_altitude: max(first position item, MIS_TAKEOFF_ALT)
            first = next((it for it in items[self.current:] if it.command in _NAV_POSITION), None)
            alt = float(self.params["MIS_TAKEOFF_ALT"][0])
            if first is not None and first.command != NAV_LAND:
                alt = max(alt, self._item_target(first)[2])
            self.landed = False
            if self._fly_to(self.n, self.e, alt, dt) < 0.3:
                self._phase = None
            return
        it = items[self.current]
        if it.command in _NAV_POSITION and it.command != NAV_LAND:
            n, e, up = self._item_target(it)
            if it.command == NAV_TAKEOFF:
                n, e = self.n, self.e
                up = max(up, self.u)
                self.landed = False
            if self._hold_until is None:
                accept = it.param2 if (it.command == NAV_WAYPOINT and it.param2 > 0) else float(self.params["NAV_ACC_RAD"][0])
                dist = self._fly_to(n, e, up, dt, vertical_first=it.command == NAV_TAKEOFF)
                if dist <= max(accept, 0.3) and abs(up - self.u) < 0.5:
                    hold = it.param1 if it.command in (NAV_WAYPOINT, NAV_LOITER_TIME) else 0.0
                    if it.command == NAV_LOITER_UNLIM:
                        hold = math.inf
                    self._hold_until = self.sim_t + max(0.0, hold)
                    self._target = (n, e, up)
            else:
                self._fly_to(*self._target, dt)
            if it.command == NAV_WAYPOINT and math.isfinite(it.param4) and self._hold_until is not None:
                self._turn(it.param4, dt)
            if self._hold_until is not None and self.sim_t >= self._hold_until:
                self._advance()
        elif it.command == NAV_LAND:
            n, e, _ = self._item_target(it)
            if math.hypot(n - self.n, e - self.e) > 1.0 and not self.landed:
                self._fly_to(n, e, self.u, dt)
            else:
                self._land_step(dt, n, e)
                if self.landed:
                    self._advance()
        elif it.command == NAV_RETURN_TO_LAUNCH:
            if not (self._phase or "").startswith("rtl"):
                self._phase = "rtl_climb"
            self._rtl_step(dt)
            if self.landed:
                self._phase = None
                self._advance()
        elif it.command == NAV_DELAY:
            if self._hold_until is None:
                self._hold_until = self.sim_t + max(0.0, it.param1)
            self._hover(dt)
            if self.sim_t >= self._hold_until:
                self._advance()
        else:  # DO / condition items act at once, in order
            self._do_item(it)
            self._advance()

    def _do_item(self, it: MissionItem) -> None:
        if it.command == DO_CHANGE_SPEED and it.param2 > 0:
            self.speed_override = float(it.param2)
        elif it.command in (DO_MOUNT_CONTROL, DO_GIMBAL_MANAGER_PITCHYAW):
            self._gimbal(it.command, (it.param1, it.param2, it.param3, it.param4))
        elif it.command == IMAGE_START_CAPTURE:
            self._capture(it.seq)
        elif it.command == CONDITION_YAW:
            self._target_yaw = it.param1

    def _advance(self) -> None:
        items = self.missions[MISSION_TYPE_MISSION]
        seq = self.current
        self._send(self._enc.mission_item_reached_encode(seq))
        self._hold_until = None
        self._target = (self.n, self.e, self.u)
        self.current = seq + 1
        if self.current >= len(items):
            self.mission_state = mav.MISSION_STATE_COMPLETE
            self._event("mission complete")
        self._send_mission_current()

    def _failsafes(self, now: float) -> None:
        # data link loss
        dll = int(self.params["NAV_DLL_ACT"][0])
        if dll and self._last_gcs_hb is not None and not self._dll_failsafe and not self.landed \
                and now - self._last_gcs_hb > float(self.params["COM_DL_LOSS_T"][0]):
            self._dll_failsafe = True
            self._event("failsafe: data link lost")
            self._set_mode({1: MODE_HOLD, 2: MODE_RTL, 3: MODE_LAND}.get(dll, MODE_HOLD))
        # battery
        crit = float(self.params["BAT_CRIT_THR"][0])
        for name, thr in (("low", float(self.params["BAT_LOW_THR"][0])), ("critical", crit),
                          ("emergency", float(self.params["BAT_EMERGEN_THR"][0]))):
            if self.battery <= thr and name not in self._bat_warned:
                self._bat_warned.add(name)
                self._statustext(f"Battery {name}: {self.battery:.0%}", mav.MAV_SEVERITY_CRITICAL)
                self._event(f"battery {name}")
                act = int(self.params["COM_LOW_BAT_ACT"][0])
                if not self.landed and ((name == "critical" and act in (2, 3)) or name == "emergency" and act):
                    self._set_mode(MODE_LAND if (act == 3 or name == "emergency") else MODE_RTL)
        # geofence
        if not self.landed and self.mode not in (MODE_RTL, MODE_LAND):
            breach = self._fence_breach()
            if breach and not self._fence_breached:
                self._fence_breached = True
                self._statustext(f"Geofence breached: {breach}", mav.MAV_SEVERITY_CRITICAL)
                self._event(f"geofence breach: {breach}")
                act = int(self.params["GF_ACTION"][0])
                if act in (2, 3, 5):
                    self._set_mode({2: MODE_HOLD, 3: MODE_RTL, 5: MODE_LAND}[act])
            elif not breach:
                self._fence_breached = False

    def _fence_breach(self) -> str | None:
        vmax = float(self.params["GF_MAX_VER_DIST"][0])
        if vmax > 0 and self.u > vmax:
            return f"altitude {self.u:.0f} m > {vmax:.0f} m"
        hmax = float(self.params["GF_MAX_HOR_DIST"][0])
        if hmax > 0 and math.hypot(self.n, self.e) > hmax:
            return "distance from home"
        fence = self.missions[MISSION_TYPE_FENCE]
        i = 0
        inclusions, inside_any = 0, False
        while i < len(fence):
            it = fence[i]
            if it.command in (NAV_FENCE_POLYGON_VERTEX_INCLUSION, NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
                k = max(3, int(it.param1))
                poly = [self._local(v.x * 1e-7, v.y * 1e-7) for v in fence[i:i + k]]
                inside = _point_in_polygon(self.n, self.e, poly)
                if it.command == NAV_FENCE_POLYGON_VERTEX_INCLUSION:
                    inclusions += 1
                    inside_any |= inside
                elif inside:
                    return "inside an exclusion polygon"
                i += k
            elif it.command == NAV_FENCE_CIRCLE_INCLUSION:
                cn, ce = self._local(it.x * 1e-7, it.y * 1e-7)
                inclusions += 1
                inside_any |= math.hypot(self.n - cn, self.e - ce) <= it.param1
                i += 1
            else:
                i += 1
        if inclusions and not inside_any:
            return "outside the inclusion fence"
        return None

    # ------------------------------------------------------------------ telemetry
    def _due(self, key: str, period: float, now: float) -> bool:
        t = self._next.get(key)
        if t is None or now >= t:
            self._next[key] = now + period
            return True
        return False

    def _send_home(self) -> None:
        lat, lon, alt = self.home
        self._send(self._enc.home_position_encode(int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)),
                                                  0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
                                                  int(self.sim_t * 1e6)))

    def _telemetry(self, now: float) -> None:
        ms = int(self.sim_t * 1000) & 0xFFFFFFFF
        if self._due("pos", 0.1, now):
            lat, lon, alt = self._geodetic()
            self._send(self._enc.global_position_int_encode(
                ms, int(round(lat * 1e7)), int(round(lon * 1e7)), int(round(alt * 1000)), int(round(self.u * 1000)),
                int(self.vn * 100), int(self.ve * 100), int(-self.vu * 100), int((self.yaw % 360.0) * 100)))
            # the local frame's origin is home (HOME_POSITION x = y = z = 0), as PX4's EKF origin on the ground
            self._send(self._enc.local_position_ned_encode(ms, self.n, self.e, -self.u, self.vn, self.ve, -self.vu))
            pitch = -math.radians(min(15.0, 1.5 * math.hypot(self.vn, self.ve)))  # nose down when moving
            roll, yaw = 0.0, math.radians(self.yaw)
            self._send(self._enc.attitude_encode(ms, roll, pitch, yaw, 0.0, 0.0, 0.0))
            self._send(self._enc.attitude_quaternion_encode(ms, *_quat(roll, pitch, yaw), 0.0, 0.0, 0.0, [0.0] * 4))
        if self._due("gimbal", 0.2, now):
            self._send(self._enc.mount_orientation_encode(ms, 0.0, self.gimbal_pitch, self.gimbal_yaw,
                                                          (self.yaw + self.gimbal_yaw) % 360.0))
            q = _quat(0.0, math.radians(self.gimbal_pitch), math.radians(self.gimbal_yaw))
            self._send(self._enc.gimbal_device_attitude_status_encode(
                0, 0, ms, mav.GIMBAL_DEVICE_FLAGS_YAW_IN_VEHICLE_FRAME, list(q), math.nan, math.nan, math.nan, 0,
                math.nan, math.nan, mav.MAV_COMP_ID_GIMBAL))
        if self._due("slow", 0.5, now):
            volt = 14.0 + 2.8 * self.battery
            amps = (self.power_w if (self.armed and not self.landed) else 0.1 * self.power_w if self.armed else 2.0) / volt
            rem = int(round(self.battery * 100))
            sensors = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
                       | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | mav.MAV_SYS_STATUS_SENSOR_GPS
                       | mav.MAV_SYS_STATUS_SENSOR_BATTERY | mav.MAV_SYS_STATUS_PREARM_CHECK)
            health = sensors
            if self.battery < float(self.params["BAT_CRIT_THR"][0]):
                health &= ~mav.MAV_SYS_STATUS_SENSOR_BATTERY
            if self.battery < float(self.params["BAT_EMERGEN_THR"][0]):
                health &= ~mav.MAV_SYS_STATUS_PREARM_CHECK
            self._send(self._enc.sys_status_encode(sensors, sensors, health, 200, int(volt * 1000), int(amps * 100), rem,
                                                   0, 0, 0, 0, 0, 0))
            cons_wh = (1.0 - self.battery) * self.capacity_wh
            charge = mav.MAV_BATTERY_CHARGE_STATE_OK
            for thr, cs in ((self.params["BAT_LOW_THR"][0], mav.MAV_BATTERY_CHARGE_STATE_LOW),
                            (self.params["BAT_CRIT_THR"][0], mav.MAV_BATTERY_CHARGE_STATE_CRITICAL),
                            (self.params["BAT_EMERGEN_THR"][0], mav.MAV_BATTERY_CHARGE_STATE_EMERGENCY)):
                if self.battery <= thr:
                    charge = cs
            t_rem = int(self.battery * self.capacity_wh * 3600.0 / self.power_w)
            self._send(self._enc.battery_status_encode(
                0, mav.MAV_BATTERY_FUNCTION_ALL, mav.MAV_BATTERY_TYPE_LIPO, 2500, [int(volt * 1000)] + [65535] * 9,
                int(amps * 100), int(cons_wh / volt * 1000), int(cons_wh * 36), rem, t_rem, charge, [0] * 4, 0, 0))
            lat, lon, alt = self._geodetic()
            self._send(self._enc.gps_raw_int_encode(int(self.sim_t * 1e6), mav.GPS_FIX_TYPE_3D_FIX, int(round(lat * 1e7)),
                                                    int(round(lon * 1e7)), int(round(alt * 1000)), 80, 120,
                                                    int(math.hypot(self.vn, self.ve) * 100), int((self.yaw % 360) * 100),
                                                    12, 0, 500, 800, 200, 0, 0))
            landed_state = mav.MAV_LANDED_STATE_ON_GROUND if self.landed else (
                mav.MAV_LANDED_STATE_TAKEOFF if self.vu > 0.3 and self.u < 3 else
                mav.MAV_LANDED_STATE_LANDING if self.vu < -0.3 and self.mode in (MODE_LAND, MODE_RTL) else
                mav.MAV_LANDED_STATE_IN_AIR)
            self._send(self._enc.extended_sys_state_encode(mav.MAV_VTOL_STATE_MC, landed_state))
            self._send_mission_current()
        if self._due("home", 0.5, now):
            self._send_home()
        # last, so that MAVSDK (which reports health and mode on HEARTBEAT) sees this tick's SYS_STATUS;
        # 5 Hz until a ground station is heard (quick discovery), then PX4's 1 Hz
        if self._due("hb", 1.0 if self._last_gcs_hb is not None else 0.2, now):
            base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
            if self.mode != MODE_POSCTL:
                base |= mav.MAV_MODE_FLAG_AUTO_ENABLED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
            if self.armed:
                base |= mav.MAV_MODE_FLAG_SAFETY_ARMED
            status = mav.MAV_STATE_ACTIVE if self.armed else mav.MAV_STATE_STANDBY
            self._send(self._enc.heartbeat_encode(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                                  px4_custom_mode(self.mode), status))


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """ZYX Euler (radians) -> quaternion (w, x, y, z), MAVLink order."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _point_in_polygon(n: float, e: float, poly: list[tuple[float, float]]) -> bool:
    inside = False
    k = len(poly)
    for i in range(k):
        (n1, e1), (n2, e2) = poly[i], poly[(i + 1) % k]
        if (e1 > e) != (e2 > e):
            t = (e - e1) / (e2 - e1)
            if n < n1 + t * (n2 - n1):
                inside = not inside
    return inside


def sitl_from_config(config: Any = None, *, scene: Path | None = None, port: int = 14540,
                     speedup: float | None = None, **kwargs: Any) -> SitlLite:
    """Build an emulator from a ``RevisitConfig`` (vehicle envelope, battery, speed-up)
    with home at the scene bundle's origin (see ``_home_from``)."""
    v = getattr(config, "vehicle", None)
    sim = getattr(config, "simulation", None)
    opts: dict[str, Any] = {}
    if v is not None:
        opts.update(cruise_speed_m_s=v.cruise_speed_m_s, climb_speed_m_s=v.climb_speed_m_s,
                    max_accel_m_s2=v.max_accel_m_s2, yaw_rate_deg_s=v.yaw_rate_deg_s,
                    takeoff_altitude_m=v.takeoff_altitude_m, battery_capacity_wh=v.battery_capacity_wh,
                    power_w=v.power_w, system_id=v.system_id)
    if sim is not None:
        opts["seed"] = sim.seed
    opts.update(kwargs)
    sp = speedup if speedup is not None else (sim.speedup if sim is not None else 1.0)
    return SitlLite(port, home=_home_from(config, scene), speedup=sp, **opts)


def run_sitl_lite(config: Path | None = None, scene: Path | None = None, port: int = 14540, speedup: float = 1.0,
                  *, extra_ports: Sequence[int] = (), duration_s: float | None = None) -> None:
    """``revisit sitl-lite``: run the emulator until Ctrl-C (or ``duration_s``), showing
    the vehicle state with rich. ``extra_ports``: more UDP ports on 127.0.0.1 that get the
    telemetry (a camera node reading the pose), like PX4 SITL's extra MAVLink instances."""
    from rich.console import Console
    from rich.live import Live

    from mission.config import load_config
    from mission.errors import RevisitError

    if not 1 <= port <= 65535:
        raise RevisitError(f"--port must be 1..65535, got {port}")
    if speedup <= 0:
        raise RevisitError(f"--speedup must be > 0, got {speedup}")
    cfg = load_config(config)
    console = Console()
    sim = sitl_from_config(cfg, scene=scene, port=port, speedup=speedup, extra_ports=extra_ports)
    console.print(f"[bold yellow]{BANNER}[/]")
    lat, lon, alt = sim.home
    console.print(f"home {lat:.6f}, {lon:.6f}, {alt:.1f} m AMSL; sending to udp://127.0.0.1:{port} "
                  f"(MAVSDK: udpin://0.0.0.0:{port}); speed-up x{speedup:g}. Ctrl-C stops.")
    end = None if duration_s is None else time.monotonic() + duration_s
    sim.start()
    try:
        with Live(console=console, refresh_per_second=4, transient=False) as live:
            while end is None or time.monotonic() < end:
                s = sim.state()
                live.update(f"t={s.sim_time_s:7.1f}s {s.mode:8s} {'ARMED' if s.armed else 'disarmed':8s} "
                            f"{'landed' if s.landed else 'in air':7s} alt {s.rel_alt_m:6.1f} m  "
                            f"item {s.mission_current}/{s.mission_count}  battery {s.battery_pct:5.1f}%  "
                            f"gimbal {s.gimbal_pitch_deg:+.0f}/{s.gimbal_yaw_deg:+.0f}  captures {s.captures}")
                time.sleep(0.25)
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
        console.print("sitl-lite stopped")
