"""The safety envelope: every waypoint checked before arming and before every upload.

Checks (issue 6, 'Controller'), each over the waypoints of a segment and, for the
clearance, over points sampled every ``leg_step_m`` along the legs between them:

- clearance above T1: a vertical ray cast down onto the T1 mesh (open3d
  ``RaycastingScene``) from above each point; ``clearance = z - z_hit`` must be at least
  ``vehicle.min_clearance_m`` (a point with no T1 surface below is measured against the
  lowest T1 vertex);
- inside the geofence: the padded scene polygon (``geofence_polygon``: the convex hull of
  the T1 footprint grown by ``vehicle.geofence_margin_m``, shapely, mitred corners so the
  polygon keeps few vertices for the autopilot's fence);
- below the altitude limit: ``z - z_home <= vehicle.max_altitude_m`` (the fence ceiling);
- battery: the energy to fly the segment and then home with the reserve left,
  ``E = P t / 3600`` Wh with ``t`` from the trapezoidal leg model of
  ``mission.kinematics`` (``leg_time``) plus ``capture_time_s`` per capture and the
  return (cruise home at the current height, then the descent):
  ``battery_pct - 100 E / capacity >= battery_reserve_pct``.

A rehearsal also measures its flown track over the T2 world (``track_clearance``): what the
T1 checks cannot see, a building put up since T1 under the view plane.

``FeasibilityReport`` keeps every figure; ``text()`` is the operator's report and
``write_png`` draws it (top-down: fence, T1 height map, waypoints coloured by clearance,
the route and home; side: height profile of the route over T1). Frames: scene ENU metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mission.errors import RevisitError
from mission.kinematics import leg_time


class SafetyError(RevisitError):
    """A segment outside the safety envelope; the message lists the failed checks."""


@dataclass
class Envelope:
    """What the checks need: the T1 ray caster, the fence, limits and the energy model.

    ``fence_xy (K, 2)`` ENU polygon; ``home (3,)`` ENU; ``z_top`` a height above T1
    (ray origin); ``z_floor`` the lowest T1 point."""

    raycaster: object
    fence_xy: np.ndarray
    home: np.ndarray
    z_top: float
    z_floor: float
    min_clearance_m: float
    max_alt_m: float
    reserve_pct: float
    capacity_wh: float
    power_w: float
    cruise_m_s: float
    climb_m_s: float
    accel_m_s2: float
    capture_time_s: float
    descent_m_s: float = 1.5
    leg_step_m: float = 5.0

    @classmethod
    def from_config(cls, t1, vehicle_cfg, home: np.ndarray, fence_xy: np.ndarray | None = None) -> "Envelope":
        """From the T1 ``planning.scene.Mesh`` and ``mission.config.VehicleConfig``."""
        v = vehicle_cfg
        fence = geofence_polygon(t1, v.geofence_margin_m) if fence_xy is None else np.asarray(fence_xy, float)
        return cls(raycaster=t1.raycasting_scene(), fence_xy=fence, home=np.asarray(home, float).reshape(3),
                   z_top=float(t1.vertices[:, 2].max()) + 50.0, z_floor=float(t1.vertices[:, 2].min()),
                   min_clearance_m=v.min_clearance_m, max_alt_m=v.max_altitude_m, reserve_pct=v.battery_reserve_pct,
                   capacity_wh=v.battery_capacity_wh, power_w=v.power_w, cruise_m_s=v.cruise_speed_m_s,
                   climb_m_s=v.climb_speed_m_s, accel_m_s2=v.max_accel_m_s2, capture_time_s=v.capture_time_s)

    # ------------------------------------------------------------------ geometry
    def surface_below(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` height of the highest T1 surface under each ``xy (N, 2)`` (z_floor where none)."""
        return surface_below(self.raycaster, xy, self.z_top, self.z_floor)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` height of each ENU point ``(N, 3)`` above the T1 surface below it."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return p[:, 2] - self.surface_below(p[:, :2])

    def inside_fence(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the point's xy lies inside (or on) the fence polygon."""
        from shapely import contains_xy, intersects_xy
        from shapely.geometry import Polygon

        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        poly = Polygon(self.fence_xy)
        return np.asarray(contains_xy(poly, p[:, 0], p[:, 1]) | intersects_xy(poly.boundary, p[:, 0], p[:, 1]))

    # ------------------------------------------------------------------ energy
    def flight_time(self, start: np.ndarray, waypoints: np.ndarray, captures: int) -> tuple[float, float]:
        """(segment seconds, return-home seconds) from ``start (3,)`` through
        ``waypoints (N, 3)`` with ``captures`` holds, then home at the last height and down."""
        pts = np.vstack([np.asarray(start, float).reshape(1, 3), np.asarray(waypoints, float).reshape(-1, 3)])
        seg = sum(self._leg(pts[i], pts[i + 1]) for i in range(len(pts) - 1)) + captures * self.capture_time_s
        last = pts[-1]
        above_home = np.array([self.home[0], self.home[1], last[2]])
        back = self._leg(last, above_home) + max(0.0, last[2] - self.home[2]) / self.descent_m_s
        return float(seg), float(back)

    def _leg(self, a: np.ndarray, b: np.ndarray) -> float:
        d = b - a
        dist = float(np.linalg.norm(d))
        if dist == 0.0:
            return 0.0
        h = float(np.linalg.norm(d[:2])) / dist
        v = abs(float(d[2])) / dist
        limits = ([self.cruise_m_s / h] if h > 1e-9 else []) + ([self.climb_m_s / v] if v > 1e-9 else [])
        return leg_time(dist, min(limits), self.accel_m_s2)

    def pct_for(self, seconds: float) -> float:
        """Battery percent used by ``seconds`` of flight at ``power_w``."""
        return 100.0 * self.power_w * seconds / 3600.0 / self.capacity_wh

    def home_reserve_pct(self, position: np.ndarray) -> float:
        """Battery percent needed to fly home from ``position`` and land with the reserve."""
        _, back = self.flight_time(position, np.zeros((0, 3)), 0)
        return self.pct_for(back) + self.reserve_pct


def surface_below(raycaster, xy: np.ndarray, z_top: float, z_floor: float) -> np.ndarray:
    """``(N,)`` height of the highest surface of ``raycaster`` (an open3d ``RaycastingScene``)
    under each ``xy (N, 2)``: a vertical ray cast down from ``z_top``; ``z_floor`` where none."""
    import open3d as o3d

    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    rays = np.zeros((len(xy), 6), np.float32)
    rays[:, :2] = xy
    rays[:, 2] = z_top
    rays[:, 5] = -1.0
    t = raycaster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    return np.where(np.isfinite(t), z_top - t, z_floor)


@dataclass
class WorldClearance:
    """How close a flown track came to the structure of a world mesh (``track_clearance``):
    ``min_m`` the least height over the surface below, ``at_enu`` where, ``below`` how many
    track samples were under ``limit_m`` (``vehicle.min_clearance_m``), ``samples`` how many
    were checked (every ``step_m`` along the track, the take-off and landing column over home
    left out)."""

    min_m: float
    at_enu: list[float]
    below: int
    samples: int
    limit_m: float
    step_m: float

    def to_record(self) -> dict:
        return {"min_m": round(self.min_m, 2), "at_enu": [round(float(c), 2) for c in self.at_enu],
                "below_limit": int(self.below), "samples": int(self.samples), "limit_m": float(self.limit_m),
                "step_m": float(self.step_m)}


def track_clearance(mesh, track: np.ndarray, home: np.ndarray, limit_m: float, *, step_m: float = 2.0,
                    home_radius_m: float = 3.0) -> WorldClearance | None:
    """The clearance of a flown ``track (K, 3)`` ENU over ``mesh`` (a ``planning.scene.Mesh``):
    in a rehearsal, the T2 world -- what the vehicle really flew over, new towers included,
    which the envelope's T1 check cannot know. The track is resampled every ``step_m``; the
    samples within ``home_radius_m`` (plan) of ``home`` (the take-off climb, the landing) are
    left out. None when no sample is left."""
    p = np.asarray(track, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        return None
    pts = _leg_samples(p[0], p[1:], step_m) if len(p) > 1 else p
    home = np.asarray(home, dtype=np.float64).reshape(3)
    pts = pts[np.linalg.norm(pts[:, :2] - home[:2], axis=1) > home_radius_m]
    if not len(pts):
        return None
    z_top = float(max(mesh.vertices[:, 2].max(), pts[:, 2].max())) + 10.0
    clear = pts[:, 2] - surface_below(mesh.raycasting_scene(), pts[:, :2], z_top, float(mesh.vertices[:, 2].min()))
    k = int(np.argmin(clear))
    return WorldClearance(float(clear[k]), pts[k].tolist(), int(np.count_nonzero(clear < limit_m)), int(len(pts)),
                          float(limit_m), float(step_m))


def geofence_polygon(t1, margin_m: float) -> np.ndarray:
    """``(K, 2)`` ENU polygon: convex hull of the T1 footprint grown by ``margin_m`` (mitred)."""
    from shapely.geometry import MultiPoint

    hull = MultiPoint(np.asarray(t1.vertices)[:, :2]).convex_hull
    grown = hull.buffer(float(margin_m), join_style="mitre", mitre_limit=10.0).simplify(0.5)
    xy = np.asarray(grown.exterior.coords)[:-1]
    return xy


@dataclass
class Check:
    name: str
    ok: bool
    detail: str


@dataclass
class FeasibilityReport:
    """All figures of one envelope check. Arrays per waypoint ``(N,)``; ``legs_*`` over
    the points sampled along the legs."""

    what: str
    waypoints: np.ndarray
    labels: list[str]
    clearance: np.ndarray
    inside: np.ndarray
    alt_rel: np.ndarray
    legs_points: np.ndarray
    legs_clearance: np.ndarray
    legs_inside: np.ndarray
    start: np.ndarray
    battery_pct: float
    segment_s: float
    return_s: float
    needed_pct: float
    envelope: Envelope
    checks: list[Check] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    def failures(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def text(self) -> str:
        """The operator's feasibility report."""
        env = self.envelope
        lines = [f"Feasibility report: {self.what}",
                 f"  {len(self.waypoints)} waypoints, {len(self.legs_points)} points checked along the legs",
                 f"  clearance above T1: min {np.min(self.clearance, initial=np.inf):.1f} m at waypoints, "
                 f"{np.min(self.legs_clearance, initial=np.inf):.1f} m along legs (limit {env.min_clearance_m:.1f} m)",
                 f"  altitude above home: max {np.max(self.alt_rel, initial=-np.inf):.1f} m (limit {env.max_alt_m:.1f} m)",
                 f"  geofence: {len(env.fence_xy)}-vertex polygon; {int(np.sum(~self.inside))} waypoints outside",
                 f"  energy: segment {self.segment_s:.0f} s + return {self.return_s:.0f} s = "
                 f"{self.needed_pct - env.reserve_pct:.1f}% + reserve {env.reserve_pct:.0f}% = {self.needed_pct:.1f}% "
                 f"needed, {self.battery_pct:.1f}% available"]
        for c in self.checks:
            lines.append(f"  [{'PASS' if c.ok else 'FAIL'}] {c.name}: {c.detail}")
        lines.append(f"  => {'FEASIBLE' if self.ok else 'NOT FEASIBLE'}")
        return "\n".join(lines)

    def to_record(self) -> dict:
        return {"what": self.what, "ok": self.ok, "waypoints": int(len(self.waypoints)),
                "min_clearance_m": round(float(np.min(np.concatenate([self.clearance, self.legs_clearance]), initial=np.inf)), 2),
                "max_alt_rel_m": round(float(np.max(self.alt_rel, initial=0.0)), 2),
                "needed_pct": round(self.needed_pct, 2), "battery_pct": round(self.battery_pct, 2),
                "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in self.checks]}

    def raise_if_failed(self) -> None:
        if not self.ok:
            raise SafetyError(f"{self.what}: outside the safety envelope:\n" + self.text())

    def write_png(self, path: Path, grid_m: float = 4.0) -> Path:
        """Top-down map and height profile of the checked route (matplotlib, Agg)."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        env = self.envelope
        fence = np.vstack([env.fence_xy, env.fence_xy[:1]])
        lo, hi = env.fence_xy.min(axis=0), env.fence_xy.max(axis=0)
        nx = int(min(300, max(2, math.ceil((hi[0] - lo[0]) / grid_m))))
        ny = int(min(300, max(2, math.ceil((hi[1] - lo[1]) / grid_m))))
        gx, gy = np.meshgrid(np.linspace(lo[0], hi[0], nx), np.linspace(lo[1], hi[1], ny))
        hz = env.surface_below(np.column_stack([gx.ravel(), gy.ravel()])).reshape(ny, nx)
        fig, (ax, ax2) = plt.subplots(1, 2, figsize=(13, 6), dpi=100, gridspec_kw={"width_ratios": [1.1, 1]})
        im = ax.imshow(hz, origin="lower", extent=(lo[0], hi[0], lo[1], hi[1]), cmap="gray")
        fig.colorbar(im, ax=ax, shrink=0.7, label="T1 height (m)")
        ax.plot(fence[:, 0], fence[:, 1], "--", color="tab:orange", lw=1.2, label="geofence")
        route = np.vstack([self.start[None], self.waypoints]) if len(self.waypoints) else self.start[None]
        ax.plot(route[:, 0], route[:, 1], "-", color="tab:blue", lw=1.0, label="route")
        ok = (self.clearance >= env.min_clearance_m) & self.inside & (self.alt_rel <= env.max_alt_m)
        ax.scatter(self.waypoints[ok, 0], self.waypoints[ok, 1], s=18, color="tab:green", zorder=3, label="waypoint ok")
        ax.scatter(self.waypoints[~ok, 0], self.waypoints[~ok, 1], s=30, color="tab:red", marker="x", zorder=4,
                   label="waypoint FAIL")
        bad_leg = self.legs_clearance < env.min_clearance_m
        if bad_leg.any():
            ax.scatter(self.legs_points[bad_leg, 0], self.legs_points[bad_leg, 1], s=6, color="tab:red", zorder=3)
        ax.scatter([env.home[0]], [env.home[1]], marker="^", s=80, color="tab:cyan", edgecolors="k", zorder=5, label="home")
        ax.set_aspect("equal")
        ax.set_xlabel("east (m)")
        ax.set_ylabel("north (m)")
        ax.legend(loc="upper right", fontsize=7)
        ax.set_title(f"{self.what}: {'FEASIBLE' if self.ok else 'NOT FEASIBLE'}")
        # height profile along the route
        pts = self.legs_points if len(self.legs_points) else route
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts[:, :2], axis=0), axis=1))])
        ground = pts[:, 2] - (self.legs_clearance if len(self.legs_points) else env.clearance(pts))
        ax2.fill_between(d, env.z_floor, ground, color="0.7", label="T1 below the route")
        ax2.plot(d, pts[:, 2], color="tab:blue", label="route height")
        ax2.plot(d, ground + env.min_clearance_m, ":", color="tab:red", label="minimum clearance")
        ax2.axhline(env.home[2] + env.max_alt_m, color="tab:orange", ls="--", label="altitude limit")
        ax2.set_xlabel("distance along the route (m)")
        ax2.set_ylabel("height ENU (m)")
        ax2.legend(loc="lower right", fontsize=7)
        ax2.set_title(f"battery: {self.needed_pct:.0f}% needed of {self.battery_pct:.0f}%")
        fig.tight_layout()
        path = Path(path)
        fig.savefig(path)
        plt.close(fig)
        return path


def _leg_samples(start: np.ndarray, waypoints: np.ndarray, step: float) -> np.ndarray:
    pts = np.vstack([start.reshape(1, 3), waypoints.reshape(-1, 3)])
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:]):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step)))
        t = np.linspace(0.0, 1.0, n + 1)[1:, None]
        out.append(a + (b - a) * t)
    return np.vstack(out)


def check_route(env: Envelope, waypoints: np.ndarray, *, start: np.ndarray, battery_pct: float, captures: int,
                what: str = "segment", labels: list[str] | None = None, start_is_airborne: bool = True) -> FeasibilityReport:
    """Check ``waypoints (N, 3)`` ENU flown from ``start (3,)`` with ``captures`` holds.

    ``start_is_airborne=False`` (before take-off, start = home on the ground) leaves the
    vertical climb over home out of the clearance check along the legs."""
    wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
    start = np.asarray(start, dtype=np.float64).reshape(3)
    if not np.isfinite(wp).all() or not np.isfinite(start).all():
        raise SafetyError(f"{what}: waypoints or start position are not finite")
    labels = list(labels) if labels is not None else [f"wp{i}" for i in range(len(wp))]
    clearance = env.clearance(wp) if len(wp) else np.zeros(0)
    inside = env.inside_fence(wp) if len(wp) else np.zeros(0, bool)
    alt_rel = wp[:, 2] - env.home[2]
    leg_start = start if start_is_airborne or not len(wp) else np.array([start[0], start[1], wp[0, 2]])
    legs = _leg_samples(leg_start, wp, env.leg_step_m) if len(wp) else leg_start[None]
    if not start_is_airborne:
        legs = legs[1:] if len(legs) > 1 else legs
    legs_clear = env.clearance(legs)
    legs_inside = env.inside_fence(legs)
    seg_s, back_s = env.flight_time(start, wp, captures)
    needed = env.pct_for(seg_s + back_s) + env.reserve_pct
    rep = FeasibilityReport(what, wp, labels, clearance, inside, alt_rel, legs, legs_clear, legs_inside, start,
                            float(battery_pct), seg_s, back_s, needed, env)

    def worst(mask: np.ndarray) -> str:
        idx = np.flatnonzero(mask)
        return ", ".join(labels[i] for i in idx[:6]) + (" ..." if len(idx) > 6 else "")

    low = clearance < env.min_clearance_m
    rep.checks.append(Check("clearance above T1 (waypoints)", not low.any(),
                            f"min {np.min(clearance, initial=np.inf):.1f} m >= {env.min_clearance_m:.1f} m" if not low.any()
                            else f"{int(low.sum())} below {env.min_clearance_m:.1f} m: {worst(low)}"))
    low_leg = legs_clear < env.min_clearance_m
    rep.checks.append(Check("clearance above T1 (legs)", not low_leg.any(),
                            f"min {np.min(legs_clear, initial=np.inf):.1f} m" if not low_leg.any()
                            else f"{int(low_leg.sum())} leg points below {env.min_clearance_m:.1f} m, "
                                 f"lowest {legs_clear.min():.1f} m near ({legs[np.argmin(legs_clear), 0]:.0f}, "
                                 f"{legs[np.argmin(legs_clear), 1]:.0f})"))
    out = ~inside
    out_leg = ~legs_inside
    rep.checks.append(Check("inside the geofence", not out.any() and not out_leg.any(),
                            "all waypoints and legs inside" if not (out.any() or out_leg.any())
                            else f"{int(out.sum())} waypoints outside: {worst(out)}; {int(out_leg.sum())} leg points outside"))
    high = alt_rel > env.max_alt_m
    rep.checks.append(Check("below the altitude limit", not high.any(),
                            f"max {np.max(alt_rel, initial=0.0):.1f} m <= {env.max_alt_m:.1f} m above home" if not high.any()
                            else f"{int(high.sum())} above {env.max_alt_m:.1f} m: {worst(high)}"))
    enough = battery_pct >= needed
    rep.checks.append(Check("battery for the segment, the way home and the reserve", enough,
                            f"{needed:.1f}% needed, {battery_pct:.1f}% available"))
    return rep


def fence_fits(env: Envelope, max_fence_vertices: int = 64) -> Check:
    """The fence itself is usable: a simple polygon with few enough vertices that contains home."""
    from shapely.geometry import Point, Polygon

    poly = Polygon(env.fence_xy)
    ok = poly.is_valid and 3 <= len(env.fence_xy) <= max_fence_vertices and poly.contains(Point(env.home[0], env.home[1]))
    return Check("geofence fits the mission", bool(ok),
                 f"{len(env.fence_xy)} vertices, area {poly.area:.0f} m^2, home inside: {poly.contains(Point(env.home[0], env.home[1]))}")
