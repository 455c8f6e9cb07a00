"""The scene loader's texture budget (``planning.texture_budget``): a scene that fits keeps
every texel; one that does not halves its finest textures first, decodes JPEGs at a reduced
scale, and still renders the same colours."""

from __future__ import annotations

import io

import numpy as np
import PIL.Image
import pytest
import trimesh

from perception.render import Renderer
from planning.config import CameraConfig
from planning.scene import SceneError, load_mesh
from planning.texture_budget import plan_reductions, texel_sizes
from planning.view import rotation_from_heading_tilt


def _jpeg(rgb: np.ndarray) -> PIL.Image.Image:
    buf = io.BytesIO()
    PIL.Image.fromarray(rgb).save(buf, format="JPEG", quality=95)
    buf.seek(0)
    return PIL.Image.open(buf)


def _blocks(side: int, block: int, seed: int) -> np.ndarray:
    """A texture of ``block``-px squares of random colour: box filters keep its colours."""
    rng = np.random.default_rng(seed)
    small = (rng.random((side // block, side // block, 3)) * 255).astype(np.uint8)
    return np.kron(small, np.ones((block, block, 1), np.uint8))


def _two_quads_glb(path, fine_px: int = 1024, coarse_px: int = 256, jpeg: bool = True):
    """A 10 m terrain quad under a ``fine_px`` texture (~1 cm texels) and a 100 m one under
    a ``coarse_px`` texture (~39 cm texels), side by side."""
    sc = trimesh.Scene()
    for name, x0, size, px, seed in (("terrain_fine", 0.0, 10.0, fine_px, 1), ("terrain_coarse", 20.0, 100.0, coarse_px, 2)):
        v = np.array([[x0, 0, 0], [x0 + size, 0, 0], [x0 + size, size, 0], [x0, size, 0]], float)
        uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
        rgb = _blocks(px, 32, seed)
        img = _jpeg(rgb) if jpeg else PIL.Image.fromarray(rgb)
        mat = trimesh.visual.material.PBRMaterial(name=name, baseColorTexture=img)
        sc.add_geometry(trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], visual=trimesh.visual.TextureVisuals(uv=uv, material=mat),
                                        process=False), geom_name=name)
    sc.export(str(path))
    return path


def test_plan_halves_the_finest_texels_first_and_unsampled_textures_before_them():
    sizes = [(1024, 1024), (1024, 1024), (512, 512)]
    texel = np.array([0.01, 0.04, np.inf])  # the third: no face samples it
    full = sum(3 * w * h for w, h in sizes)
    assert [r.k for r in plan_reductions(sizes, texel, full)] == [1, 1, 1]  # it fits: nothing reduced
    # a quarter of the third texture's bytes over: the unsampled one goes first
    r = plan_reductions(sizes, texel, full - 3 * 512 * 512 // 4)
    assert [x.k for x in r] == [1, 1, 2]
    # much less: the finest (1 cm) halves until it is as coarse as the second (4 cm: k = 4), then both
    r = plan_reductions(sizes, texel, 3 * 1024 * 1024 * 0.2)
    assert r[0].k >= 4 and r[0].k * 0.01 <= 2 * r[1].k * 0.04
    assert sum(3 * x.kept_size[0] * x.kept_size[1] for x in r) <= 3 * 1024 * 1024 * 0.2
    # no side above max_side, whatever the budget
    assert plan_reductions([(40000, 100)], np.array([0.01]), 1e12, max_side=16384)[0].kept_size == (10000, 25)


def test_texel_size_is_metres_of_surface_per_texel():
    v = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    uv = np.array([[0, 0], [2, 0], [2, 2], [0, 2]], np.float32)  # REPEATed twice per side
    t = texel_sizes(v, f, uv, np.zeros(2, np.int64), [(100, 100)])
    assert t[0] == pytest.approx(10.0 / 200.0)
    assert np.isinf(texel_sizes(v, f, np.full((4, 2), np.nan, np.float32), np.zeros(2, np.int64), [(100, 100)])[0])


@pytest.mark.parametrize("jpeg", [True, False])
def test_a_scene_over_budget_keeps_its_coarse_texture_and_renders_the_same_colours(tmp_path, jpeg):
    path = _two_quads_glb(tmp_path / "t1.glb", jpeg=jpeg)
    whole = load_mesh(path)  # the default budget: 3.1 MB fits
    assert whole.texture_notes == []
    assert sorted(m.texture.shape[0] for m in whole.materials) == [256, 1024]
    small = load_mesh(path, texture_budget_mb=1.0)
    fine = next(m for m in small.materials if m.name == "terrain_fine")
    coarse = next(m for m in small.materials if m.name == "terrain_coarse")
    assert coarse.texture.shape == (256, 256, 3)  # its 39 cm texels were never the finest
    assert fine.texture.shape[0] in (256, 512)  # 1 cm -> 2 or 4 cm texels
    assert sum(m.texture.nbytes for m in small.materials) <= 1e6
    assert small.texture_notes and "1 of 2 textures reduced" in small.texture_notes[0]
    # the camera sees the same colours: nadir over the fine quad, 15 m up (~2 cm pixels)
    cam = CameraConfig(width=160, height=120, hfov_deg=40.0)
    rot = rotation_from_heading_tilt(0.0, 0.0)[0]
    pos = np.array([5.0, 5.0, 15.0])
    a = Renderer(whole, lighting="baked").render(cam, pos, rot).rgb.astype(float)
    b = Renderer(small, lighting="baked").render(cam, pos, rot).rgb.astype(float)
    assert np.abs(a - b).mean() < 6.0, np.abs(a - b).mean()
    assert np.abs(a - b).mean() > 0.0  # it was reduced: not the same pixels


def test_a_texture_that_cannot_be_decoded_names_the_mesh(tmp_path):
    # OBJ + MTL with a truncated JPEG: PIL opens it (lazily), decoding it fails
    buf = io.BytesIO()
    PIL.Image.fromarray(_blocks(256, 8, 3)).save(buf, format="JPEG")
    (tmp_path / "tex.jpg").write_bytes(buf.getvalue()[: len(buf.getvalue()) // 3])
    (tmp_path / "t1.mtl").write_text("newmtl terrain\nKd 1 1 1\nmap_Kd tex.jpg\n")
    (tmp_path / "t1.obj").write_text("mtllib t1.mtl\nv 0 0 0\nv 10 0 0\nv 10 10 0\nv 0 10 0\n"
                                     "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl terrain\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n")
    with pytest.raises(SceneError, match=r"t1\.obj: a texture .* cannot be decoded .*truncated"):
        load_mesh(tmp_path / "t1.obj")
    (tmp_path / "tex.jpg").write_bytes(buf.getvalue())  # whole again: it loads
    assert load_mesh(tmp_path / "t1.obj").materials[0].texture.shape == (256, 256, 3)


def test_the_budget_is_a_validated_config_key(tmp_path):
    from mission.config import ConfigError, load_config

    bad = tmp_path / "bad.yaml"
    bad.write_text("perception:\n  texture_budget_mb: 0\n")
    with pytest.raises(ConfigError, match=r"perception\.texture_budget_mb: expected a number > 0"):
        load_config(bad)
    ok = tmp_path / "ok.yaml"
    ok.write_text("perception:\n  texture_budget_mb: null\n")
    assert load_config(ok).perception.texture_budget_mb is None
    assert load_config(None).perception.texture_budget_mb == 2048.0


def test_planning_loads_no_texture_and_a_scene_without_buildings_is_flagged(tmp_path, box_bundle):
    from planning.scene import load_bundle

    b = load_bundle(box_bundle)
    assert any(m.texture is not None for m in b.t1.materials) and b.label_warning is None
    assert set(b.t1.label_shares()) >= {"terrain", "building"}
    bare = load_bundle(box_bundle, with_textures=False)
    assert all(m.texture is None for m in bare.t1.materials)
    assert np.array_equal(bare.t1.vertices, b.t1.vertices) and np.array_equal(bare.t1.face_labels, b.t1.face_labels)
    glb = path = _two_quads_glb(tmp_path / "t1.glb")
    (tmp_path / "scene.yaml").write_text("name: flat\norigin: {lat: 60.0, lon: 24.0, alt: 0.0}\nt1: t1.glb\n")
    flat = load_bundle(tmp_path)
    assert glb == path and flat.t1.label_shares() == {"terrain": 1.0}
    assert "no face labelled building" in flat.label_warning and "labels.from: names" in flat.label_warning


def test_without_a_budget_only_the_side_limit_reduces():
    from planning.scene import Material, Mesh, _decode_textures

    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0]], float)
    m = Mesh(v, np.array([[0, 1, 2]], np.int32), np.zeros(1, np.int8), np.zeros(1, np.int32),
             np.array([[0, 0], [1, 0], [1, 1]], np.float32), np.ones((3, 4), np.float32),
             [Material("t", np.ones(4, np.float32)), Material("u", np.ones(4, np.float32))], np.zeros(1, np.int32), ["t"])
    wide, small = PIL.Image.fromarray(np.zeros((8, 40000, 3), np.uint8)), PIL.Image.fromarray(np.zeros((64, 64, 3), np.uint8))
    _decode_textures(m, {0: wide, 1: small}, None)
    assert m.materials[0].texture.shape == (2, 10000, 3) and m.materials[1].texture.shape == (64, 64, 3)
    assert "1 of 2 textures reduced to fit the renderer side limit of 16384 px" in m.texture_notes[0]


def _glb_patched(src, dst, patch_json=None, patch_bin=None):
    """``src`` GLB rewritten with its JSON chunk passed through ``patch_json`` (dict ->
    None) and its binary chunk through ``patch_bin`` (bytearray -> None)."""
    import json
    import struct

    data = src.read_bytes()
    n_json = struct.unpack_from("<I", data, 12)[0]
    header = json.loads(data[20:20 + n_json])
    binary = bytearray(data[20 + n_json + 8:])
    if patch_json:
        patch_json(header)
    if patch_bin:
        patch_bin(binary)
    js = json.dumps(header).encode()
    js += b" " * (-len(js) % 4)
    body = struct.pack("<II", len(js), 0x4E4F534A) + js + struct.pack("<II", len(binary), 0x004E4942) + bytes(binary)
    dst.write_bytes(struct.pack("<III", 0x46546C67, 2, 12 + len(body)) + body)
    return dst


@pytest.mark.parametrize("how", ["ktx2", "garbage"])
def test_an_image_trimesh_leaves_out_is_noted_not_silently_dropped(tmp_path, how):
    """trimesh's glTF reader drops a KTX2 texture, or bytes PIL cannot open, with a debug
    message only: the loader says so, and the other texture still loads."""
    src = _two_quads_glb(tmp_path / "t1.glb", jpeg=False)
    assert load_mesh(src).texture_notes == []

    def ktx2(h):
        h["images"][0]["mimeType"] = "image/ktx2"

    def garbage(b):
        i = b.find(b"\x89PNG")
        b[i:i + 4] = b"XXXX"

    bad = _glb_patched(src, tmp_path / "bad.glb", patch_json=ktx2 if how == "ktx2" else None,
                       patch_bin=garbage if how == "garbage" else None)
    m = load_mesh(bad)
    assert sum(x.texture is not None for x in m.materials) == 1
    want = "KTX2 texture, unsupported" if how == "ktx2" else "image data PIL cannot open"
    assert len(m.texture_notes) == 1 and "1 image(s) the loader could not open" in m.texture_notes[0]
    assert want in m.texture_notes[0]
    assert load_mesh(bad, with_textures=False).texture_notes == []  # planning never renders: nothing to say
