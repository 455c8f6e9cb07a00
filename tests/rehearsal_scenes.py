"""Tiny textured scene bundles for the online-planner / rehearsal tests: a ground square
with the perception tests' non-repeating noise texture (features of metres), textured box
buildings, a T2 world with boxes added / removed, and ground-truth hulls."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_textured_bundle(root: Path, t1_boxes: list, t2_boxes: list, size: float = 240.0, name: str = "tiny-town",
                          changes: list[tuple[str, str, tuple]] | None = None) -> Path:
    """Boxes ``(cx, cy, sx, sy, h)``; ``changes``: ``(id, kind, box)`` ground-truth hulls."""
    import trimesh
    import yaml
    from PIL import Image

    root.mkdir(parents=True, exist_ok=True)
    from perception_scenes import _texture

    ground_tex = Image.fromarray(_texture(3))
    roof_tex = Image.fromarray(_texture(10))

    def planar_uv(v):  # one non-repeating texture over the square; walls mix in the height
        return np.stack([(v[:, 0] + 0.37 * v[:, 2]) / size + 0.5, (v[:, 1] + 0.61 * v[:, 2]) / size + 0.5], axis=1)

    def build(boxes):
        scene = trimesh.Scene()
        g = trimesh.creation.box((size, size, 1.0))
        g.apply_translation((0, 0, -0.5))
        g.visual = trimesh.visual.TextureVisuals(uv=planar_uv(g.vertices), material=trimesh.visual.material.PBRMaterial(
            name="terrain_ground", baseColorTexture=ground_tex))
        scene.add_geometry(g, node_name="terrain_ground", geom_name="terrain_ground")
        for i, (cx, cy, sx, sy, h) in enumerate(boxes):
            b = trimesh.creation.box((sx, sy, h))
            b.apply_translation((cx, cy, h / 2.0))
            b = b.subdivide()  # unshared-enough vertices for the planar map
            b.visual = trimesh.visual.TextureVisuals(uv=planar_uv(b.vertices), material=trimesh.visual.material.PBRMaterial(
                name=f"building_{i:02d}", baseColorTexture=roof_tex))
            scene.add_geometry(b, node_name=f"building_{i:02d}", geom_name=f"building_{i:02d}")
        return scene

    build(t1_boxes).export(root / "t1.glb")
    build(t2_boxes).export(root / "t2.glb")
    manifest = {"name": name, "origin": {"lat": 60.1699, "lon": 24.9384, "alt": 12.0}, "frame": "enu",
                "t1": "t1.glb", "t2": "t2.glb", "t1_lighting": "baked", "t2_lighting": "none", "labels": {"from": "names"}}
    if changes:
        (root / "changes").mkdir(exist_ok=True)
        manifest["changes"] = []
        for cid, kind, (cx, cy, sx, sy, h) in changes:
            b = trimesh.creation.box((sx, sy, h))
            b.apply_translation((cx, cy, h / 2.0))
            b.export(root / "changes" / f"{cid}.ply")
            manifest["changes"].append({"id": cid, "kind": kind, "hull": f"changes/{cid}.ply"})
    (root / "scene.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return root


def small_config(path: Path, width: int = 480, rig: str = "five", spacing: float = 4.0) -> Path:
    """A low-resolution copy of field_configs/rehearsal.yaml for fast tests."""
    import yaml

    base = Path(__file__).resolve().parent.parent / "field_configs" / "rehearsal.yaml"
    cfg = yaml.safe_load(base.read_text())
    cfg["camera"].update(width=width, height=width * 3 // 4)
    cfg["rig"]["kind"] = rig
    cfg["planning"]["sample_spacing_m"] = spacing
    # the strict coverage rule: on these 160 m scenes seen from 70 m the relaxed default
    # (min_observers 5) drops the only stations whose pairs overlap the changed building
    cfg["planning"]["min_observers"] = 1
    path.write_text(yaml.safe_dump(cfg, sort_keys=False))
    return path
