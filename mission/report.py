"""HTML report of a result folder: a top-down picture (T1, ground truth, prior and flown
paths, detected hulls) and one figure per detected change (top and side views against the
nearest ground-truth volume), as PNG files under ``report/`` and ``report.html``.

Matplotlib (Agg) only; reads nothing but its arguments.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np


def _hull_xy(vertices: np.ndarray) -> np.ndarray:
    from scipy.spatial import ConvexHull, QhullError

    xy = np.asarray(vertices, dtype=np.float64)[:, :2]
    try:
        h = ConvexHull(xy)
        return xy[h.vertices]
    except (QhullError, ValueError):
        return xy


def _draw_t1(ax, mesh, max_faces: int = 60000) -> None:
    from matplotlib.collections import PolyCollection

    from planning.config import LABEL_ID

    up = mesh.face_normals[:, 2] > 0.3
    b = (mesh.face_labels == LABEL_ID["building"]) & up
    idx = np.flatnonzero(b)
    if len(idx) > max_faces:
        idx = idx[np.linspace(0, len(idx) - 1, max_faces).astype(int)]
    lo, hi = mesh.bounds
    ax.add_patch(__import__("matplotlib.patches", fromlist=["Rectangle"]).Rectangle(
        (lo[0], lo[1]), hi[0] - lo[0], hi[1] - lo[1], facecolor="#f2efe6", edgecolor="#bbb", zorder=0, label="T1 extent"))
    if len(idx) == 0:
        return
    tri = mesh.triangles[idx]
    z = tri[:, :, 2].mean(axis=1)
    pc = PolyCollection(tri[:, :, :2], array=z, cmap="Greys", edgecolors="none", alpha=0.9, zorder=1)
    pc.set_clim(lo[2] - 0.5 * (hi[2] - lo[2]), hi[2])  # low roofs light grey, towers dark
    ax.add_collection(pc)


def top_down_figure(path: Path, bundle, plan_positions: np.ndarray, home: np.ndarray, track: np.ndarray,
                    hulls: list, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 9), dpi=100)
    _draw_t1(ax, bundle.t1)
    for i, c in enumerate(bundle.changes):
        ring = _hull_xy(c.vertices)
        ax.fill(ring[:, 0], ring[:, 1], facecolor="none", edgecolor="red", lw=1.8, ls="--", zorder=3,
                label="ground truth" if i == 0 else None)
    if len(plan_positions):
        pts = np.vstack([home, plan_positions, home])
        ax.plot(pts[:, 0], pts[:, 1], color="tab:blue", lw=1, alpha=0.6, zorder=2, label="prior / planned path")
        ax.scatter(plan_positions[:, 0], plan_positions[:, 1], s=14, color="tab:blue", zorder=2)
    if len(track):
        ax.plot(track[:, 0], track[:, 1], color="tab:orange", lw=1.6, zorder=4, label="flown path")
        ax.scatter(track[:, 0], track[:, 1], s=8, color="tab:orange", zorder=4)
    for i, (v, _) in enumerate(hulls):
        ring = _hull_xy(v)
        ax.fill(ring[:, 0], ring[:, 1], facecolor="tab:green", alpha=0.35, edgecolor="darkgreen", lw=1.2, zorder=5,
                label="detected hull" if i == 0 else None)
        c = np.asarray(v).mean(axis=0)
        ax.text(c[0], c[1], f"{i + 1}", color="darkgreen", fontsize=9, ha="center", va="center", zorder=6)
    ax.plot([home[0]], [home[1]], marker="*", ms=14, color="black", zorder=6, label="home")
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def change_figure(path: Path, index: int, vertices: np.ndarray, gt: list) -> str:
    """Top (x-y) and side (x-z) outline of detected hull ``index`` with the nearest
    ground-truth volume; returns the nearest ground truth's id ('' if none)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    v = np.asarray(vertices, dtype=np.float64)
    c = v.mean(axis=0)
    near = None
    if gt:
        d = [float(np.linalg.norm(np.asarray(g.vertices).mean(axis=0)[:2] - c[:2])) for g in gt]
        near = gt[int(np.argmin(d))]
    fig, axes = plt.subplots(1, 2, figsize=(8, 4), dpi=90)
    for ax, (a, b, name) in zip(axes, [(0, 1, "top (x-y)"), (0, 2, "side (x-z)")]):
        if near is not None:
            gv = np.asarray(near.vertices, dtype=np.float64)
            ring = _hull_xy(np.column_stack([gv[:, a], gv[:, b]]))
            ax.fill(ring[:, 0], ring[:, 1], facecolor="none", edgecolor="red", ls="--", lw=1.5, label=f"ground truth {near.id}")
        ring = _hull_xy(np.column_stack([v[:, a], v[:, b]]))
        ax.fill(ring[:, 0], ring[:, 1], facecolor="tab:green", alpha=0.4, edgecolor="darkgreen", label=f"change {index + 1}")
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return near.id if near is not None else ""


def change_checks(props: dict) -> str:
    """One line of what the flight's checks made of a change, from its properties
    (``perception.track.Target.properties``): kind, the confirmation's votes, the footprint,
    the roof trim."""
    out = [str(props.get("kind", "?"))]
    c = props.get("confirmation")
    if c:
        out.append(f"confirmed by {c['confirmed']} of {c['voted']} voted points from {c['views']} captures "
                   f"(share {c['share']:.2f})" if c.get("voted") else "no capture could vote on its evidence")
    f = props.get("footprint")
    if f and f.get("shape") in ("rectangle", "octagon"):
        out.append(f"footprint: {f['shape']} in the street grid ({f['grid_deg']:.1f}°; evidence hull "
                   f"{f['hull_volume_m3']:.0f} m³)")
    t = props.get("roof_trim")
    if t:
        out.append(f"roof trimmed by the flight: {t['area_m2']:.0f} m² ({t['trimmed']} of {t['cells']} cells at "
                   f"{t['height_m']:.1f} m)" if t.get("trimmed") else
                   (f"roof trim reverted ({t['cells']} cells)" if t.get("reverted") else "roof trim: nothing to trim"))
    g = props.get("roof_growth")
    if g:
        out.append(f"roof grown by the flight: {g['area_added_m2']:.0f} m² (cells masked in {g['threshold']:.2f} "
                   f"of their votes or more)")
    w = props.get("walls")
    if w:
        fit = [f"cut at {w['walls']} wall planes of {w['buildings']} T1 building(s)"]
        if w.get("raised_to_m"):
            fit.append("raised plan lifted to " + ", ".join(f"{h:.1f}" for h in w["raised_to_m"]) + " m")
        if w.get("ceiling_m") is not None:
            fit.append(f"cut at the old top, {w['ceiling_m']:.1f} m")
        out.append("; ".join(fit) + f" (hull before {w['volume_before_m3']:.0f} m³)")
    return "; ".join(out)


def write_report(out: Path, bundle, summary: dict, plan_positions: np.ndarray, home: np.ndarray, track: np.ndarray,
                 stops: list[dict], hulls: list, properties: list[dict] | None = None) -> Path:
    """Write ``report/*.png`` and ``report.html`` into the result folder ``out``;
    ``properties``: each change's (``change_checks``), or None."""
    out = Path(out)
    rdir = out / "report"
    rdir.mkdir(exist_ok=True)
    top = rdir / "top_down.png"
    top_down_figure(top, bundle, np.asarray(plan_positions).reshape(-1, 3), np.asarray(home), np.asarray(track).reshape(-1, 3),
                    hulls, f"{summary['scene']} / {summary.get('method', 'revisit')}")
    items = []
    for i, ((v, _), ch) in enumerate(zip(hulls, summary.get("changes", []))):
        p = rdir / f"change_{i + 1:03d}.png"
        gt_id = change_figure(p, i, v, bundle.changes)
        checks = f"<br>{html.escape(change_checks(properties[i]))}" if properties and i < len(properties) else ""
        items.append(f"<li><b>{html.escape(ch['id'])}</b> volume {ch['volume_m3']:.0f} m³, centroid "
                     f"{', '.join(f'{c:.1f}' for c in ch['centroid_enu'])} (nearest ground truth: {html.escape(gt_id) or '-'})"
                     f"{checks}<br><img src='report/{p.name}'></li>")
    ev = out / "evaluation.json"
    ev_html = ""
    if ev.is_file():
        e = json.loads(ev.read_text())
        ev_html = (f"<p>Evaluation: detected {e['detected']}/{e['n_gt']}, false {e['false']}, mean IoU {e['mean_iou']:.3f}</p>")
    modes: dict[str, int] = {}
    for s in stops:
        modes[s["mode"]] = modes.get(s["mode"], 0) + 1
    rows = "".join(f"<tr><td>{k}</td><td>{html.escape(json.dumps(v))}</td></tr>" for k, v in summary.items()
                   if k not in ("changes",))
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Revisit rehearsal: {html.escape(summary['scene'])}</title>
<style>body{{font-family:sans-serif;margin:2em}} td{{padding:2px 8px;border-bottom:1px solid #ddd}} img{{max-width:100%}}</style></head>
<body><h1>Revisit rehearsal: {html.escape(summary['scene'])} ({html.escape(str(summary.get('method', 'revisit')))})</h1>
<p>{summary['views_flown']} views, {summary['path_length_m']:.0f} m, {summary['flight_time_s']:.0f} s of flight,
{len(summary.get('changes', []))} detected changes; stops by mode: {html.escape(json.dumps(modes))}</p>{ev_html}
<img src="report/top_down.png">
<h2>Detected changes</h2><ul>{''.join(items) or '<li>none</li>'}</ul>
<h2>Summary</h2><table>{rows}</table></body></html>"""
    path = out / "report.html"
    path.write_text(page)
    return path
