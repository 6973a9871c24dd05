"""SEVA-style scenes and 3DEditBench items, from tiny fixtures written in each exact layout
(tests/fixtures/eval.py)."""

import os

import h5py
import numpy as np
import pytest
from skimage.transform import resize

from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.editbench import EditBenchBenchmark
from p3sim_jax.eval.seva import SevaBenchmark
from tests.fixtures.eval import POINT, write_editbench_item, write_seva_scene

# ---------------------------------------------------------------------------------------- SEVA


def test_seva_items_splits_and_layout(tmp_path):
  write_seva_scene(str(tmp_path), "sceneA")
  bench = SevaBenchmark(str(tmp_path), views=1, size=32)
  assert bench.item_names() == ["sceneA/frame_001.png", "sceneA/frame_002.png"]
  assert bench.prediction_file("sceneA/frame_002.png") == "sceneA/frame_002.png"
  item = bench.load("sceneA/frame_002.png")
  assert item.inputs.source_rgb.shape == (1, 32, 32, 3) and item.target_rgb.shape == (32, 32, 3)
  assert item.inputs.source_depth.shape == (1, 32, 32)
  # Sorted order: train id 0 is frame_000 (tx = 0), test id 2 is frame_002 (tx = -0.1).
  np.testing.assert_allclose(item.inputs.source_poses[0][:3, 3], [0, 0, 0], atol=1e-12)
  np.testing.assert_allclose(item.inputs.target_pose[:3, 3], [-0.1, 0, 0], atol=1e-12)
  np.testing.assert_allclose(item.inputs.target_pose[:3, :3], np.diag([1.0, -1.0, -1.0]))


def test_seva_projection_matches_processed_images(tmp_path):
  """The blob drawn by hand in GL terms sits where K' and the converted pose project it."""
  write_seva_scene(str(tmp_path), "sceneA")
  item = SevaBenchmark(str(tmp_path), size=32).load("sceneA/frame_001.png")
  for img, T in ((item.inputs.source_rgb[0], item.inputs.source_poses[0]), (item.target_rgb, item.inputs.target_pose)):
    Xc = np.linalg.inv(T) @ np.append(POINT, 1.0)
    u, v = (item.inputs.K @ (Xc[:3] / Xc[2]))[:2]
    w = np.clip(img[..., 0], 0, None)
    yy, xx = np.mgrid[0:32, 0:32]
    assert ((w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()) == pytest.approx((u, v), abs=0.15)


def test_seva_reports_broken_scenes_by_name(tmp_path):
  write_seva_scene(str(tmp_path), "good")
  bad = write_seva_scene(str(tmp_path), "nosplit")
  os.remove(os.path.join(bad, "train_test_split_1.json"))
  bench = SevaBenchmark(str(tmp_path), size=32)
  assert [n.split("/")[0] for n in bench.item_names()] == ["good", "good"]
  assert "nosplit" in bench.listing_errors and "train_test_split_1.json" in bench.listing_errors["nosplit"]
  os.remove(os.path.join(str(tmp_path), "good", "images", "frame_001.png"))
  with pytest.raises(Exception, match="frame_001.png"):
    bench.load("good/frame_001.png")


def test_seva_multi_view_split(tmp_path):
  write_seva_scene(str(tmp_path), "s", txs=(0.0, 0.05, 0.1, -0.1), train=(0, 1, 3), test=(2,))
  item = SevaBenchmark(str(tmp_path), views=3, size=32).load("s/frame_002.png")
  np.testing.assert_allclose(item.inputs.source_poses[:, 0, 3], [0.0, 0.05, -0.1], atol=1e-12)


# --------------------------------------------------------------------------------- 3DEditBench


def test_editbench_item(tmp_path):
  write_editbench_item(str(tmp_path), "item_a", depth=True)
  bench = EditBenchBenchmark(str(tmp_path), size=32)
  assert bench.item_names() == ["item_a"] and bench.prediction_file("item_a") == "item_a.png"
  item = bench.load("item_a")
  with h5py.File(os.path.join(str(tmp_path), "item_a.hdf5")) as f:
    img2, R, T = f["image2"][()], f["R"][()], f["T"][()]
  # The harness: skimage resize, preserve_range, astype(uint8).
  want = resize(img2, (32, 32), preserve_range=True).astype(np.uint8).astype(np.float32) / 255
  np.testing.assert_array_equal(item.target_rgb, want)
  np.testing.assert_allclose(item.inputs.motions[1][:3, :3], R)
  np.testing.assert_allclose(item.inputs.motions[1][:3, 3], T)
  np.testing.assert_allclose(item.inputs.K[0], [30.0, 0, 15.5])  # (31.5 + 0.5) / 2 - 0.5
  np.testing.assert_allclose(item.source_points[0], [12.75, 15.75])  # (26 + .5) / 2 - .5
  assert (
    item.edit_labels == (1,) and item.inputs.source_seg.sum() == item.inputs.source_seg[item.inputs.source_seg > 0].size
  )
  assert item.inputs.source_depth.shape == (1, 32, 32)
  np.testing.assert_array_equal(item.inputs.target_pose, np.eye(4))


def test_editbench_corrupt_and_incomplete_items_are_named(tmp_path):
  write_editbench_item(str(tmp_path), "ok")
  (tmp_path / "garbage.hdf5").write_bytes(b"not an hdf5 file")
  with h5py.File(tmp_path / "nokeys.hdf5", "w") as f:
    f["image1"] = np.zeros((8, 8, 3), np.uint8)
  bench = EditBenchBenchmark(str(tmp_path), size=32)
  assert bench.item_names() == ["garbage", "nokeys", "ok"]
  with pytest.raises(BenchmarkError, match="'garbage'"):
    bench.load("garbage")
  with pytest.raises(BenchmarkError, match="lacks keys.*image2"):
    bench.load("nokeys")
