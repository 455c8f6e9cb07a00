"""Procedural material textures of the rehearsal world (issue 3, 'textures carry detail at
0.3-3 m scales ... and do not repeat').

Every texture is a seamless tile (periodic FFT band noise plus periodic structure: slabs,
lane markings, windows, roof tiles) of ``TILE_M`` metres. Detail is split in two bands:
the *coarse* band (wavelengths 0.6-6 m, plus the structure) comes from a seed shared by
T1 and T2 (the same city), the *fine* band (below 0.6 m) from a per-world seed
('reseeded fine detail'); T2 adds wear (stains, fading). T1 is then made a
reconstruction: downsampled to half resolution and blurred.

Arrays are built in (v, u) order (row 0 = v = 0) and flipped on output, because
trimesh keeps OpenGL uv (v up) while image row 0 is the top. Pure: numpy in, numpy out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: period of every tiled texture, metres (one 1024 px tile at 5 cm per texel)
TILE_M = 51.2
#: storey height used by facades and building heights, metres (16 storeys per tile)
STOREY_M = 3.2

MATERIALS: dict[str, tuple[float, float, float]] = {
    # name: base colour (linear-ish sRGB in [0, 1]); names never contain a label word
    "grass": (0.33, 0.43, 0.20),
    "paved": (0.58, 0.57, 0.54),
    "soil": (0.50, 0.40, 0.29),
    "mud": (0.32, 0.30, 0.24),
    "asphalt": (0.27, 0.27, 0.28),
    "river": (0.16, 0.26, 0.29),
    "roof_flat": (0.52, 0.52, 0.50),
    "roof_tile": (0.58, 0.30, 0.20),
    "roof_metal": (0.44, 0.49, 0.54),
    "facade_plaster": (0.78, 0.73, 0.63),
    "facade_brick": (0.58, 0.34, 0.26),
    "facade_glass": (0.36, 0.45, 0.52),
    "foliage": (0.22, 0.36, 0.15),
    "bark": (0.35, 0.28, 0.22),
    "car_paint": (0.80, 0.80, 0.80),
    "concrete": (0.62, 0.61, 0.58),
    "hull_paint": (0.85, 0.85, 0.82),
    "roof_unit": (0.66, 0.67, 0.68),
}
#: small objects get small textures (fraction of the tile size)
SMALL = {"bark": 0.25, "car_paint": 0.25, "hull_paint": 0.25, "roof_unit": 0.25}


@dataclass(frozen=True)
class TextureSeeds:
    coarse: int  # shared by T1 and T2: the city's persistent appearance
    fine: int  # per world: fine detail reseeded
    wear: int | None = None  # T2 only: stains / fading


def band_noise(n: int, rng: np.random.Generator, texel_m: float, lam_min: float, lam_max: float,
               beta: float = 1.0, aniso: tuple[float, float] = (1.0, 1.0)) -> np.ndarray:
    """``(n, n) float32`` periodic noise with wavelengths in [lam_min, lam_max] metres and
    a 1/f^beta spectrum, zero mean, unit std (seamless: FFT basis)."""
    white = rng.standard_normal((n, n)).astype(np.float32)
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(n, d=texel_m)[:, None] * aniso[1]
    fx = np.fft.rfftfreq(n, d=texel_m)[None, :] * aniso[0]
    f = np.sqrt(fx * fx + fy * fy)
    lo, hi = 1.0 / lam_max, 1.0 / max(lam_min, 2.0 * texel_m)
    amp = np.where((f >= lo) & (f <= hi), np.power(np.maximum(f, 1e-6), -beta), 0.0)
    out = np.fft.irfft2(spec * amp, s=(n, n)).astype(np.float32)
    std = float(out.std())
    return out / std if std > 0 else out


def _grid_cells(n: int, texel_m: float, cell_u: float, cell_v: float, stagger: bool = False):
    """Per-texel integer cell ids of a periodic grid of cells ``cell_u x cell_v`` metres
    and the in-cell coordinates (metres)."""
    ku = max(1, int(round(n * texel_m / cell_u)))
    kv = max(1, int(round(n * texel_m / cell_v)))
    cu, cv = n * texel_m / ku, n * texel_m / kv
    coords = (np.arange(n) + 0.5) * texel_m
    vv, uu = np.meshgrid(coords, coords, indexing="ij")
    row = np.floor(vv / cv).astype(np.int64)
    shift = (row % 2) * 0.5 * cu if stagger else 0.0
    uu2 = (uu + shift) % (n * texel_m)
    col = np.floor(uu2 / cu).astype(np.int64)
    return row % kv, col % ku, uu2 - col * cu, vv - row * cv, (kv, ku), (cu, cv)


def _cell_random(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    return rng.random(shape).astype(np.float32)


def _rects(img: np.ndarray, rng: np.random.Generator, texel_m: float, count: int, size_m: tuple[float, float],
           colours: list[tuple[float, float, float]]) -> None:
    """Paint ``count`` axis-aligned rectangles (periodic wrap) into ``img (n, n, 3)``."""
    n = img.shape[0]
    for _ in range(count):
        w = int(rng.uniform(*size_m) / texel_m)
        h = int(rng.uniform(*size_m) / texel_m)
        r0, c0 = rng.integers(0, n, 2)
        rows = np.arange(r0, r0 + max(h, 1)) % n
        cols = np.arange(c0, c0 + max(w, 1)) % n
        col = np.asarray(colours[rng.integers(len(colours))], np.float32) * rng.uniform(0.85, 1.15)
        img[np.ix_(rows, cols)] = col


def material_texture(name: str, n: int, seeds: TextureSeeds) -> np.ndarray:
    """``(n, n, 3) float32`` albedo texture in [0, 1] of a material (one ``TILE_M`` tile;
    small-object materials cover a smaller patch)."""
    texel = TILE_M / n * SMALL.get(name, 1.0)
    key = sum(ord(c) * (i + 1) for i, c in enumerate(name))
    rc = np.random.default_rng([seeds.coarse, key])
    rf = np.random.default_rng([seeds.fine, key])
    base = np.asarray(MATERIALS[name], np.float32)
    coarse = band_noise(n, rc, texel, 0.6, 6.0, beta=0.6)
    mid = band_noise(n, rc, texel, 2.0, 12.0, beta=0.8)
    fine = band_noise(n, rf, texel, 0.08, 0.6, beta=0.2)
    shade = 1.0 + 0.10 * coarse + 0.06 * mid + 0.07 * fine
    img = base[None, None, :] * shade[..., None]

    if name == "grass":
        dry = np.clip(band_noise(n, rc, texel, 1.0, 8.0) - 0.8, 0, None)[..., None]
        img = img * (1 - 0.4 * dry) + 0.4 * dry * np.array([0.55, 0.50, 0.32], np.float32)
        img *= (1.0 + 0.10 * fine)[..., None]
    elif name in ("paved", "concrete"):
        row, col, pu, pv, (kv, ku), (cu, cv) = _grid_cells(n, texel, 1.2 if name == "paved" else 3.0,
                                                          0.6 if name == "paved" else 3.0, stagger=True)
        slab = _cell_random(rc, (kv, ku))[row, col]
        img *= (0.92 + 0.16 * slab)[..., None]
        joint = (pu < texel * 1.01) | (pv < texel * 1.01)
        img[joint] *= 0.72
    elif name == "soil":
        tracks = np.sin(np.linspace(0, 2 * np.pi * 40, n, endpoint=False))[None, :] * band_noise(n, rc, texel, 3, 20)
        img *= (1.0 + 0.06 * tracks)[..., None]
        stones = band_noise(n, rf, texel, 0.1, 0.3) > 2.2
        img[stones] = (0.62, 0.58, 0.52)
    elif name == "asphalt":
        # u across the road (0..1 = full width), v along; lane markings at 0.3-3 m
        img = base[None, None, :] * (1.0 + 0.08 * coarse + 0.05 * fine)[..., None]
        _rects(img, rc, texel, 10, (1.0, 4.0), [(0.21, 0.21, 0.22), (0.33, 0.33, 0.33)])
        u = (np.arange(n) + 0.5) / n
        v_m = (np.arange(n) + 0.5) * texel
        white = np.array([0.86, 0.86, 0.82], np.float32)
        edge = (np.abs(u - 0.06) < 0.008) | (np.abs(u - 0.94) < 0.008)
        centre = np.abs(u - 0.5) < 0.008
        dash = (v_m % 9.0) < 3.0
        img[:, edge] = white
        img[np.ix_(dash, centre)] = white
        for _ in range(4):  # manholes and crossings
            r0 = rc.integers(0, n)
            c0 = int(rc.uniform(0.2, 0.8) * n)
            rr, cc = np.ogrid[:n, :n]
            d2 = ((rr - r0 + n // 2) % n - n // 2) ** 2 + (cc - c0) ** 2
            img[d2 < (0.35 / texel) ** 2] = (0.18, 0.18, 0.19)
        zebra_rows = ((v_m % TILE_M) > 20.0) & ((v_m % TILE_M) < 23.0)
        stripes = ((u * 24).astype(int) % 2 == 0) & (u > 0.1) & (u < 0.9)
        img[np.ix_(zebra_rows, stripes)] = white
    elif name == "river":
        ripple = band_noise(n, rf, texel, 0.2, 3.0, aniso=(1.0, 3.0))
        img = base[None, None, :] * (1.0 + 0.12 * ripple + 0.05 * coarse)[..., None]
    elif name == "roof_flat":
        img *= (1.0 + 0.08 * band_noise(n, rf, texel, 0.08, 0.25))[..., None]
        _rects(img, rc, texel, 60, (0.8, 3.0), [(0.25, 0.26, 0.27), (0.75, 0.76, 0.78), (0.42, 0.44, 0.48)])
        _rects(img, rc, texel, 25, (3.0, 6.0), [(0.45, 0.45, 0.43), (0.58, 0.57, 0.55)])
    elif name == "roof_tile":
        row, col, pu, pv, (kv, ku), _ = _grid_cells(n, texel, 0.3, 0.35, stagger=True)
        tile = _cell_random(rc, (kv, ku))[row, col]
        img *= (0.88 + 0.2 * tile)[..., None] * (0.8 + 0.2 * (pv / 0.35))[..., None]
        moss = np.clip(band_noise(n, rc, texel, 1.0, 6.0) - 1.2, 0, None)[..., None]
        img = img * (1 - 0.5 * moss) + 0.5 * moss * np.array([0.3, 0.33, 0.18], np.float32)
    elif name == "roof_metal":
        ribs = ((np.arange(n) * texel) % 0.5) < 0.08
        img[:, ribs] *= 1.25
        _rects(img, rc, texel, 20, (0.8, 2.5), [(0.3, 0.32, 0.35), (0.62, 0.64, 0.66)])
    elif name.startswith("facade"):
        glass = name == "facade_glass"
        row, col, pu, pv, (kv, ku), (cu, cv) = _grid_cells(n, texel, 1.6 if glass else 3.2, STOREY_M)
        cell = _cell_random(rc, (kv, ku))
        cell2 = _cell_random(rf, (kv, ku))
        if glass:
            pane = (pu > 0.06) & (pv > 0.12)
            refl = 0.75 + 0.5 * cell[row, col]
            img = np.where(pane[..., None], np.array([0.22, 0.30, 0.38], np.float32) * refl[..., None]
                           * (1 + 0.05 * fine)[..., None], np.array([0.55, 0.57, 0.6], np.float32))
        else:
            win = (np.abs(pu - cu / 2) < 0.7) & (pv > 0.9) & (pv < 2.5)
            dark = np.array([0.13, 0.16, 0.20], np.float32)
            lit = np.array([0.55, 0.52, 0.42], np.float32)
            wcol = np.where((cell2[row, col] > 0.85)[..., None], lit, dark) * (0.8 + 0.4 * cell[row, col])[..., None]
            img = np.where(win[..., None], wcol, img)
            sill = (np.abs(pu - cu / 2) < 0.8) & (pv > 0.8) & (pv <= 0.9)
            img[sill] = np.array([0.85, 0.84, 0.8], np.float32)
    elif name == "foliage":
        clumps = band_noise(n, rc, texel, 0.3, 1.5, beta=0.3)
        img = base[None, None, :] * (1.0 + 0.22 * clumps + 0.12 * fine)[..., None]
    elif name in ("car_paint", "hull_paint", "roof_unit", "bark"):
        img = base[None, None, :] * (1.0 + 0.05 * coarse + 0.04 * fine)[..., None]
        if name == "car_paint":  # windows band and dark lower body
            v = (np.arange(n) + 0.5) / n
            img[(v > 0.55) & (v < 0.8)] = (0.12, 0.14, 0.17)

    if seeds.wear is not None:
        rw = np.random.default_rng([seeds.wear, key])
        stains = band_noise(n, rw, texel, 1.5, 12.0)
        img *= (1.0 - 0.06 * np.clip(stains, 0, None) + 0.03 * band_noise(n, rw, texel, 0.1, 0.5))[..., None]
    return np.clip(img[::-1], 0.0, 1.0)


def to_reconstruction(tex: np.ndarray, factor: int = 2, blur_px: float = 0.8) -> np.ndarray:
    """A photogrammetric texture: ``factor`` times lower resolution, slightly blurred."""
    import cv2

    n = tex.shape[0] // factor
    small = cv2.resize(tex, (n, n), interpolation=cv2.INTER_AREA)
    pad = int(np.ceil(3 * blur_px)) + 1
    big = np.pad(small, ((pad, pad), (pad, pad), (0, 0)), mode="wrap")
    return cv2.GaussianBlur(big, (0, 0), blur_px)[pad:-pad, pad:-pad]


def to_uint8(tex: np.ndarray) -> np.ndarray:
    return np.clip(tex * 255.0 + 0.5, 0, 255).astype(np.uint8)
