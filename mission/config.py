"""Revisit configuration: one YAML file in ``field_configs/`` -> typed, validated models.

``load_config(path)`` fails with ``ConfigError`` whose message names the file, the bad
key (dotted path) and what is expected. The resolved configuration is saved next to
every run's output (``config.resolved.yaml``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import Field, ValidationError

from planning.config import CameraConfig, PlanningConfig, RigConfig, StrictModel

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "field_configs" / "rehearsal.yaml"


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message says where and why."""


class VehicleConfig(StrictModel):
    """The vehicle and its link: flight envelope, speeds, battery."""

    connection_url: str = Field("udpin://0.0.0.0:14540", description="MAVSDK connection URL (udpin://, udpout://, tcpout://, serial://)")
    system_id: int = Field(1, ge=1, le=255, description="autopilot MAVLink system id")
    cruise_speed_m_s: float = Field(10.0, gt=0, le=30, description="horizontal cruise speed")
    climb_speed_m_s: float = Field(3.0, gt=0, le=10, description="vertical speed")
    max_accel_m_s2: float = Field(3.0, gt=0, description="kinematic acceleration limit")
    yaw_rate_deg_s: float = Field(60.0, gt=0, description="yaw-rate limit")
    capture_time_s: float = Field(1.0, ge=0, description="time spent at a view per capture (settle + shutter)")
    takeoff_altitude_m: float = Field(20.0, gt=0, description="take-off altitude above home")
    max_altitude_m: float = Field(150.0, gt=0, description="altitude limit above home (geofence ceiling)")
    min_clearance_m: float = Field(20.0, ge=0, description="minimum clearance of every waypoint above the T1 mesh")
    geofence_margin_m: float = Field(40.0, ge=0, description="geofence polygon = scene footprint padded by this")
    battery_capacity_wh: float = Field(90.0, gt=0, description="usable battery energy")
    power_w: float = Field(350.0, gt=0, description="mean electrical power in flight")
    battery_reserve_pct: float = Field(25.0, ge=0, lt=100, description="reserve to keep on landing")
    home_enu: tuple[float, float, float] | None = Field(None, description="take-off point in scene ENU (default: scene centre, ground)")


class BusConfig(StrictModel):
    """Zenoh session: peer or client mode, explicit endpoints, scouting."""

    mode: Literal["peer", "client"] = Field("peer", description="zenoh mode")
    connect: list[str] = Field(default_factory=list, description="endpoints to connect to, e.g. tcp/127.0.0.1:7447")
    listen: list[str] = Field(default_factory=list, description="endpoints to listen on")
    multicast_scouting: bool = Field(False, description="zenoh multicast scouting (off on field links and in tests)")
    prefix: str = Field("revisit", description="key expression prefix: <prefix>/<vehicle>/...")
    vehicle_name: str = Field("uav1", description="vehicle segment of key expressions")
    capture_timeout_s: float = Field(5.0, gt=0, description="time to wait for a frame after a capture request")
    capture_retries: int = Field(2, ge=0, description="capture requests retried before the view is skipped")


class SimulationConfig(StrictModel):
    """The rehearsal world: the simulated camera's realism profile and the pose noise."""

    realism_profile: str = Field("default", description="named realism profile (see mission.world.realism)")
    gnss_sigma_m: float = Field(1.0, ge=0, description="reported position error (1 sigma, per axis)")
    attitude_sigma_deg: float = Field(0.5, ge=0, description="reported attitude error (1 sigma)")
    speedup: float = Field(1.0, gt=0, description="simulated-time speed-up of sitl-lite")
    seed: int = Field(0, description="seed of the simulated camera and vehicle")
    vehicle_pose: Literal["planned", "mavlink"] = Field(
        "planned", description="where the rehearsal's vehicle holds at a stop: exactly there (planned), or where a "
                               "MAVLink vehicle holding at the stop's mission item reports itself (mavlink: 1e-7 deg, "
                               "float32 altitude, mm; mission.sitl.emulator.reported_hold_enu), so a rehearsal sees "
                               "the frames of a sitl-lite flight bit for bit")


class PerceptionConfig(StrictModel):
    """Change detection and 3D change extraction (paper Sec. 5)."""

    matcher: Literal["sift", "orb", "loftr", "disk_lightglue"] = Field("sift", description="local feature back end")
    weights_path: str | None = Field(None, description="local weights of a learned matcher: a file (or, for disk_lightglue, a directory holding the official files)")
    device: Literal["cpu", "cuda"] = Field("cpu", description="torch device of a learned matcher")
    texture_budget_mb: float | None = Field(2048.0, gt=0, description="decoded texture memory the scene loader keeps per "
                                            "mesh (T1, and the rehearsal's T2), in MB; over it the finest texels halve "
                                            "first (planning.texture_budget); null keeps every texel")
    recent_views: int = Field(8, ge=2, description="Sec. 5: views used for 3D change extraction")
    detect_scale: float = Field(0.5, gt=0.05, le=1.0, description="image scale for feature detection")
    range_threshold_m: float = Field(2.5, gt=0, description="geometric cue: T1 vs T2 range difference threshold")
    ratio: float = Field(0.8, gt=0, lt=1, description="feature matching: Lowe's ratio test (a match is kept when "
                         "its distance is under this fraction of the second best)")
    pair_partners: int = Field(2, ge=1, le=8, description="geometric cue: earlier captures each new one is paired "
                               "with (the newest that overlap it)")
    min_inliers: int = Field(30, ge=8, description="geometric cue: essential-matrix inliers (and triangulated "
                             "points) a pair of captures needs (60 until 2026-12-21)")
    align_on_unchanged: bool = Field(True, description="geometric cue: a pair whose view a change dominates (few "
                                     "of its points fit T1) is aligned on its unchanged part, when the points off "
                                     "T1 lie on one side of it (new structure in front, or structure gone behind)")
    change_min_fit: float = Field(0.15, gt=0, le=1, description="with align_on_unchanged: the least fraction of a "
                                  "pair's points that must fit T1")
    change_one_sided: float = Field(0.8, gt=0.5, le=1, description="with align_on_unchanged: the least share of "
                                    "the points off T1 that lie more than 3 m on one side of it")
    change_fallback: float | None = Field(0.95, gt=0.5, le=1, description="with align_on_unchanged: a pair that "
                                          "fails change_one_sided is aligned as a fallback when this share of its "
                                          "points more than 3 m off T1 lies on one side of it; used only by a "
                                          "capture none of whose pairs aligned otherwise (null: off)")
    min_cluster_points: int = Field(30, ge=1, description="points needed for a change cluster")
    cluster_eps_m: float = Field(3.0, gt=0, description="DBSCAN radius for change clusters")
    min_change_volume_m3: float = Field(150.0, ge=0, description="smaller change clusters are dropped")
    drop_strays: bool = Field(True, description="a change's points left alone (DBSCAN noise at cluster_eps_m) once "
                              "its roof extent is added are not part of its hull")
    union_excavations: bool = Field(True, description="an excavation (ground dug out, nothing above it) grows by the "
                                    "union of its clusters whatever their IoU, an explored one too (not in the paper)")
    guard_completion: bool = Field(True, description="a change area grown by a cluster with less evidence does not "
                                   "take in a T1 building that cluster alone completed (only the cluster's own points)")
    notch_completion: bool = Field(True, description="new structure filling an L-shaped T1 building's notch, short "
                                   "of its walls, takes in that building (BuildingObjects.notch_of)")
    cross_kind_gap_m: float = Field(0.0, ge=0, le=2.0, description="an 'added' cluster and a 'removed' area (or the "
                                    "reverse) are one change area only when their hulls overlap or their points come "
                                    "within this (same kinds: 2 m); a demolition and a new building on the next lot "
                                    "are two changes (2.0: as before 2026-12-25)")
    min_change_width_m: float = Field(4.0, ge=0, description="reported change areas narrower than this in plan "
                                                             "(facade slivers) are dropped (0: off)")
    refute_m: float = Field(2.5, ge=0, description="a T1 point in a mask with a T2 point agreeing with T1 within this "
                                                   "is not a change (0: off)")
    roof_extent: bool = Field(True, description="a new roof takes its extent from the masks at its height")
    roof_foot_passes: int = Field(3, ge=1, le=10, description="rounds of the foot check of a new roof's extent, each "
                                  "on the points the last one left")
    roof_foot_geometric: bool = Field(True, description="the foot check of a new roof's extent reads the geometric "
                                      "cue's mask only (a new building's shadow changes appearance, not geometry)")
    roof_skips_receded: bool = Field(True, description="a new roof's extent takes no mask pixels from regions where "
                                     "what changed lies behind T1 (a pit or a removal beside the building)")
    receded_min_points: int = Field(5, ge=1, description="with roof_skips_receded: triangulated changed points behind "
                                    "T1 a mask region needs to count as receded")
    receded_max_front: float = Field(0.2, ge=0, le=1, description="with roof_skips_receded: the largest share of a "
                                     "receded region's changed points that may lie in front of T1")
    vegetation_replaced: bool = Field(False, description="opt-in: a new roof's extent also takes the pixels where T1 "
                                      "shows trees and the capture shows nothing green (a building on a wooded lot); "
                                      "docs/perception.md, 'A new building on a wooded lot'")
    replaced_band_m: float = Field(3.0, ge=0, description="with vegetation_replaced: a replaced tree's pixel gives a "
                                   "roof point only where T1's canopy along its sight line lies within the roof "
                                   "clearance plus this band of the roof plane")
    merge_roofs: bool = Field(True, description="new roofs found as several groups whose mask extents overlap in plan "
                              "(by half the smaller) are one change")
    split_by_building: bool = Field(True, description="a change area that involves two or more T1 buildings "
                                    "(neighbours sharing a wall) is reported as one change per building, and new "
                                    "structure in it that stands apart from them as a change of its own")
    apart_excavations: bool = Field(True, description="an area that took in an excavation's clusters (the union branch "
                                    "joins areas within 2 m) gives the pit back: both are reported")
    occlusion_check: bool = Field(True, description="a 'removed' area that the views which saw it saw through new "
                                                    "structure the flight found is not reported (an occlusion artefact)")
    roof_foot_check: bool = Field(True, description="a new roof's extent drops the points whose foot (the terrain "
                                                    "under them) the recent views show unchanged")
    judged_only: bool = Field(True, description="the consistency checks count a view only where one of its aligned "
                                                "partners' images reaches (elsewhere it compared nothing)")
    stereo_cue: bool = Field(False, description="dense T2-T2 stereo (semi-global matching) of each aligned pair "
                                                "against T1 adds to the geometric mask (textureless roofs); "
                                                "experimental, off (docs/perception.md, step 5b)")
    roof_sweep: bool = Field(False, description="a sweep of horizontal planes over the pixels a pair finds "
                             "inconsistent gives new, weakly textured roofs 3D points (docs/perception.md)")
    sweep_min_ncc: float = Field(0.8, gt=0, le=1, description="roof sweep: the NCC a pixel's best plane needs")
    stereo_sigma_px: float = Field(1.5, gt=0, description="stereo cue: a change must exceed this many pixels of "
                                   "disparity in range, and range_threshold_m")
    new_building_footprint: Literal["hull", "rectangle", "octagon"] = Field("octagon", description="the reported "
                                  "footprint of a new building standing clear of T1's buildings: the hull of its "
                                  "evidence, the rectangle in the street grid of T1's walls around it that bounds "
                                  "it, or that rectangle with the corners the evidence does not reach along the "
                                  "diagonals cut off (perception.footprint; the hull where no grid is clear)")
    roof_trim: bool = Field(True, description="at the end of a flight every capture votes on the feet of a new "
                            "building's roof cells; edge cells whose feet captures show unmasked, and verified "
                            "unchanged against T1, are trimmed off its hull (perception.confirm.trim_roof)")
    roof_growth: bool = Field(True, description="at the end of a flight every capture votes on the plan cells "
                              "around a new building's footprint at its roof's height; cells connected to it that "
                              "are masked in at least roof_growth_fraction of the footprint's median share join the "
                              "roof, and the footprint is drawn again (perception.roof_extent)")
    roof_growth_fraction: float = Field(0.7, gt=0, le=1, description="roof growth: the share of a cell's votes that "
                                        "must hit, as a fraction of the footprint's own median share")
    wall_fit: bool = Field(True, description="each reported hull that holds T1 buildings (a completed removal or "
                           "modification) is fitted to them (perception.walls): cut at their wall planes (the median of "
                           "each wall's points, not the reconstruction's wobble crest) and where a raised top spills "
                           "past them; a raised building's plan lifted to its new roof; a removal cut at the old top")
    wall_raise_m: float = Field(2.0, ge=0, description="wall fit: structure this far above a T1 building's top is a "
                                "raise (past its walls: the raise's spill, cut at the wall)")
    site_clip: bool = Field(True, description="each reported hull is cut to the site's plan (the convex hull of "
                            "T1's vertices in x, y): nothing past the reconstruction's edge can be compared with T1")
    flight_confirmation: bool = Field(True, description="at the end of a flight every capture votes on each change "
                                                        "area's evidence; an area its views refute is not reported")
    confirm_point_support: float = Field(0.33, gt=0, le=1, description="flight confirmation: an evidence point is "
                                         "confirmed when at least this share of the views that judge it mask it")
    confirm_min_share: float = Field(0.25, ge=0, le=1, description="flight confirmation: an area is reported when at "
                                     "least this share of its judged evidence points is confirmed")
    partner_history: int = Field(48, ge=1, description="captures searched (newest first) for the pair partners of "
                                 "the geometric cue; the latest recent_views of them also feed the extraction")
    uncovered_partner: bool = Field(False, description="a third pair partner, the earlier capture that sees most of "
                                    "the T1 surface no partner's dense check voted on; it speaks only for those pixels "
                                    "(off: three live demo flights detected less with it, docs/perception.md)")
    uncovered_min_px: int = Field(200, ge=1, description="detection-scale pixels the uncovered partner must see")
    refute_after_views: int = Field(4, ge=0, description="mid-flight: once this many exploration stops have been "
                                    "spent on a change area, the captures so far vote on it (the flight "
                                    "confirmation's rule) and an area they refute is explored no further; 0 = off")
    vegetation_evidence: bool = Field(False, description="T1 vegetation inside a mask counts as removal evidence")
    bridge_evidence: bool = Field(False, description="T1 bridge surface inside a mask counts as removal evidence")
    attitude_sigma_deg: float = Field(0.5, gt=0, description="reported camera attitude error (1 sigma); an alignment "
                                                             "turning a camera more than 4 sigma from it is rejected")
    new_structure_occludes: bool = Field(True, description="T1 points that detected new structure hides from a view "
                                                           "get no vote from that view")
    jpeg_quality: int = Field(90, ge=10, le=100, description="JPEG quality of frames on the bus and on disk")


class CameraNodeConfig(StrictModel):
    """The drone-side camera node (``revisit camera``): where it reads the vehicle's pose."""

    mavlink: str | None = Field(None, description="the vehicle's MAVLink telemetry for the pose at exposure, e.g. "
                                                  "udpin://127.0.0.1:14601 (sitl-lite --extra-port, PX4 mavlink -o); "
                                                  "none: the pose the controller puts in the request")
    pose_max_age_s: float = Field(1.0, gt=0, description="a MAVLink pose older than this is stale (the hint is used)")


class ConsoleConfig(StrictModel):
    """Operator console (web page fed by the controller's Zenoh topics)."""

    host: str = Field("127.0.0.1", description="bind address (loopback by default)")
    port: int = Field(8765, ge=1, le=65535, description="HTTP port")
    token: str | None = Field(None, description="access token for commands; required when host is not loopback")


class RevisitConfig(StrictModel):
    """A whole Revisit configuration (one file in field_configs/)."""

    name: str = Field("rehearsal", description="name of this configuration")
    camera: CameraConfig = Field(default_factory=CameraConfig)
    rig: RigConfig = Field(default_factory=RigConfig)
    planning: PlanningConfig = Field(default_factory=PlanningConfig)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    vehicle: VehicleConfig = Field(default_factory=VehicleConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    simulation: SimulationConfig = Field(default_factory=SimulationConfig)
    console: ConsoleConfig = Field(default_factory=ConsoleConfig)
    camera_node: CameraNodeConfig = Field(default_factory=CameraNodeConfig)

    @property
    def view_pad_limit(self) -> float:
        """Largest padding margin l_pad for candidate views: views stay within the geofence
        (the scene footprint padded by ``vehicle.geofence_margin_m``; the safety envelope
        checks every waypoint against it). One rule for ``plan``, ``rehearse`` and ``fly``, so
        all three plan the same prior path."""
        return max(self.vehicle.geofence_margin_m, 0.0)

    def planner_options(self, options: Any | None = None) -> Any:
        """``planning.online.OnlineOptions`` as every flight builds them (``rehearse``,
        ``fly``, the benchmark): the real-time views' padding limited to the geofence margin
        (``view_pad_limit``), and the explore stop chosen among the top K so that its
        capture has a stereo partner by the perception's own rule (baseline limits, camera
        turn, partner history in stops; ``perception.config.DetectionParams``). Fields
        already set in ``options`` are kept."""
        import dataclasses
        import math

        from perception.config import DetectionParams
        from planning.online import OnlineOptions

        opts = options or OnlineOptions()
        if opts.pad_limit_m is None:
            opts = dataclasses.replace(opts, pad_limit_m=self.view_pad_limit)
        if opts.pair_baseline_m is None:
            p = DetectionParams.from_config(self.perception)
            per_stop = 5 if self.rig.kind == "five" else 1
            opts = dataclasses.replace(opts, pair_baseline_m=(p.min_baseline_m, p.max_baseline_m),
                                       pair_history=max(1, math.ceil(p.partner_history / per_stop)),
                                       pair_max_turn_deg=p.partner_max_turn_deg)
        return opts


def _expected(err: dict[str, Any]) -> str:
    kind = err.get("type", "")
    ctx = err.get("ctx") or {}
    if kind == "extra_forbidden":
        return "no such key (check the spelling; see field_configs/rehearsal.yaml)"
    if kind == "literal_error":
        return f"one of {ctx.get('expected')}"
    if kind in ("greater_than", "greater_than_equal", "less_than", "less_than_equal"):
        op = {"greater_than": ">", "greater_than_equal": ">=", "less_than": "<", "less_than_equal": "<="}[kind]
        bound = next(iter(ctx.values())) if ctx else "?"
        return f"a number {op} {bound}"
    return err.get("msg", "a valid value")


def format_validation_error(source: str, exc: ValidationError) -> str:
    lines = [f"{source}: invalid configuration"]
    for err in exc.errors():
        key = ".".join(str(p) for p in err.get("loc", ())) or "<top level>"
        got = err.get("input")
        got_s = "" if isinstance(got, dict) else f" (got {got!r})"
        if err.get("type") == "extra_forbidden":
            parent = key.rsplit(".", 1)[0] if "." in key else "the top level"
            lines.append(f"  {key}: unknown key in {parent} (check the spelling; see field_configs/rehearsal.yaml)")
        else:
            lines.append(f"  {key}: expected {_expected(err)}{got_s}")
    return "\n".join(lines)


def load_config(path: str | Path | None = None) -> RevisitConfig:
    """Read and validate a YAML configuration; ``None`` loads the embedded rehearsal default."""
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.is_file():
        raise ConfigError(f"{path}: configuration file not found")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level")
    try:
        return RevisitConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(str(path), exc)) from None


def dump_config(config: RevisitConfig, path: Path) -> None:
    """Save the resolved configuration next to a run's output."""
    path.write_text(yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False))
