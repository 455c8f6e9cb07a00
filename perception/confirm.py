"""Flight confirmation of the change areas: every view of the flight votes on each
reported area's evidence (not in the paper; its Algorithm 1 line 9 reconstructs from the
latest eight images only).

Why. Extraction (``perception.extract``) tests a cluster's consistency over the
``recent_views`` latest captures. Eight captures are under two stops of the five rig:
their cameras stand within a few metres, look from one side, and share one error. Small
evidence that passes there -- roof-edge points displaced over the lower ground beside a
building, a facade strip beside a tall raised tower, a mask spilled by a view from outside
the scene -- is then completed with the whole T1 building it touches and reported as a
whole-building change (measured on three 0.4-0.8 km^2 cities: hulls of 3-20 thousand m^3
over buildings whose T1 and T2 agree). By the end of the flight the area has been seen
from many more stations, the exploration's own views around it included; a change is
still a change from all of them, an artefact of one viewpoint is not.

What. For each area, its evidence points ``Target.core`` (the consistent change points
and roof extent before the fill to the ground and the completion), thinned to at most
``max_points``, are projected into every kept view of the flight (``FlightView``: pose,
the view's own diff mask before the change silhouettes are added, and its judged pixels,
``perception.extract.ViewRecord``). A view votes on a point when the point lies in its
image, at a judged pixel, within ``max_range_m``, not behind the T1 surface (open3d ray
cast: the first T1 hit no nearer than the point less ``visible_tolerance_m``), and not
behind new structure another area found (``extract.Occluder``). The point is
*confirmed* when at least ``min_votes`` views vote on it and at least ``point_support``
of the votes fall in their masks (dilated by ``dilate_px``). The area is kept when at
least ``min_confirmed`` of its voted points are confirmed; an area no view could vote on
(``min_voted`` points with votes) is kept as it is: the check can only refute with
evidence.

The same views also trim a new building's roof (``trim_roof``): the cells at its edge
whose feet -- the terrain under them -- the flight shows as open ground, unchanged, are
facade pixels back-projected in front of the facade, not roof.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose, project_points


@dataclass(frozen=True)
class FlightView:
    """What the confirmation keeps of one processed capture (all at the detection scale):
    the refined ``pose``, ``mask``, ``judged`` and ``consistent`` (the pixels the dense
    check verified against T1 with a partner: unchanged, positively) as ``np.packbits``
    rows of the ``shape`` ``(h, w)`` image (15 kB each at 400 x 300), ``geometric``: the
    mask of the geometric cue alone, before the appearance cue extends it
    (``detect.fuse``; None: not kept), and the ``partners`` ``(P, 3)``: the positions of
    the cameras it was compared with (None: not kept)."""

    view_id: int
    pose: Pose
    mask_bits: np.ndarray
    judged_bits: np.ndarray | None
    shape: tuple[int, int]
    consistent_bits: np.ndarray | None = None
    partners: np.ndarray | None = None
    geometric_bits: np.ndarray | None = None

    @classmethod
    def of(cls, view_id: int, pose: Pose, mask: np.ndarray, judged: np.ndarray | None,
           consistent: np.ndarray | None = None, partners: np.ndarray | None = None,
           geometric: np.ndarray | None = None) -> "FlightView":
        def bits(m):
            return None if m is None else np.packbits(np.asarray(m, bool), axis=1)

        return cls(int(view_id), Pose(np.array(pose.position, float), np.array(pose.rotation, float)),
                   bits(mask), bits(judged), tuple(np.asarray(mask).shape), bits(consistent),
                   None if partners is None else np.asarray(partners, float).reshape(-1, 3), bits(geometric))

    def mask(self) -> np.ndarray:
        return np.unpackbits(self.mask_bits, axis=1, count=self.shape[1]).astype(bool)

    def judged(self) -> np.ndarray | None:
        if self.judged_bits is None:
            return None
        return np.unpackbits(self.judged_bits, axis=1, count=self.shape[1]).astype(bool)

    def geometric(self) -> np.ndarray:
        """The geometric cue's mask (the fused ``mask`` where the capture kept none)."""
        if self.geometric_bits is None:
            return self.mask()
        return np.unpackbits(self.geometric_bits, axis=1, count=self.shape[1]).astype(bool)

    def consistent(self) -> np.ndarray:
        """The pixels verified unchanged (none where the capture kept no such map)."""
        if self.consistent_bits is None:
            return np.zeros(self.shape, bool)
        return np.unpackbits(self.consistent_bits, axis=1, count=self.shape[1]).astype(bool)


@dataclass(frozen=True)
class ConfirmParams:
    """The confirmation's knobs (module docstring)."""

    max_points: int = 300
    max_range_m: float = 400.0
    visible_tolerance_m: float = 1.0
    dilate_px: int = 1
    min_votes: int = 3
    point_support: float = 0.33
    min_confirmed: float = 0.25
    min_voted: int = 10

    @classmethod
    def from_config(cls, config) -> "ConfirmParams":
        """From a ``mission.config.PerceptionConfig`` (``confirm_point_support``,
        ``confirm_min_share``); the other knobs keep their defaults."""
        return cls(point_support=float(config.confirm_point_support), min_confirmed=float(config.confirm_min_share))


@dataclass
class Confirmation:
    """One area's votes: ``voted`` points with at least ``min_votes`` votes, of them
    ``confirmed``; ``views`` that voted on any point; ``share`` = confirmed / voted (1.0
    when nothing could vote); ``kept``."""

    voted: int
    confirmed: int
    views: int
    share: float
    kept: bool

    def as_dict(self) -> dict:
        return {"voted": self.voted, "confirmed": self.confirmed, "views": self.views,
                "share": round(self.share, 4), "kept": self.kept}


def _dilate(mask: np.ndarray, px: int) -> np.ndarray:
    if px <= 0:
        return mask
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)) > 0


def shown_in(fv: FlightView, P: np.ndarray, K: np.ndarray, scene, max_range_m: float, visible_tolerance_m: float,
             judged_only: bool = True, skip=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(idx, u, v)``: the points of ``P (N, 3)`` the capture ``fv`` shows and their
    pixels: in its image, within ``max_range_m``, at a judged pixel (``judged_only`` and
    the capture kept its judged map), and not behind the T1 surface (open3d ray cast on
    ``scene``: the first hit no nearer than the point less ``visible_tolerance_m``).
    ``skip``: a function of the candidate indices giving the ones to leave out before the
    ray cast (e.g. sight lines through a new roof)."""
    import open3d as o3d

    empty = np.zeros(0, np.int64)
    h, w = fv.shape
    C = fv.pose.position
    u, v, z = project_points(P, K, fv.pose)
    dist = np.linalg.norm(P - C, axis=1)
    idx = np.flatnonzero((z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5) & (dist <= max_range_m))
    if len(idx) and skip is not None:
        idx = idx[~skip(idx)]
    if not len(idx):
        return empty, empty, empty
    ui, vi = np.round(u[idx]).astype(int), np.round(v[idx]).astype(int)
    judged = fv.judged() if judged_only else None
    if judged is not None:
        keep = judged[vi, ui]
        idx, ui, vi = idx[keep], ui[keep], vi[keep]
    if not len(idx):
        return empty, empty, empty
    d = (P[idx] - C) / dist[idx, None]
    rays = np.hstack([np.repeat(C[None], len(idx), 0), d]).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    vis = t >= dist[idx] - visible_tolerance_m
    return idx[vis], ui[vis], vi[vis]


def point_votes(points: np.ndarray, views: list[FlightView], K: np.ndarray, scene,
                occluders: list[tuple[int, object]] = (), owner: np.ndarray | None = None,
                params: ConfirmParams = ConfirmParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(votes (N,), hits (N,), area_views (A,))``: per point of ``points (N, 3)``, how
    many of ``views`` vote on it and how many of those votes fall in the view's mask
    (module docstring); per area, how many views voted on any of its points. ``scene``: an open3d
    ``RaycastingScene`` of T1; ``occluders``: ``(area, extract.Occluder)`` of new structure
    the areas found, which hide the points of every other area (``owner (N,)``: the area
    of each point)."""
    P = np.asarray(points, float).reshape(-1, 3)
    votes = np.zeros(len(P), np.int32)
    hits = np.zeros(len(P), np.int32)
    owner = np.zeros(len(P), np.int64) if owner is None else np.asarray(owner, np.int64)
    area_views = np.zeros(int(owner.max()) + 1 if len(owner) else 0, np.int64)
    if not len(P) or not views:
        return votes, hits, area_views
    for fv in views:
        idx, ui, vi = shown_in(fv, P, K, scene, params.max_range_m, params.visible_tolerance_m)
        if not len(idx):
            continue
        vis = np.ones(len(idx), bool)
        for a, o in occluders:
            other = owner[idx] != a
            if other.any():
                vis[other] &= ~o.hides(fv.pose.position, P[idx[other]])
        idx, ui, vi = idx[vis], ui[vis], vi[vis]
        if not len(idx):
            continue
        votes[idx] += 1
        hits[idx] += _dilate(fv.mask(), params.dilate_px)[vi, ui]
        area_views[np.unique(owner[idx])] += 1
    return votes, hits, area_views


def confirm_areas(cores: list[np.ndarray], views: list[FlightView], K: np.ndarray, scene,
                  occluders: list[tuple[int, object]] = (), params: ConfirmParams = ConfirmParams(),
                  seed: int = 0) -> list[Confirmation]:
    """Whether the flight's views confirm each area's evidence ``cores[i] (N_i, 3)``
    (module docstring); one pass over the views for all areas."""
    rng = np.random.default_rng(seed)
    sel = []
    for c in cores:
        c = np.asarray(c, float).reshape(-1, 3)
        if len(c) > params.max_points:
            c = c[rng.choice(len(c), params.max_points, replace=False)]
        sel.append(c)
    owner = np.concatenate([np.full(len(c), i, np.int64) for i, c in enumerate(sel)]) if sel else np.zeros(0, np.int64)
    P = np.concatenate(sel) if sel else np.zeros((0, 3))
    votes, hits, area_views = point_votes(P, views, K, scene, occluders, owner, params)
    out = []
    for i in range(len(sel)):
        m = owner == i
        voted = votes[m] >= params.min_votes
        confirmed = voted & (hits[m] >= params.point_support * votes[m])
        nv, nc = int(voted.sum()), int(confirmed.sum())
        n_views = int(area_views[i]) if i < len(area_views) else 0
        if nv < params.min_voted:
            out.append(Confirmation(nv, nc, n_views, 1.0, True))
        else:
            out.append(Confirmation(nv, nc, n_views, nc / nv, nc / nv >= params.min_confirmed))
    return out


@dataclass(frozen=True)
class RoofTrimParams:
    """The knobs of ``trim_roof`` (its docstring)."""

    cell_m: float = 1.0
    min_height_m: float = 2.5
    roof_band_m: float = 2.0
    foot_m: float = 1.0
    min_votes: int = 3
    foot_support: float = 0.33
    max_share: float = 0.5
    passes: int = 4
    min_cells: int = 20
    judged_only: bool = True
    min_verified: int = 3
    max_range_m: float = 400.0
    visible_tolerance_m: float = 1.0
    dilate_px: int = 1
    partner_sight: bool = True
    geometric_feet: bool = True


@dataclass
class RoofTrim:
    """What ``trim_roof`` did to one area: its roof ``height`` (m), the roof ``cells`` tested,
    the cells with enough votes (``voted``), the ``trimmed`` ones, and ``reverted`` when the
    trim would have taken more than ``max_share`` of the roof (then nothing is trimmed)."""

    height: float
    cells: int
    voted: int
    trimmed: int
    reverted: bool = False
    lo: np.ndarray | None = None
    removed: np.ndarray | None = None
    """``(K, 2)`` plan indices of the trimmed cells (of ``cell_m`` from ``lo``)"""
    cell_m: float = 1.0

    def keeps(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` bool: the ``points (N, 3)`` outside the trimmed cells."""
        P = np.asarray(points, float).reshape(-1, 3)
        if self.removed is None or not len(self.removed) or not len(P):
            return np.ones(len(P), bool)
        ij = np.floor((P[:, :2] - self.lo) / self.cell_m).astype(np.int64)
        R = np.asarray(self.removed, np.int64)
        gone = np.zeros(tuple(R.max(axis=0) + 1), bool)
        gone[R[:, 0], R[:, 1]] = True
        inside = (ij >= 0).all(axis=1) & (ij[:, 0] < gone.shape[0]) & (ij[:, 1] < gone.shape[1])
        out = np.ones(len(P), bool)
        out[inside] = ~gone[ij[inside, 0], ij[inside, 1]]
        return out

    def as_dict(self) -> dict:
        return {"height_m": round(self.height, 2), "cells": self.cells, "voted": self.voted, "trimmed": self.trimmed,
                "area_m2": round(self.trimmed * self.cell_m ** 2, 1), "reverted": self.reverted}


def foot_votes(feet: np.ndarray, roof, views: list[FlightView], K: np.ndarray, scene, occluders: list = (),
               params: RoofTrimParams = RoofTrimParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(votes (N,), hits (N,), verified (N,))`` of the flight's ``views`` on ``feet (N, 3)``, points just
    over the terrain under a new roof (``roof``: ``perception.extract.RoofCells``). A view
    votes on a foot it shows through open air: in its image (at a judged pixel with
    ``judged_only``), within range, in front of T1 (open3d ray cast), its sight line not
    through the roof (``RoofCells.crossed``) nor through other new structure
    (``occluders``: ``extract.Occluder``), and with ``partner_sight`` where one of the
    cameras it was compared with (``FlightView.partners``, when kept) had such a sight line
    too; the vote hits when the view's mask (dilated by ``dilate_px``; with
    ``geometric_feet`` the geometric cue's, ``FlightView.geometric``) holds the foot's
    pixel; ``verified`` counts the votes that miss at a pixel the view's dense check
    verified unchanged against T1 (``FlightView.consistent``).

    Why the geometric cue alone. The fused mask extends a geometric region by the
    appearance cells near it (``detect.fuse``), where the dense check verified nothing. A
    new building's shadow on the ground beside it is such a region: its appearance
    changed, and the dense check rarely verifies dark, low-contrast ground. The shadow's
    feet read masked, and the ghost roof over them stayed (the ghost strips of the
    rehearsal flights lay mostly on their buildings' north-east sides, away from its sun).

    Why the partners. A capture's mask comes from comparing it with its partners through
    T1's depth. Where the new building stands between a partner and the ground beside it,
    that partner shows the building where T1 predicts the ground, and the mask flags the
    ground: a band along the wall on the side away from the partner. A ghost roof point's
    foot in that band reads masked, and the trim kept it (an added building of a 300 m
    scene: the roof cells outside its walls, masked in half their votes).

    Measured, both rules together, on eight replayed flights: 0-46 more roof cells trimmed
    per new building, and the same mean IoU of their 15 added buildings (0.596); the
    extraction's foot check read the same way (``perception.roof_foot_geometric``) is what
    moved the hulls (docs/perception.md)."""
    F = np.asarray(feet, float).reshape(-1, 3)
    votes = np.zeros(len(F), np.int32)
    hits = np.zeros(len(F), np.int32)
    verified = np.zeros(len(F), np.int32)

    def unhidden(C, X):  # the sight lines from C to X no other area's new structure hides
        ok = np.ones(len(X), bool)
        for o in occluders:
            ok &= ~o.hides(C, X)
        return ok

    for fv in views:
        C = fv.pose.position
        if C[2] <= roof.height:
            continue
        idx, ui, vi = shown_in(fv, F, K, scene, params.max_range_m, params.visible_tolerance_m, params.judged_only,
                               skip=lambda i, C=C: roof.crossed(C, F[i]))
        if not len(idx):
            continue
        vis = unhidden(C, F[idx])
        if params.partner_sight and fv.partners is not None and len(fv.partners):
            vis &= np.any([~roof.crossed(Cp, F[idx]) & unhidden(Cp, F[idx]) for Cp in fv.partners], axis=0)
        idx, ui, vi = idx[vis], ui[vis], vi[vis]
        m = _dilate(fv.geometric() if params.geometric_feet else fv.mask(), params.dilate_px)[vi, ui]
        votes[idx] += 1
        hits[idx] += m
        verified[idx] += ~m & fv.consistent()[vi, ui]
    return votes, hits, verified


def trim_roof(points: np.ndarray, ground, views: list[FlightView], K: np.ndarray, scene, occluders: list = (),
              params: RoofTrimParams = RoofTrimParams()) -> RoofTrim | None:
    """The cells of a new building's roof that the whole flight shows to be open ground
    (not in the paper; a flight-wide ``perception.extract.refuted_feet``).

    Why. A new roof's extent comes from mask pixels back-projected onto its plane
    (``extract.roof_plane_points``). The facade's pixels, seen from one side, land in front
    of the facade; the foot check of the extraction refutes them with the recent views, but
    where those views show a point's foot in pixels no partner reaches (not judged), it
    survives, and later views from other sides never look at it again (measured on the
    demo's added building: the hull ran 8.7 m past its west wall).

    What. ``points (N, 3)``, the area's points (a roof filled to the ground), in plan cells of
    ``cell_m``; a cell's top is its highest point; the roof ``height`` is the median top of
    the cells at least ``min_height_m`` over the terrain (``ground``:
    ``extract.GroundModel``), and the roof cells are those within ``roof_band_m`` of it. Each
    roof cell's foot (its centre ``foot_m`` over the terrain) gets the flight's votes
    (``foot_votes``). A roof cell is refuted when at least ``min_votes`` views vote on its
    foot, fewer than ``foot_support`` of them mask it, and at least ``min_verified`` of the
    unmasked ones verified it unchanged (their dense check matched T1 there with a
    partner). A real roof's foot is hidden from every view under the roof (the lines
    through the roof do not vote), and one at its edge shows the new facade's base: masked,
    or where the masks miss the building, at least not matching T1's ground; a ghost's foot
    is open ground, unmasked and verified. Only refuted cells connected (4-neighbours) to
    the outside of the roof through refuted cells are trimmed, in ``passes`` rounds (a
    trimmed band no longer hides the feet behind it): the trim peels an edge, it does not
    punch holes. More than ``max_share`` of the roof trimmed reverts it all (the flight
    confirmation's job, not the trim's). None: fewer than ``min_cells`` roof cells.

    Measured (eight flights' frames replayed, 14 added buildings, docs/perception.md): mean
    IoU 0.604 -> 0.626, the worst change -0.014; without ``min_verified`` the rule took the
    edge off a low new building the masks covered in part (0.71 -> 0.38).
    """
    from scipy import ndimage

    from perception.extract import RoofCells

    P = np.asarray(points, float).reshape(-1, 3)
    if len(P) < params.min_cells:
        return None
    c = params.cell_m
    lo = np.floor(P[:, :2].min(axis=0) / c) * c - c  # cells on the world's grid
    ij = np.floor((P[:, :2] - lo) / c).astype(np.int64)
    shape = tuple(ij.max(axis=0) + 2)
    top = np.full(shape, -np.inf)
    np.maximum.at(top, (ij[:, 0], ij[:, 1]), P[:, 2])
    cells = np.argwhere(np.isfinite(top))
    centres = lo + (cells + 0.5) * c
    terrain = ground.height(centres)
    tops = top[cells[:, 0], cells[:, 1]]
    raised = tops - terrain >= params.min_height_m
    if raised.sum() < params.min_cells:
        return None
    height = float(np.median(tops[raised]))
    is_roof = raised & (tops >= height - params.roof_band_m)
    roof_ij, roof_xy = cells[is_roof], centres[is_roof]
    feet = np.column_stack([roof_xy, terrain[is_roof] + params.foot_m])
    n_roof = len(roof_ij)
    alive = np.ones(n_roof, bool)
    voted_any = np.zeros(n_roof, bool)
    for _ in range(params.passes):
        live = np.flatnonzero(alive)
        if len(live) < params.min_cells:
            break
        roof = RoofCells(np.column_stack([roof_xy[live], np.full(len(live), height)]), c, height, on_grid=True)
        votes, hits, verified = foot_votes(feet[live], roof, views, K, scene, occluders, params)
        voted = votes >= params.min_votes
        voted_any[live] |= voted
        refuted = voted & (hits < params.foot_support * votes) & (verified >= params.min_verified)
        # refuted cells reachable from outside the roof through refuted cells: the open
        # (not standing roof) region that holds the padded grid's corner
        standing = np.zeros((shape[0] + 2, shape[1] + 2), bool)
        standing[roof_ij[live[~refuted], 0] + 1, roof_ij[live[~refuted], 1] + 1] = True
        labels, _ = ndimage.label(~standing)
        peel = refuted & (labels[roof_ij[live, 0] + 1, roof_ij[live, 1] + 1] == labels[0, 0])
        if not peel.any():
            break
        alive[live[peel]] = False
    gone = roof_ij[~alive]
    if len(gone) > params.max_share * n_roof:
        return RoofTrim(height, n_roof, int(voted_any.sum()), 0, True, lo, np.zeros((0, 2), np.int64), c)
    return RoofTrim(height, n_roof, int(voted_any.sum()), int(len(gone)), False, lo, gone, c)
