"""SEVA-style scenes and 3DEditBench items, from tiny fixtures written in each exact layout.

The writers here are also used by test_eval_runner.py.
"""

import json
import os

import h5py
import numpy as np
import pytest
from PIL import Image
from skimage.transform import resize

from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.editbench import EditBenchBenchmark
from p3sim_jax.eval.seva import SevaBenchmark

SEVA_H, SEVA_W, SEVA_F = 40, 60, 50.0
POINT = np.array([0.25, -0.15, -2.0])  # world point (GL world), 2 in front of the cameras


def _gl_pose(tx: float) -> np.ndarray:
  """GL camera-to-world: identity rotation (looking down -Z), moved by tx along X."""
  T = np.eye(4)
  T[0, 3] = tx
  return T


def _blob_image(tx: float) -> np.ndarray:
  """A Gaussian blob where POINT projects, computed by hand in GL terms: x right, y up."""
  x, y, z = POINT[0] - tx, POINT[1], -POINT[2]
  # transforms.json puts cx, cy at the image centre measured from the top-left *corner*.
  u = SEVA_F * x / z + SEVA_W / 2
  v = -SEVA_F * y / z + SEVA_H / 2
  yy, xx = np.mgrid[0:SEVA_H, 0:SEVA_W] + 0.5  # pixel centres in corner coordinates
  g = np.exp(-((xx - u) ** 2 + (yy - v) ** 2) / (2 * 2.5**2))
  return np.stack([g, 0.5 * g, np.full_like(g, 0.2)], -1)


def write_seva_scene(root: str, name: str, txs=(0.0, 0.1, -0.1), train=(0,), test=(1, 2), depth=True) -> str:
  d = os.path.join(root, name)
  os.makedirs(os.path.join(d, "images"), exist_ok=True)
  frames = []
  for i, tx in enumerate(txs):
    fp = f"images/frame_{i:03d}.png"
    Image.fromarray(np.round(_blob_image(tx) * 255).astype(np.uint8)).save(os.path.join(d, fp))
    fr = {"file_path": fp, "transform_matrix": _gl_pose(tx).tolist()}
    if depth:
      os.makedirs(os.path.join(d, "depth"), exist_ok=True)
      np.save(os.path.join(d, f"depth/frame_{i:03d}.npy"), np.full((SEVA_H, SEVA_W), 2.0, np.float32))
      fr["depth_file_path"] = f"depth/frame_{i:03d}.npy"
    frames.append(fr)
  meta = {
    "fl_x": SEVA_F,
    "fl_y": SEVA_F,
    "cx": SEVA_W / 2,
    "cy": SEVA_H / 2,
    "w": SEVA_W,
    "h": SEVA_H,
    "frames": frames[::-1],
  }  # not in file_path order: the loader must sort
  with open(os.path.join(d, "transforms.json"), "w") as f:
    json.dump(meta, f)
  with open(os.path.join(d, f"train_test_split_{len(train)}.json"), "w") as f:
    json.dump({"train_ids": list(train), "test_ids": list(test)}, f)
  return d


EB = 64  # fixture resolution (the real benchmark is 1024); evaluated at 32 in tests


def write_editbench_item(root: str, name: str, seed: int = 0, depth: bool = False) -> str:
  r = np.random.RandomState(seed)
  yy, xx = np.mgrid[0:EB, 0:EB]
  img1 = np.stack([xx * 4 % 256, yy * 4 % 256, np.full_like(xx, 80)], -1).astype(np.uint8)
  seg = (np.abs(xx - 30) < 8) & (np.abs(yy - 34) < 6)
  img1[seg] = [250, 30, 30]
  img2 = img1.copy()
  img2[seg] = img1[~seg][: seg.sum()]
  img2[np.roll(seg, 5, axis=1)] = [250, 30, 30]
  a = 0.2
  R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
  pts1 = np.array([[26.0, 32.0], [34.0, 36.0], [30.0, 34.0]])
  with h5py.File(os.path.join(root, f"{name}.hdf5"), "w") as f:
    f["image1"], f["image2"] = img1, img2
    f["K"] = np.array([[60.0, 0, 31.5], [0, 60.0, 31.5], [0, 0, 1]])
    f["R"], f["T"] = R, np.array([0.1, 0.0, 0.02])
    f["object_points_image1"] = pts1[None]  # the harness also accepts (1, N, 2)
    f["object_points_image2"] = pts1 + [5.0, 0.0]
    f["ground_points_image1"] = r.uniform(0, EB, (3, 2))
    f["point_prompt"] = np.array([30.0, 34.0])
    f["GT_segment"] = seg
  if depth:
    np.save(os.path.join(root, f"{name}.depth.npy"), np.full((EB, EB), 1.5, np.float32))
  return os.path.join(root, f"{name}.hdf5")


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
