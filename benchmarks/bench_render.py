"""Benchmark of the textured renderer (issue 3 target: a 1-megapixel frame of a 0.8 km²
city in <= 0.5 s on this machine).

Generates (once, cached under out/bench/) a 900 x 900 m synthetic city (0.81 km²), then
times, on the same poses and in the same run:
  - the open3d ray cast alone,
  - ``perception.render.Renderer`` on T1 (baked, unlit) and T2 (sun-lit, with and without
    shadow rays),
  - a straightforward vectorised baseline (no per-pixel loop, but float64, per-pixel
    material gathers, hand-written bilinear with np.mod wrap, no grouping by material).
Prints median seconds per frame and the ratio baseline / renderer.

    .venv/bin/python benchmarks/bench_render.py [--size 900] [--repeats 3]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from planning.config import CameraConfig  # noqa: E402
from planning.scene import load_bundle  # noqa: E402
from planning.view import rotation_from_heading_tilt  # noqa: E402
from perception.render import Renderer, Sun  # noqa: E402


def baseline_render(r: Renderer, camera: CameraConfig, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """Unoptimised vectorised reference: same ray cast, then per-pixel float64 work."""
    import open3d as o3d

    mesh = r.mesh
    cx, cy = camera.principal
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    d = np.stack([(uu - cx) / camera.focal_x, (vv - cy) / camera.focal_y, np.ones_like(uu)], -1) @ rotation.T
    rays = np.concatenate([np.broadcast_to(position, d.shape), d], -1).reshape(-1, 6).astype(np.float32)
    ans = r.scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy()
    hit = np.isfinite(t)
    fid = ans["primitive_ids"].numpy()[hit].astype(np.int64)
    bary = ans["primitive_uvs"].numpy()[hit].astype(np.float64)
    w = np.stack([1 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], 1)
    uv = np.einsum("nk,nkc->nc", w, np.nan_to_num(mesh.uv.astype(np.float64))[mesh.faces[fid]])
    vc = np.einsum("nk,nkc->nc", w, mesh.vertex_colors.astype(np.float64)[mesh.faces[fid]][:, :, :3])
    mat = mesh.face_material[fid]
    col = np.zeros((len(fid), 3))
    sizes = np.array([(m.texture.shape[1], m.texture.shape[0]) if m.texture is not None else (1, 1) for m in mesh.materials])
    flat = np.concatenate([(m.texture if m.texture is not None else np.full((1, 1, 3), 255, np.uint8)).reshape(-1, 3)
                           for m in mesh.materials]).astype(np.float64)
    offs = np.concatenate([[0], np.cumsum(sizes[:, 0] * sizes[:, 1])[:-1]])
    tw, th, off = sizes[mat, 0], sizes[mat, 1], offs[mat]
    x = uv[:, 0] * tw - 0.5
    y = (1 - uv[:, 1]) * th - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)

    def texel(xi, yi):
        return flat[off + np.mod(yi, th) * tw + np.mod(xi, tw)]

    col = (texel(x0, y0) * (1 - fx) * (1 - fy) + texel(x0 + 1, y0) * fx * (1 - fy)
           + texel(x0, y0 + 1) * (1 - fx) * fy + texel(x0 + 1, y0 + 1) * fx * fy)
    base = np.array([m.base_color[:3] for m in mesh.materials], np.float64)
    col = col / 255.0 * base[mat] * vc
    n = ans["primitive_normals"].numpy()[hit].astype(np.float64)
    n[np.einsum("ij,ij->i", n, rays[hit, 3:]) > 0] *= -1
    s = r.sun.direction
    col *= (r.sun.ambient + r.sun.intensity * np.maximum(n @ s, 0))[:, None]
    rgb = np.zeros((len(t), 3), np.uint8)
    rgb[hit] = np.clip(col * 255, 0, 255).astype(np.uint8)
    return rgb.reshape(camera.height, camera.width, 3)


CPU: list[float] = []


def _time(fn, repeats: int) -> float:
    """Median wall seconds; the median CPU seconds (all threads) go to ``CPU`` (on a
    shared, loaded machine wall time inflates, CPU time much less)."""
    fn()  # warm-up (BVH build, ray cache)
    ts, cs = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    CPU.append(float(np.median(cs)))
    return float(np.median(ts))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=float, default=900.0, help="city side in metres (900 -> 0.81 km²)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import open3d as o3d

    from mission.world.synth import synth_bundle

    root = ROOT / "out" / "bench" / f"city{int(args.size)}"
    if not (root / "scene.yaml").is_file():
        t0 = time.perf_counter()
        synth_bundle(root, size=args.size, n_changes=6, seed=0)
        print(f"generated {root} in {time.perf_counter() - t0:.1f} s")
    t0 = time.perf_counter()
    b = load_bundle(root)
    print(f"load_bundle: {time.perf_counter() - t0:.2f} s  T1 {b.t1.n_faces} faces, T2 {b.t2.n_faces} faces, "
          f"GLB {(root / 't1.glb').stat().st_size / 1e6:.1f} + {(root / 't2.glb').stat().st_size / 1e6:.1f} MB")
    cam = CameraConfig(width=1152, height=868, hfov_deg=70.0)  # 1.0 MP
    print(f"frame {cam.width} x {cam.height} = {cam.width * cam.height / 1e6:.2f} MP, {args.repeats} repeats, median per pose")
    poses = [(np.array([0.0, 0.0, 120.0]), rotation_from_heading_tilt(0, 0)[0])]
    poses += [(np.array([0.0, 0.0, 120.0]), rotation_from_heading_tilt(h, 30.0)[0]) for h in (0, 90, 180, 270)]
    r1 = Renderer(b.t1, lighting="baked")
    r2 = Renderer(b.t2, lighting="none", sun=Sun(230, 36))
    r2s = Renderer(b.t2, lighting="none", sun=Sun(230, 36, shadows=True))
    rows = []

    def cast_only(r, p, R):
        _, rays = r.rays(cam, p, R)
        r.scene.cast_rays(o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)))

    for label, fn in (
        ("ray cast only (T1)", lambda p, R: cast_only(r1, p, R)),
        ("Renderer T1 baked", lambda p, R: r1.render(cam, p, R)),
        ("Renderer T2 sun", lambda p, R: r2.render(cam, p, R)),
        ("Renderer T2 sun + shadows", lambda p, R: r2s.render(cam, p, R)),
        ("baseline T2 sun (unoptimised)", lambda p, R: baseline_render(r2, cam, p, R)),
    ):
        CPU.clear()
        reps = 1 if label.startswith("baseline") else args.repeats
        ts = [_time(lambda: fn(p, R), reps) for p, R in poses]
        rows.append((label, float(np.mean(ts))))
        print(f"  {label:32s} {np.mean(ts):6.3f} s/frame wall, {np.mean(CPU):6.3f} s CPU  "
              f"(nadir {ts[0]:.3f}, oblique {np.mean(ts[1:]):.3f})")
    print(f"load average now: {' '.join(f'{x:.1f}' for x in __import__('os').getloadavg())} on {__import__('os').cpu_count()} cores")
    ours = dict(rows)["Renderer T2 sun"]
    base = dict(rows)["baseline T2 sun (unoptimised)"]
    print(f"speed-up over the baseline: {base / ours:.2f}x;  target <= 0.5 s/frame: "
          f"{'met' if ours <= 0.5 else 'NOT met'} ({ours:.3f} s, T2 lit without shadows)")
    # same image? (the baseline has no remap fixed-point rounding)
    p, R = poses[0]
    a = r2.render(cam, p, R).rgb.astype(float)
    c = baseline_render(r2, cam, p, R).astype(float)
    print(f"renderer vs baseline mean |difference|: {np.abs(a - c).mean():.2f} / 255")


if __name__ == "__main__":
    main()
