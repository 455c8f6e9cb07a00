"""Views v_j in R^6: position and orientation of a camera (paper Sec. 3.1, supp. 'Candidate
View Generation Details').

Conventions (one place, used everywhere):
- World frame: local ENU metres (x east, y north, z up).
- Camera frame: OpenCV (+z forward along the optical axis, +x right, +y down in the image).
- ``rotations[j]`` is ``cam2world``: its columns are the camera x, y, z axes in ENU;
  ``world2cam(p) = R^T (p - C)``.
- Orientation of a view is (heading psi, tilt t): psi is the compass heading of the
  image's 'up' direction (clockwise from north, degrees, as MAVLink yaw), t the angle of
  the optical axis from the vertical (0 = nadir). Gimbal pitch = -(90 - t) degrees.
- The five orientations (supp. Fig. 'padding_camera'): nadir, then tilted by ``tilt``
  toward +x (psi 90), -x (psi 270), +y (psi 0), -y (psi 180). The paper writes +-z for
  its y-up frame; in ENU those are +-y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning.config import CameraConfig

ORIENTATIONS: tuple[str, ...] = ("nadir", "+x", "-x", "+y", "-y")
#: heading (deg clockwise from north) of each orientation's tilt direction
ORIENTATION_HEADING: tuple[float, ...] = (0.0, 90.0, 270.0, 0.0, 180.0)

SOURCE_PRIOR = 0
SOURCE_REALTIME = 1


def rotation_from_heading_tilt(heading_deg: np.ndarray | float, tilt_deg: np.ndarray | float) -> np.ndarray:
    """``cam2world`` rotations ``(N, 3, 3)`` for headings and tilts (degrees, broadcast).

    z = sin t * h + cos t * (0, 0, -1) with h = (sin psi, cos psi, 0) the horizontal heading;
    y = -(cos t * h + sin t * (0, 0, 1)) (image 'up' points along the heading); x = y x z.
    """
    psi = np.radians(np.atleast_1d(np.asarray(heading_deg, dtype=np.float64)))
    t = np.radians(np.atleast_1d(np.asarray(tilt_deg, dtype=np.float64)))
    psi, t = np.broadcast_arrays(psi, t)
    h = np.stack([np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=-1)
    down = np.array([0.0, 0.0, -1.0])
    up = np.array([0.0, 0.0, 1.0])
    z = np.sin(t)[:, None] * h + np.cos(t)[:, None] * down
    y = -(np.cos(t)[:, None] * h + np.sin(t)[:, None] * up)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=-1)


def orientation_rotations(tilt_deg: float) -> np.ndarray:
    """``(5, 3, 3)`` cam2world rotations of the five orientations in ``ORIENTATIONS`` order."""
    tilts = np.array([0.0, tilt_deg, tilt_deg, tilt_deg, tilt_deg])
    return rotation_from_heading_tilt(np.array(ORIENTATION_HEADING), tilts)


def heading_tilt_of(rotations: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of ``rotation_from_heading_tilt``: (heading deg in [0, 360), tilt deg)."""
    r = np.asarray(rotations).reshape(-1, 3, 3)
    z = r[:, :, 2]
    up_img = -r[:, :, 1]
    tilt = np.degrees(np.arccos(np.clip(-z[:, 2], -1.0, 1.0)))
    heading = np.degrees(np.arctan2(up_img[:, 0], up_img[:, 1])) % 360.0
    return heading, tilt


@dataclass
class ViewSet:
    """A set of views as arrays (struct of arrays, vectorised everywhere).

    ``positions (N, 3)`` ENU metres; ``rotations (N, 3, 3)`` cam2world; ``orientation (N,)``
    index into ``ORIENTATIONS`` (-1 for free orientations); ``station (N,)`` id of the
    capture stop (a 5-camera rig captures every view of one station at once);
    ``source (N,)`` ``SOURCE_PRIOR`` or ``SOURCE_REALTIME``.
    """

    positions: np.ndarray
    rotations: np.ndarray
    orientation: np.ndarray
    station: np.ndarray
    source: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.positions)
        self.positions = np.asarray(self.positions, dtype=np.float64).reshape(n, 3)
        self.rotations = np.asarray(self.rotations, dtype=np.float64).reshape(n, 3, 3)
        self.orientation = np.asarray(self.orientation, dtype=np.int8).reshape(n)
        self.station = np.asarray(self.station, dtype=np.int64).reshape(n)
        self.source = np.asarray(self.source, dtype=np.int8).reshape(n)

    def __len__(self) -> int:
        return len(self.positions)

    @classmethod
    def empty(cls) -> "ViewSet":
        return cls(np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), np.zeros(0), np.zeros(0))

    @property
    def forward(self) -> np.ndarray:
        """``(N, 3)`` unit optical axes in ENU."""
        return self.rotations[:, :, 2]

    def heading_tilt(self) -> tuple[np.ndarray, np.ndarray]:
        return heading_tilt_of(self.rotations)

    def subset(self, index: np.ndarray) -> "ViewSet":
        index = np.asarray(index)
        return ViewSet(
            self.positions[index],
            self.rotations[index],
            self.orientation[index],
            self.station[index],
            self.source[index],
        )

    @staticmethod
    def concat(sets: list["ViewSet"]) -> "ViewSet":
        sets = [s for s in sets if len(s)]
        if not sets:
            return ViewSet.empty()
        return ViewSet(
            np.concatenate([s.positions for s in sets]),
            np.concatenate([s.rotations for s in sets]),
            np.concatenate([s.orientation for s in sets]),
            np.concatenate([s.station for s in sets]),
            np.concatenate([s.source for s in sets]),
        )

    def to_records(self) -> list[dict]:
        heading, tilt = self.heading_tilt()
        return [
            {
                "position_enu": [round(float(c), 4) for c in self.positions[i]],
                "heading_deg": round(float(heading[i]), 3),
                "tilt_deg": round(float(tilt[i]), 3),
                "orientation": ORIENTATIONS[self.orientation[i]] if self.orientation[i] >= 0 else "free",
                "station": int(self.station[i]),
                "source": "prior" if self.source[i] == SOURCE_PRIOR else "realtime",
            }
            for i in range(len(self))
        ]


def intrinsics_matrix(camera: CameraConfig) -> np.ndarray:
    """``(3, 3)`` pinhole matrix K."""
    cx, cy = camera.principal
    return np.array([[camera.focal_x, 0.0, cx], [0.0, camera.focal_y, cy], [0.0, 0.0, 1.0]])


def world2cam(points: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``(N, 3)`` world points into one camera's frame: ``R^T (p - C)``."""
    return (np.asarray(points) - np.asarray(position)[None, :]) @ np.asarray(rotation)


def project(points: np.ndarray, position: np.ndarray, rotation: np.ndarray, camera: CameraConfig) -> tuple[np.ndarray, np.ndarray]:
    """Project ``(N, 3)`` world points: returns pixel coordinates ``(N, 2)`` (undistorted
    pinhole, pixel centres at integers) and depth along the optical axis ``(N,)``."""
    pc = world2cam(points, position, rotation)
    z = pc[:, 2]
    cx, cy = camera.principal
    with np.errstate(divide="ignore", invalid="ignore"):
        u = camera.focal_x * pc[:, 0] / z + cx
        v = camera.focal_y * pc[:, 1] / z + cy
    return np.stack([u, v], axis=1), z


def pixel_rays(camera: CameraConfig, position: np.ndarray, rotation: np.ndarray, stride: int = 1) -> np.ndarray:
    """``(H', W', 6)`` open3d ray tensor data (origin, unit direction) for every ``stride``-th pixel."""
    cx, cy = camera.principal
    us = np.arange(0, camera.width, stride, dtype=np.float64)
    vs = np.arange(0, camera.height, stride, dtype=np.float64)
    uu, vv = np.meshgrid(us, vs)
    d_cam = np.stack([(uu - cx) / camera.focal_x, (vv - cy) / camera.focal_y, np.ones_like(uu)], axis=-1)
    d_world = d_cam @ np.asarray(rotation).T
    d_world /= np.linalg.norm(d_world, axis=-1, keepdims=True)
    origin = np.broadcast_to(np.asarray(position, dtype=np.float64), d_world.shape)
    return np.concatenate([origin, d_world], axis=-1)
