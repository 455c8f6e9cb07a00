"""The geometric change cue: T2-T2 two-view geometry against the T1 mesh (what the paper
left unused in Sec. 5: the drone's own pose for every image).

1. ``relative_pose``: essential matrix with MAGSAC (``cv2.USAC_MAGSAC``) between two T2
   captures of the same flight, ``x2 ~ K (R x1 + t)``, ``|t| = 1``.
2. ``triangulate``: linear triangulation in the first camera's frame (baseline 1), with
   reprojection and parallax filters.
3. ``align_to_mesh``: a robust *scaled* point-to-plane ICP of the triangulated points onto
   T1, ``p_world = s R p_local + t`` (7 parameters), minimising

       sum_i rho(n_i . (S(p_i) - q_i)) / sigma_p^2  +  sum_k |S(c_k) - g_k|^2 / sigma_g^2

   (``q_i, n_i`` closest T1 point and its normal; ``rho`` Tukey's biweight with an
   annealed scale; ``c_k`` camera centres, ``g_k`` their GNSS positions, ``sigma_g`` the
   weak 1 m prior). The result also corrects the reported camera poses.
4. ``ray_range_compare``: along each viewing ray, range to the T2 point against range to
   T1: T2 in front of T1 -> added / raised; T1 in front of the T2 point -> removed.
5. ``photo_consistency``: the dense check where features are sparse: warp one T2 capture
   into another through the T1 depth (refined poses); where T1's geometry is right the
   two T2 images agree (same light), where it changed they do not (NCC), textureless
   windows abstain.

Frames: ENU world; cameras OpenCV with ``rotation`` = cam2world (``planning.view``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from planning.config import LABEL_ID

DONT_CARE_LABELS = (LABEL_ID["water"], LABEL_ID["vehicle"], LABEL_ID["boat"])


@dataclass
class Pose:
    """``position (3,)`` ENU camera centre, ``rotation (3, 3)`` cam2world."""

    position: np.ndarray
    rotation: np.ndarray

    def world2cam(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points) - self.position) @ self.rotation


@dataclass
class Similarity:
    """``p_world = s R p + t``."""

    s: float
    R: np.ndarray
    t: np.ndarray

    def apply(self, p: np.ndarray) -> np.ndarray:
        return self.s * np.asarray(p) @ self.R.T + self.t


@dataclass
class TwoView:
    """A triangulated T2-T2 pair. ``points (N, 3)`` world (after alignment), ``uv1, uv2 (N, 2)``
    their pixels in the two captures, ``poses`` the refined poses of both captures,
    ``aligned`` whether the T1 alignment was accepted, ``stats`` figures."""

    points: np.ndarray
    uv1: np.ndarray
    uv2: np.ndarray
    poses: tuple[Pose, Pose]
    aligned: bool
    stats: dict = field(default_factory=dict)


def relative_pose(x1: np.ndarray, x2: np.ndarray, K: np.ndarray, threshold_px: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(R (3, 3), t (3,) unit, inliers (N,) bool)`` with ``x_cam2 = R x_cam1 + t`` from
    pixel correspondences ``x1, x2 (N, 2)`` (MAGSAC essential matrix + cheirality)."""
    n = len(x1)
    if n < 8:
        raise ValueError(f"relative pose needs >= 8 matches, got {n}")
    E, mask = cv2.findEssentialMat(x1, x2, K, method=cv2.USAC_MAGSAC, prob=0.999, threshold=threshold_px)
    if E is None or E.shape != (3, 3):
        raise ValueError("no essential matrix found")
    inl = mask.ravel().astype(bool)
    _, R, t, m2 = cv2.recoverPose(E, x1, x2, K, mask=mask.copy())
    inl &= m2.ravel() > 0
    return R, t.ravel() / max(np.linalg.norm(t), 1e-12), inl


def triangulate(x1: np.ndarray, x2: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                max_reproj_px: float = 2.0, min_parallax_deg: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Points ``(N, 3)`` in camera-1 coordinates and a keep mask ``(N,)`` (in front of both
    cameras, reprojection below ``max_reproj_px``, parallax above ``min_parallax_deg``)."""
    P1 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = K @ np.hstack([R, t.reshape(3, 1)])
    X = cv2.triangulatePoints(P1, P2, x1.T.astype(np.float64), x2.T.astype(np.float64))
    X = (X[:3] / X[3]).T
    X2 = X @ R.T + t
    ok = (X[:, 2] > 0) & (X2[:, 2] > 0)
    p1 = X @ K.T
    p2 = X2 @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = np.linalg.norm(p1[:, :2] / p1[:, 2:3] - x1, axis=1)
        e2 = np.linalg.norm(p2[:, :2] / p2[:, 2:3] - x2, axis=1)
        c2 = -R.T @ t
        a = X / np.linalg.norm(X, axis=1, keepdims=True)
        b = X - c2
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        par = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", a, b), -1, 1)))
    ok &= (e1 < max_reproj_px) & (e2 < max_reproj_px) & (par > min_parallax_deg)
    ok &= np.isfinite(X).all(axis=1)
    return X, ok


def _skew(a: np.ndarray) -> np.ndarray:
    """``(N, 3, 3)`` cross-product matrices."""
    z = np.zeros(len(a))
    return np.stack([np.stack([z, -a[:, 2], a[:, 1]], -1), np.stack([a[:, 2], z, -a[:, 0]], -1),
                     np.stack([-a[:, 1], a[:, 0], z], -1)], axis=1)


def closest_on_mesh(scene, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closest T1 points ``(N, 3)``, their face normals ``(N, 3)`` and face ids ``(N,)``."""
    import open3d as o3d

    res = scene.compute_closest_points(o3d.core.Tensor(np.ascontiguousarray(points, np.float32)))
    return (res["points"].numpy().astype(np.float64), res["primitive_normals"].numpy().astype(np.float64),
            res["primitive_ids"].numpy().astype(np.int64))


def ray_correspondences(scene, centre: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each point, the first T1 surface point on the ray from ``centre`` through it:
    ``(q (N, 3), normal (N, 3), hit (N,) bool)``. Along-ray correspondences stay right
    under large depth errors (a closest point may lie on a back face or a far wall)."""
    import open3d as o3d

    d = points - centre
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    rays = np.concatenate([np.broadcast_to(centre, d.shape), d], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    q = centre + d * np.where(hit, t, 0.0)[:, None]
    n = ans["primitive_normals"].numpy().astype(np.float64)
    return q, n, hit


def fit_residuals(scene, S: Similarity, local_points: np.ndarray,
                  local_centres: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(dist (N,), ahead (N,))`` of the points ``S`` places: ``dist`` the point-to-plane
    distance to T1's first surface on the ray from the first camera (inf: no hit), ``ahead``
    how far the point lies in front of that surface along the ray (m; negative: behind it;
    NaN: no hit)."""
    C = S.apply(local_centres[:1])[0]
    p = S.apply(local_points)
    q, nrm, hit = ray_correspondences(scene, C, p)
    dist = np.where(hit, np.abs(np.einsum("ij,ij->i", nrm, p - q)), np.inf)
    ahead = np.where(hit, np.linalg.norm(q - C, axis=1) - np.linalg.norm(p - C, axis=1), np.nan)
    return dist, ahead


def one_sided_share(dist: np.ndarray, ahead: np.ndarray, fit_m: float, off_m: float, near_counts: bool = True) -> float:
    """Of the points off T1 (``dist >= fit_m``, with a T1 surface on their ray), the share
    that lies more than ``off_m`` on the side most of them lie on (in front of T1: new
    structure; behind: structure gone). Change leaves a pair's points off T1 on one side; a
    wrong alignment scatters them on both, and near it. ``near_counts=False``: of the points
    clearly off T1 only (more than ``off_m`` in front or behind), the share on one side --
    ground triangulated at twice a tower roof's range over a short baseline stands 1-3 m off
    T1 on both sides in a right alignment too (synth 71's 63 m tower: 34-48 such points
    beside 70-124 on the roof, in pairs 0.5-1.5 m from the true pose)."""
    off = (dist >= fit_m) & np.isfinite(ahead)
    if not near_counts:
        off &= np.abs(np.nan_to_num(ahead)) > off_m
    if not off.any():
        return 0.0
    a = ahead[off]
    return float(max((a > off_m).sum(), (a < -off_m).sum()) / len(a))


def align_to_mesh(scene, local_points: np.ndarray, local_centres: np.ndarray, gnss: np.ndarray,
                  init: Similarity, gnss_sigma_m: float = 1.0, point_sigma_m: float = 0.3,
                  iterations: int = 25, fit_m: float = 1.0, weights_gnss: np.ndarray | None = None,
                  local_rotations: np.ndarray | None = None, reported_rotations: np.ndarray | None = None,
                  attitude_sigma_deg: float = 0.5, effective_points: int = 300) -> tuple[Similarity, dict]:
    """Robust scaled point-to-plane ICP (module docstring, step 3).

    ``local_points (N, 3)``, ``local_centres (K, 3)`` in the reconstruction frame,
    ``gnss (K, 3)`` reported centres, ``init`` the starting similarity; optional
    ``local_rotations (K, 3, 3)`` cam2local and ``reported_rotations (K, 3, 3)`` cam2world
    add a weak attitude prior (``attitude_sigma_deg``): over flat ground the points leave
    yaw free and two centres a few metres apart fix it only to degrees. Returns the refined
    similarity and stats: ``fitness`` (fraction of all points within ``fit_m`` of T1),
    ``rmse`` (of those), ``iterations``.
    """
    S = Similarity(float(init.s), np.array(init.R, float), np.array(init.t, float))
    wg = np.ones(len(gnss)) if weights_gnss is None else np.asarray(weights_gnss, float)
    n = len(local_points)
    c_scale = 12.0
    for it in range(iterations):
        p = S.apply(local_points)
        cams = S.apply(local_centres)
        q, nrm, hit = ray_correspondences(scene, cams[0], p)
        r = np.einsum("ij,ij->i", nrm, p - q)
        # Tukey biweight with an annealed scale
        u = r / c_scale
        # point residuals are correlated (T1 is a jittered, simplified surface): count them
        # as at most ``effective_points`` independent observations so the priors keep a say
        w = np.where(hit & (np.abs(u) < 1), (1 - u ** 2) ** 2, 0.0) / point_sigma_m ** 2 * min(1.0, effective_points / max(n, 1))
        c = p[w > 0].mean(axis=0) if np.any(w > 0) else p.mean(axis=0)
        a = p - c
        J = np.concatenate([np.einsum("ij,ij->i", nrm, a)[:, None], np.cross(a, nrm), nrm], axis=1)  # (N, 7)
        H = (J * w[:, None]).T @ J
        g = (J * w[:, None]).T @ r
        ac = cams - c
        Jc = np.concatenate([ac[:, :, None], -_skew(ac), np.broadcast_to(np.eye(3), (len(ac), 3, 3))], axis=2)  # (K,3,7)
        rc = cams - gnss
        wc = wg / gnss_sigma_m ** 2
        H += np.einsum("k,kij,kil->jl", wc, Jc, Jc)
        g += np.einsum("k,kij,ki->j", wc, Jc, rc)
        if local_rotations is not None:
            wa = 1.0 / np.radians(attitude_sigma_deg) ** 2
            for Rl, Rr in zip(local_rotations, reported_rotations):
                # r = log(Rr^T R_S Rl) in the reported camera frame; d r / d omega = Rr^T
                ra = cv2.Rodrigues(Rr.T @ S.R @ Rl)[0].ravel()
                Ja = np.zeros((3, 7))
                Ja[:, 1:4] = Rr.T
                H += wa * Ja.T @ Ja
                g += wa * Ja.T @ ra
        H += np.eye(7) * 1e-6
        d = -np.linalg.solve(H, g)
        ds, om, dt = d[0], d[1:4], d[4:7]
        Rw = cv2.Rodrigues(om.reshape(3, 1))[0]
        S = Similarity(S.s * (1 + ds), Rw @ S.R, (1 + ds) * Rw @ (S.t - c) + c + dt)
        c_scale = max(2.0 * fit_m, c_scale * 0.7)
        if np.abs(d).max() < 1e-6 and c_scale <= 2.0 * fit_m:
            break
    dist, _ = fit_residuals(scene, S, local_points, local_centres)
    fit = dist < fit_m
    stats = {"fitness": float(fit.mean()) if n else 0.0, "rmse": float(np.sqrt(np.mean(dist[fit] ** 2))) if fit.any() else float("nan"),
             "iterations": it + 1, "scale": S.s, "centre_shift_m": float(np.linalg.norm(S.apply(local_centres) - gnss, axis=1).mean())}
    return S, stats


def _angle_deg(A: np.ndarray, B: np.ndarray) -> float:
    """Angle (deg) of the rotation between rotation matrices ``A`` and ``B``."""
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1.0) / 2.0, -1.0, 1.0))))


def two_view(x1: np.ndarray, x2: np.ndarray, K: np.ndarray, pose1: Pose, pose2: Pose, scene,
             gnss_sigma_m: tuple[float, float] = (1.0, 1.0), icp_iterations: int = 15, fit_m: float = 1.0,
             min_fit: float = 0.6, min_inliers: int = 40, attitude_sigma_deg: float = 0.5,
             change_min_fit: float | None = None, change_min_points: int = 60, change_one_sided: float = 0.8,
             change_off_m: float = 3.0, change_fallback: float | None = None) -> TwoView:
    """Matched pixels ``x1, x2 (N, 2)`` of two captures with reported poses -> triangulated
    world points aligned to T1 and refined poses (module docstring, steps 1-3).
    ``gnss_sigma_m`` per capture (a capture already refined gets a tighter prior). Raises
    ``ValueError`` when the pair gives no usable geometry.

    Aligned: at least ``min_fit`` of the points fit T1 and neither camera turned more than
    4 ``attitude_sigma_deg`` off its reported attitude. With ``change_min_fit`` (not in the
    paper), a pair whose view is dominated by change is aligned too, on its unchanged part:
    at least ``change_min_fit`` and ``change_min_points`` of the points fit, the attitude
    check holds, and of the points off T1 at least ``change_one_sided`` lie more than
    ``change_off_m`` on one side of it (``one_sided_share``; ``stats['aligned_on']`` then
    says ``'unchanged part'``). With ``change_fallback`` too, a pair that fails that share
    but has at least ``change_fallback`` of its points *clearly* off T1 on one side
    (``one_sided_share(near_counts=False)``) is aligned as a fallback (``aligned_on``
    ``'fallback'``): the capture uses it only where none of its pairs aligned otherwise
    (``pipeline.settle_pairs``). Measured over a 400 m flight's 799 pairs against the true
    poses (docs/perception.md, "Views dominated by a change"): a new 79 m tower filled the
    views over it, and their pairs fit T1 at 0.2-0.5; the 11 such pairs placed the partner
    1.05 m (median) and 0.62 deg off the truth, against 1.04 m and 0.54 deg for the 594
    aligned ones."""
    R, t, inl = relative_pose(x1, x2, K)
    if inl.sum() < min_inliers:
        raise ValueError(f"only {int(inl.sum())} essential-matrix inliers")
    X, ok = triangulate(x1[inl], x2[inl], K, R, t)
    if ok.sum() < min_inliers:
        raise ValueError(f"only {int(ok.sum())} triangulated points")
    idx = np.flatnonzero(inl)[ok]
    X = X[ok]
    c2_local = -R.T @ t
    centres_local = np.stack([np.zeros(3), c2_local])
    gnss = np.stack([pose1.position, pose2.position])
    # initial similarity: rotation from the reported cam2world of capture 1, scale from GNSS
    base = np.linalg.norm(gnss[1] - gnss[0])
    if base < 1e-3:
        raise ValueError("the two captures are at the same reported position")
    R0 = pose1.rotation
    # rotate about capture 1 so the baseline direction matches the reported one (keeps roll)
    d_loc = R0 @ c2_local
    d_rep = (gnss[1] - gnss[0]) / base
    v = np.cross(d_loc, d_rep)
    ang = np.arctan2(np.linalg.norm(v), float(d_loc @ d_rep))
    Rb = cv2.Rodrigues((v / max(np.linalg.norm(v), 1e-12) * ang).reshape(3, 1))[0] if ang > 1e-9 else np.eye(3)
    if ang > np.radians(10):  # GNSS baseline is noisy for short hops; trust it only mildly
        Rb = np.eye(3)
    init = Similarity(base, Rb @ R0, gnss[0].astype(float))
    sig = np.broadcast_to(np.asarray(gnss_sigma_m, float), (2,))
    S, stats = align_to_mesh(scene, X, centres_local, gnss, init, gnss_sigma_m=1.0, iterations=icp_iterations,
                             fit_m=fit_m, weights_gnss=1.0 / sig ** 2, local_rotations=np.stack([np.eye(3), R.T]),
                             reported_rotations=np.stack([pose1.rotation, pose2.rotation]), attitude_sigma_deg=attitude_sigma_deg)
    # an alignment that turns a camera far from its reported attitude has locked onto the
    # wrong surface (measured on two city flights: of the 78 refined attitudes more than
    # 4 sigma = 2 deg from the reported one, 65 were over 1 deg off the truth; a 2.6 deg
    # one flagged whole roofs and a tower's facade as changed)
    dev = max(_angle_deg(S.R, pose1.rotation), _angle_deg(S.R @ R.T, pose2.rotation))
    stats["attitude_change_deg"] = dev
    steady = dev <= 4.0 * attitude_sigma_deg
    aligned = stats["fitness"] >= min_fit and steady
    if not aligned and steady and change_min_fit is not None and stats["fitness"] >= change_min_fit:
        dist, ahead = fit_residuals(scene, S, X, centres_local)
        if int((dist < fit_m).sum()) >= change_min_points:
            share = one_sided_share(dist, ahead, fit_m, change_off_m)
            stats["one_sided"] = round(share, 3)
            if share >= change_one_sided:
                aligned = True
                stats["aligned_on"] = "unchanged part"
            elif change_fallback is not None:
                clear = one_sided_share(dist, ahead, fit_m, change_off_m, near_counts=False)
                stats["one_sided_clear"] = round(clear, 3)
                if clear >= change_fallback:
                    aligned = True
                    stats["aligned_on"] = "fallback"
    if not aligned:
        S = init
    P = S.apply(X)
    p1 = Pose(S.apply(np.zeros((1, 3)))[0], S.R)
    p2 = Pose(S.apply(c2_local[None])[0], S.R @ R.T)
    stats.update({"matches": int(len(x1)), "inliers": int(inl.sum()), "points": int(len(X)), "aligned": bool(aligned)})
    return TwoView(P, x1[idx], x2[idx], (p1, p2), bool(aligned), stats)


def ray_hits(scene, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Range ``(N,)`` (inf = miss) and face id ``(N,)`` of rays with unit ``directions``."""
    import open3d as o3d

    rays = np.concatenate([np.broadcast_to(origins, directions.shape), directions], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    return ans["t_hit"].numpy().astype(np.float64), ans["primitive_ids"].numpy().astype(np.int64)


def ray_range_compare(scene, points: np.ndarray, centre: np.ndarray, face_labels: np.ndarray,
                      vehicle_tall_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Signed ``range(T1) - range(T2)`` ``(N,)`` along each ray from ``centre (3,)`` through
    ``points (N, 3)``: positive = T2 point in front of T1 (added / raised), negative = T1 in
    front of the T2 point (removed). Also a ``dont_care (N,)`` mask (T1 hit on water,
    vehicles, boats, or no hit) -- except a T1 vehicle hit more than ``vehicle_tall_m`` from
    the T2 point along the ray: no parked or moved vehicle makes that difference, a building
    standing on a former car park does."""
    d = points - centre
    r2 = np.linalg.norm(d, axis=1)
    d = d / np.maximum(r2, 1e-9)[:, None]
    r1, face = ray_hits(scene, centre, d)
    miss = ~np.isfinite(r1)
    lab = np.where(miss, -1, face_labels[np.where(miss, 0, face)])
    diff = np.where(miss, 0.0, r1 - r2)
    dont = miss | (np.isin(lab, DONT_CARE_LABELS) & ~((lab == LABEL_ID["vehicle"]) & (np.abs(diff) > vehicle_tall_m)))
    return diff, dont


def project_points(points: np.ndarray, K: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pinhole projection of ``points (N, 3)`` with intrinsics ``K``: ``u, v`` (pixel
    centres at integers; NaN / inf behind the camera) and the z-depth ``z``, each ``(N,)``."""
    pc = pose.world2cam(points)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    return u, v, z


def backproject(depth: np.ndarray, K: np.ndarray, pose: Pose) -> np.ndarray:
    """``(H, W, 3)`` world points of a z-depth image (NaN where depth is inf)."""
    h, w = depth.shape
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)
    xc = np.stack([(uu - K[0, 2]) / K[0, 0] * z, (vv - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    return xc @ pose.rotation.T.astype(np.float32) + pose.position.astype(np.float32)


def _box(img: np.ndarray, k: int) -> np.ndarray:
    return cv2.boxFilter(img, cv2.CV_32F, (k, k), borderType=cv2.BORDER_REFLECT)


class _Warp:
    """Capture ``j``'s pixels (or those of the window ``roi = (y0, y1, x0, x1)`` of it) warped
    into capture ``i`` at given z-depths, and the windowed NCC of the two there.

    A pixel of j at z-depth d lands at ``xc = A + d * B`` in camera i (one affine map per
    pixel: a sweep re-projects without back-projecting again). ``project(d)`` gives the
    depth in i, the pixel coordinates in i (-10 outside image i) and whether it is inside;
    ``ncc_at(mx, my)`` the NCC (``window`` px) of j against i resampled there, and i's
    local contrast. ``sa``: j's local contrast."""

    def __init__(self, gray_j: np.ndarray, gray_i: np.ndarray, K: np.ndarray, pose_j: Pose, pose_i: Pose,
                 window: int, roi: tuple[int, int, int, int] | None = None):
        h, w = gray_i.shape
        y0, y1, x0, x1 = roi if roi is not None else (0, gray_j.shape[0], 0, gray_j.shape[1])
        self.window, self.h, self.w = window, h, w
        self.a = a = gray_j[y0:y1, x0:x1].astype(np.float32)
        self.ma = ma = _box(a, window)
        va = _box(a * a, window) - ma * ma
        self.sa = np.sqrt(np.maximum(va, 0))
        self.gi = gray_i.astype(np.float32)
        uu, vv = np.meshgrid(np.arange(x0, x1, dtype=np.float32), np.arange(y0, y1, dtype=np.float32))
        self.ray = ray = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
        Ri = pose_i.rotation.astype(np.float32)
        self.B = ray @ (Ri.T @ pose_j.rotation.astype(np.float32)).T
        self.A = (Ri.T @ (pose_j.position - pose_i.position)).astype(np.float32)
        self.f = (np.float32(K[0, 0]), np.float32(K[1, 1]), np.float32(K[0, 2]), np.float32(K[1, 2]))

    def project(self, dj: np.ndarray):
        A, B, (fx, fy, cx, cy), w, h = self.A, self.B, self.f, self.w, self.h
        d = np.where(np.isfinite(dj), dj, np.nan).astype(np.float32)
        z = A[2] + d * B[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            mx = fx * (A[0] + d * B[..., 0]) / z + cx
            my = fy * (A[1] + d * B[..., 1]) / z + cy
        inside = np.isfinite(mx) & np.isfinite(my) & (z > 0) & (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
        return z, np.where(inside, mx, -10).astype(np.float32), np.where(inside, my, -10).astype(np.float32), inside

    def ncc_at(self, mx: np.ndarray, my: np.ndarray):
        a, ma, sa, window = self.a, self.ma, self.sa, self.window
        b = cv2.remap(self.gi, mx, my, cv2.INTER_LINEAR)
        mb = _box(b, window)
        vb = _box(b * b, window) - mb * mb
        cov = _box(a * b, window) - ma * mb
        sb = np.sqrt(np.maximum(vb, 0))
        den = sa * sb
        out = cov / np.maximum(den, 1e-6)
        out[(sa <= 1.0) | (sb <= 1.0)] = 0.0
        return out, sb


def photo_consistency(gray_j: np.ndarray, gray_i: np.ndarray, depth_j: np.ndarray, depth_i: np.ndarray,
                      K: np.ndarray, pose_j: Pose, pose_i: Pose, window: int = 7, min_texture: float = 6.0,
                      visibility_m: float = 1.0, normal_j: np.ndarray | None = None,
                      min_incidence_cos: float = 0.35, depth_tolerance_m: float = 0.0,
                      max_steps: int = 3, hidden: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Dense T1-depth-guided check of capture ``j`` against capture ``i`` (same size grey
    images, T1 z-depth renders ``depth_j, depth_i`` at the refined poses, intrinsics ``K``
    of that size). Returns ``ncc (H, W) float32`` (NaN where there is no vote: outside
    image i, occluded in T1 from i, textureless, sky, or -- with the T1 ``normal_j (H, W, 3)``
    render -- a surface seen at a grazing angle from either capture, whose foreshortening
    defeats a small window) and ``valid (H, W) bool``. ``hidden (H, W) bool``: pixels whose
    T1 point new structure hides from capture ``i`` (no vote either: image i shows the new
    structure there, and the pixel of ``j`` would read as changed).

    ``depth_tolerance_m``: the refined absolute pose is uncertain by about a metre (over
    flat ground the alignment leaves height and scale about the ground weakly fixed), and
    a common pose error ``delta`` misregisters the warp by about ``f B delta / Z^2`` pixels
    (baseline ``B``, depth ``Z``): several pixels on a tall roof near the camera. The warp
    is therefore swept over T1 depths within +-``depth_tolerance_m`` (steps of at most 1.5 px
    of parallax, at most ``max_steps`` each side) and the best NCC kept: a pixel is
    inconsistent only when no surface within the pose uncertainty of T1 explains both
    images (a plane sweep restricted to T1's neighbourhood)."""
    h, w = gray_j.shape
    warp = _Warp(gray_j, gray_i, K, pose_j, pose_i, window)
    sa, project, ncc_at = warp.sa, warp.project, warp.ncc_at
    di = np.where(np.isfinite(depth_i), depth_i, 1e6).astype(np.float32)
    z, mx, my, inside = project(depth_j)
    zi = cv2.remap(di, mx, my, cv2.INTER_NEAREST)
    visible = inside & (np.abs(zi - z) < visibility_m + 0.01 * np.abs(z))
    if hidden is not None:
        visible &= ~hidden
    if normal_j is not None:
        X = backproject(depth_j, K, pose_j)
        nj = normal_j.astype(np.float32)
        for c in (pose_j.position, pose_i.position):
            ray = c.astype(np.float32) - X
            ray /= np.maximum(np.linalg.norm(ray, axis=-1, keepdims=True), 1e-6)
            visible &= np.abs(np.einsum("hwc,hwc->hw", nj, ray)) >= min_incidence_cos
    ncc, sb = ncc_at(mx, my)
    if depth_tolerance_m > 0 and visible.any():
        # parallax of the tolerance (pixels in image i) sets the number of sweep steps
        # (at most ~1.5 px of parallax per step: the NCC window absorbs less than that)
        _, mx1, my1, in1 = project(depth_j + np.float32(depth_tolerance_m))
        shift = np.hypot(mx1 - mx, my1 - my)[visible & in1]
        steps = int(min(max_steps, np.ceil(np.percentile(shift, 95) / 1.5))) if len(shift) else 0
        for k in range(1, steps + 1):
            for sign in (-1.0, 1.0):
                dk = np.maximum(depth_j + np.float32(sign * depth_tolerance_m * k / steps), 0.1)
                _, mxk, myk, ink = project(dk)
                nk, _ = ncc_at(mxk, myk)
                np.fmax(ncc, np.where(ink, nk, -1.0), out=ncc)
    vis = cv2.erode(visible.astype(np.uint8), np.ones((window, window), np.uint8)) > 0
    valid = vis & ((sa > min_texture) | (sb > min_texture))
    return np.where(valid, ncc, np.nan).astype(np.float32), valid


def roof_sweep(gray_j: np.ndarray, gray_i: np.ndarray, depth_j: np.ndarray, K: np.ndarray, pose_j: Pose,
               pose_i: Pose, candidates: np.ndarray, *, window: int = 7, min_ncc: float = 0.8,
               uniqueness: float = 0.1, min_texture: float = 4.0, above_m: float = 2.5,
               clearance_m: float = 3.0, px_step: float = 1.0, max_planes: int = 200, stride: int = 2,
               min_pixels: int = 150, support_px: int = 10, min_support: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """New horizontal surfaces where the dense check found capture ``j`` inconsistent with
    capture ``i`` through T1: a plane sweep over horizontal planes (not in the paper).

    ``candidates (H, W) bool``: pixels of j to explain (inconsistent in this pair). For each
    plane ``z = const`` between a metre under the lowest T1 point behind the candidates
    and ``clearance_m`` under the lower camera, ``px_step`` pixels of parallax apart in
    image i (wider where more than ``max_planes`` would be needed over at most an image's
    size of parallax), j's pixels are warped into i through the plane and compared by
    NCC (``window`` px, the dense check's ``_Warp``). A candidate takes its best plane when
    the NCC there is at least ``min_ncc``, beats every plane more than two steps away by
    ``uniqueness`` (repeated texture and slanted facades give no clear peak), its own window
    has texture (``min_texture``), the plane lies ``above_m`` over the pixel's T1 point and
    at least ``min_support`` other accepted pixels within ``support_px`` took the same plane
    or the next (a roof is many neighbouring pixels on one plane; chance peaks scatter).
    Why: a new roof is mostly weakly textured -- SIFT finds a handful of keypoints on it, so
    triangulation gives a new building no points -- but its mottling is enough for a window
    correlation once the right height is tried; an inconsistent pixel that a plane well over
    T1 explains in both captures is new structure there.

    Returns world points ``(N, 3)`` (the accepted candidates on a ``stride`` px grid) and
    their pixels ``(N, 2)`` in j. Empty below ``min_pixels`` candidates."""
    none = np.zeros((0, 3)), np.zeros((0, 2))
    ys, xs = np.nonzero(candidates)
    if len(ys) < min_pixels:
        return none
    h, w = gray_j.shape
    pad = window
    roi = (max(0, ys.min() - pad), min(h, ys.max() + pad + 1), max(0, xs.min() - pad), min(w, xs.max() + pad + 1))
    warp = _Warp(gray_j, gray_i, K, pose_j, pose_i, window, roi)
    y0, y1, x0, x1 = roi
    cand = candidates[y0:y1, x0:x1] & (warp.sa > min_texture)
    cand[(np.arange(y0, y1) % stride != 0)[:, None] | (np.arange(x0, x1) % stride != 0)[None, :]] = False
    cy_, cx_ = np.nonzero(cand)
    if len(cy_) < min_pixels // (stride * stride):
        return none
    Rj = pose_j.rotation.astype(np.float32)
    wz = warp.ray[cy_, cx_] @ Rj[2]                       # world z of each candidate ray (per unit z-depth)
    cz = np.float32(pose_j.position[2])
    d1 = depth_j[y0:y1, x0:x1][cy_, cx_]
    down = (wz < -1e-3) & np.isfinite(d1)
    if not down.any():
        return none
    z1 = cz + d1 * wz                                     # T1 height behind each candidate
    z_lo = float(np.min(z1[down])) - 1.0   # T1 itself among the planes: its pixels peak there
    z_hi = float(min(pose_j.position[2], pose_i.position[2])) - clearance_m
    if z_hi <= z_lo:
        return none
    # planes: a fine grid in inverse height under camera j, thinned to ~px_step of parallax
    # at the candidates' extreme pixels
    fine = cz - 1.0 / np.linspace(1.0 / (cz - z_lo), 1.0 / (cz - z_hi), 800)
    probe = np.unique(np.r_[np.argmin(cx_), np.argmax(cx_), np.argmin(cy_), np.argmax(cy_)])
    pr = warp.ray[cy_[probe], cx_[probe]]
    dirs = pr @ Rj.T
    pts = pose_j.position[None, None, :] + ((fine[:, None] - cz) / (dirs[None, :, 2]))[..., None] * dirs[None, :, :]
    uv = project_points(pts.reshape(-1, 3), K, pose_i)
    u, v = uv[0].reshape(len(fine), -1), uv[1].reshape(len(fine), -1)
    step = np.nan_to_num(np.hypot(np.diff(u, axis=0), np.diff(v, axis=0)), nan=0.0).max(axis=1)
    acc = np.r_[0.0, np.cumsum(step)]
    # beyond an image's size of parallax from the lowest plane the warp leaves image i
    span = min(acc[-1], float(max(h, w)))
    planes = fine[np.unique(np.searchsorted(acc, np.arange(0.0, span + px_step, max(px_step, span / max_planes))).clip(0, len(fine) - 1))]
    scores = np.full((len(planes), len(cy_)), -1.0, np.float32)
    wz_all = warp.ray @ Rj[2]
    for k, z in enumerate(planes):
        with np.errstate(divide="ignore", invalid="ignore"):
            dj = np.where(wz_all < -1e-3, (np.float32(z) - cz) / wz_all, np.nan).astype(np.float32)
        _, mx, my, inside = warp.project(dj)
        ncc, sb = warp.ncc_at(mx, my)
        ok = inside & (sb > 1.0)
        scores[k] = np.where(ok[cy_, cx_], ncc[cy_, cx_], -1.0)
    kbest = np.argmax(scores, axis=0)
    best = scores[kbest, np.arange(len(cy_))]
    far = np.abs(np.arange(len(planes))[:, None] - kbest[None, :]) > 2
    second = np.max(np.where(far, scores, -1.0), axis=0)
    zb = planes[kbest]
    ok = down & (best >= min_ncc) & (best - second >= uniqueness) & (zb >= z1 + above_m)
    if not ok.any():
        return none
    # a roof is many neighbouring pixels on one plane; chance peaks (facades, streets) are
    # scattered over the planes: keep a pixel with min_support accepted neighbours (within
    # support_px) on its plane or the next one
    gy, gx = cy_ // stride, cx_ // stride
    grid = np.full((cand.shape[0] // stride + 1, cand.shape[1] // stride + 1), -10, np.int32)
    grid[gy[ok], gx[ok]] = kbest[ok]
    k_sup = 2 * max(1, support_px // stride) + 1
    support = np.zeros(len(cy_), np.float32)
    for k in np.unique(kbest[ok]):
        near = cv2.boxFilter((np.abs(grid - k) <= 1).astype(np.float32), -1, (k_sup, k_sup), normalize=False,
                             borderType=cv2.BORDER_CONSTANT)
        at = ok & (kbest == k)
        support[at] = near[gy[at], gx[at]] - 1.0
    ok &= support >= min_support
    if not ok.any():
        return none
    t = (zb[ok] - cz) / wz[ok]
    X = pose_j.position[None, :] + t[:, None] * (warp.ray[cy_[ok], cx_[ok]] @ Rj.T)
    return X.astype(float), np.stack([cx_[ok] + x0, cy_[ok] + y0], axis=1).astype(float)


def stereo_range_compare(gray_i: np.ndarray, gray_j: np.ndarray, depth_i: np.ndarray, K: np.ndarray,
                         pose_i: Pose, pose_j: Pose, block: int = 5, max_disparities: int = 256,
                         max_canvas: float = 2.5, min_baseline_m: float = 3.0,
                         max_axis_cos: float = 0.5, max_turn_deg: float = 10.0,
                         scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Dense T2-T2 stereo of capture ``i`` with partner ``j`` against T1, per pixel of ``i``:
    ``(diff (H, W), resolution (H, W))`` float32, ``diff`` = range(T1) - range(T2) along
    the pixel's ray (positive: T2 in front of T1, added / raised; negative: removed; NaN
    where stereo gave no depth), ``resolution`` = the range one pixel of disparity spans
    there (``range^2 / (f B)``).

    The pair (same size grey images, ``K`` their intrinsics, ``pose_j`` relative to
    ``pose_i`` as the pair measured it) is rectified by two homographies
    ``K Rn^T R K^-1`` onto a common camera ``Rn`` whose x axis runs along the baseline
    (what ``cv2.stereoRectify`` does, without its crop: a diagonal baseline under
    ``alpha=0`` zoomed in 140x on a city pair), then OpenCV's semi-global matcher (``StereoSGBM``, its
    left-right check and uniqueness test) finds the disparity over the range of depths
    T1 spans in ``i``. SGM's smoothness term carries depth across a textureless roof from
    its edges, where the NCC check (``photo_consistency``) abstains. ``depth_i``: T1 z-depth
    at ``pose_i``. Pairs with less than ``min_baseline_m`` of baseline, a baseline along the
    optical axis (|cos| > ``max_axis_cos``), optical axes more than ``max_turn_deg`` apart
    (a nadir and a tilted view: the warp stretches one image, and measured on a city flight
    SGM then found 26 % of the pixels, with streaks; two nadir views 27-82 %, by overlap)
    or a rectified image ``i`` over ``max_canvas`` times its own size return all NaN.
    ``scale < 1`` matches smaller images (``scale`` 0.5: 11 ms instead of 70-120 ms for a
    400 x 300 pair) and returns the result at the input size."""
    h, w = gray_i.shape
    nan = np.full((h, w), np.nan, np.float32)
    Ci, Cj = np.asarray(pose_i.position, float), np.asarray(pose_j.position, float)
    Ri, Rj = np.asarray(pose_i.rotation, float), np.asarray(pose_j.rotation, float)
    base = Cj - Ci
    B = float(np.linalg.norm(base))
    finite = np.isfinite(depth_i)
    if B < min_baseline_m or not finite.any() or Ri[:, 2] @ Rj[:, 2] < np.cos(np.radians(max_turn_deg)):
        return nan, nan.copy()
    if scale != 1.0:
        sw, sh = max(int(round(w * scale)), 16), max(int(round(h * scale)), 16)
        sx, sy = sw / w, sh / h
        Ks = np.array([[K[0, 0] * sx, 0, (K[0, 2] + 0.5) * sx - 0.5], [0, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5], [0, 0, 1]])
        small = [cv2.resize(g, (sw, sh), interpolation=cv2.INTER_AREA) for g in (gray_i, gray_j)]
        d_small = cv2.resize(np.where(finite, depth_i, np.inf).astype(np.float32), (sw, sh), interpolation=cv2.INTER_NEAREST)
        out = stereo_range_compare(small[0], small[1], d_small, Ks, pose_i, pose_j, block, max_disparities, max_canvas,
                                   min_baseline_m, max_axis_cos, max_turn_deg, 1.0)
        return tuple(cv2.resize(a, (w, h), interpolation=cv2.INTER_NEAREST) for a in out)
    ex = base / B
    if max(abs(ex @ Ri[:, 2]), abs(ex @ Rj[:, 2])) > max_axis_cos:
        return nan, nan.copy()
    z = Ri[:, 2] + Rj[:, 2]
    z = z - ex * (z @ ex)
    ez = z / np.linalg.norm(z)
    Rn = np.c_[ex, np.cross(ez, ex), ez]
    Kinv = np.linalg.inv(K)
    Hi, Hj = K @ Rn.T @ Ri @ Kinv, K @ Rn.T @ Rj @ Kinv
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], float).T
    for H_ in (Hi, Hj):
        if np.any((H_ @ corners)[2] <= 0):
            return nan, nan.copy()
    # the canvas: image i's rectified footprint (only its pixels need a disparity; the
    # rows are epipolar lines, so j matters only within them)
    pc = Hi @ corners
    pc = pc[:2] / pc[2]
    lo, hi = np.floor(pc.min(1)), np.ceil(pc.max(1))
    cw, ch = int(hi[0] - lo[0]), int(hi[1] - lo[1])
    if cw * ch > max_canvas * w * h or cw <= 0 or ch <= 0:
        return nan, nan.copy()
    f = float(K[0, 0])
    zmin = max(5.0, 0.5 * float(depth_i[finite].min()))
    zmax = 1.5 * float(depth_i[finite].max())
    dmin = int(np.floor(f * B / zmax))
    nd = int(np.ceil(max(f * B / zmin - dmin, 16) / 16) * 16)
    nd = min(nd, max_disparities)
    # SGBM leaves the first minDisparity + numDisparities columns of the left image
    # unmatched: pad the canvas on the left by as much, so every pixel of i is computed
    lo[0] -= dmin + nd
    cw += dmin + nd
    shift = np.array([[1, 0, -lo[0]], [0, 1, -lo[1]], [0, 0, 1]])
    gi = cv2.warpPerspective(gray_i, shift @ Hi, (cw, ch), flags=cv2.INTER_LINEAR)
    gj = cv2.warpPerspective(gray_j, shift @ Hj, (cw, ch), flags=cv2.INTER_LINEAR)
    sgbm = cv2.StereoSGBM_create(minDisparity=dmin, numDisparities=nd, blockSize=block, P1=8 * block * block,
                                 P2=32 * block * block, disp12MaxDiff=1, uniquenessRatio=10,
                                 speckleWindowSize=50, speckleRange=2, mode=cv2.STEREO_SGBM_MODE_SGBM)
    disp = sgbm.compute(gi, gj).astype(np.float32) / 16.0
    # back to the pixels of i: each pixel's rectified position, its disparity (nearest)
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    q = (shift @ Hi) @ np.stack([uu.ravel(), vv.ravel(), np.ones(uu.size)])
    mx, my = (q[0] / q[2]).reshape(h, w).astype(np.float32), (q[1] / q[2]).reshape(h, w).astype(np.float32)
    d = cv2.remap(disp, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0)
    valid = d > dmin
    # the rectified camera sits at C_i: range = |ray| * Z_rect, Z_rect = f B / d
    xr, yr = (mx + lo[0] - K[0, 2]) / f, (my + lo[1] - K[1, 2]) / K[1, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        rng2 = np.sqrt(xr * xr + yr * yr + 1.0) * (f * B / d)
    xi, yi = (uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1]
    rng1 = np.sqrt(xi * xi + yi * yi + 1.0) * depth_i
    diff = np.where(valid & finite, rng1 - rng2, np.nan).astype(np.float32)
    res = np.where(valid, rng2 * rng2 / (f * B), np.nan).astype(np.float32)
    return diff, res
