"""Surface samples S = {s_i, q(s_i)}_{i=1..N} (paper Sec. 3.2, Eq. 1).

The target surface is discretised area-uniformly: each triangle receives on average
``area / spacing**2`` samples (the integer part plus one more with probability equal to the
fraction, so the expected density is exact and small triangles still get their share), placed
uniformly inside it (square-root barycentric mapping). Every sample carries its face normal,
semantic label, prior q(s_i) and the face it lies on.

``sample_mesh`` samples T1 (q = the prior p_i of the face, ``planning.priors``);
``sample_hull`` samples the convex hull of a detected change area (Eq. 1: q = 1, label -1).

Faces whose normal points down (n_z < ``min_normal_z``, default -0.5) are skipped: they
cannot be seen from the safe-height plane above the scene (the underside of the ground, the
bottom of a building standing on it, the bottom of a change hull).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from planning.scene import Mesh

LABEL_TARGET = -1  #: label of samples on a detected change hull (q = 1)


@dataclass
class Samples:
    """Surface samples as arrays: ``points (N, 3)`` ENU m, ``normals (N, 3)`` unit outward,
    ``labels (N,) int8`` (ids into ``LABELS``, -1 on change hulls), ``prior (N,)`` q(s_i) in
    [0, 1], ``face (N,) int64`` source triangle (-1 where none)."""

    points: np.ndarray
    normals: np.ndarray
    labels: np.ndarray
    prior: np.ndarray
    face: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.points)
        self.points = np.asarray(self.points, dtype=np.float64).reshape(n, 3)
        self.normals = np.asarray(self.normals, dtype=np.float64).reshape(n, 3)
        self.labels = np.asarray(self.labels, dtype=np.int8).reshape(n)
        self.prior = np.asarray(self.prior, dtype=np.float64).reshape(n)
        self.face = np.asarray(self.face, dtype=np.int64).reshape(n)

    def __len__(self) -> int:
        return len(self.points)

    @classmethod
    def empty(cls) -> "Samples":
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0))

    def subset(self, index: np.ndarray) -> "Samples":
        index = np.asarray(index)
        return Samples(self.points[index], self.normals[index], self.labels[index], self.prior[index], self.face[index])

    @staticmethod
    def concat(sets: list["Samples"]) -> "Samples":
        sets = [s for s in sets if len(s)]
        if not sets:
            return Samples.empty()
        return Samples(*(np.concatenate([getattr(s, k) for s in sets]) for k in ("points", "normals", "labels", "prior", "face")))


def _check_spacing(spacing: float) -> None:
    if not np.isfinite(spacing) or spacing <= 0:
        raise ValueError(f"sample spacing must be a positive number of metres, got {spacing!r}")


def sample_triangles(triangles: np.ndarray, spacing: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform samples on ``triangles (F, 3, 3)`` at ``spacing`` metres.

    Returns ``points (N, 3)`` and ``face (N,)`` (index of the triangle each sample lies on)."""
    _check_spacing(spacing)
    tri = np.asarray(triangles, dtype=np.float64).reshape(-1, 3, 3)
    if len(tri) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    rng = np.random.default_rng(seed)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    expected = area / (spacing * spacing)
    count = np.floor(expected).astype(np.int64)
    count += rng.random(len(tri)) < (expected - count)
    face = np.repeat(np.arange(len(tri)), count)
    r1 = np.sqrt(rng.random(len(face)))
    r2 = rng.random(len(face))
    t = tri[face]
    pts = (1.0 - r1)[:, None] * t[:, 0] + (r1 * (1.0 - r2))[:, None] * t[:, 1] + (r1 * r2)[:, None] * t[:, 2]
    return pts, face


def sample_mesh(mesh: Mesh, face_prior: np.ndarray, spacing: float, seed: int = 0, min_normal_z: float = -0.5) -> Samples:
    """Samples S of T1: area-uniform on ``mesh`` at ``spacing`` m, q(s_i) = ``face_prior (F,)``
    of the face (``planning.priors.face_priors``)."""
    face_prior = np.asarray(face_prior, dtype=np.float64)
    if face_prior.shape != (mesh.n_faces,):
        raise ValueError(f"face_prior must have one value per face ({mesh.n_faces}), got {face_prior.shape}")
    normals = mesh.face_normals
    keep = np.flatnonzero((normals[:, 2] >= min_normal_z) & (mesh.face_areas > 0))
    pts, local = sample_triangles(mesh.triangles[keep], spacing, seed)
    face = keep[local]
    return Samples(pts, normals[face], mesh.face_labels[face], face_prior[face], face)


def convex_hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Convex hull of ``points (M, 3)``: ``vertices (K, 3)``, ``faces (H, 3)`` wound outward.

    Raises ``ValueError`` for fewer than 4 points or points that span no volume."""
    from scipy.spatial import ConvexHull, QhullError

    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(pts) < 4 or not np.isfinite(pts).all():
        raise ValueError(f"a convex hull needs at least 4 finite points, got {len(pts)}")
    try:
        hull = ConvexHull(pts)
    except QhullError:
        raise ValueError("the points are (nearly) coplanar: their convex hull has no volume") from None
    faces = hull.simplices.copy()
    tri = pts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", n, tri.mean(axis=1) - pts[hull.vertices].mean(axis=0)) < 0
    faces[inward] = faces[inward][:, ::-1]
    return pts, faces


def sample_hull(points: np.ndarray, spacing: float, seed: int = 0, min_normal_z: float = -0.5) -> Samples:
    """Samples of the convex hull of a change area's points ``(M, 3)`` (real-time target,
    Eq. 1: q = 1, label ``LABEL_TARGET``, face -1)."""
    verts, faces = convex_hull(points)
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    keep = np.flatnonzero(n[:, 2] >= min_normal_z)
    pts, local = sample_triangles(tri[keep], spacing, seed)
    m = len(pts)
    return Samples(pts, n[keep][local], np.full(m, LABEL_TARGET), np.ones(m), np.full(m, -1))
