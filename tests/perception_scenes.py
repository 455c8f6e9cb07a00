"""Tiny in-memory T1 / T2 scenes for the perception tests: a ground square with a
non-repeating noise texture and textured boxes (buildings), built straight into
``planning.scene.Mesh`` (no files)."""

from __future__ import annotations

import numpy as np

from planning.config import LABEL_ID
from planning.scene import Material, Mesh


def _texture(seed: int, n: int = 256) -> np.ndarray:
    import cv2

    rng = np.random.default_rng(seed)
    tex = np.zeros((n, n, 3), np.float32)
    for k, amp in ((2, 0.5), (6, 0.3), (18, 0.2)):
        noise = rng.random((n, n, 3)).astype(np.float32)
        tex += amp * cv2.GaussianBlur(noise, (0, 0), k / 3.0)
    tex = (tex - tex.min()) / (tex.max() - tex.min())
    return (40 + 190 * tex).astype(np.uint8)


def box_mesh(boxes, size: float = 160.0, seed: int = 3, jitter: float = 0.0) -> Mesh:
    """Ground of side ``size`` (a 16 x 16 grid) plus boxes ``(cx, cy, sx, sy, h[, label])``
    (label name, default building); UVs
    are a planar xy projection onto one 256 px noise texture (walls streak vertically),
    roofs get a second texture so they are not uniform."""
    import trimesh

    verts, faces, labels, mats, objs = [], [], [], [], []
    g = trimesh.creation.box((size, size, 1.0))
    g = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(g.vertices, g.faces, size / 8.0))
    g.apply_translation((0, 0, -0.5))
    parts = [(g, LABEL_ID["terrain"], 0)]
    for box in boxes:
        cx, cy, sx, sy, h = box[:5]
        b = trimesh.creation.box((sx, sy, h))
        b.apply_translation((cx, cy, h / 2.0))
        parts.append((b, LABEL_ID[box[5] if len(box) > 5 else "building"], 1))
    off = 0
    for i, (m, lab, mat) in enumerate(parts):
        verts.append(np.asarray(m.vertices, float))
        faces.append(np.asarray(m.faces) + off)
        labels.append(np.full(len(m.faces), lab, np.int8))
        mats.append(np.full(len(m.faces), mat, np.int32))
        objs.append(np.full(len(m.faces), i, np.int32))
        off += len(m.vertices)
    v = np.concatenate(verts)
    if jitter:
        v = v + np.random.default_rng(seed + 1).normal(0, jitter, v.shape)
    # planar uv: one texture over the whole square; walls get a height-mixed coordinate
    uv = np.stack([(v[:, 0] + 0.37 * v[:, 2]) / size + 0.5, (v[:, 1] + 0.61 * v[:, 2]) / size + 0.5], axis=1)
    return Mesh(
        vertices=v, faces=np.concatenate(faces).astype(np.int32), face_labels=np.concatenate(labels),
        face_material=np.concatenate(mats), uv=uv.astype(np.float32),
        vertex_colors=np.ones((len(v), 4), np.float32),
        materials=[Material("terrain", np.ones(4, np.float32), _texture(seed)),
                   Material("building", np.array([0.9, 0.85, 0.8, 1.0], np.float32), _texture(seed + 7))],
        face_object=np.concatenate(objs), object_names=[f"obj{i}" for i in range(len(parts))],
    )


def box_corners(cx: float, cy: float, sx: float, sy: float, h: float) -> np.ndarray:
    """``(8, 3)`` corners of a box ``(cx, cy, sx, sy, h)`` standing on z = 0."""
    return np.array([[cx + a * sx / 2, cy + b * sy / 2, z] for a in (-1, 1) for b in (-1, 1) for z in (0.0, h)])


def wobbly_box_mesh(boxes, amplitude_m: float = 0.4, edge_m: float = 1.5, size: float = 160.0,
                    seed: int = 3) -> Mesh:
    """``box_mesh(boxes)`` with the buildings subdivided to ``edge_m`` and displaced by a
    smooth field of about ``amplitude_m`` (the same at coincident points, as a
    photogrammetric T1's wobble: ``mission.world.synth._reconstruct``)."""
    import trimesh

    m = box_mesh(boxes, size=size, seed=seed)
    bsel = m.face_labels == LABEL_ID["building"]
    keep = m.faces[~bsel]
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces[bsel], edge_m)
    rng = np.random.default_rng(seed + 11)
    k = rng.uniform(0.5, 1.2, (3, 3)) * (2 * np.pi / 9.0)
    ph = rng.uniform(0, 2 * np.pi, (3, 3))
    d = np.stack([sum(np.sin(v @ k[a] * (j + 1) / 2.0 + ph[a, j]) for j in range(3)) / 3.0 for a in range(3)], axis=1)
    v = v + amplitude_m * d / max(float(np.abs(d).max()), 1e-9)
    nv = len(m.vertices)
    # each subdivided face keeps its box as its source object (box i is object i + 1)
    centroid = v[f].mean(axis=1)
    owner = np.zeros(len(f), np.int32)
    for i, b in enumerate(boxes):
        cx, cy, sx, sy = b[:4]
        owner[(np.abs(centroid[:, 0] - cx) <= sx / 2 + 1.0) & (np.abs(centroid[:, 1] - cy) <= sy / 2 + 1.0)] = i + 1
    verts = np.concatenate([m.vertices, v])
    faces = np.concatenate([keep, f + nv]).astype(np.int32)
    labels = np.concatenate([m.face_labels[~bsel], np.full(len(f), LABEL_ID["building"], np.int8)])
    uv = np.concatenate([m.uv, np.stack([(v[:, 0] + 0.37 * v[:, 2]) / size + 0.5,
                                         (v[:, 1] + 0.61 * v[:, 2]) / size + 0.5], axis=1).astype(np.float32)])
    return Mesh(vertices=verts, faces=faces, face_labels=labels,
                face_material=np.concatenate([m.face_material[~bsel], np.ones(len(f), np.int32)]), uv=uv,
                vertex_colors=np.ones((len(verts), 4), np.float32), materials=m.materials,
                face_object=np.concatenate([m.face_object[~bsel], owner]).astype(np.int32),
                object_names=m.object_names)
