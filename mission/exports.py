"""Exports of a planned path: views + tour JSON, a QGroundControl ``.plan``, a QGC WPL 110
``.waypoints`` file, ``path.geojson`` (WGS84) and a top-down PNG.

``mission_items`` builds the MAVLink mission (the same items the mission controller uploads
through MAVSDK MissionRaw): positions are WGS84 with altitude relative to home
(MAV_FRAME_GLOBAL_RELATIVE_ALT), converted from scene ENU once, through ``SceneBundle.geo``.

    NAV_TAKEOFF (22)                                    at home, take-off altitude
    per stop, five-camera rig:
        NAV_WAYPOINT (16)  hold = capture time, yaw 0 (rig aligned with north, so its
                           +x/-x/+y/-y cameras face east/west/north/south)
        IMAGE_START_CAPTURE (2000)  camera id 0 (all cameras), one image
    per view, gimbal rig:
        DO_GIMBAL_MANAGER_PITCHYAW (1000)  pitch -(90 - tilt), yaw 0 relative to the vehicle
                                           (set before the leg so the gimbal settles en route)
        NAV_WAYPOINT (16)  hold = capture time, yaw = the view heading
        IMAGE_START_CAPTURE (2000)
    NAV_RETURN_TO_LAUNCH (20)

The heading is carried by the waypoint's yaw (param 4), so MAV_CMD_CONDITION_YAW is not needed.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from planning.scene import Geo
from planning.view import ORIENTATIONS, ViewSet

MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_RETURN_TO_LAUNCH = 20
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW = 1000
MAV_CMD_IMAGE_START_CAPTURE = 2000
MAV_FRAME_GLOBAL = 0
MAV_FRAME_MISSION = 2
MAV_FRAME_GLOBAL_RELATIVE_ALT = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2

NAN = float("nan")


@dataclass
class MissionItem:
    """One MAVLink mission item: ``params`` 1-4, then x = lat (deg), y = lon (deg), z = alt (m
    relative to home for frame 3; 0 for frame 2 commands, where x/y/z are params 5-7)."""

    command: int
    frame: int
    params: tuple[float, float, float, float]
    lat: float = 0.0
    lon: float = 0.0
    alt: float = 0.0
    autocontinue: bool = True
    view: int = -1  # index of the view this item belongs to (-1: none)

    @property
    def is_nav(self) -> bool:
        return self.frame != MAV_FRAME_MISSION


def mission_items(views: ViewSet, stop: np.ndarray, rig: str, geo: Geo, home_enu: np.ndarray,
                  takeoff_alt_m: float = 20.0, hold_s: float = 1.0, accept_radius_m: float = 1.0) -> list[MissionItem]:
    """Mission items for ``views`` in flying order with their ``stop (M,)`` indices."""
    if rig not in ("five", "gimbal"):
        raise ValueError(f"rig must be 'five' or 'gimbal', got {rig!r}")
    stop = np.asarray(stop).reshape(-1)
    if len(stop) != len(views):
        raise ValueError(f"{len(stop)} stop indices for {len(views)} views")
    home_enu = np.asarray(home_enu, dtype=np.float64).reshape(3)
    home = geo.enu2geodetic(home_enu[None])[0]
    lla = geo.enu2geodetic(views.positions) if len(views) else np.zeros((0, 3))
    rel = views.positions[:, 2] - home_enu[2]
    heading, tilt = views.heading_tilt()
    capture = (0.0, 0.0, 1.0, 0.0)
    items = [MissionItem(MAV_CMD_NAV_TAKEOFF, MAV_FRAME_GLOBAL_RELATIVE_ALT, (0.0, 0.0, 0.0, NAN), home[0], home[1], float(takeoff_alt_m))]
    if rig == "five":
        for s in np.unique(stop):
            js = np.flatnonzero(stop == s)
            j = int(js[0])
            items.append(MissionItem(MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT, (hold_s, accept_radius_m, 0.0, 0.0),
                                     lla[j, 0], lla[j, 1], float(rel[j]), view=j))
            items.append(MissionItem(MAV_CMD_IMAGE_START_CAPTURE, MAV_FRAME_MISSION, capture, view=j))
    else:
        for j in range(len(views)):
            pitch = -(90.0 - float(tilt[j]))
            items.append(MissionItem(MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW, MAV_FRAME_MISSION, (pitch, 0.0, NAN, NAN), view=j))
            items.append(MissionItem(MAV_CMD_NAV_WAYPOINT, MAV_FRAME_GLOBAL_RELATIVE_ALT,
                                     (hold_s, accept_radius_m, 0.0, float(heading[j])), lla[j, 0], lla[j, 1], float(rel[j]), view=j))
            items.append(MissionItem(MAV_CMD_IMAGE_START_CAPTURE, MAV_FRAME_MISSION, capture, view=j))
    items.append(MissionItem(MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_FRAME_MISSION, (0.0, 0.0, 0.0, 0.0)))
    return items


def _json_num(x: float) -> float | None:
    return None if (x is None or (isinstance(x, float) and math.isnan(x))) else float(x)


def qgc_plan(items: list[MissionItem], geo: Geo, home_enu: np.ndarray, fence_xy: np.ndarray | None = None,
             cruise_speed: float = 10.0, hover_speed: float = 5.0, rally_alt_m: float | None = None) -> dict:
    """A QGroundControl plan (``fileType: Plan``): mission of SimpleItems, an inclusion
    geofence polygon (ENU xy ``(K, 2)`` corners -> WGS84), a rally point over home."""
    home = geo.enu2geodetic(np.asarray(home_enu, dtype=np.float64).reshape(1, 3))[0]
    out_items = []
    for k, it in enumerate(items):
        entry = {
            "autoContinue": bool(it.autocontinue),
            "command": int(it.command),
            "doJumpId": k + 1,
            "frame": int(it.frame),
            "params": [_json_num(p) for p in it.params] + ([float(it.lat), float(it.lon), float(it.alt)] if it.is_nav else [0, 0, 0]),
            "type": "SimpleItem",
        }
        if it.is_nav:
            entry.update({"AMSLAltAboveTerrain": None, "Altitude": float(it.alt), "AltitudeMode": 1})
        out_items.append(entry)
    polygons = []
    if fence_xy is not None and len(fence_xy) >= 3:
        xy = np.asarray(fence_xy, dtype=np.float64).reshape(-1, 2)
        lla = geo.enu2geodetic(np.column_stack([xy, np.zeros(len(xy))]))
        polygons.append({"inclusion": True, "polygon": [[float(a), float(b)] for a, b in lla[:, :2]], "version": 1})
    rally_alt = float(rally_alt_m) if rally_alt_m is not None else max((it.alt for it in items if it.is_nav), default=30.0)
    return {
        "fileType": "Plan",
        "geoFence": {"circles": [], "polygons": polygons, "version": 2},
        "groundStation": "QGroundControl",
        "mission": {
            "cruiseSpeed": float(cruise_speed),
            "firmwareType": MAV_AUTOPILOT_PX4,
            "globalPlanAltitudeMode": 1,
            "hoverSpeed": float(hover_speed),
            "items": out_items,
            "plannedHomePosition": [float(home[0]), float(home[1]), float(home[2])],
            "vehicleType": MAV_TYPE_QUADROTOR,
            "version": 2,
        },
        "rallyPoints": {"points": [[float(home[0]), float(home[1]), rally_alt]], "version": 2},
        "version": 1,
    }


def wpl_text(items: list[MissionItem], geo: Geo, home_enu: np.ndarray) -> str:
    """QGC WPL 110 text: line 0 is home (absolute altitude), then the items (NaN written 0)."""
    home = geo.enu2geodetic(np.asarray(home_enu, dtype=np.float64).reshape(1, 3))[0]

    def num(x: float) -> str:
        return "0" if math.isnan(x) else f"{x:.6f}"

    lines = ["QGC WPL 110", "\t".join(["0", "1", str(MAV_FRAME_GLOBAL), str(MAV_CMD_NAV_WAYPOINT), "0", "0", "0", "0",
                                       f"{home[0]:.8f}", f"{home[1]:.8f}", f"{home[2]:.3f}", "1"])]
    for k, it in enumerate(items, start=1):
        fields = [str(k), "0", str(it.frame), str(it.command)] + [num(float(p)) for p in it.params]
        fields += [f"{it.lat:.8f}", f"{it.lon:.8f}", f"{it.alt:.3f}"] if it.is_nav else ["0", "0", "0"]
        fields.append("1" if it.autocontinue else "0")
        lines.append("\t".join(fields))
    return "\n".join(lines) + "\n"


def path_geojson(views: ViewSet, stop: np.ndarray, stop_positions: np.ndarray, home_enu: np.ndarray, geo: Geo,
                 length_m: float, closed: bool = True) -> dict:
    """GeoJSON FeatureCollection (WGS84, [lon, lat, alt AMSL]): the path as a LineString home ->
    stops (-> home) and one Point per view."""
    home_enu = np.asarray(home_enu, dtype=np.float64).reshape(1, 3)
    route = np.vstack([home_enu, stop_positions, home_enu] if closed else [home_enu, stop_positions])
    lla = geo.enu2geodetic(route)
    feats = [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": [[float(b), float(a), float(c)] for a, b, c in lla]},
        "properties": {"kind": "prior_path", "length_m": round(float(length_m), 2), "stops": int(len(stop_positions))},
    }]
    if len(views):
        vl = geo.enu2geodetic(views.positions)
        heading, tilt = views.heading_tilt()
        for j in range(len(views)):
            o = int(views.orientation[j])
            feats.append({
                "type": "Feature",
                "geometry": {"type": "Point", "coordinates": [float(vl[j, 1]), float(vl[j, 0]), float(vl[j, 2])]},
                "properties": {"kind": "view", "index": j, "stop": int(stop[j]), "heading_deg": round(float(heading[j]), 2),
                               "tilt_deg": round(float(tilt[j]), 2), "orientation": ORIENTATIONS[o] if o >= 0 else "free"},
            })
    return {"type": "FeatureCollection", "features": feats}


def views_json(path, geo: Geo, scene_name: str) -> dict:
    """The chosen views and tour of a ``planning.prior_path.PriorPath`` as plain JSON."""
    records = path.views.to_records()
    lla = geo.enu2geodetic(path.views.positions) if len(path.views) else np.zeros((0, 3))
    for j, r in enumerate(records):
        r["stop"] = int(path.stop[j])
        r["wgs84"] = [round(float(lla[j, 0]), 8), round(float(lla[j, 1]), 8), round(float(lla[j, 2]), 3)]
    home_lla = geo.enu2geodetic(path.home[None])[0]
    return {
        "scene": scene_name,
        "rig": path.rig,
        "home_enu": [round(float(c), 3) for c in path.home],
        "home_wgs84": [float(home_lla[0]), float(home_lla[1]), float(home_lla[2])],
        "length_m": round(float(path.length), 3),
        "candidates": int(path.candidates),
        "l_pad_m": round(float(path.l_pad), 3),
        "tour_enu": [[round(float(c), 3) for c in p] for p in path.stop_positions],
        "views": records,
        "timings_s": {k: round(float(v), 4) for k, v in path.timings.items()},
        "stats": path.stats,
    }


def plot_topdown(path, out_png: Path, fence_xy: np.ndarray | None = None, max_points: int = 60000) -> None:
    """Top-down PNG: samples coloured by prior q, chosen views (arrow = tilt direction), tour."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9), dpi=110)
    s = path.samples
    idx = np.arange(len(s))
    if len(idx) > max_points:
        idx = np.random.default_rng(0).choice(idx, max_points, replace=False)
    sc = ax.scatter(s.points[idx, 0], s.points[idx, 1], c=s.prior[idx], s=1.0, cmap="viridis", linewidths=0, rasterized=True)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="prior q(s)")
    route = np.vstack([path.home, path.stop_positions, path.home])
    ax.plot(route[:, 0], route[:, 1], "-", color="tab:red", lw=1.0, label=f"tour {path.length:.0f} m")
    v = path.views
    if len(v):
        ax.scatter(v.positions[:, 0], v.positions[:, 1], s=14, color="tab:orange", edgecolors="k", linewidths=0.4,
                   zorder=3, label=f"{len(v)} views")
        fwd = v.forward[:, :2]
        tilted = np.linalg.norm(fwd, axis=1) > 1e-6
        ax.quiver(v.positions[tilted, 0], v.positions[tilted, 1], fwd[tilted, 0], fwd[tilted, 1], color="k",
                  width=0.002, scale=40, zorder=4)
    ax.scatter([path.home[0]], [path.home[1]], marker="^", s=80, color="tab:blue", zorder=5, label="home")
    if fence_xy is not None and len(fence_xy) >= 3:
        f = np.vstack([fence_xy, fence_xy[:1]])
        ax.plot(f[:, 0], f[:, 1], "--", color="gray", lw=0.8, label="geofence")
    ax.set_aspect("equal")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"prior path: {len(path.stop_positions)} stops, {len(v)} views of {path.candidates} candidates")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)


def write_json(path: Path, data: dict) -> None:
    path.write_text(json.dumps(data, indent=1, allow_nan=False))
