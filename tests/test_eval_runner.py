"""The runner: predictor and predictions-folder modes, resumption, failures by name,
resolution mismatches, and the CLI end to end on the synthetic benchmark."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from p3sim_jax.eval.predictors import make_predictor
from p3sim_jax.eval.runner import evaluate, saved_predictions
from p3sim_jax.eval.scoring import Scorer
from p3sim_jax.eval.seva import SevaBenchmark
from tests.fixtures.eval import FakeSam, editbench, scorer, write_seva_scene  # noqa: F401  (fixtures)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _lines(path):
  with open(path) as f:
    return [json.loads(l) for l in f if l.strip()]


def test_copy_source_scores_by_hand_and_counts_failures(editbench, scorer, tmp_path):  # noqa: F811
  out = str(tmp_path / "out")
  agg = evaluate(editbench, out, scorer, predictor=make_predictor("copy_source"), grid_items=2)
  assert agg["items"] == 3 and agg["failed"] == 1 and agg["failed_items"] == ["item_broken"]
  assert {"psnr", "ssim", "lpips", "edit_adherence", "median"} <= set(agg)
  assert agg["edit_adherence"] is None and "sam" in agg["edit_adherence_note"]  # no SAM here
  item = editbench.load("item_0")
  mse = np.mean((item.inputs.source_rgb[0].astype(np.float64) - item.target_rgb) ** 2)
  rec = {r["name"]: r for r in _lines(os.path.join(out, "items.jsonl"))}
  assert rec["item_0"]["metrics"]["psnr"] == pytest.approx(10 * np.log10(1 / mse), abs=1e-3)
  assert "item_broken" in open(os.path.join(out, "failures.jsonl")).read()
  assert os.path.getsize(os.path.join(out, "grid.png")) > 1000
  assert os.path.exists(os.path.join(out, "predictions", "item_2.png"))


def test_resume_skips_scored_items_and_refuses_a_different_run(editbench, scorer, tmp_path):  # noqa: F811
  out = str(tmp_path / "out")
  evaluate(editbench, out, scorer, predictor=make_predictor("copy_source"), limit=2, grid_items=0)
  assert len(_lines(os.path.join(out, "items.jsonl"))) == 2
  agg = evaluate(editbench, out, scorer, predictor=make_predictor("copy_source"), grid_items=0)
  names = [r["name"] for r in _lines(os.path.join(out, "items.jsonl"))]
  assert sorted(names) == ["item_0", "item_1", "item_2"]  # nothing scored twice
  assert agg["items"] == 3
  with pytest.raises(ValueError, match="different run"):
    evaluate(editbench, out, scorer, predictor=make_predictor("warp_holes"))


def test_predictions_folder_mode_matches_predictor_mode(editbench, scorer, tmp_path):  # noqa: F811
  a = evaluate(editbench, str(tmp_path / "a"), scorer, predictor=make_predictor("warp_filled"), grid_items=0)
  # item_1 has no depth beside it: the warp baseline fails on it, by name.
  assert "item_1" in a["failed_items"] and a["items"] == 2
  b = evaluate(
    editbench, str(tmp_path / "b"), scorer, predictions_dir=str(tmp_path / "a" / "predictions"), grid_items=0
  )
  assert sorted(b["failed_items"]) == ["item_1", "item_broken"]  # missing prediction + corrupt item
  for k in ("psnr", "ssim", "lpips"):
    assert b[k] == pytest.approx(a[k], abs=1e-6)
  # Either out folder names every scored item's image: its own predictions/, or the folder it scored.
  saved_a, saved_b = saved_predictions(str(tmp_path / "a")), saved_predictions(str(tmp_path / "b"))
  assert sorted(saved_a) == sorted(saved_b) and len(saved_a) == 2
  assert all(os.path.dirname(p).startswith(str(tmp_path / "a" / "predictions")) for p in saved_b.values())
  for name in saved_a:
    assert os.path.isfile(saved_a[name]) and os.path.samefile(saved_a[name], saved_b[name])
  with pytest.raises(FileNotFoundError, match="not an evaluation"):
    saved_predictions(str(tmp_path))


def test_wrong_resolution_prediction_is_an_error(tmp_path, scorer):  # noqa: F811
  write_seva_scene(str(tmp_path / "seva"), "sceneA")
  bench = SevaBenchmark(str(tmp_path / "seva"), size=32)
  pred_dir = tmp_path / "preds" / "sceneA"
  pred_dir.mkdir(parents=True)
  from PIL import Image

  Image.fromarray(np.zeros((40, 40, 3), np.uint8)).save(pred_dir / "frame_001.png")
  Image.fromarray(np.zeros((32, 32, 3), np.uint8)).save(pred_dir / "frame_002.png")
  agg = evaluate(bench, str(tmp_path / "out"), scorer, predictions_dir=str(tmp_path / "preds"), grid_items=0)
  assert agg["items"] == 1 and agg["failed_items"] == ["sceneA/frame_001.png"]
  err = _lines(str(tmp_path / "out" / "failures.jsonl"))[0]["error"]
  assert "never resized" in err and "40x40" in err


@pytest.mark.slow
def test_cli_synthetic_benchmark_end_to_end(tmp_path, scorer):  # noqa: F811
  """Generates a tiny held-out synthetic benchmark and runs the warp baseline through the
  CLI; then copy-source in-process on the same clips: warping must beat copying on
  covisible pixels of the novel-view cases."""
  from data_pipeline.clip_format import load_clip
  from p3sim_jax.eval.synthetic import SyntheticBenchmark

  data = str(tmp_path / "syn")
  cmd = [
    sys.executable,
    "-m",
    "experiments.evaluate",
    "--benchmark",
    "synthetic",
    "--data",
    data,
    "--predictor",
    "warp_filled",
    "--out",
    str(tmp_path / "warp"),
    "--config.synthetic.clips_per_case=1",
    "--config.synthetic.size=32",
    "--config.synthetic.frames=4",
    "--config.grid_items=1",
  ]
  p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  warp = json.loads(p.stdout.strip().splitlines()[-1])
  copy = evaluate(
    SyntheticBenchmark(data, load_clip, target_frames=(-1,)),
    str(tmp_path / "copy"),
    scorer,
    predictor=make_predictor("copy_source"),
    grid_items=0,
  )
  assert os.path.exists(tmp_path / "warp" / "grid.png")
  for agg in (warp, copy):
    assert agg["items"] == 3 and agg["failed"] == 0  # target frames 3 and -1 coincide at 4 frames
    assert set(agg["by_group"]) == {"nvs", "object", "joint"}
    assert {"covisible_psnr", "disoccluded_psnr", "edit_adherence"} <= set(agg)
  nvs_copy, nvs_warp = copy["by_group"]["nvs"], warp["by_group"]["nvs"]
  assert nvs_warp["covisible_psnr"] > nvs_copy["covisible_psnr"]
  assert "edit_adherence" not in nvs_warp  # no edited object in pure camera motion
  # The disoccluded bands of the saved warp predictions pool back to each case's disoccluded
  # PSNR (one item per case here, so the runner's mean over items is that item's PSNR).
  bands = subprocess.run(
    [sys.executable, "-m", "experiments.bench.disoccluded_bands", "--data", data, "--run", f"warp={tmp_path / 'warp'}"]
    + ["--out", str(tmp_path / "bands")],
    cwd=REPO,
    capture_output=True,
    text=True,
    timeout=300,
  )
  assert bands.returncode == 0, bands.stderr[-3000:]
  record = json.load(open(tmp_path / "bands" / "bands.json"))
  assert os.path.exists(tmp_path / "bands" / "bands.md")
  for case in ("nvs", "object", "joint"):
    row = record["cases"][case]["warp"]
    mse = [10 ** (-p / 10) if p == p else 0.0 for p in row["psnr"]]  # NaN: an empty band
    pooled = -10 * np.log10(np.dot(mse, row["pixels"]) / sum(row["pixels"]))
    assert abs(pooled - warp["by_group"][case]["disoccluded_psnr"]) < 0.01, case


def test_editbench_edit_adherence_with_a_sam_stand_in(editbench, scorer, tmp_path):  # noqa: F811
  from p3sim_jax.eval.edit_adherence import SamMasks

  # Prompts in the prediction: the source object points (copy-source leaves the object there).
  sam = SamMasks(predictor_factory=FakeSam, track_points=lambda item, pred: item.source_points)
  agg = evaluate(
    editbench, str(tmp_path / "o"), Scorer(scorer.lpips, sam), predictor=make_predictor("copy_source"), grid_items=0
  )
  # Discs of radius 2 centred 2.5 px apart (5 px at 64 -> 32): a small, non-zero overlap.
  assert agg["edit_adherence"] is not None and 0.0 < agg["edit_adherence"] < 0.3


def test_p3sim_is_known_to_the_registry_without_importing_the_simulator(monkeypatch):
  # eval sits below the simulator: listing the predictors imports none of it, and importing
  # an entry point registers nothing (docs/design.md §2)
  code = (
    "import sys; from p3sim_jax.eval import predictors as p; names = p.available(); "
    "assert 'p3sim' in names, names; assert not [m for m in sys.modules if m.startswith('p3sim_jax.simulator')]; "
    "import experiments.rollout, experiments.evaluate; assert p.available() == names"
  )
  subprocess.run([sys.executable, "-c", code], check=True, cwd=os.path.dirname(os.path.dirname(__file__)))

  from experiments.configs import rollout as rollout_config
  from p3sim_jax.simulator import build
  from p3sim_jax.simulator.predictor import SimulatorPredictor

  seen = {}

  def fake_build(config, *, make_reference=None):
    seen.update(workdir=config.workdir, make_reference=make_reference)
    return "the simulator", 3

  monkeypatch.setattr(build, "build_simulator", fake_build)
  c = rollout_config.get_config()
  c.predictor.seed = 11
  p = make_predictor("p3sim", config=c, workdir="runs/other", make_reference=len)
  assert isinstance(p, SimulatorPredictor) and p.name == "p3sim" and p.simulator == "the simulator" and p.seed == 11
  assert (
    seen == {"workdir": "runs/other", "make_reference": len} and c.workdir == "runs/tiny"
  )  # the caller's config kept


def test_a_resumed_out_folder_must_hold_the_same_run(editbench, scorer, tmp_path):  # noqa: F811
  out = str(tmp_path / "out")
  evaluate(
    editbench, out, scorer, predictor=make_predictor("copy_source"), run_info={"p3sim": {"a": 1}}, limit=1, grid_items=0
  )
  with pytest.raises(ValueError, match="holds a different run"):
    evaluate(
      editbench, out, scorer, predictor=make_predictor("copy_source"), run_info={"p3sim": {"a": 2}}, grid_items=0
    )


def test_p3sim_run_info_names_every_simulator_setting():
  from ml_collections import ConfigDict

  from experiments.configs import rollout
  from experiments.evaluate import p3sim_run_info

  config = ConfigDict(dict(p3sim_workdir="", p3sim_config="experiments/configs/quickstart.py:rollout"))
  sim_config = rollout.get_config()
  a = p3sim_run_info(config, sim_config)
  json.dumps(a)  # JSON-safe for run.json
  with sim_config.unlocked():
    sim_config.simulator.depth_median_px = 9
  b = p3sim_run_info(config, sim_config)
  assert a != b and a["simulator"]["depth_median_px"] == 0 and b["simulator"]["depth_median_px"] == 9


def test_p3sim_flags_set_their_simulator_fields_and_only_those():
  import dataclasses

  from experiments.configs import evaluate as evaluate_config
  from experiments.evaluate import SIMULATOR_FLAGS, simulator_overrides
  from p3sim_jax.simulator import SimulatorConfig

  config = evaluate_config.get_config()
  assert simulator_overrides(config) == {}  # the defaults keep the rollout config's values
  fields = {f.name for f in dataclasses.fields(SimulatorConfig)}
  assert set(SIMULATOR_FLAGS) <= fields
  config.p3sim_composite_seam = "outside"
  config.p3sim_flow_static_snap = "true"
  config.p3sim_carry_unknown = "false"
  config.p3sim_composite_blend = 2.0
  config.p3sim_depth_median_px = 0
  assert simulator_overrides(config) == dict(
    composite_seam="outside", flow_static_snap=True, carry_unknown=False, composite_blend=2.0, depth_median_px=0
  )
  config.p3sim_flow_static_snap = "yes"
  with pytest.raises(ValueError, match="p3sim_flow_static_snap must be 'true' or 'false'"):
    simulator_overrides(config)
