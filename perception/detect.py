"""Image change detection (paper Sec. 5 and Algorithm 1 line 8, ``D_j <- Match(I_j^T1, I_j^T2)``).

Two cues, fused:

- ``appearance_mask``: the paper's I_diff. Local features on the T1 render (at the refined
  pose) and on the T2 capture, ratio test, then verification by the known geometry: both
  images are taken from the same pose, so a right match lies within ``tol_px`` of its
  keypoint. Image cells holding enough T2 keypoints of which almost none found a verified
  T1 match are candidate change. Cells with few keypoints (uniform roofs, water) abstain,
  and T1 labels mark water / vehicles / boats / sky as 'don't care'.
- ``geometry_mask``: from ``perception.geometry.photo_consistency`` votes (dense) and the
  ray-range classified triangulated points (sparse), cleaned by morphology.
- ``fuse``: geometry first; appearance only extends a geometric region into its
  neighbourhood (the notes: appearance alone reaches F1 0.0-0.4 across time, shadows
  and baked light differ).

All masks are ``(h, w) bool`` at the detection scale unless said otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np

from perception.features import Features
from perception.geometry import DONT_CARE_LABELS


def dont_care_mask(label: np.ndarray) -> np.ndarray:
    """``(h, w) bool``: sky (-1), water, vehicles, boats in the T1 label render."""
    return (label < 0) | np.isin(label, DONT_CARE_LABELS)


def appearance_mask(t2: Features, t1: Features, matches: np.ndarray, shape: tuple[int, int], scale: float,
                    cell_px: int = 32, tol_px: float = 6.0, min_keypoints: int = 8, max_match_fraction: float = 0.1) -> np.ndarray:
    """I_diff on a grid of ``cell_px`` (full-resolution pixels) cells, returned at
    ``shape`` (detection scale). ``matches (M, 2)`` index T2 features, T1 features."""
    H, W = t2.image_shape
    ny, nx = int(np.ceil(H / cell_px)), int(np.ceil(W / cell_px))
    kp = t2.keypoints
    cell = (np.clip(kp[:, 1] // cell_px, 0, ny - 1) * nx + np.clip(kp[:, 0] // cell_px, 0, nx - 1)).astype(np.int64)
    total = np.bincount(cell, minlength=nx * ny)
    ok = np.zeros(len(kp), bool)
    if len(matches):
        d = np.linalg.norm(t2.keypoints[matches[:, 0]] - t1.keypoints[matches[:, 1]], axis=1)
        ok[matches[d < tol_px, 0]] = True
    good = np.bincount(cell[ok], minlength=nx * ny)
    changed = (total >= min_keypoints) & (good <= max_match_fraction * total)
    grid = changed.reshape(ny, nx).astype(np.uint8)
    big = cv2.resize(grid, (nx * cell_px, ny * cell_px), interpolation=cv2.INTER_NEAREST)[:H, :W]
    return cv2.resize(big, (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0


def splat(uv: np.ndarray, shape: tuple[int, int], radius: int) -> np.ndarray:
    """``(h, w) bool`` discs of ``radius`` px around pixels ``uv (N, 2)``."""
    m = np.zeros(shape, np.uint8)
    if len(uv):
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, shape[1] - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, shape[0] - 1)
        m[v, u] = 1
        if radius > 0:
            m = cv2.dilate(m, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1)))
    return m > 0


def fill_holes(mask: np.ndarray) -> np.ndarray:
    """Fill regions of ``mask`` enclosed by it (flood fill from the border)."""
    m = mask.astype(np.uint8)
    h, w = m.shape
    pad = np.zeros((h + 2, w + 2), np.uint8)
    pad[1:-1, 1:-1] = m
    ff = pad.copy()
    cv2.floodFill(ff, np.zeros((h + 4, w + 4), np.uint8), (0, 0), 1)
    holes = ff[1:-1, 1:-1] == 0
    return mask | holes


def remove_small(mask: np.ndarray, min_area: int) -> np.ndarray:
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(n, bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area
    return keep[lab]


def receded_regions(mask: np.ndarray, uv_front: np.ndarray, uv_behind: np.ndarray, min_points: int = 5,
                    max_front: float = 0.2) -> np.ndarray:
    """``(h, w) bool``: the connected components (8-connected) of ``mask`` where what changed
    lies behind T1 (not in the paper). ``uv_front (N, 2)`` / ``uv_behind (M, 2)``: the pixels
    of the view's triangulated changed points in front of T1 (new structure) and behind it
    (``ViewRecord.t2_sign``). A component is receded when at least ``min_points`` of its
    points lie behind T1 and at most ``max_front`` of them in front: a removal or an
    excavation, where what stood is gone and nothing new stands.

    Why. A new roof takes its extent from the mask pixels back-projected onto its plane
    (``extract.roof_plane_points``). A pit or a removal within the reach of the roof puts its
    pixels on that plane too, beside the building, and the feet of those points are
    changed ground, so neither the foot check nor the flight's trim can refute them
    (``tests/test_perception_extract.py``: a 26 m pit 5 m from a new building). Measured
    on eight replayed flights, it changed no hull: their pits and removals stood apart from
    the new roofs, or their regions joined the building's (docs/perception.md)."""
    h, w = mask.shape
    out = np.zeros((h, w), bool)
    if not mask.any() or len(uv_behind) < min_points:
        return out
    n, lab = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)

    def count(uv):
        uv = np.asarray(uv, float).reshape(-1, 2)
        ok = np.isfinite(uv).all(axis=1)
        u, v = np.round(uv[ok, 0]).astype(np.int64), np.round(uv[ok, 1]).astype(np.int64)
        ok = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        return np.bincount(lab[v[ok], u[ok]], minlength=n)

    behind, front = count(uv_behind), count(uv_front)
    receded = (behind >= min_points) & (front <= max_front * (front + behind))
    receded[0] = False  # the background
    return receded[lab]


def stereo_mask(pairs: list[tuple[np.ndarray, np.ndarray]], threshold_m: float, sigma_px: float,
                dont_care: np.ndarray, min_area_px: int = 60, behind: bool = False) -> np.ndarray:
    """Change pixels of the dense stereo cue: ``pairs`` of ``(diff, resolution)`` per
    partner (``perception.geometry.stereo_range_compare``). A pixel is changed when every
    partner with a stereo range there differs from T1 by more than ``threshold_m`` and
    ``sigma_px`` pixels of disparity, all the same way: in front of T1 (new structure), and
    with ``behind`` also behind it. An opening drops the rims SGM fattens around tree
    crowns and edges, holes are filled, components under ``min_area_px`` go, and so does
    ``dont_care``. Why not 'behind' by default: SGM gives the pixels of i that j cannot
    see (beside a tall building, on the side away from j) the depth of what lies behind
    them, which reads 'removed' (measured on the demo flight's frames: two false
    'removed' hulls, 980 and 30 840 m^3); a removed building's T1 roof and the bared
    ground keep their texture, and the NCC check sees them."""
    shape = pairs[0][0].shape
    n_front = np.zeros(shape, np.int16)
    n_behind = np.zeros(shape, np.int16)
    have = np.zeros(shape, np.int16)
    for diff, res in pairs:
        ok = np.isfinite(diff)
        tol = np.maximum(threshold_m, sigma_px * np.where(ok, res, np.inf))
        d = np.where(ok, diff, 0.0)
        have += ok
        n_front += ok & (d > tol)
        n_behind += ok & (d < -tol)
    changed = (have > 0) & ((n_front == have) | (behind & (n_behind == have))) & ~dont_care
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    changed = cv2.morphologyEx(changed.astype(np.uint8), cv2.MORPH_OPEN, k) > 0
    # holes inside a changed region: where the new roof stands less than the threshold
    # above T1's tree crowns, as the geometric mask fills its own
    return remove_small(fill_holes(changed), min_area_px)


def dense_verdicts(ncc_votes: list[np.ndarray], shape: tuple[int, int],
                   ncc_threshold: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(voted, consistent, inconsistent)``, each ``(h, w) bool``, from per-partner NCC
    images (NaN = no vote): a pixel some partner voted on is consistent with T1 when the
    best vote reaches ``ncc_threshold``, inconsistent when every vote falls short."""
    if not ncc_votes:
        none = np.zeros(shape, bool)
        return none, none.copy(), none.copy()
    stack = np.stack(ncc_votes)
    finite = np.isfinite(stack)
    voted = finite.any(axis=0)
    consistent = np.max(np.where(finite, stack, -np.inf), axis=0) >= ncc_threshold
    return voted, consistent, voted & ~consistent


def geometry_mask(ncc_votes: list[np.ndarray], shape: tuple[int, int], ncc_threshold: float, dont_care: np.ndarray,
                  changed_uv: np.ndarray | None = None, unchanged_uv: np.ndarray | None = None,
                  min_area_px: int = 60) -> tuple[np.ndarray, dict]:
    """Fused geometric mask from per-partner NCC images (NaN = no vote) and sparse points.

    A pixel is inconsistent with T1 when every partner with a vote disagrees (max NCC
    below ``ncc_threshold``). Morphology: opening removes speckle, closing and hole
    filling bridge textureless interiors; components under ``min_area_px`` are dropped.
    Sparse changed points (``changed_uv``, detection-scale pixels) add small discs."""
    h, w = shape
    voted, _, inconsistent = dense_verdicts(ncc_votes, shape, ncc_threshold)
    k3 = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    m = cv2.morphologyEx(inconsistent.astype(np.uint8), cv2.MORPH_OPEN, k3)
    if changed_uv is not None and len(changed_uv):
        m |= splat(changed_uv, shape, max(2, int(round(0.006 * w)))).astype(np.uint8)
    m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (11, 11)))
    m = fill_holes(m > 0) & ~dont_care
    m = remove_small(m, min_area_px)
    return m, {"voted_fraction": float(voted.mean()), "inconsistent_fraction": float(inconsistent.mean())}


def fuse(geometry: np.ndarray, appearance: np.ndarray, dont_care: np.ndarray, reach_px: int = 15,
         consistent: np.ndarray | None = None) -> np.ndarray:
    """Geometry first: the fused mask is the geometric one plus appearance cells within
    ``reach_px`` of it (appearance extends, never starts, a change region). ``consistent``
    ``(h, w) bool``: pixels the dense check verified (two T2 captures agree through T1's
    depth); the appearance cue never overrules them (its cells are coarse and the T1
    render's light differs, so a cell next to a change would spill onto unchanged
    neighbours: measured on the roof of an unchanged building beside an added one)."""
    if not appearance.any() or not geometry.any():
        return geometry & ~dont_care
    near = cv2.dilate(geometry.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * reach_px + 1,) * 2)) > 0
    extend = appearance & near
    if consistent is not None:
        extend &= ~consistent
        extend = cv2.morphologyEx(extend.astype(np.uint8), cv2.MORPH_OPEN, np.ones((5, 5), np.uint8)) > 0
    return (geometry | extend) & ~dont_care


GREEN_MIN_EXG = 0.04  # T1 foliage is at least this green (the reconstruction's: 0.4-0.55)
GREY_MAX_EXG = 0.06  # a capture pixel this little green is no foliage (grey roofs 0.01-0.03)


def excess_green(rgb: np.ndarray, window: int = 5) -> np.ndarray:
    """``(h, w) float32``: the excess-green index ``2g - r - b`` of the chromaticities
    (``r = R / (R + G + B)``; Woebbecke et al. 1995), box-filtered over ``window`` pixels:
    about 0 on grey (0.01-0.03 with a blue or green cast), negative on red, 0.1-0.25 on
    the rehearsal world's foliage in sun or shade (its 10th percentile over captures: 0.11-0.15),
    0.5 on the reconstruction's."""
    f = np.asarray(rgb, np.float32) + 1.0
    s = f.sum(axis=2)
    exg = (2.0 * f[..., 1] - f[..., 0] - f[..., 2]) / s
    return cv2.blur(exg, (window, window)) if window > 1 else exg


def vegetation_replaced(capture_rgb: np.ndarray, t1_rgb: np.ndarray, t1_label: np.ndarray, vegetation_label: int,
                        green_min: float = GREEN_MIN_EXG, grey_max: float = GREY_MAX_EXG, open_px: int = 3,
                        inconsistent: np.ndarray | None = None, capture_exg: np.ndarray | None = None) -> np.ndarray:
    """``(h, w) bool``: the pixels where the T1 render shows vegetation (``t1_label`` is
    ``vegetation_label`` and its colour is green: excess green >= ``green_min``) and the
    capture shows something that is not (<= ``grey_max``, between a grey roof's and foliage's), opened by ``open_px`` (specks
    go). Not a change on its own -- trees are cut, shed their leaves and sway -- but where a
    new roof's triangulated points stand, the roof may reach over it
    (``perception.extract.roof_plane_points``). ``inconsistent (h, w) bool``: the pixels the
    dense check found inconsistent with T1 are left out -- a roof as tall as the trees it
    replaced sits where their canopy was (consistent, or no vote on a weak texture), while
    the cleared ground beside it lies metres under it (inconsistent: the masks' business,
    and not a roof). Arrays ``(h, w, 3)`` RGB, same size; ``capture_exg``: the capture's
    ``excess_green``, when the caller has it already."""
    veg = np.asarray(t1_label) == vegetation_label
    if not veg.any():
        return np.zeros(veg.shape, bool)
    if capture_exg is None:
        capture_exg = excess_green(capture_rgb)
    out = veg & (excess_green(t1_rgb) >= green_min) & (capture_exg <= grey_max)
    if inconsistent is not None:
        out &= ~np.asarray(inconsistent, bool)
    if open_px > 1 and out.any():
        out = cv2.morphologyEx(out.astype(np.uint8), cv2.MORPH_OPEN, np.ones((open_px, open_px), np.uint8)) > 0
    return out


def hull_silhouettes(hulls: list[np.ndarray], K: np.ndarray, position: np.ndarray, rotation: np.ndarray,
                     shape: tuple[int, int]) -> np.ndarray:
    """``(h, w) bool`` image of the convex 3D bodies spanned by each ``(N, 3)`` point set:
    under a pinhole the silhouette of a convex body is the 2D convex hull of its projected
    points (bodies reaching behind the camera are skipped)."""
    m = np.zeros(shape, np.uint8)
    for pts in hulls:
        pc = (np.asarray(pts) - position) @ rotation
        if len(pc) < 3 or np.any(pc[:, 2] <= 0.5):
            continue
        uv = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + K[:2, 2]
        if np.all(uv[:, 0] < 0) or np.all(uv[:, 1] < 0) or np.all(uv[:, 0] >= shape[1]) or np.all(uv[:, 1] >= shape[0]):
            continue
        hull = cv2.convexHull(np.round(uv).astype(np.int32))
        cv2.fillConvexPoly(m, hull, 1)
    return m > 0
