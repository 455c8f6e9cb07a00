"""Optional learned matcher behind the ``perception.features.FeatureMatcher`` interface
(paper Sec. 5 used GIM/DKM; Revisit's default is SIFT, see ``perception.features``).

torch is an optional extra (``pip install torch==2.13.0``, exactly that version) and the
weights come from a local file (``perception.weights_path``); nothing is downloaded.

Checkpoint format (``torch.save``): ``{"arch": "tiny-desc", "dim": D, "state_dict": ...}``
for ``TinyDescriptorNet``: a small fully-convolutional network giving a dense
``D``-dimensional descriptor map at 1/4 resolution; keypoints come from OpenCV (SIFT
detector), descriptors are bilinearly sampled from the map, L2-normalised, and matched
by the same ratio test + mutual check as SIFT. Architectures such as LoFTR or
DISK+LightGlue (kornia) plug in the same way; they are not wired up here.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.features import Features, ratio_match, to_gray


class LearnedMatcherError(ValueError):
    """A learned matcher that cannot be used (no torch, no weights file, bad checkpoint)."""


def _torch():
    try:
        import torch
    except ImportError:
        raise LearnedMatcherError("a learned matcher needs torch: pip install torch==2.13.0 "
                                  "(or set perception.matcher: sift)") from None
    return torch


def tiny_descriptor_net(dim: int = 32):
    """The ``tiny-desc`` architecture (torch ``nn.Module``): grey image (B, 1, H, W) in
    [0, 1] -> descriptor map (B, dim, H/4, W/4)."""
    torch = _torch()
    nn = torch.nn
    return nn.Sequential(
        nn.Conv2d(1, 16, 3, padding=1), nn.ReLU(),
        nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.ReLU(),
        nn.Conv2d(32, dim, 3, padding=1),
    )


class LearnedMatcher:
    """Keypoints from OpenCV, descriptors from a local checkpoint (module docstring)."""

    def __init__(self, weights_path: str | None, device: str = "cpu", scale: float = 0.5, max_features: int = 4000,
                 ratio: float = 0.85):
        if not weights_path:
            raise LearnedMatcherError("a learned matcher needs perception.weights_path (a local checkpoint file)")
        path = Path(weights_path)
        if not path.is_file():
            raise LearnedMatcherError(f"{path}: weights file not found")
        torch = _torch()
        try:
            ckpt = torch.load(str(path), map_location=device, weights_only=True)
        except Exception as exc:
            raise LearnedMatcherError(f"{path}: not a readable torch checkpoint ({type(exc).__name__}: {exc})") from None
        if not isinstance(ckpt, dict) or ckpt.get("arch") != "tiny-desc" or "state_dict" not in ckpt:
            raise LearnedMatcherError(f"{path}: expected a checkpoint {{'arch': 'tiny-desc', 'dim', 'state_dict'}}")
        self.net = tiny_descriptor_net(int(ckpt.get("dim", 32)))
        try:
            self.net.load_state_dict(ckpt["state_dict"])
        except Exception as exc:
            raise LearnedMatcherError(f"{path}: weights do not fit the tiny-desc network ({exc})") from None
        self.net.eval().to(device)
        self.device = device
        self.scale = float(scale)
        self.ratio = float(ratio)
        import cv2

        self.detector = cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=0.01)

    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features:
        import cv2

        torch = _torch()
        gray = to_gray(rgb, self.scale)
        m = None if mask is None else cv2.resize(mask.astype(np.uint8) * 255, gray.shape[::-1], interpolation=cv2.INTER_NEAREST)
        kps = self.detector.detect(gray, m)
        if not kps:
            return Features(np.zeros((0, 2)), np.zeros((0, 1), np.float32), rgb.shape[:2])
        pts = np.array([k.pt for k in kps], np.float64)
        with torch.no_grad():
            x = torch.from_numpy(gray.astype(np.float32) / 255.0)[None, None].to(self.device)
            dmap = self.net(x)
            h, w = gray.shape
            grid = torch.from_numpy(np.stack([pts[:, 0] / (w - 1) * 2 - 1, pts[:, 1] / (h - 1) * 2 - 1], 1).astype(np.float32))
            d = torch.nn.functional.grid_sample(dmap, grid[None, None].to(self.device), align_corners=True)[0, :, 0].T
            d = torch.nn.functional.normalize(d, dim=1).cpu().numpy().astype(np.float32)
        return Features((pts + 0.5) / self.scale - 0.5, d, rgb.shape[:2])

    def match(self, a: Features, b: Features) -> np.ndarray:
        return ratio_match(a.descriptors, b.descriptors, self.ratio)
