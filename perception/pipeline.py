"""Per-frame change perception: Algorithm 1 lines 6-10 (paper Sec. 5) for one T2 capture.

``ChangePerception.process(frame)``:

1. validate the frame (size, finite pose inside the scene, a rotation) -> ``FrameError``;
2. SIFT at the detection scale on the capture (kept for later pairs);
3. the geometric cue: pair the capture with up to ``pair_partners`` earlier captures of
   the sequence that overlap it (``perception.geometry.two_view``: MAGSAC essential
   matrix, triangulation, scaled point-to-plane alignment onto T1 with a weak GNSS
   prior; this refines the reported pose), classify the points by ray-range comparison,
   and check the capture densely against the partners through the T1 depth; with
   ``uncovered_partner``, one more earlier capture checks the pixels none of them voted on;
4. render T1 at the refined pose (cached per view), the appearance cue I_diff (T1 render
   vs capture), fusion -> ``diff_mask``;
5. 3D change extraction over the latest ``recent_views`` views -> candidate clusters.

Pure and synchronous; the state is the recent views in memory. A failing frame raises
``FrameError`` and leaves the state as it was.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from perception.config import DetectionParams
from perception.confirm import Confirmation, ConfirmParams, FlightView, confirm_areas
from perception.detect import (GREY_MAX_EXG, appearance_mask, dense_verdicts, dont_care_mask, excess_green, fuse,
                              geometry_mask, hull_silhouettes, splat, stereo_mask, vegetation_replaced)
from perception.extract import (BuildingObjects, ChangeCluster, GroundModel, Occluder, ViewRecord, area_building_changes,
                               area_kind, area_occluders, extract_changes, new_structure_occluders,
                               remember_occluders)
from perception.features import Features, make_matcher, to_gray
from perception.geometry import (Pose, TwoView, backproject, photo_consistency, project_points, ray_range_compare,
                                roof_sweep, stereo_range_compare, two_view)
from planning.config import LABEL_ID

__all__ = ["FrameError", "FrameInput", "FrameResult", "ChangePerception", "ChangeCluster", "decode_jpeg"]


class FrameError(ValueError):
    """A frame that cannot be used (corrupt image, wrong size, pose outside the scene)."""


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> ``(H, W, 3) uint8`` RGB; a corrupt or truncated file is a ``FrameError``."""
    import io

    from PIL import Image, ImageFile

    ImageFile.LOAD_TRUNCATED_IMAGES = False
    if not data:
        raise FrameError("empty image data")
    try:
        img = Image.open(io.BytesIO(data))
        img.load()
        arr = np.asarray(img.convert("RGB"))
    except Exception as exc:  # PIL raises OSError / SyntaxError / ValueError on bad data
        raise FrameError(f"cannot decode the image ({type(exc).__name__}: {exc})") from None
    if not bytes(data[-2:]) == b"\xff\xd9" and img.format == "JPEG":
        raise FrameError("truncated JPEG (no end-of-image marker)")
    return np.ascontiguousarray(arr)


@dataclass
class FrameInput:
    """One T2 capture: ``rgb (H, W, 3) uint8``, reported ``position (3,)`` ENU and
    ``rotation (3, 3)`` cam2world, ``timestamp`` seconds."""

    view_id: int
    rgb: np.ndarray
    position: np.ndarray
    rotation: np.ndarray
    timestamp: float = 0.0

    @classmethod
    def from_jpeg(cls, view_id: int, jpeg: bytes, position, rotation, timestamp: float = 0.0) -> "FrameInput":
        return cls(view_id, decode_jpeg(jpeg), np.asarray(position, float), np.asarray(rotation, float), timestamp)


@dataclass
class FrameResult:
    """Masks ``(H, W) bool`` at full resolution: ``diff_mask`` (fused), ``appearance_mask``,
    ``geometry_mask``; ``refined_position (3,)``, ``refined_rotation (3, 3)``; candidate
    ``clusters``; ``stats`` (matches, inliers, icp fitness, ...); ``timings`` seconds
    (render, matching, geometry, extraction, total)."""

    view_id: int
    diff_mask: np.ndarray
    appearance_mask: np.ndarray
    geometry_mask: np.ndarray
    refined_position: np.ndarray
    refined_rotation: np.ndarray
    clusters: list[ChangeCluster]
    stats: dict = field(default_factory=dict)
    timings: dict = field(default_factory=dict)


@dataclass
class _Frame:
    view_id: int
    features: Features
    gray: np.ndarray  # detection scale
    reported: Pose
    pose: Pose
    refined: bool
    record: ViewRecord
    label: np.ndarray


def settle_pairs(pairs: list[TwoView]) -> tuple[TwoView | None, int]:
    """A capture's aligned pairs: ``(best, dropped)``. A pair aligned only as a fallback
    (``geometry.two_view``'s ``change_fallback``: a view a tall new building fills) serves a
    capture none of whose pairs aligned otherwise; beside another aligned pair it is set
    unaligned (``dropped`` of them) and adds no evidence. ``best``: the aligned pair with the
    most points fitting T1, whose pose the capture takes (None: none aligned)."""
    dropped = 0
    if any(tv.aligned and tv.stats.get("aligned_on") != "fallback" for tv in pairs):
        for tv in pairs:
            if tv.aligned and tv.stats.get("aligned_on") == "fallback":
                tv.aligned = False
                dropped += 1
    best = None
    for tv in pairs:
        if tv.aligned and (best is None or tv.stats["fitness"] * tv.stats["points"] > best.stats["fitness"] * best.stats["points"]):
            best = tv
    return best, dropped


class ChangePerception:
    """Change detection + 3D change extraction for a sequence of T2 captures."""

    def __init__(self, t1, camera, config=None, t1_lighting: str = "baked", history: int | None = None):
        from perception.render import Renderer, scaled_camera
        from planning.view import intrinsics_matrix

        self.params = DetectionParams.from_config(config)
        self.t1 = t1
        self.camera = camera
        self.renderer = Renderer(t1, lighting=t1_lighting)
        self.scene = self.renderer.scene
        self.ground = GroundModel(t1)
        self.buildings = BuildingObjects(t1, notch=self.params.notch_completion) if self.params.complete_buildings else None
        self.matcher = make_matcher(self.params)
        self.scale = float(self.params.detect_scale)
        self.cam_s = scaled_camera(camera, self.scale)
        self.K = intrinsics_matrix(camera)
        self.K_s = intrinsics_matrix(self.cam_s)
        # captures kept for pairing (newest first; ``partner_history``), the latest
        # ``recent_views`` of them also for the extraction
        self.history = int(history if history is not None else self.params.partner_history)
        self.frames: list[_Frame] = []
        # new structure found so far (extract.Occluder): it hides T1 from later views too
        self.occluders: list[Occluder] = []
        # every capture's mask, judged and verified pixels, for the flight's confirmation
        # of the change areas and the roof trim at the end (perception.confirm; 45 kB per
        # capture at 400 x 300)
        self.flight_views: list[FlightView] = []
        # T1's walls and building plan for the footprint of new buildings (perception.footprint)
        self._walls = self._plan = None
        self._site = None  # T1's plan (perception.site), built at the end of the flight
        b = t1.bounds
        self._lo, self._hi = b[0], b[1]

    def confirm_targets(self, targets: list, params: ConfirmParams = ConfirmParams(),
                        first: int | None = None) -> list[Confirmation]:
        """The flight's confirmation of ``targets`` (``perception.track.Target``, their
        ``core`` evidence) by every capture processed so far (``perception.confirm``); new
        structure the other areas found hides what lies behind it. ``first``: confirm only
        the first that many targets (the others still hide what lies behind them)."""
        occ = area_occluders(targets)
        chosen = targets if first is None else targets[:first]
        cores = [t.core if len(t.core) else t.points for t in chosen]
        return confirm_areas(cores, self.flight_views, self.K_s, self.scene, occ, params)

    def stands_clear(self, target) -> bool:
        """Whether ``target`` is new structure standing clear of T1's buildings
        (``perception.footprint.applies``): the areas that get the rectangle footprint and
        the roof trim."""
        from perception.footprint import BuildingPlan, applies

        if self._plan is None:  # built once, at the end of the flight
            self._plan = BuildingPlan(self.t1)
        core = target.core if len(target.core) else target.points
        return applies(target.kind, self._plan.over(core), self._plan.over(target.points))

    def footprint_of(self, target, min_strength: float = 0.6, radius_m: float = 80.0, shape: str = "rectangle"):
        """The ``shape`` ('rectangle' or 'octagon') in T1's street grid that bounds
        ``target``'s hull (``perception.track.Target``; ``perception.footprint``) as
        ``(vertices (K, 3), theta, strength)``, or None where it does not apply: not new
        structure clear of T1's buildings, or no clear grid within ``radius_m``
        (``strength < min_strength``)."""
        from perception.footprint import WallField, grid_orientation, octagonal_footprint, rectangular_footprint

        if self._walls is None:  # built once, at the end of the flight
            self._walls = WallField.of(self.t1)
        if not self.stands_clear(target):
            return None
        theta, strength = grid_orientation(self._walls, target.hull_vertices[:, :2].mean(axis=0), radius_m)
        if strength < min_strength:
            return None
        if shape == "octagon":
            return octagonal_footprint(target.hull_vertices, theta, points=target.points), theta, strength
        return rectangular_footprint(target.hull_vertices, theta), theta, strength

    def trim_roofs(self, targets: list, params=None, within_site: bool = False, only: set | None = None) -> list:
        """``targets`` (``perception.track.Target``) with the roof cells of each new
        building clear of T1's buildings that the flight's captures show to be open ground
        trimmed off (``perception.confirm.trim_roof``; the other areas' new structure hides
        what lies behind it), hull and volume recomputed and the trim recorded in
        ``Target.trim``; the others, and an area nothing was trimmed from, as they are.
        ``within_site``: the points past the site's plan (``perception.site``) are left out
        first. They are roof pixels back-projected where T1 has nothing: no capture can
        verify their feet, so the trim never peels them, and the footprint drawn next would
        reach out to them (the demo's added building, 7 m from the site's west
        edge: IoU 0.626 -> 0.723 on the same frames). ``only``: the indices of the targets
        to trim (the others as they are)."""
        from dataclasses import replace

        from perception.confirm import RoofTrimParams, trim_roof
        from perception.track import convex_hull

        params = params or RoofTrimParams(judged_only=self.params.judged_only, foot_m=self.params.roof_foot_m)
        occ = area_occluders(targets)
        out = []
        for i, t in enumerate(targets):
            if (only is not None and i not in only) or not self.stands_clear(t):
                out.append(t)
                continue
            if within_site:
                inside = self.site_plan().outside_m(t.points) <= 0.0
                if 4 <= inside.sum() < len(inside):
                    V, F, vol = convex_hull(t.points[inside])
                    core = t.core[self.site_plan().outside_m(t.core) <= 0.0] if len(t.core) else t.core
                    t = replace(t, points=t.points[inside], hull_vertices=V, hull_faces=F, volume=vol, core=core,
                                history=t.history + [f"{int((~inside).sum())} points past the site's plan left out"])
            pts, core = t.points, t.core
            trim = trim_roof(pts, self.ground, self.flight_views, self.K_s, self.scene,
                             [o for a, o in occ if a != i], params)
            if trim is None or not trim.trimmed:
                out.append(t if trim is None else replace(t, trim=trim.as_dict()))
                continue
            pts = pts[trim.keeps(pts)]
            V, F, vol = convex_hull(pts)
            out.append(replace(t, points=pts, hull_vertices=V, hull_faces=F, volume=vol,
                               core=core[trim.keeps(core)] if len(core) else core, trim=trim.as_dict(),
                               history=t.history + [f"roof trimmed by the flight: {trim.trimmed} of {trim.cells} cells"]))
        return out

    def grow_roofs(self, targets: list, shape: str = "octagon", params=None, trim: bool = True,
                   within_site: bool = False) -> list:
        """``targets`` (``perception.track.Target``) with each new building's roof (one with
        a ``footprint``: standing clear of T1's buildings) grown by the flight's votes
        (``perception.roof_extent.grow_roof``, seeded with its footprint's plan, at its top;
        not into the other areas' plans; the other areas' new structure hides what lies
        behind it), trimmed again by the flight (``trim_roofs``, with ``trim``: the votes
        also grow a roof into its facades' and its shadow's ghosts, which the trim's foot
        votes peel) and its footprint drawn again (``footprint_of``); the growth recorded in
        ``Target.growth``; the others, and a roof that did not grow, as they are."""
        from dataclasses import replace

        import shapely.geometry as sg

        from perception.roof_extent import RoofGrowthParams, grow_roof
        from perception.track import convex_hull, regular_footprint

        params = params or RoofGrowthParams()
        occ = area_occluders(targets)
        plans = [sg.MultiPoint(t.hull_vertices[:, :2]).convex_hull if len(t.hull_vertices) >= 3 else None for t in targets]
        out, grown = list(targets), []
        for i, t in enumerate(targets):
            if t.footprint is None or t.footprint.get("shape") not in ("rectangle", "octagon") or plans[i] is None \
                    or plans[i].geom_type != "Polygon":
                continue
            V = t.hull_vertices
            z0, z1 = float(V[:, 2].min()), float(V[:, 2].max())
            others = [np.asarray(p.exterior.coords)[:-1] for j, p in enumerate(plans)
                      if j != i and p is not None and p.geom_type == "Polygon"]
            growth = grow_roof(np.asarray(plans[i].exterior.coords)[:-1], z1, self.flight_views, self.K_s, self.scene,
                               [o for a, o in occ if a != i], params, others=others)
            if growth is None or not growth.added:
                continue
            cells = growth.cells
            P = np.vstack([np.c_[cells, np.full(len(cells), z1)], np.c_[cells, np.full(len(cells), z0)]])
            W, F, vol = convex_hull(np.vstack([V, P]))
            out[i] = replace(t, points=np.vstack([t.points, P]), hull_vertices=W, hull_faces=F, volume=vol,
                             growth=growth.as_dict(params.cell_m),
                             history=t.history + [f"roof grown by the flight: {growth.added} cells "
                                                  f"(share >= {growth.threshold:.2f})"])
            grown.append(i)
        if grown and trim:
            out = self.trim_roofs(out, within_site=within_site, only=set(grown))
        for i in grown:
            box = self.footprint_of(out[i], shape=shape)
            out[i] = regular_footprint(out[i], box, shape) if box is not None else targets[i]
        return out

    def fit_to_walls(self, targets: list, raise_m: float = 2.0, tolerance_m: float = 1.0,
                     min_held: float = 0.8, min_points: int = 50, ceiling_m: float = 0.5,
                     min_cover: float = 0.3) -> list:
        """``targets`` (``perception.track.Target``) with each hull fitted to the T1
        buildings it holds (at least ``min_held`` of a building's ``min_points`` or more
        points inside the hull; ``perception.walls.fit_hull``): cut at their wall planes, a
        raised building's plan lifted to its new roof, a removal cut ``ceiling_m`` over the
        old top. The fit is recorded in ``Target.walls``; a hull nothing changes as it is."""
        from dataclasses import replace

        from scipy.spatial import ConvexHull, QhullError

        from perception.track import convex_hull
        from perception.walls import fit_hull, walls_of

        b = self.buildings
        if b is None or not len(b.points):
            return list(targets)
        out = []
        for t in targets:
            try:
                eq = ConvexHull(t.hull_vertices).equations
            except (QhullError, ValueError):
                out.append(t)
                continue
            lo, hi = t.hull_vertices.min(axis=0), t.hull_vertices.max(axis=0)
            near = np.flatnonzero(((b.points >= lo) & (b.points <= hi)).all(axis=1))
            inside = near[(b.points[near] @ eq[:, :3].T + eq[:, 3] <= 0.0).all(axis=1)]
            held = []
            for g, n_in in zip(*np.unique(b.group[inside], return_counts=True)):
                m = b.group == g
                if m.sum() >= min_points and n_in >= min_held * m.sum():
                    held.append((b.points[m], walls_of(b.points[m], b.normals[m])))
            fit = fit_hull(t.hull_vertices, t.points, t.core, t.kind, held, tolerance_m=tolerance_m,
                           raise_m=raise_m, ceiling_m=ceiling_m, min_cover=min_cover)
            if fit is None:
                out.append(t)
                continue
            V, F, vol = convex_hull(fit.vertices)
            out.append(replace(t, hull_vertices=V, hull_faces=F, volume=vol, walls=fit.as_dict(len(held), t.volume),
                               history=t.history + [f"hull fitted to {len(held)} T1 building(s) ({fit.walls} walls): "
                                                    f"{t.volume:.0f} -> {vol:.0f} m^3"]))
        return out

    def site_plan(self):
        """The site's plan (``perception.site.SitePlan``: the convex hull of T1's vertices
        in x, y), built once."""
        from perception.site import SitePlan

        if self._site is None:
            self._site = SitePlan.of_vertices(self.t1.vertices)
        return self._site

    def clip_to_site(self, targets: list, min_volume_m3: float = 0.0) -> list:
        """``targets`` (``perception.track.Target``) with each hull cut to the site's plan, the
        convex hull of T1's vertices in x, y (``perception.site``; the cut recorded in
        ``Target.site_clip``); one left with less than ``min_volume_m3`` inside is dropped."""
        from dataclasses import replace

        from perception.site import clip_to_plan

        out = []
        for t in targets:
            outside = float(self.site_plan().outside_m(t.hull_vertices).max()) if len(t.hull_vertices) else 0.0
            if outside <= 0.01:
                out.append(t)
                continue
            cut = clip_to_plan(t.hull_vertices, self.site_plan())
            if cut is None or cut[2] < min_volume_m3:
                continue
            V, F, vol = cut
            out.append(replace(t, hull_vertices=V, hull_faces=F, volume=vol,
                               site_clip={"outside_m": round(outside, 2), "volume_before_m3": round(float(t.volume), 1)},
                               history=t.history + [f"hull cut to the site's plan: {outside:.1f} m outside, "
                                                    f"{t.volume:.0f} -> {vol:.0f} m^3"]))
        return out

    def area_kind(self, core: np.ndarray) -> str | None:
        """The kind of a change area's evidence, read from the geometry (``extract.area_kind``)."""
        return area_kind(core, self.ground, self.buildings, self.params)

    def building_changes(self, core: np.ndarray) -> list[ChangeCluster] | None:
        """A change area's evidence as one change per T1 building it involves
        (``extract.area_building_changes``), or None (one change, or splitting is off)."""
        if not self.params.split_by_building:
            return None
        return area_building_changes(core, self.ground, self.buildings, self.params)

    # ------------------------------------------------------------------ validation
    def _validate(self, f: FrameInput) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rgb = np.asarray(f.rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3:
            raise FrameError(f"view {f.view_id}: image must be (H, W, 3), got {rgb.shape}")
        if rgb.shape[:2] != (self.camera.height, self.camera.width):
            raise FrameError(f"view {f.view_id}: image is {rgb.shape[1]}x{rgb.shape[0]}, the camera is "
                             f"{self.camera.width}x{self.camera.height}")
        if rgb.dtype != np.uint8:
            raise FrameError(f"view {f.view_id}: image must be uint8, got {rgb.dtype}")
        pos = np.asarray(f.position, float).reshape(-1)
        rot = np.asarray(f.rotation, float)
        if pos.shape != (3,) or not np.isfinite(pos).all():
            raise FrameError(f"view {f.view_id}: position must be 3 finite numbers, got {f.position!r}")
        if rot.shape != (3, 3) or not np.isfinite(rot).all() or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-3) \
                or np.linalg.det(rot) < 0:
            raise FrameError(f"view {f.view_id}: rotation must be a 3x3 rotation matrix")
        ext = self._hi - self._lo
        pad = max(100.0, 0.5 * float(ext[:2].max()))
        if np.any(pos[:2] < self._lo[:2] - pad) or np.any(pos[:2] > self._hi[:2] + pad) \
                or pos[2] < self._lo[2] or pos[2] > self._hi[2] + 2000.0:
            raise FrameError(f"view {f.view_id}: position {np.round(pos, 1).tolist()} is outside the scene "
                             f"(xy {np.round(self._lo[:2]).tolist()}..{np.round(self._hi[:2]).tolist()})")
        return rgb, pos, rot

    # ------------------------------------------------------------------ pairing
    def _footprint(self, pose: Pose) -> np.ndarray:
        z = pose.rotation[:, 2]
        g = float(self.ground.height(pose.position[None])[0])
        t = (pose.position[2] - g) / max(-z[2], 0.2)
        return pose.position + t * z

    def _partners(self, pose: Pose) -> list[_Frame]:
        p = self.params
        fp = self._footprint(pose)
        width = 2 * np.tan(self.camera.hfov / 2) * max(pose.position[2] - fp[2], 1.0)
        out = []
        for fr in reversed(self.frames):
            base = np.linalg.norm(fr.pose.position - pose.position)
            if not (p.min_baseline_m <= base <= p.max_baseline_m):
                continue
            if np.linalg.norm(self._footprint(fr.pose) - fp) > 0.6 * width:
                continue
            if float(fr.pose.rotation[:, 2] @ pose.rotation[:, 2]) < np.cos(np.radians(p.partner_max_turn_deg)):
                continue
            out.append(fr)
            if len(out) >= p.pair_partners:
                break
        return out

    def _pair(self, fr: _Frame, feats: Features, reported: Pose, timings: dict, stats: dict) -> TwoView | None:
        """Two-view geometry of an earlier capture ``fr`` with this one (``geometry.two_view``);
        None for a degenerate pair (logged in ``stats['pair_errors']``)."""
        p = self.params
        t0 = time.perf_counter()
        pts_a, pts_b = self.matcher.match_points(fr.features, feats)
        timings["matching"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        try:
            return two_view(pts_a, pts_b, self.K, fr.pose, reported,
                            self.scene, gnss_sigma_m=(0.3 if fr.refined else p.gnss_sigma_m, p.gnss_sigma_m),
                            icp_iterations=p.icp_iterations, fit_m=p.icp_fit_m, min_fit=p.icp_min_fit_fraction,
                            min_inliers=p.min_inliers, attitude_sigma_deg=p.attitude_sigma_deg,
                            change_min_fit=p.change_min_fit if p.align_on_unchanged else None,
                            change_one_sided=p.change_one_sided, change_fallback=p.change_fallback)
        except (ValueError, cv2.error) as exc:  # degenerate pair: no geometry from it
            stats.setdefault("pair_errors", []).append(f"{fr.view_id}: {exc}")
            return None
        finally:
            timings["geometry"] += time.perf_counter() - t0

    def _uncovered_partner(self, depth: np.ndarray, pose: Pose, votes: list[np.ndarray], dont: np.ndarray,
                           taken: list[_Frame]) -> tuple[_Frame, np.ndarray] | None:
        """The earlier capture, other than the partners already tried (``taken``), that sees the most of this capture's *uncovered* T1 surface
        -- pixels (``depth`` at ``pose``) none of the partners' dense checks (``votes``) voted
        on -- with its own T1 render agreeing on the point's depth (not hidden in T1), and
        the pixels it may speak for; None when fewer than ``uncovered_min_px`` such pixels.

        Why. The partners are the newest captures overlapping this one, and the newest can
        be the wrong side of a building: an annex in an L-shaped building's notch was seen
        from the south, where the building's own arm hides the old ground, and the next
        stop north was paired with two obliques not holding the annex instead of the nadir
        that did (city-900 ``c04``, docs/perception.md). The partner only fills pixels no
        partner compared, so what the newest pairs found is unchanged."""
        p = self.params
        uncovered = np.isfinite(depth) & ~dont
        for v in votes:
            uncovered &= ~np.isfinite(v)
        if uncovered.sum() < p.uncovered_min_px:
            return None
        X = backproject(depth, self.K_s, pose)
        step = 2
        sub = np.zeros_like(uncovered)
        sub[::step, ::step] = uncovered[::step, ::step]
        ii = np.flatnonzero(sub.ravel())
        P = X.reshape(-1, 3)[ii]
        h, w = depth.shape
        skip = {fr.view_id for fr in taken}
        best, best_n, best_sel = None, 0, None
        for fr in reversed(self.frames):
            if fr.view_id in skip:
                continue
            base = np.linalg.norm(fr.pose.position - pose.position)
            if not (p.min_baseline_m <= base <= p.max_baseline_m):
                continue
            if float(fr.pose.rotation[:, 2] @ pose.rotation[:, 2]) < np.cos(np.radians(p.partner_max_turn_deg)):
                continue
            u, v, z = project_points(P, self.K_s, fr.pose)
            ok = (z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)
            if ok.sum() * step * step <= best_n:
                continue
            ui = np.round(u[ok]).astype(int)
            vi = np.round(v[ok]).astype(int)
            zi = fr.record.depth[vi, ui]
            seen = np.flatnonzero(ok)[np.abs(zi - z[ok]) < 1.0 + 0.01 * z[ok]]
            if len(seen) * step * step > best_n:
                best, best_n, best_sel = fr, len(seen) * step * step, seen
        if best is None or best_n < p.uncovered_min_px:
            return None
        only = np.zeros(depth.size, bool)
        only[ii[best_sel]] = True
        k = np.ones((step + 1, step + 1), np.uint8)
        only = (cv2.dilate(only.reshape(h, w).astype(np.uint8), k) > 0) & uncovered
        return best, only

    def _judged(self, depth: np.ndarray, pose: Pose, partners: list[Pose], shape: tuple[int, int]) -> np.ndarray:
        """``(h, w) bool``: the pixels whose T1 point (``depth`` at ``pose``) projects into
        the image of at least one aligned partner (``partners``, poses relative to this
        capture as the pairs measured them): where this view could compare. Texture and
        occlusion do not enter: a textureless roof or a hidden street still votes
        'unchanged' where no mask holds it (the conservative rule the masks' morphology
        and the 80 % roof support were measured with)."""
        judged = np.zeros(shape, bool)
        if not partners:
            return judged
        X = backproject(depth, self.K_s, pose).reshape(-1, 3)
        h, w = shape
        for q in partners:
            u, v, z = project_points(X, self.K_s, q)
            judged |= ((z > 0) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)).reshape(shape)
        return judged

    def _vegetation_replaced(self, rgb: np.ndarray, r1, pose: Pose, shape: tuple[int, int],
                             t1_rgb: np.ndarray | None, inconsistent: np.ndarray | None = None) -> np.ndarray | None:
        """``(h, w) bool`` or None: the T1 trees this capture (``rgb``, full size) no longer
        shows, where the dense check did not find it ``inconsistent`` with T1
        (``detect.vegetation_replaced``, at the detection scale). T1 is rendered in colour
        for it only when the capture has non-green pixels over T1 vegetation."""
        p = self.params
        if not p.vegetation_replaced or not p.roof_extent:
            return None
        veg = r1.label == LABEL_ID["vegetation"]
        if veg.sum() < 16:
            return None
        small = cv2.resize(rgb, shape[::-1], interpolation=cv2.INTER_AREA)
        # the cue is a subset of these pixels, opened as they are here: none left, no render
        # (on the demo's flight 134 of 273 captures render; without the opening, 224)
        exg = excess_green(small)
        cand = (veg & (exg <= GREY_MAX_EXG)).astype(np.uint8)
        if not cv2.morphologyEx(cand, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)).any():
            return None
        if t1_rgb is None or t1_rgb.shape[:2] != shape:
            t1_rgb = self.renderer.render(self.camera, pose.position, pose.rotation, scale=self.scale).rgb
        out = vegetation_replaced(small, t1_rgb, r1.label, LABEL_ID["vegetation"], inconsistent=inconsistent,
                                  capture_exg=exg)
        return out if out.any() else None

    def _hidden_by_new_structure(self, depth: np.ndarray, pose: Pose):
        """``f(centre) -> (h, w) bool`` or None: the pixels whose T1 point the known new
        structure (``self.occluders`` near this view) hides from a camera at ``centre`` but
        not from this view, except the points it stands on (its own change)."""
        if not self.params.new_structure_occludes or not self.occluders:
            return None
        X = backproject(depth, self.K_s, pose)
        ok = np.isfinite(X).all(axis=-1)
        reach = 2.0 * max(float(pose.position[2] - self._lo[2]), 50.0)
        near = [o for o in self.occluders
                if np.linalg.norm(np.clip(pose.position[:2], o.lo[:2], o.hi[:2]) - pose.position[:2]) < reach]
        if not near or not ok.any():
            return None
        idx = np.flatnonzero(ok.ravel())
        P = X.reshape(-1, 3)[idx]
        # a pixel whose own ray runs through the new structure shows it: a change pixel,
        # whatever the partner sees (only T1 points this view itself sees are exempted)
        can = [~o.under(P) & ~o.hides(pose.position, P) for o in near]

        def hidden(centre: np.ndarray) -> np.ndarray:
            out = np.zeros(depth.size, bool)
            for o, c in zip(near, can):
                sel = np.flatnonzero(c)
                out[idx[sel[o.hides(centre, P[sel])]]] = True
            return out.reshape(depth.shape)

        return hidden

    # ------------------------------------------------------------------ main
    def process(self, frame: FrameInput) -> FrameResult:
        """One capture -> masks, refined pose, candidate clusters (module docstring)."""
        t_start = time.perf_counter()
        rgb, pos, rot = self._validate(frame)
        p = self.params
        timings = {"render": 0.0, "matching": 0.0, "geometry": 0.0, "extraction": 0.0}
        stats: dict = {"partners": 0}
        t0 = time.perf_counter()
        feats = self.matcher.detect(rgb)
        gray = to_gray(rgb, self.scale)
        timings["matching"] += time.perf_counter() - t0
        reported = Pose(pos, rot)
        # FLANN's randomised trees and the robust estimators draw from OpenCV's RNG: seeded
        # per frame, a frame's result does not depend on what ran before it (replays,
        # rehearsal vs flight, tests)
        cv2.setRNGSeed(int(frame.view_id) % 2_147_483_647)
        partners = chosen = self._partners(reported)
        pairs = [(fr, tv) for fr in partners if (tv := self._pair(fr, feats, reported, timings, stats)) is not None]
        best, dropped = settle_pairs([tv for _, tv in pairs])
        if dropped:
            stats["fallback_dropped"] = dropped
        refined = best is not None
        pose = best.poses[1] if refined else reported
        stats.update({"partners": len(pairs), "aligned": refined})
        if best is not None:
            stats.update({k: best.stats[k] for k in ("matches", "inliers", "points", "fitness", "rmse", "scale")})
            if "aligned_on" in best.stats:
                stats["aligned_on"] = best.stats["aligned_on"]
        # T1 render at the refined pose (depth, labels; rgb for the appearance cue)
        t0 = time.perf_counter()
        mode = p.appearance if p.appearance in ("full", "near", "off") else ("full" if p.appearance else "off")
        r1 = self.renderer.render(self.camera, pose.position, pose.rotation, scale=self.scale, with_rgb=mode == "full")
        timings["render"] += time.perf_counter() - t0
        dont = dont_care_mask(r1.label)
        shape = gray.shape
        # geometric cue: sparse ray-range points + dense photo-consistency
        t0 = time.perf_counter()
        changed_pts, changed_sign, changed_uv, same_pts, tall_uv = [], [], [], [], []
        votes, partners, stereo, swept = [], [], [], []
        hidden_from = self._hidden_by_new_structure(r1.depth, pose) if pairs else None
        def compare(fr: _Frame, tv: TwoView, only: np.ndarray | None = None) -> None:
            """this capture against one aligned pair; ``only (h, w) bool``: the pixels the
            pair may speak for (the uncovered partner's), None: all"""
            keep_uv = None if only is None else (lambda uv: only[np.clip(np.round(uv[:, 1]).astype(int), 0, shape[0] - 1),
                                                                  np.clip(np.round(uv[:, 0]).astype(int), 0, shape[1] - 1)])
            uv = (tv.uv2 + 0.5) * self.scale - 0.5
            mine = np.ones(len(tv.points), bool) if keep_uv is None else keep_uv(uv)
            diff, dc = ray_range_compare(self.scene, tv.points, pose.position, self.t1.face_labels, p.vehicle_tall_m)
            diff1, dc1 = ray_range_compare(self.scene, tv.points, fr.pose.position, self.t1.face_labels, p.vehicle_tall_m)
            thr = p.range_threshold_m
            add = (diff > thr) & (diff1 > thr) & ~dc & ~dc1 & mine
            rem = (diff < -thr) & (diff1 < -thr) & ~dc & ~dc1 & mine
            sel = add | rem
            tall_uv.append(uv[sel & (np.minimum(np.abs(diff), np.abs(diff1)) > p.vehicle_tall_m)])
            same_pts.append(tv.points[(np.abs(diff) < thr) & (np.abs(diff1) < thr) & ~dc & ~dc1 & mine])
            changed_pts.append(tv.points[sel])
            changed_sign.append(np.where(add[sel], 1, -1))
            changed_uv.append(uv[sel])
            # the partner's pose relative to this capture as this pair measured it (the
            # essential matrix is exact to ~0.01 deg; absolute poses are not)
            A, B = tv.poses
            Rr = pose.rotation @ B.rotation.T
            partner = Pose(pose.position + Rr @ (A.position - B.position), Rr @ A.rotation)
            partners.append(partner)
            ncc, _ = photo_consistency(gray, fr.gray, r1.depth, fr.record.depth, self.K_s, pose, partner,
                                       window=p.ncc_window, min_texture=p.min_texture, normal_j=r1.normal,
                                       depth_tolerance_m=p.dense_depth_tolerance_m,
                                       hidden=hidden_from(partner.position) if hidden_from is not None else None)
            if only is not None:
                ncc = np.where(only, ncc, np.nan).astype(ncc.dtype)
            votes.append(ncc)
            if p.roof_sweep:
                cand = np.isfinite(ncc) & (ncc < p.ncc_threshold) & ~dont & (r1.label != LABEL_ID["vegetation"])
                sw, sw_uv = roof_sweep(gray, fr.gray, r1.depth, self.K_s, pose, partner, cand, window=p.ncc_window,
                                       min_ncc=p.sweep_min_ncc, min_texture=p.min_texture, above_m=p.range_threshold_m)
                if len(sw):
                    d0, dc0 = ray_range_compare(self.scene, sw, pose.position, self.t1.face_labels)
                    d1, dc1 = ray_range_compare(self.scene, sw, partner.position, self.t1.face_labels)
                    keep = (d0 > thr) & (d1 > thr) & ~dc0 & ~dc1
                    swept.append(sw[keep])
                    changed_uv.append(sw_uv[keep])  # detection-scale pixels already
                    stats["sweep_points"] = stats.get("sweep_points", 0) + int(keep.sum())
            if p.stereo_cue:
                st = stereo_range_compare(gray, fr.gray, r1.depth, self.K_s, pose, partner, block=p.stereo_block,
                                          scale=p.stereo_scale)
                if only is not None:  # (diff, resolution): no stereo range outside ``only``
                    st = (np.where(only, st[0], np.nan).astype(st[0].dtype), st[1])
                stereo.append(st)

        for fr, tv in pairs:
            if tv.aligned:
                compare(fr, tv)
        if p.uncovered_partner:
            extra = self._uncovered_partner(r1.depth, pose, votes, dont, chosen)
            if extra is not None:
                fr, only = extra
                tv = self._pair(fr, feats, reported, timings, stats)
                stats["uncovered_partner"] = {"view": int(fr.view_id), "pixels": int(only.sum()),
                                              "aligned": bool(tv is not None and tv.aligned)}
                if tv is not None and tv.aligned:
                    compare(fr, tv, only)
        cpts = np.concatenate(changed_pts) if changed_pts else np.zeros((0, 3))
        csign = np.concatenate(changed_sign) if changed_sign else np.zeros(0, int)
        cuv = np.concatenate(changed_uv) if changed_uv else np.zeros((0, 2))
        tall = np.concatenate(tall_uv) if tall_uv else np.zeros((0, 2))
        if len(tall):  # T1 vehicles under tall new structure are no 'don't care' (ray_range_compare)
            dont &= ~(splat(tall, shape, max(3, int(round(0.04 * shape[1])))) & (r1.label == LABEL_ID["vehicle"]))
        gmask, gstats = geometry_mask(votes, shape, p.ncc_threshold, dont, changed_uv=cuv)
        stats.update(gstats)
        consistent = inconsistent = None
        if votes:  # verified by the dense check in some partner: not a change
            _, consistent, inconsistent = dense_verdicts(votes, shape, p.ncc_threshold)
        if stereo:
            smask = stereo_mask(stereo, p.range_threshold_m, p.stereo_sigma_px, dont, min_area_px=60)
            if consistent is not None:
                smask &= ~consistent
            stats["stereo_fraction"] = round(float(smask.mean()), 4)
            gmask |= smask
        stats["changed_points"] = int(len(cpts))
        timings["geometry"] += time.perf_counter() - t0
        # appearance cue (the paper's I_diff): whole image ('full') or near geometric regions
        amask = np.zeros(shape, bool)
        near = None
        if mode == "near" and gmask.any():
            near = cv2.dilate(gmask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (31, 31))) > 0
        if mode == "full" or near is not None:
            t0 = time.perf_counter()
            rgb1 = r1.rgb
            if mode != "full":
                rgb1 = self.renderer.render(self.camera, pose.position, pose.rotation, scale=self.scale).rgb
            timings["render"] += time.perf_counter() - t0
            t0 = time.perf_counter()
            f2 = feats
            if near is not None:
                kp_s = np.clip(np.round((feats.keypoints + 0.5) * self.scale - 0.5).astype(int), 0, [shape[1] - 1, shape[0] - 1])
                sel = near[kp_s[:, 1], kp_s[:, 0]]
                f2 = feats.subset(sel)
            full_shape = (self.camera.height, self.camera.width)
            if hasattr(self.matcher, "detect_scaled"):
                f1 = self.matcher.detect_scaled(rgb1, full_shape, mask=near)
            else:
                f1 = self.matcher.detect(cv2.resize(rgb1, full_shape[::-1]),
                                         mask=None if near is None else cv2.resize(near.astype(np.uint8), full_shape[::-1]) > 0)
            mm = self.matcher.match(f2, f1)
            amask = appearance_mask(f2, f1, mm, shape, self.scale, cell_px=p.cell_px) & ~dont
            if near is not None:
                amask &= near
            timings["matching"] += time.perf_counter() - t0
        fused = fuse(gmask, amask, dont, consistent=consistent)
        # where this view could tell a change: its T1 surface in a partner's image (and
        # the mask); elsewhere -- no aligned pair, beyond the partners' footprints -- it
        # compared nothing (extract.view_consistency, judged_only)
        judged = self._judged(r1.depth, pose, partners, shape) | fused
        replaced = self._vegetation_replaced(rgb, r1, pose, shape, rgb1 if mode == "full" or near is not None else None,
                                             inconsistent)
        record = ViewRecord(frame.view_id, pose, self.K_s, fused, r1.depth, cpts, csign,
                            np.concatenate(same_pts) if same_pts else np.zeros((0, 3)), r1.label,
                            judged, np.concatenate(swept) if swept else np.zeros((0, 3)), replaced)
        geometric = gmask & ~dont  # the fused mask before the appearance cue extended it
        if p.roof_skips_receded:
            record.receded = record.receded_regions(p.receded_min_points, p.receded_max_front)
        if p.roof_foot_geometric:
            record.geometric = geometric
        # 3D change extraction over the recent views (this one included)
        t0 = time.perf_counter()
        recent = [f.record for f in self.frames[-(p.recent_views - 1):]] + [record] if p.recent_views > 1 else [record]
        clusters = extract_changes(recent, self.ground, p, buildings=self.buildings, occluders=self.occluders)
        # the fused mask also holds the silhouettes of the 3D change clusters (from the
        # latest views): textureless roofs and parts no partner overlapped
        if clusters and p.cluster_silhouettes:
            sil = hull_silhouettes([c.points for c in clusters], self.K_s, pose.position, pose.rotation, shape) & ~dont
            if consistent is not None:  # the dense check verified these pixels against T1
                sil &= ~consistent
            fused = fused | sil
        timings["extraction"] += time.perf_counter() - t0
        # commit the state only now (a failure above leaves it untouched)
        self.frames.append(_Frame(frame.view_id, feats, gray, reported, pose, refined, record, r1.label))
        if judged.any():  # a capture that compared nothing cannot vote
            self.flight_views.append(FlightView.of(frame.view_id, pose, record.mask, judged, consistent,
                                                   np.array([q.position for q in partners]).reshape(-1, 3),
                                                   geometric))
        if p.new_structure_occludes:
            self.occluders = remember_occluders(self.occluders, new_structure_occluders(clusters, p.min_roof_points))
        if len(self.frames) > self.history:
            self.frames.pop(0)
        timings["total"] = time.perf_counter() - t_start
        full = (self.camera.width, self.camera.height)

        def up(m):
            return cv2.resize(m.astype(np.uint8), full, interpolation=cv2.INTER_NEAREST) > 0

        return FrameResult(frame.view_id, up(fused), up(amask), up(gmask), pose.position.copy(), pose.rotation.copy(),
                           clusters, stats, timings)
