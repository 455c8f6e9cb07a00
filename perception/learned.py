"""Learned feature back ends (kornia) behind the ``perception.features.FeatureMatcher``
interface: ``disk_lightglue`` (DISK keypoints and descriptors, Tyszkiewicz et al. 2020,
matched by LightGlue, Lindenberger et al. 2023) and ``loftr`` (detector-free LoFTR, Sun
et al. 2021). The paper (Sec. 5) used GIM/DKM; Revisit's default is SIFT.

torch and kornia are an optional extra (``pip install torch==2.13.0 kornia``, torch
exactly that version). Weights come from a local path, ``perception.weights_path``;
nothing is downloaded and nothing else is read. Checkpoints are read with
``torch.load(weights_only=True)``: tensors and plain containers only, so a Lightning
checkpoint holding pickled objects is refused (re-save its ``state_dict``).

Accepted weights (``perception.weights_path``):

- ``disk_lightglue``, either
  - one file, ``torch.save({"disk": DISK(desc_dim=128).state_dict(),
    "lightglue": LightGlue(features=None, input_dim=128).state_dict()}, path)``, or
  - a directory holding the official files: ``disk_depth.pth`` (or its original name
    ``depth-save.pth``; DISK's ``{"extractor": state_dict}``, or a plain state_dict) and
    ``disk_lightglue.pth`` (cvg/LightGlue's plain state_dict; its old ``self_attn.i.`` /
    ``cross_attn.i.`` key names are renamed as kornia does).
- ``loftr``: one file, the official ``{"state_dict": ...}`` (``loftr_outdoor.ckpt``,
  keys with or without the ``matcher.`` prefix) or a plain ``LoFTR`` state_dict.

The networks are fixed to those checkpoints' architectures: kornia ``DISK(desc_dim=128)``,
``LightGlue(features=None, input_dim=128)`` (the ``"disk"`` preset: 9 layers, 4 heads,
256-d, filter threshold 0.1, early stopping and pruning on), ``LoFTR(pretrained=None)``
with kornia's default (outdoor) config. Weights that do not fit are a
``LearnedMatcherError`` naming the file.

Interface fit:

- ``DiskLightGlueMatcher.detect``: DISK on the RGB image resized by ``detect_scale``
  (longer side capped at ``max_side``), up to ``max_features`` keypoints, returned in
  full-resolution pixels like SIFT's, with L2-normalised 128-d descriptors. ``match``
  runs LightGlue on the two keypoint sets (full-resolution keypoints and image size; its
  normalisation makes that equivalent to the detection-scale ones) and returns its
  index pairs.
- ``LoftrMatcher`` has no keypoints of its own. ``detect`` keeps the grey image at the
  detection scale (longer side capped at ``max_side``) in ``Features.extra["gray"]``; its
  keypoints are the points LoFTR's 1/8-resolution coarse cells sit on (the only points image
  0's matches can lie on) in full-resolution pixels, descriptors are empty ``(N, 0)``.
  ``match_points(a, b)`` runs LoFTR on the pair and returns its refined point pairs (the
  two-view geometry uses these). ``match(a, b)`` returns index pairs: ``a``'s coarse cell
  of each match and the coarse cell of ``b`` LoFTR matched it to (the refined point lies
  within 4 px of it), so with LoFTR the appearance cue compares cells; a cell of the
  appearance grid (``cell_px`` full-resolution px) holds ``(cell_px * detect_scale / 8)^2``
  LoFTR cells, 4 at the defaults, under ``appearance_mask``'s ``min_keypoints`` (8): the
  cue abstains there unless ``cell_px`` or ``detect_scale`` is raised. The backbone runs
  in ``match`` (per pair), so ``detect`` is cheap and a frame keeps only a grey image.
"""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np

from perception.features import Features, matched_points, to_gray

PIP = "pip install torch==2.13.0 kornia"


class LearnedMatcherError(ValueError):
    """A learned matcher that cannot be used (no torch/kornia, no weights, bad checkpoint)."""


def _torch_kornia():
    try:
        import torch
        import kornia.feature as KF
    except ImportError as exc:
        raise LearnedMatcherError(f"a learned matcher needs torch and kornia ({exc}): {PIP} "
                                  "(or set perception.matcher: sift)") from None
    return torch, KF


def _weights(weights_path: str | None, name: str) -> Path:
    if not weights_path:
        raise LearnedMatcherError(f"the {name} matcher needs perception.weights_path (a local weights file; "
                                  "see perception.learned)")
    path = Path(weights_path).expanduser()
    if not path.exists():
        raise LearnedMatcherError(f"{path}: weights file not found (perception.weights_path of the {name} matcher)")
    return path


def _load(path: Path, expected: str):
    torch, _ = _torch_kornia()
    if not path.is_file():
        raise LearnedMatcherError(f"{path}: weights file not found (expected {expected})")
    try:
        return torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise LearnedMatcherError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc}); "
                                  f"expected {expected}") from None


def _state_dict(obj, key: str | None, path: Path, expected: str) -> dict:
    """``obj[key]`` when ``obj`` has ``key``, else ``obj`` itself if it is a plain state_dict."""
    torch, _ = _torch_kornia()
    if isinstance(obj, dict) and key is not None and key in obj:
        obj = obj[key]
    if not isinstance(obj, dict) or not obj or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise LearnedMatcherError(f"{path}: expected {expected}")
    return dict(obj)


def _fit(net, sd: dict, path: Path, what: str) -> None:
    """Load ``sd`` into ``net``: every parameter and no unknown key (persistent buffers
    the network derives itself, such as LightGlue's confidence thresholds, may be absent)."""
    try:
        res = net.load_state_dict(sd, strict=False)
    except Exception as exc:  # shape mismatches
        raise LearnedMatcherError(f"{path}: the weights do not fit {what} ({type(exc).__name__}: "
                                  f"{str(exc).strip()[:400]})") from None
    params = dict(net.named_parameters())
    missing = [k for k in res.missing_keys if k in params]
    if missing or res.unexpected_keys:
        raise LearnedMatcherError(f"{path}: the weights do not fit {what} (missing {missing[:5]}, "
                                  f"unexpected {list(res.unexpected_keys)[:5]})")


def _small_size(shape: tuple[int, int], scale: float, max_side: int) -> tuple[int, int]:
    """``(w, h)`` of an image of ``shape (H, W)`` at ``scale``, the longer side at most ``max_side``."""
    H, W = shape
    s = min(float(scale), max_side / max(H, W))
    return max(8, int(round(W * s))), max(8, int(round(H * s)))


def _to_full(pts: np.ndarray, small_wh: tuple[int, int], full_shape: tuple[int, int]) -> np.ndarray:
    """Pixel-centre coordinates in the small image -> full resolution (per axis:
    full = (small + 0.5) * S - 0.5, as ``perception.features``)."""
    sx, sy = full_shape[1] / small_wh[0], full_shape[0] / small_wh[1]
    return np.stack([(pts[:, 0] + 0.5) * sx - 0.5, (pts[:, 1] + 0.5) * sy - 0.5], axis=1).astype(np.float64)


def _resize(img: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    if (img.shape[1], img.shape[0]) == wh:
        return img
    return cv2.resize(img, wh, interpolation=cv2.INTER_AREA)


def _mask_at(mask: np.ndarray | None, wh: tuple[int, int]) -> np.ndarray | None:
    if mask is None:
        return None
    return cv2.resize(mask.astype(np.uint8), wh, interpolation=cv2.INTER_NEAREST) > 0


def _unprefixed(sd: dict, prefix: str = "matcher.") -> dict:
    """A state_dict without the ``matcher.`` prefix of checkpoints saved from a training wrapper."""
    return {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in sd.items()}


class DiskLightGlueMatcher:
    """DISK keypoints + descriptors, LightGlue matching (module docstring).
    ``filter_threshold``: LightGlue's match score threshold (0.1, the preset's)."""

    def __init__(self, weights_path: str | None, device: str = "cpu", scale: float = 0.5, max_features: int = 4000,
                 max_side: int = 1024, filter_threshold: float = 0.1):
        path = _weights(weights_path, "disk_lightglue")
        torch, KF = _torch_kornia()
        if path.is_dir():
            disk_file = next((path / n for n in ("disk_depth.pth", "depth-save.pth") if (path / n).is_file()),
                             path / "disk_depth.pth")
            disk_sd = _state_dict(_load(disk_file, "DISK weights"), "extractor", disk_file,
                                  "DISK weights: {'extractor': state_dict} or a state_dict")
            lg_file = path / "disk_lightglue.pth"
            lg_sd = _state_dict(_load(lg_file, "LightGlue weights for DISK"), "lightglue", lg_file,
                                "LightGlue weights for DISK: a state_dict")
        else:
            expected = "{'disk': DISK state_dict, 'lightglue': LightGlue state_dict} (see perception.learned)"
            ckpt = _load(path, expected)
            if not isinstance(ckpt, dict) or "disk" not in ckpt or "lightglue" not in ckpt:
                raise LearnedMatcherError(f"{path}: expected {expected}")
            disk_sd = _state_dict(ckpt, "disk", path, expected)
            lg_sd = _state_dict(ckpt, "lightglue", path, expected)
            disk_file = lg_file = path
        # cvg/LightGlue's released files name the layers self_attn.i / cross_attn.i
        lg_sd = {re.sub(r"^(self|cross)_attn\.(\d+)\.", r"transformers.\2.\1_attn.", k): v
                 for k, v in _unprefixed(lg_sd).items()}
        self.disk = KF.DISK(desc_dim=128)
        _fit(self.disk, disk_sd, disk_file, "kornia DISK(desc_dim=128)")
        self.lightglue = KF.LightGlue(features=None, input_dim=128, filter_threshold=float(filter_threshold))
        _fit(self.lightglue, lg_sd, lg_file, "kornia LightGlue(features=None, input_dim=128) (the 'disk' preset)")
        self.torch = torch
        self.device = device
        self.disk.eval().to(device)
        self.lightglue.eval().to(device)
        self.scale = float(scale)
        self.max_features = int(max_features)
        self.max_side = int(max_side)

    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features:
        wh = _small_size(rgb.shape[:2], self.scale, self.max_side)
        return self._describe(_resize(rgb, wh), rgb.shape[:2], _mask_at(mask, wh))

    def detect_scaled(self, rgb_small: np.ndarray, full_shape: tuple[int, int], mask: np.ndarray | None = None) -> Features:
        """Detect on an image already at the detection scale (``mask`` of the same size);
        keypoints in full-resolution pixels of ``full_shape``."""
        return self._describe(rgb_small, tuple(full_shape), None if mask is None else mask.astype(bool))

    def _describe(self, small: np.ndarray, full_shape: tuple[int, int], mask: np.ndarray | None) -> Features:
        torch = self.torch
        if small.ndim == 2:
            small = np.repeat(small[:, :, None], 3, axis=2)
        x = torch.from_numpy(np.ascontiguousarray(small, dtype=np.float32) / 255.0).permute(2, 0, 1)[None]
        with torch.inference_mode():
            f = self.disk(x.to(self.device), n=self.max_features, pad_if_not_divisible=True)[0]
            kp = f.keypoints.cpu().numpy().astype(np.float64)
            desc = f.descriptors.cpu().numpy().astype(np.float32)
        if mask is not None and len(kp):
            ij = np.round(kp).astype(int)
            keep = mask[ij[:, 1], ij[:, 0]]
            kp, desc = kp[keep], desc[keep]
        wh = (small.shape[1], small.shape[0])
        return Features(_to_full(kp.reshape(-1, 2), wh, full_shape), desc.reshape(-1, 128), tuple(full_shape))

    def match(self, a: Features, b: Features) -> np.ndarray:
        if len(a) == 0 or len(b) == 0:
            return np.zeros((0, 2), np.int64)
        torch = self.torch

        def side(f: Features) -> dict:
            H, W = f.image_shape
            return {"keypoints": torch.from_numpy(f.keypoints.astype(np.float32))[None].to(self.device),
                    "descriptors": torch.from_numpy(np.ascontiguousarray(f.descriptors, np.float32))[None].to(self.device),
                    "image_size": torch.tensor([[W, H]], dtype=torch.float32, device=self.device)}

        with torch.inference_mode():
            out = self.lightglue({"image0": side(a), "image1": side(b)})
        return out["matches"][0].cpu().numpy().astype(np.int64).reshape(-1, 2)

    def match_points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        return matched_points(self.match(a, b), a, b)


class LoftrMatcher:
    """Detector-free LoFTR on image pairs (module docstring: how it fits the interface).
    ``threshold``: the coarse match confidence a match needs (0.2, LoFTR's default)."""

    STRIDE = 8  # LoFTR's coarse cell, pixels of the detection-scale image

    def __init__(self, weights_path: str | None, device: str = "cpu", scale: float = 0.5, max_side: int = 640,
                 threshold: float = 0.2):
        path = _weights(weights_path, "loftr")
        torch, KF = _torch_kornia()
        expected = "LoFTR weights: {'state_dict': ...} (loftr_outdoor.ckpt) or a LoFTR state_dict"
        sd = _state_dict(_load(path, expected), "state_dict", path, expected)
        sd = _unprefixed(sd)
        self.net = KF.LoFTR(pretrained=None)
        _fit(self.net, sd, path, "kornia LoFTR(pretrained=None) (the default outdoor config)")
        self.net.coarse_matching.thr = float(threshold)  # coarse dual-softmax confidence a match needs
        self.net.eval().to(device)
        self.torch = torch
        self.device = device
        self.scale = float(scale)
        self.max_side = int(max_side)

    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features:
        wh = _small_size(rgb.shape[:2], self.scale, self.max_side)
        return self._cells(_resize(to_gray(rgb, 1.0), wh), rgb.shape[:2], _mask_at(mask, wh))

    def detect_scaled(self, rgb_small: np.ndarray, full_shape: tuple[int, int], mask: np.ndarray | None = None) -> Features:
        """As ``detect`` for an image already at the detection scale (``mask`` of the same size)."""
        return self._cells(to_gray(rgb_small, 1.0), tuple(full_shape), None if mask is None else mask.astype(bool))

    def _grid(self, gray: np.ndarray) -> tuple[int, int]:
        h, w = gray.shape
        return -(-w // self.STRIDE), -(-h // self.STRIDE)  # coarse map columns, rows (ceil)

    def _cells(self, gray: np.ndarray, full_shape: tuple[int, int], mask: np.ndarray | None) -> Features:
        nx, ny = self._grid(gray)
        cols, rows = np.meshgrid(np.arange(nx), np.arange(ny))
        pts = np.stack([cols.ravel(), rows.ravel()], axis=1) * float(self.STRIDE)  # reference frame (corner)
        if mask is not None:
            ij = np.minimum(pts.astype(int), [gray.shape[1] - 1, gray.shape[0] - 1])
            pts = pts[mask[ij[:, 1], ij[:, 0]]]
        kp = _to_full(pts - 0.5, (gray.shape[1], gray.shape[0]), full_shape)
        return Features(kp, np.zeros((len(kp), 0), np.float32), tuple(full_shape), extra={"gray": gray})

    def _cell_ids(self, f: Features) -> np.ndarray:
        """Coarse cell index (row * nx + col) of each keypoint of ``f``."""
        gray = f.extra["gray"]
        nx, _ = self._grid(gray)
        H, W = f.image_shape
        x = (f.keypoints[:, 0] + 0.5) * gray.shape[1] / W
        y = (f.keypoints[:, 1] + 0.5) * gray.shape[0] / H
        return (np.round(y / self.STRIDE) * nx + np.round(x / self.STRIDE)).astype(np.int64)

    def _run(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        """LoFTR on the pair: ``(M, 2)`` points in each detection-scale image (reference frame)."""
        for f in (a, b):
            if f.extra is None or "gray" not in f.extra:
                raise ValueError("LoftrMatcher.match needs Features from LoftrMatcher.detect (no image kept)")
        torch = self.torch

        def img(f: Features):
            return (torch.from_numpy(f.extra["gray"].astype(np.float32) / 255.0)[None, None]).to(self.device)

        with torch.inference_mode():
            out = self.net({"image0": img(a), "image1": img(b)})
        return (out["keypoints0"].cpu().numpy().astype(np.float64).reshape(-1, 2),
                out["keypoints1"].cpu().numpy().astype(np.float64).reshape(-1, 2))

    def _indexed(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """LoFTR's matches restricted to the cells ``a`` and ``b`` hold: index pairs and points."""
        if len(a) == 0 or len(b) == 0:
            return np.zeros((0, 2), np.int64), np.zeros((0, 2)), np.zeros((0, 2))
        k0, k1 = self._run(a, b)
        ia, ib = [], []
        for f, k in ((a, k0), (b, k1)):
            nx, ny = self._grid(f.extra["gray"])
            lookup = np.full(nx * ny, -1, np.int64)
            ids = self._cell_ids(f)
            lookup[np.clip(ids, 0, nx * ny - 1)] = np.arange(len(ids))
            cell = (np.clip(np.round(k[:, 1] / self.STRIDE), 0, ny - 1) * nx
                    + np.clip(np.round(k[:, 0] / self.STRIDE), 0, nx - 1)).astype(np.int64)
            (ia if f is a else ib).append(lookup[cell])
        ia, ib = ia[0], ib[0]
        keep = (ia >= 0) & (ib >= 0)
        ga, gb = a.extra["gray"], b.extra["gray"]
        pa = _to_full(k0[keep] - 0.5, (ga.shape[1], ga.shape[0]), a.image_shape)
        pb = _to_full(k1[keep] - 0.5, (gb.shape[1], gb.shape[0]), b.image_shape)
        return np.stack([ia[keep], ib[keep]], axis=1), pa, pb

    def match(self, a: Features, b: Features) -> np.ndarray:
        """Index pairs: ``a``'s coarse cell of each LoFTR match and ``b``'s matched cell."""
        return self._indexed(a, b)[0]

    def match_points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        """LoFTR's point pairs in full-resolution pixels (the refined point in ``b``)."""
        _, pa, pb = self._indexed(a, b)
        return pa, pb


def make_learned_matcher(params):
    """The learned matcher named by ``params.matcher`` (``perception.config.DetectionParams``)."""
    if params.matcher == "disk_lightglue":
        return DiskLightGlueMatcher(params.weights_path, params.device, params.detect_scale, params.max_features)
    if params.matcher == "loftr":
        return LoftrMatcher(params.weights_path, params.device, params.detect_scale)
    raise ValueError(f"unknown learned matcher {params.matcher!r}; expected 'loftr' or 'disk_lightglue'")
