"""Parameters of change detection and 3D change extraction (paper Sec. 5).

``DetectionParams`` is the perception core's own plain dataclass (no I/O, no pydantic);
``DetectionParams.from_config(mission.config.PerceptionConfig)`` converts the mission's
configuration section, copying the fields it has and keeping defaults for the rest.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any


@dataclass
class DetectionParams:
    """Every knob of ``perception`` (distances in metres, angles in degrees)."""

    # features (perception.features)
    matcher: str = "sift"
    """local feature back end: 'sift' (OpenCV) or a learned one ('loftr', 'disk_lightglue')"""
    weights_path: str | None = None
    """local weights file of a learned matcher"""
    device: str = "cpu"
    detect_scale: float = 0.5
    """images are resized by this factor before feature detection"""
    sift_contrast: float = 0.01
    """SIFT contrast threshold (low: many keypoints on weak texture)"""
    max_features: int = 4000
    ratio: float = 0.8
    """Lowe ratio test"""
    # two-view geometry (perception.geometry)
    min_baseline_m: float = 6.0
    max_baseline_m: float = 80.0
    pair_partners: int = 2
    partner_max_turn_deg: float = 50.0
    """a partner's camera axis is within this angle of the capture's"""
    """earlier frames of the sequence paired with each new frame"""
    partner_history: int = 48
    """captures searched for those partners, newest first (16 until 2026-12-18: an
    exploration stop 5 m from the last one, or back at an area after a detour, then found
    its partners only further back; docs/perception.md)"""
    uncovered_partner: bool = False
    """a third partner for the pixels no partner's dense check voted on: the capture in
    ``partner_history`` that sees most of their T1 surface unhidden
    (``ChangePerception._uncovered_partner``); it speaks only for those pixels (seven
    replayed flights: every one gained or held with ``guard_completion``, one detection
    more, one false hull more; but three live demo flights 15/15 -> 13/15 detected, so off
    by default since 2026-12-25; docs/perception.md, "A third partner")"""
    uncovered_min_px: int = 200
    """detection-scale pixels the uncovered partner must see (and the least uncovered)"""
    min_inliers: int = 30
    """essential-matrix inliers (and triangulated points) a pair needs; 60 until 2026-12-21
    (docs/perception.md, "Pairs with fewer matches"): beside tall structures and the site's
    edge many pairs found 30-57"""
    gnss_sigma_m: float = 1.0
    """weak prior on camera centres in the scaled point-to-plane alignment"""
    attitude_sigma_deg: float = 0.5
    """reported camera attitude error (1 sigma): the alignment's attitude prior, and an
    alignment turning a camera more than 4 sigma from it is rejected"""
    icp_iterations: int = 15
    icp_fit_m: float = 1.0
    icp_min_fit_fraction: float = 0.6
    """alignment accepted when this fraction of all points lies within icp_fit_m of T1
    (perception-notes: >= 85 % of unchanged points; changed points are part of 'all')"""
    align_on_unchanged: bool = True
    """a pair whose view a change dominates is aligned on its unchanged part
    (``geometry.two_view``'s ``change_min_fit``: at least ``change_min_fit`` of its points
    fit T1, and those off T1 lie on one side of it); docs/perception.md, 'Views dominated by
    a change'"""
    change_min_fit: float = 0.15
    """with ``align_on_unchanged``: the least fraction of a pair's points that must fit T1"""
    change_one_sided: float = 0.8
    """with ``align_on_unchanged``: the least share of the points off T1 on one side of it"""
    change_fallback: float | None = 0.95
    """with ``align_on_unchanged``: a pair that fails ``change_one_sided`` is aligned as a
    fallback when this share of its points more than 3 m off T1 lies on one side of it; a
    capture uses such a pair only when none of its pairs aligned otherwise (None: off)"""
    range_threshold_m: float = 2.5
    """ray-range comparison: |range(T1) - range(T2)| above this is a change"""
    vehicle_tall_m: float = 6.0
    """T1 vehicles are 'don't care' (they move) unless a triangulated T2 point stands more
    than this in front of or behind one along the ray (a car is under 2 m tall, a bus under
    4; seen at 45 deg or steeper that is a range difference under 6 m): a building on a
    former car park. The mask keeps the vehicle pixels near such points."""
    # dense check (perception.geometry.photo_consistency)
    ncc_window: int = 7
    ncc_threshold: float = 0.5
    min_texture: float = 4.0
    """grey-level std (0-255) below which a window is textureless (no photo-consistency vote)"""
    dense_depth_tolerance_m: float = 1.5
    """the dense check sweeps the warp over T1 depths within this of T1 and keeps the best
    NCC: the refined absolute pose is uncertain by about a metre, and a common pose error
    misregisters the warp by f B delta / Z^2 pixels, several on a tall roof near the
    camera (measured: false 'change' on unchanged roofs); below range_threshold_m"""
    # dense stereo (perception.geometry.stereo_range_compare)
    stereo_cue: bool = False
    """dense T2-T2 stereo (OpenCV semi-global matching) of each aligned pair against T1 adds
    to the geometric mask the pixels whose stereo range lies in front of T1's in every
    partner that gave one. Where the NCC check abstains (textureless roofs) SGM still
    carries depth in from the edges. Off: as a mask cue it made city-632's replay worse
    (docs/perception.md, step 5b)."""
    stereo_sigma_px: float = 1.5
    """stereo: a change must exceed this many pixels of disparity in range (and
    range_threshold_m)"""
    roof_sweep: bool = False
    """new horizontal surfaces where the dense check found a pair inconsistent: a sweep of
    horizontal planes over those pixels (``perception.geometry.roof_sweep``) gives a weakly
    textured new roof the 3D points that feature triangulation does not"""
    sweep_min_ncc: float = 0.8
    stereo_block: int = 5
    stereo_scale: float = 0.5
    """stereo: matched at this fraction of the detection scale (10x faster at 0.5)"""
    # appearance cue (perception.detect)
    cell_px: int = 32
    appearance: str = "near"
    """appearance cue (T1 render vs capture): 'full' on the whole image, 'near' only
    around geometric change regions (fusion lets it extend, never start, a region; the
    cheap default), 'off'"""
    # extraction (perception.extract)
    recent_views: int = 8
    cluster_eps_m: float = 3.0
    min_cluster_points: int = 30
    min_change_volume_m3: float = 150.0
    merge_distance_m: float = 2.0
    drop_strays: bool = True
    """a change's points that step 3's DBSCAN (``cluster_eps_m``, 4 points) leaves as noise
    once its roof extent is added and its uncovered ground dropped are not part of its
    hull (``extract._change_cluster``)"""
    cluster_silhouettes: bool = False
    """the fused diff mask also holds the image silhouettes of the extracted 3D clusters,
    less the pixels the dense check verified (bench_perception, seeds 7 / 11, before the
    lead-in capture: F1 0.66 -> 0.69 / 0.64 -> 0.64, recall up, precision down; off by
    default; the silhouettes never feed extraction)"""
    complete_buildings: bool = True
    """a change cluster touching a T1 building takes in the whole building"""
    notch_completion: bool = True
    """new structure filling an L-shaped building's notch, short of its walls, takes in that
    building too (``extract.BuildingObjects.notch_of``; docs/perception.md "An annex in a notch")"""
    split_by_building: bool = True
    """a cluster completed with two or more T1 buildings becomes one change per building
    (``extract._building_parts`` per frame, ``extract.area_building_changes`` per tracked
    area at the end): neighbours that share a wall -- a removed building beside an
    extended one in a perimeter block -- are one cluster or one tracked area, while the
    ground truth is one volume per changed building"""
    voxel_m: float = 1.0
    vegetation_evidence: bool = False
    """T1 vegetation inside a mask counts as removal evidence (off: trees differ with the
    season and the wind and between a reconstruction and the world; measured on the demo
    scene: the small false 'removed' areas were street trees)"""
    bridge_evidence: bool = False
    """T1 bridge surface inside a mask counts as (removal or excavation-top) evidence (off:
    a deck stands metres over the terrain model under it -- a river bed -- so a deck pixel
    the dense check flags, a vehicle on it, reads as a removed structure; measured on the
    demo scene: 3 of the 5 false hulls were such deck fragments)"""
    roof_extent: bool = True
    """a cluster with new structure takes the masks' extent at its roof height
    (``extract.roof_plane_points``), within ``roof_reach_m`` of its roof points"""
    roof_reach_m: float = 12.0
    vegetation_replaced: bool = False
    """opt-in: a new roof's extent also takes the pixels where T1 shows trees and the capture shows
    something that is not green (``detect.vegetation_replaced``): a building put up on a
    wooded lot stands about as high as the trees it replaced, so the dense check finds its
    roof consistent with T1's canopy and masks none of it (measured on six added buildings
    with 40-49 % of their footprint under T1 trees: hull recall 0.30-0.64, against 0.95-0.99
    on open lots)"""
    replaced_band_m: float = 3.0
    """a replaced tree's pixel gives a roof point only where T1's canopy along its sight line
    lies at most ``roof_clearance + replaced_band_m`` in front of or behind the roof plane
    (the roof took the trees' place; a roof far over standing trees is the masks' business)"""
    merge_roofs: bool = True
    """groups with a roof extent that overlap in plan by half the smaller box are one
    change (``extract._merged_roofs``)"""
    roof_skips_receded: bool = True
    """a new roof's extent takes no pixels from the mask's regions where what changed lies
    behind T1 (``detect.receded_regions``: at least ``receded_min_points`` of the view's
    triangulated changed points there behind T1, at most ``receded_max_front`` of them in
    front): a pit or a removal beside a new building puts its pixels on the roof's plane,
    and their feet are changed ground, so no foot check refutes them"""
    receded_min_points: int = 5
    receded_max_front: float = 0.2
    roof_mask_support: float = 0.8
    """a roof-plane point is kept when at least this fraction of the recent views that see
    it mask it (the change voxels need 0.6): a facade's mask pixels back-project onto the
    roof plane in a strip in front of the facade (up to h d / H wide), masked only in the
    views that see that facade (measured on the demo's recorded flight: a raised
    building's hull 0.55 -> 0.86 IoU, mean 0.69 -> 0.76)"""
    judged_only: bool = True
    """the consistency checks (change voxels, a new roof's extent, its feet) count a view
    only where it could tell a change: where the T1 surface it shows lies in the image of
    one of its aligned partners (``ViewRecord.judged``). A view without an aligned pair, or
    a pixel no partner reaches, had nothing to compare -- its empty mask there is no
    'unchanged' vote (measured on replays: city-632 mean IoU 0.658 -> 0.754, its 85 m
    extended tower 0.10 -> 0.78, false hulls 6 -> 5; the demo 0.719 -> 0.750)"""
    roof_foot_check: bool = True
    """a roof-plane point is dropped when its foot (the plan point ``roof_foot_m`` over the
    terrain), seen by the recent views through open air (their sight line crosses the roof
    plane outside the roof's points), is not masked (``extract.refuted_feet``): a point of
    the strip a facade's mask pixels back-project onto, in front of the facade, has open
    ground under it that the same views show unchanged. Unlike the roof-height point, the
    foot is refuted by the views that see the facade too, so the strip goes even when all
    recent views look at the building from one side (measured on the demo's added
    building: the hull ran 5 m past two walls)"""
    roof_foot_m: float = 1.0
    roof_foot_passes: int = 3
    """rounds of the foot check, each on the points the last one left (their roof cells
    hide fewer feet from the sight lines through them)"""
    roof_foot_geometric: bool = True
    """the foot check reads a foot masked in the geometric cue's mask only, before the
    appearance cue extends it (``ViewRecord.foot_mask``): a new building's shadow on the
    ground beside it changes its appearance, so the fused mask holds the feet of the ghost
    points in front of its walls on the side away from the sun"""
    roof_foot_support: float = 0.5
    """the foot must be masked in at least this fraction of the views that judge it (and is
    only judged where at least ``min_view_support`` views do)"""
    min_roof_points: int = 10
    """triangulated new-structure points a cluster needs for the roof extent (a cluster
    below ``min_cluster_points`` that has them is kept if its extent makes it up)"""
    refute_m: float = 2.5
    """a T1 point in a mask with a T2 point agreeing with T1 within this is not a change"""
    min_view_support: int = 2
    """a change voxel must be seen changed in this many views (consistency across views)"""
    new_structure_occludes: bool = True
    """T1 points that new structure (a cluster with ``min_roof_points`` triangulated T2
    points, found in this or an earlier frame) hides from a view get no vote from it: the
    mask there shows the new structure (extract.Occluder)"""

    @classmethod
    def from_config(cls, config: Any | None) -> "DetectionParams":
        """From ``mission.config.PerceptionConfig`` (or any object / mapping with some of
        these field names); ``None`` gives the defaults."""
        if config is None:
            return cls()
        if isinstance(config, cls):
            return config
        data = config if isinstance(config, dict) else (
            config.model_dump() if hasattr(config, "model_dump") else vars(config))
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data.items() if k in names})
