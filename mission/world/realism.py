"""The simulated camera of the rehearsal world (issue 3): render the T2 world at the
vehicle's TRUE pose, attach the pose the vehicle would REPORT (GNSS ~1 m, attitude
~0.5 deg error) and degrade the image as a real flight does, by a named realism profile.

Image model of one capture (applied in this order, all seeded by (seed, capture index)):

    world      vehicles moved along their lane and some repainted (once per camera)
    render     T2 albedo lit by the profile's sun (shadow rays), Renderer(lighting="none")
    season     vegetation pixels mixed toward autumn colours by ``season``
    water      water pixels replaced by a new ripple pattern and brightness every capture
    exposure   I *= 2^(ev) * white_balance (per-capture jitter), then vignetting
    optics     Gaussian blur (sigma px) and motion blur (px along a random direction)
    sensor     shot + read noise: sigma^2 = read^2 + shot * I
    codec      JPEG at ``jpeg_quality``; ``Capture.rgb`` is the decoded JPEG

Reported pose: position = true + bias + white noise (bias ~0.8 sigma fixed per flight,
white ~0.6 sigma per capture, so ~sigma per axis in total); rotation = exp([w]x) R_true
with w ~ N(0, attitude_sigma) per axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from mission.config import SimulationConfig
from planning.config import LABEL_ID, CameraConfig
from planning.scene import Mesh
from perception.render import Renderer, Sun


@dataclass
class RealismProfile:
    """How far a capture is from an ideal render (see the module docstring)."""

    name: str = "default"
    sun_azimuth_deg: float = 232.0
    sun_elevation_deg: float = 36.0
    ambient: float = 0.38
    intensity: float = 0.72
    shadows: bool = True
    exposure_ev_sigma: float = 0.12
    exposure_ev_mean: float = 0.1
    white_balance: tuple[float, float, float] = (1.06, 1.0, 0.9)
    white_balance_jitter: float = 0.025
    vignetting: float = 0.22
    blur_sigma_px: float = 0.7
    motion_blur_px: float = 0.8
    read_noise: float = 2.0  # 0..255 units
    shot_noise: float = 0.04  # variance per unit intensity
    jpeg_quality: int = 85
    season: float = 0.45  # 0 = as T2's albedo, 1 = full autumn
    vehicle_move_m: float = 25.0
    vehicle_repaint: float = 0.3  # fraction of vehicles with another colour
    water_variation: float = 1.0
    haze: float = 0.03


PROFILES: dict[str, RealismProfile] = {
    "default": RealismProfile(),
    "none": RealismProfile(
        name="none", sun_azimuth_deg=135.0, sun_elevation_deg=50.0, ambient=0.35, intensity=0.75, shadows=False,
        exposure_ev_sigma=0.0, exposure_ev_mean=0.0, white_balance=(1.0, 1.0, 1.0), white_balance_jitter=0.0,
        vignetting=0.0, blur_sigma_px=0.0, motion_blur_px=0.0, read_noise=0.0, shot_noise=0.0, jpeg_quality=95,
        season=0.0, vehicle_move_m=0.0, vehicle_repaint=0.0, water_variation=0.0, haze=0.0),
    "harsh": RealismProfile(
        name="harsh", sun_azimuth_deg=255.0, sun_elevation_deg=22.0, ambient=0.32, intensity=0.8,
        exposure_ev_sigma=0.3, exposure_ev_mean=-0.2, white_balance=(0.92, 1.0, 1.12), white_balance_jitter=0.05,
        vignetting=0.35, blur_sigma_px=1.2, motion_blur_px=2.0, read_noise=4.0, shot_noise=0.08, jpeg_quality=70,
        season=0.85, vehicle_move_m=40.0, vehicle_repaint=0.5, water_variation=1.5, haze=0.08),
}


def get_profile(name: str) -> RealismProfile:
    """A named realism profile: ``default``, ``none`` (ideal) or ``harsh``."""
    try:
        return replace(PROFILES[name])
    except KeyError:
        raise ValueError(f"unknown realism profile {name!r}; expected one of {', '.join(PROFILES)}") from None


@dataclass
class Capture:
    """One simulated frame. ``rgb (H, W, 3) uint8`` is the decoded ``jpeg``; poses are
    ``(3,)`` ENU metres and ``(3, 3)`` cam2world. ``depth`` / ``label`` are the true render's
    (for evaluation only; a real camera has none)."""

    rgb: np.ndarray
    jpeg: bytes
    timestamp: float
    index: int
    true_position: np.ndarray
    true_rotation: np.ndarray
    reported_position: np.ndarray
    reported_rotation: np.ndarray
    depth: np.ndarray | None = field(default=None, repr=False)
    label: np.ndarray | None = field(default=None, repr=False)


def _rotvec_matrix(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


def move_vehicles(mesh: Mesh, rng: np.random.Generator, move_m: float, repaint: float) -> Mesh:
    """A copy of ``mesh`` with every vehicle object shifted along its long axis by up to
    ``move_m`` metres and a ``repaint`` fraction recoloured."""
    veh = mesh.face_labels == LABEL_ID["vehicle"]
    if not veh.any() or (move_m <= 0 and repaint <= 0):
        return mesh
    v = mesh.vertices.copy()
    col = mesh.vertex_colors.copy()
    vobj = np.full(len(v), -1, np.int64)
    vobj[mesh.faces[veh].ravel()] = np.repeat(mesh.face_object[veh], 3)
    objs = np.unique(mesh.face_object[veh])
    lo, hi = mesh.vertices[:, :2].min(axis=0) + 3.0, mesh.vertices[:, :2].max(axis=0) - 3.0  # stay on the site
    for o in objs:
        idx = np.flatnonzero(vobj == o)
        ext = np.ptp(v[idx, :2], axis=0)
        axis = 0 if ext[0] >= ext[1] else 1
        if move_m > 0:
            d = rng.uniform(-move_m, move_m)
            d = float(np.clip(d, lo[axis] - v[idx, axis].min(), hi[axis] - v[idx, axis].max()))
            v[idx, axis] += d
        if rng.random() < repaint:
            col[idx, :3] = np.clip(col[idx, :3] * rng.uniform(0.3, 1.6, 3), 0, 1)
    return replace(mesh, vertices=v, vertex_colors=col)


def _smooth_noise(shape: tuple[int, int], rng: np.random.Generator, cell: int) -> np.ndarray:
    import cv2

    h, w = shape
    small = rng.standard_normal((max(2, h // cell + 2), max(2, w // cell + 2))).astype(np.float32)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)


class SimulatedCamera:
    """The drone's camera in the rehearsal world (T2 mesh), see the module docstring."""

    def __init__(self, world: Mesh, camera: CameraConfig, profile: RealismProfile, sim: SimulationConfig,
                 lighting: str = "none"):
        self.camera = camera
        self.profile = profile
        self.sim = sim
        rng = np.random.default_rng([sim.seed, 0x5EED])
        self.world = move_vehicles(world, rng, profile.vehicle_move_m, profile.vehicle_repaint)
        sun = Sun(profile.sun_azimuth_deg, profile.sun_elevation_deg, profile.ambient, profile.intensity, profile.shadows)
        self.renderer = Renderer(self.world, lighting="baked" if lighting == "baked" else "none", sun=sun)
        self.gnss_bias = rng.normal(0.0, 0.8 * sim.gnss_sigma_m, 3)
        self.index = 0
        self._vignette: np.ndarray | None = None

    # -------------------------------------------------------------- pose
    def reported_pose(self, position: np.ndarray, rotation: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """True pose plus the GNSS and attitude error of one capture."""
        pos = np.asarray(position, np.float64) + self.gnss_bias + rng.normal(0.0, 0.6 * self.sim.gnss_sigma_m, 3)
        w = rng.normal(0.0, math.radians(self.sim.attitude_sigma_deg), 3)
        return pos, _rotvec_matrix(w) @ np.asarray(rotation, np.float64)

    # -------------------------------------------------------------- image
    def degrade(self, rgb: np.ndarray, label: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Season, water, exposure, white balance, vignetting, blur, noise ``(H, W, 3)``
        uint8 -> float32 0..255 (JPEG is applied by ``capture``)."""
        import cv2

        p = self.profile
        img = rgb.astype(np.float32)
        h, w = label.shape
        if p.season > 0:
            veg = label == LABEL_ID["vegetation"]
            if veg.any():
                autumn = np.array([168.0, 120.0, 46.0], np.float32)
                lum = img[veg].mean(axis=1, keepdims=True)
                patch = _smooth_noise((h, w), rng, 24)[veg][:, None]
                mix = np.clip(p.season * (0.75 + 0.35 * patch), 0, 1)
                img[veg] = img[veg] * (1 - mix) + mix * autumn * (lum / 70.0)
        if p.water_variation > 0:
            wat = label == LABEL_ID["water"]
            if wat.any():
                ripple = _smooth_noise((h, w), rng, 2) * 0.6 + _smooth_noise((h, w), rng, 12)
                level = rng.uniform(0.7, 1.4)
                tint = np.array([40.0, 62.0, 70.0], np.float32) * rng.uniform(0.8, 1.2, 3)
                wv = tint * level * (1.0 + 0.25 * p.water_variation * ripple[wat])[:, None]
                glint = ripple[wat] > 2.9 - 0.3 * p.water_variation
                wv[glint] = 0.5 * wv[glint] + 110.0
                img[wat] = wv
        gain = 2.0 ** (p.exposure_ev_mean + rng.normal(0.0, p.exposure_ev_sigma)) if p.exposure_ev_sigma or p.exposure_ev_mean else 1.0
        wb = np.asarray(p.white_balance, np.float32) * (1.0 + rng.normal(0.0, p.white_balance_jitter, 3)).astype(np.float32)
        img *= np.float32(gain) * wb
        if p.haze > 0:
            img = img * (1 - p.haze) + p.haze * 215.0
        if p.vignetting > 0:
            if self._vignette is None or self._vignette.shape != (h, w):
                yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
                r2 = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
                self._vignette = 1.0 - r2
            img *= (1.0 - p.vignetting * (1.0 - self._vignette))[..., None]
        if p.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), p.blur_sigma_px)
        if p.motion_blur_px > 0.5:
            L = int(math.ceil(p.motion_blur_px)) * 2 + 1
            k = np.zeros((L, L), np.float32)
            ang = rng.uniform(0, math.pi)
            c = L // 2
            for t in np.linspace(-p.motion_blur_px / 2, p.motion_blur_px / 2, 4 * L):
                k[int(round(c + t * math.sin(ang))), int(round(c + t * math.cos(ang)))] += 1
            img = cv2.filter2D(img, -1, k / k.sum())
        if p.read_noise > 0 or p.shot_noise > 0:
            sigma = np.sqrt(p.read_noise ** 2 + p.shot_noise * np.clip(img, 0, None))
            img += sigma * rng.standard_normal(img.shape).astype(np.float32)
        return np.clip(img, 0, 255)

    def capture(self, position: np.ndarray, rotation: np.ndarray, timestamp: float = 0.0) -> Capture:
        """Render, degrade and encode one frame at the TRUE pose; attach the REPORTED pose."""
        import cv2

        index = self.index
        self.index += 1
        rng = np.random.default_rng([self.sim.seed, index, 0xCA])
        pos = np.asarray(position, np.float64).reshape(3)
        rot = np.asarray(rotation, np.float64).reshape(3, 3)
        res = self.renderer.render(self.camera, pos, rot)
        img = self.degrade(res.rgb, res.label, rng)
        bgr = cv2.cvtColor(img.astype(np.uint8), cv2.COLOR_RGB2BGR)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(self.profile.jpeg_quality)])
        if not ok:
            raise RuntimeError("JPEG encoding failed")
        jpeg = buf.tobytes()
        rgb = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        rpos, rrot = self.reported_pose(pos, rot, rng)
        return Capture(rgb=rgb, jpeg=jpeg, timestamp=float(timestamp), index=index, true_position=pos, true_rotation=rot,
                       reported_position=rpos, reported_rotation=rrot, depth=res.depth, label=res.label)
