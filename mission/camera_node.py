"""The drone-side camera node (``revisit camera``): answers capture requests over Zenoh.

Protocol (``mission.bus``, docs/protocol.md): the ground controller sends a
``CaptureRequest`` as a query to ``<prefix>/<vehicle>/camera/capture``; the node replies
with one JPEG per requested view, each with its ``FrameMeta`` JSON attachment (view id,
capture sequence echoed, exposure time, pose at exposure, intrinsics, source).

Where the pose at exposure comes from (``FrameMeta.pose_source`` says which):

- ``mavlink`` (``revisit camera --mavlink URL`` or ``camera_node.mavlink``): the node reads
  the vehicle's own telemetry (``MavlinkPose``: GLOBAL_POSITION_INT, LOCAL_POSITION_NED +
  HOME_POSITION, ATTITUDE, GIMBAL_DEVICE_ATTITUDE_STATUS / MOUNT_ORIENTATION) and turns it
  into each camera's pose through the rig (``camera_rotation``), as the drone-side process
  of a real flight does;
- ``hint``, without a MAVLink link or while its pose is stale: the controller puts the
  *autopilot's* pose at the moment it asks (the vehicle is holding at the stop;
  ``PoseHint.position_enu`` and the camera rotation ``rotation_cam2world``, an added key)
  into the request.

Back ends, given that pose:

- ``sim``: the simulated camera of the rehearsal world (``mission.world.realism``:
  T2 rendered at that pose taken as the true pose, the reported pose with the GNSS /
  attitude error of ``simulation``), the same camera object ``revisit rehearse`` uses, so
  a flight and a rehearsal of the same stops see the same frames;
- ``opencv``: ``cv2.VideoCapture`` of a device index or a stream URL, stamped with that
  pose;
- ``replay``: a folder of geotagged images, each ``NAME.jpg`` with a ``NAME.json``
  sidecar ``{"position_enu": [x, y, z]}`` or ``{"lla": [lat, lon, alt]}`` (needs
  ``--scene`` for the ENU frame) and ``{"rotation_cam2world": 3x3}`` or
  ``{"heading_deg", "tilt_deg"}``; it serves the image taken nearest that pose
  (position, then orientation), with the sidecar's pose as the pose at exposure.

Fault injection for tests: ``CameraNode.drop_next(n)`` leaves the next ``n`` requests
unanswered (a lost frame).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mission.errors import RevisitError

log = logging.getLogger("revisit.camera")

BACKENDS = ("sim", "opencv", "replay")


def hint_rotation(hint) -> np.ndarray:
    """``(3, 3)`` cam2world of a ``PoseHint`` (its ``rotation_cam2world`` when sent, else
    heading / tilt through ``planning.view.rotation_from_heading_tilt``)."""
    from planning.view import rotation_from_heading_tilt

    extra = getattr(hint, "model_extra", None) or {}
    r = extra.get("rotation_cam2world")
    if r is not None:
        return np.asarray(r, dtype=np.float64).reshape(3, 3)
    return rotation_from_heading_tilt(float(hint.heading_deg), float(hint.tilt_deg))[0]


@dataclass
class Shot:
    """What a back end returns: JPEG bytes and the pose at exposure (ENU, cam2world)."""

    jpeg: bytes
    position: np.ndarray
    rotation: np.ndarray
    timestamp: float


class SimBackend:
    """Renders the T2 world (scene bundle with ``t2``) at the requested pose."""

    name = "sim"

    def __init__(self, scene: Path, cfg) -> None:
        from planning.scene import load_bundle

        bundle = load_bundle(scene, with_changes=False, texture_budget_mb=cfg.perception.texture_budget_mb)
        if bundle.t2 is None:
            raise RevisitError(f"{scene}: the sim camera needs the T2 world (t2 in scene.yaml)")
        self.geo = bundle.geo
        self.cam = _sim_camera(bundle, cfg)
        self._lock = threading.Lock()

    def capture(self, position: np.ndarray, rotation: np.ndarray) -> Shot:
        with self._lock:
            cap = self.cam.capture(position, rotation, time.time())
        jpeg = cap["jpeg"] if isinstance(cap, dict) else cap.jpeg
        rpos = cap["reported_position"] if isinstance(cap, dict) else cap.reported_position
        rrot = cap["reported_rotation"] if isinstance(cap, dict) else cap.reported_rotation
        return Shot(bytes(jpeg), np.asarray(rpos, float), np.asarray(rrot, float), time.time())


def _sim_camera(bundle, cfg):
    """The rehearsal's simulated camera (``mission.rehearsal._camera_for``), so a flight and
    a rehearsal see the same frames; ``mission.world.realism`` directly otherwise."""
    try:
        from mission.rehearsal import _camera_for
    except ImportError:
        from mission.world.realism import SimulatedCamera, get_profile

        return SimulatedCamera(bundle.t2, cfg.camera, get_profile(cfg.simulation.realism_profile), cfg.simulation,
                               lighting=bundle.t2_lighting)
    return _camera_for(bundle, cfg)


class OpenCVBackend:
    """A device (``0``) or a stream URL through ``cv2.VideoCapture``."""

    name = "opencv"

    def __init__(self, source: str, cfg) -> None:
        import cv2

        self.source = source
        self.cap = cv2.VideoCapture(int(source) if str(source).isdigit() else source)
        if not self.cap.isOpened():
            raise RevisitError(f"--source {source!r}: OpenCV cannot open this device or stream")
        self.quality = cfg.perception.jpeg_quality
        self._lock = threading.Lock()

    def capture(self, position: np.ndarray, rotation: np.ndarray) -> Shot:
        import cv2

        with self._lock:
            for _ in range(2):  # drop a buffered, stale frame
                self.cap.grab()
            ok, bgr = self.cap.retrieve()
        if not ok or bgr is None:
            raise RevisitError(f"camera {self.source!r} returned no image")
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.quality)])
        return Shot(buf.tobytes(), np.asarray(position, float), np.asarray(rotation, float), time.time())

    def close(self) -> None:
        self.cap.release()


class ReplayBackend:
    """Geotagged images of a folder, the nearest to the requested pose."""

    name = "replay"

    def __init__(self, folder: Path, scene: Path | None = None) -> None:
        from planning.view import rotation_from_heading_tilt

        folder = Path(folder)
        if not folder.is_dir():
            raise RevisitError(f"--source {folder}: not a folder of geotagged images")
        geo = None
        if scene is not None:
            from planning.scene import load_bundle

            geo = load_bundle(scene, with_t2=False, with_changes=False).geo
        self.images: list[tuple[Path, np.ndarray, np.ndarray]] = []
        for img in sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg")):
            side = img.with_suffix(".json")
            if not side.is_file():
                continue
            try:
                meta = json.loads(side.read_text())
            except ValueError as exc:
                raise RevisitError(f"{side}: not valid JSON: {exc}") from None
            if "position_enu" in meta:
                pos = np.asarray(meta["position_enu"], float).reshape(3)
            elif "lla" in meta:
                if geo is None:
                    raise RevisitError(f"{side}: a WGS84 'lla' pose needs --scene for the ENU frame")
                pos = geo.geodetic2enu(np.asarray(meta["lla"], float).reshape(1, 3))[0]
            else:
                raise RevisitError(f"{side}: needs 'position_enu' or 'lla'")
            if "rotation_cam2world" in meta:
                rot = np.asarray(meta["rotation_cam2world"], float).reshape(3, 3)
            else:
                rot = rotation_from_heading_tilt(float(meta.get("heading_deg", 0.0)), float(meta.get("tilt_deg", 0.0)))[0]
            self.images.append((img, pos, rot))
        if not self.images:
            raise RevisitError(f"{folder}: no JPEG with a JSON sidecar (NAME.jpg + NAME.json)")

    def capture(self, position: np.ndarray, rotation: np.ndarray) -> Shot:
        pos = np.array([p for _, p, _ in self.images])
        fwd = np.array([r[:, 2] for _, _, r in self.images])
        cost = np.linalg.norm(pos - np.asarray(position), axis=1) + 10.0 * (1.0 - fwd @ np.asarray(rotation)[:, 2])
        img, p, r = self.images[int(np.argmin(cost))]
        return Shot(img.read_bytes(), p, r, img.stat().st_mtime)


# --------------------------------------------------------------------------- MAVLink pose


@dataclass
class VehiclePose:
    """The vehicle's pose from its MAVLink telemetry at one instant.

    ``position_enu`` scene ENU metres; ``lla`` (lat, lon, alt AMSL) when it came from
    GLOBAL_POSITION_INT; ``attitude_deg`` (roll, pitch, yaw) of ATTITUDE (yaw clockwise
    from north, as PX4's NED yaw); ``gimbal`` (pitch deg, yaw deg, yaw_in_earth_frame) of
    GIMBAL_DEVICE_ATTITUDE_STATUS or MOUNT_ORIENTATION when the vehicle sends one;
    ``age_s`` how old the position sample is; ``position_from`` which message gave it."""

    position_enu: np.ndarray
    lla: tuple[float, float, float] | None
    attitude_deg: tuple[float, float, float]
    gimbal: tuple[float, float, bool] | None
    age_s: float
    position_from: str


def parse_mavlink_url(url: str) -> tuple[str, str, int]:
    """``udpin://HOST:PORT`` (listen), ``udpout://HOST:PORT`` (send heartbeats there and
    listen on the same socket), ``tcpout://HOST:PORT`` (connect) -> (scheme, host, port).
    The vehicle's extra MAVLink stream (PX4 ``mavlink start -o PORT``, ``revisit sitl-lite
    --extra-port PORT``, a mavlink-router UDP endpoint) is the usual source."""
    import re

    m = re.fullmatch(r"(udpin|udp|udpout|tcpout|tcp)://([^:/]*):(\d{1,5})", str(url).strip())
    if m is None:
        if str(url).startswith("serial://"):
            raise RevisitError(f"--mavlink {url}: the camera node reads MAVLink over UDP or TCP; route the serial "
                               "link with mavlink-router or MAVProxy to a UDP port (udpin://127.0.0.1:14601)")
        raise RevisitError(f"--mavlink {url!r}: expected udpin://HOST:PORT, udpout://HOST:PORT or tcpout://HOST:PORT")
    scheme = {"udp": "udpin", "tcp": "tcpout"}.get(m.group(1), m.group(1))
    port = int(m.group(3))
    if not 1 <= port <= 65535:
        raise RevisitError(f"--mavlink {url}: port must be 1..65535")
    host = m.group(2) or ("0.0.0.0" if scheme == "udpin" else "127.0.0.1")
    return scheme, host, port


def _quat_pitch_yaw(q) -> tuple[float, float]:
    """Pitch and yaw (degrees, ZYX Euler) of a MAVLink quaternion (w, x, y, z)."""
    import math

    w, x, y, z = (float(c) for c in q)
    pitch = math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))
    yaw = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
    return pitch, yaw


def body_tilt(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """``(3, 3)`` ENU rotation that tilts a camera fixed to the body from the level
    attitude (roll = pitch = 0, same yaw) to the vehicle's: ``T Rz(yaw) Ry(pitch) Rx(roll)
    Rz(yaw)^T T^T`` with ``T`` the NED -> ENU axis swap (identity when level)."""
    if roll_deg == 0.0 and pitch_deg == 0.0:
        return np.eye(3)
    from scipy.spatial.transform import Rotation

    t = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    full = Rotation.from_euler("ZYX", [yaw_deg, pitch_deg, roll_deg], degrees=True).as_matrix()
    level = Rotation.from_euler("Z", yaw_deg, degrees=True).as_matrix()
    return t @ full @ level.T @ t.T


def camera_rotation(rig, orientation: str | None, vp: VehiclePose) -> np.ndarray | None:
    """cam2world of one camera from the vehicle's attitude (``planning.view`` axes).

    Five-camera rig (fixed to the body): camera ``orientation`` looks at
    ``ORIENTATION_HEADING`` + the vehicle's yaw, tilted ``rig.tilt_deg`` (nadir: 0), tilted
    further by the vehicle's roll and pitch. Gimbal rig (stabilised): heading = vehicle yaw +
    gimbal yaw (or the gimbal's earth-frame yaw), tilt = 90 + gimbal pitch
    (``mission.upload.gimbal_pitch``). None when the attitude does not say it (an unknown
    orientation, no gimbal report): the request's hint is used then."""
    from planning.view import ORIENTATION_HEADING, ORIENTATIONS, rotation_from_heading_tilt

    roll, pitch, yaw = vp.attitude_deg
    if not np.isfinite(yaw):
        return None
    if rig.kind == "gimbal":
        if vp.gimbal is None:
            return None
        gp, gy, earth = vp.gimbal
        heading = gy if earth else yaw + gy
        return rotation_from_heading_tilt(heading % 360.0, min(180.0, max(0.0, 90.0 + gp)))[0]
    if orientation not in ORIENTATIONS:
        return None
    k = ORIENTATIONS.index(orientation)
    level = rotation_from_heading_tilt((ORIENTATION_HEADING[k] + yaw) % 360.0, 0.0 if k == 0 else rig.tilt_deg)[0]
    return body_tilt(roll, pitch, yaw) @ level


class MavlinkPose:
    """The vehicle's pose read from its MAVLink telemetry (listen-only; pymavlink decodes).

    Position: GLOBAL_POSITION_INT (lat / lon 1e-7 deg, altitude AMSL mm) through the scene
    bundle's ``geo`` into ENU; LOCAL_POSITION_NED relative to HOME_POSITION (its ``x, y, z``
    in the local frame, its lat / lon / alt in the scene) when no global position is fresh,
    or first with ``prefer="local"``. Attitude: ATTITUDE. Camera: GIMBAL_DEVICE_ATTITUDE_STATUS, else
    MOUNT_ORIENTATION. Only messages of ``system_id`` are used. A sample older than
    ``max_age_s`` (wall) is stale: ``latest()`` is then None and the node falls back to the
    request's pose hint."""

    def __init__(self, url: str, geo, *, system_id: int = 1, max_age_s: float = 1.0, prefer: str = "global") -> None:
        if prefer not in ("global", "local"):
            raise RevisitError(f"MAVLink position: prefer 'global' or 'local', got {prefer!r}")
        self.prefer = prefer
        self.url = url
        self.scheme, self.host, self.port = parse_mavlink_url(url)
        if geo is None:
            raise RevisitError(f"--mavlink {url}: the ENU frame of the pose needs the scene bundle (--scene)")
        self.geo = geo
        self.system_id = int(system_id)
        self.max_age_s = float(max_age_s)
        self.received = 0
        self._state: dict[str, tuple[float, Any]] = {}
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sock = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "MavlinkPose":
        import socket

        if self.scheme == "tcpout":
            s = socket.create_connection((self.host, self.port), timeout=5.0)
        else:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind((self.host, self.port) if self.scheme == "udpin" else ("0.0.0.0", 0))
        s.settimeout(0.2)
        self._sock = s
        self._thread = threading.Thread(target=self._run, name=f"camera-mavlink:{self.port}", daemon=True)
        self._thread.start()
        log.info("camera node: vehicle pose from MAVLink %s", self.url)
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def wait(self, timeout: float) -> bool:
        """True once a position and an attitude were heard (within ``timeout`` s)."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.latest() is not None:
                return True
            time.sleep(0.05)
        return False

    # ------------------------------------------------------------------ receive
    def _run(self) -> None:
        import socket

        from pymavlink.dialects.v20 import common as mav

        dec = mav.MAVLink(None)
        dec.robust_parsing = True
        enc = mav.MAVLink(None, srcSystem=self.system_id, srcComponent=mav.MAV_COMP_ID_CAMERA)
        last_hb = 0.0
        while not self._stop.is_set():
            sock = self._sock
            if sock is None:
                return
            if self.scheme in ("udpout", "tcpout") and time.monotonic() - last_hb > 1.0:
                # let the autopilot's MAVLink instance learn where to stream (a camera's heartbeat)
                last_hb = time.monotonic()
                hb = enc.heartbeat_encode(mav.MAV_TYPE_CAMERA, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
                try:
                    if self.scheme == "udpout":
                        sock.sendto(hb.pack(enc), (self.host, self.port))
                    else:
                        sock.sendall(hb.pack(enc))
                except OSError:
                    pass
            try:
                data = sock.recv(65536)
            except socket.timeout:
                continue
            except OSError:
                if self._stop.is_set():
                    return
                time.sleep(0.2)
                continue
            if not data and self.scheme == "tcpout":
                log.warning("MAVLink %s closed by the vehicle", self.url)
                return
            try:
                msgs = dec.parse_buffer(data) or []
            except mav.MAVError:
                continue
            now = time.monotonic()
            for m in msgs:
                if m.get_srcSystem() != self.system_id:
                    continue
                kind = m.get_type()
                if kind in ("GLOBAL_POSITION_INT", "LOCAL_POSITION_NED", "HOME_POSITION", "ATTITUDE",
                            "GIMBAL_DEVICE_ATTITUDE_STATUS", "MOUNT_ORIENTATION"):
                    with self._lock:
                        self._state[kind] = (now, m)
                        self.received += 1

    # ------------------------------------------------------------------ the pose
    def latest(self) -> VehiclePose | None:
        """The freshest pose, or None (no position or attitude within ``max_age_s``)."""
        import math

        now = time.monotonic()
        with self._lock:
            st = dict(self._state)

        def fresh(kind):
            v = st.get(kind)
            return v if v is not None and now - v[0] <= self.max_age_s else None

        att = fresh("ATTITUDE")
        if att is None:
            return None
        a = att[1]
        attitude = (math.degrees(a.roll), math.degrees(a.pitch), math.degrees(a.yaw) % 360.0)
        gp = fresh("GLOBAL_POSITION_INT")
        lp, home = fresh("LOCAL_POSITION_NED"), st.get("HOME_POSITION")
        if gp is not None and (self.prefer == "global" or lp is None or home is None):
            g = gp[1]
            lla = (g.lat * 1e-7, g.lon * 1e-7, g.alt * 1e-3)
            pos = self.geo.geodetic2enu(np.array([lla]))[0]
            t, src = gp[0], "GLOBAL_POSITION_INT"
        elif lp is not None and home is not None:
            h, p = home[1], lp[1]
            home_enu = self.geo.geodetic2enu(np.array([[h.latitude * 1e-7, h.longitude * 1e-7, h.altitude * 1e-3]]))[0]
            pos = home_enu + np.array([p.y - h.y, p.x - h.x, -(p.z - h.z)])
            lla, t, src = None, lp[0], "LOCAL_POSITION_NED"
        else:
            return None
        gimbal = None
        gs, mo = fresh("GIMBAL_DEVICE_ATTITUDE_STATUS"), fresh("MOUNT_ORIENTATION")
        if gs is not None:
            from pymavlink.dialects.v20 import common as mav

            pitch, yaw = _quat_pitch_yaw(gs[1].q)
            gimbal = (pitch, yaw, bool(gs[1].flags & mav.GIMBAL_DEVICE_FLAGS_YAW_IN_EARTH_FRAME))
        elif mo is not None:
            gimbal = (float(mo[1].pitch), float(mo[1].yaw), False)
        return VehiclePose(np.asarray(pos, np.float64), lla, attitude, gimbal, now - t, src)


class CameraNode:
    """Serves ``camera/capture`` on a ``mission.bus.Bus`` with one back end."""

    def __init__(self, bus, backend, camera_cfg, geo=None, *, mavlink: MavlinkPose | None = None, rig=None) -> None:
        from mission.bus import Intrinsics
        from planning.config import RigConfig

        self.bus = bus
        self.backend = backend
        self.intrinsics = Intrinsics.from_camera(camera_cfg)
        self.geo = geo if geo is not None else getattr(backend, "geo", None)
        self.mavlink = mavlink          #: the vehicle's pose from MAVLink (None: the request's hint)
        self.rig = rig if rig is not None else RigConfig()
        self.pose_sources: dict[str, int] = {}
        self.served = 0
        self.dropped = 0
        self._drop = 0
        self._lock = threading.Lock()
        self._sub = None

    def start(self) -> "CameraNode":
        self._sub = self.bus.serve_captures(self.handle)
        return self

    def close(self) -> None:
        if self._sub is not None:
            self._sub.close()
            self._sub = None

    def drop_next(self, n: int = 1) -> None:
        """Leave the next ``n`` requests unanswered (fault injection: a lost frame)."""
        with self._lock:
            self._drop += int(n)

    def handle(self, req):
        """One ``CaptureRequest`` -> the frames of its views (or None: nothing sent)."""
        from mission.bus import Frame, FrameMeta, PoseAtExposure, RigView

        with self._lock:
            if self._drop > 0:
                self._drop -= 1
                self.dropped += 1
                log.warning("dropping capture request seq %s (fault injection)", req.seq)
                return None
        views = req.views or [RigView(view_id=req.view_id, pose_hint=req.pose_hint)]
        frames = []
        for v in views:
            hint = v.pose_hint or req.pose_hint
            position, rotation, source, vp = self.pose_of(v, hint, req.seq)
            shot = self.backend.capture(position, rotation)
            lla = self.geo.enu2geodetic(shot.position[None])[0] if self.geo is not None else None
            extra = {} if vp is None else {"attitude_deg": tuple(round(float(c), 4) for c in vp.attitude_deg)}
            meta = FrameMeta(view_id=v.view_id, seq=req.seq, timestamp=shot.timestamp,
                             pose=PoseAtExposure.from_arrays(shot.position, shot.rotation, lla, **extra),
                             intrinsics=self.intrinsics, camera=v.camera, source=self.backend.name,
                             pose_source=source, pose_age_s=None if vp is None else round(vp.age_s, 3))
            frames.append(Frame(jpeg=shot.jpeg, meta=meta))
        with self._lock:
            self.served += len(frames)
        return frames

    def pose_of(self, view, hint, seq: int) -> tuple[np.ndarray, np.ndarray, str, VehiclePose | None]:
        """Where the camera of ``view`` is now: (position ENU, cam2world, pose source, the
        MAVLink sample). With a MAVLink link: the vehicle's position and, through the rig,
        the camera's rotation (``"mavlink"``; the hint's rotation when the attitude does not
        give it: ``"mavlink+hint_rotation"``); without one, or when its pose is stale: the
        request's hint (``"hint"``)."""
        vp = self.mavlink.latest() if self.mavlink is not None else None
        if self.mavlink is not None and vp is None:
            log.warning("capture seq %s: no fresh MAVLink pose; using the request's pose hint", seq)
        if vp is not None:
            name = getattr(hint, "orientation", None) or (view.camera if isinstance(view.camera, str) else None)
            rot = camera_rotation(self.rig, name, vp)
            source = "mavlink"
            if rot is None and hint is not None:
                rot, source = hint_rotation(hint), "mavlink+hint_rotation"
            if rot is not None:
                self._count(source)
                return vp.position_enu.copy(), rot, source, vp
        if hint is None:
            raise RevisitError(f"capture request seq {seq}: no pose for view {view.view_id}")
        self._count("hint")
        return np.asarray(hint.position_enu, float), hint_rotation(hint), "hint", None

    def _count(self, source: str) -> None:
        with self._lock:
            self.pose_sources[source] = self.pose_sources.get(source, 0) + 1


def make_backend(backend: str, cfg, scene: Path | None, source: str | None):
    if backend not in BACKENDS:
        raise RevisitError(f"--backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "sim":
        if scene is None:
            from mission.world.synth import demo_bundle

            scene = Path(demo_bundle())
        return SimBackend(Path(scene), cfg)
    if backend == "opencv":
        if source is None:
            raise RevisitError("--backend opencv needs --source (a device index such as 0, or a stream URL)")
        return OpenCVBackend(source, cfg)
    if source is None:
        raise RevisitError("--backend replay needs --source FOLDER of geotagged images")
    return ReplayBackend(Path(source), scene)


def make_pose_source(cfg, mavlink: str | None, geo) -> MavlinkPose | None:
    """The MAVLink pose source of ``--mavlink`` (or ``camera_node.mavlink``), started; None
    when neither names one."""
    url = mavlink or cfg.camera_node.mavlink
    if not url:
        return None
    return MavlinkPose(url, geo, system_id=cfg.vehicle.system_id, max_age_s=cfg.camera_node.pose_max_age_s).start()


def run_camera(config: Path | None, backend: str = "sim", scene: Path | None = None, source: str | None = None,
               *, mavlink: str | None = None, duration_s: float | None = None) -> None:
    """``revisit camera``: serve captures until Ctrl-C (or ``duration_s``). ``mavlink``: read
    the vehicle's pose from this MAVLink stream (default ``camera_node.mavlink``)."""
    from rich.console import Console

    from mission.bus import Bus, joining_config
    from mission.config import load_config

    cfg = load_config(config)
    console = Console(stderr=True)
    be = make_backend(backend, cfg, scene, source)
    geo = getattr(be, "geo", None)
    if geo is None and scene is not None:
        from planning.scene import load_bundle

        geo = load_bundle(scene, with_t2=False, with_changes=False).geo
    poses = make_pose_source(cfg, mavlink, geo)
    bus_cfg = joining_config(cfg.bus)  # the ground controller listens; the node joins it
    try:
        with Bus(bus_cfg) as bus:
            node = CameraNode(bus, be, cfg.camera, geo, mavlink=poses, rig=cfg.rig).start()
            where = f"pose from MAVLink {poses.url}" if poses is not None else "pose from the requests"
            console.print(f"camera node ({be.name}, {where}) serving {bus.keys.capture}; Ctrl-C stops")
            if poses is not None and not poses.wait(5.0):
                console.print(f"[yellow]no vehicle pose on {poses.url} yet[/]: the requests' pose hints are used until it comes")
            end = None if duration_s is None else time.monotonic() + duration_s
            try:
                while end is None or time.monotonic() < end:
                    time.sleep(0.2)
            except KeyboardInterrupt:
                pass
            finally:
                node.close()
                if hasattr(be, "close"):
                    be.close()
            console.print(f"camera node stopped after {node.served} frames (pose sources {node.pose_sources or 'none'})")
    finally:
        if poses is not None:
            poses.close()
