"""The Zenoh bus: key expressions and message schemas between the drone's camera node,
the ground mission controller and the operator console (issue 6, 'Zenoh protocol').

Every key lives under ``<prefix>/<vehicle>/`` (``BusConfig.prefix``, ``.vehicle_name``);
``docs/protocol.md`` documents each one. In short:

==========================  =========================  ======================================
key (after the prefix)      pattern                    payload (+ attachment)
==========================  =========================  ======================================
``camera/capture``          queryable (camera node)    query: ``CaptureRequest`` JSON;
                                                       reply: JPEG + ``FrameMeta`` JSON
``camera/frames``           put (ground side)          JPEG + ``FrameMeta`` JSON
``telemetry``               put, latched               ``Telemetry`` JSON, a few Hz
``planner/state``           put, latched               ``PlannerState`` JSON
``site``                    put, latched               ``SiteInfo`` JSON (footprints, image)
``perception/render``       put                        T1 render JPEG + ``PerceptionMeta``
``perception/mask``         put                        diff mask PNG + ``PerceptionMeta``
``events``                  put                        ``Event`` JSON (one log line)
``command``                 put (console, CLI)         ``Command`` JSON
``command/ack``             put (controller)           ``CommandAck`` JSON
==========================  =========================  ======================================

'Latched' keys also answer a ``get`` with their last value (a queryable on the same
key), so a console that starts mid-flight sees the site, the plan and the vehicle at once.

Threads: zenoh runs callbacks on its own threads. ``Bus.subscribe`` hands every decoded
message to the asyncio loop that was running when it subscribed
(``loop.call_soon_threadsafe``); coroutine callbacks become tasks. Without a running
loop the callback runs on the zenoh thread. Capture queries are answered from a worker
thread pool so a slow renderer never blocks zenoh.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
import re
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Awaitable, Callable, ClassVar, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from mission.config import BusConfig
from mission.errors import RevisitError

log = logging.getLogger(__name__)

JSON = "application/json"
JPEG = "image/jpeg"
PNG = "image/png"


class BusError(RevisitError):
    """The bus cannot be opened or used (bad endpoint, no router); the message says which."""


class MessageError(ValueError):
    """A payload on the bus that does not decode into its schema."""


# --------------------------------------------------------------------------- keys


@dataclass(frozen=True)
class Keys:
    """Key expressions of one vehicle: ``<prefix>/<vehicle>/<topic>``."""

    prefix: str = "revisit"
    vehicle: str = "uav1"

    TOPICS: ClassVar[tuple[str, ...]] = (
        "camera/capture", "camera/frames", "telemetry", "planner/state", "site",
        "perception/render", "perception/mask", "events", "command", "command/ack",
    )

    def __post_init__(self) -> None:
        for name, part in (("prefix", self.prefix), ("vehicle_name", self.vehicle)):
            if not part or any(c in part for c in "*$?#") or part.startswith("/") or part.endswith("/"):
                raise BusError(f"bus.{name} {part!r} is not a valid key-expression segment "
                               "(no '*', '$', '?', '#', no leading or trailing '/')")

    def key(self, topic: str) -> str:
        return f"{self.prefix}/{self.vehicle}/{topic.strip('/')}"

    @property
    def root(self) -> str:
        return f"{self.prefix}/{self.vehicle}"

    capture = property(lambda self: self.key("camera/capture"))
    frames = property(lambda self: self.key("camera/frames"))
    telemetry = property(lambda self: self.key("telemetry"))
    planner_state = property(lambda self: self.key("planner/state"))
    site = property(lambda self: self.key("site"))
    perception_render = property(lambda self: self.key("perception/render"))
    perception_mask = property(lambda self: self.key("perception/mask"))
    events = property(lambda self: self.key("events"))
    command = property(lambda self: self.key("command"))
    command_ack = property(lambda self: self.key("command/ack"))


# --------------------------------------------------------------------------- schemas


class Msg(BaseModel):
    """Base of every JSON message: unknown keys are kept (add keys, never rename them)."""

    model_config = ConfigDict(extra="allow")

    def to_bytes(self) -> bytes:
        return self.model_dump_json(exclude_none=False).encode()

    @classmethod
    def from_bytes(cls, data: bytes | str | None):
        if data is None:
            raise MessageError(f"{cls.__name__}: empty payload")
        try:
            return cls.model_validate_json(data)
        except ValidationError as exc:
            raise MessageError(f"{cls.__name__}: {exc.errors()[0].get('loc')} {exc.errors()[0].get('msg')}") from None


Vec3 = tuple[float, float, float]


class PoseHint(Msg):
    """Where the planner expects the camera: ENU metres, heading/tilt degrees (planning.view)."""

    position_enu: Vec3
    heading_deg: float = 0.0
    tilt_deg: float = 0.0
    orientation: str | None = Field(None, description="rig orientation name (planning.view.ORIENTATIONS)")


class RigView(Msg):
    """One camera of a multi-camera stop: the view it should produce."""

    view_id: int
    camera: str | int | None = Field(None, description="rig camera name or index (orientation)")
    pose_hint: PoseHint | None = None


class CaptureRequest(Msg):
    """A capture request (query payload on ``camera/capture``).

    ``views`` is empty for a single camera; for a multi-camera rig it lists every view of
    the stop and the node answers one frame per entry (``view_id`` is then the first).
    """

    view_id: int
    seq: int = Field(..., description="capture sequence number of the requester; echoed in the frame")
    attempt: int = 0
    pose_hint: PoseHint | None = None
    views: list[RigView] = Field(default_factory=list)
    t: float = Field(default_factory=time.time, description="request time, UNIX seconds")


class Intrinsics(Msg):
    """Pinhole + OpenCV radial distortion of the image as sent."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0

    @classmethod
    def from_camera(cls, camera) -> "Intrinsics":
        """From ``planning.config.CameraConfig``."""
        cx, cy = camera.principal
        return cls(width=camera.width, height=camera.height, fx=camera.focal_x, fy=camera.focal_y,
                   cx=cx, cy=cy, k1=camera.k1, k2=camera.k2)

    def matrix(self) -> np.ndarray:
        """``(3, 3)`` K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


class PoseAtExposure(Msg):
    """The autopilot's camera pose at exposure.

    ``position_enu`` scene ENU metres; ``lla`` (lat deg, lon deg, alt AMSL m);
    ``rotation_cam2world`` ``(3, 3)`` rows (columns = camera x, y, z in ENU, OpenCV axes);
    ``heading_deg`` / ``tilt_deg`` as ``planning.view``; ``attitude_deg`` the vehicle's
    (roll, pitch, yaw) when known.
    """

    position_enu: Vec3
    lla: Vec3 | None = None
    rotation_cam2world: list[list[float]]
    heading_deg: float | None = None
    tilt_deg: float | None = None
    attitude_deg: Vec3 | None = None

    @classmethod
    def from_arrays(cls, position_enu: np.ndarray, rotation_cam2world: np.ndarray, lla: np.ndarray | None = None,
                    **extra: Any) -> "PoseAtExposure":
        from planning.view import heading_tilt_of

        r = np.asarray(rotation_cam2world, dtype=np.float64).reshape(3, 3)
        heading, tilt = heading_tilt_of(r)
        return cls(position_enu=tuple(float(c) for c in np.asarray(position_enu).reshape(3)),
                   lla=None if lla is None else tuple(float(c) for c in np.asarray(lla).reshape(3)),
                   rotation_cam2world=r.tolist(), heading_deg=float(heading[0]), tilt_deg=float(tilt[0]), **extra)

    def rotation(self) -> np.ndarray:
        """``(3, 3)`` cam2world."""
        return np.asarray(self.rotation_cam2world, dtype=np.float64).reshape(3, 3)

    def position(self) -> np.ndarray:
        return np.asarray(self.position_enu, dtype=np.float64)


class FrameMeta(Msg):
    """Provenance of a frame (the JSON attachment of a JPEG on the bus)."""

    view_id: int
    seq: int
    timestamp: float = Field(..., description="exposure time, UNIX seconds")
    pose: PoseAtExposure
    intrinsics: Intrinsics
    camera: str | int | None = None
    source: str = Field("camera", description="sim | opencv | replay | ...")
    pose_source: str = Field("hint", description="where the pose at exposure came from: mavlink (the vehicle's "
                                                 "telemetry), mavlink+hint_rotation, hint (the request's pose hint)")
    pose_age_s: float | None = Field(None, description="age of the MAVLink pose sample at exposure (wall seconds)")


@dataclass
class Frame:
    """A captured image: ``jpeg`` bytes plus its ``FrameMeta``."""

    jpeg: bytes
    meta: FrameMeta

    def to_zenoh(self) -> tuple[bytes, bytes]:
        """(payload, attachment)."""
        return bytes(self.jpeg), self.meta.to_bytes()

    @classmethod
    def from_zenoh(cls, payload: bytes, attachment: bytes | None) -> "Frame":
        if not attachment:
            raise MessageError("frame without its JSON metadata attachment")
        return cls(jpeg=bytes(payload), meta=FrameMeta.from_bytes(attachment))

    def image(self) -> np.ndarray:
        """Decoded ``(H, W, 3)`` uint8 RGB."""
        return decode_jpeg(self.jpeg)

    @classmethod
    def from_image(cls, rgb: np.ndarray, meta: FrameMeta, quality: int = 90) -> "Frame":
        """Encode an ``(H, W, 3)`` uint8 RGB image."""
        return cls(jpeg=encode_jpeg(rgb, quality), meta=meta)


class Telemetry(Msg):
    """Vehicle and mission status for the console (``telemetry``, a few Hz)."""

    t: float = Field(default_factory=time.time)
    state: str = Field("idle", description="mission state: idle, preflight, takeoff, flying, paused, returning, landed, ...")
    armed: bool = False
    in_air: bool = False
    flight_mode: str | None = None
    position_enu: Vec3 | None = None
    lla: Vec3 | None = None
    heading_deg: float | None = None
    velocity_enu: Vec3 | None = None
    battery_pct: float | None = None
    battery_v: float | None = None
    gnss_fix: str | None = Field(None, description="no_fix, 2d, 3d, rtk_float, rtk_fixed ...")
    gnss_sats: int | None = None
    hdop: float | None = None
    link_quality: float | None = Field(None, description="0..1 share of expected messages received")
    mission_index: int | None = None
    mission_count: int | None = None


class HullMsg(Msg):
    """A change hull: ``vertices (V, 3)`` ENU, ``faces (F, 3)``."""

    id: str
    vertices: list[Vec3]
    faces: list[tuple[int, int, int]] = Field(default_factory=list)
    volume_m3: float | None = None
    centroid_enu: Vec3 | None = None


class ViewMsg(Msg):
    view_id: int | None = None
    position_enu: Vec3
    heading_deg: float = 0.0
    tilt_deg: float = 0.0
    source: str = "prior"
    flown: bool = False


class PlannerState(Msg):
    """What the planner holds (``planner/state``): views, paths, target, hulls, timings, decisions."""

    t: float = Field(default_factory=time.time)
    views: list[ViewMsg] = Field(default_factory=list)
    prior_path: list[Vec3] = Field(default_factory=list, description="ENU waypoints of the prior path")
    planned_path: list[Vec3] = Field(default_factory=list, description="ENU waypoints ahead (current plan)")
    flown_path: list[Vec3] = Field(default_factory=list, description="ENU positions flown so far (may be empty)")
    target: HullMsg | None = Field(None, description="current target T^t")
    hulls: list[HullMsg] = Field(default_factory=list, description="every detected change hull")
    timings: dict[str, float] = Field(default_factory=dict, description="seconds: prior_planning, nbv_step, perception_frame ...")
    decisions: list[str] = Field(default_factory=list, description="latest planner decisions, newest last")


class SiteInfo(Msg):
    """The site from above: ENU bounds, building footprints and optionally a top-down image."""

    name: str = "site"
    origin: dict[str, float] | None = Field(None, description="{lat, lon, alt} of ENU (0, 0, 0)")
    bounds_enu: tuple[float, float, float, float] = Field(..., description="(xmin, ymin, xmax, ymax)")
    footprints: list[list[tuple[float, float]]] = Field(default_factory=list, description="ENU polygons (x, y)")
    home_enu: Vec3 | None = None
    image_png_b64: str | None = Field(None, description="top-down T1 image covering bounds_enu, base64 PNG/JPEG")
    image_mime: str = "image/png"


class PerceptionMeta(Msg):
    """Attachment of ``perception/render`` and ``perception/mask``: which frame, match statistics."""

    view_id: int
    seq: int
    stats: dict[str, Any] = Field(default_factory=dict)


class Event(Msg):
    """One log line (``events``)."""

    t: float = Field(default_factory=time.time)
    level: Literal["debug", "info", "warning", "error"] = "info"
    kind: str = "log"
    message: str = ""
    fields: dict[str, Any] = Field(default_factory=dict)


COMMANDS: tuple[str, ...] = ("start", "pause", "resume", "abort")


class Command(Msg):
    """An operator command (``command``). ``abort`` = return to launch and land."""

    command: Literal["start", "pause", "resume", "abort"]
    id: str = Field(default_factory=lambda: uuid.uuid4().hex)
    token: str | None = Field(None, description="operator access token (console.token), if one is set")
    source: str = "console"
    t: float = Field(default_factory=time.time)
    args: dict[str, Any] = Field(default_factory=dict)


class CommandAck(Msg):
    """The controller's answer to a ``Command`` (``command/ack``), matched by ``id``."""

    id: str
    command: str
    accepted: bool
    state: str | None = Field(None, description="mission state after the command")
    message: str = ""
    t: float = Field(default_factory=time.time)


#: decoder of each topic (the object a typed subscription delivers)
def _decode_frame(payload: bytes, attachment: bytes | None) -> Frame:
    return Frame.from_zenoh(payload, attachment)


def _decode_image(payload: bytes, attachment: bytes | None) -> "PerceptionImage":
    if not attachment:
        raise MessageError("perception image without its metadata attachment")
    return PerceptionImage(data=bytes(payload), meta=PerceptionMeta.from_bytes(attachment))


@dataclass
class PerceptionImage:
    """A T1 render (JPEG) or a diff mask (PNG) of one frame."""

    data: bytes
    meta: PerceptionMeta


DECODERS: dict[str, Callable[[bytes, bytes | None], Any]] = {
    "camera/frames": _decode_frame,
    "telemetry": lambda p, a: Telemetry.from_bytes(p),
    "planner/state": lambda p, a: PlannerState.from_bytes(p),
    "site": lambda p, a: SiteInfo.from_bytes(p),
    "perception/render": _decode_image,
    "perception/mask": _decode_image,
    "events": lambda p, a: Event.from_bytes(p),
    "command": lambda p, a: Command.from_bytes(p),
    "command/ack": lambda p, a: CommandAck.from_bytes(p),
}

LATCHED: tuple[str, ...] = ("telemetry", "planner/state", "site")


# --------------------------------------------------------------------------- images


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """``(H, W, 3)`` uint8 RGB (or ``(H, W)`` grey) -> JPEG bytes."""
    import cv2

    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"encode_jpeg: expected uint8 image, got {img.dtype}")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("encode_jpeg: OpenCV could not encode the image")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG / PNG bytes -> ``(H, W, 3)`` uint8 RGB."""
    import cv2

    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise MessageError("image payload does not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def encode_png(img: np.ndarray) -> bytes:
    """``(H, W)`` bool / uint8 mask (True or >0 = changed, stored 0/255) or RGB -> PNG bytes."""
    import cv2

    a = np.asarray(img)
    if a.dtype == bool:
        a = a.astype(np.uint8) * 255
    elif a.dtype != np.uint8:
        a = np.clip(a, 0, 255).astype(np.uint8)
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", a)
    if not ok:
        raise ValueError("encode_png: OpenCV could not encode the image")
    return buf.tobytes()


# --------------------------------------------------------------------------- session


def zenoh_config(config: BusConfig):
    """``zenoh.Config`` of a ``BusConfig``: mode, connect / listen endpoints, scouting."""
    import zenoh

    if config.mode == "client" and not config.connect and not config.multicast_scouting:
        raise BusError("bus.mode is 'client' but bus.connect is empty and multicast scouting is off: "
                       "name the router, e.g. connect: ['tcp/192.168.144.10:7447']")
    for ep in [*config.connect, *config.listen]:
        if "/" not in ep:
            raise BusError(f"bus endpoint {ep!r} is not a zenoh locator (expected e.g. tcp/127.0.0.1:7447)")
    c = zenoh.Config()
    try:
        c.insert_json5("mode", json.dumps(config.mode))
        c.insert_json5("connect/endpoints", json.dumps(list(config.connect)))
        c.insert_json5("listen/endpoints", json.dumps(list(config.listen)))
        c.insert_json5("scouting/multicast/enabled", json.dumps(bool(config.multicast_scouting)))
    except Exception as exc:  # zenoh.ZError
        raise BusError(f"bus configuration rejected by zenoh: {exc}") from None
    return c


def open_session(config: BusConfig):
    """Open a zenoh session; a bad endpoint or an unreachable router is a ``BusError``."""
    import zenoh

    try:
        return zenoh.open(zenoh_config(config))
    except BusError:
        raise
    except Exception as exc:  # zenoh.ZError
        where = ", ".join([*(f"connect {e}" for e in config.connect), *(f"listen {e}" for e in config.listen)]) or "no endpoints"
        why = re.sub(r"\s+at /\S+?\.rs:\d+\.?", "", str(exc)).strip()
        hint = ""
        if "Address already in use" in why:
            hint = (" (another process already listens there: make this one connect to it instead, "
                    "e.g. mission.bus.joining_config)")
        elif config.mode == "client" or "Unable to connect" in why:
            hint = " (is the zenoh router or the listening peer running and reachable?)"
        raise BusError(f"cannot open the zenoh session ({config.mode} mode, {where}): {why}{hint}") from None


def joining_config(config: BusConfig) -> BusConfig:
    """The same bus seen from a second process on the ground machine (console, tools): a
    peer config that only *listens* is turned into one that *connects* to those endpoints
    (``0.0.0.0`` / ``[::]`` -> loopback), so one field config serves controller and console."""
    if config.mode != "peer" or config.connect or not config.listen:
        return config
    connect = [re.sub(r"^(\w+)/(0\.0\.0\.0|\[::\])(:\d+)", r"\1/127.0.0.1\3", ep) for ep in config.listen]
    return config.model_copy(update={"connect": connect, "listen": []})


# --------------------------------------------------------------------------- bus


@dataclass
class Message:
    """A raw sample: key, payload bytes, attachment bytes (or None)."""

    key: str
    payload: bytes
    attachment: bytes | None
    encoding: str | None = None


class Subscription:
    """Handle of a subscription / queryable; ``close()`` undeclares it."""

    def __init__(self, entity: Any, on_close: Callable[[], None] | None = None) -> None:
        self._entity = entity
        self._on_close = on_close
        self.closed = False

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        try:
            self._entity.undeclare()
        except Exception:  # session already closed
            pass
        if self._on_close:
            self._on_close()


def _running_loop() -> asyncio.AbstractEventLoop | None:
    try:
        return asyncio.get_running_loop()
    except RuntimeError:
        return None


CaptureHandler = Callable[[CaptureRequest], "Frame | list[Frame] | None | Awaitable[Frame | list[Frame] | None]"]


class Bus:
    """One vehicle's topics on one zenoh session.

    ``Bus(config)`` opens the session (``Bus(config, session=s)`` reuses one). Use as a
    context manager (sync or async) or call ``close()``.
    """

    def __init__(self, config: BusConfig | None = None, *, session: Any = None) -> None:
        self.config = config or BusConfig()
        self.keys = Keys(self.config.prefix, self.config.vehicle_name)
        self._own_session = session is None
        self.session = session if session is not None else open_session(self.config)
        self._lock = threading.Lock()
        self._publishers: dict[str, Any] = {}
        self._latched: dict[str, tuple[bytes, bytes | None, str]] = {}
        self._latch_queryables: dict[str, Any] = {}
        self._subs: list[Subscription] = []
        self._workers = ThreadPoolExecutor(max_workers=4, thread_name_prefix="bus-capture")
        self._seq = 0
        self.closed = False

    # -- lifecycle
    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for s in list(self._subs):
            s.close()
        for q in self._latch_queryables.values():
            try:
                q.undeclare()
            except Exception:
                pass
        for p in self._publishers.values():
            try:
                p.undeclare()
            except Exception:
                pass
        self._workers.shutdown(wait=False, cancel_futures=True)
        if self._own_session:
            try:
                self.session.close()
            except Exception:
                pass

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    async def __aenter__(self) -> "Bus":
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()

    def connected(self) -> bool:
        """True once this session sees another peer or a router."""
        info = self.session.info
        return bool(info.peers_zid() or info.routers_zid())

    async def wait_connected(self, timeout: float = 5.0) -> bool:
        """Wait until ``connected()`` (True) or ``timeout`` seconds pass (False)."""
        deadline = time.monotonic() + timeout
        while not self.connected():
            if time.monotonic() > deadline:
                return False
            await asyncio.sleep(0.02)
        return True

    def next_seq(self) -> int:
        """A fresh capture sequence number (monotonic within this bus)."""
        with self._lock:
            self._seq += 1
            return self._seq

    # -- raw put / subscribe
    def _publisher(self, topic: str, encoding: str):
        pub = self._publishers.get(topic)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(topic)
                if pub is None:
                    pub = self.session.declare_publisher(self.keys.key(topic), encoding=encoding)
                    self._publishers[topic] = pub
        return pub

    def put(self, topic: str, payload: bytes, attachment: bytes | None = None, *, encoding: str = JSON,
            latch: bool | None = None) -> None:
        """Publish raw bytes on ``<prefix>/<vehicle>/<topic>``; latched topics also keep the value
        for late joiners (``fetch_latest``)."""
        if self.closed:
            raise BusError("bus is closed")
        latch = topic in LATCHED if latch is None else latch
        if latch:
            self._latch(topic, payload, attachment, encoding)
        try:
            self._publisher(topic, encoding).put(payload, attachment=attachment)
        except Exception as exc:
            raise BusError(f"cannot publish on {self.keys.key(topic)}: {exc}") from None

    def _latch(self, topic: str, payload: bytes, attachment: bytes | None, encoding: str) -> None:
        self._latched[topic] = (payload, attachment, encoding)
        if topic in self._latch_queryables:
            return
        key = self.keys.key(topic)

        def answer(query) -> None:
            value = self._latched.get(topic)
            try:
                if value is not None:
                    query.reply(key, value[0], attachment=value[1], encoding=value[2])
            except Exception as exc:  # the querier went away
                log.debug("latched reply on %s failed: %s", key, exc)
            finally:
                query.drop()

        self._latch_queryables[topic] = self.session.declare_queryable(key, answer)

    def subscribe(self, topic: str, callback: Callable[[Any], Any], *, raw: bool = False) -> Subscription:
        """Call ``callback(decoded)`` for each message on ``topic`` (a ``Keys.TOPICS`` name,
        or any suffix with ``raw=True`` -> ``Message``; ``'**'`` for everything of the vehicle).

        Runs the callback on the asyncio loop running at subscribe time (coroutines become
        tasks), else on the zenoh thread. Undecodable payloads are logged and dropped.
        """
        decoder = None if raw else DECODERS.get(topic)
        if not raw and decoder is None:
            raise ValueError(f"no schema for topic {topic!r}; known: {sorted(DECODERS)} (or pass raw=True)")
        loop = _running_loop()
        deliver = _deliverer(callback, loop)

        def on_sample(sample) -> None:
            payload = sample.payload.to_bytes()
            att = sample.attachment.to_bytes() if sample.attachment is not None else None
            try:
                value = (Message(str(sample.key_expr), payload, att, str(sample.encoding)) if decoder is None
                         else decoder(payload, att))
            except MessageError as exc:
                log.warning("dropped a message on %s: %s", sample.key_expr, exc)
                return
            deliver(value)

        sub = self.session.declare_subscriber(self.keys.key(topic), on_sample)
        handle = Subscription(sub, None)
        handle._on_close = lambda: self._subs.remove(handle) if handle in self._subs else None
        self._subs.append(handle)
        return handle

    def subscribe_queue(self, topic: str, *, raw: bool = False, maxsize: int = 0) -> tuple[asyncio.Queue, Subscription]:
        """An ``asyncio.Queue`` filled with the decoded messages of ``topic`` (call inside a loop).
        When ``maxsize`` is reached the oldest message is dropped."""
        loop = _running_loop()
        if loop is None:
            raise RuntimeError("subscribe_queue needs a running asyncio loop")
        q: asyncio.Queue = asyncio.Queue(maxsize=maxsize)

        def push(value) -> None:
            if q.full():
                q.get_nowait()
            q.put_nowait(value)

        return q, self.subscribe(topic, push, raw=raw)

    async def fetch_latest(self, topic: str, timeout: float = 1.0) -> Any | None:
        """The last value of a latched topic (``telemetry``, ``planner/state``, ``site``), or None."""
        replies = await self._get(self.keys.key(topic), None, timeout)
        decoder = DECODERS[topic]
        for payload, att in replies:
            try:
                return decoder(payload, att)
            except MessageError as exc:
                log.warning("bad latched value on %s: %s", topic, exc)
        return None

    async def _get(self, key: str, payload: bytes | None, timeout: float) -> list[tuple[bytes, bytes | None]]:
        """Run a zenoh query; gather ok replies until the query ends (or ``timeout``)."""
        import zenoh

        loop = asyncio.get_running_loop()
        done: asyncio.Future = loop.create_future()
        replies: list[tuple[bytes, bytes | None]] = []
        errors: list[str] = []

        def on_reply(reply) -> None:
            ok = reply.ok
            if ok is not None:
                item = (ok.payload.to_bytes(), ok.attachment.to_bytes() if ok.attachment is not None else None)
                loop.call_soon_threadsafe(replies.append, item)
            else:
                err = reply.err
                loop.call_soon_threadsafe(errors.append, err.payload.to_string() if err is not None else "error")

        def on_done() -> None:
            loop.call_soon_threadsafe(lambda: done.done() or done.set_result(None))

        try:
            self.session.get(key, zenoh.handlers.Callback(on_reply, on_done), payload=payload, timeout=timeout,
                             consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
                             encoding=JSON if payload is not None else None)
        except Exception as exc:
            raise BusError(f"query on {key} failed: {exc}") from None
        try:
            await asyncio.wait_for(asyncio.shield(done), timeout + 1.0)
        except asyncio.TimeoutError:
            pass
        await asyncio.sleep(0)  # let queued replies land
        for e in errors:
            log.warning("query on %s answered with an error: %s", key, e)
        return replies

    # -- capture (camera node side)
    def serve_captures(self, handler: CaptureHandler) -> Subscription:
        """Answer ``camera/capture`` queries: ``handler(request)`` returns a ``Frame``, a list
        of frames (one per ``request.views``) or None (no image: an error reply). It runs in a
        worker thread; a coroutine handler runs on the loop running at serve time."""
        loop = _running_loop()
        key = self.keys.capture

        def answer(query) -> None:
            try:
                if query.payload is None:
                    raise MessageError("capture query without a CaptureRequest payload")
                req = CaptureRequest.from_bytes(query.payload.to_bytes())
                result = handler(req)
                if inspect.isawaitable(result):
                    if loop is None:
                        raise RuntimeError("coroutine capture handler needs a running loop at serve time")
                    result = asyncio.run_coroutine_threadsafe(_await(result), loop).result(self.config.capture_timeout_s * 4)
                frames = [] if result is None else ([result] if isinstance(result, Frame) else list(result))
                if not frames:
                    query.reply_err(json.dumps({"error": "no frame", "view_id": req.view_id, "seq": req.seq}).encode())
                for f in frames:
                    payload, att = f.to_zenoh()
                    query.reply(key, payload, attachment=att, encoding=JPEG)
            except Exception as exc:
                log.warning("capture request failed: %s", exc)
                try:
                    query.reply_err(json.dumps({"error": str(exc)}).encode())
                except Exception:
                    pass
            finally:
                query.drop()

        q = self.session.declare_queryable(key, lambda query: self._workers.submit(answer, query))
        handle = Subscription(q, None)
        self._subs.append(handle)
        return handle

    # -- capture (controller side)
    async def request_frames(self, req: CaptureRequest, timeout: float | None = None, *,
                             republish: bool = True) -> list[Frame]:
        """Send one capture request and wait for its frames (those echoing ``req.seq``).
        Each frame is re-published on ``camera/frames`` for ground listeners (console)."""
        timeout = self.config.capture_timeout_s if timeout is None else timeout
        replies = await self._get(self.keys.capture, req.to_bytes(), timeout)
        frames: list[Frame] = []
        for payload, att in replies:
            try:
                f = Frame.from_zenoh(payload, att)
            except MessageError as exc:
                log.warning("capture reply dropped: %s", exc)
                continue
            if f.meta.seq != req.seq:
                log.warning("capture reply for seq %s while waiting for %s: dropped", f.meta.seq, req.seq)
                continue
            frames.append(f)
        if republish:
            for f in frames:
                self.publish_frame(f)
        return frames

    async def request_capture(self, req: CaptureRequest, timeout: float | None = None, *,
                              retries: int | None = None, republish: bool = True) -> Frame | None:
        """Request a capture, retrying ``retries`` times (default ``bus.capture_retries``,
        ``attempt`` counts up); the first frame, or None when the camera never answered."""
        retries = self.config.capture_retries if retries is None else retries
        for attempt in range(retries + 1):
            r = req.model_copy(update={"attempt": req.attempt + attempt, "t": time.time()})
            frames = await self.request_frames(r, timeout, republish=republish)
            if frames:
                return frames[0]
            log.warning("no frame for view %s (seq %s, attempt %d)", req.view_id, req.seq, r.attempt)
        return None

    def request_capture_sync(self, req: CaptureRequest, timeout: float | None = None, **kw) -> Frame | None:
        """Blocking ``request_capture`` for code without an event loop."""
        return asyncio.run(self.request_capture(req, timeout, **kw))

    # -- typed publishers
    def publish_frame(self, frame: Frame) -> None:
        payload, att = frame.to_zenoh()
        self.put("camera/frames", payload, att, encoding=JPEG)

    def publish_telemetry(self, telemetry: Telemetry | None = None, **fields: Any) -> Telemetry:
        t = telemetry if telemetry is not None else Telemetry(**fields)
        self.put("telemetry", t.to_bytes())
        return t

    def publish_planner_state(self, state: PlannerState) -> None:
        self.put("planner/state", state.to_bytes())

    def publish_site(self, site: SiteInfo) -> None:
        self.put("site", site.to_bytes())

    def publish_event(self, message: str | Event, *, level: str = "info", kind: str = "log", **fields: Any) -> Event:
        ev = message if isinstance(message, Event) else Event(level=level, kind=kind, message=message, fields=fields)
        self.put("events", ev.to_bytes())
        return ev

    def publish_perception(self, view_id: int, seq: int, t1_render: np.ndarray | bytes | None = None,
                           diff_mask: np.ndarray | bytes | None = None, stats: dict[str, Any] | None = None,
                           quality: int = 85) -> None:
        """Publish the T1 render ``(H, W, 3) uint8`` (JPEG) and the diff mask ``(H, W)`` (PNG) of a frame."""
        meta = PerceptionMeta(view_id=view_id, seq=seq, stats=stats or {}).to_bytes()
        if t1_render is not None:
            data = t1_render if isinstance(t1_render, (bytes, bytearray)) else encode_jpeg(t1_render, quality)
            self.put("perception/render", bytes(data), meta, encoding=JPEG)
        if diff_mask is not None:
            data = diff_mask if isinstance(diff_mask, (bytes, bytearray)) else encode_png(diff_mask)
            self.put("perception/mask", bytes(data), meta, encoding=PNG)

    # -- commands
    def send_command(self, command: Command | str, **kw: Any) -> Command:
        """Publish an operator command (no wait)."""
        cmd = command if isinstance(command, Command) else Command(command=command, **kw)
        self.put("command", cmd.to_bytes())
        return cmd

    async def command(self, command: Command | str, timeout: float = 5.0, **kw: Any) -> tuple[Command, CommandAck | None]:
        """Publish a command and wait for its ``command/ack`` (None after ``timeout``)."""
        loop = asyncio.get_running_loop()
        fut: asyncio.Future = loop.create_future()
        cmd = command if isinstance(command, Command) else Command(command=command, **kw)

        def on_ack(ack: CommandAck) -> None:
            if ack.id == cmd.id and not fut.done():
                fut.set_result(ack)

        sub = self.subscribe("command/ack", on_ack)
        try:
            self.send_command(cmd)
            try:
                return cmd, await asyncio.wait_for(fut, timeout)
            except asyncio.TimeoutError:
                return cmd, None
        finally:
            sub.close()

    def publish_ack(self, ack: CommandAck) -> None:
        self.put("command/ack", ack.to_bytes())

    def on_command(self, handler: Callable[[Command], "CommandAck | None | Awaitable[CommandAck | None]"]) -> Subscription:
        """Controller side: ``handler(cmd)`` for each command; an ack it returns is published."""

        async def run(cmd: Command) -> None:
            ack = handler(cmd)
            if inspect.isawaitable(ack):
                ack = await ack
            if ack is not None:
                self.publish_ack(ack)

        def sync_run(cmd: Command) -> None:
            ack = handler(cmd)
            if isinstance(ack, CommandAck):
                self.publish_ack(ack)

        return self.subscribe("command", run if _running_loop() is not None else sync_run)


async def _await(aw):
    return await aw


def _deliverer(callback: Callable[[Any], Any], loop: asyncio.AbstractEventLoop | None) -> Callable[[Any], None]:
    """Wrap ``callback`` so zenoh threads hand values to ``loop`` (coroutines -> tasks)."""
    is_coro = inspect.iscoroutinefunction(callback)

    def on_loop(value: Any) -> None:
        try:
            result = callback(value)
            if inspect.isawaitable(result):
                task = asyncio.ensure_future(result)
                task.add_done_callback(_log_task_error)
        except Exception:
            log.exception("bus callback failed")

    if loop is None:
        if is_coro:
            raise RuntimeError("a coroutine callback needs a running asyncio loop at subscribe time")

        def direct(value: Any) -> None:
            try:
                callback(value)
            except Exception:
                log.exception("bus callback failed")

        return direct

    def threadsafe(value: Any) -> None:
        if loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(on_loop, value)
        except RuntimeError:  # loop closed meanwhile
            pass

    return threadsafe


def _log_task_error(task: asyncio.Future) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.error("bus callback task failed: %r", task.exception())


def send_operator_command(config: BusConfig, command: str, *, token: str | None = None, timeout: float = 5.0,
                          source: str = "cli") -> tuple[Command, CommandAck | None]:
    """Blocking: join the bus, publish ``command`` (start | pause | resume | abort), wait for
    its ack (None after ``timeout``). For the CLI and scripts; raises ``BusError`` when no
    controller is reachable at all."""
    if command not in COMMANDS:
        raise BusError(f"unknown command {command!r}; one of {', '.join(COMMANDS)}")

    async def go() -> tuple[Command, CommandAck | None]:
        with Bus(joining_config(config)) as bus:
            if not await bus.wait_connected(min(timeout, 5.0)):
                raise BusError("no controller on the bus (nothing connected): check bus.connect / bus.listen")
            return await bus.command(command, timeout=timeout, token=token, source=source)

    return asyncio.run(go())


# --------------------------------------------------------------------------- loopback


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` right now (for loopback sessions in tests and rehearsals)."""
    import socket

    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def loopback_config(port: int, *, listen: bool, base: BusConfig | None = None) -> BusConfig:
    """A peer-mode ``BusConfig`` on ``tcp/127.0.0.1:<port>``, scouting off: the session that
    ``listen``s and the ones that connect to it form one loopback bus."""
    ep = f"tcp/127.0.0.1:{port}"
    upd = {"mode": "peer", "multicast_scouting": False, "listen": [ep] if listen else [], "connect": [] if listen else [ep]}
    return (base or BusConfig()).model_copy(update=upd)
