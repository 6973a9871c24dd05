"""SEVA scenes without depth files: monocular depth scaled to the poses (NVS scale alignment)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from p3sim_jax.eval.seva import SevaBenchmark
from tests.fixtures.convert import GL_FLIP, K_SRC, camera_poses, render, to_png

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
cv2 = pytest.importorskip("cv2")
SCALE_K = np.array([[2.0], [2.0], [1.0]])
H, W, SIZE = 96, 144, 64
TRAIN = 2


def write_scene(root: str, name: str = "scene_a") -> str:
  d = os.path.join(root, name)
  frames = []
  for i, T in enumerate(camera_poses(5)):
    fp = f"images/frame_{i:03d}.png"
    to_png(os.path.join(d, fp), render(T, K_SRC * SCALE_K, H, W)[0])
    frames.append({"file_path": fp, "transform_matrix": (T @ GL_FLIP).tolist()})
  K = K_SRC * SCALE_K
  meta = {"fl_x": K[0, 0], "fl_y": K[1, 1], "cx": K[0, 2] + 0.5, "cy": K[1, 2] + 0.5, "w": W, "h": H, "frames": frames}
  with open(os.path.join(d, "transforms.json"), "w") as f:
    json.dump(meta, f)
  with open(os.path.join(d, "train_test_split_1.json"), "w") as f:
    json.dump({"train_ids": [TRAIN], "test_ids": [0, 4]}, f)
  return d


class ShapeOnlyDepth:
  """Knows the scene's shape (renders it), not its unit: depth / 3, like a relative estimator."""

  name, kind = "shape_only", "relative"

  def __init__(self, K):
    self.K = K

  def __call__(self, rgb):
    z = render(camera_poses(5)[TRAIN], self.K, rgb.shape[1], rgb.shape[2])[1]
    return np.stack([z / 3.0] * len(rgb)).astype(np.float32)


def test_estimated_depth_is_scaled_to_the_scene(tmp_path):
  from data_pipeline.estimators.flow import DISFlow
  from data_pipeline.estimators.nvs_depth import EstimatedSourceDepth

  write_scene(str(tmp_path))
  plain = SevaBenchmark(str(tmp_path), size=SIZE)
  item = plain.load(plain.item_names()[0])
  assert item.inputs.source_depth is None  # no depth files
  K = item.inputs.K
  bench = SevaBenchmark(str(tmp_path), size=SIZE, source_depth=EstimatedSourceDepth(ShapeOnlyDepth(K), DISFlow()))
  names = bench.item_names()
  item = bench.load(names[0])
  truth = render(camera_poses(5)[TRAIN], K, SIZE, SIZE)[1]
  meta = item.meta["source_depth"]
  assert meta["scale"] == pytest.approx(3.0, rel=0.03) and meta["scale_frames"] == {TRAIN: [1, 3]}
  assert np.abs(item.inputs.source_depth[0] - truth).mean() / truth.mean() < 0.03
  assert bench.load(names[1]).meta["source_depth"] is meta  # once per scene
  # without it, a predictor that needs depth fails on every item, by name
  from p3sim_jax.eval.predictors import make_predictor
  from p3sim_jax.eval.runner import evaluate
  from p3sim_jax.eval.scoring import Scorer

  scorer = Scorer()
  agg = evaluate(plain, str(tmp_path / "a"), scorer, predictor=make_predictor("warp_filled"), grid_items=0)
  assert agg["failed"] == 2 and agg["items"] == 0
  agg = evaluate(bench, str(tmp_path / "b"), scorer, predictor=make_predictor("warp_filled"), grid_items=0)
  assert agg["failed"] == 0 and agg["items"] == 2 and agg["psnr"] > 20


@pytest.mark.slow
def test_cli_seva_without_depth_files_through_the_estimator_path(tmp_path):
  pytest.importorskip("torch")
  transformers = pytest.importorskip("transformers")
  from tests.fixtures.estimators import save_tiny_depth_anything

  write_scene(str(tmp_path / "seva"))
  save_tiny_depth_anything(str(tmp_path / "da"), transformers, "metric")
  base = [sys.executable, "-m", "experiments.evaluate", "--benchmark", "seva", "--data", str(tmp_path / "seva")]
  base += ["--predictor", "warp_filled", "--config.seva_size=64"]
  cmd = base + ["--out", str(tmp_path / "run"), "--config.depth_source=estimator"]
  cmd += [f"--config.depth_estimator=depth_anything:{tmp_path / 'da'}"]
  p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
  assert p.returncode == 0, p.stderr[-3000:]
  agg = json.loads(p.stdout.strip().splitlines()[-1])
  # warp_filled needs source depth: every item got one
  assert agg["items"] == 2 and agg["failed"] == 0 and agg["depth_source"] == "estimator"
