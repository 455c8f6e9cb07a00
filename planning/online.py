"""Online (real-time) path planning: paper Sec. 6, supplementary Algorithms 1 and 2.

An event interface, pure and synchronous: the mission layer asks ``next_view()`` for the
next capture stop, flies there, runs perception, and hands the planner the tracker's current
target with ``observe(view, target)``. The planner never imports perception: a target is
plain arrays (``TargetArrays``: change points and convex-hull vertices).

Units. A *stop* is one capture position: with the five-camera rig a stop captures all five
orientations at once (its visibility is the sum of its views' visibility, as the prior path
counts stations); with a gimbal each view is its own stop. ``n_i`` counts the visited *views*
that saw sample s_i (``planning.changeability.realtime_gain``).

Algorithm 1 (planning half), per call of ``next_view``:
  1. a current target T^t exists (from the tracker) ->
     Algorithm 2: sample its hull (q = 1, ``planning.sample.sample_hull``) -> S_rt;
     real-time views V_rt: Poisson-disk positions (radius ``realtime_radius_m``) on the
     safe plane above the hull padded by l_pad (``planning.candidate_views``), five
     orientations each; candidates = (V_prior \\ V_visited) u V_rt filtered by Eq. 10 to
     those that see at least one s in S_rt; gain g(v | V_visited) (Eqs. 8, 9:
     sum over the samples v sees of omega q_i - gamma n_i, S = S_rt u S_prior); the top K
     (``top_k`` = 10) by gain, then the one nearest the current position (one with a
     stereo partner when one is, ``pair_baseline_m`` below).
     The target is *done* when every sample of S_rt that some candidate can see has been
     seen by a visited view (no candidates left also ends it): ``observe`` returns a
     ``TargetDone`` event, the mission tells the tracker to finish it and hands the next
     (nearest queued) target with ``set_target``.
  2. otherwise, Algorithm 1's last loop: the next remaining prior stop (in tour order, or
     the nearest to the current position with ``prior_order='nearest'``) that still sees a
     sample no visited view has seen; stops that see nothing new are erased. 'Sample' here
     is one the prior path must cover (``PriorPath.constrained``, ``min_observers``) unless
     ``unseen_constrained_only`` is off.
  3. after an exploration, once no target is left (Sec. 6, last paragraph): the prior stops
     that still see unseen samples are re-toured with an open-path TSP from the current
     position (``planning.tour.open_path``), and step 2 follows that tour.

Choices the paper leaves open (``OnlineOptions``):
- ``require_unseen``: among the top K, prefer candidates that see at least one *unseen*
  target sample (a view that sees none cannot advance completion).
- the prior-sample part of a real-time view's gain is evaluated lazily, exactly (open3d ray
  casting) but against a decimated copy of S_prior (``prior_gain_stride``, weights scaled),
  and only for the ``prior_gain_pool * K`` candidates ranked best by their target part;
  prior stops use their exact prior visibility (``PriorPath.vis``).
- ``max_target_views`` caps the views spent on one target (its hull may keep growing).
- ``abandon_target``: the mission ends a target's exploration early when the flight's own
  captures refute it (``perception.track.refute_current``): a spurious area would otherwise
  take exploration stops up to the cap while every new view contradicts it.
- ``pair_baseline_m`` (min, max): the geometric change cue pairs each capture with a
  partner, an earlier stop at a distance in [min, max] holding a view turned at most
  ``pair_max_turn_deg`` from one of its own (``perception.pipeline``; the mission layer
  passes its limits). A candidate *has a partner* when one of the last ``pair_history``
  visited stops is such a stop. Among the top K the planner takes the nearest candidate
  that has one (the nearest of all when none has), and when the chosen explore stop still
  has none -- a target far from every recent stop, the first stop over it -- the leg to it
  is bridged like a prior leg (``bridge_spacing_m``); the bridges are dropped if the target
  ends on the way. ``None`` = the paper's rule (the nearest, explore legs never bridged).
- ``bridge_spacing_m``: the geometric change cue needs pairs of overlapping captures
  ~20 m apart; prior legs longer than this get intermediate nadir captures (cost: views,
  not path length), and explore legs to a stop without a partner (above). ``None`` = off.

Incremental visibility: prior stops x prior samples comes from the prior path; only new
target samples (per hull version) x nearby stops and new real-time stops are ray-cast. The
real-time pool of a target is kept across its hull versions: positions outside the new
padded region are dropped from the candidates, new ones are added only where the pool has
no position within the Poisson radius.

State (``to_dict`` / ``from_dict``): visited stops, erased prior stops, pending prior order,
explored targets, current target hull, pool positions and counters -- enough to resume.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from planning.candidate_views import view_region
from planning.config import CameraConfig, PlanningConfig, RigConfig
from planning.sample import Samples, sample_hull
from planning.view import ORIENTATIONS, ViewSet, orientation_rotations, rotation_from_heading_tilt
from planning.visibility import VisibilityParams, visibility_pairs

SRC_PRIOR = "prior"
SRC_REALTIME = "realtime"
SRC_BRIDGE = "bridge"


@dataclass
class TargetArrays:
    """A change target handed to the planner: ``points (N, 3)`` change points (ENU m),
    ``hull_vertices (K, 3)`` of their convex hull, ``id`` the tracker's id."""

    points: np.ndarray
    hull_vertices: np.ndarray
    id: int = 0
    hull_faces: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        self.hull_vertices = np.asarray(self.hull_vertices, dtype=np.float64).reshape(-1, 3)
        if len(self.hull_vertices) < 4 or not np.isfinite(self.hull_vertices).all():
            raise ValueError(f"a target hull needs at least 4 finite vertices, got {len(self.hull_vertices)}")


@dataclass
class PlannedView:
    """One capture stop: ``position (3,)``, ``rotations (k, 3, 3)`` cam2world of the views
    captured there (k = 5 for the five-camera rig, 1 for a gimbal or a bridge capture),
    ``orientation (k,)`` indices into ``ORIENTATIONS``."""

    stop: int
    position: np.ndarray
    rotations: np.ndarray
    orientation: np.ndarray
    source: str
    mode: Literal["prior", "explore", "final", "bridge"]
    target_id: int | None = None
    gain: float | None = None

    @property
    def n_views(self) -> int:
        return int(len(self.rotations))

    def to_record(self) -> dict:
        return {
            "stop": int(self.stop),
            "position_enu": [round(float(c), 3) for c in self.position],
            "orientations": [ORIENTATIONS[int(o)] if o >= 0 else "free" for o in self.orientation],
            "source": self.source,
            "mode": self.mode,
            "target_id": self.target_id,
            "gain": None if self.gain is None else round(float(self.gain), 3),
        }


@dataclass
class TargetDone:
    """Event: the current target is explored (tell the tracker to finish it)."""

    target_id: int
    views: int
    seen_fraction: float
    reason: Literal["all_seen", "no_candidates", "view_cap", "refuted"]


@dataclass
class OnlineOptions:
    """Choices of the online planner that the paper leaves open (module docstring)."""

    prior_order: Literal["tour", "nearest"] = "tour"
    require_unseen: bool = True
    final_tsp: bool = True
    max_target_views: int = 12  #: explore stops spent on one target at most
    target_spacing_m: float | None = None  #: hull sample spacing (default: planning.sample_spacing_m)
    max_target_samples: int = 200  #: coarser hull spacing for big hulls
    hull_tolerance_m: float = 2.0  #: a new hull version within this of the old keeps S_rt, V_rt
    poisson_tries: int = 8  #: dart-throwing rounds of the real-time Poisson-disk sampler
    target_offset_m: float = 1.0  #: hull samples are lifted this far outward for the occlusion test
    prior_gain_stride: int = 6  #: decimation of S_prior for real-time views' prior term
    prior_gain_pool: int = 2  #: prior term evaluated for this many x K candidates
    bridge_spacing_m: float | None = 40.0
    pair_baseline_m: tuple[float, float] | None = None  #: explore stops with a stereo partner at this distance when the top K allows (mission: perception's)
    pair_history: int = 10  #: visited stops searched for that partner (mission: perception.partner_history in stops)
    pair_max_turn_deg: float = 50.0  #: the partner's camera axis within this of the stop's (mission: perception's)
    min_unseen_samples: int = 1  #: Algorithm 1: a prior stop is flown if it sees >= this many unseen samples
    unseen_constrained_only: bool = True  #: Algorithm 1's 'unseen samples': the prior path's constrained ones (its coverage constraint)
    pad_limit_m: float | None = None


@dataclass
class _Target:
    id: int
    hull: np.ndarray  # (K, 3)
    samples: Samples
    cols: sparse.csr_matrix  # (stops, S_rt) view counts, rows for all stops known at build time
    coverable: np.ndarray  # (S_rt,) bool
    n: np.ndarray  # (S_rt,) visited-view counts
    region: object
    pool: list[int] = field(default_factory=list)  # stop ids of its real-time positions
    views_spent: int = 0


class OnlinePlanner:
    """Algorithms 1-2 over a prior path (``planning.prior_path.PriorPath``) and T1.

    ``raycaster``: open3d ``RaycastingScene`` of T1 (``Mesh.raycasting_scene()``);
    ``start (3,)``: the drone's position when planning starts (default: the prior path's home).
    """

    def __init__(self, prior_path, raycaster, config: PlanningConfig, camera: CameraConfig, rig: RigConfig,
                 options: OnlineOptions | None = None, start: np.ndarray | None = None) -> None:
        self.cfg = config
        self.camera = camera
        self.rig = rig
        self.opt = options or OnlineOptions()
        self.scene = raycaster
        self.params = VisibilityParams.from_config(config)
        self.prior = prior_path
        self.samples: Samples = prior_path.samples
        ns = len(self.samples)
        # the site real-time views stand over (``explore_site_margin_m``; None: anywhere)
        margin = config.explore_site_margin_m
        self._site = None
        if margin is not None and ns >= 3:
            import shapely

            self._site = shapely.convex_hull(shapely.multipoints(self.samples.points[:, :2])).buffer(
                float(margin), join_style="mitre")
        self.n_prior = np.zeros(ns, np.int64)  # n_i of prior samples
        self.q_prior = np.asarray(self.samples.prior, dtype=np.float64)
        # the samples whose being unseen keeps a prior stop in the path (Algorithm 1): the prior
        # path's hard coverage constraint (planning.prior_path, min_observers)
        con = np.asarray(getattr(prior_path, "constrained", np.zeros(0, bool)), bool).reshape(-1)
        self._must_see = con if (self.opt.unseen_constrained_only and len(con) == ns) else None
        # decimated S_prior for real-time views' prior term
        stride = max(1, int(self.opt.prior_gain_stride))
        self._coarse = np.arange(0, ns, stride)
        self._coarse_tree = cKDTree(self.samples.points[self._coarse, :2]) if ns else None
        self._coarse_scale = float(ns) / max(1, len(self._coarse))
        # stops: prior stops first (PriorPath.stop order = tour order)
        self.stop_pos: list[np.ndarray] = []
        self.stop_rot: list[np.ndarray] = []
        self.stop_ori: list[np.ndarray] = []
        self.stop_src: list[str] = []
        self.stop_target: list[int] = []
        self.stop_rows: list[tuple[np.ndarray, np.ndarray] | None] = []  # prior-sample (idx, count), exact
        self._coarse_rows: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        vis = sparse.csc_matrix(prior_path.vis)
        stops = np.asarray(prior_path.stop)
        n_prior_stops = int(stops.max()) + 1 if len(stops) else 0
        views: ViewSet = prior_path.views
        for s in range(n_prior_stops):
            idx = np.flatnonzero(stops == s)
            self._add_stop(views.positions[idx[0]], views.rotations[idx], views.orientation[idx], SRC_PRIOR, -1)
            sub = vis[:, idx].astype(np.int64)
            counts = np.asarray(sub.sum(axis=1)).ravel()
            nz = np.flatnonzero(counts)
            self.stop_rows[-1] = (nz, counts[nz])
        self.n_prior_stops = n_prior_stops
        self.visited: list[int] = []
        self.visited_set: set[int] = set()
        self.erased: set[int] = set()
        self.pending: list[int] = list(range(n_prior_stops))
        self.position = np.asarray(start if start is not None else prior_path.home, dtype=np.float64).reshape(3)
        self.target: _Target | None = None
        self.explored: list[dict] = []
        self._leg: list[int] = []  # bridge stops queued before the planned stop
        self._leg_goal: int | None = None
        self._leg_target: int | None = None  # the target an explore leg's bridges lead to
        self._explored_since_tour = False
        self._events: list[TargetDone] = []
        self.step_times: list[float] = []
        self.mode_counts = {"prior": 0, "explore": 0, "final": 0, "bridge": 0}
        self._final_phase = False

    # ------------------------------------------------------------------ stops
    def _add_stop(self, position, rotations, orientation, source: str, target: int) -> int:
        self.stop_pos.append(np.asarray(position, dtype=np.float64).reshape(3))
        self.stop_rot.append(np.asarray(rotations, dtype=np.float64).reshape(-1, 3, 3))
        self.stop_ori.append(np.asarray(orientation, dtype=np.int64).reshape(-1))
        self.stop_src.append(source)
        self.stop_target.append(target)
        self.stop_rows.append(None)
        return len(self.stop_pos) - 1

    @property
    def n_stops(self) -> int:
        return len(self.stop_pos)

    def _stops_viewset(self, stops: list[int] | np.ndarray) -> tuple[ViewSet, np.ndarray]:
        """Views of ``stops`` as one ``ViewSet`` and the stop of each view."""
        stops = list(stops)
        if not stops:
            return ViewSet.empty(), np.zeros(0, np.int64)
        pos = np.concatenate([np.repeat(self.stop_pos[s][None], len(self.stop_rot[s]), axis=0) for s in stops])
        rot = np.concatenate([self.stop_rot[s] for s in stops])
        ori = np.concatenate([self.stop_ori[s] for s in stops])
        owner = np.concatenate([np.full(len(self.stop_rot[s]), s, np.int64) for s in stops])
        return ViewSet(pos, rot, ori, owner, np.zeros(len(owner))), owner

    def _prior_rows(self, stops: list[int]) -> None:
        """Exact prior-sample rows (idx, count) of ``stops`` (ray cast where missing)."""
        missing = [s for s in stops if self.stop_rows[s] is None]
        if not missing:
            return
        vs, owner = self._stops_viewset(missing)
        centre = np.mean([self.stop_pos[s][:2] for s in missing], axis=0)
        spread = max(float(np.linalg.norm(self.stop_pos[s][:2] - centre)) for s in missing)
        near = self._near_samples(centre, spread + self.params.max_range)
        si, vi = visibility_pairs(self.samples.points[near], self.samples.normals[near], vs, self.camera,
                                  self.params, self.scene, method="culled") if len(near) else (np.zeros(0, int), np.zeros(0, int))
        so = owner[vi]
        gi = near[si]
        for s in missing:
            sel = so == s
            u, c = np.unique(gi[sel], return_counts=True)
            self.stop_rows[s] = (u, c.astype(np.int64))

    def _near_samples(self, xy: np.ndarray, radius: float) -> np.ndarray:
        if not hasattr(self, "_tree"):
            self._tree = cKDTree(self.samples.points[:, :2])
        return np.asarray(self._tree.query_ball_point(np.asarray(xy)[:2], radius), dtype=np.int64)

    def _coarse_term(self, stops: list[int]) -> np.ndarray:
        """Prior part of the gain, sum_{s in S_prior seen} (omega q - gamma n), of ``stops``:
        exact rows where known, else the decimated S_prior (scaled)."""
        w = self.cfg.omega * self.q_prior - self.cfg.gamma * self.n_prior
        out = np.zeros(len(stops))
        need = [s for s in stops if self.stop_rows[s] is None and s not in self._coarse_rows]
        if need and self._coarse_tree is not None:
            vs, owner = self._stops_viewset(need)
            centre = np.mean([self.stop_pos[s][:2] for s in need], axis=0)
            spread = max(float(np.linalg.norm(self.stop_pos[s][:2] - centre)) for s in need)
            near = self._coarse[np.asarray(self._coarse_tree.query_ball_point(centre, spread + self.params.max_range), dtype=np.int64)]
            si, vi = visibility_pairs(self.samples.points[near], self.samples.normals[near], vs, self.camera,
                                      self.params, self.scene, method="culled") if len(near) else (np.zeros(0, int), np.zeros(0, int))
            so = owner[vi]
            gi = near[si]
            for s in need:
                sel = so == s
                u, c = np.unique(gi[sel], return_counts=True)
                self._coarse_rows[s] = (u, c.astype(np.int64))
        for k, s in enumerate(stops):
            if self.stop_rows[s] is not None:
                idx, cnt = self.stop_rows[s]
                out[k] = float(np.dot(cnt, w[idx]))
            else:
                idx, cnt = self._coarse_rows[s]
                out[k] = self._coarse_scale * float(np.dot(cnt, w[idx]))
        return out

    # ------------------------------------------------------------------ targets
    def set_target(self, target: TargetArrays | None) -> None:
        """Make ``target`` the current target (``None``: no target). A hull identical to the
        current one keeps every cached structure."""
        if target is None:
            if self.target is not None:
                self._explored_since_tour = True
            self.target = None
            return
        cur = self.target
        if cur is not None and cur.id == target.id and cur.hull.shape == target.hull_vertices.shape \
                and np.allclose(cur.hull, target.hull_vertices, atol=1e-6):
            return
        self._build_target(target, cur if (cur is not None and cur.id == target.id) else None)

    def _target_samples(self, hull: np.ndarray) -> Samples:
        """S_rt: hull samples (q = 1) at the sample spacing, coarsened for big hulls."""
        spacing = self.opt.target_spacing_m or self.cfg.sample_spacing_m
        samples = sample_hull(hull, spacing, seed=self.cfg.seed)
        if len(samples) > self.opt.max_target_samples:  # keep the per-version cost bounded
            spacing *= math.sqrt(len(samples) / self.opt.max_target_samples)
            samples = sample_hull(hull, spacing, seed=self.cfg.seed)
        return samples

    def _target_cols(self, hull: np.ndarray, samples: Samples) -> sparse.csr_matrix:
        """``(stops, S_rt)`` view counts of every stop within reach of the hull (ray cast;
        samples lifted ``target_offset_m`` outward: a hull only approximates the surface)."""
        centre = hull[:, :2].mean(axis=0)
        radius = float(np.linalg.norm(hull[:, :2] - centre, axis=1).max()) + self.params.max_range
        pos_all = np.array(self.stop_pos)
        near_stops = np.flatnonzero(np.linalg.norm(pos_all[:, :2] - centre, axis=1) <= radius)
        vs, owner = self._stops_viewset(near_stops)
        lifted = samples.points + self.opt.target_offset_m * samples.normals
        si, vi = visibility_pairs(lifted, samples.normals, vs, self.camera, self.params, self.scene, method="culled")
        cols = sparse.csr_matrix((np.ones(len(si), np.int64), (owner[vi], si)), shape=(self.n_stops, len(samples)))
        cols.sum_duplicates()
        return cols

    def _similar(self, a: np.ndarray, b: np.ndarray) -> bool:
        """Two hulls whose vertices all lie within ``hull_tolerance_m`` of the other's
        boundary (supporting-plane distance)."""
        from scipy.spatial import ConvexHull, QhullError

        tol = self.opt.hull_tolerance_m
        if tol <= 0:
            return False
        try:
            ea, eb = ConvexHull(a).equations, ConvexHull(b).equations
        except (QhullError, ValueError):
            return False
        da = np.max(b @ ea[:, :3].T + ea[:, 3], axis=1)  # b's vertices against a's planes
        db = np.max(a @ eb[:, :3].T + eb[:, 3], axis=1)
        return bool(np.all(np.abs(da) <= tol) and np.all(np.abs(db) <= tol))

    def _build_target(self, target: TargetArrays, previous: _Target | None) -> None:
        import shapely

        from planning.candidate_views import poisson_disk

        cfg = self.cfg
        hull = target.hull_vertices
        if previous is not None and self._similar(previous.hull, hull):
            return  # the hull barely moved: keep S_rt, V_rt and their visibility
        samples = self._target_samples(hull)
        # real-time pool V_rt: Poisson-disk positions over the padded hull; positions made
        # for an earlier version of this target are kept where the new region covers them
        region = self._view_region(hull)
        pool: list[int] = []
        covered = None
        if previous is not None:
            pool = [s for s in previous.pool if shapely.contains_xy(region, *self.stop_pos[s][:2])]
            covered = previous.region
        fresh = region if covered is None else region.difference(covered)
        if not fresh.is_empty and fresh.area > 1.0:
            x0, y0, x1, y1 = fresh.bounds
            xy = poisson_disk(np.array([x0, y0]), np.array([x1, y1]), cfg.realtime_radius_m,
                              seed=cfg.seed + len(self.explored) + self.n_stops, tries=self.opt.poisson_tries)
            xy = xy[shapely.contains_xy(fresh, xy[:, 0], xy[:, 1])]
            if pool and len(xy):
                d, _ = cKDTree(np.array([self.stop_pos[s][:2] for s in pool])).query(xy)
                xy = xy[d >= 0.9 * cfg.realtime_radius_m]
            if not pool and len(xy) == 0:
                c = region.centroid
                xy = np.array([[c.x, c.y]])
            rots = orientation_rotations(self.rig.tilt_deg)
            for x, y in xy:
                p = np.array([x, y, cfg.safe_height_m])
                if self.rig.kind == "five":
                    pool.append(self._add_stop(p, rots, np.arange(5), SRC_REALTIME, target.id))
                else:
                    for k in range(5):
                        pool.append(self._add_stop(p, rots[k:k + 1], np.array([k]), SRC_REALTIME, target.id))
        covered = region if covered is None else covered.union(region)
        cols = self._target_cols(hull, samples)
        n = np.asarray(cols[self.visited].sum(axis=0)).ravel().astype(np.int64) if self.visited \
            else np.zeros(len(samples), np.int64)
        coverable = np.asarray(cols.sum(axis=0)).ravel() > 0
        views_spent = previous.views_spent if previous is not None else 0
        self.target = _Target(target.id, hull.copy(), samples, cols, coverable, n, covered, pool, views_spent)

    def _view_region(self, hull: np.ndarray):
        """Where V_rt may stand: the hull padded by l_pad (Algorithm 2), cut to the site
        (``explore_site_margin_m``: the plan convex hull of S_prior grown by it). A view
        beyond the site's edge looks at T1 with part of its image on nothing T1 knows: on
        five 300 m rehearsal scenes 18-51 % of the exploration captures stood outside the
        site, and 28-51 % of those aligned against 60-77 % inside. Opt-in: flown on four of
        them it saved 10 % of the views but found no more (docs/online.md). Where the cut
        leaves less than one Poisson disk, the padded hull alone."""
        region = view_region(hull[:, :2], self._lpad(hull))
        if self._site is None:
            return region
        cut = region.intersection(self._site)
        if cut.is_empty or cut.area < np.pi * self.cfg.realtime_radius_m ** 2:
            return region
        return cut

    def _lpad(self, hull: np.ndarray) -> float:
        from planning.candidate_views import padding_margin

        pad = padding_margin(self.cfg.safe_height_m - float(hull[:, 2].min()), self.rig.tilt_deg, self.cfg.realtime_radius_m)
        return min(pad, self.opt.pad_limit_m) if self.opt.pad_limit_m is not None else pad

    def _target_complete(self) -> bool:
        t = self.target
        return bool(np.all(t.n[t.coverable] > 0))

    # ------------------------------------------------------------------ Algorithm 2
    def _top_k_candidates(self) -> tuple[np.ndarray, np.ndarray]:
        """Algorithm 2: Eq. 10 candidates, their gains, the top K (stop ids, gains)."""
        t = self.target
        cand = [s for s in range(self.n_prior_stops) if s not in self.visited_set]
        cand += [s for s in t.pool if s not in self.visited_set]
        cand = np.asarray(cand, dtype=np.int64)
        if len(cand) == 0:
            return cand, np.zeros(0)
        sub = t.cols[cand]
        sees = np.diff(sub.indptr) > 0  # Eq. 10: sees at least one target sample
        cand, sub = cand[sees], sub[sees]
        if len(cand) == 0:
            return cand, np.zeros(0)
        w_t = self.cfg.omega * 1.0 - self.cfg.gamma * t.n  # q = 1 on the hull (Eq. 1)
        g_target = np.asarray(sub @ w_t).ravel()
        unseen_t = (t.n == 0) & t.coverable
        sees_unseen = np.asarray(sub @ unseen_t.astype(np.int64)).ravel() > 0
        if self.opt.require_unseen and sees_unseen.any():
            cand, g_target, sub = cand[sees_unseen], g_target[sees_unseen], sub[sees_unseen]
        k = self.cfg.top_k
        m = min(len(cand), max(k, self.opt.prior_gain_pool * k))
        pre = np.argsort(-g_target, kind="stable")[:m]
        g = g_target[pre] + self._coarse_term(list(cand[pre]))
        top = np.argsort(-g, kind="stable")[:k]
        return cand[pre][top], g[top]

    # ------------------------------------------------------------------ Algorithm 1
    def _useful(self, s: int) -> bool:
        """Does stop ``s`` see a sample no visited view has seen (Algorithm 1's test; among the
        constrained samples with ``unseen_constrained_only``)?"""
        self._prior_rows([s])
        idx, _ = self.stop_rows[s]
        unseen = self.n_prior[idx] == 0
        if self._must_see is not None:
            unseen &= self._must_see[idx]
        return int(np.count_nonzero(unseen)) >= max(1, self.opt.min_unseen_samples)

    def _retour(self) -> None:
        """Sec. 6 last paragraph: open-path TSP over the prior stops that still see unseen
        samples, from the current position."""
        from planning.tour import open_path

        keep = [s for s in self.pending if self._useful(s)]
        for s in self.pending:
            if s not in keep:
                self.erased.add(s)
        if len(keep) > 1:
            tour = open_path(np.array([self.stop_pos[s] for s in keep]), self.position,
                             time_limit_s=self.cfg.tsp_time_limit_s, search=self.cfg.tsp_search)
            keep = [keep[i] for i in tour.order]
        self.pending = keep
        self._final_phase = True

    def _next_prior(self) -> int | None:
        while self.pending:
            if self.opt.prior_order == "nearest":
                d = np.linalg.norm(np.array([self.stop_pos[s] for s in self.pending]) - self.position, axis=1)
                s = self.pending.pop(int(np.argmin(d)))
            else:
                s = self.pending.pop(0)
            if s in self.visited_set:
                continue
            if self._useful(s):
                return s
            self.erased.add(s)
        return None

    def _planned(self, s: int, mode: str, gain: float | None = None) -> PlannedView:
        return PlannedView(s, self.stop_pos[s].copy(), self.stop_rot[s].copy(), self.stop_ori[s].copy(),
                           self.stop_src[s], mode, None if self.stop_target[s] < 0 else self.stop_target[s], gain)

    def next_view(self) -> PlannedView | None:
        """The next capture stop (``None``: the mission is complete)."""
        t0 = time.perf_counter()
        try:
            return self._next_view()
        finally:
            self.step_times.append(time.perf_counter() - t0)

    def _next_view(self) -> PlannedView | None:
        if self._leg_target is not None and (self.target is None or self.target.id != self._leg_target):
            # the target this explore leg flew to ended (complete, refuted) or gave way: its
            # bridges are moot, and a prior stop it led to goes back to the pending ones
            goal = self._leg_goal
            self._leg, self._leg_goal, self._leg_target = [], None, None
            if goal is not None and goal < self.n_prior_stops and goal not in self.visited_set:
                self.pending.insert(0, goal)
        if self._leg:
            s = self._leg.pop(0)
            self.mode_counts["bridge"] += 1
            return self._planned(s, "bridge")
        if self._leg_goal is not None:
            s, self._leg_goal = self._leg_goal, None
            if self._leg_target is not None:
                self._leg_target = None
                return self._planned(s, "explore")
            mode = "explore" if self.stop_src[s] == SRC_REALTIME else ("final" if self._final_phase else "prior")
            return self._planned(s, mode)
        if self.target is not None:
            if self.target.views_spent < self.opt.max_target_views and not self._target_complete():
                cand, gains = self._top_k_candidates()
                if len(cand):
                    d = np.linalg.norm(np.array([self.stop_pos[s] for s in cand]) - self.position, axis=1)
                    j, partnered = self._nearest(cand, d)
                    s = int(cand[j])
                    if s < self.n_prior_stops and s in self.pending:
                        self.pending.remove(s)
                    self.mode_counts["explore"] += 1
                    if not partnered and self.visited:
                        # a far target (no recent stop within the pair baseline): bridge the leg
                        # so the first capture over it has a partner
                        planned = self._bridged(s, "explore", float(gains[j]))
                        if self._leg_goal is not None:
                            self._leg_target = int(self.target.id)
                        return planned
                    return self._planned(s, "explore", float(gains[j]))
            self._finish_target("all_seen" if self._target_complete() else
                                ("view_cap" if self.target.views_spent >= self.opt.max_target_views else "no_candidates"))
        if self.opt.final_tsp and self._explored_since_tour and self.target is None:
            self._explored_since_tour = False
            self._retour()
        s = self._next_prior()
        if s is None:
            return None
        mode = "final" if self._final_phase else "prior"
        self.mode_counts[mode] += 1
        return self._bridged(s, mode)

    def _has_partner(self, s: int) -> bool:
        """Would a capture at stop ``s`` have a stereo partner among the last ``pair_history``
        visited stops (``OnlineOptions.pair_baseline_m``, ``pair_max_turn_deg``)?"""
        lo, hi = self.opt.pair_baseline_m
        recent = self.visited[-max(1, int(self.opt.pair_history)):]
        if not recent:
            return False
        d = np.linalg.norm(np.array([self.stop_pos[v] for v in recent]) - self.stop_pos[s], axis=1)
        axes = self.stop_rot[s][:, :, 2]  # (k, 3) camera axes of the stop's views
        cos = math.cos(math.radians(self.opt.pair_max_turn_deg))
        for v in np.asarray(recent)[(d >= lo) & (d <= hi)]:
            if np.any(self.stop_rot[int(v)][:, :, 2] @ axes.T >= cos):
                return True
        return False

    def _nearest(self, cand: np.ndarray, d: np.ndarray) -> tuple[int, bool]:
        """Algorithm 2's last step: the index of the top-K candidate nearest the current stop;
        with ``pair_baseline_m``, of the nearest that would have a stereo partner when any
        would. Also whether it would have one (True without ``pair_baseline_m``)."""
        if self.opt.pair_baseline_m is None:
            return int(np.argmin(d)), True
        ok = np.array([self._has_partner(int(s)) for s in cand])
        if ok.any():
            return int(np.argmin(np.where(ok, d, np.inf))), True
        return int(np.argmin(d)), False

    def _bridged(self, s: int, mode: str, gain: float | None = None) -> PlannedView:
        """Insert nadir bridge captures on a long leg (``bridge_spacing_m``)."""
        sp = self.opt.bridge_spacing_m
        if sp is None or not self.visited:
            return self._planned(s, mode, gain)
        a, b = self.position, self.stop_pos[s]
        length = float(np.linalg.norm(b - a))
        n_extra = int(math.ceil(length / sp)) - 1
        if n_extra <= 0:
            return self._planned(s, mode, gain)
        nadir = rotation_from_heading_tilt(0.0, 0.0)
        for i in range(1, n_extra + 1):
            p = a + (b - a) * (i / (n_extra + 1))
            self._leg.append(self._add_stop(p, nadir, np.array([0]), SRC_BRIDGE, -1))
        self._leg_goal = s
        first = self._leg.pop(0)
        self.mode_counts["bridge"] += 1
        return self._planned(first, "bridge")

    def _finish_target(self, reason: str) -> None:
        t = self.target
        frac = float((t.n[t.coverable] > 0).mean()) if t.coverable.any() else 1.0
        self._events.append(TargetDone(t.id, t.views_spent, frac, reason))
        self.explored.append({"id": int(t.id), "hull": t.hull.round(4).tolist(), "views": int(t.views_spent),
                              "seen_fraction": round(frac, 4), "reason": reason})
        self.target = None
        self._explored_since_tour = True

    @property
    def target_views(self) -> int:
        """Exploration stops spent on the current target so far (0 without one)."""
        return 0 if self.target is None else int(self.target.views_spent)

    def abandon_target(self, reason: Literal["refuted"] = "refuted") -> list[TargetDone]:
        """End the current target's exploration before it is complete: the mission's
        perception refuted it mid-flight (``perception.track.refute_current``). Returns the
        ``TargetDone`` event (none without a target); the next ``next_view`` goes on as after
        any finished target."""
        if self.target is None:
            return []
        self._finish_target(reason)
        events, self._events = self._events, []
        return events

    def observe(self, view: PlannedView, target: TargetArrays | None) -> list[TargetDone]:
        """Record that ``view`` was captured and take the tracker's current ``target``;
        returns the events raised (a ``TargetDone`` when the target became complete)."""
        t0 = time.perf_counter()
        s = int(view.stop)
        if s < 0 or s >= self.n_stops:
            raise ValueError(f"unknown stop {s}")
        if s not in self.visited_set:
            self.visited.append(s)
            self.visited_set.add(s)
            if s in self.pending:
                self.pending.remove(s)
            self._prior_rows([s])
            idx, cnt = self.stop_rows[s]
            self.n_prior[idx] += cnt
            if self.target is not None and s < self.target.cols.shape[0]:
                row = self.target.cols[s]
                self.target.n[row.indices] += row.data.astype(np.int64)
            if self.target is not None and view.mode == "explore":
                self.target.views_spent += 1
        self.position = np.asarray(view.position, dtype=np.float64).copy()
        had_target = self.target is not None
        if target is not None:
            done_ids = {e["id"] for e in self.explored}
            if target.id not in done_ids:
                self.set_target(target)
        if self.target is not None and not had_target and self._leg_goal is not None \
                and self.stop_src[self._leg_goal] == SRC_PRIOR:
            # a target appeared on a bridged prior leg: explore now, fly the prior stop later
            self.pending.insert(0, self._leg_goal)
            self._leg, self._leg_goal = [], None
        if self.target is not None:
            if self._target_complete():
                self._finish_target("all_seen")
            elif self.target.views_spent >= self.opt.max_target_views:
                self._finish_target("view_cap")
        events, self._events = self._events, []
        self.step_times[-1:] = [self.step_times[-1] + time.perf_counter() - t0] if self.step_times else []
        return events

    def pop_events(self) -> list[TargetDone]:
        """Events raised inside ``next_view`` (a target ended for want of candidates)."""
        events, self._events = self._events, []
        return events

    # ------------------------------------------------------------------ reporting
    @property
    def prior_seen_fraction(self) -> float:
        """Fraction of prior samples seen, among those any prior stop sees and (with
        ``unseen_constrained_only``) the prior path's hard coverage constraint covers: the
        samples Algorithm 1 keeps flying for. 1.0 at the end of a complete flight."""
        return self._seen_fraction(self._must_see)

    @property
    def prior_seen_fraction_all(self) -> float:
        """Fraction of all prior samples that any prior stop sees which were seen."""
        return self._seen_fraction(None)

    def _seen_fraction(self, among: np.ndarray | None) -> float:
        cov = np.zeros(len(self.samples), bool)
        for s in range(self.n_prior_stops):
            if self.stop_rows[s] is not None:
                cov[self.stop_rows[s][0]] = True
        if among is not None:
            cov &= among
        return float((self.n_prior[cov] > 0).mean()) if cov.any() else 1.0

    def remaining_prior(self) -> list[int]:
        return list(self.pending)

    # ------------------------------------------------------------------ state
    def to_dict(self) -> dict:
        """Serialisable planner state (JSON-safe, compact: the stops made online are stored as
        columns -- positions to the millimetre, orientation indices, source letters; their
        rotations are the rig's standard orientations and are rebuilt on load)."""
        extra = range(self.n_prior_stops, self.n_stops)
        src_code = {SRC_REALTIME: "r", SRC_BRIDGE: "b", SRC_PRIOR: "p"}
        t = self.target
        return {
            "version": 2,
            "n_prior_stops": self.n_prior_stops,
            "stops": {
                "positions": [[round(float(c), 3) for c in self.stop_pos[s]] for s in extra],
                "orientations": ["".join(str(int(o)) for o in self.stop_ori[s]) for s in extra],
                "sources": "".join(src_code[self.stop_src[s]] for s in extra),
                "targets": [int(self.stop_target[s]) for s in extra],
            },
            "visited": [int(s) for s in self.visited],
            "erased": sorted(int(s) for s in self.erased),
            "pending": [int(s) for s in self.pending],
            "position": self.position.tolist(),
            "explored": [dict(e) for e in self.explored],
            "target": None if t is None else {"id": int(t.id), "hull": t.hull.tolist(), "pool": [int(s) for s in t.pool],
                                             "views_spent": int(t.views_spent)},
            "leg": [int(s) for s in self._leg],
            "leg_goal": self._leg_goal,
            "leg_target": self._leg_target,
            "explored_since_tour": self._explored_since_tour,
            "final_phase": self._final_phase,
            "mode_counts": dict(self.mode_counts),
        }

    @classmethod
    def from_dict(cls, state: dict, prior_path, raycaster, config: PlanningConfig, camera: CameraConfig, rig: RigConfig,
                  options: OnlineOptions | None = None) -> "OnlinePlanner":
        """Rebuild a planner from ``to_dict`` output and the same prior path."""
        p = cls(prior_path, raycaster, config, camera, rig, options)
        if int(state.get("n_prior_stops", -1)) != p.n_prior_stops:
            raise ValueError("planner state belongs to a different prior path "
                             f"({state.get('n_prior_stops')} prior stops, this one has {p.n_prior_stops})")
        if int(state.get("version", 0)) != 2:
            raise ValueError(f"unsupported planner state version {state.get('version')!r} (expected 2)")
        rots = orientation_rotations(rig.tilt_deg)
        src_name = {"r": SRC_REALTIME, "b": SRC_BRIDGE, "p": SRC_PRIOR}
        st = state["stops"]
        for pos, ori_s, src, tgt in zip(st["positions"], st["orientations"], st["sources"], st["targets"]):
            ori = np.array([int(c) for c in ori_s], dtype=np.int64)
            p._add_stop(pos, rots[ori], ori, src_name[src], int(tgt))
        p.position = np.asarray(state["position"], dtype=np.float64)
        p._prior_rows(state["visited"])
        for s in state["visited"]:
            p.visited.append(int(s))
            p.visited_set.add(int(s))
            idx, cnt = p.stop_rows[s]
            p.n_prior[idx] += cnt
        p.erased = set(int(s) for s in state["erased"])
        p.pending = [int(s) for s in state["pending"]]
        p.explored = list(state["explored"])
        p._leg = [int(s) for s in state["leg"]]
        p._leg_goal = state["leg_goal"]
        p._leg_target = state.get("leg_target")
        p._explored_since_tour = bool(state["explored_since_tour"])
        p._final_phase = bool(state["final_phase"])
        p.mode_counts = dict(state["mode_counts"])
        t = state.get("target")
        if t is not None:
            hull = np.asarray(t["hull"], dtype=np.float64)
            p._restore_target(int(t["id"]), hull, [int(s) for s in t["pool"]], int(t["views_spent"]))
        return p

    def _restore_target(self, tid: int, hull: np.ndarray, pool: list[int], views_spent: int) -> None:
        """Rebuild the current target's structures over its saved pool (no new positions)."""
        samples = self._target_samples(hull)
        cols = self._target_cols(hull, samples)
        n = np.asarray(cols[self.visited].sum(axis=0)).ravel().astype(np.int64) if self.visited \
            else np.zeros(len(samples), np.int64)
        region = self._view_region(hull)
        self.target = _Target(tid, hull, samples, cols, np.asarray(cols.sum(axis=0)).ravel() > 0, n, region, pool, views_spent)
