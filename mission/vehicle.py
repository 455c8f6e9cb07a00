"""The vehicle adapter: the ONLY module that imports mavsdk (the 4.x native asyncio binding).

A small, typed, async facade over MAVSDK's System and its plugins (MissionRaw,
Telemetry, Action, Param) for the mission controller (architecture.md:
``mission.vehicle``). A binding change touches this file only.

- ``Vehicle.connect(url, timeout)``: discovery of the first autopilot system on the URL
  (``udpin://0.0.0.0:14540`` for PX4 SITL and sitl-lite, ``udpout://``, ``tcpout://``,
  ``serial:///dev/ttyUSB0:57600``).
- Telemetry: a background task per MAVSDK stream keeps one ``VehicleState``;
  ``state()`` returns a frozen snapshot, ``states()`` streams snapshots (one per
  position update), ``wait_for(predicate, timeout)`` waits for a condition.
- Missions as ``mission.mission_items.MissionItem`` (plain MISSION_ITEM_INT values).
  ``upload_mission`` is a transaction: upload with MissionRaw, then confirm the
  vehicle holds exactly what was sent by a download round-trip; an unconfirmed upload
  (timeout, lost final MISSION_ACK, protocol error) is checked by download and retried;
  an explicit rejection (MISSION_ACK DENIED, INVALID...) raises ``UploadRejected`` at
  once. The autopilot keeps flying its old mission whenever the upload fails.
- Mission progress from the autopilot's own MISSION_CURRENT (seq, total, mission_state),
  read raw through MavlinkDirect: ``mission_current`` is the item flown, ``mission_total``
  once MISSION_STATE_COMPLETE. (MAVSDK's mission_progress also counts MISSION_ITEM_REACHED,
  which PX4 repeats at 1 Hz for the last item reached: its ``current`` jumps back and
  forth, e.g. after a ``set_current`` past an unfinished hold.)
- Actions: arm, disarm, takeoff, start / pause mission, set_current, goto_location,
  return_to_launch, land, hold; parameters; geofence (FENCE polygon + GF_MAX_VER_DIST).
Every failure is a ``VehicleError`` (or a subclass) with a message naming the call.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import time
from dataclasses import dataclass, replace
from typing import Any, AsyncIterator, Awaitable, Callable, Sequence

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkDirectError
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkMessage as _DirectMessage
from mavsdk.asyncio.plugins.mission_raw import MissionItem as _RawItem
from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync, MissionRawError
from mavsdk.asyncio.plugins.param import ParamAsync, ParamError
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from mission.errors import RevisitError
from mission.mission_items import (
    MISSION_TYPE_MISSION,
    NAV_COMMANDS,
    MissionItem,
    fence_polygon,
    renumber,
    same_mission,
)

log = logging.getLogger("revisit.vehicle")
_mavsdk_log = logging.getLogger("revisit.mavsdk")


class VehicleError(RevisitError):
    """A vehicle call that failed; ``result`` is the autopilot / MAVSDK result name."""

    def __init__(self, message: str, result: str | None = None) -> None:
        super().__init__(message)
        self.result = result


class VehicleTimeout(VehicleError):
    """No answer in time (link down, vehicle busy)."""


class UploadRejected(VehicleError):
    """The autopilot refused an upload (MISSION_ACK with an error); its old mission stands."""


@dataclass(frozen=True)
class VehicleState:
    """A telemetry snapshot. Angles in degrees, altitudes in metres (abs = AMSL,
    rel = above home), ``mission_current`` = index of the item being flown
    (== ``mission_total`` once the last item was reached), -1 when unknown."""

    time_s: float = 0.0
    connected: bool = False
    lat_deg: float = math.nan
    lon_deg: float = math.nan
    abs_alt_m: float = math.nan
    rel_alt_m: float = math.nan
    roll_deg: float = math.nan
    pitch_deg: float = math.nan
    yaw_deg: float = math.nan
    battery_pct: float = math.nan
    battery_v: float = math.nan
    gps_fix: int = 0            # 0 none, 1 no fix, 2 2D, 3 3D, 4 DGPS, 5/6 RTK
    satellites: int = 0
    flight_mode: str = "UNKNOWN"  # READY TAKEOFF HOLD MISSION RETURN_TO_LAUNCH LAND OFFBOARD POSCTL ...
    armed: bool = False
    in_air: bool = False
    mission_current: int = -1
    mission_total: int = -1
    home_lat_deg: float = math.nan
    home_lon_deg: float = math.nan
    home_abs_alt_m: float = math.nan
    global_position_ok: bool = False
    home_position_ok: bool = False
    armable: bool = False

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.lat_deg) and math.isfinite(self.lon_deg)

    @property
    def has_home(self) -> bool:
        return math.isfinite(self.home_lat_deg) and math.isfinite(self.home_lon_deg)

    @property
    def mission_finished(self) -> bool:
        return self.mission_total > 0 and self.mission_current >= self.mission_total


_MAVSDK_LOG_HOOKED = False


def _hook_mavsdk_logging() -> None:
    """Send MAVSDK's own log lines to Python logging (``revisit.mavsdk``) instead of stdout."""
    global _MAVSDK_LOG_HOOKED
    if _MAVSDK_LOG_HOOKED:
        return
    try:
        from mavsdk.logging import LogLevel, log_subscribe
    except ImportError:  # pragma: no cover - binding without log hooks
        return
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level: Any, message: str, file: str | None, line: int) -> bool:
        _mavsdk_log.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(handler)
    _MAVSDK_LOG_HOOKED = True


def _to_raw(it: MissionItem) -> _RawItem:
    return _RawItem(it.seq, it.frame, it.command, it.current, it.autocontinue, float(it.param1), float(it.param2),
                    float(it.param3), float(it.param4), int(it.x), int(it.y), float(it.z), it.mission_type)


def _from_raw(r: Any) -> MissionItem:
    return MissionItem(int(r.seq), int(r.frame), int(r.command), int(r.current), int(r.autocontinue), float(r.param1),
                       float(r.param2), float(r.param3), float(r.param4), int(r.x), int(r.y), float(r.z),
                       int(r.mission_type))


# PX4's navigator applies a PARAM_SET on its next parameter_update; a command that depends on
# the new value waits this long after the read-back (see ``Vehicle.takeoff``).
TAKEOFF_PARAM_SETTLE_S = 1.0

# PX4 streams MISSION_CURRENT at 1 Hz; how long ``upload_mission`` waits for the new one.
MISSION_CURRENT_WAIT_S = 1.5

MISSION_STATE_COMPLETE = 5  # MAVLink MISSION_STATE: the last item was reached

# MAV_FRAME_GLOBAL / GLOBAL_RELATIVE_ALT / GLOBAL_TERRAIN_ALT and their *_INT twins name the
# same frame (the _INT ones only say x / y travel as degE7). PX4 stores the frame without
# the distinction and answers a MISSION_REQUEST_INT with the _INT one (a FENCE vertex sent in
# frame 0 downloads in frame 5): the upload check compares frames modulo that.
_INT_FRAME = {0: 5, 3: 6, 10: 11}


def _as_int_frames(items: Sequence[MissionItem]) -> list[MissionItem]:
    return [replace(it, frame=_INT_FRAME.get(it.frame, it.frame)) for it in items]


def _result_name(exc: BaseException) -> str:
    res = getattr(exc, "result", None)
    return getattr(res, "name", None) or str(res or type(exc).__name__)


# MissionRaw results that are the autopilot's answer (not worth a blind retry)
_REJECTIONS = {"DENIED", "TOO_MANY_MISSION_ITEMS", "INVALID_ARGUMENT", "UNSUPPORTED", "INVALID_SEQUENCE",
               "CURRENT_INVALID", "MISSION_TYPE_NOT_CONSISTENT", "INT_MESSAGES_NOT_SUPPORTED", "INVALID_PARAM",
               "UNSUPPORTED_FRAME"}


class Vehicle:
    """One connected autopilot. Create with ``await Vehicle.connect(url)``; ``await
    close()`` (or ``async with``) releases MAVSDK, its sockets and threads."""

    def __init__(self, mavsdk: Mavsdk, system: Any, url: str, call_timeout_s: float) -> None:
        self.url = url
        self.call_timeout_s = call_timeout_s
        self._mavsdk: Mavsdk | None = mavsdk
        self._system = system
        self._mission = MissionRawAsync(system)
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._param = ParamAsync(system)
        self._direct = MavlinkDirectAsync(system)
        self._items: list[MissionItem] | None = None  # the mission the vehicle holds, when known
        self._mc_count = 0  # MISSION_CURRENT messages received
        self._mc_seq = -1   # seq of the latest one
        self._mc_total = -1  # its total as sent (0xFFFF: no mission)
        self._system_id: int | None = None
        self._state = VehicleState(time_s=time.monotonic(), connected=True)
        self._known_total = -1
        self._transfer_lock = asyncio.Lock()  # one mission transfer at a time (MAVSDK answers BUSY otherwise)
        self._changed = asyncio.Event()
        self._listeners: set[asyncio.Queue[VehicleState]] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._closed = False

    # ------------------------------------------------------------------ connection
    @classmethod
    async def connect(cls, url: str, timeout: float = 20.0, *, call_timeout_s: float = 30.0) -> "Vehicle":
        """Open ``url`` and wait up to ``timeout`` s for the first autopilot system."""
        _hook_mavsdk_logging()
        mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        try:
            try:
                await mavsdk.add_any_connection(url)
            except MavsdkError as exc:
                raise VehicleError(f"cannot open connection {url!r}: {exc}") from None
            system = await mavsdk.first_autopilot(timeout_s=timeout)
            if system is None:
                raise VehicleTimeout(f"no autopilot heard on {url} within {timeout:g} s "
                                     "(is the simulator / radio running and sending to this port?)")
        except BaseException:
            mavsdk.destroy()
            raise
        vehicle = cls(mavsdk, system, url, call_timeout_s)
        try:
            vehicle._system_id = int(await system.get_system_id())
        except Exception:  # pragma: no cover - binding without the call: take any sender
            vehicle._system_id = None
        vehicle._start_streams()
        log.info("connected to autopilot on %s", url)
        return vehicle

    async def close(self) -> None:
        """Stop the telemetry streams and release MAVSDK (idempotent)."""
        if self._closed:
            return
        self._closed = True
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        for plugin in (self._mission, self._telemetry, self._action, self._param, self._direct):
            try:
                plugin.destroy()
            except Exception:  # pragma: no cover - best effort on shutdown
                pass
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    async def __aenter__(self) -> "Vehicle":
        return self

    async def __aexit__(self, *exc: Any) -> None:
        await self.close()

    # ------------------------------------------------------------------ telemetry
    def _update(self, **fields: Any) -> None:
        self._state = replace(self._state, time_s=time.monotonic(), **fields)
        self._changed.set()
        for q in list(self._listeners):
            if q.full():
                try:
                    q.get_nowait()
                except asyncio.QueueEmpty:
                    pass
            q.put_nowait(self._state)

    def _start_streams(self) -> None:
        tel = self._telemetry

        def on_position(p: Any) -> dict[str, Any]:
            return dict(lat_deg=p.latitude_deg, lon_deg=p.longitude_deg, abs_alt_m=p.absolute_altitude_m,
                        rel_alt_m=p.relative_altitude_m)

        def on_attitude(a: Any) -> dict[str, Any]:
            return dict(roll_deg=a.roll_deg, pitch_deg=a.pitch_deg, yaw_deg=a.yaw_deg)

        def on_battery(b: Any) -> dict[str, Any]:
            return dict(battery_pct=b.remaining_percent, battery_v=b.voltage_v)

        def on_gps(g: Any) -> dict[str, Any]:
            return dict(gps_fix=int(g.fix_type), satellites=int(g.num_satellites))

        def on_mode(m: Any) -> dict[str, Any]:
            return dict(flight_mode=FlightMode(int(m)).name)

        def on_home(h: Any) -> dict[str, Any]:
            return dict(home_lat_deg=h.latitude_deg, home_lon_deg=h.longitude_deg, home_abs_alt_m=h.absolute_altitude_m)

        def on_health(h: Any) -> dict[str, Any]:
            return dict(global_position_ok=bool(h.is_global_position_ok), home_position_ok=bool(h.is_home_position_ok),
                        armable=bool(h.is_armable))

        def on_mission_current(m: Any) -> dict[str, Any]:
            return self._on_mission_current(m)

        def mission_current_stream() -> AsyncIterator[Any]:
            return self._direct.subscribe_message("MISSION_CURRENT")
        mission_current_stream.__name__ = "subscribe_mission_current"

        streams: list[tuple[Callable[[], AsyncIterator[Any]], Callable[[Any], dict[str, Any]]]] = [
            (tel.subscribe_position, on_position),
            (tel.subscribe_attitude_euler, on_attitude),
            (tel.subscribe_battery, on_battery),
            (tel.subscribe_gps_info, on_gps),
            (tel.subscribe_flight_mode, on_mode),
            (tel.subscribe_armed, lambda a: dict(armed=bool(a))),
            (tel.subscribe_in_air, lambda a: dict(in_air=bool(a))),
            (tel.subscribe_home, on_home),
            (tel.subscribe_health, on_health),
            (mission_current_stream, on_mission_current),
            (self._system.is_connected_state, lambda c: dict(connected=bool(c))),
        ]
        for sub, conv in streams:
            self._tasks.append(asyncio.create_task(self._pump(sub, conv), name=f"vehicle:{sub.__name__}"))

    def _on_mission_current(self, m: Any) -> dict[str, Any]:
        """MISSION_CURRENT -> ``mission_current`` / ``mission_total``. ``total`` 65535 (PX4:
        no mission) is 0; 0 from an autopilot without the field: the last size known here.
        ``mission_state`` 5 (COMPLETE): ``mission_current = total`` (``mission_finished``);
        PX4 keeps ``seq`` at the last item then."""
        if self._system_id is not None and int(getattr(m, "system_id", self._system_id)) != self._system_id:
            return {}
        f = json.loads(m.fields_json) if isinstance(m.fields_json, str) else dict(m.fields_json)
        seq, total, state = int(f.get("seq", -1)), int(f.get("total", 0)), int(f.get("mission_state", 0))
        if total == 0xFFFF:
            total = 0
        elif total == 0:
            total = self._known_total
        else:
            self._known_total = total
        self._mc_count += 1
        self._mc_seq = seq
        self._mc_total = int(f.get("total", 0))
        current = total if (state == MISSION_STATE_COMPLETE and total > 0) else seq
        return dict(mission_current=current, mission_total=total)

    async def _pump(self, subscribe: Callable[[], AsyncIterator[Any]], convert: Callable[[Any], dict[str, Any]]) -> None:
        try:
            async for value in subscribe():
                self._update(**convert(value))
        except asyncio.CancelledError:
            raise
        except Exception as exc:  # a broken stream must not take the controller down
            log.warning("telemetry stream %s ended: %r", getattr(subscribe, "__name__", subscribe), exc)

    def state(self) -> VehicleState:
        """The latest telemetry snapshot (no I/O)."""
        return self._state

    async def states(self) -> AsyncIterator[VehicleState]:
        """Stream of snapshots, one per telemetry update (slow readers get the latest)."""
        q: asyncio.Queue[VehicleState] = asyncio.Queue(maxsize=1)
        self._listeners.add(q)
        try:
            while True:
                yield await q.get()
        finally:
            self._listeners.discard(q)

    async def wait_for(self, predicate: Callable[[VehicleState], bool], timeout: float, what: str = "condition") -> VehicleState:
        """Wait until ``predicate(state)`` holds; ``VehicleTimeout`` after ``timeout`` s."""
        end = time.monotonic() + timeout
        while not predicate(self._state):
            left = end - time.monotonic()
            if left <= 0:
                raise VehicleTimeout(f"timed out after {timeout:g} s waiting for {what}; last state: {self._state}")
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), min(left, 0.5))
            except asyncio.TimeoutError:
                pass
        return self._state

    async def wait_healthy(self, timeout: float = 30.0) -> VehicleState:
        """Wait for a global position, a home position and a 3D GNSS fix (pre-flight)."""
        return await self.wait_for(lambda s: s.global_position_ok and s.home_position_ok and s.has_position
                                   and s.has_home and s.gps_fix >= 3, timeout, "a healthy global position and home")

    async def wait_connected(self, timeout: float = 30.0) -> VehicleState:
        return await self.wait_for(lambda s: s.connected, timeout, "the link to come back")

    # ------------------------------------------------------------------ calls
    async def _call(self, what: str, coro: Awaitable[Any], timeout: float | None = None) -> Any:
        """Await a MAVSDK call; map its errors and a timeout to ``VehicleError``."""
        if self._closed:
            raise VehicleError(f"{what}: vehicle connection is closed")
        t = self.call_timeout_s if timeout is None else timeout
        try:
            return await asyncio.wait_for(coro, t)
        except asyncio.TimeoutError:
            raise VehicleTimeout(f"{what}: no result within {t:g} s", "TIMEOUT") from None
        except (MissionRawError, ActionError, ParamError, MavlinkDirectError, MavsdkError) as exc:
            name = _result_name(exc)
            cls = VehicleTimeout if name == "TIMEOUT" else VehicleError
            raise cls(f"{what} failed: {name}", name) from None

    # ------------------------------------------------------------------ missions
    async def download_mission(self) -> list[MissionItem]:
        """The mission the vehicle holds now (MISSION_REQUEST_LIST round-trip)."""
        items = await self._call("download_mission", self._mission.download_mission())
        out = [_from_raw(r) for r in items]
        self._known_total = len(out)
        self._items = out
        return out

    async def upload_mission(self, items: Sequence[MissionItem], *, verify: bool = True, attempts: int = 3) -> list[MissionItem]:
        """Upload ``items`` (renumbered, item 0 flagged current) as the vehicle's mission.

        A transaction: success means a download round-trip returned exactly these
        items. Retried up to ``attempts`` times while unconfirmed; ``UploadRejected``
        on an explicit refusal. PX4 (and sitl-lite) restart a mission uploaded in
        MISSION mode at item 0 at once: follow with ``set_current`` to resume.
        On return the state holds a MISSION_CURRENT heard after the transfer (up to
        ``MISSION_CURRENT_WAIT_S``: PX4 streams it at 1 Hz and sends none on a new
        mission), so ``mission_current`` is the new mission's index, not the old one's.
        Returns the items as sent."""
        if not items:
            raise VehicleError("upload_mission: empty mission (use clear_mission)")
        if any(it.mission_type != MISSION_TYPE_MISSION for it in items):
            raise VehicleError("upload_mission: items must have mission_type MISSION")
        sent = renumber(items)
        heard_before, total_before = self._mc_count, self._mc_total
        await self._transfer("upload_mission", sent, self._mission.upload_mission, verify, attempts,
                             self._mission.download_mission)
        self._known_total = len(sent)
        self._items = sent
        heard = self._mc_count
        self._update(mission_total=len(sent))

        def fresh(_: VehicleState) -> bool:
            if self._mc_total == 0:  # an autopilot without MISSION_CURRENT.total: any newer one
                return self._mc_count > heard
            if self._mc_total != len(sent):
                return False
            # sitl-lite sends it before the MISSION_ACK; PX4 only on its next 1 Hz beat
            return self._mc_count > heard or (self._mc_count > heard_before and total_before != len(sent))

        try:
            await self.wait_for(fresh, MISSION_CURRENT_WAIT_S, "MISSION_CURRENT of the new mission")
        except VehicleTimeout:
            log.debug("upload_mission: no MISSION_CURRENT of the new mission within %g s", MISSION_CURRENT_WAIT_S)
        return sent

    async def _transfer(self, what: str, sent: list[MissionItem], upload: Callable[[list[_RawItem]], Awaitable[Any]],
                        verify: bool, attempts: int, download: Callable[[], Awaitable[Any]]) -> None:
        async with self._transfer_lock:
            await self._transfer_locked(what, sent, upload, verify, attempts, download)

    async def _transfer_locked(self, what: str, sent: list[MissionItem],
                               upload: Callable[[list[_RawItem]], Awaitable[Any]], verify: bool, attempts: int,
                               download: Callable[[], Awaitable[Any]]) -> None:
        last: VehicleError | None = None
        for attempt in range(1, max(1, attempts) + 1):
            try:
                await self._call(what, upload([_to_raw(it) for it in sent]))
                if not verify:
                    return
            except VehicleError as exc:
                if exc.result in _REJECTIONS:
                    await self._resync_total()
                    raise UploadRejected(f"{what}: the vehicle rejected the upload ({exc.result}); "
                                         "its previous mission stands", exc.result) from None
                last = exc
                log.warning("%s attempt %d: %s; checking what the vehicle holds", what, attempt, exc)
            try:
                held = [_from_raw(r) for r in await self._call(f"{what} (verify download)", download())]
            except VehicleError as exc:
                last = exc
                continue
            if same_mission(_as_int_frames(held), _as_int_frames(sent)):
                return
            last = VehicleError(f"{what}: the vehicle holds {len(held)} items that differ from the {len(sent)} sent",
                                "MISMATCH")
            log.warning("%s attempt %d: download differs from upload", what, attempt)
        await self._resync_total()
        raise last if last is not None else VehicleError(f"{what} failed")

    async def _resync_total(self) -> None:
        """After a failed upload MAVSDK forgets the mission size; a download restores it
        (needed by set_current). Best effort."""
        try:
            await self.download_mission()
        except VehicleError:
            pass

    async def clear_mission(self) -> None:
        await self._call("clear_mission", self._mission.clear_mission())
        self._known_total = 0
        self._items = []

    async def set_current(self, index: int, *, attempts: int = 3, confirm_s: float = 1.5) -> None:
        """Fly item ``index`` next: MISSION_SET_CURRENT, confirmed by a MISSION_CURRENT heard
        after it with ``seq`` from ``index`` to the first NAV item at or after it.

        Not MAVSDK's ``set_current_mission_item``: that waits for MISSION_CURRENT.seq ==
        index and re-sends MISSION_SET_CURRENT each second until it sees it. PX4 runs
        DO items (IMAGE_START_CAPTURE, gimbal) at once and reports the next NAV item, so
        a jump to a DO item was never confirmed and each re-send jumped back and fired the
        camera again (PX4 SITL: ~1 capture per second until the call timed out). A
        ``VehicleTimeout`` after ``attempts`` sends without a confirming MISSION_CURRENT."""
        if index < 0:
            raise VehicleError(f"set_current: index must be >= 0, got {index}")
        if self._items is None:
            await self.download_mission()
        items = self._items or []
        if index >= len(items):
            raise VehicleError(f"set_current({index}): the vehicle holds {len(items)} items", "INVALID_ARGUMENT")
        last_ok = next((k for k in range(index, len(items)) if items[k].command in NAV_COMMANDS), len(items) - 1)
        sysid = self._system_id if self._system_id is not None else 1
        msg = _DirectMessage("MISSION_SET_CURRENT", target_system_id=sysid, target_component_id=1,
                             fields_json=json.dumps({"target_system": sysid, "target_component": 1, "seq": int(index)}))
        for _ in range(max(1, attempts)):
            heard = self._mc_count
            await self._call(f"set_current({index})", self._direct.send_message(msg))
            try:
                await self.wait_for(lambda st: self._mc_count > heard and index <= self._mc_seq <= last_ok, confirm_s,
                                    f"MISSION_CURRENT after set_current({index})")
                return
            except VehicleTimeout:
                if self._mc_count > heard and self._mc_seq > last_ok:
                    return  # heard past the NAV item: it was reached at once (already there, no hold)
        raise VehicleTimeout(f"set_current({index}): no MISSION_CURRENT in {index}..{last_ok} after {attempts} sends "
                             f"(last seq {self._mc_seq})", "TIMEOUT")

    async def start_mission(self) -> None:
        """Fly the uploaded mission (mode MISSION) from its current item."""
        await self._call("start_mission", self._mission.start_mission())

    async def pause_mission(self) -> None:
        """Hover where it is (mode HOLD); ``start_mission`` resumes."""
        await self._call("pause_mission", self._mission.pause_mission())

    async def upload_geofence(self, polygon_deg: Sequence[tuple[float, float]], max_alt_m: float | None = None,
                              *, verify: bool = True, attempts: int = 3) -> None:
        """Upload an inclusion polygon ``[(lat, lon), ...]`` (MAV_MISSION_TYPE_FENCE) and,
        if given, the ceiling ``max_alt_m`` above home (PX4 parameter GF_MAX_VER_DIST)."""
        try:
            items = fence_polygon(polygon_deg)
        except ValueError as exc:
            raise VehicleError(f"upload_geofence: {exc}") from None
        if max_alt_m is not None:
            if not (math.isfinite(max_alt_m) and max_alt_m > 0):
                raise VehicleError(f"upload_geofence: max altitude must be > 0 m, got {max_alt_m}")
            await self.set_param_float("GF_MAX_VER_DIST", float(max_alt_m))
        await self._transfer("upload_geofence", items, self._mission.upload_geofence, verify, attempts,
                             self._mission.download_geofence)

    async def download_geofence(self) -> list[MissionItem]:
        return [_from_raw(r) for r in await self._call("download_geofence", self._mission.download_geofence())]

    # ------------------------------------------------------------------ actions
    async def arm(self) -> None:
        await self._call("arm", self._action.arm())

    async def disarm(self) -> None:
        await self._call("disarm", self._action.disarm())

    async def takeoff(self, altitude_m: float | None = None) -> None:
        """Take off to ``altitude_m`` above home (sets MIS_TAKEOFF_ALT), then hold.

        MAVSDK's NAV_TAKEOFF carries no altitude (param7 NaN), so PX4 climbs to
        MIS_TAKEOFF_ALT as its navigator knows it. A NAV_TAKEOFF sent right after the
        PARAM_SET races the navigator's parameter update: PX4 SITL answered "Using default
        takeoff altitude: 2.5 m" and stopped at 2.5 m. So a changed value is read back and
        given ``TAKEOFF_PARAM_SETTLE_S`` to reach the navigator before the command."""
        if altitude_m is not None:
            if not (math.isfinite(altitude_m) and altitude_m > 0):
                raise VehicleError(f"takeoff: altitude must be > 0 m, got {altitude_m}")
            held = await self._call("get_takeoff_altitude", self._action.get_takeoff_altitude())
            if not math.isclose(float(held), float(altitude_m), abs_tol=0.05):
                await self._call("set_takeoff_altitude", self._action.set_takeoff_altitude(float(altitude_m)))
                held = await self._call("get_takeoff_altitude", self._action.get_takeoff_altitude())
                if not math.isclose(float(held), float(altitude_m), abs_tol=0.05):
                    raise VehicleError(f"takeoff: the vehicle holds take-off altitude {float(held):g} m, "
                                       f"not the {altitude_m:g} m set")
                await asyncio.sleep(TAKEOFF_PARAM_SETTLE_S)
        await self._call("takeoff", self._action.takeoff())

    async def hold(self) -> None:
        await self._call("hold", self._action.hold())

    async def return_to_launch(self) -> None:
        """Return home and land (PX4 disarms after landing)."""
        await self._call("return_to_launch", self._action.return_to_launch())

    async def land(self) -> None:
        await self._call("land", self._action.land())

    async def goto_location(self, lat_deg: float, lon_deg: float, abs_alt_m: float, yaw_deg: float = math.nan) -> None:
        """Fly to a point (DO_REPOSITION; PX4 shows mode HOLD while and after)."""
        if not (-90 <= lat_deg <= 90 and -180 <= lon_deg <= 180 and math.isfinite(abs_alt_m)):
            raise VehicleError(f"goto_location: bad target {lat_deg}, {lon_deg}, {abs_alt_m}")
        await self._call("goto_location", self._action.goto_location(lat_deg, lon_deg, abs_alt_m, yaw_deg))

    async def set_return_altitude(self, rel_alt_m: float) -> None:
        await self._call("set_return_to_launch_altitude", self._action.set_return_to_launch_altitude(float(rel_alt_m)))

    # ------------------------------------------------------------------ parameters
    async def set_param_float(self, name: str, value: float) -> None:
        await self._call(f"set_param_float({name})", self._param.set_param_float(name, float(value)))

    async def set_param_int(self, name: str, value: int) -> None:
        await self._call(f"set_param_int({name})", self._param.set_param_int(name, int(value)))

    async def get_param_float(self, name: str) -> float:
        return float(await self._call(f"get_param_float({name})", self._param.get_param_float(name)))

    async def get_param_int(self, name: str) -> int:
        return int(await self._call(f"get_param_int({name})", self._param.get_param_int(name)))
