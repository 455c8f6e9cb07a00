"""Local features and matching: the matcher behind both change cues (paper Sec. 5,
'image feature matching'; the paper used GIM/DKM, Revisit SIFT on the CPU).

``FeatureMatcher`` is the interface: ``detect(rgb) -> Features``, ``match(a, b) ->
(M, 2)`` index pairs into ``a`` and ``b``, and ``match_points(a, b) -> (pts_a, pts_b)``,
the matched positions ``(M, 2)`` each (for SIFT/ORB the keypoints of ``match``; a
detector-free matcher such as LoFTR returns its own refined points). ``SiftMatcher``
detects at a reduced scale (``detect_scale``) with a low contrast threshold, matches with
FLANN and Lowe's ratio test, mutual-nearest filtered. Keypoints are always returned in
full-image pixel coordinates. The learned back ends (``perception.learned``: DISK +
LightGlue, LoFTR; kornia, local weights) implement the same interface.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np


@dataclass
class Features:
    """``keypoints (N, 2) float64`` full-resolution pixels (x, y); ``descriptors (N, D)
    float32``; ``image_shape (H, W)`` of the full image; ``extra``: what a back end keeps
    besides (LoFTR: the detection-scale grey image), ``None`` for SIFT/ORB."""

    keypoints: np.ndarray
    descriptors: np.ndarray
    image_shape: tuple[int, int]
    extra: dict | None = None

    def __len__(self) -> int:
        return int(len(self.keypoints))

    def subset(self, sel: np.ndarray) -> "Features":
        """The keypoints (and descriptors) selected by ``sel`` (bool mask or indices); the
        rest (image shape, ``extra``) is kept."""
        return Features(self.keypoints[sel], self.descriptors[sel], self.image_shape, self.extra)


class FeatureMatcher(Protocol):
    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features: ...

    def match(self, a: Features, b: Features) -> np.ndarray: ...

    def match_points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]: ...


def matched_points(m: np.ndarray, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
    """The keypoints of index pairs ``m (M, 2)``: ``(a.keypoints[m[:, 0]], b.keypoints[m[:, 1]])``."""
    return a.keypoints[m[:, 0]], b.keypoints[m[:, 1]]


def to_gray(rgb: np.ndarray, scale: float) -> np.ndarray:
    """``(H, W, 3) uint8`` -> ``(h, w) uint8`` grey image resized by ``scale``."""
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY) if rgb.ndim == 3 else rgb
    if scale != 1.0:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return gray


class SiftMatcher:
    """OpenCV SIFT at ``scale`` + FLANN kd-tree + ratio test + mutual check."""

    def __init__(self, scale: float = 0.5, contrast: float = 0.01, max_features: int = 8000, ratio: float = 0.8):
        self.scale = float(scale)
        self.ratio = float(ratio)
        self.sift = cv2.SIFT_create(nfeatures=int(max_features), contrastThreshold=float(contrast))
        self.flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 48})

    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features:
        return _detect_scaled(self.sift, rgb, mask, self.scale, np.zeros((0, 128), np.float32), np.float32)

    def detect_scaled(self, rgb_small: np.ndarray, full_shape: tuple[int, int], mask: np.ndarray | None = None) -> Features:
        """Detect on an image already at the detection scale (e.g. a T1 render made at
        that scale), optionally inside ``mask`` (same size); keypoints are returned in
        full-resolution pixels of ``full_shape``."""
        gray = to_gray(rgb_small, 1.0)
        m = None if mask is None else mask.astype(np.uint8) * 255
        kps, desc = self.sift.detectAndCompute(gray, m)
        if desc is None or not kps:
            return Features(np.zeros((0, 2)), np.zeros((0, 128), np.float32), full_shape)
        sx = full_shape[1] / gray.shape[1]
        pts = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) * sx - 0.5
        return Features(pts, desc.astype(np.float32), full_shape)

    def match(self, a: Features, b: Features) -> np.ndarray:
        return ratio_match(a.descriptors, b.descriptors, self.ratio, self.flann)

    def match_points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        return matched_points(self.match(a, b), a, b)


def _detect_scaled(detector, rgb: np.ndarray, mask: np.ndarray | None, scale: float, empty: np.ndarray,
                   dtype) -> Features:
    """Run an OpenCV ``detector`` on ``rgb`` downscaled by ``scale`` (inside ``mask``, full
    size); keypoints back in full-resolution pixels (centre-of-pixel convention:
    full = (small + 0.5) / s - 0.5)."""
    gray = to_gray(rgb, scale)
    m = None
    if mask is not None:
        m = cv2.resize(mask.astype(np.uint8) * 255, (gray.shape[1], gray.shape[0]), interpolation=cv2.INTER_NEAREST)
    kps, desc = detector.detectAndCompute(gray, m)
    if desc is None or not kps:
        return Features(np.zeros((0, 2)), empty, rgb.shape[:2])
    pts = (np.array([k.pt for k in kps], dtype=np.float64) + 0.5) / scale - 0.5
    return Features(pts, desc.astype(dtype), rgb.shape[:2])


class OrbMatcher:
    """OpenCV ORB at ``scale`` + brute-force Hamming kNN + ratio test + mutual check
    (faster, weaker than SIFT on weak texture)."""

    def __init__(self, scale: float = 0.5, max_features: int = 4000, ratio: float = 0.8):
        self.scale = float(scale)
        self.ratio = float(ratio)
        self.orb = cv2.ORB_create(nfeatures=int(max_features), fastThreshold=7)
        self.bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def detect(self, rgb: np.ndarray, mask: np.ndarray | None = None) -> Features:
        return _detect_scaled(self.orb, rgb, mask, self.scale, np.zeros((0, 32), np.uint8), np.uint8)

    def match(self, a: Features, b: Features) -> np.ndarray:
        return ratio_match(a.descriptors, b.descriptors, self.ratio, self.bf)

    def match_points(self, a: Features, b: Features) -> tuple[np.ndarray, np.ndarray]:
        return matched_points(self.match(a, b), a, b)


def ratio_match(da: np.ndarray, db: np.ndarray, ratio: float, flann=None) -> np.ndarray:
    """``(M, 2)`` index pairs passing Lowe's ratio test in both directions' nearest
    neighbour (mutual check)."""
    if len(da) < 2 or len(db) < 2:
        return np.zeros((0, 2), np.int64)
    flann = flann or cv2.FlannBasedMatcher({"algorithm": 1, "trees": 4}, {"checks": 48})
    if da.dtype != np.float32 and not isinstance(flann, cv2.BFMatcher):
        da, db = da.astype(np.float32), db.astype(np.float32)
    knn = flann.knnMatch(da, db, k=2)
    ia, ib, d1, d2 = [], [], [], []
    for m in knn:
        if len(m) == 2:
            ia.append(m[0].queryIdx)
            ib.append(m[0].trainIdx)
            d1.append(m[0].distance)
            d2.append(m[1].distance)
    if not ia:
        return np.zeros((0, 2), np.int64)
    ia, ib = np.array(ia), np.array(ib)
    keep = np.array(d1) < ratio * np.array(d2)
    ia, ib = ia[keep], ib[keep]
    # mutual: for every b keep only its best a (smallest distance)
    dist = np.array(d1)[keep]
    order = np.lexsort((dist, ib))
    ib_s = ib[order]
    first = np.ones(len(ib_s), bool)
    first[1:] = ib_s[1:] != ib_s[:-1]
    sel = order[first]
    return np.stack([ia[sel], ib[sel]], axis=1).astype(np.int64)


def make_matcher(params) -> FeatureMatcher:
    """The matcher named by ``params.matcher`` (``perception.config.DetectionParams``)."""
    if params.matcher == "sift":
        return SiftMatcher(params.detect_scale, params.sift_contrast, params.max_features, params.ratio)
    if params.matcher == "orb":
        return OrbMatcher(params.detect_scale, params.max_features, params.ratio)
    if params.matcher in ("loftr", "disk_lightglue"):
        from perception.learned import make_learned_matcher

        return make_learned_matcher(params)
    raise ValueError(f"unknown matcher {params.matcher!r}; expected 'sift', 'orb', 'loftr' or 'disk_lightglue'")
