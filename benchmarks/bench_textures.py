"""Benchmark of the scene loader's texture budget (``planning.texture_budget``).

Builds a T1-like GLB whose JPEG textures decode to far more than its file size (``--tiles``
terrain tiles of ``--side`` px, each over a 50 m square: ~1.2 cm texels at 4096 px), then
loads it in a fresh process per setting and prints: peak resident memory, decoded texture
MB, load time, and how far a nadir frame from the view plane (120 m, 1280 x 960, 70 deg)
moves against the whole-texture load (mean absolute RGB difference, 0-255).

Settings: the loader before the budget (``--baseline``: each texture decoded whole, the PIL
copy kept beside the array, as before 2026-12-24), no budget (every texel, the PIL copy
freed), and the budgets given (default 2048 and 256 MB). Ratios are against the baseline of
the same run.

    python benchmarks/bench_textures.py [--tiles 16] [--side 4096] [--budgets 2048,256]
"""

from __future__ import annotations

import argparse
import io
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def build(path: Path, tiles: int, side: int) -> None:
    import numpy as np
    import PIL.Image
    import trimesh

    rng = np.random.default_rng(0)
    sc = trimesh.Scene()
    n = int(np.ceil(np.sqrt(tiles)))
    for i in range(tiles):
        x0, y0 = (i % n) * 50.0, (i // n) * 50.0
        v = np.array([[x0, y0, 0], [x0 + 50, y0, 0], [x0 + 50, y0 + 50, 0], [x0, y0 + 50, 0]], float)
        uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
        small = (rng.random((side // 16, side // 16, 3)) * 255).astype(np.uint8)  # 19 cm blocks
        rgb = np.kron(small, np.ones((16, 16, 1), np.uint8))
        buf = io.BytesIO()
        PIL.Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
        buf.seek(0)
        mat = trimesh.visual.material.PBRMaterial(name=f"terrain_{i}", baseColorTexture=PIL.Image.open(buf))
        sc.add_geometry(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uv, material=mat),
                                        process=False), geom_name=f"terrain_{i}")
    sc.export(str(path))


CHILD = r"""
import json, sys, time
import numpy as np
sys.path.insert(0, {root!r})
from pathlib import Path
setting = {setting!r}
if setting == "baseline":  # the loader before the budget: whole textures, the PIL copy kept
    import planning.scene as S
    def whole(mesh, pending, budget_mb):
        for m, img in pending.items():
            mesh.materials[m].texture = np.ascontiguousarray(np.asarray(img.convert("RGB")), dtype=np.uint8)
    S._decode_textures = whole
    budget = None
else:
    import planning.scene as S
    budget = None if setting == "none" else float(setting)
t = time.perf_counter()
mesh = S.load_mesh(Path({glb!r}), texture_budget_mb=budget)
load_s = time.perf_counter() - t
# VmHWM: this process's own high-water mark (ru_maxrss would carry the parent's over exec)
peak = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1e3
from perception.render import Renderer
from planning.config import CameraConfig
from planning.view import rotation_from_heading_tilt
c = mesh.bounds.mean(axis=0)
rgb = Renderer(mesh, lighting="baked").render(CameraConfig(width=1280, height=960, hfov_deg=70.0),
                                               np.array([c[0], c[1], 120.0]), rotation_from_heading_tilt(0.0, 0.0)[0]).rgb
np.save({frame!r}, rgb)
print(json.dumps({{"peak_mb": peak, "load_s": load_s,
                  "texture_mb": sum(m.texture.nbytes for m in mesh.materials if m.texture is not None) / 1e6,
                  "notes": mesh.texture_notes}}))
"""


def main() -> None:
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tiles", type=int, default=16)
    ap.add_argument("--side", type=int, default=4096)
    ap.add_argument("--budgets", default="2048,256")
    args = ap.parse_args()
    con = Console()
    with tempfile.TemporaryDirectory() as d:
        glb = Path(d) / "t1.glb"
        with con.status(f"building {args.tiles} tiles of {args.side} px ..."):
            build(glb, args.tiles, args.side)
        con.print(f"{glb.name}: {glb.stat().st_size / 1e6:.1f} MB on disk, "
                  f"{3 * args.tiles * args.side ** 2 / 1e6:.0f} MB of RGB decoded")
        settings = ["baseline", "none"] + [b.strip() for b in args.budgets.split(",") if b.strip()]
        rows = {}
        for s in settings:
            with con.status(f"loading with {s} ..."):
                frame = str(Path(d) / f"frame-{s}.npy")
                code = CHILD.format(root=str(ROOT), setting=s, glb=str(glb), frame=frame)
                out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
                if out.returncode:
                    con.print(f"[red]{s} failed[/]\n{out.stderr[-2000:]}")
                    continue
                rows[s] = json.loads(out.stdout.strip().splitlines()[-1])
                rows[s]["frame"] = np.load(frame).astype(np.float32)
        base = rows.get("baseline")
        t = Table(title="bench_textures")
        for c in ("setting", "peak RSS MB", "x baseline", "textures MB", "load s", "frame diff vs whole (0-255)"):
            t.add_column(c, justify="right")
        for s, r in rows.items():
            ref = rows.get("none", base)
            diff = float(np.abs(r["frame"] - ref["frame"]).mean()) if ref is not None else float("nan")
            t.add_row(s if s in ("baseline", "none") else f"{s} MB", f"{r['peak_mb']:.0f}",
                      f"{r['peak_mb'] / base['peak_mb']:.2f}" if base else "-", f"{r['texture_mb']:.0f}",
                      f"{r['load_s']:.1f}", f"{diff:.2f}")
        con.print(t)
        for s, r in rows.items():
            for n in r["notes"]:
                con.print(f"  {s}: {n}")


if __name__ == "__main__":
    main()
