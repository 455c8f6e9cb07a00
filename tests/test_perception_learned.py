"""The learned back ends (perception.learned): clear errors without torch or weights; with
torch and kornia, randomly initialised DISK + LightGlue and LoFTR saved in the accepted
formats load through make_matcher, give features and matches of the right form (random
weights match nothing useful, so no accuracy is asserted), and run the perception
pipeline; bad weights files are clear errors naming the file."""

from __future__ import annotations

import re
import sys

import cv2
import numpy as np
import pytest

from perception.config import DetectionParams
from perception.features import make_matcher
from perception.learned import LearnedMatcherError


def _image(h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    return cv2.GaussianBlur((rng.random((h, w, 3)) * 255).astype(np.uint8), (0, 0), 1.5)


# ---------------------------------------------------------------- without torch


def test_missing_weights_are_a_clear_error(tmp_path):
    with pytest.raises(LearnedMatcherError, match="weights_path"):
        make_matcher(DetectionParams(matcher="loftr", weights_path=None))
    with pytest.raises(LearnedMatcherError, match="weights_path"):
        make_matcher(DetectionParams(matcher="disk_lightglue"))
    with pytest.raises(LearnedMatcherError, match="missing.ckpt: weights file not found"):
        make_matcher(DetectionParams(matcher="loftr", weights_path=str(tmp_path / "missing.ckpt")))


def test_no_torch_is_a_clear_error_with_the_pip_command(tmp_path, monkeypatch):
    path = tmp_path / "w.pt"
    path.write_bytes(b"x")
    monkeypatch.setitem(sys.modules, "torch", None)  # 'import torch' raises ImportError
    for name in ("loftr", "disk_lightglue"):
        with pytest.raises(LearnedMatcherError, match=re.escape("pip install torch==2.13.0 kornia")):
            make_matcher(DetectionParams(matcher=name, weights_path=str(path)))


def test_unknown_matcher_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown matcher"):
        make_matcher(DetectionParams(matcher="magic"))


def test_orb_matcher_matches_a_shifted_image():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur((rng.random((240, 320, 3)) * 255).astype(np.uint8), (0, 0), 1.5)
    shifted = np.roll(img, (5, 9), axis=(0, 1))
    m = make_matcher(DetectionParams(matcher="orb", detect_scale=1.0))
    fa, fb = m.detect(img), m.detect(shifted)
    mm = m.match(fa, fb)
    d = fb.keypoints[mm[:, 1]] - fa.keypoints[mm[:, 0]]
    assert len(mm) > 50 and np.median(np.linalg.norm(d - [9, 5], axis=1)) < 1.5
    pa, pb = m.match_points(fa, fb)
    assert np.array_equal(pa, fa.keypoints[mm[:, 0]]) and np.array_equal(pb, fb.keypoints[mm[:, 1]])


# ---------------------------------------------------------------- with torch + kornia


@pytest.fixture(scope="module")
def nets(tmp_path_factory):
    """Random-init networks saved in each accepted format."""
    torch = pytest.importorskip("torch")
    KF = pytest.importorskip("kornia.feature")
    d = tmp_path_factory.mktemp("weights")
    torch.manual_seed(0)
    disk = KF.DISK(desc_dim=128).state_dict()
    lg = KF.LightGlue(features=None, input_dim=128).state_dict()
    loftr = KF.LoFTR(pretrained=None).state_dict()
    torch.save({"disk": disk, "lightglue": lg}, d / "disk_lightglue.pt")
    official = d / "official"
    official.mkdir()
    torch.save({"extractor": disk}, official / "depth-save.pth")
    # cvg/LightGlue's released key names
    old = {re.sub(r"^transformers\.(\d+)\.(self|cross)_attn\.", r"\2_attn.\1.", k): v for k, v in lg.items()
           if k != "confidence_thresholds"}
    assert any(k.startswith("self_attn.0.") for k in old)
    torch.save(old, official / "disk_lightglue.pth")
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in loftr.items()}}, d / "loftr.ckpt")
    return {"dir": d, "torch": torch, "KF": KF, "disk": disk, "lightglue": lg, "loftr": loftr}


def test_disk_lightglue_detects_and_matches(nets):
    from perception.learned import DiskLightGlueMatcher

    path = str(nets["dir"] / "disk_lightglue.pt")
    m = make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=path, detect_scale=0.5, max_features=300))
    assert isinstance(m, DiskLightGlueMatcher) and not m.disk.training and not m.lightglue.training
    img = _image(240, 320)
    f = m.detect(img)
    assert 20 < len(f) <= 300 and f.descriptors.shape == (len(f), 128) and f.descriptors.dtype == np.float32
    assert np.allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-4)
    assert f.image_shape == (240, 320) and (f.keypoints >= 0).all() and (f.keypoints < [320, 240]).all()
    # full-resolution pixels: detect at scale 0.5 == detect_scaled on the half-size image
    fs = m.detect_scaled(cv2.resize(img, (160, 120), interpolation=cv2.INTER_AREA), (240, 320))
    assert np.allclose(fs.keypoints, f.keypoints) and np.allclose(fs.keypoints % 2, 0.5)
    left = np.zeros((240, 320), bool)
    left[:, :160] = True
    fl = m.detect(img, mask=left)
    assert 0 < len(fl) < len(f) and (fl.keypoints[:, 0] < 160).all()
    # LightGlue on two keypoint sets; threshold 0 so random weights still give matches
    ml = DiskLightGlueMatcher(path, scale=0.5, max_features=300, filter_threshold=0.0)
    g = ml.detect(np.roll(img, (4, 6), axis=(0, 1)))
    mm = ml.match(f, g)
    assert mm.ndim == 2 and mm.shape[1] == 2 and len(mm) > 0 and mm.dtype == np.int64
    assert (mm[:, 0] < len(f)).all() and (mm[:, 1] < len(g)).all() and (mm >= 0).all()
    assert len(np.unique(mm[:, 0])) == len(mm) and len(np.unique(mm[:, 1])) == len(mm)
    pa, pb = ml.match_points(f, g)
    assert np.array_equal(pa, f.keypoints[mm[:, 0]]) and np.array_equal(pb, g.keypoints[mm[:, 1]])
    assert ml.match(f, f.subset(np.zeros(len(f), bool))).shape == (0, 2)


def test_official_disk_and_lightglue_files_load_like_the_single_file(nets):
    one = make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(nets["dir"] / "disk_lightglue.pt")))
    two = make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(nets["dir"] / "official")))
    sd1, sd2 = one.lightglue.state_dict(), two.lightglue.state_dict()
    assert sd1.keys() == sd2.keys() and all(nets["torch"].equal(sd1[k], sd2[k]) for k in sd1)
    img = _image()
    f1, f2 = one.detect(img), two.detect(img)
    assert np.array_equal(f1.keypoints, f2.keypoints) and np.array_equal(f1.descriptors, f2.descriptors)


def test_loftr_cells_and_matches(nets):
    from perception.learned import LoftrMatcher

    path = str(nets["dir"] / "loftr.ckpt")
    m = make_matcher(DetectionParams(matcher="loftr", weights_path=path, detect_scale=0.5))
    assert isinstance(m, LoftrMatcher) and not m.net.training
    img = _image(240, 320)
    f = m.detect(img)
    # keypoints: the 1/8 coarse cells of the 160 x 120 detection image, in full-res pixels
    assert len(f) == 20 * 15 and f.descriptors.shape == (300, 0) and f.extra["gray"].shape == (120, 160)
    assert np.allclose(f.keypoints[:2], [[-0.5, -0.5], [15.5, -0.5]])
    ml = LoftrMatcher(path, scale=0.5, threshold=0.0)  # random weights: keep every mutual match
    g = ml.detect(np.roll(img, (4, 6), axis=(0, 1)))
    mm = ml.match(f, g)
    assert mm.shape[1] == 2 and len(mm) > 0 and (mm >= 0).all() and (mm[:, 0] < len(f)).all() and (mm[:, 1] < len(g)).all()
    pa, pb = ml.match_points(f, g)
    assert pa.shape == pb.shape == (len(mm), 2)
    assert np.allclose(pa, f.keypoints[mm[:, 0]])  # image 0's matches lie on its cells
    assert (np.abs(pb - g.keypoints[mm[:, 1]]) <= 4 * 2 + 1e-6).all()  # refined within 4 px (x2 to full res)
    # a subset of the cells restricts the matches to it
    half = f.subset(f.keypoints[:, 0] < 160)
    ms = ml.match(half, g)
    assert len(ms) <= len(mm) and (half.keypoints[ms[:, 0], 0] < 160).all()
    assert len(m.detect(img, mask=np.zeros((240, 320), bool))) == 0


def test_bad_weights_files_are_clear_errors(nets, tmp_path):
    torch, KF = nets["torch"], nets["KF"]
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    for name in ("loftr", "disk_lightglue"):
        with pytest.raises(LearnedMatcherError, match=r"garbage\.pt: not a readable torch checkpoint"):
            make_matcher(DetectionParams(matcher=name, weights_path=str(garbage)))
    # the wrong structure
    odd = tmp_path / "odd.pt"
    torch.save({"foo": 1}, odd)
    with pytest.raises(LearnedMatcherError, match=r"odd\.pt: expected \{'disk'"):
        make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(odd)))
    with pytest.raises(LearnedMatcherError, match=r"odd\.pt: expected LoFTR weights"):
        make_matcher(DetectionParams(matcher="loftr", weights_path=str(odd)))
    # weights of another network / another size
    wrong = tmp_path / "wrong.ckpt"
    torch.save({"state_dict": nets["disk"]}, wrong)
    with pytest.raises(LearnedMatcherError, match=r"wrong\.ckpt: the weights do not fit kornia LoFTR"):
        make_matcher(DetectionParams(matcher="loftr", weights_path=str(wrong)))
    small = tmp_path / "small.pt"
    torch.save({"disk": KF.DISK(desc_dim=64).state_dict(), "lightglue": nets["lightglue"]}, small)
    with pytest.raises(LearnedMatcherError, match=r"small\.pt: the weights do not fit kornia DISK\(desc_dim=128\)"):
        make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(small)))
    partial = tmp_path / "partial.pt"
    torch.save({"disk": nets["disk"], "lightglue": {k: v for k, v in nets["lightglue"].items() if "log_assignment" not in k}},
               partial)
    with pytest.raises(LearnedMatcherError, match=r"partial\.pt: the weights do not fit kornia LightGlue.*missing"):
        make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(partial)))
    # a directory without the LightGlue file
    d = tmp_path / "only_disk"
    d.mkdir()
    torch.save({"extractor": nets["disk"]}, d / "disk_depth.pth")
    with pytest.raises(LearnedMatcherError, match=r"disk_lightglue\.pth: weights file not found"):
        make_matcher(DetectionParams(matcher="disk_lightglue", weights_path=str(d)))


@pytest.mark.parametrize("name", ["disk_lightglue", "loftr"])
def test_pipeline_runs_with_a_learned_matcher(nets, name):
    from perception.learned import DiskLightGlueMatcher, LoftrMatcher
    from perception.pipeline import ChangePerception, FrameInput
    from perception.render import Renderer
    from perception_scenes import box_mesh
    from planning.config import CameraConfig
    from planning.view import rotation_from_heading_tilt

    cam = CameraConfig(width=160, height=120)
    t1 = box_mesh([(0.0, 0.0, 20.0, 20.0, 30.0)], size=120)
    t2 = box_mesh([(0.0, 0.0, 20.0, 20.0, 30.0), (-25.0, 25.0, 18.0, 14.0, 25.0)], size=120)
    path = str(nets["dir"] / ("disk_lightglue.pt" if name == "disk_lightglue" else "loftr.ckpt"))
    cp = ChangePerception(t1, cam, {"matcher": name, "weights_path": path, "detect_scale": 1.0, "appearance": "full",
                                    "max_features": 500})
    assert type(cp.matcher) is (DiskLightGlueMatcher if name == "disk_lightglue" else LoftrMatcher)
    # threshold 0: random weights still give (meaningless) correspondences for the geometry
    cp.matcher = (DiskLightGlueMatcher(path, scale=1.0, max_features=500, filter_threshold=0.0)
                  if name == "disk_lightglue" else LoftrMatcher(path, scale=1.0, threshold=0.0))
    world = Renderer(t2, "none")
    R = rotation_from_heading_tilt(0.0, 0.0)[0]
    for i, x in enumerate((-15.0, 0.0, 15.0)):
        p = np.array([x, 0.0, 70.0])
        res = cp.process(FrameInput(i, world.render(cam, p, R).rgb, p, R, float(i)))
        for mk in (res.diff_mask, res.appearance_mask, res.geometry_mask):
            assert mk.shape == (120, 160) and mk.dtype == bool
        assert np.isfinite(res.refined_position).all() and res.timings["matching"] > 0
    assert len(cp.frames) == 3 and res.stats["partners"] + len(res.stats.get("pair_errors", [])) >= 1
