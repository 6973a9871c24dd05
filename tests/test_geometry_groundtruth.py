"""Gamma against exact ray-cast ground truth on the synthetic world (issue #3's figures).

CI runs 64x64 on a few seeds; `python -m experiments.bench.geometry --accuracy` gives the
256x256 figures. Ground truth (geometry/groundtruth.py) only ray-casts the true meshes.
"""

import numpy as np
import pytest

from data_pipeline.synthetic import SyntheticConfig, sample_scene
from geometry import geometrize
from geometry import groundtruth as G

SIZE, SEEDS, T1 = 64, (0, 1, 2), 4


@pytest.fixture(scope="module")
def results():
  out = {case: [] for case in G.CASES}
  for seed in SEEDS:
    scene = sample_scene(seed, SyntheticConfig(size=SIZE, frames=T1 + 1))
    for case in G.CASES:
      s = G.scenario(scene, case, 0, T1)
      cond = geometrize(s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions)
      unknown = np.zeros(s.seg.shape, bool) if s.motions is None else ~np.isin(s.seg, list(s.motions))
      out[case].append((G.evaluate(cond, s.gt), cond, unknown))
  return out


@pytest.mark.parametrize("case", G.CASES)
def test_flow_matches_ground_truth(results, case):
  for r, cond, unknown in results[case]:
    assert r["flow_max_err_px"] <= 0.05
    assert r["flow_coverage"] >= 0.99
    assert r["flow_on_undefined"] == 0
    assert not cond.flow_valid[unknown].any()


@pytest.mark.parametrize("case", G.CASES)
def test_sparse_depth_is_precise_and_covers_covisible_pixels(results, case):
  rs = [r for r, _, _ in results[case]]
  assert min(r["precision"] for r in rs) >= 0.97
  assert np.median([r["recall"] for r in rs]) >= 0.65
  assert np.median([r["depth_rel_err_median"] for r in rs]) <= 0.005
  # p99 over depth_valid includes the precision misses (<= 3% of pixels by the above).
  assert np.median([r["depth_rel_err_p99"] for r in rs]) <= 0.03


def test_ground_truth_is_not_trivial(results):
  # The cases must actually move things and the truth must distinguish them.
  static = [r for r, _, _ in results["static"]]
  obj = [r for r, _, _ in results["object"]]
  assert all(r["covisible_fraction"] > 0.3 for r in static + obj)
  assert any(r["covisible_fraction"] < 0.999 for r in obj)


def test_per_object_slabs_beat_the_literal_copy_of_the_hidden_volume():
  # The paper read literally gives every object the whole scene's undersurface; once an
  # object moves it drags that volume in front of the visible scene (docs/design.md §5).
  from geometry import GeometrizerConfig

  s = G.scenario(sample_scene(0, SyntheticConfig(size=SIZE, frames=T1 + 1)), "object", 0, T1)
  recall = {}
  for mode in ("slab", "copy"):
    cond = geometrize(
      s.depth, s.K, s.pose, s.target_pose, s.seg, s.motions, config=GeometrizerConfig(object_hidden=mode)
    )
    recall[mode] = G.evaluate(cond, s.gt)["recall"]
  assert recall["slab"] > recall["copy"] + 0.2, recall
