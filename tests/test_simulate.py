"""experiments.simulate end to end on every task with a tiny random Psi (64 px, reference
codecs): the files each task promises, the JSON figures, determinism, and bad input."""

import json
import os

import numpy as np
import pytest
from ml_collections import ConfigDict

from experiments import simulate
from tests.fixtures import tiny_sim

pytestmark = pytest.mark.slow  # end to end: an entry point, a training loop or a subprocess

SIZE = tiny_sim.SIZE


def _config(task, tmp, **kw) -> ConfigDict:
  c = tiny_sim.simulate_config(task, str(tmp / task))
  for k, v in kw.items():
    c[k] = v
  return c


@pytest.fixture(scope="module")
def simulator():
  return tiny_sim.tiny_simulator()


@pytest.fixture()
def patched(monkeypatch, simulator):
  from p3sim_jax.simulator import build

  monkeypatch.setattr(build, "build_simulator", lambda config, **kw: (simulator, 0))
  return simulator


@pytest.mark.parametrize("task", simulate.TASKS)
def test_every_task_writes_its_outputs(task, patched, tmp_path):
  summary = simulate.run_task(_config(task, tmp_path), str(tmp_path / task))
  out = tmp_path / task
  assert os.path.isfile(out / "strip.png") and os.path.isfile(out / "rollout.gif")
  result = json.load(open(out / "result.json"))
  assert result["task"] == task and result["clip_seed"] == simulate.task_seed(task, 0)
  assert summary["files"]["strip"].endswith("strip.png")
  rec = result["record"]
  if task in ("collision", "agents", "deformable"):
    s = rec["scores"]
    assert len(s["psnr"]) == 1 and len(s["iou"]) == 1 and s["undriven_labels"]
    assert rec["evidence"]["flow_query"] > 0  # the undriven motion is an output
    if task == "deformable":
      assert rec["points"] is not None and len(rec["points"][0]) == 5  # the grasp point prompt
  if task == "scene":
    assert os.path.isfile(rec["meshes"]["scene_map"]) and rec["scene_map_vertices"] > 100
  if task == "object":
    assert os.path.isfile(rec["meshes"][f"object_{rec['label']}"])
  if task == "amodal":
    assert rec["removed_pixels"] > 0 and len(rec["psnr_behind"]) == 1 and np.isfinite(rec["psnr_behind"][0])
  if task in ("nvs", "rigid", "joint"):
    assert len(rec["steps"]) == 1 and len(rec["steps"][0]["psnr"]) == 1


def test_same_seed_same_result(patched, tmp_path):
  a = simulate.run_task(_config("agents", tmp_path / "a"), str(tmp_path / "a"))
  b = simulate.run_task(_config("agents", tmp_path / "b"), str(tmp_path / "b"))
  ra = json.load(open(tmp_path / "a" / "result.json"))["record"]["scores"]
  rb = json.load(open(tmp_path / "b" / "result.json"))["record"]["scores"]
  assert ra == rb and a["clip"] == b["clip"]


def test_undriven_scores_best_of_s_and_spread():
  from p3sim_jax.eval.partial_scores import undriven_scores

  src = np.zeros((8, 8), np.int32)
  src[1:3, 1:3] = 2  # object 2 (undriven) starts here, object 1 (driven) elsewhere
  src[5:7, 5:7] = 1
  tgt = np.zeros_like(src)
  tgt[1:3, 3:5] = 2  # it really moved two columns right
  pred = np.zeros((2, 8, 8), np.int32)
  pred[0, 1:3, 1:3] = 2  # sample 0 leaves it in place (IoU 0)
  pred[1, 1:3, 3:5] = 2  # sample 1 gets it right (IoU 1)
  rgb = np.zeros((8, 8, 3))
  s = undriven_scores(np.zeros((2, 8, 8, 3)), np.ones((2, 8, 8)), pred, rgb, np.ones((8, 8)), tgt, src, [1, 2, 0])
  assert s["undriven_labels"] == [1, 2]  # 0 (background) is never scored
  assert s["iou_per_label"]["2"] == [0.0, 1.0]
  assert s["best_of_samples"]["sample"] == 1
  assert s["centroid_spread_px"] == pytest.approx(np.std([1.5, 3.5]), abs=1e-9)  # x centroids 1.5 and 3.5
  assert s["region_pixels"] == 12 and s["depth_abs_rel"] == [0.0, 0.0]


def test_user_input_and_its_errors(patched, tmp_path):
  from PIL import Image

  from data_pipeline.synthetic import SyntheticConfig, generate_clip

  clip = generate_clip(1, SyntheticConfig(size=SIZE, frames=2))
  Image.fromarray((clip.rgb[0] * 255).astype(np.uint8)).save(tmp_path / "rgb.png")
  np.save(tmp_path / "depth.npy", clip.depth[0])
  np.save(tmp_path / "seg.npy", clip.seg[0])
  label = int(np.bincount(clip.seg[0].ravel())[1:].argmax() + 1)
  rows, cols = np.nonzero(clip.seg[0] == label)

  def cfg(**inp):
    c = _config("deformable", tmp_path)
    c.input.rgb, c.input.depth, c.input.seg = (
      str(tmp_path / "rgb.png"),
      str(tmp_path / "depth.npy"),
      str(tmp_path / "seg.npy"),
    )
    for k, v in inp.items():
      c.input[k] = v
    return c

  point = json.dumps([[int(cols[0]), int(rows[0]), 0.0, 0.0, 0.2]])
  summary = simulate.run_task(cfg(points=point, deformable=str(label)), str(tmp_path / "user"))
  assert summary["clip"] == "input" and os.path.isfile(tmp_path / "user" / "strip.png")
  with pytest.raises(ValueError, match="outside"):
    simulate.run_task(cfg(points=json.dumps([[SIZE + 5, 3, 0, 0, 0.1]])), str(tmp_path / "x"))
  with pytest.raises(ValueError, match="not in the source labels"):
    simulate.run_task(cfg(known=json.dumps({"42": np.eye(4).ravel().tolist()})), str(tmp_path / "x"))
  with pytest.raises(ValueError, match="deformable"):
    simulate.run_task(
      cfg(known=json.dumps({str(label): np.eye(4).ravel().tolist()}), deformable=str(label)), str(tmp_path / "x")
    )
  with pytest.raises(ValueError, match="no such file"):
    simulate.run_task(cfg(depth=str(tmp_path / "missing.npy")), str(tmp_path / "x"))
  with pytest.raises(ValueError, match="task must be one of"):
    simulate.run_task(_config("explode", tmp_path), str(tmp_path / "x"))
