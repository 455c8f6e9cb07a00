"""MAVLink mission items as plain values (MISSION_ITEM_INT, MAVLink mission protocol).

``MissionItem`` mirrors MISSION_ITEM_INT field for field (x, y = lat, lon in degE7 for
global frames; z = altitude in metres, relative to home in the ``*_RELATIVE_ALT``
frames). It is shared by the vehicle adapter (``mission.vehicle``), the autopilot
emulator (``mission.sitl``) and the controller, and imports no MAVLink binding, so a
binding change never reaches the planner's side.

Builders produce the items a Revisit mission needs: take-off, waypoints (paper
Sec. 4: one per view, the camera pointed by a gimbal item before the capture item),
gimbal / camera items, speed changes, return and land, and geofence polygons
(MAV_MISSION_TYPE_FENCE). ``renumber`` makes a list a valid upload (seq 0..N-1,
exactly one ``current`` item, as MAVSDK requires).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Iterable, Sequence

import numpy as np

# MAV_MISSION_TYPE
MISSION_TYPE_MISSION = 0
MISSION_TYPE_FENCE = 1
MISSION_TYPE_RALLY = 2

# MAV_FRAME
FRAME_GLOBAL = 0
FRAME_MISSION = 2
FRAME_GLOBAL_RELATIVE_ALT = 3
FRAME_GLOBAL_INT = 5
FRAME_GLOBAL_RELATIVE_ALT_INT = 6

# MAV_CMD
NAV_WAYPOINT = 16
NAV_LOITER_UNLIM = 17
NAV_LOITER_TIME = 19
NAV_RETURN_TO_LAUNCH = 20
NAV_LAND = 21
NAV_TAKEOFF = 22
NAV_DELAY = 93
CONDITION_YAW = 115
DO_CHANGE_SPEED = 178
DO_MOUNT_CONTROL = 205
DO_GIMBAL_MANAGER_PITCHYAW = 1000
IMAGE_START_CAPTURE = 2000
IMAGE_STOP_CAPTURE = 2001
NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
NAV_FENCE_CIRCLE_INCLUSION = 5003
NAV_RALLY_POINT = 5100

#: commands the vehicle flies to (position items); the others act on reaching them.
NAV_COMMANDS = frozenset({NAV_WAYPOINT, NAV_LOITER_UNLIM, NAV_LOITER_TIME, NAV_RETURN_TO_LAUNCH,
                          NAV_LAND, NAV_TAKEOFF, NAV_DELAY})


@dataclass(frozen=True)
class MissionItem:
    """One MISSION_ITEM_INT. ``x``/``y`` are degE7 integers in global frames."""

    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int = 0
    y: int = 0
    z: float = 0.0
    mission_type: int = MISSION_TYPE_MISSION

    @property
    def lat_deg(self) -> float:
        return self.x * 1e-7

    @property
    def lon_deg(self) -> float:
        return self.y * 1e-7

    @property
    def is_nav(self) -> bool:
        return self.command in NAV_COMMANDS

    def same_as(self, other: "MissionItem") -> bool:
        """Equal as the vehicle stores it: params compared in float32 (NaN == NaN),
        ``current`` ignored (an autopilot marks its own current item on download)."""
        def f32(a: float, b: float) -> bool:
            fa, fb = np.float32(a), np.float32(b)
            return bool((np.isnan(fa) and np.isnan(fb)) or fa == fb)

        return (self.seq == other.seq and self.frame == other.frame and self.command == other.command
                and int(self.x) == int(other.x) and int(self.y) == int(other.y)
                and self.mission_type == other.mission_type
                and all(f32(getattr(self, k), getattr(other, k)) for k in ("param1", "param2", "param3", "param4", "z")))


def deg_e7(value_deg: float) -> int:
    """Degrees -> MAVLink degE7 integer."""
    if not math.isfinite(value_deg):
        raise ValueError(f"latitude/longitude must be finite, got {value_deg}")
    return int(round(value_deg * 1e7))


def same_mission(a: Sequence[MissionItem], b: Sequence[MissionItem]) -> bool:
    """True when two item lists are what the vehicle would hold identically."""
    return len(a) == len(b) and all(x.same_as(y) for x, y in zip(a, b))


def renumber(items: Iterable[MissionItem], current: int = 0) -> list[MissionItem]:
    """Set ``seq`` to 0..N-1 and flag exactly item ``current`` (MAVSDK demands one)."""
    out = [replace(it, seq=i, current=0) for i, it in enumerate(items)]
    if out and out[0].mission_type == MISSION_TYPE_MISSION:
        if not 0 <= current < len(out):
            raise ValueError(f"current index {current} outside 0..{len(out) - 1}")
        out[current] = replace(out[current], current=1)
    return out


# --------------------------------------------------------------------------- builders
# seq is set by ``renumber``; builders leave it 0.

def waypoint(lat_deg: float, lon_deg: float, rel_alt_m: float, *, hold_s: float = 0.0,
             accept_radius_m: float = 0.0, yaw_deg: float = float("nan")) -> MissionItem:
    """NAV_WAYPOINT at (lat, lon, altitude above home); yaw NaN keeps the heading mode."""
    return MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_WAYPOINT, param1=hold_s, param2=accept_radius_m,
                       param4=yaw_deg, x=deg_e7(lat_deg), y=deg_e7(lon_deg), z=float(rel_alt_m))


def takeoff(lat_deg: float, lon_deg: float, rel_alt_m: float) -> MissionItem:
    """NAV_TAKEOFF to ``rel_alt_m`` above home."""
    return MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_TAKEOFF, param4=float("nan"),
                       x=deg_e7(lat_deg), y=deg_e7(lon_deg), z=float(rel_alt_m))


def gimbal_pitch_yaw(pitch_deg: float, yaw_deg: float = 0.0) -> MissionItem:
    """DO_GIMBAL_MANAGER_PITCHYAW: pitch (negative = down) and yaw relative to the vehicle."""
    return MissionItem(0, FRAME_MISSION, DO_GIMBAL_MANAGER_PITCHYAW, param1=pitch_deg, param2=yaw_deg,
                       param3=float("nan"), param4=float("nan"), z=0.0)


def mount_control(pitch_deg: float, yaw_deg: float = 0.0) -> MissionItem:
    """DO_MOUNT_CONTROL (older rigs): param1 pitch, param3 yaw, z = MAV_MOUNT_MODE_MAVLINK_TARGETING."""
    return MissionItem(0, FRAME_MISSION, DO_MOUNT_CONTROL, param1=pitch_deg, param3=yaw_deg, z=2.0)


def image_capture(count: int = 1, interval_s: float = 0.0) -> MissionItem:
    """IMAGE_START_CAPTURE of ``count`` images (1 = a single shot)."""
    return MissionItem(0, FRAME_MISSION, IMAGE_START_CAPTURE, param2=interval_s, param3=float(count))


def change_speed(speed_m_s: float) -> MissionItem:
    """DO_CHANGE_SPEED (ground speed)."""
    return MissionItem(0, FRAME_MISSION, DO_CHANGE_SPEED, param1=1.0, param2=speed_m_s, param3=-1.0)


def return_to_launch() -> MissionItem:
    return MissionItem(0, FRAME_MISSION, NAV_RETURN_TO_LAUNCH)


def land(lat_deg: float, lon_deg: float) -> MissionItem:
    return MissionItem(0, FRAME_GLOBAL_RELATIVE_ALT_INT, NAV_LAND, param4=float("nan"),
                       x=deg_e7(lat_deg), y=deg_e7(lon_deg), z=0.0)


def fence_polygon(vertices_deg: Sequence[tuple[float, float]], inclusion: bool = True) -> list[MissionItem]:
    """A geofence polygon ``[(lat, lon), ...]`` (>= 3 vertices) as FENCE items, numbered."""
    verts = list(vertices_deg)
    if len(verts) >= 2 and tuple(verts[0]) == tuple(verts[-1]):
        verts = verts[:-1]  # closed ring -> open
    if len(verts) < 3:
        raise ValueError(f"a geofence polygon needs at least 3 vertices, got {len(verts)}")
    cmd = NAV_FENCE_POLYGON_VERTEX_INCLUSION if inclusion else NAV_FENCE_POLYGON_VERTEX_EXCLUSION
    return [MissionItem(i, FRAME_GLOBAL, cmd, autocontinue=0, param1=float(len(verts)), x=deg_e7(lat), y=deg_e7(lon),
                        mission_type=MISSION_TYPE_FENCE) for i, (lat, lon) in enumerate(verts)]
