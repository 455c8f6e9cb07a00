"""Evaluation of a result folder against ground truth (paper Sec. 7.1 metrics).

- Volume IoU per ground-truth change: ``IoU(A, B) = vol(A n B) / (vol(A) + vol(B) - vol(A n B))``
  with exact mesh booleans (manifold3d through trimesh); a mesh that is not a closed
  manifold is replaced by its convex hull (the result folder's hulls are convex anyway).
- One-to-one matching: Hungarian assignment (``scipy.optimize.linear_sum_assignment``) on
  the IoU matrix; a matched pair with IoU >= ``iou_min`` counts as a detection; the other
  ground-truth changes are *missed*, the other detected hulls *false*.
- Mean IoU over all ground-truth changes (a missed change counts 0) and over the detected.
- Views, path length and flight time are read from ``summary.json``.

``run_evaluate(out_dir, scene)`` is ``revisit evaluate``: it prints a table and writes
``evaluation.json`` into the result folder.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from mission.errors import RevisitError


def _watertight(vertices: np.ndarray, faces: np.ndarray):
    import trimesh

    m = trimesh.Trimesh(np.asarray(vertices, np.float64), np.asarray(faces, np.int64), process=True)
    if not m.is_watertight or m.volume <= 0:
        m = m.convex_hull
    return m


def volume_iou(a_vertices: np.ndarray, a_faces: np.ndarray, b_vertices: np.ndarray, b_faces: np.ndarray) -> float:
    """Volume IoU of two closed meshes ``(V, 3), (F, 3)`` (exact boolean, manifold3d)."""
    import trimesh

    a = _watertight(a_vertices, a_faces)
    b = _watertight(b_vertices, b_faces)
    va, vb = abs(float(a.volume)), abs(float(b.volume))
    if va <= 0 or vb <= 0:
        return 0.0
    lo = np.maximum(a.bounds[0], b.bounds[0])
    hi = np.minimum(a.bounds[1], b.bounds[1])
    if np.any(lo >= hi):
        return 0.0
    try:
        inter = trimesh.boolean.intersection([a, b], engine="manifold")
        vi = abs(float(inter.volume)) if inter is not None and len(inter.faces) else 0.0
    except Exception:  # boolean failed: Monte-Carlo estimate inside the overlap box
        rng = np.random.default_rng(0)
        pts = lo + rng.random((20000, 3)) * (hi - lo)
        vi = float(np.mean(a.contains(pts) & b.contains(pts)) * np.prod(hi - lo))
    vi = min(vi, va, vb)
    return vi / (va + vb - vi)


def iou_matrix(gt: list[tuple[np.ndarray, np.ndarray]], det: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """``(G, D)`` volume IoU of every ground-truth / detected pair."""
    m = np.zeros((len(gt), len(det)))
    for i, (gv, gf) in enumerate(gt):
        for j, (dv, df) in enumerate(det):
            m[i, j] = volume_iou(gv, gf, dv, df)
    return m


@dataclass
class Match:
    gt_id: str
    kind: str
    change_id: str | None
    iou: float


@dataclass
class Evaluation:
    """Scores of one result folder (written as ``evaluation.json``)."""

    scene: str
    method: str
    n_gt: int
    detected: int
    missed: int
    false: int
    mean_iou: float  #: over all ground-truth changes, missed = 0
    mean_iou_detected: float
    views: int
    path_length_m: float
    flight_time_s: float
    matches: list[Match] = field(default_factory=list)
    iou_min: float = 0.1

    def to_dict(self) -> dict:
        return asdict(self)


def match_changes(ious: np.ndarray, iou_min: float = 0.1) -> list[tuple[int, int]]:
    """One-to-one matching (Hungarian, maximising IoU); pairs below ``iou_min`` dropped."""
    from scipy.optimize import linear_sum_assignment

    if ious.size == 0:
        return []
    rows, cols = linear_sum_assignment(-ious)
    return [(int(r), int(c)) for r, c in zip(rows, cols) if ious[r, c] >= iou_min]


def load_result_hulls(out_dir: Path) -> tuple[dict, list[tuple[str, np.ndarray, np.ndarray]]]:
    """``summary.json`` and the detected hulls ``(id, vertices, faces)`` of a result folder."""
    import trimesh

    out_dir = Path(out_dir)
    sp = out_dir / "summary.json"
    if not sp.is_file():
        raise RevisitError(f"{out_dir}: not a result folder (summary.json not found)")
    try:
        summary = json.loads(sp.read_text())
    except json.JSONDecodeError as exc:
        raise RevisitError(f"{sp}: not valid JSON ({exc})") from None
    hulls = []
    for ch in summary.get("changes", []):
        path = out_dir / ch["hull"]
        if not path.is_file():
            raise RevisitError(f"{path}: hull listed in summary.json is missing")
        m = trimesh.load(str(path), force="mesh", process=False)
        hulls.append((str(ch["id"]), np.asarray(m.vertices), np.asarray(m.faces)))
    return summary, hulls


def evaluate_result(out_dir: Path, scene: Path, iou_min: float = 0.1) -> Evaluation:
    """Score ``out_dir`` against the ground-truth changes of the scene bundle ``scene``."""
    from planning.scene import load_bundle

    summary, det = load_result_hulls(out_dir)
    bundle = load_bundle(scene, with_t2=False, with_textures=False)
    if not bundle.changes:
        raise RevisitError(f"{scene}: the scene bundle lists no ground-truth changes to evaluate against")
    gt = [(c.vertices, c.faces) for c in bundle.changes]
    ious = iou_matrix(gt, [(v, f) for _, v, f in det])
    pairs = match_changes(ious, iou_min)
    by_gt = {r: c for r, c in pairs}
    matches = []
    for i, c in enumerate(bundle.changes):
        j = by_gt.get(i)
        matches.append(Match(c.id, c.kind, det[j][0] if j is not None else None, float(ious[i, j]) if j is not None else 0.0))
    det_ious = [m.iou for m in matches if m.change_id is not None]
    return Evaluation(
        scene=bundle.name,
        method=str(summary.get("method", "revisit")),
        n_gt=len(gt),
        detected=len(pairs),
        missed=len(gt) - len(pairs),
        false=len(det) - len(pairs),
        mean_iou=float(np.mean([m.iou for m in matches])),
        mean_iou_detected=float(np.mean(det_ious)) if det_ious else 0.0,
        views=int(summary.get("views_flown", 0)),
        path_length_m=float(summary.get("path_length_m", 0.0)),
        flight_time_s=float(summary.get("flight_time_s", 0.0)),
        matches=matches,
        iou_min=iou_min,
    )


def run_evaluate(out_dir: Path, scene: Path) -> Evaluation:
    """``revisit evaluate OUT_DIR --scene SCENE``: print a table, write ``evaluation.json``."""
    from rich.console import Console
    from rich.table import Table

    ev = evaluate_result(Path(out_dir), Path(scene))
    table = Table(title=f"{ev.scene} / {ev.method}")
    for col in ("ground truth", "kind", "detected as", "IoU"):
        table.add_column(col)
    for m in ev.matches:
        table.add_row(m.gt_id, m.kind, m.change_id or "[red]missed[/]", f"{m.iou:.3f}")
    con = Console()
    con.print(table)
    con.print(
        f"detected {ev.detected}/{ev.n_gt}, missed {ev.missed}, false {ev.false}, mean IoU {ev.mean_iou:.3f} "
        f"(detected only {ev.mean_iou_detected:.3f}); views {ev.views}, path {ev.path_length_m:.0f} m, "
        f"flight {ev.flight_time_s:.0f} s"
    )
    (Path(out_dir) / "evaluation.json").write_text(json.dumps(ev.to_dict(), indent=2))
    return ev
