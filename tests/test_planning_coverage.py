"""Coarse-to-fine coverage of the prior path (planning.coverage): the removal on thinned
samples, then every constrained sample observed."""

import numpy as np
import pytest
from scipy import sparse

from mission.config import load_config
from planning.changeability import coverage
from planning.coverage import greedy_cover, thin_samples
from planning.prior_path import plan_prior_path
from planning.scene import load_bundle
from planning.visibility import VisibilityParams, visibility_matrix


def test_thin_samples_keeps_one_per_voxel_and_normal_axis():
    rng = np.random.default_rng(0)
    roof = np.c_[rng.uniform(0, 12, (400, 2)), np.full(400, 10.0)]
    wall = np.c_[np.full(200, 0.01), rng.uniform(0, 12, 200), rng.uniform(0.5, 9.5, 200)]
    pts = np.vstack([roof, wall])
    nrm = np.vstack([np.tile([0, 0, 1.0], (400, 1)), np.tile([-1.0, 0, 0], (200, 1))])
    kept, rep = thin_samples(pts, nrm, 6.0)
    assert np.all(np.diff(kept) > 0)
    # roof: 2 x 2 voxels; wall: 2 (y) x 2 (z) voxels -> 8 representatives, none merges a roof and a wall
    assert len(kept) == 8
    assert set(np.unique(nrm[kept, 2])) == {0.0, 1.0}
    # every sample's representative lies in its voxel, with its normal
    r = kept[rep]
    assert np.all(np.floor((pts - pts.min(0)) / 6.0) == np.floor((pts[r] - pts.min(0)) / 6.0))
    assert np.array_equal(nrm[r], nrm)
    assert np.array_equal(rep[kept], np.arange(len(kept)))
    with pytest.raises(ValueError, match="coarse spacing"):
        thin_samples(pts, nrm, 0.0)


def test_greedy_cover_observes_every_coverable_row_most_rows_first():
    # rows 0-5; unit 0 {0,1,2}, unit 1 {3,4}, unit 2 {0,3}, unit 3 {1,4,5}, unit 4 {5}; row 6 unobservable
    a = np.zeros((7, 5), bool)
    a[[0, 1, 2], 0] = a[[3, 4], 1] = a[[0, 3], 2] = a[[1, 4, 5], 3] = a[5, 4] = True
    added = greedy_cover(sparse.csr_matrix(a))
    # units 0 and 3 see 3 rows each: unit 0 first (lower index on a tie); then rows 3-5 are
    # left, two each for units 1 and 3: unit 1; then row 5
    assert list(added) == [0, 1, 3]
    seen = a[:, added].any(axis=1)
    assert seen[:6].all() and not seen[6]
    # the prior breaks ties: rows 3-5 weigh more, so unit 3 comes first
    q = np.array([0, 0, 0, 1.0, 1.0, 1.0, 0])
    assert greedy_cover(sparse.csr_matrix(a), q)[0] == 3


@pytest.mark.parametrize("rig", ["five", "gimbal"])
def test_coarse_removal_observes_every_constrained_sample(tmp_path, rig):
    from conftest import write_box_bundle

    boxes = [(-30.0, 0.0, 20.0, 40.0, 60.0), (-4.0, 0.0, 20.0, 40.0, 60.0), (30.0, 30.0, 12.0, 12.0, 20.0)]
    m = load_bundle(write_box_bundle(tmp_path / "c2f", boxes, size=200.0)).t1
    cfg = load_config()
    cfg.rig.kind = rig
    cfg.planning.sample_spacing_m = 3.0
    cfg.planning.min_observers = 5
    cfg.planning.removal_spacing_m = None
    full = plan_prior_path(m, cfg.planning, cfg.camera, cfg.rig)
    cfg.planning.removal_spacing_m = 9.0
    c2f = plan_prior_path(m, cfg.planning, cfg.camera, cfg.rig)
    st = c2f.stats
    assert st["removal_samples"] < 0.3 * st["samples"] and st["samples"] == len(full.samples)
    assert np.array_equal(c2f.samples.points, full.samples.points)
    assert st["coverage_of_constrained"] == 1.0
    # independent check: the chosen views' visibility of all samples, from scratch
    vis = visibility_matrix(c2f.samples.points, c2f.samples.normals, c2f.views, cfg.camera,
                            VisibilityParams.from_config(cfg.planning), m.raycasting_scene())
    assert (vis != c2f.vis).nnz == 0
    seen = coverage(vis) > 0
    assert seen[c2f.constrained].all()
    # against the full-resolution rule (its own constrained samples), nearly all are observed
    assert seen[full.constrained].mean() >= 0.995
    assert "coverage_check" in c2f.timings
    # the second removal (step 5) drops what the added units made redundant: no more stops
    # than the full-resolution removal keeps (15 / 16 here; without step 5, 17 / 16)
    assert len(c2f.stop_positions) <= len(full.stop_positions)
    assert st["units_kept"] == len(c2f.stop_positions if rig == "five" else c2f.views)
