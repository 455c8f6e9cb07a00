"""Shared fixtures: tiny generated scenes built with trimesh (boxes on a textured ground)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def write_box_bundle(root: Path, boxes: list[tuple[float, float, float, float, float]], size: float = 120.0,
                     name: str = "tiny", t2_boxes: list | None = None) -> Path:
    """Write a scene bundle: a textured ground square of side ``size`` and boxes
    ``(cx, cy, sx, sy, height)`` labelled building (node names carry the label)."""
    import trimesh
    from PIL import Image

    root.mkdir(parents=True, exist_ok=True)

    def build(box_list):
        scene = trimesh.Scene()
        ground = trimesh.creation.box((size, size, 1.0))
        ground.apply_translation((0, 0, -0.5))
        rng = np.random.default_rng(1)
        tex = Image.fromarray((rng.random((64, 64, 3)) * 255).astype(np.uint8))
        uv = ground.vertices[:, :2] / 10.0
        ground.visual = trimesh.visual.TextureVisuals(uv=uv, material=trimesh.visual.material.PBRMaterial(
            name="terrain_ground", baseColorTexture=tex))
        scene.add_geometry(ground, node_name="terrain_ground", geom_name="terrain_ground")
        for i, (cx, cy, sx, sy, h) in enumerate(box_list):
            b = trimesh.creation.box((sx, sy, h))
            b.apply_translation((cx, cy, h / 2.0))
            b.visual = trimesh.visual.ColorVisuals(b, vertex_colors=np.tile([180, 170, 160, 255], (len(b.vertices), 1)))
            scene.add_geometry(b, node_name=f"building_{i:02d}", geom_name=f"building_{i:02d}")
        return scene

    build(boxes).export(root / "t1.glb")
    manifest = {
        "name": name,
        "origin": {"lat": 60.1699, "lon": 24.9384, "alt": 12.0},
        "frame": "enu",
        "t1": "t1.glb",
        "labels": {"from": "names"},
    }
    if t2_boxes is not None:
        build(t2_boxes).export(root / "t2.glb")
        manifest["t2"] = "t2.glb"
    import yaml

    (root / "scene.yaml").write_text(yaml.safe_dump(manifest, sort_keys=False))
    return root


@pytest.fixture
def box_bundle(tmp_path: Path) -> Path:
    return write_box_bundle(tmp_path / "tiny", [(0.0, 0.0, 20.0, 20.0, 30.0), (30.0, 25.0, 15.0, 10.0, 50.0)])
