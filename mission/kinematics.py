"""Kinematic vehicle for the rehearsal: how long a flown path takes.

A point-mass multicopter flying straight legs between capture stops:

- each leg is flown with a trapezoidal speed profile (accelerate at ``a``, cruise at
  ``v``, decelerate at ``a``, stop at the view): ``t = d / v + v / a`` when
  ``d >= v**2 / a``, else ``t = 2 sqrt(d / a)`` (triangular profile);
- the speed limit of a leg combines the horizontal cruise speed and the vertical climb
  speed: ``v = min(v_h / |cos e|, v_z / |sin e|)`` for a leg at elevation angle ``e``;
- the yaw to the next view's heading turns at ``yaw_rate`` while flying: a leg takes
  ``max(t_translate, |d psi| / yaw_rate)``;
- every capture holds the vehicle for ``capture_time_s`` (settle + shutter);
- a flight is: take-off at home, vertical climb to the safe height, legs to each stop,
  return to home at the safe height, vertical descent.

``VehicleConfig`` (``mission.config``) provides the limits. Pure arithmetic, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mission.config import VehicleConfig


def leg_time(distance: float, speed: float, accel: float) -> float:
    """Time (s) of a rest-to-rest straight leg with a trapezoidal speed profile."""
    if distance <= 0.0:
        return 0.0
    if distance >= speed * speed / accel:
        return distance / speed + speed / accel
    return 2.0 * math.sqrt(distance / accel)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@dataclass
class KinematicVehicle:
    """State of the simulated vehicle: position (ENU m), heading (deg), clock (s), and the
    flown track ``track (K, 4)`` rows (t, x, y, z) at every stop."""

    cfg: VehicleConfig
    home: np.ndarray
    position: np.ndarray = field(init=False)
    heading_deg: float = 0.0
    time_s: float = 0.0
    distance_m: float = 0.0
    captures: int = 0
    track: list[tuple[float, float, float, float]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.home = np.asarray(self.home, dtype=np.float64).reshape(3)
        self.position = self.home.copy()
        self.track = [(0.0, *map(float, self.home))]

    def _speed_along(self, delta: np.ndarray) -> float:
        d = float(np.linalg.norm(delta))
        if d == 0.0:
            return self.cfg.cruise_speed_m_s
        horiz = float(np.linalg.norm(delta[:2])) / d
        vert = abs(float(delta[2])) / d
        limits = []
        if horiz > 1e-9:
            limits.append(self.cfg.cruise_speed_m_s / horiz)
        if vert > 1e-9:
            limits.append(self.cfg.climb_speed_m_s / vert)
        return min(limits)

    def fly_to(self, target: np.ndarray, heading_deg: float | None = None) -> float:
        """Fly a straight leg to ``target (3,)``, turning to ``heading_deg``; returns the
        leg's duration (s) and advances the clock, odometer and track."""
        target = np.asarray(target, dtype=np.float64).reshape(3)
        delta = target - self.position
        d = float(np.linalg.norm(delta))
        t = leg_time(d, self._speed_along(delta), self.cfg.max_accel_m_s2)
        if heading_deg is not None:
            turn = abs(_wrap_deg(heading_deg - self.heading_deg))
            t = max(t, turn / self.cfg.yaw_rate_deg_s)
            self.heading_deg = float(heading_deg) % 360.0
        self.time_s += t
        self.distance_m += d
        self.position = target
        self.track.append((self.time_s, *map(float, target)))
        return t

    def turn_to(self, heading_deg: float) -> float:
        """Yaw in place (a gimbal rig between orientations of one stop)."""
        t = abs(_wrap_deg(heading_deg - self.heading_deg)) / self.cfg.yaw_rate_deg_s
        self.heading_deg = float(heading_deg) % 360.0
        self.time_s += t
        return t

    def capture(self) -> float:
        """Hold for one capture; returns the time spent."""
        self.time_s += self.cfg.capture_time_s
        self.captures += 1
        return self.cfg.capture_time_s

    def take_off(self, height: float) -> float:
        """Vertical climb from home to ``height`` (ENU z)."""
        return self.fly_to(np.array([self.position[0], self.position[1], height]))

    def return_home(self) -> float:
        """Back to home at the current height, then a vertical descent."""
        t = self.fly_to(np.array([self.home[0], self.home[1], self.position[2]]))
        return t + self.fly_to(self.home)

    @property
    def track_array(self) -> np.ndarray:
        """``(K, 4)`` rows (t, x, y, z)."""
        return np.asarray(self.track, dtype=np.float64).reshape(-1, 4)


def path_length(points: np.ndarray) -> float:
    """Length of the polyline through ``points (K, 3)``."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0
