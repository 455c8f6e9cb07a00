"""The optional learned matcher: clear errors without weights; with torch installed, a
tiny checkpoint made here matches an image against a shifted copy of itself."""

from __future__ import annotations

import numpy as np
import pytest

from perception.config import DetectionParams
from perception.features import make_matcher
from perception.learned import LearnedMatcher, LearnedMatcherError


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(LearnedMatcherError, match="weights_path"):
        make_matcher(DetectionParams(matcher="loftr", weights_path=None))
    with pytest.raises(LearnedMatcherError, match="not found"):
        LearnedMatcher(str(tmp_path / "missing.pt"))


def test_unknown_matcher_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown matcher"):
        make_matcher(DetectionParams(matcher="magic"))


def test_orb_matcher_matches_a_shifted_image():
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((240, 320, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    shifted = np.roll(img, (5, 9), axis=(0, 1))
    m = make_matcher(DetectionParams(matcher="orb", detect_scale=1.0))
    fa, fb = m.detect(img), m.detect(shifted)
    mm = m.match(fa, fb)
    d = fb.keypoints[mm[:, 1]] - fa.keypoints[mm[:, 0]]
    assert len(mm) > 50 and np.median(np.linalg.norm(d - [9, 5], axis=1)) < 1.5


def test_tiny_checkpoint_loads_and_matches(tmp_path):
    torch = pytest.importorskip("torch")
    from perception.learned import tiny_descriptor_net

    torch.manual_seed(0)
    net = tiny_descriptor_net(16)
    path = tmp_path / "tiny.pt"
    torch.save({"arch": "tiny-desc", "dim": 16, "state_dict": net.state_dict()}, path)
    m = LearnedMatcher(str(path), scale=1.0)
    rng = np.random.default_rng(0)
    import cv2

    img = cv2.GaussianBlur((rng.random((240, 320, 3)) * 255).astype(np.uint8), (0, 0), 2.0)
    shifted = np.roll(img, (8, 12), axis=(0, 1))
    fa, fb = m.detect(img), m.detect(shifted)
    assert fa.descriptors.shape[1] == 16
    mm = m.match(fa, fb)
    d = fb.keypoints[mm[:, 1]] - fa.keypoints[mm[:, 0]]
    assert len(mm) > 20 and np.mean(np.linalg.norm(d - [12, 8], axis=1) < 3) > 0.5
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(LearnedMatcherError, match="checkpoint"):
        LearnedMatcher(str(bad))
