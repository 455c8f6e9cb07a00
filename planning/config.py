"""Typed configuration of the planning core (camera, rig, planning parameters).

Every field has a docstring-like description; a bad key or value fails with a
message naming the key and what is expected (see ``mission.config.load_config``).
The planning core receives these models as plain values and does no I/O.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

#: UrbanBIS labels, in id order (scene-bundle contract).
LABELS: tuple[str, ...] = ("terrain", "vegetation", "water", "bridge", "vehicle", "boat", "building")
LABEL_ID: dict[str, int] = {name: i for i, name in enumerate(LABELS)}


class StrictModel(BaseModel):
    """Base model: unknown keys are errors, values are validated on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class CameraConfig(StrictModel):
    """Pinhole camera (OpenCV convention: +z forward, +x right, +y down)."""

    width: int = Field(1280, gt=0, description="image width in pixels")
    height: int = Field(960, gt=0, description="image height in pixels")
    hfov_deg: float = Field(70.0, gt=1.0, lt=179.0, description="horizontal field of view, degrees")
    fx: float | None = Field(None, gt=0, description="focal length x in px (overrides hfov_deg)")
    fy: float | None = Field(None, gt=0, description="focal length y in px (defaults to fx)")
    cx: float | None = Field(None, description="principal point x in px (defaults to the centre)")
    cy: float | None = Field(None, description="principal point y in px (defaults to the centre)")
    k1: float = Field(0.0, description="radial distortion k1 (OpenCV model)")
    k2: float = Field(0.0, description="radial distortion k2 (OpenCV model)")

    @property
    def focal_x(self) -> float:
        if self.fx is not None:
            return self.fx
        return 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def focal_y(self) -> float:
        return self.fy if self.fy is not None else self.focal_x

    @property
    def principal(self) -> tuple[float, float]:
        cx = self.cx if self.cx is not None else (self.width - 1) / 2.0
        cy = self.cy if self.cy is not None else (self.height - 1) / 2.0
        return cx, cy

    @property
    def hfov(self) -> float:
        """Horizontal field of view in radians (from the focal length)."""
        return 2.0 * math.atan(0.5 * self.width / self.focal_x)

    @property
    def vfov(self) -> float:
        """Vertical field of view in radians."""
        return 2.0 * math.atan(0.5 * self.height / self.focal_y)


class RigConfig(StrictModel):
    """Camera rig: five fixed cameras (one stop captures all five orientations) or
    one gimbal camera (each orientation is its own stop)."""

    kind: Literal["five", "gimbal"] = Field("five", description="'five' (oblique 5-camera rig) or 'gimbal'")
    tilt_deg: float = Field(30.0, ge=0.0, lt=80.0, description="tilt of the four oblique views from the vertical")


class PriorsConfig(StrictModel):
    """Per-label change probability p_i (supplementary Table: WUSU -> UrbanBIS)."""

    terrain: float = Field(0.017833558, ge=0, le=1, description="WUSU 'Road'")
    vehicle: float = Field(0.017833558, ge=0, le=1, description="WUSU 'Road'")
    vegetation: float = Field(0.041211502, ge=0, le=1, description="WUSU 'Woodland'")
    water: float = Field(0.002392529, ge=0, le=1, description="WUSU 'Lake'")
    boat: float = Field(0.002392529, ge=0, le=1, description="WUSU 'Lake'")
    bridge: float = Field(0.059790134, ge=0, le=1, description="WUSU 'Structure'")
    building_low: float = Field(0.075458861, ge=0, le=1, description="WUSU 'Low building' (<= split height)")
    building_high: float = Field(0.018068121, ge=0, le=1, description="WUSU 'High building' (> split height)")
    building_split_m: float = Field(40.0, gt=0, description="building height separating low from high")


class PlanningConfig(StrictModel):
    """Parameters of prior and real-time path planning (paper Sec. 3, 4, 6)."""

    safe_height_m: float = Field(120.0, gt=0, description="height h of the view plane above the origin (m)")
    sample_spacing_m: float = Field(3.0, gt=0.05, description="surface sample spacing (m)")
    prior_radius_m: float = Field(15.0, gt=0, description="Poisson-disk radius for prior candidate views")
    realtime_radius_m: float = Field(5.0, gt=0, description="Poisson-disk radius for real-time candidate views")
    max_range_m: float = Field(300.0, gt=0, description="visibility: maximum camera-to-sample distance")
    max_incidence_deg: float = Field(75.0, gt=0, le=90, description="visibility: max angle between normal and view ray")
    image_margin_px: float = Field(0.0, ge=0, description="visibility: samples this close to the border are not seen")
    omega: float = Field(3.0, gt=0, description="Eq. 5: weight of unvisited views")
    gamma: float = Field(2.0, ge=0, description="Eq. 5: weight of visited views")
    explore_site_margin_m: float | None = Field(None, ge=0, description="opt-in: real-time (exploration) candidate views stand over the site, the convex hull of T1's samples in plan grown by this (m); null = anywhere over the padded target, as the paper (docs/online.md: fewer views, no better detection on four scenes)")
    top_k: int = Field(10, ge=1, description="Sec. 6: K best candidates, then the one nearest the drone")
    phi: float = Field(0.3, gt=0, lt=1, description="Sec. 5: IoU threshold of the target merge rule")
    tsp_search: Literal["descent", "guided"] = Field("descent", description="TSP search (planning.tour): descent = local optimum, the same tour under any load; guided = guided local search for tsp_time_limit_s, clock-dependent")
    tsp_time_limit_s: float = Field(2.0, gt=0, description="OR-Tools guided local search time limit (tsp_search: guided)")
    min_observers: int = Field(20, ge=1, description="prior path: samples seen by fewer candidate stations are not a hard coverage constraint (1 = strict; docs/planning.md)")
    removal_spacing_m: float | None = Field(None, gt=0, description="prior path: the greedy removal runs on samples about this far apart (no effect unless above sample_spacing_m), then the chosen stations are checked against all samples and stations added until every constrained sample is observed (planning.coverage; null = the removal on all samples)")
    local_improvement: bool = Field(False, description="prior path: 2-for-1 swaps after the greedy removal (step 6 of planning.prior_path; fewer stations, less overlap for perception)")
    seed: int = Field(0, description="seed of the Poisson-disk sampler")
    priors: PriorsConfig = Field(default_factory=PriorsConfig)

    @model_validator(mode="after")
    def _radii(self) -> "PlanningConfig":
        if self.realtime_radius_m > self.prior_radius_m:
            raise ValueError("realtime_radius_m must not exceed prior_radius_m")
        return self
