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
