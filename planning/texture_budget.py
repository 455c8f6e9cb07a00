"""How much of a mesh's textures the scene loader keeps: a memory budget, spent where
texels are coarsest (not in the paper; the loader's side of ``planning.scene``).

Why. A city reconstruction's textures are large next to its geometry: a 20 MB GLB of JPEG
tiles can decode to 800 MB of RGB, and the loader held each texture twice while it
converted it (2.1 GB peak for 0.8 GB of texels, measured 2026-12-24). A real city tile
with hundreds of MB of JPEGs would not fit a field laptop, and a rehearsal loads T1 and T2.
The cameras cannot use most of those texels anyway: at the 120 m view plane a 1280 px
frame resolves about 9 cm on the ground (6 cm on a 40 m roof).

What. Each texture's *texel size* (metres of surface per texel) is read from the mesh:
for the faces that sample it,

    t = sqrt(A_world / (A_uv * W * H))

(A_world: their 3D area; A_uv: their area in UV units, REPEAT tiles counted as often as
they repeat; W x H: the texture's size). While the decoded total exceeds the budget, the
texture whose texels are finest (smallest ``t * k``) is halved (its reduction factor ``k``
doubles); textures no face samples go first. So a budget spends its bytes evenly over the
surface, and a scene that fits keeps every texel. Independently, no side stays above
``max_side`` px (the renderer's ``cv2.remap`` takes at most 32 767).

Decoding reduced: a JPEG decodes at 1/2, 1/4 or 1/8 scale directly (libjpeg's DCT
scaling, ``PIL.Image.draft``), other formats decode whole and are box-filtered down; the
source image is closed at once, so the peak is the kept textures plus one being decoded.
Pure but for PIL decoding: arrays in, arrays out.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import numpy as np

#: default decoded-texture budget per mesh (MB of RGB bytes); our scenes use 11-45 MB
DEFAULT_BUDGET_MB = 2048.0
#: no texture side stays above this (px)
MAX_SIDE = 16384
#: a texture is never reduced below this side (px)
MIN_SIDE = 16


@dataclass(frozen=True)
class Reduction:
    """Per texture: its size ``(w, h)`` in the file, the reduction factor ``k`` (1 = kept
    whole), its texel size in metres (``inf``: no face samples it) before reduction."""

    size: tuple[int, int]
    k: int
    texel_m: float

    @property
    def kept_size(self) -> tuple[int, int]:
        return reduced_size(self.size, self.k)


def reduced_size(size: tuple[int, int], k: int) -> tuple[int, int]:
    """``(w, h)`` reduced by ``k`` (rounded up, at least 1 px)."""
    return max(1, -(-int(size[0]) // k)), max(1, -(-int(size[1]) // k))


def texel_sizes(vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray, face_texture: np.ndarray,
                sizes: list[tuple[int, int]]) -> np.ndarray:
    """``(T,)`` metres of surface per texel of each texture (module docstring's ``t``):
    ``face_texture (F,)`` is the texture a face samples (-1: none), ``uv (V, 2)`` NaN where
    absent. ``inf`` for a texture no face with UVs samples."""
    n = len(sizes)
    out = np.full(n, np.inf)
    sel = np.flatnonzero(face_texture >= 0)
    if not len(sel) or not n:
        return out
    f = faces[sel]
    tri = vertices[f]
    a3 = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    t = uv[f].astype(np.float64)  # (F, 3, 2)
    e1, e2 = t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]
    a2 = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    ok = np.isfinite(a2)
    idx = face_texture[sel][ok]
    world = np.bincount(idx, weights=a3[ok], minlength=n)
    uv_area = np.bincount(idx, weights=a2[ok], minlength=n)
    texels = np.array([float(w) * float(h) for w, h in sizes])
    has = (uv_area > 0) & (world > 0)
    out[has] = np.sqrt(world[has] / (uv_area[has] * texels[has]))
    return out


def plan_reductions(sizes: list[tuple[int, int]], texel_m: np.ndarray, budget_bytes: float,
                    max_side: int = MAX_SIDE, min_side: int = MIN_SIDE) -> list[Reduction]:
    """The reduction factor of each texture (powers of two) so that the decoded RGB total
    fits ``budget_bytes``: the finest texels halve first (module docstring). When even
    ``min_side`` textures do not fit, they stay at ``min_side``."""
    k = [1] * len(sizes)
    for i, (w, h) in enumerate(sizes):
        while max(reduced_size((w, h), k[i])) > max_side:
            k[i] *= 2

    def nbytes(i: int) -> int:
        w, h = reduced_size(sizes[i], k[i])
        return 3 * w * h

    def key(i: int) -> tuple:
        eff = texel_m[i] * k[i]
        return (0 if not math.isfinite(eff) else 1, eff if math.isfinite(eff) else 0.0, -nbytes(i), i)

    total = sum(nbytes(i) for i in range(len(sizes)))
    heap = [key(i) for i in range(len(sizes))]  # unsampled first, then the finest texels
    heapq.heapify(heap)
    while total > budget_bytes and heap:
        i = heapq.heappop(heap)[-1]
        if min(reduced_size(sizes[i], k[i] * 2)) < min_side:
            continue  # as small as it may get: out of the queue
        total -= nbytes(i)
        k[i] *= 2
        total += nbytes(i)
        heapq.heappush(heap, key(i))
    return [Reduction((int(w), int(h)), k[i], float(texel_m[i])) for i, (w, h) in enumerate(sizes)]


def decode_reduced(img, k: int) -> np.ndarray:
    """``(h, w, 3) uint8`` of the PIL image ``img`` reduced by ``k`` (``reduced_size``),
    then closed: a JPEG decodes at a reduced DCT scale, anything else whole and then
    box-filtered."""
    from PIL import Image

    target = reduced_size(img.size, k)
    try:
        if k > 1 and getattr(img, "format", None) == "JPEG":
            img.draft("RGB", target)  # decodes at the smallest 1/2^n scale still >= target
        im = img.convert("RGB")
        if im.size != target:
            im = im.resize(target, Image.Resampling.BOX)
        return np.array(im, dtype=np.uint8, copy=True)
    finally:
        img.close()
