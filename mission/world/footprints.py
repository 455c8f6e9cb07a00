"""Real building footprints -> a rehearsal-world layout (``revisit scene from-footprints``).

Reads GeoJSON (RFC 7946: WGS84 lon/lat) or GeoPackage (needs ``pyogrio``, the
``footprints`` extra; layer CRS must be EPSG:4326), puts the local ENU origin at the
centre of the footprints' bounding box, and turns every polygon into a
``synth.Building`` (height from ``height`` metres or ``building:levels`` / ``levels``
storeys, else drawn). Open ground around them becomes lots (parking, parks, vacant) so
the change planner can add buildings and dig a pit there.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from planning.scene import Geo, SceneError


def _read_geojson(path: Path) -> list[tuple[object, dict]]:
    import shapely.geometry as sg

    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise SceneError(f"{path}: not readable GeoJSON ({exc})") from None
    feats = data.get("features") if isinstance(data, dict) and data.get("type") == "FeatureCollection" else None
    if feats is None:
        raise SceneError(f"{path}: expected a GeoJSON FeatureCollection")
    out = []
    for i, f in enumerate(feats):
        try:
            geom = sg.shape(f["geometry"])
        except Exception:
            raise SceneError(f"{path}: feature {i} has no valid geometry") from None
        out.append((geom, f.get("properties") or {}))
    return out


def _read_gpkg(path: Path) -> list[tuple[object, dict]]:
    try:
        import pyogrio.raw
    except ImportError:
        raise SceneError(f"{path}: reading GeoPackage needs pyogrio (pip install 'revisit[footprints]'), or convert to GeoJSON") from None
    import shapely

    meta, _, geoms, fields = pyogrio.raw.read(str(path))
    crs = str(meta.get("crs") or "")
    if crs and "4326" not in crs:
        raise SceneError(f"{path}: layer CRS is {crs}; reproject to EPSG:4326 (WGS84 lon/lat) first")
    names = list(meta.get("fields", []))
    out = []
    for i, wkb in enumerate(geoms):
        props = {n: fields[j][i] for j, n in enumerate(names)}
        out.append((shapely.from_wkb(wkb), props))
    return out


def _storeys(props: dict, rng: np.random.Generator) -> int:
    from mission.world.textures import STOREY_M

    for key in ("height", "building:height", "HEIGHT"):
        if props.get(key) not in (None, ""):
            try:
                return max(1, int(round(float(str(props[key]).rstrip(" m")) / STOREY_M)))
            except ValueError:
                pass
    for key in ("building:levels", "levels", "storeys"):
        if props.get(key) not in (None, ""):
            try:
                return max(1, int(float(props[key])))
            except ValueError:
                pass
    return int(rng.integers(2, 8)) if rng.random() > 0.1 else int(rng.integers(13, 26))


def layout_from_footprints(path: Path, rng: np.random.Generator, margin: float = 40.0):
    """``(Layout, origin)`` for the footprints in ``path`` (origin: manifest mapping)."""
    import shapely.geometry as sg
    from shapely.ops import unary_union

    from mission.world.synth import Building, Layout

    if not path.is_file():
        raise SceneError(f"{path}: footprints file not found")
    feats = _read_gpkg(path) if path.suffix.lower() == ".gpkg" else _read_geojson(path)
    polys = []
    for geom, props in feats:
        parts = list(geom.geoms) if hasattr(geom, "geoms") else [geom]
        for g in parts:
            if isinstance(g, sg.Polygon) and not g.is_empty:
                polys.append((g, props))
    if not polys:
        raise SceneError(f"{path}: no polygon footprints found")
    allb = np.array([p.bounds for p, _ in polys])
    lon0 = float((allb[:, 0].min() + allb[:, 2].max()) / 2)
    lat0 = float((allb[:, 1].min() + allb[:, 3].max()) / 2)
    if not (-90 <= lat0 <= 90 and -180 <= lon0 <= 180):
        raise SceneError(f"{path}: coordinates are not WGS84 lon/lat")
    geo = Geo(lat0, lon0, 0.0)
    buildings: list[Building] = []
    for g, props in polys:
        ll = np.asarray(g.exterior.coords)[:-1]
        enu = geo.geodetic2enu(np.column_stack([ll[:, 1], ll[:, 0], np.zeros(len(ll))]))[:, :2]
        poly = sg.Polygon(enu).buffer(0).simplify(0.3)
        if poly.is_empty or poly.area < 20.0 or not isinstance(poly, sg.Polygon):
            continue
        poly = sg.polygon.orient(poly, 1.0)
        fp = np.asarray(poly.exterior.coords)[:-1]
        st = _storeys(props, rng)
        roof = "stepped" if st * 3.2 > 40 and len(fp) == 4 else "flat"
        facade = str(rng.choice(["facade_glass", "facade_plaster"])) if st > 12 else str(rng.choice(["facade_plaster", "facade_brick"]))
        buildings.append(Building(len(buildings), fp, st, roof, facade, str(rng.choice(["roof_flat", "roof_flat", "roof_metal"])),
                                  rng.uniform(0.93, 1.07, 3) * rng.uniform(0.82, 1.12)))
    if not buildings:
        raise SceneError(f"{path}: every footprint was degenerate (< 20 m^2)")
    ext = np.abs(np.concatenate([b.footprint for b in buildings])).max()
    size = float(2 * (ext + margin))
    if size > 3000:
        raise SceneError(f"{path}: footprints span {size:.0f} m; at most 3 km is supported")
    lay = Layout(size, [], [], None)
    lay.buildings = buildings
    built = unary_union([sg.Polygon(b.footprint) for b in buildings]).buffer(5.0)
    h = size / 2
    cell = 36.0
    for x0 in np.arange(-h + 2, h - cell, cell):
        for y0 in np.arange(-h + 2, h - cell, cell):
            lot = np.array([x0, y0, x0 + cell, y0 + cell])
            if built.intersects(sg.box(*lot)):
                continue
            r = rng.random()
            kind = "park" if r < 0.3 else "parking" if r < 0.45 else "vacant"
            lay.lots.append((lot, kind))
            if kind == "parking":
                lay.parking.append(lot)
    near = built.buffer(3.0)
    for _ in range(int(size * size / 900)):
        x, y = rng.uniform(-h + 3, h - 3, 2)
        if not near.contains(sg.Point(x, y)):
            lay.trees.append((float(x), float(y), float(rng.uniform(2, 4.5)), float(rng.uniform(6, 14))))
    return lay, {"lat": lat0, "lon": lon0, "alt": 0.0}


def perimeter_blocks(n_blocks: int, rng: np.random.Generator, origin: tuple[float, float] = (60.1675, 24.93)) -> dict:
    """GeoJSON footprints of ``n_blocks`` x ``n_blocks`` perimeter blocks, a European city
    centre (the contract's example site is Helsinki's Kamppi): blocks of 84 x 68 m between
    18 m streets, each a ring of buildings 13 m deep around a courtyard, cut into 3-4
    buildings along the long sides and 2 along the short ones, 4-8 storeys
    (``building:levels``). Neighbours share walls: a change beside another is the case the
    grid city of ``synth`` never builds (``perception.split_by_building``)."""
    if n_blocks < 1:
        raise SceneError(f"blocks must be at least 1, got {n_blocks}")
    geo = Geo(float(origin[0]), float(origin[1]), 0.0)
    bw, bh, street, depth = 84.0, 68.0, 18.0, 13.0
    feats = []

    def add(x0: float, y0: float, x1: float, y1: float) -> None:
        enu = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0], [x0, y0, 0.0]])
        lla = geo.enu2geodetic(enu)
        feats.append({"type": "Feature", "properties": {"building:levels": int(rng.integers(4, 9))},
                      "geometry": {"type": "Polygon", "coordinates": [[[float(lo), float(la)] for la, lo in lla[:, :2]]]}})

    half = n_blocks / 2
    for i in range(n_blocks):
        for j in range(n_blocks):
            x0 = (i - half) * (bw + street) + street / 2
            y0 = (j - half) * (bh + street) + street / 2
            for ya, yb in ((y0, y0 + depth), (y0 + bh - depth, y0 + bh)):
                n = int(rng.integers(3, 5))  # frontages of 10 m or more
                xs = x0 + np.concatenate([[0.0], np.cumsum(10.0 + rng.dirichlet(np.full(n, 3.0)) * (bw - 10.0 * n))])
                for a, b in zip(xs[:-1], xs[1:]):
                    add(a, ya, b, yb)
            for xa, xb in ((x0, x0 + depth), (x0 + bw - depth, x0 + bw)):
                ym = float(rng.uniform(y0 + depth + 10, y0 + bh - depth - 10))
                add(xa, y0 + depth, xb, ym)
                add(xa, ym, xb, y0 + bh - depth)
    return {"type": "FeatureCollection", "features": feats}
