"""The site: the plan T1 covers, and the change hulls clipped to it (not in the paper).

The paper outputs the convex hull of each change area's points (Sec. 5, the last step). Its
points can reach past the reconstruction's edge: a roof plane back-projected through pixels
where T1 has nothing (the render is void beyond the site, so nothing there contradicts the
plane), or the fill of a change at the site's border. No ground truth can lie where the
prior model has nothing to compare with, so the reported hull is cut to the site's plan:
the convex hull of T1's vertices in x, y, extruded vertically. The cut keeps a hull convex
and closed (the intersection of two convex polytopes), and never changes one that lies
inside the site.

Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SitePlan:
    """The site's plan: ``polygon (K, 2)`` counter-clockwise, the convex hull of T1's
    vertices in x, y; ``halfplanes (K, 3)`` rows ``(nx, ny, d)`` with ``nx x + ny y + d <= 0``
    inside."""

    polygon: np.ndarray
    halfplanes: np.ndarray

    @classmethod
    def of_vertices(cls, vertices: np.ndarray) -> "SitePlan":
        from scipy.spatial import ConvexHull, QhullError

        xy = np.asarray(vertices, float)[:, :2]
        if len(xy) < 3:
            raise ValueError(f"the site's plan needs at least 3 vertices, T1 has {len(xy)}")
        try:
            h = ConvexHull(xy)
        except QhullError as exc:
            raise ValueError(f"T1's vertices span no area in plan: {exc}") from None
        poly = xy[h.vertices]  # counter-clockwise for 2-D input
        # scipy's equations are outward normals with offset: n . p + d <= 0 inside
        return cls(polygon=poly, halfplanes=np.asarray(h.equations, float))

    def outside_m(self, points: np.ndarray) -> np.ndarray:
        """``(N,)`` how far each point lies outside the plan in metres (<= 0 inside)."""
        p = np.asarray(points, float)[:, :2]
        return (p @ self.halfplanes[:, :2].T + self.halfplanes[:, 2]).max(axis=1)


def clip_halfspace(vertices: np.ndarray, normal: np.ndarray, offset: float) -> np.ndarray:
    """The vertices of ``conv(vertices) ∩ {x : normal . x + offset <= 0}``, possibly with
    extra points on its boundary (``(0, 3)`` when nothing is left). The polytope's vertices
    are the kept vertices and the points where its edges cross the plane; crossings of every
    pair with one point on each side are taken (each lies in the intersection, being a convex
    combination of two of its points on the plane), so the faces are not needed."""
    V = np.asarray(vertices, float)
    s = V @ np.asarray(normal, float) + float(offset)
    inside = s <= 0.0
    if inside.all():
        return V
    if not inside.any():
        return np.zeros((0, 3))
    a, b = V[inside], V[~inside]
    sa, sb = s[inside][:, None], s[~inside][None, :]
    t = sa / (sa - sb)  # (A, B) in [0, 1): where a + t (b - a) meets the plane
    cross = a[:, None, :] + t[..., None] * (b[None, :, :] - a[:, None, :])
    return np.concatenate([a, cross.reshape(-1, 3)])


def clip_to_plan(vertices: np.ndarray, site: SitePlan, tol_m: float = 0.01):
    """``(vertices, faces, volume)`` of the convex hull of ``vertices`` cut to the site's plan
    (extruded vertically), or ``None`` when under 4 points or no volume is left; ``vertices``
    itself (as its hull) when no vertex lies more than ``tol_m`` outside."""
    from perception.track import convex_hull

    V = np.asarray(vertices, float)
    if not len(V) or site.outside_m(V).max() <= tol_m:
        return None if len(V) < 4 else convex_hull(V)
    for nx, ny, d in site.halfplanes:
        if not len(V):
            break
        if (V[:, 0] * nx + V[:, 1] * ny + d).max() > 0.0:
            V = clip_halfspace(V, np.array([nx, ny, 0.0]), d)
            if len(V) > 64:  # keep the pairwise crossings small between cuts
                V = _hull_points(V)
    if len(V) < 4:
        return None
    out = convex_hull(V)
    if out[2] <= 1e-6:
        return None
    return out


def _hull_points(V: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        return V
