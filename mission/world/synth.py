"""Synthetic T1/T2 cities written as scene bundles (``shared/design/scene-bundle.md``):
the rehearsal world of issue 3.

The city (paper Sec. 7 uses UrbanBIS cities; here a procedural stand-in): terrain with a
gentle relief and a river, a road grid with lane markings, bridges where roads cross
the river, blocks split into lots holding low (< 40 m) and high (> 40 m) buildings with
flat, gabled, hipped and stepped roofs, parks and street trees, parked and driving
vehicles, boats. Node names carry the UrbanBIS labels (``labels.from: names``).

T1 is a *reconstruction* of the city at time T1 (``t1_lighting: baked``): half-resolution
blurred textures (10 cm per texel), its capture-time sun and shadows baked into COLOR_0,
simplified geometry (no rooftop units, smooth crowns) subdivided to ~6 m and displaced by
a smooth 0.2-0.5 m noise field. T2 is the world at time T2 (``t2_lighting: none``):
full-detail albedo (5 cm per texel) with reseeded fine detail and wear, other vehicle
positions, and the ground-truth changes: buildings added, removed, modified (raised or
extended) and an excavated area. Each change writes a closed convex hull
``changes/cNN.ply`` (added: the new volume; removed: the old; modified: the union).

Ground sampling distance assumed: 120 m above ground, 70 deg HFOV, 1280 px -> ~13 cm per
pixel (``docs/world.md``); texture detail is designed for it.
"""

from __future__ import annotations

import io
import json
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from mission.world import textures as tx

ORIGIN = {"lat": 60.1699, "lon": 24.9384, "alt": 12.0}
GRID_M = 3.0  # terrain grid spacing
PATCH_CELLS = 16  # terrain UV patches of 48 m with their own offset / rotation
T1_SUN = (150.0, 42.0)  # azimuth, elevation of the T1 capture (baked into T1)
CHANGE_CYCLE = ("added", "removed", "raised", "extended", "excavated")
CHANGE_KINDS = CHANGE_CYCLE + ("rebuilt",)
"""``rebuilt`` (opt-in, ``kinds``): a building torn down and a new one put up on a shifted
footprint that overlaps part of the old one ('modified': the ground truth is the union of
both volumes)"""


# ------------------------------------------------------------------ parts


@dataclass
class Part:
    """One glTF node / primitive: ``vertices (V, 3)``, ``faces (F, 3)``, ``uv (V, 2)``,
    ``color (V, 3)`` multiplicative tint in [0, ~1.2]; ``material`` names a texture."""

    name: str
    material: str
    vertices: np.ndarray
    faces: np.ndarray
    uv: np.ndarray
    color: np.ndarray
    subdivide: bool = True  # T1: subdivide and displace as a reconstruction
    displace: bool = True

    @staticmethod
    def merge(name: str, parts: list["Part"]) -> "Part":
        off = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Part(name, parts[0].material, np.concatenate([p.vertices for p in parts]),
                    np.concatenate([p.faces + o for p, o in zip(parts, off)]),
                    np.concatenate([p.uv for p in parts]), np.concatenate([p.color for p in parts]),
                    parts[0].subdivide, parts[0].displace)


def _uv_transform(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    th = rng.uniform(0, 2 * np.pi)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    return rot, rng.uniform(0, 1, 2)


def _planar_uv(xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    rot, off = _uv_transform(rng)
    return ((xy / tx.TILE_M) @ rot.T + off).astype(np.float32)


def _quad(p0, p1, p2, p3):
    """Vertices and two faces of a quad p0 p1 p2 p3 (counter-clockwise seen from outside)."""
    return np.array([p0, p1, p2, p3], np.float64), np.array([[0, 1, 2], [0, 2, 3]], np.int64)


def _box_part(name: str, material: str, centre, size, heading: float, tint, rng, z0: float) -> Part:
    """An oriented box (length along ``heading`` rad from +x) standing on z0."""
    import trimesh

    b = trimesh.creation.box(size)
    b.apply_translation((0, 0, size[2] / 2.0))
    c, s = math.cos(heading), math.sin(heading)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    v = np.asarray(b.vertices) @ rot.T + np.array([centre[0], centre[1], z0])
    f = np.asarray(b.faces, np.int64)
    # unshare so every face keeps flat shading and planar uv
    v = v[f].reshape(-1, 3)
    f = np.arange(len(v)).reshape(-1, 3)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.repeat(n / np.linalg.norm(n, axis=1, keepdims=True), 3, axis=0)
    side = np.abs(n[:, 2]) < 0.5
    uv = np.where(side[:, None], np.stack([v[:, 0] * -n[:, 1] + v[:, 1] * n[:, 0], v[:, 2]], 1), v[:, :2])
    uv = (uv / (tx.TILE_M * 0.25) + rng.uniform(0, 1, 2)).astype(np.float32)
    return Part(name, material, v, f, uv, np.tile(np.asarray(tint, np.float32), (len(v), 1)), subdivide=False)


# ------------------------------------------------------------------ smooth fields


class Field2:
    """A smooth, non-periodic scalar field: a sum of random plane waves (wavelengths
    ``lam`` metres). Evaluates ``(N, 2|3)`` points -> ``(N,)``."""

    def __init__(self, rng: np.random.Generator, lam: tuple[float, float], waves: int = 8, dim: int = 2):
        d = rng.standard_normal((waves, dim))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        k = 2 * np.pi / rng.uniform(*lam, waves)
        self.k = d * k[:, None]
        self.phase = rng.uniform(0, 2 * np.pi, waves)
        self.scale = math.sqrt(2.0 / waves)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        p = np.asarray(p, np.float64)[:, : self.k.shape[1]]
        return self.scale * np.sin(p @ self.k.T + self.phase).sum(axis=1)


# ------------------------------------------------------------------ layout


@dataclass
class Building:
    """A building spec: footprint polygon ``(K, 2)`` (counter-clockwise), storeys, roof."""

    id: int
    footprint: np.ndarray
    storeys: int
    roof: str  # flat | gable | hip | stepped
    facade: str
    roof_material: str
    tint: np.ndarray
    base_z: float = 0.0
    ground_z: float = 0.0
    annex: np.ndarray | None = None  # (4, 2) rectangle of an extension
    annex_storeys: int = 0

    @property
    def height(self) -> float:
        return self.storeys * tx.STOREY_M

    @property
    def top_z(self) -> float:
        extra = 0.0
        if self.roof in ("gable", "hip"):
            extra = 0.35 * self._short_side()
        return self.ground_z + self.height + extra

    def _short_side(self) -> float:
        fp = self.footprint
        return float(min(np.ptp(fp[:, 0]), np.ptp(fp[:, 1])))


@dataclass
class Layout:
    size: float
    roads_x: list[tuple[float, float]]  # (y centre, width) of roads running along x
    roads_y: list[tuple[float, float]]  # (x centre, width) of roads running along y
    river: tuple[float, float, float, float] | None  # y0, amplitude, wavelength, half width
    lots: list[tuple[np.ndarray, str]] = field(default_factory=list)  # ((4,) x0 y0 x1 y1, kind)
    buildings: list[Building] = field(default_factory=list)
    trees: list[tuple[float, float, float, float]] = field(default_factory=list)  # x, y, radius, height
    parking: list[np.ndarray] = field(default_factory=list)
    pits: list[np.ndarray] = field(default_factory=list)  # x0 y0 x1 y1 of each excavation (T2)
    pit_depth: float = 5.0
    relief_m: float = 0.0  # rise of the hillside the site stands on (0: the gentle relief only)
    base_z: float = 0.0  # height of the ground at the site's low side above the origin

    def river_y(self, x: np.ndarray) -> np.ndarray:
        y0, a, lam, _ = self.river
        return y0 + a * np.sin(2 * np.pi * np.asarray(x) / lam)


class Terrain:
    """Height ``z(x, y)``: a gentle relief minus the river bed (and the pits in T2), on a
    hillside rising ``layout.relief_m`` over the site (a smooth ramp and a hill), lifted by
    ``layout.base_z`` (real city data: the ground is seldom flat, nor at the origin)."""

    def __init__(self, layout: Layout, rng: np.random.Generator):
        self.layout = layout
        self.relief = Field2(rng, (180.0, 420.0), waves=6)
        self.pits: list[np.ndarray] = []
        if layout.relief_m > 0:  # drawn after the relief: a flat site's terrain is unchanged
            a = rng.uniform(0, 2 * np.pi)
            self._ramp_dir = np.array([math.cos(a), math.sin(a)])
            self._hill_c = rng.uniform(-0.3, 0.3, 2) * layout.size
            self._hill_r = layout.size * rng.uniform(0.2, 0.35)

    def hillside(self, xy: np.ndarray) -> np.ndarray:
        """``(N,)`` rise in [0, ~1] x ``relief_m``: 60 % a smoothstep ramp across the site,
        40 % a round hill."""
        lay = self.layout
        if lay.relief_m <= 0:
            return np.zeros(len(xy))
        t = np.clip(xy @ self._ramp_dir / lay.size + 0.5, 0.0, 1.0)
        ramp = t * t * (3 - 2 * t)
        hill = np.exp(-((xy - self._hill_c) ** 2).sum(1) / (2 * self._hill_r ** 2))
        return lay.relief_m * (0.6 * ramp + 0.4 * hill)

    def base(self, xy: np.ndarray) -> np.ndarray:
        return 0.8 * self.relief(xy) + self.hillside(xy) + self.layout.base_z

    def river_depth(self, xy: np.ndarray) -> np.ndarray:
        lay = self.layout
        if lay.river is None:
            return np.zeros(len(xy))
        d = np.abs(xy[:, 1] - lay.river_y(xy[:, 0]))
        w = lay.river[3]
        return 4.0 * np.clip((w + 6.0 - d) / 6.0, 0.0, 1.0) ** 1.5

    def pit_depth(self, xy: np.ndarray) -> np.ndarray:
        out = np.zeros(len(xy))
        for x0, y0, x1, y1 in self.pits:
            inside = np.minimum.reduce([xy[:, 0] - x0, x1 - xy[:, 0], xy[:, 1] - y0, y1 - xy[:, 1]])
            out = np.maximum(out, self.layout.pit_depth * np.clip(inside / 5.0, 0.0, 1.0))
        return out

    def __call__(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        z = self.base(xy) - self.river_depth(xy)
        if self.layout.river is not None:  # the bed stays >= 2 m under the water
            d = np.abs(xy[:, 1] - self.layout.river_y(xy[:, 0]))
            cap = self.water_level - 2.0 + 4.0 * np.clip((d - self.layout.river[3]) / 6.0, 0.0, 1.0)
            z = np.where(d < self.layout.river[3] + 6.0, np.minimum(z, cap), z)
        return z - self.pit_depth(xy)

    @property
    def water_level(self) -> float:
        if getattr(self, "_wl", None) is None:
            lay = self.layout
            x = np.linspace(-lay.size / 2, lay.size / 2, 200)
            xy = np.stack([x, lay.river_y(x)], 1)
            self._wl = float(self.base(xy).min() - 1.2)
        return self._wl


def _split_lots(rect: np.ndarray, rng: np.random.Generator, max_side: float) -> list[np.ndarray]:
    x0, y0, x1, y1 = rect
    w, h = x1 - x0, y1 - y0
    if max(w, h) <= max_side:
        return [rect]
    t = rng.uniform(0.38, 0.62)
    if w >= h:
        xm = x0 + t * w
        return _split_lots(np.array([x0, y0, xm, y1]), rng, max_side) + _split_lots(np.array([xm, y0, x1, y1]), rng, max_side)
    ym = y0 + t * h
    return _split_lots(np.array([x0, y0, x1, ym]), rng, max_side) + _split_lots(np.array([x0, ym, x1, y1]), rng, max_side)


def _road_positions(size: float, rng: np.random.Generator) -> list[tuple[float, float]]:
    out, p = [], -size / 2 + rng.uniform(45, 90)
    while p < size / 2 - 40:
        out.append((p, float(rng.choice([10.0, 12.0, 12.0, 16.0]))))
        p += rng.uniform(95, 140)
    return out


def _rect(x0, y0, x1, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], np.float64)


def _building_for_lot(bid: int, lot: np.ndarray, rng: np.random.Generator, size: float, tall_bias: float = 0.0) -> Building | None:
    x0, y0, x1, y1 = lot
    s = rng.uniform(2.0, 5.0)
    fx0, fy0, fx1, fy1 = x0 + s, y0 + s, x1 - s, y1 - s
    w, h = fx1 - fx0, fy1 - fy0
    if min(w, h) < 9.0:
        return None
    centre_d = math.hypot((x0 + x1) / 2, (y0 + y1) / 2) / (size / 2)
    tall = rng.random() < (0.16 + tall_bias) * (1.4 - centre_d) and min(w, h) >= 16.0
    tint = rng.uniform(0.93, 1.07, 3) * rng.uniform(0.82, 1.12)
    if tall:
        side = min(w, h, rng.uniform(20, 34))
        cx, cy = (fx0 + fx1) / 2, (fy0 + fy1) / 2
        tw, th = min(w, side * rng.uniform(1.0, 1.5)), side
        if w < h:
            tw, th = th, tw
        fp = _rect(cx - tw / 2, cy - th / 2, cx + tw / 2, cy + th / 2)
        return Building(bid, fp, int(rng.integers(14, 30)), str(rng.choice(["flat", "stepped"])),
                        str(rng.choice(["facade_glass", "facade_glass", "facade_plaster"])), "roof_flat", tint)
    storeys = int(rng.integers(2, 9))
    fp = _rect(fx0, fy0, fx1, fy1)
    if min(w, h) < 24 and storeys <= 4 and rng.random() < 0.75:
        roof = str(rng.choice(["gable", "hip"]))
        return Building(bid, fp, storeys, roof, str(rng.choice(["facade_plaster", "facade_brick"])),
                        str(rng.choice(["roof_tile", "roof_tile", "roof_metal"])), tint)
    if rng.random() < 0.3 and min(w, h) > 18:  # L shape: a corner cut away
        cw, ch = w * rng.uniform(0.35, 0.55), h * rng.uniform(0.35, 0.55)
        fp = np.array([[fx0, fy0], [fx1, fy0], [fx1, fy1 - ch], [fx1 - cw, fy1 - ch], [fx1 - cw, fy1], [fx0, fy1]])
    return Building(bid, fp, storeys, "flat", str(rng.choice(["facade_plaster", "facade_brick"])),
                    str(rng.choice(["roof_flat", "roof_flat", "roof_metal"])), tint)


def make_layout(size: float, rng: np.random.Generator, *, river: bool = True) -> Layout:
    """Roads, river, lots and T1 buildings / trees / parking of a ``size`` m square site."""
    half = size / 2
    lay = Layout(size, _road_positions(size, rng), _road_positions(size, rng), None)
    if river and size >= 150:
        lay.river = (float(rng.uniform(-0.25, 0.25) * size), float(rng.uniform(4, 10)), float(rng.uniform(250, 500)),
                     float(rng.uniform(12, 20)))
        # roads along x must not run in the river
        ry = lay.river[0]
        lay.roads_x = [r for r in lay.roads_x if abs(r[0] - ry) > lay.river[3] + lay.river[1] + 25]
    xs = [-half] + [c for c, _ in lay.roads_y] + [half]
    ws_x = [0.0] + [w for _, w in lay.roads_y] + [0.0]
    ys = [-half] + [c for c, _ in lay.roads_x] + [half]
    ws_y = [0.0] + [w for _, w in lay.roads_x] + [0.0]
    sidewalk = 4.0
    bid = 0
    for i in range(len(xs) - 1):
        for j in range(len(ys) - 1):
            bx0 = xs[i] + ws_x[i] / 2 + sidewalk
            bx1 = xs[i + 1] - ws_x[i + 1] / 2 - sidewalk
            by0 = ys[j] + ws_y[j] / 2 + sidewalk
            by1 = ys[j + 1] - ws_y[j + 1] / 2 - sidewalk
            if bx1 - bx0 < 12 or by1 - by0 < 12:
                continue
            pieces = [(by0, by1)]
            if lay.river is not None:
                xx = np.linspace(bx0, bx1, 20)
                ry = lay.river_y(xx)
                c0, c1 = ry.min() - lay.river[3] - 14, ry.max() + lay.river[3] + 14
                pieces = [(a, b) for a, b in ((by0, min(by1, c0)), (max(by0, c1), by1)) if b - a > 12]
                if c0 < by1 and c1 > by0:  # riverside park
                    for x in np.arange(bx0 + 4, bx1 - 4, 9.0):
                        for side in (c0 + 5, c1 - 5):
                            if rng.random() < 0.6:
                                lay.trees.append((x + rng.uniform(-2, 2), side + rng.uniform(-2, 2), rng.uniform(2.5, 4.5), rng.uniform(7, 13)))
            for a, b in pieces:
                block = np.array([bx0, a, bx1, b])
                park_block = rng.random() < 0.08
                for lot in _split_lots(block, rng, rng.uniform(38, 60)):
                    r = rng.random()
                    kind = "park" if park_block or r < 0.09 else "parking" if r < 0.18 else "vacant" if r < 0.25 else "building"
                    if kind == "building":
                        b_ = _building_for_lot(bid, lot, rng, size)
                        if b_ is None:
                            kind = "paved"
                        else:
                            lay.buildings.append(b_)
                            bid += 1
                    lay.lots.append((lot, kind))
                    if kind == "park":
                        area = (lot[2] - lot[0]) * (lot[3] - lot[1])
                        for _ in range(int(area / 90)):
                            lay.trees.append((rng.uniform(lot[0] + 3, lot[2] - 3), rng.uniform(lot[1] + 3, lot[3] - 3),
                                              rng.uniform(2.0, 5.0), rng.uniform(6, 16)))
                    elif kind == "parking":
                        lay.parking.append(lot)
    # street trees along the sidewalks of y-roads and x-roads
    for c, w in lay.roads_y:
        for y in np.arange(-half + 5, half - 5, 11.0):
            for sgn in (-1, 1):
                if rng.random() < 0.45:
                    lay.trees.append((c + sgn * (w / 2 + 2.2), y + rng.uniform(-2, 2), rng.uniform(2.0, 3.5), rng.uniform(6, 11)))
    for c, w in lay.roads_x:
        for x in np.arange(-half + 5, half - 5, 11.0):
            for sgn in (-1, 1):
                if rng.random() < 0.45:
                    lay.trees.append((x + rng.uniform(-2, 2), c + sgn * (w / 2 + 2.2), rng.uniform(2.0, 3.5), rng.uniform(6, 11)))
    if lay.river is not None:  # no street trees in the river
        yr = lay.river_y(np.array([t[0] for t in lay.trees])) if lay.trees else np.zeros(0)
        lay.trees = [t for t, y in zip(lay.trees, yr) if abs(t[1] - y) > lay.river[3] + 4]
    # trees never inside a building footprint
    lay.trees = _clear_of(lay.trees, [b.footprint for b in lay.buildings])
    return lay


def _clear_of(trees: list[tuple[float, float, float, float]], footprints: list[np.ndarray],
              margin_m: float = 1.0) -> list[tuple[float, float, float, float]]:
    """The ``trees`` whose crown (radius plus ``margin_m``) reaches the bounding box of no
    polygon of ``footprints``: no tree grows inside a building, and a site is cleared
    before a building goes up on it."""
    if not trees or not len(footprints):
        return list(trees)
    boxes = np.array([[f[:, 0].min(), f[:, 1].min(), f[:, 0].max(), f[:, 1].max()] for f in map(np.asarray, footprints)])
    keep = []
    for t in trees:
        m = margin_m + t[2]
        inside = (boxes[:, 0] - m < t[0]) & (t[0] < boxes[:, 2] + m) & (boxes[:, 1] - m < t[1]) & (t[1] < boxes[:, 3] + m)
        if not inside.any():
            keep.append(t)
    return keep


# ------------------------------------------------------------------ changes


@dataclass
class Change:
    id: str
    kind: str  # added | removed | modified
    what: str  # added | removed | raised | extended | excavated | rebuilt
    building: int | None
    hull: tuple[np.ndarray, np.ndarray] | None = None
    pit: np.ndarray | None = None  # an excavation's x0 y0 x1 y1


def _blockers(b: Building, others: list[Building], lay: "Layout"):
    """What new construction for building ``b`` must stay clear of: the footprints of the
    other buildings, the roads (2 m wider), the river (8 m wider); and the site, 2 m in
    from its border (shapely geometries)."""
    import shapely.geometry as sg

    h = lay.size / 2
    blockers = [sg.Polygon(o.footprint) for o in others if o.id != b.id]
    blockers += [sg.box(-h, c - w / 2 - 2, h, c + w / 2 + 2) for c, w in lay.roads_x]
    blockers += [sg.box(c - w / 2 - 2, -h, c + w / 2 + 2, h) for c, w in lay.roads_y]
    if lay.river is not None:
        xs = np.linspace(-h, h, 80)
        ry = lay.river_y(xs)
        wr = lay.river[3] + 8
        blockers.append(sg.Polygon(np.concatenate([np.stack([xs, ry - wr], 1), np.stack([xs, ry + wr], 1)[::-1]])))
    site = sg.box(-h + 2, -h + 2, h - 2, h - 2)
    return blockers, site


def _annex_for(b: Building, others: list[Building], lay: "Layout") -> np.ndarray | None:
    """A rectangular extension (6-14 m deep) on one of the building's walls (longest
    first), or None where every candidate would touch another building, a road, the
    river or the site border."""
    import shapely.geometry as sg

    fp = b.footprint
    x, y = fp[:, 0], fp[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:
        fp = fp[::-1]
    edges = sorted([(fp[i], fp[(i + 1) % len(fp)]) for i in range(len(fp))], key=lambda e: -float(np.linalg.norm(e[1] - e[0])))
    blockers, site = _blockers(b, others, lay)
    base_ext = float(np.random.default_rng(b.id).uniform(10, 14))
    for a, c in edges[:4]:
        L = float(np.linalg.norm(c - a))
        if L < 8:
            continue
        t = (c - a) / L
        n = np.array([t[1], -t[0]])  # outward for a counter-clockwise footprint
        for ext in (base_ext, 9.0, 6.5):
            annex = np.array([a, a + n * ext, c + n * ext, c])  # counter-clockwise
            poly = sg.Polygon(annex).buffer(1.5)
            if site.contains(poly) and not any(poly.intersects(o) for o in blockers):
                return annex
    return None


def _rebuilt_for(b: Building, others: list[Building], lay: "Layout") -> np.ndarray | None:
    """The footprint of the building put up in place of ``b``: its bounding rectangle,
    70-90 % as long, shifted along its long side by 35-50 % of that side, so that it overlaps
    part of the old footprint and stands partly beside it (both directions, then the short
    side, are tried); None where every candidate would touch another building, a road, the
    river or the site border."""
    import shapely.geometry as sg

    r = np.random.default_rng([b.id, 7])
    x0, y0 = b.footprint.min(0)
    x1, y1 = b.footprint.max(0)
    blockers, site = _blockers(b, others, lay)
    shrink, frac = float(r.uniform(0.7, 0.9)), float(r.uniform(0.35, 0.5))
    axes = [0, 1] if (x1 - x0) >= (y1 - y0) else [1, 0]
    for ax in axes:
        lo, hi = np.array([x0, y0]), np.array([x1, y1])
        L = hi[ax] - lo[ax]
        for sign in (1.0, -1.0) if r.random() < 0.5 else (-1.0, 1.0):
            a, c = lo.copy(), hi.copy()
            c[ax] = a[ax] + shrink * L
            shift = sign * frac * L + (0.0 if sign > 0 else (1 - shrink) * L)
            a[ax] += shift
            c[ax] += shift
            poly = sg.box(a[0], a[1], c[0], c[1])
            if site.contains(poly.buffer(1.5)) and not any(poly.buffer(1.5).intersects(o) for o in blockers):
                return _rect(a[0], a[1], c[0], c[1])
    return None


def plan_changes(lay: Layout, n_changes: int, rng: np.random.Generator,
                 kinds: tuple[str, ...] = CHANGE_CYCLE) -> tuple[list[Building], list[Change]]:
    """Choose the ground-truth changes, cycling through ``kinds`` (of ``CHANGE_KINDS``);
    returns the T2 building list and the changes (hulls are filled in once geometry exists)."""
    t2 = [replace(b) for b in lay.buildings]
    changes: list[Change] = []
    used: set[int] = set()
    gone: list[Building] = []  # T1 buildings removed so far
    free_lots = [i for i, (lot, kind) in enumerate(lay.lots) if kind in ("vacant", "paved", "park", "parking")
                 and min(lot[2] - lot[0], lot[3] - lot[1]) >= 22]
    rng.shuffle(free_lots)
    next_id = max([b.id for b in lay.buildings], default=-1) + 1
    order = [lay.buildings[k].id for k in rng.permutation(len(lay.buildings))]  # T1 buildings only

    def pick(pred) -> Building | None:
        by_id = {b.id: b for b in t2}
        for k in order:
            b = by_id.get(k)
            if b is not None and b.id not in used and pred(b):
                used.add(b.id)
                return b
        return None

    for i in range(n_changes):
        what = kinds[i % len(kinds)]
        cid = f"c{i + 1:02d}"
        if what in ("added", "excavated"):
            if not free_lots:
                what = "removed"
            else:
                li = free_lots.pop()
                lot, kind = lay.lots[li]
                if what == "added":
                    nb = None
                    for _ in range(20):
                        nb = _building_for_lot(next_id, lot, rng, lay.size, tall_bias=0.2 if i % 2 else 0.0)
                        if nb is not None:
                            break
                    if nb is None:
                        what = "removed"
                    else:
                        lay.lots[li] = (lot, "vacant")
                        t2.append(nb)
                        changes.append(Change(cid, "added", "added", nb.id))
                        next_id += 1
                        continue
                else:
                    lay.lots[li] = (lot, "site")
                    x0, y0, x1, y1 = lot
                    m = 4.0
                    lay.pits.append(np.array([x0 + m, y0 + m, x1 - m, y1 - m]))
                    lay.parking = [p for p in lay.parking if not np.allclose(p, lot)]
                    lay.trees = [t for t in lay.trees if not (x0 - 3 < t[0] < x1 + 3 and y0 - 3 < t[1] < y1 + 3)]
                    changes.append(Change(cid, "removed", "excavated", None, pit=lay.pits[-1]))
                    continue
        if what == "rebuilt":
            new_fp: dict[int, np.ndarray | None] = {}  # each candidate's footprint, drawn once
            b = pick(lambda b: b.annex is None and new_fp.setdefault(b.id, _rebuilt_for(b, t2 + gone, lay)) is not None)
            if b is not None:
                b.footprint = new_fp[b.id]
                b.storeys = max(2, b.storeys + int(rng.choice([-1, 1])) * int(rng.integers(2, 6)))
                b.roof, b.roof_material = "flat", "roof_flat"
                changes.append(Change(cid, "modified", "rebuilt", b.id))
                continue
            what = "removed"
        if what == "raised":
            b = pick(lambda b: b.roof == "flat" and b.storeys < 25)
            if b is not None:
                b.storeys += int(rng.integers(3, 6))
                changes.append(Change(cid, "modified", "raised", b.id))
                continue
            what = "removed"
        if what == "extended":
            # a removed neighbour's lot blocks an annex as the building did: one built into
            # it would fill the old volume the removal's ground truth holds (12 of 38
            # annexes over seeds 30-49, most of them in perimeter blocks, undetectable)
            b = pick(lambda b: b.annex is None and _annex_for(b, t2 + gone, lay) is not None)
            if b is not None:
                b.annex = _annex_for(b, t2 + gone, lay)
                b.annex_storeys = max(2, b.storeys - int(rng.integers(0, 3))) if b.roof == "flat" else max(2, b.storeys)
                changes.append(Change(cid, "modified", "extended", b.id))
                continue
            what = "removed"
        if what == "removed":
            b = pick(lambda b: True)
            if b is None:
                continue
            t2 = [x for x in t2 if x.id != b.id]
            gone.append(b)
            changes.append(Change(cid, "removed", "removed", b.id))
    # keep the extension clear: drop trees and neighbours' overlap is avoided by the lot setbacks
    for b in t2:
        if b.annex is not None:
            a0, a1 = b.annex.min(0) - 1.5, b.annex.max(0) + 1.5
            lay.trees = [t for t in lay.trees if not (a0[0] < t[0] < a1[0] and a0[1] < t[1] < a1[1])]
    return t2, changes


# ------------------------------------------------------------------ geometry


def _prism(poly: np.ndarray, z0: float, z1: float, rng, with_top: bool = True) -> tuple[list, list]:
    """Walls (and flat top) of an extruded polygon; returns (facade pieces, roof pieces)
    as lists of (vertices, faces, uv)."""
    import shapely.geometry as sg
    import trimesh

    walls, roofs = [], []
    x, y = poly[:, 0], poly[:, 1]
    if np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)) < 0:  # make it counter-clockwise
        poly = poly[::-1]
    k = len(poly)
    u0 = rng.uniform(0, tx.TILE_M)
    acc = 0.0
    vbase = (z0 - rng.integers(0, 16) * tx.STOREY_M) / tx.TILE_M
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        L = float(np.linalg.norm(b - a))
        v, f = _quad((a[0], a[1], z0), (b[0], b[1], z0), (b[0], b[1], z1), (a[0], a[1], z1))
        uv = np.array([[acc, 0], [acc + L, 0], [acc + L, z1 - z0], [acc, z1 - z0]]) + [u0, 0]
        uv = uv / tx.TILE_M + [0, (z0 / tx.TILE_M) - vbase]
        walls.append((v, f, uv.astype(np.float32)))
        acc += L
    if with_top:
        v2, f2 = trimesh.creation.triangulate_polygon(sg.Polygon(poly))
        v3 = np.column_stack([v2, np.full(len(v2), z1)])
        if np.cross(v3[f2[0, 1]] - v3[f2[0, 0]], v3[f2[0, 2]] - v3[f2[0, 0]])[2] < 0:
            f2 = f2[:, ::-1]
        roofs.append((v3, np.asarray(f2, np.int64), _planar_uv(v2, rng)))
    return walls, roofs


def _pitched(fp: np.ndarray, z0: float, z1: float, kind: str, rng) -> tuple[list, list]:
    """Walls + gable or hip roof over a rectangle footprint."""
    x0, y0 = fp.min(0)
    x1, y1 = fp.max(0)
    along_x = (x1 - x0) >= (y1 - y0)
    short = min(x1 - x0, y1 - y0)
    rh = 0.35 * short
    walls, _ = _prism(fp, z0, z1, rng, with_top=False)
    roofs = []
    if along_x:
        ym = (y0 + y1) / 2
        inset = short / 2 if kind == "hip" else 0.0
        r0, r1 = (x0 + inset, ym, z1 + rh), (x1 - inset, ym, z1 + rh)
        slopes = [((x0, y0, z1), (x1, y0, z1), r1, r0), ((x1, y1, z1), (x0, y1, z1), r0, r1)]
        ends = [((x0, y1, z1), (x0, y0, z1), r0), ((x1, y0, z1), (x1, y1, z1), r1)]
    else:
        xm = (x0 + x1) / 2
        inset = short / 2 if kind == "hip" else 0.0
        r0, r1 = (xm, y0 + inset, z1 + rh), (xm, y1 - inset, z1 + rh)
        slopes = [((x1, y0, z1), (x1, y1, z1), r1, r0), ((x0, y1, z1), (x0, y0, z1), r0, r1)]
        ends = [((x0, y0, z1), (x1, y0, z1), r0), ((x1, y1, z1), (x0, y1, z1), r1)]
    rot, off = _uv_transform(rng)
    for q in slopes:
        v, f = _quad(*q)
        roofs.append((v, f, ((v[:, :2] / tx.TILE_M) @ rot.T + off).astype(np.float32)))
    for t in ends:
        v = np.array(t, np.float64)
        f = np.array([[0, 1, 2]], np.int64)
        if kind == "hip":
            roofs.append((v, f, ((v[:, :2] / tx.TILE_M) @ rot.T + off).astype(np.float32)))
        else:
            horiz = np.linalg.norm(v[:, :2] - v[0, :2], axis=1)
            walls.append((v, f, (np.stack([horiz, v[:, 2] - z0], 1) / tx.TILE_M).astype(np.float32)))
    return walls, roofs


def building_parts(b: Building, terrain: Terrain, rng: np.random.Generator, detailed: bool) -> list[Part]:
    """Facade and roof parts of a building (T2: ``detailed`` adds rooftop units)."""
    pts = np.concatenate([b.footprint] + ([b.annex] if b.annex is not None else []))
    gz = terrain(pts)
    b.ground_z = float(terrain(b.footprint).mean())
    b.base_z = float(gz.min() - 0.6)
    z1 = b.ground_z + b.height
    walls, roofs, units = [], [], []
    if b.roof in ("gable", "hip"):
        w, r = _pitched(b.footprint, b.base_z, z1, b.roof, rng)
    elif b.roof == "stepped":
        fp = b.footprint
        c = fp.mean(0)
        upper = c + (fp - c) * 0.68
        zs = b.ground_z + tx.STOREY_M * max(3, int(b.storeys * 0.6))
        w, r = _prism(fp, b.base_z, zs, rng)
        w2, r2 = _prism(upper, zs - 0.01, z1, rng)
        w, r = w + w2, r + r2
    else:
        w, r = _prism(b.footprint, b.base_z, z1, rng)
    walls += w
    roofs += r
    if b.annex is not None:
        za = b.ground_z + b.annex_storeys * tx.STOREY_M
        w, r = _prism(b.annex, b.base_z, za, rng)
        walls += w
        roofs += r
    if detailed and b.roof in ("flat", "stepped"):
        lo, hi = b.footprint.min(0) + 3, b.footprint.max(0) - 3
        top = z1
        for _ in range(int(rng.integers(1, 4))):
            if np.any(hi - lo < 4):
                break
            c = rng.uniform(lo, hi)
            units.append(_box_part("", "roof_unit", c, (rng.uniform(1.5, 3.0), rng.uniform(1.2, 2.2), rng.uniform(1.0, 1.8)),
                                   float(rng.choice([0, np.pi / 2])), (1, 1, 1), rng, top))
    parts = []
    name = f"building_{b.id:04d}"
    for kind, pieces, mat in (("facade", walls, b.facade), ("roof", roofs, b.roof_material)):
        v = np.concatenate([p[0] for p in pieces])
        off = np.cumsum([0] + [len(p[0]) for p in pieces[:-1]])
        f = np.concatenate([p[1] + o for p, o in zip(pieces, off)])
        uv = np.concatenate([p[2] for p in pieces])
        parts.append(Part(f"{name}_{kind}", mat, v, f, uv, np.tile(b.tint.astype(np.float32), (len(v), 1))))
    if units:
        u = Part.merge(f"{name}_rooftop", units)
        u.subdivide = False
        parts.append(u)
    return parts


def building_volume_points(b: Building, terrain: Terrain, seed: int) -> np.ndarray:
    """``(N, 3)`` corner points of the building's volume (rooftop units included) from
    ground to roof: the hull input. ``seed`` is the world seed (same units as in T2)."""
    parts = building_parts(replace(b), terrain, np.random.default_rng([seed, 1000 + b.id]), detailed=True)
    return np.concatenate([p.vertices for p in parts])  # walls start 0.6 m under the ground


def terrain_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator, t2: bool) -> list[Part]:
    """The terrain grid (3 m), split by ground class, in 48 m UV patches."""
    half = lay.size / 2
    n = int(math.ceil(lay.size / GRID_M))
    xs = np.linspace(-half, half, n + 1)
    cls_names = ["paved", "grass", "soil", "mud"]
    # class of each cell centre
    cc = (xs[:-1] + xs[1:]) / 2
    cy, cx = np.meshgrid(cc, cc, indexing="ij")
    cls = np.zeros(cx.shape, np.int8)
    crng = np.random.default_rng(int(rng.integers(1 << 31)))
    for lot, kind in lay.lots:
        m = (cx >= lot[0]) & (cx <= lot[2]) & (cy >= lot[1]) & (cy <= lot[3])
        if kind == "park":
            cls[m] = 1
        elif kind == "vacant":
            cls[m] = 1 if crng.random() < 0.6 else 2
        elif kind == "site":
            cls[m] = 2
    flat = np.stack([cx.ravel(), cy.ravel()], 1)
    if lay.river is not None:
        rd = terrain.river_depth(flat).reshape(cx.shape)
        riverside = np.abs(cy - lay.river_y(cx)) < lay.river[3] + 14
        cls[riverside & (cls == 0)] = 1
        cls[rd > 0.8] = 3
    parts: dict[int, list[Part]] = {k: [] for k in range(4)}
    gy, gx = np.meshgrid(xs, xs, indexing="ij")
    gz = terrain(np.stack([gx.ravel(), gy.ravel()], 1)).reshape(gx.shape)
    for pi in range(0, n, PATCH_CELLS):
        for pj in range(0, n, PATCH_CELLS):
            sl = cls[pi:pi + PATCH_CELLS, pj:pj + PATCH_CELLS]
            for k in np.unique(sl):
                ii, jj = np.nonzero(sl == k)
                ii, jj = ii + pi, jj + pj
                # vertex grid of the patch
                vi0, vj0 = pi, pj
                ni = min(PATCH_CELLS, n - pi) + 1
                nj = min(PATCH_CELLS, n - pj) + 1
                vx = gx[vi0:vi0 + ni, vj0:vj0 + nj].ravel()
                vy = gy[vi0:vi0 + ni, vj0:vj0 + nj].ravel()
                vz = gz[vi0:vi0 + ni, vj0:vj0 + nj].ravel()
                li, lj = ii - vi0, jj - vj0
                a = li * nj + lj
                b_ = a + 1
                c = a + nj + 1
                d = a + nj
                f = np.concatenate([np.stack([a, b_, c], 1), np.stack([a, c, d], 1)])
                used, inv = np.unique(f, return_inverse=True)
                v = np.stack([vx, vy, vz], 1)[used]
                parts[int(k)].append(Part("", cls_names[k], v, inv.reshape(-1, 3), _planar_uv(v[:, :2], rng),
                                          np.ones((len(v), 3), np.float32), subdivide=False))
    out = []
    for k, plist in parts.items():
        if plist:
            out.append(Part.merge(f"terrain_{cls_names[k]}", plist))
    return out


def road_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator) -> tuple[list[Part], list[Part]]:
    """Road strips draped on the terrain (label terrain) and bridge decks (label bridge)."""
    half = lay.size / 2
    roads, bridges = [], []
    for axis, rlist, lift in ((0, lay.roads_x, 0.14), (1, lay.roads_y, 0.22)):
        for c, w in rlist:
            s = np.arange(-half, half + 0.01, GRID_M)
            across = np.linspace(-w / 2, w / 2, max(2, int(math.ceil(w / 4.0)) + 1))
            ss, aa = np.meshgrid(s, across, indexing="ij")
            if axis == 0:
                xy = np.stack([ss.ravel(), (c + aa).ravel()], 1)
            else:
                xy = np.stack([(c + aa).ravel(), ss.ravel()], 1)
            z = terrain.base(xy) + lift
            wet = terrain.river_depth(xy).reshape(ss.shape).max(axis=1) > 0.02
            v = np.column_stack([xy, z])
            na = len(across)
            uv = np.stack([(aa.ravel() + w / 2) / w, ss.ravel() / tx.TILE_M + rng.uniform(0, 1)], 1).astype(np.float32)
            fl = []
            for i in range(len(s) - 1):
                if wet[i] or wet[i + 1]:
                    continue
                for j in range(na - 1):
                    a = i * na + j
                    q = [a, a + na, a + na + 1, a + 1] if axis == 0 else [a, a + 1, a + na + 1, a + na]
                    fl += [[q[0], q[1], q[2]], [q[0], q[2], q[3]]]
            if fl:
                f = np.array(fl, np.int64)
                nrm = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])[:, 2]
                f[nrm < 0] = f[nrm < 0][:, ::-1]
                roads.append(Part("", "asphalt", v, f, uv, np.ones((len(v), 3), np.float32), subdivide=False))
            if axis == 1 and wet.any():
                ws = s[wet]
                y0, y1 = ws.min() - 6.0, ws.max() + 6.0
                xy_ends = np.array([[c, y0], [c, y1]])
                ztop = float(terrain.base(xy_ends).max() + lift + 0.35)
                deck = _box_part(f"bridge_{len(bridges):02d}", "concrete", (c, (y0 + y1) / 2), (w + 2.0, y1 - y0, 1.4),
                                 0.0, (1, 1, 1), rng, ztop - 1.4)
                deck.subdivide = True
                bridges.append(deck)
                for sgn in (-1, 1):  # parapets
                    par = _box_part(f"bridge_{len(bridges) - 1:02d}", "concrete", (c + sgn * (w / 2 + 0.7), (y0 + y1) / 2),
                                    (0.4, y1 - y0, 1.1), 0.0, (0.9, 0.9, 0.9), rng, ztop)
                    bridges.append(par)
    merged_b = []
    by_name: dict[str, list[Part]] = {}
    for b in bridges:
        by_name.setdefault(b.name, []).append(b)
    for name, pl in by_name.items():
        p = Part.merge(name, pl)
        p.subdivide = True
        merged_b.append(p)
    return ([Part.merge("terrain_road", roads)] if roads else []), merged_b


def water_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator) -> list[Part]:
    if lay.river is None:
        return []
    half = lay.size / 2
    x = np.arange(-half, half + 0.01, GRID_M * 2)
    w = lay.river[3] + 6.0
    yc = lay.river_y(x)
    zl = terrain.water_level
    v = np.concatenate([np.stack([x, yc - w, np.full_like(x, zl)], 1), np.stack([x, yc + w, np.full_like(x, zl)], 1)])
    n = len(x)
    f = np.array([[i, i + 1, n + i + 1] for i in range(n - 1)] + [[i, n + i + 1, n + i] for i in range(n - 1)], np.int64)
    return [Part("water_river", "river", v, f, _planar_uv(v[:, :2], rng), np.ones((len(v), 3), np.float32), subdivide=False, displace=False)]


def tree_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator, detailed: bool, growth: float = 1.0,
               cleared: list[np.ndarray] = ()) -> list[Part]:
    """Tree crowns (lumpy ellipsoids) and trunks, merged per ~100 m cell; none on the
    sites of ``cleared`` (footprints of the buildings T2 adds, ``_clear_of``)."""
    import trimesh

    trees = _clear_of(lay.trees, list(cleared))
    if not trees:
        return []
    ico = trimesh.creation.icosphere(subdivisions=1)
    iv, iface = np.asarray(ico.vertices), np.asarray(ico.faces, np.int64)
    cells: dict[tuple[int, int], list[Part]] = {}
    tr = np.asarray(trees)
    gz = terrain(tr[:, :2])
    for (x, y, r, h), z in zip(trees, gz):
        tr_rng = np.random.default_rng([int(abs(x) * 100), int(abs(y) * 100)])  # same tree in T1 and T2
        r = r * growth
        # T2: lumpy crowns; T1 (a reconstruction): smooth blobs
        lump = 1.0 + (0.14 if detailed else 0.03) * tr_rng.standard_normal(len(iv))
        crown_h = max(2.5, (h - 2.0) * 0.9)
        v = iv * lump[:, None] * np.array([r, r, crown_h / 2])
        v += (x, y, z + h - crown_h / 2)
        tint = np.array([0.9, 1.0, 0.85], np.float32) * tr_rng.uniform(0.8, 1.15, 3).astype(np.float32)
        crown = Part("", "foliage", v, iface, _planar_uv(v[:, :2] + v[:, 2:3] * 0.7, tr_rng),
                     np.tile(tint, (len(v), 1)), subdivide=False)
        trunk = _box_part("", "bark", (x, y), (0.45, 0.45, h - crown_h + 0.5), 0.0, (1, 1, 1), tr_rng, z - 0.3)
        key = (int((x + lay.size) // 100), int((y + lay.size) // 100))
        cells.setdefault(key, []).extend([crown, trunk])
    out = []
    for k, plist in sorted(cells.items()):
        crowns = [p for p in plist if p.material == "foliage"]
        trunks = [p for p in plist if p.material == "bark"]
        out.append(Part.merge(f"vegetation_crowns_{k[0]:02d}{k[1]:02d}", crowns))
        out.append(Part.merge(f"vegetation_trunks_{k[0]:02d}{k[1]:02d}", trunks))
        out[-1].subdivide = out[-2].subdivide = False
    return out


CAR_COLOURS = np.array([[0.9, 0.9, 0.9], [0.1, 0.1, 0.12], [0.55, 0.56, 0.58], [0.7, 0.12, 0.1], [0.15, 0.25, 0.55],
                        [0.85, 0.85, 0.8], [0.3, 0.3, 0.32], [0.75, 0.65, 0.2]], np.float32)


def vehicle_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator) -> list[Part]:
    """Cars and buses on the road lanes and in parking lots, one node each."""
    half = lay.size / 2
    spots = []
    for axis, rlist in ((0, lay.roads_x), (1, lay.roads_y)):
        for c, w in rlist:
            for lane in (-w / 4, w / 4):
                s = -half + rng.uniform(0, 20)
                while s < half - 5:
                    bus = rng.random() < 0.06
                    L = 11.5 if bus else rng.uniform(4.2, 4.9)
                    pos = (s, c + lane) if axis == 0 else (c + lane, s)
                    spots.append((pos, 0.0 if axis == 0 else math.pi / 2, L, bus))
                    s += L + rng.exponential(35.0) + 4.0
    for lot in lay.parking:
        x0, y0, x1, y1 = lot
        for yy in np.arange(y0 + 4, y1 - 3, 6.5):
            for xx in np.arange(x0 + 3, x1 - 2, 2.7):
                if rng.random() < 0.6:
                    spots.append(((xx, yy), math.pi / 2, rng.uniform(4.2, 4.8), False))
    parts = []
    if lay.river is not None:
        spots = [s for s in spots if terrain.river_depth(np.array([s[0]]))[0] < 0.01]
    for i, (pos, hd, L, bus) in enumerate(spots):
        z = float(terrain.base(np.array([pos]))[0]) + 0.25
        col = CAR_COLOURS[rng.integers(len(CAR_COLOURS))] * rng.uniform(0.85, 1.1)
        if bus:
            body = _box_part(f"vehicle_{i:04d}", "car_paint", pos, (L, 2.55, 3.0), hd, col, rng, z)
            parts.append(body)
            continue
        body = _box_part("", "car_paint", pos, (L, 1.85, 0.85), hd, col, rng, z + 0.15)
        c, s = math.cos(hd), math.sin(hd)
        cab_pos = (pos[0] - 0.2 * c, pos[1] - 0.2 * s)
        cab = _box_part("", "car_paint", cab_pos, (L * 0.55, 1.7, 0.6), hd, col * 0.7, rng, z + 1.0)
        parts.append(Part.merge(f"vehicle_{i:04d}", [body, cab]))
        parts[-1].subdivide = False
    return parts


def boat_parts(lay: Layout, terrain: Terrain, rng: np.random.Generator) -> list[Part]:
    if lay.river is None:
        return []
    out = []
    half = lay.size / 2
    for i in range(int(rng.integers(1, 4))):
        x = rng.uniform(-half + 20, half - 20)
        y = float(lay.river_y(np.array([x]))[0]) + rng.uniform(-0.4, 0.4) * lay.river[3]
        L = rng.uniform(7, 14)
        hullp = _box_part("", "hull_paint", (x, y), (L, L * 0.3, 1.2), rng.uniform(-0.2, 0.2), (1, 1, 1), rng, terrain.water_level - 0.4)
        cab = _box_part("", "hull_paint", (x, y), (L * 0.35, L * 0.22, 1.2), 0.0, (0.7, 0.75, 0.8), rng, terrain.water_level + 0.8)
        p = Part.merge(f"boat_{i:02d}", [hullp, cab])
        p.subdivide = False
        out.append(p)
    return out


# ------------------------------------------------------------------ T1 as a reconstruction


def _subdivide_part(p: Part, max_edge: float) -> Part:
    """Uniform midpoint subdivision until edges are <= ``max_edge`` (no T-junctions)."""
    import trimesh

    e = p.vertices[p.faces]
    longest = np.linalg.norm(e - np.roll(e, 1, axis=1), axis=2).max()
    k = int(min(4, max(0, math.ceil(math.log2(max(longest, 1e-9) / max_edge)))))
    v, f, uv, col = p.vertices, p.faces, p.uv, p.color
    for _ in range(k):
        v, f, attrs = trimesh.remesh.subdivide(v, f, vertex_attributes={"uv": uv, "col": col})
        uv, col = attrs["uv"], attrs["col"]
    return replace(p, vertices=v, faces=np.asarray(f, np.int64), uv=np.asarray(uv, np.float32), color=np.asarray(col, np.float32))


def _reconstruct(parts: list[Part], rng: np.random.Generator, max_edge: float = 6.0) -> list[Part]:
    """Subdivide and displace by a smooth ~0.3 m noise field (the same at coincident
    points, so no cracks open)."""
    fields = [Field2(rng, (2.5, 9.0), waves=10, dim=3) for _ in range(3)]
    ground = Field2(rng, (8.0, 25.0), waves=10)
    out = []
    for p in parts:
        q = _subdivide_part(p, max_edge) if p.subdivide else p
        if q.displace:
            v = q.vertices.copy()
            if q.name.startswith("terrain"):
                v[:, 2] += 0.25 * ground(v[:, :2])
            elif q.name.startswith(("vegetation", "vehicle", "boat")):
                pass
            else:
                d = np.stack([f(v) for f in fields], 1)
                v += 0.28 * d + 0.12 * ground(v[:, :2])[:, None] * [0, 0, 1]
            q = replace(q, vertices=v)
        out.append(q)
    return out


def _concat(parts: list[Part]) -> tuple[np.ndarray, np.ndarray]:
    off = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    return np.concatenate([p.vertices for p in parts]), np.concatenate([p.faces + o for p, o in zip(parts, off)])


def bake_light(parts: list[Part], sun_az_el: tuple[float, float], ambient: float = 0.42, intensity: float = 0.62) -> None:
    """Bake a capture-time sun and its shadows into each part's vertex colours (T1)."""
    import open3d as o3d
    import trimesh

    v, f = _concat(parts)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)), o3d.core.Tensor(f.astype(np.uint32)))
    az, el = np.radians(sun_az_el)
    s = np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])
    for p in parts:
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        n = np.asarray(m.vertex_normals)
        lam = np.maximum(n @ s, 0.0)
        org = p.vertices + n * 0.15 + s * 0.05
        rays = np.concatenate([org, np.broadcast_to(s, org.shape)], 1).astype(np.float32)
        hit = np.isfinite(scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
        lam[hit] = 0.0
        shade = np.clip(ambient + intensity * lam, 0.0, 1.0)
        p.color = (p.color * shade[:, None]).astype(np.float32)


def _large_scale_variation(parts: list[Part], rng: np.random.Generator, amp: float = 0.12) -> None:
    """Non-repeating brightness / colour variation at 20-150 m in vertex colours."""
    fb = Field2(rng, (20.0, 150.0), waves=12)
    fc = [Field2(rng, (40.0, 200.0), waves=8) for _ in range(3)]
    for p in parts:
        xy = p.vertices[:, :2]
        g = 1.0 + amp * fb(xy)
        hue = np.stack([1.0 + 0.35 * amp * f(xy) for f in fc], 1)
        p.color = (p.color * g[:, None] * hue).astype(np.float32)


# ------------------------------------------------------------------ writing


def _texture_set(n: int, seeds: tx.TextureSeeds, reconstruction: bool) -> dict[str, np.ndarray]:
    out = {}
    for name in tx.MATERIALS:
        size = max(32, int(n * tx.SMALL[name])) if name in tx.SMALL else n
        t = tx.material_texture(name, size, seeds)
        if reconstruction:
            t = tx.to_reconstruction(t)
        out[name] = tx.to_uint8(t)
    return out


def write_glb(parts: list[Part], textures: dict[str, np.ndarray], path: Path, jpeg_quality: int = 88) -> None:
    """Write parts as one GLB: one node per part, one PBR material per texture (shared
    by every part using it), COLOR_0 = the part's vertex colours."""
    import trimesh
    from PIL import Image

    mats = {}
    for name, arr in textures.items():
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="JPEG", quality=jpeg_quality)
        buf.seek(0)
        img = Image.open(buf)
        img.load()
        mats[name] = trimesh.visual.material.PBRMaterial(name=name, baseColorTexture=img, baseColorFactor=[255, 255, 255, 255],
                                                         metallicFactor=0.0, roughnessFactor=1.0)
    scene = trimesh.Scene()
    seen: dict[str, int] = {}
    for p in parts:
        if len(p.faces) == 0:
            continue
        name = p.name
        if name in seen:
            seen[name] += 1
            name = f"{name}_{seen[name]}"
        else:
            seen[name] = 0
        m = trimesh.Trimesh(p.vertices, p.faces, process=False)
        vis = trimesh.visual.TextureVisuals(uv=p.uv, material=mats[p.material])
        vis.vertex_attributes["color"] = np.column_stack([np.clip(p.color * 255 + 0.5, 0, 255), np.full(len(p.color), 255)]).astype(np.uint8)
        m.visual = vis
        scene.add_geometry(m, node_name=name, geom_name=name)
    path.write_bytes(scene.export(file_type="glb"))


def _hull(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    h = trimesh.convex.convex_hull(points)
    return np.asarray(h.vertices), np.asarray(h.faces)


def build_world(lay: Layout, t2_buildings: list[Building], changes: list[Change], out: Path, name: str, seed: int,
                texture_px: int = 1024, progress: Callable[[str], None] | None = None, origin: dict | None = None) -> Path:
    """Geometry, textures, light and hulls of both states -> a scene bundle in ``out``."""
    import trimesh
    import yaml

    say = progress or (lambda s: None)
    out = Path(out)
    (out / "changes").mkdir(parents=True, exist_ok=True)
    terrain1 = Terrain(lay, np.random.default_rng([seed, 1]))
    terrain2 = Terrain(lay, np.random.default_rng([seed, 1]))
    terrain2.pits = list(lay.pits)
    t1_b = lay.buildings

    # T2's new buildings stand where T1 may have had trees (a park, a green lot): cleared
    t1_fp = {b.id: b.footprint for b in t1_b}
    added = [b.footprint for b in t2_buildings if b.id not in t1_fp or not np.array_equal(b.footprint, t1_fp[b.id])]

    def common(terrain, detailed, buildings, veh_seed, growth, cleared=()):
        parts = terrain_parts(lay, terrain, np.random.default_rng([seed, 11]), t2=detailed)
        roads, bridges = road_parts(lay, terrain, np.random.default_rng([seed, 12]))
        parts += roads + bridges + water_parts(lay, terrain, np.random.default_rng([seed, 13]))
        parts += tree_parts(lay, terrain, np.random.default_rng([seed, 14]), detailed, growth, cleared)
        parts += vehicle_parts(lay, terrain, np.random.default_rng([seed, veh_seed]))
        parts += boat_parts(lay, terrain, np.random.default_rng([seed, veh_seed + 1]))
        for b in buildings:
            parts += building_parts(b, terrain, np.random.default_rng([seed, 1000 + b.id]), detailed)
        return parts

    say("T1 geometry (reconstruction)")
    p1 = common(terrain1, False, t1_b, 20, 1.0)
    _large_scale_variation(p1, np.random.default_rng([seed, 30]))
    p1 = _reconstruct(p1, np.random.default_rng([seed, 31]))
    say("T1 baked light")
    bake_light(p1, T1_SUN)
    say("T2 geometry")
    p2 = common(terrain2, True, t2_buildings, 40, 1.04, added)
    _large_scale_variation(p2, np.random.default_rng([seed, 30]))
    _large_scale_variation(p2, np.random.default_rng([seed, 32]), amp=0.04)  # wear since T1
    say("textures")
    tex1 = _texture_set(texture_px, tx.TextureSeeds(seed, seed * 2 + 101), reconstruction=True)
    tex2 = _texture_set(texture_px, tx.TextureSeeds(seed, seed * 2 + 202, wear=seed + 303), reconstruction=False)
    say("writing t1.glb, t2.glb")
    write_glb(p1, tex1, out / "t1.glb")
    write_glb(p2, tex2, out / "t2.glb")

    say("ground-truth hulls")
    by1 = {b.id: b for b in t1_b}
    by2 = {b.id: b for b in t2_buildings}
    entries = []
    for ch in changes:
        if ch.what == "excavated":
            # the dug volume: between the T1 and the T2 terrain where they differ (its
            # sides slope over 5 m, so its hull is a frustum, not the pit's bounding box)
            x0, y0, x1, y1 = ch.pit
            gx, gy = np.meshgrid(np.linspace(x0, x1, 61), np.linspace(y0, y1, 61))
            xy = np.column_stack([gx.ravel(), gy.ravel()])
            z1, z2 = terrain1(xy), terrain2(xy)
            dug = z1 - z2 > 0.05
            pts = np.concatenate([np.column_stack([xy[dug], z1[dug] + 0.3]), np.column_stack([xy[dug], z2[dug] - 0.3])])
        else:
            pts = []
            if ch.building in by1 and ch.what != "added":
                pts.append(building_volume_points(by1[ch.building], terrain1, seed))
            if ch.building in by2 and ch.what != "removed":
                pts.append(building_volume_points(by2[ch.building], terrain2, seed))
            pts = np.concatenate(pts)
        v, f = _hull(pts)
        ch.hull = (v, f)
        trimesh.Trimesh(v, f, process=False).export(out / "changes" / f"{ch.id}.ply")
        e = {"id": ch.id, "kind": ch.kind, "hull": f"changes/{ch.id}.ply", "what": ch.what}
        if ch.building is not None:
            e["object"] = f"building_{ch.building:04d}"
        entries.append(e)
    manifest = {
        "name": name,
        "origin": dict(origin or ORIGIN),
        "frame": "enu",
        "t1": "t1.glb",
        "t2": "t2.glb",
        "t1_lighting": "baked",
        "t2_lighting": "none",
        "labels": {"from": "names", "ids": {0: "terrain", 1: "vegetation", 2: "water", 3: "bridge", 4: "vehicle", 5: "boat", 6: "building"}},
        "changes": entries,
        "synth": {"seed": seed, "size_m": float(lay.size), "t1_sun": {"azimuth_deg": T1_SUN[0], "elevation_deg": T1_SUN[1]},
                  "gsd_m": 0.13, "relief_m": float(lay.relief_m), "base_z_m": float(lay.base_z), "texel_m": {"t1": 2 * tx.TILE_M / texture_px, "t2": tx.TILE_M / texture_px}},
    }
    (out / "scene.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return out


def _progress():
    from rich.console import Console

    con = Console(stderr=True)
    return lambda s: con.print(f"[dim]synth:[/] {s}")


def _check_ground(relief_m: float, base_z: float) -> None:
    from planning.scene import SceneError

    if not (0.0 <= relief_m <= 150.0):
        raise SceneError(f"--relief must be between 0 and 150 m, got {relief_m}")
    if not (-100.0 <= base_z <= 300.0):
        raise SceneError(f"--base-z must be between -100 and 300 m, got {base_z}")


def synth_bundle(out: Path, size: float = 600.0, n_changes: int = 6, seed: int = 0, *, texture_px: int = 1024,
                 name: str | None = None, quiet: bool = False, relief_m: float = 0.0, base_z: float = 0.0,
                 kinds: tuple[str, ...] | None = None) -> Path:
    """Generate a synthetic city of ``size`` x ``size`` m with ``n_changes`` ground-truth
    changes into the scene bundle folder ``out``; returns ``out``. ``relief_m``: the site
    stands on a hillside rising that much (no river then); ``base_z``: the ground's height
    above the origin on its low side; ``kinds``: the changes to cycle through (of
    ``CHANGE_KINDS``; default ``CHANGE_CYCLE``)."""
    from planning.scene import SceneError

    if not (60.0 <= size <= 3000.0):
        raise SceneError(f"--size must be between 60 and 3000 m, got {size}")
    if not (0 <= n_changes <= 40):
        raise SceneError(f"--changes must be between 0 and 40, got {n_changes}")
    if texture_px < 64 or texture_px & (texture_px - 1):
        raise SceneError(f"texture_px must be a power of two >= 64, got {texture_px}")
    _check_ground(relief_m, base_z)
    kinds = _check_kinds(kinds)
    rng = np.random.default_rng(seed)
    lay = make_layout(size, rng, river=relief_m <= 0)
    lay.relief_m, lay.base_z = float(relief_m), float(base_z)
    t2_buildings, changes = plan_changes(lay, n_changes, rng, kinds)
    return build_world(lay, t2_buildings, changes, Path(out), name or f"synth-{int(size)}m-s{seed}", seed, texture_px,
                       None if quiet else _progress())


def _check_kinds(kinds: tuple[str, ...] | None) -> tuple[str, ...]:
    """``kinds`` (default ``CHANGE_CYCLE``), each one of ``CHANGE_KINDS``, or a SceneError naming them."""
    from planning.scene import SceneError

    kinds = tuple(kinds) if kinds else CHANGE_CYCLE
    bad = [k for k in kinds if k not in CHANGE_KINDS]
    if bad:
        raise SceneError(f"--kinds: unknown change kind(s) {', '.join(bad)}; expected some of {', '.join(CHANGE_KINDS)}")
    return kinds


def footprints_bundle(footprints: Path, out: Path, n_changes: int = 6, seed: int = 0, *, texture_px: int = 1024,
                      quiet: bool = False, relief_m: float = 0.0, base_z: float = 0.0,
                      kinds: tuple[str, ...] | None = None) -> Path:
    """A scene bundle around real building footprints (GeoJSON, or GPKG with pyogrio):
    buildings from the footprints (height from ``height`` / ``building:levels`` where
    given), open ground paved with trees and parked cars, changes as for ``synth_bundle``."""
    from mission.world.footprints import layout_from_footprints

    _check_ground(relief_m, base_z)
    kinds = _check_kinds(kinds)
    rng = np.random.default_rng(seed)
    lay, origin = layout_from_footprints(Path(footprints), rng)
    lay.relief_m, lay.base_z = float(relief_m), float(base_z)
    t2_buildings, changes = plan_changes(lay, n_changes, rng, kinds)
    return build_world(lay, t2_buildings, changes, Path(out), Path(footprints).stem, seed, texture_px,
                       None if quiet else _progress(), origin=origin)


def blocks_bundle(out: Path, n_blocks: int = 3, n_changes: int = 5, seed: int = 0, *, texture_px: int = 1024,
                  quiet: bool = False, relief_m: float = 0.0, base_z: float = 0.0,
                  kinds: tuple[str, ...] | None = None) -> Path:
    """A scene bundle of perimeter blocks whose buildings share walls
    (``footprints.perimeter_blocks``), built as ``footprints_bundle`` builds one from real
    footprints; the footprints are kept beside it as ``footprints.geojson``."""
    import json
    import tempfile

    from mission.world.footprints import perimeter_blocks

    rng = np.random.default_rng(seed)
    fc = perimeter_blocks(n_blocks, rng)
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / f"blocks-{n_blocks}x{n_blocks}.geojson"
        src.write_text(json.dumps(fc))
        root = footprints_bundle(src, out, n_changes, seed, texture_px=texture_px, quiet=quiet, relief_m=relief_m,
                                 base_z=base_z, kinds=kinds)
        (Path(root) / "footprints.geojson").write_text(src.read_text())
    return root


DEMO_SEED = 3
DEMO_VERSION = "1"  # bump when the generator changes, so cached demo bundles are rebuilt
DEMO_DIR = Path(__file__).resolve().parents[2] / "out" / "scenes" / "demo"


def demo_bundle(out: Path | None = None) -> Path:
    """The deterministic ~300 x 300 m demo bundle (5 changes: added, removed, raised,
    extended, excavated), generated once into ``out/scenes/demo`` and cached; returns
    its folder. Safe when several processes ask at once (build aside, then rename)."""
    import os
    import shutil

    out = Path(out) if out is not None else DEMO_DIR
    stamp = out / ".demo"
    want = json.dumps({"seed": DEMO_SEED, "size": 300.0, "changes": 5, "version": DEMO_VERSION})
    if stamp.is_file() and stamp.read_text() == want and (out / "scene.yaml").is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}-build-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    synth_bundle(tmp, size=300.0, n_changes=5, seed=DEMO_SEED, name="demo-300m")
    (tmp / ".demo").write_text(want)
    if out.exists():
        if (out / ".demo").is_file() and (out / ".demo").read_text() == want:  # another process won
            shutil.rmtree(tmp, ignore_errors=True)
            return out
        shutil.rmtree(out, ignore_errors=True)
    try:
        os.replace(tmp, out)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
    return out
