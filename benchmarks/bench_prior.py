"""Benchmark of prior path planning (paper Sec. 4, supplementary B) on synthetic cities.

For cities of about 0.1, 0.4, 0.8 and 2 km^2 prints: samples, candidate views, chosen views,
tour length, planning time per stage (``improvement``: the local improvement, step 6 of
``planning.prior_path``, run with ``--improve``), and the ratio of chosen units (stations for the
five-camera rig, views for the gimbal) to the set-cover LP lower bound on the same
visibility matrix (min sum x_u s.t. A x >= 1 for every constrained sample -- the samples the
removal must cover, seen by at least ``planning.min_observers`` candidate stations --,
0 <= x <= 1; scipy.optimize.linprog, HiGHS, by constraint generation).

Cities come from ``mission.world.synth.synth_bundle`` when it is importable, else from a
small random box-city generator below (blocks of boxes of varied height on a ground plane,
built in memory as a ``planning.scene.Mesh``).

    .venv/bin/python benchmarks/bench_prior.py [--sizes 0.1 0.4 0.8 2] [--rig five|gimbal]
        [--spacing 3.0] [--min-observers 1] [--no-lp] [--method fast|exact|culled] [--baseline exact|none]
        [--scene 0.8=out/scenes/city-900] [--repeat 3] [--improve] [--ilp] [--removal-spacing 6]

Each city is planned with ``--method`` (default 'culled', the planner's default; 'fast' adds
probe-station occlusion) and, in the same run, with ``--baseline`` (default 'exact', the
previous implementation: box footprints, per-view frustum tests); the script prints the time
ratio and the agreement of the two visibility matrices (identical entries, samples observable
under one but not the other), the process CPU time of each plan (all threads: on the shared
machine wall times vary with the load) and that every constrained sample (seen by at least
``planning.min_observers`` candidate stations) is covered.

With ``--removal-spacing S`` the ``--method`` run removes views on samples S metres apart and
checks the result against all samples (``planning.coverage``) while the baseline run removes on
all samples; the method's chosen units are then compared with the LP bound of the baseline's
full-resolution matrix, and the share of the baseline's constrained samples they observe is
printed (the rule of the coarse run is its own: ``planning.coverage``, step 3).
"""

from __future__ import annotations

import argparse
import math
import os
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


def city_mesh(area_km2: float, seed: int, scenes: dict[float, str] | None = None) -> tuple[Mesh, str]:
    if scenes and area_km2 in scenes:
        from planning.scene import load_bundle

        return load_bundle(Path(scenes[area_km2]), with_t2=False, with_changes=False).t1, scenes[area_km2]
    side = math.sqrt(area_km2) * 1000.0
    try:
        from mission.world.synth import synth_bundle  # type: ignore[attr-defined]
        from planning.scene import load_bundle
    except ImportError:
        return box_city(side, seed), "box_city"
    tmp = Path(tempfile.mkdtemp(prefix="bench_prior_"))
    synth_bundle(tmp / "city", size=side, n_changes=0, seed=seed)
    return load_bundle(tmp / "city", with_t2=False, with_changes=False).t1, "synth_bundle"


def cover_rows(a, rows: np.ndarray | None = None):
    """The binary CSR pattern of ``a (N, U)`` restricted to the samples ``rows`` (bool, default
    all), without the rows no unit sees: the constraint matrix of the set cover."""
    from scipy import sparse

    a = sparse.csr_matrix(a, dtype=np.float64)
    a.data[:] = 1.0
    if rows is not None and len(rows) == a.shape[0]:
        a = a[np.asarray(rows, bool)]
    return a[np.diff(a.indptr) > 0]


def lp_bound(a, time_limit: float, rows: np.ndarray | None = None) -> tuple[float, str]:
    """Set-cover LP lower bound on the units of ``a (N, U)`` that cover the samples ``rows``
    (bool, default all; rows with no unit dropped). Solved by constraint generation: the LP
    over a subset of the rows (the samples seen by the fewest units) is a lower bound; its
    solution is checked against every row and the violated rows are added until none is
    (then it is the optimum of the full LP). Much faster than one HiGHS call on ~10^5 rows."""
    from scipy.optimize import linprog

    a = cover_rows(a, rows)
    u = a.shape[1]
    nnz = np.diff(a.indptr)
    active = np.zeros(a.shape[0], bool)
    active[np.argsort(nnz, kind="stable")[:min(2000, a.shape[0])]] = True
    t_end = time.perf_counter() + time_limit
    for _ in range(100):
        sub = a[active]
        res = linprog(np.ones(u), A_ub=-sub, b_ub=-np.ones(sub.shape[0]), bounds=(0, 1), method="highs",
                      options={"time_limit": max(t_end - time.perf_counter(), 1.0), "presolve": True})
        if res.status != 0:
            return float("nan"), f"status {res.status}: {res.message}"
        slack = a @ res.x - 1.0
        viol = np.flatnonzero((slack < -1e-7) & ~active)
        if not len(viol):
            return float(res.fun), f"optimal, {int(active.sum())} of {a.shape[0]} rows generated"
        active[viol[np.argsort(slack[viol], kind="stable")[:2000]]] = True
    return float("nan"), "constraint generation did not converge"


def ilp_bounds(a, time_limit: float, rows: np.ndarray | None = None) -> tuple[float, float, str]:
    """The integer set cover on the same rows as ``lp_bound``: one HiGHS MILP
    (scipy.optimize.milp) with a time limit. Returns (lower bound, best cover found, status):
    HiGHS's dual bound and the size of its incumbent. With min_observers > 1 the LP bound has a
    large integrality gap (a sample seen by >= k stations is covered by x = 1/k on each), so
    the incumbent tells how far the removal is from a cover that exists."""
    from scipy.optimize import Bounds, LinearConstraint, milp

    a = cover_rows(a, rows)
    u = a.shape[1]
    res = milp(np.ones(u), constraints=LinearConstraint(a, lb=1.0), integrality=np.ones(u), bounds=Bounds(0, 1),
               options={"time_limit": float(time_limit), "presolve": True})
    if res.x is None:
        return float("nan"), float("nan"), f"status {res.status}: {res.message}"
    bound = getattr(res, "mip_dual_bound", None)
    lower = float(res.fun if bound is None or bound != bound else bound)
    return lower, float(np.round(res.x).sum()), "optimal" if res.status == 0 else "time limit"


def realtime_step(mesh: Mesh, cfg, path) -> None:
    """Time of the calls the online planner makes per step: hull samples (q = 1), real-time
    candidate views (5 m radius) around a 30 x 30 x 25 m target at the scene centre, and
    delta for (a) 300 of those views x the hull samples, (b) all of them x hull + prior samples
    within 150 m."""
    from planning.candidate_views import candidate_views
    from planning.sample import Samples, sample_hull
    from planning.view import SOURCE_REALTIME
    from planning.visibility import VisibilityParams, visibility_matrix

    c = mesh.bounds[:, :2].mean(axis=0)
    corners = np.array([[x, y, z] for x in (-15, 15) for y in (-15, 15) for z in (0, 25)], float) + [c[0], c[1], 0.0]
    scene = mesh.raycasting_scene()
    params = VisibilityParams.from_config(cfg.planning)
    t0 = time.perf_counter()
    hull = sample_hull(corners, 1.5)
    views = candidate_views(corners, cfg.planning.safe_height_m, cfg.planning.realtime_radius_m, cfg.rig.tilt_deg,
                            seed=1, source=SOURCE_REALTIME)
    t1 = time.perf_counter()
    sub = views.subset(np.arange(min(300, len(views))))
    near = np.linalg.norm(path.samples.points[:, :2] - c, axis=1) < 150.0
    both = Samples.concat([hull, path.samples.subset(np.flatnonzero(near))])
    print(f"\n== real-time step (target hull 30x30x25 m): {len(hull)} hull samples, {len(views)} candidate views "
          f"(sampling + views {1000 * (t1 - t0):.0f} ms); the online planner uses 'culled'")
    reps = 5
    got = {}
    for method in ("culled", "exact"):
        visibility_matrix(hull.points[:10], hull.normals[:10], sub, cfg.camera, params, scene, method=method)  # compile
        t2 = time.perf_counter()
        for _ in range(reps):
            vis_a = visibility_matrix(hull.points, hull.normals, sub, cfg.camera, params, scene, method=method)
        t3 = time.perf_counter()
        vis_b = visibility_matrix(both.points, both.normals, views, cfg.camera, params, scene, method=method)
        t4 = time.perf_counter()
        got[method] = (vis_a, vis_b)
        print(f"  [{method}] delta(300 views x hull samples): {1000 * (t3 - t2) / reps:.1f} ms ({vis_a.nnz} pairs); "
              f"delta({len(views)} views x {len(both)} hull + prior samples): {1000 * (t4 - t3):.0f} ms ({vis_b.nnz} pairs)")
    same = all((got["culled"][k] != got["exact"][k]).nnz == 0 for k in range(2))
    print(f"  culled and exact matrices identical: {same}")


def agreement(a, b) -> dict[str, float]:
    """Agreement of two ``(N, U)`` unit matrices: fraction of identical entries among the
    union of their nonzeros, entries only in one, samples observable in one only."""
    from scipy import sparse

    a = sparse.csr_matrix(a, dtype=np.int16)
    b = sparse.csr_matrix(b, dtype=np.int16)
    union = (abs(a) + abs(b)).nnz
    diff = (a != b).nnz
    ab, bb = a.astype(bool), b.astype(bool)
    oa, ob = np.diff(ab.indptr) > 0, np.diff(bb.indptr) > 0
    return {"identical": 1.0 - diff / max(union, 1), "differing": diff, "only_base": (ab > bb).nnz,
            "only_fast": (bb > ab).nnz, "obs_base_only": int((oa & ~ob).sum()), "obs_fast_only": int((ob & ~oa).sum())}


def _ratio(a: float, b: float) -> str:
    return f"{a / b:.3f}" if b == b and b > 0 else "n/a"


def report(area, source, mesh, path, wall, label, args) -> float:
    st, tm = path.stats, path.timings
    print(f"  [{label}] samples {st['samples']} (observable {st['observable']}, covered {st['covered']}), "
          f"candidate views {path.candidates} ({st['units_candidates']} units), visible pairs {st['visible_pairs']}")
    print(f"  [{label}] chosen views {len(path.views)} ({st['units_kept']} units, {len(path.stop_positions)} stops), "
          f"tour {path.length:.0f} m, queue pops {st['queue_pops']}; removal kept {st.get('units_kept_removal', '?')} "
          f"units, local improvement {st.get('swaps', 0)} swaps + {st.get('drops', 0)} drops")
    print(f"  [{label}] time " + ", ".join(f"{k} {v:.2f}s" for k, v in tm.items() if k != "total") + f" | total {wall:.2f}s")
    if not args.no_lp:
        # the removal must cover the constrained samples (seen by >= min_observers stations) only;
        # the bound over every observable sample (the figure before min_observers) is printed too
        for rows, what in ((path.constrained, f"the {int(path.constrained.sum())} constrained samples"),
                           (None, "all observable samples")):
            t1 = time.perf_counter()
            bound, status = lp_bound(path.units, args.lp_time, rows)
            print(f"  [{label}] LP lower bound {bound:.1f} units on {what} ({status}, "
                  f"{time.perf_counter() - t1:.1f}s): chosen / bound = {_ratio(st['units_kept'], bound)}")
            if args.ilp and rows is not None:
                t1 = time.perf_counter()
                lo, best, status = ilp_bounds(path.units, args.lp_time, rows)
                print(f"  [{label}] integer set cover on {what} (HiGHS MILP): lower bound {lo:.1f}, best cover found {best:.0f} "
                      f"({status}, {time.perf_counter() - t1:.1f}s): chosen / best cover = {_ratio(st['units_kept'], best)}, "
                      f"chosen / lower bound = {_ratio(st['units_kept'], lo)}")
    return wall


def coarse_report(path, base, args) -> None:
    """The coarse-to-fine run (``path``) against the full-resolution removal (``base``, same
    samples): chosen units, coverage of the base's constrained samples, LP bound of its matrix."""
    from scipy import sparse

    st = path.stats
    units = sparse.csc_matrix(base.units)
    seen = np.diff(sparse.csr_matrix(path.vis).indptr) > 0
    con = base.constrained
    print(f"  [coarse {args.removal_spacing:g} m] removal on {st['removal_samples']} of {st['samples']} samples, "
          f"{st['checked_after_removal']} checked against every candidate, {st['units_added_by_check']} units added, "
          f"{st['units_dropped_by_check']} dropped; chosen units {st['units_kept']} vs {base.stats['units_kept']} "
          f"({st['units_kept'] / max(base.stats['units_kept'], 1):.3f}), tour {path.length:.0f} m vs {base.length:.0f} m")
    print(f"  [coarse {args.removal_spacing:g} m] the full-resolution rule's {int(con.sum())} constrained samples observed: "
          f"{seen[con].mean():.5f}; its own {int(path.constrained.sum())}: {seen[path.constrained].mean():.5f}")
    if not args.no_lp:
        t1 = time.perf_counter()
        bound, status = lp_bound(units, args.lp_time, con)
        print(f"  [coarse {args.removal_spacing:g} m] LP lower bound of the full-resolution matrix {bound:.1f} units "
              f"({status}, {time.perf_counter() - t1:.1f}s): chosen / bound = {_ratio(st['units_kept'], bound)} "
              f"(full-resolution removal {_ratio(base.stats['units_kept'], bound)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", type=float, nargs="+", default=[0.1, 0.4, 0.8, 2.0], help="city areas in km^2")
    ap.add_argument("--rig", choices=["five", "gimbal"], default="five")
    ap.add_argument("--spacing", type=float, default=None, help="sample spacing m (default: the config's)")
    ap.add_argument("--min-observers", type=int, default=None,
                    help="planning.min_observers (default: the config's; 1 = every observable sample is a hard constraint)")
    ap.add_argument("--no-lp", action="store_true", help="skip the LP lower bound")
    ap.add_argument("--ilp", action="store_true",
                    help="also solve the integer set cover on the constrained samples (HiGHS MILP, --lp-time limit)")
    ap.add_argument("--lp-time", type=float, default=120.0, help="HiGHS time limit per city (s)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--method", choices=["fast", "culled", "exact"], default="culled")
    ap.add_argument("--baseline", choices=["exact", "culled", "none"], default="exact")
    ap.add_argument("--scene", nargs="*", default=[], metavar="KM2=DIR",
                    help="use a scene bundle for a size, e.g. 0.8=out/scenes/city-900")
    ap.add_argument("--removal-spacing", type=float, default=None,
                    help="planning.removal_spacing_m of the --method run (coarse-to-fine removal, planning.coverage); "
                         "the --baseline run keeps the full-resolution removal: use --baseline culled to compare the two")
    ap.add_argument("--improve", action="store_true",
                    help="run the local improvement after the greedy removal (step 6 of planning.prior_path)")
    ap.add_argument("--no-realtime", action="store_true", help="skip the real-time step timing")
    ap.add_argument("--repeat", type=int, default=1, help="alternate method and baseline this many times; "
                    "report the minimum time of each (the machine is shared)")
    args = ap.parse_args()

    from mission.config import load_config
    from planning.prior_path import plan_prior_path
    from planning.visibility import PROBE_STATS

    scenes = {float(k): v for k, v in (item.split("=", 1) for item in args.scene)}
    cfg = load_config()
    p_method = cfg.planning
    cfg.rig.kind = args.rig
    if args.spacing is not None:
        cfg.planning.sample_spacing_m = args.spacing
    if args.min_observers is not None:
        cfg.planning.min_observers = args.min_observers
    if args.removal_spacing is not None:
        p_method = cfg.planning.model_copy(update={"removal_spacing_m": args.removal_spacing})
    print(f"rig {args.rig}, spacing {cfg.planning.sample_spacing_m} m, min_observers {cfg.planning.min_observers}, safe height {cfg.planning.safe_height_m} m, "
          f"prior radius {cfg.planning.prior_radius_m} m, camera {cfg.camera.width}x{cfg.camera.height} "
          f"hfov {cfg.camera.hfov_deg} deg, method {args.method} vs baseline {args.baseline}")
    for area in args.sizes:
        mesh, source = city_mesh(area, args.seed, scenes)
        if area == args.sizes[0]:  # warm-up: imports and first calls of open3d / OR-Tools, not timed
            plan_prior_path(box_city(150.0, 1), cfg.planning, cfg.camera, cfg.rig, visibility_method=args.method)
        print(f"\n== {area:g} km^2 ({source}, {mesh.n_faces} faces)")
        # method and baseline alternate --repeat times on the shared machine; the minimum counts
        # keyed by role ('m' the method run, 'b' the baseline run): the two may share a method
        walls: dict[str, list[float]] = {"m": [], "b": []}
        vis_t: dict[str, list[float]] = {"m": [], "b": []}
        cpus: dict[str, list[float]] = {"m": [], "b": []}
        for rep in range(args.repeat):
            runs = [("m", args.method, p_method)]
            if args.baseline != "none" and rep < args.repeat - 1:
                runs.append(("b", args.baseline, cfg.planning))
            for role, meth, planning in runs:
                t0, c0 = time.perf_counter(), time.process_time()
                p_ = plan_prior_path(mesh, planning, cfg.camera, cfg.rig, visibility_method=meth, improve=args.improve)
                walls[role].append(time.perf_counter() - t0)
                cpus[role].append(time.process_time() - c0)
                vis_t[role].append(p_.timings["visibility"])
        path = p_
        if args.removal_spacing is not None:  # the LP bound needs the full-resolution matrix: after the baseline
            args.no_lp, no_lp = True, args.no_lp
        if args.repeat > 1:
            print(f"  [{args.method}] totals " + " ".join(f"{w:.2f}" for w in walls["m"]) + " s, visibility "
                  + " ".join(f"{w:.2f}" for w in vis_t["m"]) + " s")
        path.timings["visibility"] = min(vis_t["m"])
        wall = report(area, source, mesh, path, min(walls["m"]), args.method, args)
        if args.removal_spacing is not None:
            args.no_lp = no_lp
        if args.method == "fast" and PROBE_STATS:
            ps = PROBE_STATS
            rays = ps["probe_rays"] + ps["undecided_rays"] + ps["recheck_rays"]
            print(f"  [fast] rays {rays} of {ps['pairs']} pairs ({rays / max(ps['pairs'], 1):.3f}): probes "
                  f"{ps['probe_rays']}, undecided {ps['undecided_rays']}, re-checked {ps['recheck_rays']}")
            print("  [fast] visibility split: " + ", ".join(f"{k[2:]} {v:.2f}s" for k, v in ps.items() if k.startswith("t_")))
        print(f"  [{args.method}] process CPU {min(cpus['m']):.2f}s (all threads), load average "
              f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        st = path.stats
        print(f"  [{args.method}] every constrained sample (seen by >= {st['min_observers']} candidate stations) covered: "
              f"{st['coverage_of_constrained'] == 1.0}; observable samples covered {st['covered']} / {st['observable']}")
        if args.baseline != "none":
            t0, c0 = time.perf_counter(), time.process_time()
            base = plan_prior_path(mesh, cfg.planning, cfg.camera, cfg.rig, visibility_method=args.baseline,
                                   improve=args.improve)
            walls["b"].append(time.perf_counter() - t0)
            cpus["b"].append(time.process_time() - c0)
            vis_t["b"].append(base.timings["visibility"])
            if args.repeat > 1:
                print(f"  [{args.baseline}] totals " + " ".join(f"{w:.2f}" for w in walls["b"]) + " s, visibility "
                      + " ".join(f"{w:.2f}" for w in vis_t["b"]) + " s")
            base.timings["visibility"] = min(vis_t["b"])
            bwall = report(area, source, mesh, base, min(walls["b"]), args.baseline, args)
            print(f"  [{args.baseline}] process CPU {min(cpus['b']):.2f}s (all threads)")
            vb, vf = base.timings["visibility"], path.timings["visibility"]
            print(f"  {args.method} vs {args.baseline}: total {wall:.2f}s / {bwall:.2f}s = {wall / bwall:.3f}, "
                  f"visibility {vf:.2f}s / {vb:.2f}s = {vf / vb:.3f} (x{vb / vf:.2f} faster)")
            if args.removal_spacing is not None:
                coarse_report(path, base, args)
            else:
                ag = agreement(base.units, path.units)
                print(f"  agreement: {ag['identical']:.4f} of entries identical ({ag['differing']} differ: "
                      f"{ag['only_base']} only {args.baseline}, {ag['only_fast']} only {args.method}); observable "
                      f"samples only under {args.baseline} {ag['obs_base_only']}, only under {args.method} "
                      f"{ag['obs_fast_only']}; chosen units {path.stats['units_kept']} vs {base.stats['units_kept']}")
        if area == args.sizes[0] and not args.no_realtime:
            realtime_step(mesh, cfg, path)
        sys.stdout.flush()


if __name__ == "__main__":
    main()
