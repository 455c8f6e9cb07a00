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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from perception.geometry import Pose, project_points


@dataclass(frozen=True)
class FlightView:
    """What the confirmation keeps of one processed capture (all at the detection scale):
    the refined ``pose``, ``mask`` and ``judged`` as ``np.packbits`` rows of the ``shape``
    ``(h, w)`` image (15 kB each at 400 x 300)."""

    view_id: int
    pose: Pose
    mask_bits: np.ndarray
    judged_bits: np.ndarray | None
    shape: tuple[int, int]

    @classmethod
    def of(cls, view_id: int, pose: Pose, mask: np.ndarray, judged: np.ndarray | None) -> "FlightView":
        return cls(int(view_id), Pose(np.array(pose.position, float), np.array(pose.rotation, float)),
                   np.packbits(np.asarray(mask, bool), axis=1),
                   None if judged is None else np.packbits(np.asarray(judged, bool), axis=1),
                   tuple(np.asarray(mask).shape))

    def mask(self) -> np.ndarray:
        return np.unpackbits(self.mask_bits, axis=1, count=self.shape[1]).astype(bool)

    def judged(self) -> np.ndarray | None:
        if self.judged_bits is None:
            return None
        return np.unpackbits(self.judged_bits, axis=1, count=self.shape[1]).astype(bool)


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


def point_votes(points: np.ndarray, views: list[FlightView], K: np.ndarray, scene,
                occluders: list[tuple[int, object]] = (), owner: np.ndarray | None = None,
                params: ConfirmParams = ConfirmParams()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(votes (N,), hits (N,), area_views (A,))``: per point of ``points (N, 3)``, how
    many of ``views`` vote on it and how many of those votes fall in the view's mask
    (module docstring); per area, how many views voted on any of its points. ``scene``: an open3d
    ``RaycastingScene`` of T1; ``occluders``: ``(area, extract.Occluder)`` of new structure
    the areas found, which hide the points of every other area (``owner (N,)``: the area
    of each point)."""
    import open3d as o3d

    P = np.asarray(points, float).reshape(-1, 3)
    votes = np.zeros(len(P), np.int32)
    hits = np.zeros(len(P), np.int32)
    owner = np.zeros(len(P), np.int64) if owner is None else np.asarray(owner, np.int64)
    area_views = np.zeros(int(owner.max()) + 1 if len(owner) else 0, np.int64)
    if not len(P) or not views:
        return votes, hits, area_views
    for fv in views:
        h, w = fv.shape
        u, v, z = project_points(P, K, fv.pose)
        dist = np.linalg.norm(P - fv.pose.position, axis=1)
        ok = (z > 0) & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5) & (dist <= params.max_range_m)
        if not ok.any():
            continue
        idx = np.flatnonzero(ok)
        ui, vi = np.round(u[idx]).astype(int), np.round(v[idx]).astype(int)
        judged = fv.judged()
        if judged is not None:
            keep = judged[vi, ui]
            idx, ui, vi = idx[keep], ui[keep], vi[keep]
        if not len(idx):
            continue
        d = (P[idx] - fv.pose.position) / dist[idx, None]
        rays = np.hstack([np.repeat(fv.pose.position[None], len(idx), 0), d]).astype(np.float32)
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        vis = t >= dist[idx] - params.visible_tolerance_m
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
