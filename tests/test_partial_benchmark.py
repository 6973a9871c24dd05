"""The synthetic benchmark's partial-dynamics cases (collision, deformable): what the
predictor is given (only the driven motion / the grasp point), the undriven region and
labels that are scored, the depth and IoU scores, and the baselines' behaviour."""

import numpy as np
import pytest
from ml_collections import ConfigDict

from data_pipeline.clip_format import load_clip
from experiments.evaluate import ensure_synthetic_benchmark
from p3sim_jax.eval.edit_adherence import GroundTruthMasks, edit_adherence, mask_iou
from p3sim_jax.eval.partial_cases import PARTIAL_CASES
from p3sim_jax.eval.predictors import make_predictor
from p3sim_jax.eval.scoring import depth_abs_rel
from p3sim_jax.eval.synthetic import SyntheticBenchmark


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
  root = tmp_path_factory.mktemp("bench")
  cfg = ConfigDict(dict(clips_per_case=1, size=64, frames=4, partial_cases="collision,deformable"))
  ensure_synthetic_benchmark(str(root), cfg)
  return SyntheticBenchmark(str(root), load_clip, target_frames=(2,))


def test_partial_items_give_only_the_driven_motion(bench):
  names = [n for n in bench.item_names() if n.split("/")[0] in PARTIAL_CASES]
  assert sorted({n.split("/")[0] for n in names}) == ["collision", "deformable"]
  for name in names:
    item = bench.load(name)
    inp = item.inputs
    case = item.meta["case"]
    if case == "collision":
      assert sorted(inp.motions) == [0, 1] and inp.points is None  # the thrown object only
    else:
      assert sorted(inp.motions) == [0] and inp.points.shape == (1, 2) and inp.point_displacements.shape == (1, 3)
      assert np.linalg.norm(inp.point_displacements) > 0.01  # the grasp moves
    undriven = set(item.edit_labels)
    assert undriven and not undriven & set(inp.motions)
    region = item.regions["undriven"]
    want = np.isin(inp.source_seg, list(undriven)) | np.isin(item.target_seg, list(undriven))
    np.testing.assert_array_equal(region, want)
    assert item.target_depth.shape == region.shape


def test_baselines_leave_undriven_objects_in_place(bench):
  name = next(n for n in bench.item_names() if n.startswith("collision/"))
  item = bench.load(name)
  copy = make_predictor("copy_source").predict(item.request())
  score = edit_adherence(item, copy, GroundTruthMasks())
  want = np.mean([mask_iou(item.inputs.source_seg == u, item.target_seg == u) for u in item.edit_labels])
  assert score == pytest.approx(want)
  warp = make_predictor("warp_bgfill").predict(item.request())
  assert np.isfinite(edit_adherence(item, warp, GroundTruthMasks()))
  d = depth_abs_rel(warp.depth, item.target_depth, item.regions["undriven"])
  assert 0 <= d < 1.0
  assert np.isnan(depth_abs_rel(np.zeros_like(warp.depth), item.target_depth, item.regions["undriven"]))


def test_a_validation_set_takes_other_indices(tmp_path):
  from data_pipeline.synthetic.heldout import heldout_clip

  cfg = ConfigDict(dict(clips_per_case=1, first_index=500, size=32, frames=2, partial_cases=""))
  ensure_synthetic_benchmark(str(tmp_path), cfg)
  for case in ("nvs", "object", "joint"):
    assert sorted(p.name for p in (tmp_path / case).iterdir()) == ["clip_500"]
    saved = load_clip(str(tmp_path / case / "clip_500")).rgb  # stored as 8-bit
    np.testing.assert_allclose(saved, heldout_clip(case, 500, 32, 2).rgb, atol=0.5 / 255 + 1e-6)
  assert not np.array_equal(heldout_clip("nvs", 500, 32, 2).rgb, heldout_clip("nvs", 0, 32, 2).rgb)


def test_the_benchmark_gives_an_items_clip_and_frames(bench):
  name = next(n for n in bench.item_names() if n.startswith("collision/"))
  item = bench.load(name)
  clip, t0, t1 = bench.clip(name)
  np.testing.assert_array_equal(clip.seg[t0], item.inputs.source_seg)
  np.testing.assert_array_equal(clip.seg[t1], item.target_seg)
  every = clip.motions(t0, t1)
  assert set(item.edit_labels) <= set(every)  # the undriven objects' true motions, which the item withholds
  for label, motion in item.inputs.motions.items():
    np.testing.assert_allclose(every[label], motion)


def test_undriven_flow_scores_each_carried_flow(bench):
  from geometry import geometrize
  from p3sim_jax.simulator.predictor import SimulatorPredictor
  from p3sim_jax.simulator.undriven import FLOWS, item_figures
  from tests.fixtures import tiny_sim

  predictor = SimulatorPredictor(tiny_sim.tiny_simulator(), diagnose=False)
  name = next(n for n in bench.item_names() if n.startswith("collision/"))
  fig = item_figures(predictor, bench, name)
  assert all(np.isfinite(fig[f"carry_{k}_psnr"]) for k in FLOWS)
  source, res = predictor.partial_step(bench.load(name).inputs)
  clip, t0, t1 = bench.clip(name)
  inp = bench.load(name).inputs
  true = geometrize(source.depth, source.K, source.pose, inp.target_pose, source.seg, clip.motions(t0, t1)).flow
  unknown = ~res.flow_known
  assert fig["zero_flow_error_px"] == pytest.approx(float(np.mean(np.linalg.norm(true[unknown], axis=-1))), rel=1e-5)
  # Carried along the true motion, the undriven objects land where they are: no worse than left still.
  assert fig["carry_true_psnr"] >= fig["carry_zero_psnr"] - 0.5
  # The rigid fit of Psi's flow is scored like the other flows.
  assert np.isfinite(fig["psi_rigid_flow_error_px"]) and fig["psi_rigid_flow_error_px"] >= 0
  with pytest.raises(Exception, match="not a partial-dynamics item"):
    predictor.partial_step(bench.load(next(n for n in bench.item_names() if n.startswith("nvs/"))).inputs)


def test_covisible_gap_counts_and_the_splat_fallback_is_the_warps_colour(bench):
  from geometry.forward_warp import forward_warp
  from p3sim_jax.eval.covisible_gap import KINDS, item_figures, pooled_psnr

  for name in [n for n in bench.item_names() if n.split("/")[0] in ("nvs", "object", "joint")]:
    item = bench.load(name)
    i = item.inputs
    fig = item_figures(item, item.target_rgb)
    assert 0 < fig["covisible_px"] and fig["rest_px"] <= fig["covisible_px"]
    assert fig["rest_px"] == sum(fig[f"rest_{k}_px"] for k in KINDS)
    assert fig["gamma_both"][1] == fig["warp_both"][1] > 0
    assert np.isfinite(pooled_psnr(*fig["gamma_both"]))
    for region in ("all", "covisible", "disoccluded"):
      assert fig[f"pred_{region}"][0] == 0.0  # the truth scores no error
      assert fig[f"splat_{region}"][1] == fig[f"pred_{region}"][1]
    # The fallback pastes exactly the warp's colour: on the warp itself it changes nothing.
    warp = forward_warp(i.source_rgb, i.source_depth, i.K, i.source_poses, i.target_pose, i.source_seg, i.motions)
    on_warp = item_figures(item, warp.rgb)
    for region in ("all", "covisible", "disoccluded"):
      assert on_warp[f"splat_{region}"] == pytest.approx(on_warp[f"pred_{region}"], rel=1e-6)
  assert pooled_psnr(0.0, 3) == float("inf") and np.isnan(pooled_psnr(0.0, 0))
  assert pooled_psnr(3e-2, 3) == pytest.approx(20.0)
