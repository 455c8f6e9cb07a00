"""The result folder of a flight, written as the flight goes (``shared/design/scene-bundle.md``,
'Result folder'; issue 6, 'Nothing lost').

    out/
      summary.json                   contract keys (``SUMMARY_KEYS``) + extras
      changes/change_001.ply ...     one closed convex hull per detected change, ENU metres
      changes.geojson                the hulls' footprints, WGS84, one Feature each
      path.geojson                   the flown trajectory, WGS84 LineString(s)
      frames/                        every frame: JPEG, T1 render, diff-mask PNG, JSON sidecar
      log.jsonl                      every decision, append-only
      site.json                      optional extra: the site from above (mission.bus.SiteInfo)

Durability: ``log.jsonl`` gets one JSON object per line, flushed and fsynced per record,
so a crash loses at most the line being written; ``replay`` skips such a truncated last
line and ``Journal(out, resume=True)`` cuts it off before appending. Every other file is
written to a temporary name and renamed over the old one (atomic on POSIX), so a reader
never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, Sequence

import numpy as np

from mission.errors import RevisitError

LOG_NAME = "log.jsonl"

#: summary.json keys the contract requires
SUMMARY_KEYS: tuple[str, ...] = ("scene", "views_flown", "path_length_m", "flight_time_s", "prior_views", "changes", "timing_s")
CHANGE_KEYS: tuple[str, ...] = ("id", "hull", "volume_m3", "centroid_enu")
TIMING_KEYS: tuple[str, ...] = ("prior_planning", "nbv_step_mean", "perception_frame_mean")


class JournalError(RevisitError):
    """A result folder that cannot be written or read; the message says which file and why."""


# --------------------------------------------------------------------------- small io


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via ``path.tmp`` + fsync + rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as fh:
        fh.write(data)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(_jsonable(obj), indent=2) + "\n").encode())


def _jsonable(obj: Any) -> Any:
    """numpy scalars / arrays, Paths, tuples -> JSON-friendly values; NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "model_dump"):  # pydantic models (mission.bus messages)
        return _jsonable(obj.model_dump(mode="json"))
    return obj


# --------------------------------------------------------------------------- journal


@dataclass(frozen=True)
class FrameFiles:
    """Paths (relative to the result folder) of one journalled frame."""

    image: str
    meta: str
    mask: str | None = None
    t1_render: str | None = None


@dataclass(frozen=True)
class ChangeRecord:
    """One detected change as written: the contract's ``summary.json`` entry plus extras."""

    id: str
    hull: str  # relative path of the PLY
    volume_m3: float
    centroid_enu: tuple[float, float, float]
    z_range: tuple[float, float]

    def summary_entry(self) -> dict[str, Any]:
        return {"id": self.id, "hull": self.hull, "volume_m3": round(self.volume_m3, 3),
                "centroid_enu": [round(c, 3) for c in self.centroid_enu]}


class Journal:
    """Append-only log + result folder of one flight.

    ``Journal(out_dir)`` starts a folder (it may exist: an existing ``log.jsonl`` is
    refused unless ``resume=True``, which appends to it after cutting a truncated last
    line; ``overwrite=True`` first removes a previous result's files, and only those).
    Records are dicts ``{"t": unix seconds, "kind": str, ...fields}``.
    """

    def __init__(self, out_dir: str | Path, *, resume: bool = False, overwrite: bool = False) -> None:
        self.out = Path(out_dir)
        if overwrite and resume:
            raise ValueError("Journal: overwrite and resume exclude each other")
        if overwrite:
            clear_result(self.out)
        try:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "frames").mkdir(exist_ok=True)
            (self.out / "changes").mkdir(exist_ok=True)
        except OSError as exc:
            raise JournalError(f"{self.out}: cannot create the result folder: {exc}") from None
        self.log_path = self.out / LOG_NAME
        if self.log_path.exists() and self.log_path.stat().st_size > 0 and not resume:
            raise JournalError(f"{self.log_path} already holds a flight's log: pick another --out, "
                               "or resume it (revisit fly --resume OUT_DIR)")
        if resume:
            repair_log(self.log_path)
        self._fh = open(self.log_path, "ab")
        self.n_records = 0
        self.closed = False

    # -- log
    def record(self, kind: str, *, t: float | None = None, **fields: Any) -> dict[str, Any]:
        """Append one record (flushed and fsynced before returning) and return it."""
        if self.closed:
            raise JournalError(f"{self.log_path}: journal is closed")
        if not kind or not isinstance(kind, str):
            raise ValueError("record kind must be a non-empty string")
        if "kind" in fields or "t" in fields:
            raise ValueError("'t' and 'kind' are set by Journal.record")
        rec = {"t": time.time() if t is None else float(t), "kind": kind, **_jsonable(fields)}
        line = json.dumps(rec, separators=(",", ":"), allow_nan=False)
        self._fh.write(line.encode() + b"\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.n_records += 1
        return rec

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self._fh.close()

    def __enter__(self) -> "Journal":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- frames
    def write_frame(self, view_id: int, seq: int, jpeg: bytes, meta: dict[str, Any],
                    diff_mask: np.ndarray | None = None, t1_render: np.ndarray | None = None,
                    *, record: bool = True) -> FrameFiles:
        """Write ``frames/view_<id>_s<seq>.jpg`` (the frame as received), ``..._mask.png``
        (``(H, W)`` bool/uint8, stored 0/255), ``..._t1.jpg`` (``(H, W, 3)`` uint8 RGB T1
        render from the pose) and ``..._meta.json`` (``meta``: pose at exposure, intrinsics,
        match statistics ...), then a ``frame`` record naming them."""
        from mission.bus import encode_jpeg, encode_png

        if not isinstance(jpeg, (bytes, bytearray)) or len(jpeg) < 4 or bytes(jpeg[:2]) != b"\xff\xd8":
            raise JournalError(f"write_frame(view {view_id}, seq {seq}): jpeg is not JPEG bytes")
        stem = f"view_{int(view_id):05d}_s{int(seq):05d}"
        frames = self.out / "frames"
        atomic_write_bytes(frames / f"{stem}.jpg", bytes(jpeg))
        mask_name = t1_name = None
        if diff_mask is not None:
            m = np.asarray(diff_mask)
            if m.ndim != 2:
                raise JournalError(f"write_frame: diff_mask must be (H, W), got {m.shape}")
            mask_name = f"frames/{stem}_mask.png"
            atomic_write_bytes(self.out / mask_name, encode_png(m))
        if t1_render is not None:
            r = np.asarray(t1_render)
            if r.ndim != 3 or r.shape[2] != 3 or r.dtype != np.uint8:
                raise JournalError(f"write_frame: t1_render must be (H, W, 3) uint8, got {r.shape} {r.dtype}")
            t1_name = f"frames/{stem}_t1.jpg"
            atomic_write_bytes(self.out / t1_name, encode_jpeg(r, 90))
        files = FrameFiles(image=f"frames/{stem}.jpg", meta=f"frames/{stem}_meta.json", mask=mask_name, t1_render=t1_name)
        side = {"view_id": int(view_id), "seq": int(seq), **_jsonable(dict(meta)),
                "files": {"image": files.image, "mask": files.mask, "t1_render": files.t1_render}}
        atomic_write_json(self.out / files.meta, side)
        if record:
            self.record("frame", view_id=int(view_id), seq=int(seq), image=files.image, meta=files.meta,
                        mask=files.mask, t1_render=files.t1_render)
        return files

    # -- hulls
    def write_hulls(self, hulls: Sequence[tuple[np.ndarray, np.ndarray]], geo, *, ids: Sequence[str] | None = None,
                    properties: Sequence[dict[str, Any]] | None = None, record: bool = True) -> list[ChangeRecord]:
        """Write the current set of change hulls (it replaces the previous set).

        ``hulls``: ``(vertices (V, 3) ENU, faces (F, 3))`` each; a mesh that is not a closed
        convex hull is replaced by the convex hull of its vertices. ``geo``:
        ``planning.scene.Geo``. Writes ``changes/change_NNN.ply`` (stale higher numbers are
        removed) and ``changes.geojson``; returns the records for ``summary.json``.
        """
        import trimesh

        ids = list(ids) if ids is not None else [f"change_{i + 1:03d}" for i in range(len(hulls))]
        if len(ids) != len(hulls):
            raise JournalError(f"write_hulls: {len(ids)} ids for {len(hulls)} hulls")
        props = list(properties) if properties is not None else [{} for _ in hulls]
        changes_dir = self.out / "changes"
        out: list[ChangeRecord] = []
        features = []
        keep: set[str] = set()
        for i, ((vertices, faces), cid, extra) in enumerate(zip(hulls, ids, props)):
            mesh = closed_hull(np.asarray(vertices, dtype=np.float64), None if faces is None else np.asarray(faces),
                               where=f"write_hulls: hull {cid}")
            name = f"change_{i + 1:03d}.ply"
            keep.add(name)
            atomic_write_bytes(changes_dir / name, trimesh.exchange.ply.export_ply(mesh, encoding="binary"))
            centroid = tuple(float(c) for c in mesh.center_mass)
            zr = (float(mesh.vertices[:, 2].min()), float(mesh.vertices[:, 2].max()))
            rec = ChangeRecord(id=cid, hull=f"changes/{name}", volume_m3=float(mesh.volume), centroid_enu=centroid, z_range=zr)
            out.append(rec)
            ring = footprint_lonlat(mesh.vertices, geo)
            features.append({
                "type": "Feature",
                "geometry": {"type": "Polygon", "coordinates": [ring]},
                "properties": {"id": cid, "hull": rec.hull, "volume_m3": round(rec.volume_m3, 3),
                               "centroid_enu": [round(c, 3) for c in centroid],
                               "height_min_m": round(zr[0], 3), "height_max_m": round(zr[1], 3),
                               "height_range_m": [round(zr[0], 3), round(zr[1], 3)], **_jsonable(extra)},
            })
        for stale in changes_dir.glob("change_*.ply"):
            if re.fullmatch(r"change_\d{3,}\.ply", stale.name) and stale.name not in keep:
                stale.unlink()
        atomic_write_json(self.out / "changes.geojson", {"type": "FeatureCollection", "features": features})
        if record:
            self.record("hulls", changes=[r.summary_entry() for r in out])
        return out

    # -- path
    def write_path(self, positions_enu: np.ndarray | Sequence[np.ndarray], geo, *, record: bool = False) -> float:
        """Write ``path.geojson``: the flown ENU positions ``(N, 3)`` (or a list of segments,
        e.g. before and after a resume) as WGS84 LineStrings ``[lon, lat, alt AMSL]``. Returns
        the path length in metres."""
        segments = _segments(positions_enu)
        features = []
        total = 0.0
        for k, seg in enumerate(segments):
            length = float(np.linalg.norm(np.diff(seg, axis=0), axis=1).sum()) if len(seg) > 1 else 0.0
            total += length
            lla = geo.enu2geodetic(seg)
            coords = [[round(float(lon), 8), round(float(lat), 8), round(float(alt), 3)] for lat, lon, alt in lla]
            if len(coords) == 1:  # a LineString needs two positions
                coords = coords * 2
            features.append({"type": "Feature", "geometry": {"type": "LineString", "coordinates": coords},
                             "properties": {"segment": k, "kind": "flown", "n_points": int(len(seg)),
                                            "length_m": round(length, 3),
                                            "origin": {"lat": geo.lat, "lon": geo.lon, "alt": geo.alt}}})
        atomic_write_json(self.out / "path.geojson", {"type": "FeatureCollection", "features": features})
        if record:
            self.record("path", length_m=round(total, 3), n_points=int(sum(len(s) for s in segments)))
        return total

    # -- summary
    def write_summary(self, summary: dict[str, Any], *, record: bool = True) -> dict[str, Any]:
        """Validate the contract keys (``SUMMARY_KEYS``, each change's ``CHANGE_KEYS``,
        ``timing_s``'s ``TIMING_KEYS``) and write ``summary.json`` atomically."""
        s = _jsonable(dict(summary))
        validate_summary(s, where=str(self.out / "summary.json"))
        atomic_write_json(self.out / "summary.json", s)
        if record:
            self.record("summary", views_flown=s["views_flown"], changes=len(s["changes"]))
        return s

    def write_json(self, name: str, obj: Any) -> Path:
        """Any extra JSON file of the folder (e.g. ``site.json``), atomically."""
        p = self.out / name
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(p, obj)
        return p


# --------------------------------------------------------------------------- helpers


def closed_hull(vertices: np.ndarray, faces: np.ndarray | None, *, where: str = "hull"):
    """A closed, outward-oriented ``trimesh.Trimesh``: the mesh itself when it is a
    watertight convex volume, else the convex hull of ``vertices (V, 3)``."""
    import trimesh

    if vertices.ndim != 2 or vertices.shape[1] != 3 or len(vertices) < 4:
        raise JournalError(f"{where}: needs (V >= 4, 3) vertices, got {vertices.shape}")
    if not np.isfinite(vertices).all():
        raise JournalError(f"{where}: vertices contain NaN or inf")
    if faces is not None and len(faces):
        mesh = trimesh.Trimesh(vertices, faces, process=True)
        if mesh.is_watertight and mesh.is_volume and mesh.is_convex:
            return mesh
    try:
        hull = trimesh.convex.convex_hull(vertices)
    except Exception as exc:  # qhull: flat or degenerate point set
        raise JournalError(f"{where}: no 3D convex hull of its vertices (flat or degenerate): {exc}") from None
    if not hull.is_volume or not hull.volume > 1e-9:
        raise JournalError(f"{where}: the convex hull of its vertices is not a closed volume (flat or degenerate)")
    return hull


def footprint_lonlat(vertices: np.ndarray, geo) -> list[list[float]]:
    """Closed counter-clockwise ``[lon, lat]`` ring of the 2D convex hull of ``vertices (V, 3)``."""
    from scipy.spatial import ConvexHull

    xy = np.asarray(vertices, dtype=np.float64)[:, :2]
    hull = ConvexHull(xy)
    ring = xy[hull.vertices]  # counter-clockwise in (east, north) = (lon, lat)
    z0 = float(np.min(vertices[:, 2]))
    lla = geo.enu2geodetic(np.column_stack([ring, np.full(len(ring), z0)]))
    coords = [[round(float(lon), 9), round(float(lat), 9)] for lat, lon, _ in lla]
    return coords + [coords[0]]


def _segments(positions: np.ndarray | Sequence[np.ndarray]) -> list[np.ndarray]:
    if isinstance(positions, np.ndarray) and positions.ndim == 2:
        segs = [positions]
    else:
        segs = [np.asarray(s, dtype=np.float64) for s in positions]
        if segs and segs[0].ndim == 1:  # a list of (3,) points
            segs = [np.asarray(positions, dtype=np.float64)]
    out = []
    for s in segs:
        s = np.asarray(s, dtype=np.float64)
        if s.ndim != 2 or s.shape[1] != 3:
            raise JournalError(f"write_path: positions must be (N, 3) ENU, got {s.shape}")
        if len(s):
            out.append(s)
    if not out:
        raise JournalError("write_path: no positions")
    return out


def validate_summary(s: dict[str, Any], where: str = "summary.json") -> None:
    """Raise ``JournalError`` naming every missing contract key."""
    missing = [k for k in SUMMARY_KEYS if k not in s]
    if not isinstance(s.get("changes", []), list):
        missing.append("changes (a list)")
    else:
        for i, c in enumerate(s.get("changes", [])):
            missing += [f"changes[{i}].{k}" for k in CHANGE_KEYS if not isinstance(c, dict) or k not in c]
    timing = s.get("timing_s", {})
    if not isinstance(timing, dict):
        missing.append("timing_s (a mapping)")
    else:
        missing += [f"timing_s.{k}" for k in TIMING_KEYS if k not in timing]
    if missing:
        raise JournalError(f"{where}: missing contract keys: {', '.join(missing)} (see shared/design/scene-bundle.md)")


RESULT_FILES: tuple[str, ...] = (LOG_NAME, "summary.json", "changes.geojson", "path.geojson", "site.json")


def clear_result(out_dir: Path) -> None:
    """Remove a previous result's files from ``out_dir`` (the contract's names only: frames/*,
    changes/change_*.ply and ``RESULT_FILES``); anything else in the folder is left alone."""
    out = Path(out_dir)
    if not out.is_dir():
        return
    for name in RESULT_FILES:
        (out / name).unlink(missing_ok=True)
    for p in (out / "changes").glob("change_*.ply") if (out / "changes").is_dir() else []:
        p.unlink()
    frames = out / "frames"
    if frames.is_dir():
        for p in frames.iterdir():
            if p.is_file() and re.fullmatch(r"view_\d+_s\d+(_mask\.png|_t1\.jpg|_meta\.json|\.jpg)", p.name):
                p.unlink()


def repair_log(path: Path) -> int:
    """Cut a truncated last line (a crash mid-write) off ``log.jsonl``; returns bytes removed."""
    path = Path(path)
    if not path.exists():
        return 0
    with open(path, "rb+") as fh:
        data = fh.read()
        if not data or data.endswith(b"\n"):
            return 0
        cut = data.rfind(b"\n") + 1  # 0 when the only line is partial
        try:
            if isinstance(json.loads(data[cut:]), dict):  # cut just before its newline: keep it
                fh.write(b"\n")
                fh.flush()
                os.fsync(fh.fileno())
                return 0
        except ValueError:
            pass
        fh.truncate(cut)
        fh.flush()
        os.fsync(fh.fileno())
        return len(data) - cut


def replay(out_dir: str | Path) -> Iterator[dict[str, Any]]:
    """The records of ``out_dir/log.jsonl`` in order. A truncated or unparsable last line (a
    crash mid-write) is skipped; a corrupt line elsewhere is a ``JournalError``."""
    path = Path(out_dir) / LOG_NAME
    if not path.is_file():
        raise JournalError(f"{path}: no flight log in this folder")
    with open(path, "rb") as fh:
        lines = fh.read().split(b"\n")
    nonempty = [i for i, raw in enumerate(lines) if raw.strip()]
    last = nonempty[-1] if nonempty else -1
    for i in nonempty:
        try:
            rec = json.loads(lines[i])
            if not isinstance(rec, dict):
                raise ValueError("not a JSON object")
        except ValueError as exc:
            if i == last:  # a torn write at the end: the crash the log is built for
                return
            raise JournalError(f"{path}:{i + 1}: corrupt record ({exc}) in the middle of the log") from None
        yield rec


def read_result(out_dir: str | Path) -> dict[str, Any]:
    """A finished (or interrupted) result folder as plain data: summary, changes (GeoJSON),
    path (GeoJSON), frames (sidecars), records. Missing files give None / empty lists."""
    out = Path(out_dir)
    if not out.is_dir():
        raise JournalError(f"{out}: no such result folder")

    def load(name: str):
        p = out / name
        if not p.is_file():
            return None
        try:
            return json.loads(p.read_text())
        except ValueError as exc:
            raise JournalError(f"{p}: not valid JSON: {exc}") from None

    frames = []
    for p in sorted((out / "frames").glob("*_meta.json")) if (out / "frames").is_dir() else []:
        try:
            frames.append(json.loads(p.read_text()))
        except ValueError:
            continue
    records = list(replay(out)) if (out / LOG_NAME).is_file() else []
    return {"summary": load("summary.json"), "changes": load("changes.geojson"), "path": load("path.geojson"),
            "site": load("site.json"), "frames": frames, "records": records}
