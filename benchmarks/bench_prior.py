"""Benchmark of prior path planning (paper Sec. 4, supplementary B) on synthetic cities.

For cities of about 0.1, 0.4, 0.8 and 2 km^2 prints: samples, candidate views, chosen views,
tour length, planning time per stage, and the ratio of chosen units (stations for the
five-camera rig, views for the gimbal) to the set-cover LP lower bound on the same
visibility matrix (min sum x_u s.t. A x >= 1 for every observable sample, 0 <= x <= 1;
scipy.optimize.linprog, HiGHS).

Cities come from ``mission.world.synth.synth_bundle`` when it is importable, else from a
small random box-city generator below (blocks of boxes of varied height on a ground plane,
built in memory as a ``planning.scene.Mesh``).

    .venv/bin/python benchmarks/bench_prior.py [--sizes 0.1 0.4 0.8 2] [--rig five|gimbal]
        [--spacing 3.0] [--no-lp]
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from planning.config import LABEL_ID  # noqa: E402
from planning.scene import Material, Mesh  # noqa: E402


def box_city(side: float, seed: int = 0) -> Mesh:
    """A square box city of ``side`` metres: 100 m blocks, 20 m streets, 1-6 buildings of
    6-90 m per block and a few low vegetation boxes, on a flat ground quad."""
    rng = np.random.default_rng(seed)
    h = side / 2.0
    verts = [np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])]
    faces = [np.array([[0, 1, 2], [0, 2, 3]])]
    labels = [np.full(2, LABEL_ID["terrain"])]
    objs = [np.zeros(2, np.int64)]
    names = ["terrain_ground"]
    # a box without its bottom: 5 sides, 10 triangles (outward winding)
    bv = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    bf = np.array([[4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    offset = 4
    block, street = 100.0, 20.0
    nb = max(1, int(side // (block + street)))
    start = -h + (side - nb * (block + street) + street) / 2.0
    for bx in range(nb):
        for by in range(nb):
            x0, y0 = start + bx * (block + street), start + by * (block + street)
            for _ in range(int(rng.integers(1, 7))):
                sx, sy = rng.uniform(12, 45, 2)
                cx, cy = x0 + rng.uniform(0, block - sx), y0 + rng.uniform(0, block - sy)
                tall = rng.random() < 0.25
                hz = rng.uniform(45, 90) if tall else rng.uniform(6, 38)
                veg = rng.random() < 0.15
                if veg:
                    sx, sy, hz = sx / 3, sy / 3, rng.uniform(3, 8)
                verts.append(bv * [sx, sy, hz] + [cx, cy, 0.0])
                faces.append(bf + offset)
                offset += 8
                labels.append(np.full(10, LABEL_ID["vegetation" if veg else "building"]))
                objs.append(np.full(10, len(names)))
                names.append(f"{'vegetation' if veg else 'building'}_{len(names)}")
    v = np.concatenate(verts)
    f = np.concatenate(faces).astype(np.int32)
    nf = len(f)
    return Mesh(v, f, np.concatenate(labels).astype(np.int8), np.zeros(nf, np.int32), np.full((len(v), 2), np.nan, np.float32),
                np.ones((len(v), 4), np.float32), [Material("default", np.ones(4, np.float32))],
                np.concatenate(objs).astype(np.int32), names)


def city_mesh(area_km2: float, seed: int) -> tuple[Mesh, str]:
    side = math.sqrt(area_km2) * 1000.0
    try:
        from mission.world.synth import synth_bundle  # type: ignore[attr-defined]
        from planning.scene import load_bundle
    except ImportError:
        return box_city(side, seed), "box_city"
    tmp = Path(tempfile.mkdtemp(prefix="bench_prior_"))
    synth_bundle(tmp / "city", size=side, n_changes=0, seed=seed)
    return load_bundle(tmp / "city", with_t2=False, with_changes=False).t1, "synth_bundle"


def lp_bound(a, time_limit: float) -> tuple[float, str]:
    """Set-cover LP lower bound on the units of ``a (N, U)`` (rows with no unit dropped)."""
    from scipy import sparse
    from scipy.optimize import linprog

    a = sparse.csr_matrix(a, dtype=np.float64)
    a.data[:] = 1.0
    a = a[np.diff(a.indptr) > 0]
    # identical rows give identical constraints: keep one of each
    key = np.array([hash(a.indices[a.indptr[i]:a.indptr[i + 1]].tobytes()) for i in range(a.shape[0])])
    _, first = np.unique(key, return_index=True)
    a = a[np.sort(first)]
    u = a.shape[1]
    res = linprog(np.ones(u), A_ub=-a, b_ub=-np.ones(a.shape[0]), bounds=(0, 1), method="highs",
                  options={"time_limit": time_limit, "presolve": True})
    if res.status == 0:
        return float(res.fun), "optimal"
    return float("nan"), f"status {res.status}: {res.message}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[0.1, 0.4, 0.8, 2.0], help="city areas in km^2")
    ap.add_argument("--rig", choices=["five", "gimbal"], default="five")
    ap.add_argument("--spacing", type=float, default=None, help="sample spacing m (default: the config's)")
    ap.add_argument("--no-lp", action="store_true", help="skip the LP lower bound")
    ap.add_argument("--lp-time", type=float, default=120.0, help="HiGHS time limit per city (s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from scipy import sparse

    from mission.config import load_config
    from planning.prior_path import plan_prior_path

    cfg = load_config()
    cfg.rig.kind = args.rig
    if args.spacing is not None:
        cfg.planning.sample_spacing_m = args.spacing
    print(f"rig {args.rig}, spacing {cfg.planning.sample_spacing_m} m, safe height {cfg.planning.safe_height_m} m, "
          f"prior radius {cfg.planning.prior_radius_m} m, camera {cfg.camera.width}x{cfg.camera.height} "
          f"hfov {cfg.camera.hfov_deg} deg")
    for area in args.sizes:
        mesh, source = city_mesh(area, args.seed)
        plan_prior_path(mesh, cfg.planning, cfg.camera, cfg.rig) if area == args.sizes[0] else None  # warm-up (imports)
        t0 = time.perf_counter()
        path = plan_prior_path(mesh, cfg.planning, cfg.camera, cfg.rig)
        wall = time.perf_counter() - t0
        st, tm = path.stats, path.timings
        print(f"\n== {area:g} km^2 ({source}, {mesh.n_faces} faces, l_pad {path.l_pad:.1f} m)")
        print(f"  samples {st['samples']} (observable {st['observable']}, covered {st['covered']}), "
              f"candidate views {path.candidates} ({st['units_candidates']} units), visible pairs {st['visible_pairs']}")
        print(f"  chosen views {len(path.views)} ({st['units_kept']} units, {len(path.stop_positions)} stops), "
              f"tour {path.length:.0f} m, queue pops {st['queue_pops']}")
        print("  time " + ", ".join(f"{k} {v:.2f}s" for k, v in tm.items() if k != "total") + f" | total {wall:.2f}s")
        if not args.no_lp:
            # rebuild the candidate-unit matrix the removal saw
            from planning.candidate_views import candidate_positions, views_at
            from planning.priors import face_priors
            from planning.prior_path import _units_of
            from planning.sample import sample_mesh
            from planning.visibility import VisibilityParams, pairs_to_matrix, visibility_pairs

            p = cfg.planning
            samples = sample_mesh(mesh, face_priors(mesh, p.priors), p.sample_spacing_m, seed=p.seed)
            pos, _ = candidate_positions(samples.points, p.safe_height_m, p.prior_radius_m, cfg.rig.tilt_deg, seed=p.seed)
            cands = views_at(pos, cfg.rig.tilt_deg)
            si, vi = visibility_pairs(samples.points, samples.normals, cands, cfg.camera, VisibilityParams.from_config(p),
                                      mesh.raycasting_scene())
            unit, nu = _units_of(cands, args.rig)
            a = pairs_to_matrix(si, unit[vi], len(samples), nu)
            t1 = time.perf_counter()
            bound, status = lp_bound(a, args.lp_time)
            ratio = st["units_kept"] / bound if bound == bound and bound > 0 else float("nan")
            print(f"  LP lower bound {bound:.1f} units ({status}, {time.perf_counter() - t1:.1f}s): "
                  f"chosen / bound = {ratio:.3f}")



if __name__ == "__main__":
    main()
