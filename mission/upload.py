"""Views as mission items, and the mid-flight waypoint-replacement transaction.

How views map to mission items (docs/controller.md, 'Rolling segment'). The vehicle
always holds a short *segment*: the stop it must fly to now, then the next few stops of
the plan (the remaining prior path, so that a ground station that goes quiet leaves the
vehicle hovering on the plan, not somewhere else). Per stop:

    [DO_GIMBAL_MANAGER_PITCHYAW]     gimbal rig only: pitch -(90 - tilt), before the leg
    NAV_WAYPOINT  hold = HOLD_S      yaw = heading (0 for the five-camera rig); the
                                     vehicle stops and *waits* here
    IMAGE_START_CAPTURE              the autopilot's own trigger (CAMERA_TRIGGER, geotag)

The hold is long (``HOLD_S``): the controller, not a timer, decides when a stop is done.
At arrival it requests the capture over Zenoh, and as soon as the frames are in it
*releases* the stop with ``set_current(capture item)``, so the vehicle flies on to the
next stop of the segment while perception and the planner run. When the planner's next
stop is not the one the vehicle is flying to (or the segment runs short), a new segment
is uploaded while the vehicle flies -- a transaction (``SegmentUploader.replace``):

1. the envelope check of the new segment (``mission.safety``) -- refused: nothing sent;
2. MissionRaw upload, confirmed by a download round-trip (``mission.vehicle``); the
   autopilot swaps missions atomically on the last MISSION_ACK, so a failed, partial or
   rejected upload leaves the old segment flying; it is retried with back-off;
3. switch: every segment starts with the stop the vehicle must fly to *now*, so index 0
   is always the safe index. PX4 resets the index to 0 on a completed upload (PX4 PR
   28775; before it an identical re-upload kept the old index, and a mission without a
   ``current`` flag could fly an old item, PX4 issue 14981): the controller does not
   rely on either and, after the verified upload, commands ``set_current(0)`` unless
   telemetry already shows item 0, then waits until MISSION_CURRENT reports 0 of the new
   count before it trusts the new segment.
"""

from __future__ import annotations

import asyncio
import logging
import math
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import numpy as np

from mission import mission_items as mi

log = logging.getLogger("revisit.upload")

HOLD_S = 3600.0          #: waypoint hold; the controller releases each stop itself
ACCEPT_RADIUS_M = 1.0    #: waypoint acceptance radius


@dataclass
class SegmentStop:
    """One capture stop of a segment: planner ``stop`` id, ``position (3,)`` ENU,
    ``yaw_deg`` of the vehicle, ``gimbal_pitch_deg`` (None: no gimbal item)."""

    stop: int
    position: np.ndarray
    yaw_deg: float
    gimbal_pitch_deg: float | None = None
    mode: str = "prior"


@dataclass
class Segment:
    """Mission items of a segment and where each stop's items are."""

    stops: list[SegmentStop]
    items: list[mi.MissionItem]
    wp_index: list[int]
    release_index: list[int]
    uid: int = 0

    def position_of(self, stop: int) -> int | None:
        """Index in ``stops`` of planner stop ``stop`` (None if absent)."""
        for k, s in enumerate(self.stops):
            if s.stop == stop:
                return k
        return None

    @property
    def waypoints(self) -> np.ndarray:
        return np.array([s.position for s in self.stops]).reshape(-1, 3)

    def to_record(self) -> dict:
        return {"uid": self.uid, "stops": [int(s.stop) for s in self.stops], "n_items": len(self.items),
                "wp_index": self.wp_index, "release_index": self.release_index}


def _amsl(item: mi.MissionItem) -> mi.MissionItem:
    """The same waypoint with ``z`` as metres AMSL (MAV_FRAME_GLOBAL_INT), rounded to the
    float32 the wire carries (so the items compare equal to what the vehicle holds)."""
    return replace(item, frame=mi.FRAME_GLOBAL_INT, z=float(np.float32(item.z)))


def build_segment(stops: list[SegmentStop], geo, home_enu: np.ndarray, *, uid: int = 0,
                  climb_to: float | None = None, hold_s: float = HOLD_S) -> Segment:
    """Mission items of ``stops`` (ENU -> WGS84 through ``geo``). Waypoint altitudes are
    AMSL (MAV_FRAME_GLOBAL_INT), not relative to home: PX4 re-sets its home when it
    arms, with the altitude its estimator has then (PX4 SITL SIH: 2.8 m below the home
    read before arming), and a relative altitude computed from the earlier home put
    every stop that far off. ``home_enu`` places the climb waypoint. ``climb_to``: ENU
    height of a first waypoint straight above home (the first segment after take-off:
    climb vertically, then fly level)."""
    if not stops:
        raise ValueError("a segment needs at least one stop")
    home = np.asarray(home_enu, dtype=np.float64).reshape(3)
    items: list[mi.MissionItem] = []
    if climb_to is not None:
        lla = geo.enu2geodetic(np.array([[home[0], home[1], climb_to]]))[0]
        items.append(_amsl(mi.waypoint(lla[0], lla[1], float(lla[2]), hold_s=0.0, accept_radius_m=ACCEPT_RADIUS_M)))
    lla = geo.enu2geodetic(np.array([s.position for s in stops]))
    wp_index, release_index = [], []
    for s, (lat, lon, alt) in zip(stops, lla):
        if s.gimbal_pitch_deg is not None:
            items.append(mi.gimbal_pitch_yaw(float(s.gimbal_pitch_deg), 0.0))
        wp_index.append(len(items))
        yaw = float(s.yaw_deg) % 360.0
        yaw = yaw - 360.0 if yaw > 180.0 else yaw
        items.append(_amsl(mi.waypoint(float(lat), float(lon), float(alt), hold_s=hold_s,
                                       accept_radius_m=ACCEPT_RADIUS_M, yaw_deg=yaw)))
        release_index.append(len(items))
        items.append(mi.image_capture(1))
    return Segment(list(stops), mi.renumber(items), wp_index, release_index, uid)


@dataclass
class UploadOutcome:
    ok: bool
    attempts: int
    errors: list[str] = field(default_factory=list)
    switched: bool = False
    index_was: int | None = None


class SegmentUploader:
    """The replacement transaction over a ``mission.vehicle.Vehicle`` (or any object with
    the same ``upload_mission`` / ``set_current`` / ``state`` / ``wait_for`` calls).

    ``record(kind, **fields)`` journals each step; ``before_attempt()`` (a coroutine
    function) runs before each attempt (the controller waits there for a lost link). ``active`` is the segment the vehicle
    holds (known from a verified upload), ``None`` before the first."""

    def __init__(self, vehicle: Any, record: Callable[..., Any] | None = None, *, attempts: int = 4,
                 backoff_s: float = 0.3, switch_timeout_s: float = 5.0,
                 before_attempt: Callable[[], Any] | None = None) -> None:
        self.vehicle = vehicle
        self.before_attempt = before_attempt
        self.record = record or (lambda kind, **kw: None)
        self.attempts = int(attempts)
        self.backoff_s = float(backoff_s)
        self.switch_timeout_s = float(switch_timeout_s)
        self.active: Segment | None = None
        self.uploads_ok = 0
        self.uploads_failed = 0
        self.in_flight_uploads = 0

    async def replace(self, segment: Segment, *, in_flight: bool = True) -> UploadOutcome:
        """Upload ``segment``, verify, switch to item 0. On failure the old segment
        stays ``active`` (and flying) and the outcome says why."""
        from mission.vehicle import UploadRejected, VehicleError

        out = UploadOutcome(False, 0)
        for attempt in range(1, self.attempts + 1):
            out.attempts = attempt
            if self.before_attempt is not None:  # e.g. wait for a lost link first
                await self.before_attempt()
            try:
                await self.vehicle.upload_mission(segment.items, verify=True, attempts=2)
            except UploadRejected as exc:
                out.errors.append(f"rejected: {exc.result}")
                self.record("upload_failed", segment=segment.uid, attempt=attempt, reason="rejected", result=exc.result)
            except VehicleError as exc:
                out.errors.append(str(exc))
                self.record("upload_failed", segment=segment.uid, attempt=attempt, reason="unconfirmed", error=str(exc))
            else:
                out.ok = True
                break
            self.uploads_failed += 1
            await asyncio.sleep(self.backoff_s * attempt)
        if not out.ok:
            self.record("upload_abandoned", segment=segment.uid, attempts=out.attempts, errors=out.errors,
                        active=None if self.active is None else self.active.uid)
            return out
        self.uploads_ok += 1
        if in_flight:
            self.in_flight_uploads += 1
        self.active = segment
        st = self.vehicle.state()
        out.index_was = int(st.mission_current)
        out.switched = await self.switch_to_start(segment)
        self.record("upload", segment=segment.uid, attempts=out.attempts, in_flight=in_flight,
                    index_after_upload=out.index_was, switched=out.switched, **segment.to_record())
        return out

    async def switch_to_start(self, segment: Segment) -> bool:
        """Make item 0 current and wait until telemetry confirms it. True when
        ``set_current(0)`` had to be sent (the autopilot kept another index).

        Confirmed = MISSION_CURRENT reports the new count and an index between 0 and the
        first stop's waypoint (a gimbal item before it is done at once and the index
        moves on to the waypoint)."""
        from mission.vehicle import VehicleError

        n = len(segment.items)
        first_wp = segment.wp_index[0] if segment.wp_index else 0

        def reset(s) -> bool:
            return s.mission_total == n and s.mission_current == 0

        def at_start(s) -> bool:
            return s.mission_total == n and 0 <= s.mission_current <= first_wp

        try:
            await self.vehicle.wait_for(reset, 0.6 if first_wp == 0 else 0.3, "item 0 of the new segment")
            return False
        except VehicleError:
            pass
        for _ in range(3):
            try:
                await self.vehicle.set_current(0)
                await self.vehicle.wait_for(at_start, self.switch_timeout_s, "item 0 of the new segment")
                return True
            except VehicleError as exc:
                log.warning("switch to item 0: %s", exc)
        raise VehicleError("the vehicle did not switch to item 0 of the new segment")


def gimbal_pitch(tilt_deg: float) -> float:
    """Gimbal pitch of a view tilted ``tilt_deg`` from nadir (planning.view convention)."""
    return -(90.0 - float(tilt_deg))


def wrap180(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def yaw_error(a: float, b: float) -> float:
    return abs(wrap180(a - b)) if math.isfinite(a) and math.isfinite(b) else math.inf
