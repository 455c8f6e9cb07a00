"""A new roof's extent, grown by the whole flight's votes at the end of the flight (not in the paper).

Why. A new building's roof extent comes from the masks of the latest eight captures
(``perception.extract.roof_plane_points``): the pixels of each mask back-projected onto the
roof's plane. A building at the site's corner or edge, or one the path passed on one side,
is seen in few of those windows, and its extent stops where they stopped. Measured on a
300 m scene's corner building (blocks 38's ``c06``): the flight's captures, taken together,
mask its roof in 67 % of the votes (median, cells more than 3 m inside its walls), 50 %
near its walls, 29 % in the 3 m outside them and 9 % further out. Its reported hull held
592 of its 852 m² (IoU 0.655).

What. ``roof_votes``: the captures (``perception.confirm.FlightView``) vote on plan cells
at the roof's height. A capture votes on a cell it shows (in its image, within range) in
open air, ``clearance_m`` or more in front of T1 along its sight line (so not on a T1 roof of
that height; an open3d ray cast), its sight line not through other new structure. The vote
hits where its mask holds the cell's pixel. ``grow_roof``: the cells connected to the
current roof (the seed, its footprint's plan) whose share of hits is at least ``fraction``
of the seed cells' median share, with ``min_votes`` votes or more, within ``reach_m`` of
the seed, join the roof. The threshold is relative: masks cover one roof in 60 % of the
votes and another in 25 % (a roof that looks like what stood there), and their surroundings
in proportion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoofGrowthParams:
    """The knobs of ``grow_roof`` (the module's docstring)."""

    cell_m: float = 1.0
    reach_m: float = 10.0
    fraction: float = 0.7
    min_votes: int = 5
    clearance_m: float = 2.5
    max_range_m: float = 400.0
    below_top_m: float = 0.3
    other_margin_m: float = 2.0


@dataclass(frozen=True)
class RoofGrowth:
    """``cells (N, 2)``: the plan cell centres of the grown roof (seed and new); ``added``
    how many are new; ``threshold`` the share a cell needed; ``seed_share`` the seed's
    median share."""

    cells: np.ndarray
    added: int
    threshold: float
    seed_share: float

    def as_dict(self, cell_m: float) -> dict:
        return {"cells_added": int(self.added), "area_added_m2": round(self.added * cell_m**2, 1),
                "threshold": round(self.threshold, 3), "seed_share": round(self.seed_share, 3)}


def roof_votes(points: np.ndarray, views: list, K: np.ndarray, scene, occluders: list = (),
               params: RoofGrowthParams = RoofGrowthParams()) -> tuple[np.ndarray, np.ndarray]:
    """``(votes (N,), hits (N,))`` of the flight's ``views`` on roof ``points (N, 3)`` (the
    module's docstring): ``scene`` an open3d ``RaycastingScene`` of T1, ``occluders``
    (``extract.Occluder``) the other areas' new structure."""
    from perception.confirm import shown_in

    P = np.asarray(points, float).reshape(-1, 3)
    votes = np.zeros(len(P), np.int32)
    hits = np.zeros(len(P), np.int32)
    for fv in views:
        C = fv.pose.position
        # T1 at least clearance_m behind the point: a negative tolerance of shown_in
        idx, ui, vi = shown_in(fv, P, K, scene, params.max_range_m, -params.clearance_m, judged_only=False)
        if not len(idx):
            continue
        vis = np.ones(len(idx), bool)
        for o in occluders:
            vis &= ~o.hides(C, P[idx])
        idx, ui, vi = idx[vis], ui[vis], vi[vis]
        votes[idx] += 1
        hits[idx] += fv.mask()[vi, ui]
    return votes, hits


def grow_roof(seed_plan: np.ndarray, height: float, views: list, K: np.ndarray, scene, occluders: list = (),
              params: RoofGrowthParams = RoofGrowthParams(), others: list = ()) -> RoofGrowth | None:
    """The roof over the plan polygon ``seed_plan (M, 2)`` at ``height``, grown by the
    flight's votes (the module's docstring), or None where the seed has no cell with
    ``min_votes`` votes. ``others``: the plan polygons (``(K, 2)`` each) of the other change
    areas, which the roof does not grow into (a pit beside a new building is masked too)."""
    import shapely
    import shapely.geometry as sg
    from scipy.ndimage import label

    plan = sg.Polygon(np.asarray(seed_plan, float))
    if not plan.is_valid or plan.area <= 0:
        return None
    c = params.cell_m
    lo = np.floor((np.array(plan.bounds[:2]) - params.reach_m) / c) * c
    hi = np.ceil((np.array(plan.bounds[2:]) + params.reach_m) / c) * c
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0], c) + c / 2, np.arange(lo[1], hi[1], c) + c / 2, indexing="ij")
    xy = np.c_[gx.ravel(), gy.ravel()]
    inside = shapely.contains_xy(plan, xy[:, 0], xy[:, 1])
    near = inside | (shapely.distance(plan, shapely.points(xy)) <= params.reach_m)
    for o in others:
        poly = sg.Polygon(np.asarray(o, float))
        if poly.is_valid and poly.area > 0:
            near &= inside | ~shapely.contains_xy(poly.buffer(params.other_margin_m), xy[:, 0], xy[:, 1])
    votes = np.zeros(len(xy), np.int32)
    hits = np.zeros(len(xy), np.int32)
    X = np.c_[xy[near], np.full(int(near.sum()), height - params.below_top_m)]
    votes[near], hits[near] = roof_votes(X, views, K, scene, occluders, params)
    judged = votes >= params.min_votes
    share = np.where(judged, hits / np.maximum(votes, 1), 0.0)
    if not (inside & judged).any():
        return None
    seed_share = float(np.median(share[inside & judged]))
    threshold = params.fraction * seed_share
    ok = (near & judged & (share >= threshold)).reshape(gx.shape)
    lab, _ = label(ok | inside.reshape(gx.shape))
    keep = np.isin(lab, np.unique(lab[inside.reshape(gx.shape)])) & (ok | inside.reshape(gx.shape))
    keep = keep.ravel() & near
    return RoofGrowth(xy[keep], int((keep & ~inside).sum()), threshold, seed_share)
