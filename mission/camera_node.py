"""The drone-side camera node (``revisit camera``): answers capture requests over Zenoh.

Protocol (``mission.bus``, docs/protocol.md): the ground controller sends a
``CaptureRequest`` as a query to ``<prefix>/<vehicle>/camera/capture``; the node replies
with one JPEG per requested view, each with its ``FrameMeta`` JSON attachment (view id,
capture sequence echoed, exposure time, pose at exposure, intrinsics, source).

Where the pose at exposure comes from: the controller puts the *autopilot's* pose at the
moment it asks (the vehicle is holding at the stop; ``PoseHint.position_enu`` and the
camera rotation ``rotation_cam2world``, an added key) into the request. Back ends:

- ``sim``: the simulated camera of the rehearsal world (``mission.world.realism``:
  T2 rendered at that pose taken as the true pose, the reported pose with the GNSS /
  attitude error of ``simulation``), the same camera object ``revisit rehearse`` uses, so
  a flight and a rehearsal of the same stops see the same frames;
- ``opencv``: ``cv2.VideoCapture`` of a device index or a stream URL; the pose is the
  autopilot's from the request (the node has no MAVLink link of its own);
- ``replay``: a folder of geotagged images, each ``NAME.jpg`` with a ``NAME.json``
  sidecar ``{"position_enu": [x, y, z]}`` or ``{"lla": [lat, lon, alt]}`` (needs
  ``--scene`` for the ENU frame) and ``{"rotation_cam2world": 3x3}`` or
  ``{"heading_deg", "tilt_deg"}``; it serves the image taken nearest the requested
  pose (position, then orientation), with the sidecar's pose as the pose at exposure.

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

        bundle = load_bundle(scene, with_changes=False)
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


class CameraNode:
    """Serves ``camera/capture`` on a ``mission.bus.Bus`` with one back end."""

    def __init__(self, bus, backend, camera_cfg, geo=None) -> None:
        from mission.bus import Intrinsics

        self.bus = bus
        self.backend = backend
        self.intrinsics = Intrinsics.from_camera(camera_cfg)
        self.geo = geo if geo is not None else getattr(backend, "geo", None)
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
            if hint is None:
                raise RevisitError(f"capture request seq {req.seq}: no pose for view {v.view_id}")
            shot = self.backend.capture(np.asarray(hint.position_enu, float), hint_rotation(hint))
            lla = self.geo.enu2geodetic(shot.position[None])[0] if self.geo is not None else None
            meta = FrameMeta(view_id=v.view_id, seq=req.seq, timestamp=shot.timestamp,
                             pose=PoseAtExposure.from_arrays(shot.position, shot.rotation, lla),
                             intrinsics=self.intrinsics, camera=v.camera, source=self.backend.name)
            frames.append(Frame(jpeg=shot.jpeg, meta=meta))
        with self._lock:
            self.served += len(frames)
        return frames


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


def run_camera(config: Path | None, backend: str = "sim", scene: Path | None = None, source: str | None = None,
               *, duration_s: float | None = None) -> None:
    """``revisit camera``: serve captures until Ctrl-C (or ``duration_s``)."""
    from rich.console import Console

    from mission.bus import Bus, joining_config
    from mission.config import load_config

    cfg = load_config(config)
    console = Console(stderr=True)
    be = make_backend(backend, cfg, scene, source)
    bus_cfg = joining_config(cfg.bus)  # the ground controller listens; the node joins it
    with Bus(bus_cfg) as bus:
        node = CameraNode(bus, be, cfg.camera).start()
        console.print(f"camera node ({be.name}) serving {bus.keys.capture}; Ctrl-C stops")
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
        console.print(f"camera node stopped after {node.served} frames")
