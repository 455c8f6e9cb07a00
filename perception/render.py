"""Textured software renderer on open3d ray casting: the T1 'virtual image' (paper Sec. 5,
change detection compares a captured image against the prior model rendered at the same
pose) and the T2 rehearsal world seen by the simulated camera.

One ray per pixel through a pinhole camera (``planning.view`` conventions: OpenCV camera
frame, ``rotation`` = cam2world, optional radial distortion k1, k2 of the OpenCV model:
pixels are undistorted to normalised rays), ``RaycastingScene.cast_rays`` for the hit
distance, triangle id and barycentrics, then the glTF colour model

    albedo = base_color_factor * texture(uv) * COLOR_0          (glTF 2.0, 3.9.2)

with the texture sampled bilinearly under the glTF default REPEAT wrap, and

    lighting "none" : rgb = albedo * (ambient + intensity * max(0, n . s) * visible(s))
    lighting "baked": rgb = albedo                        (light already in the textures)

for the sun direction ``s`` (azimuth clockwise from north, elevation above the horizon);
``visible`` is a shadow ray when ``Sun.shadows`` is set. Rays carry a camera-frame
direction with z = 1, so open3d's ``t_hit`` is the z-depth along the optical axis.

Texturing is vectorised per material: hit pixels are grouped by material (one stable
radix sort), their uv are wrapped into the tile and each group is sampled bilinearly in
one ``cv2.remap`` call (BORDER_WRAP at the tile edge). Pure: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from planning.config import CameraConfig
from planning.scene import Mesh


@dataclass
class Sun:
    """Directional sun plus ambient light (used when lighting is ``"none"``).

    ``azimuth_deg`` clockwise from north (ENU +y), ``elevation_deg`` above the horizon;
    ``ambient`` and ``intensity`` scale the albedo (ambient + intensity * cos = shade);
    ``shadows`` casts one shadow ray per lit pixel.
    """

    azimuth_deg: float = 135.0
    elevation_deg: float = 50.0
    ambient: float = 0.35
    intensity: float = 0.75
    shadows: bool = False

    @property
    def direction(self) -> np.ndarray:
        """``(3,)`` unit vector from the scene toward the sun (ENU)."""
        az, el = np.radians(self.azimuth_deg), np.radians(self.elevation_deg)
        return np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])


#: colour of pixels whose ray hits nothing (a hazy sky), uint8 RGB
SKY_RGB = np.array([196, 212, 230], np.uint8)


@dataclass
class RenderResult:
    """One rendered frame. ``rgb (H, W, 3) uint8``; ``depth (H, W) float32`` z-depth along
    the optical axis in metres, ``inf`` where nothing is hit; ``label (H, W) int8`` index
    into ``planning.config.LABELS``, -1 = sky; ``face (H, W) int32`` face index, -1 = none;
    ``normal (H, W, 3) float32`` world face normals turned toward the camera (0 = none)."""

    rgb: np.ndarray
    depth: np.ndarray
    label: np.ndarray
    face: np.ndarray
    normal: np.ndarray

    @property
    def hit(self) -> np.ndarray:
        """``(H, W) bool`` pixels whose ray hit the mesh."""
        return self.face >= 0


def scaled_camera(camera: CameraConfig, scale: float) -> CameraConfig:
    """The same field of view at ``scale`` times the resolution (pixel centres kept)."""
    if scale <= 0:
        raise ValueError(f"scale must be > 0, got {scale}")
    if scale == 1.0:
        return camera
    w = max(1, int(round(camera.width * scale)))
    h = max(1, int(round(camera.height * scale)))
    sx, sy = w / camera.width, h / camera.height
    cx, cy = camera.principal
    return camera.model_copy(update={
        "width": w, "height": h, "fx": camera.focal_x * sx, "fy": camera.focal_y * sy,
        "cx": (cx + 0.5) * sx - 0.5, "cy": (cy + 0.5) * sy - 0.5,
    })


def camera_rays(camera: CameraConfig) -> np.ndarray:
    """``(H, W, 3) float32`` camera-frame ray directions with z = 1 for every pixel centre;
    with k1, k2 set, distorted pixel positions are undistorted (OpenCV, iterative)."""
    cx, cy = camera.principal
    fx, fy = camera.focal_x, camera.focal_y
    uu, vv = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    if camera.k1 == 0.0 and camera.k2 == 0.0:
        x, y = (uu - cx) / fx, (vv - cy) / fy
    else:
        import cv2

        k = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float64)
        dist = np.array([camera.k1, camera.k2, 0.0, 0.0], np.float64)
        pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        und = cv2.undistortPoints(pts, k, dist, criteria=crit).reshape(-1, 2)
        x, y = und[:, 0].reshape(uu.shape), und[:, 1].reshape(uu.shape)
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


class Renderer:
    """Ray-cast renderer of one ``Mesh`` (build once, render many frames).

    ``lighting="baked"`` renders the albedo unlit (a reconstruction with its light in the
    textures); ``"none"`` lights an albedo world with ``sun`` (default ``Sun()``).
    """

    def __init__(self, mesh: Mesh, lighting: Literal["baked", "none"] = "none", sun: Sun | None = None):
        if lighting not in ("baked", "none"):
            raise ValueError(f"lighting must be 'baked' or 'none', got {lighting!r}")
        if mesh.n_faces == 0:
            raise ValueError("cannot render a mesh without faces")
        self.mesh = mesh
        self.lighting = lighting
        self.sun = sun or Sun()
        self.scene = mesh.raycasting_scene()
        self._ray_cache: dict[tuple, np.ndarray] = {}
        faces = mesh.faces
        uv = np.nan_to_num(mesh.uv.astype(np.float32), nan=0.0)
        fuv = uv[faces]  # (F, 3, 2) corner uvs -> contiguous rows uv0, uv1 - uv0, uv2 - uv0
        self.face_uv_rows = tuple(np.ascontiguousarray(r, dtype=np.float32) for r in (
            fuv[:, 0, 0], fuv[:, 1, 0] - fuv[:, 0, 0], fuv[:, 2, 0] - fuv[:, 0, 0],
            fuv[:, 0, 1], fuv[:, 1, 1] - fuv[:, 0, 1], fuv[:, 2, 1] - fuv[:, 0, 1]))
        vc = mesh.vertex_colors.astype(np.float32)[:, :3]
        self.has_vcol = bool(np.any(vc != 1.0))
        self.face_vcol9 = np.ascontiguousarray(vc[faces].reshape(-1, 9)) if self.has_vcol else None  # (F, 9)
        self.face_material = mesh.face_material.astype(np.int32)
        self.face_labels = mesh.face_labels.astype(np.int8)
        self._pack_textures(mesh)

    # ---------------------------------------------------------------- texture atlas
    def _pack_textures(self, mesh: Mesh) -> None:
        """Per material: the ``(H, W, 3) uint8`` texture (None = untextured) and the base
        colour factor scaled to turn 0..255 texels into [0, 1] albedo."""
        self.textures: list[np.ndarray | None] = []
        base = []
        for mat in mesh.materials or []:
            tex = mat.texture
            if tex is not None:
                tex = np.ascontiguousarray(tex[..., :3], dtype=np.uint8)
                if max(tex.shape[:2]) >= 32767:
                    raise ValueError(f"material {mat.name!r}: texture larger than 32766 px is not supported")
            self.textures.append(tex)
            scale = 1.0 / 255.0 if tex is not None else 1.0
            base.append(np.asarray(mat.base_color, np.float32)[:3] * scale)
        if not self.textures:
            self.textures, base = [None], [np.ones(3, np.float32)]
        self.base_color = np.stack(base).astype(np.float32)
        if self.face_material.size and (self.face_material.max() >= len(self.textures) or self.face_material.min() < 0):
            raise ValueError("face_material refers to a material the mesh does not have")
        self.face_material_i16 = self.face_material.astype(np.int16)

    def sample_albedo(self, faces: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """Albedo ``(N, 3) float32`` in [0, 1] at points given by ``faces (N,)`` and open3d
        barycentrics ``bary (N, 2)`` (p = (1-a-b) v0 + a v1 + b v2): base colour x bilinear
        REPEAT-wrapped texture x interpolated vertex colour.

        Pixels are grouped by material (one stable radix sort); each group's texture is
        sampled by ``cv2.remap`` (bilinear, BORDER_WRAP) on coordinates wrapped into the tile."""
        import cv2

        a, b = bary[:, 0], bary[:, 1]
        u0, du1, du2, v0, dv1, dv2 = self.face_uv_rows  # uv = uv0 + a (uv1 - uv0) + b (uv2 - uv0)
        u = np.take(u0, faces)
        u += a * np.take(du1, faces)
        u += b * np.take(du2, faces)
        v = np.take(v0, faces)
        v += a * np.take(dv1, faces)
        v += b * np.take(dv2, faces)
        n = len(faces)
        col = np.empty((n, 3), np.float32)
        if len(self.textures) == 1:
            groups = [(0, None)]
        else:
            mat = np.take(self.face_material_i16, faces)
            order = np.argsort(mat, kind="stable")
            ends = np.cumsum(np.bincount(mat, minlength=len(self.textures)))
            starts = ends - np.bincount(mat, minlength=len(self.textures))
            groups = [(m, order[s:e]) for m, (s, e) in enumerate(zip(starts, ends)) if e > s]
        for m, sel in groups:
            tex = self.textures[m]
            base = self.base_color[m]
            if tex is None:
                if sel is None:
                    col[:] = base
                else:
                    col[sel] = base
                continue
            um = u if sel is None else np.take(u, sel)
            vm = v if sel is None else np.take(v, sel)
            th, tw = tex.shape[:2]
            # trimesh keeps OpenGL uv (v up); image row 0 is the top: row = (1 - v) * H.
            x = um * np.float32(tw) - np.float32(0.5)
            x -= np.floor(x * np.float32(1.0 / tw)) * np.float32(tw)  # REPEAT: into [0, W)
            y = (np.float32(1.0) - vm) * np.float32(th) - np.float32(0.5)
            y -= np.floor(y * np.float32(1.0 / th)) * np.float32(th)
            k = len(x)
            cols = 1024
            pad = (-k) % cols
            if pad:
                x = np.concatenate([x, np.zeros(pad, np.float32)])
                y = np.concatenate([y, np.zeros(pad, np.float32)])
            res = cv2.remap(tex, x.reshape(-1, cols), y.reshape(-1, cols), cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_WRAP).reshape(-1, 3)[:k]
            if sel is None:
                np.multiply(res, base, out=col)
            else:
                col[sel] = res * base
        if self.face_vcol9 is not None:
            w0 = 1.0 - a - b
            fvc = np.take(self.face_vcol9, faces, axis=0)
            col *= w0[:, None] * fvc[:, 0:3] + a[:, None] * fvc[:, 3:6] + b[:, None] * fvc[:, 6:9]
        return col

    # ---------------------------------------------------------------- rendering
    def rays(self, camera: CameraConfig, position: np.ndarray, rotation: np.ndarray, scale: float = 1.0) -> tuple[CameraConfig, np.ndarray]:
        """The scaled camera and ``(H, W, 6) float32`` rays (origin, world direction whose
        camera-frame z is 1)."""
        cam = scaled_camera(camera, scale)
        key = (cam.width, cam.height, cam.focal_x, cam.focal_y, *cam.principal, cam.k1, cam.k2)
        d_cam = self._ray_cache.get(key)
        if d_cam is None:
            if len(self._ray_cache) > 8:
                self._ray_cache.clear()
            d_cam = self._ray_cache[key] = camera_rays(cam)
        rot = np.asarray(rotation, np.float64).reshape(3, 3)
        pos = np.asarray(position, np.float64).reshape(3)
        out = np.empty(d_cam.shape[:2] + (6,), np.float32)
        out[..., :3] = pos.astype(np.float32)
        np.matmul(d_cam, rot.T.astype(np.float32), out=out[..., 3:])
        return cam, out

    def render(self, camera: CameraConfig, position: np.ndarray, rotation: np.ndarray, *, scale: float = 1.0,
               with_rgb: bool = True) -> RenderResult:
        """Render the mesh from ``position (3,)`` with cam2world ``rotation (3, 3)``;
        ``scale < 1`` renders a smaller image with the same field of view; ``with_rgb=False``
        skips texturing (rgb is left black), for depth / label only."""
        import open3d as o3d

        cam, rays = self.rays(camera, position, rotation, scale)
        h, w = cam.height, cam.width
        rays = rays.reshape(-1, 6)
        ans = self.scene.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        hit = np.isfinite(t)
        all_hit = bool(hit.all())
        idx = None if all_hit else np.flatnonzero(hit)

        def sel(a: np.ndarray) -> np.ndarray:  # rows of hit pixels (a view when all hit)
            return a if all_hit else np.take(a, idx, axis=0)

        fid = sel(prim).astype(np.int32)
        n = sel(ans["primitive_normals"].numpy())
        dirs = sel(rays[:, 3:])
        n *= np.where(np.einsum("ij,ij->i", n, dirs) > 0, -1.0, 1.0).astype(np.float32)[:, None]
        if all_hit:
            face, label, normal = fid, np.take(self.face_labels, fid), n
        else:
            face = np.full(h * w, -1, np.int32)
            face[idx] = fid
            label = np.full(h * w, -1, np.int8)
            label[idx] = np.take(self.face_labels, fid)
            normal = np.zeros((h * w, 3), np.float32)
            normal[idx] = n
        if with_rgb:
            col = self.sample_albedo(fid, sel(ans["primitive_uvs"].numpy()))
            if self.lighting == "none":
                col *= self._shade(n, lambda: sel(rays[:, :3]) + dirs * sel(t)[:, None])[:, None]
            col *= 255.0
            col += 0.5
            np.clip(col, 0.0, 255.0, out=col)
            if all_hit:
                rgb = col.astype(np.uint8)
            else:
                rgb = np.empty((h * w, 3), np.uint8)
                rgb[:] = SKY_RGB
                rgb[idx] = col.astype(np.uint8)
        else:
            rgb = np.zeros((h * w, 3), np.uint8)
        return RenderResult(
            rgb=rgb.reshape(h, w, 3),
            depth=t.reshape(h, w),
            label=label.reshape(h, w),
            face=face.reshape(h, w),
            normal=normal.reshape(h, w, 3),
        )

    def _shade(self, normals: np.ndarray, points) -> np.ndarray:
        """``(N,)`` shade factor ambient + intensity * max(0, n . s) [* shadow ray];
        ``points`` is a callable giving the ``(N, 3)`` hit points (only shadows need them)."""
        import open3d as o3d

        s = self.sun.direction.astype(np.float32)
        lam = np.maximum(normals @ s, 0.0)
        if self.sun.shadows and s[2] > 0:
            lit = np.flatnonzero(lam > 0)
            if lit.size:
                org = np.take(points(), lit, axis=0) + np.take(normals, lit, axis=0) * 0.05
                sray = np.concatenate([org, np.broadcast_to(s, org.shape)], axis=1).astype(np.float32)
                occluded = np.isfinite(self.scene.cast_rays(o3d.core.Tensor(sray))["t_hit"].numpy())
                lam[lit[occluded]] = 0.0
        return self.sun.ambient + self.sun.intensity * lam
