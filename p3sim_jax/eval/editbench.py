"""3DEditBench items: one HDF5 file per edit.

Keys (README of neuroailab/3DEditBench): `image1`, `image2` (H, W, 3) uint8 source and
ground-truth edited image (square crops, 1024 px); `K` (3, 3); `R` (3, 3), `T` (3,) the
object's rigid motion in the camera frame (OpenCV axes: X_2 = R X_1 + T);
`object_points_image1/2` (N, 2) annotated (x, y) object points; `ground_points_image1`
(3, 2); `point_prompt` (2,); `GT_segment` (H, W) object mask in image1.

Scoring follows the benchmark's harness: images resized to 256 x 256 with scikit-image
(anti-aliased, range preserved, cast to uint8), PSNR / SSIM / LPIPS on those. The camera is
static, so world = camera of image1, both poses are identity and the object's world motion
is [R | T]. Optional depth beside an item: `ITEM.depth.npy` (float32 z-depth of image1).
Predictions live at `<item file stem>.png`.
"""

from __future__ import annotations

import os

import numpy as np

from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.image_io import resize_nearest, scale_intrinsics
from p3sim_jax.eval.items import EvalItem, PredictorInput, validate_item
from p3sim_jax.eval.poses import PoseError, check_se3, se3

EXTENSIONS = (".hdf5", ".h5")
REQUIRED_KEYS = (
  "image1",
  "image2",
  "K",
  "R",
  "T",
  "object_points_image1",
  "object_points_image2",
  "point_prompt",
  "GT_segment",
)
EDITED_LABEL = 1


def benchmark_resize(image: np.ndarray, size: int) -> np.ndarray:
  """The harness's resize: skimage, preserve_range, then astype(uint8) (truncating)."""
  from skimage.transform import resize

  if image.shape[:2] == (size, size):
    return image.astype(np.uint8)
  return resize(image, (size, size), preserve_range=True).astype(np.uint8)


def _points(a: np.ndarray, what: str) -> np.ndarray:
  a = np.asarray(a, np.float64)
  a = a[0] if a.ndim == 3 else a  # the harness accepts a leading singleton axis
  if a.ndim != 2 or a.shape[-1] != 2 or not np.all(np.isfinite(a)):
    raise BenchmarkError(f"{what}: expected finite (N, 2) points, got shape {a.shape}")
  return a


def _scale_points(p: np.ndarray, s: float) -> np.ndarray:
  return (p + 0.5) * s - 0.5  # pixel centres at integers, as for K


class EditBenchBenchmark:
  name = "3deditbench"

  def __init__(self, root: str, size: int = 256):
    if not os.path.isdir(root):
      raise BenchmarkError(f"3DEditBench root {root!r} is not a directory")
    self.root, self.size = root, size
    self._files = {
      os.path.splitext(f)[0]: os.path.join(root, f) for f in sorted(os.listdir(root)) if f.endswith(EXTENSIONS)
    }
    if not self._files:
      raise BenchmarkError(f"no {'/'.join(EXTENSIONS)} files under {root!r}")
    self.listing_errors: dict[str, str] = {}

  def item_names(self) -> list[str]:
    return sorted(self._files)

  def prediction_file(self, name: str) -> str:
    return f"{name}.png"

  def load(self, name: str) -> EvalItem:
    import h5py

    path = self._files[name]
    what = f"item {name!r}"
    try:
      with h5py.File(path, "r") as f:
        missing = [k for k in REQUIRED_KEYS if k not in f]
        if missing:
          raise BenchmarkError(f"{what}: {os.path.basename(path)} lacks keys {missing}")
        d = {k: f[k][()] for k in REQUIRED_KEYS}
        if "ground_points_image1" in f:
          d["ground_points_image1"] = f["ground_points_image1"][()]
    except BenchmarkError:
      raise
    except Exception as e:  # truncated / not HDF5
      raise BenchmarkError(f"{what}: cannot read {path}: {e}") from e

    img1, img2 = np.asarray(d["image1"]), np.asarray(d["image2"])
    if img1.ndim != 3 or img1.shape[-1] != 3 or img2.shape != img1.shape:
      raise BenchmarkError(f"{what}: image1 {img1.shape} / image2 {img2.shape} must be equal (H, W, 3)")
    H, W = img1.shape[:2]
    if H != W:
      raise BenchmarkError(f"{what}: images must be square crops, got {H}x{W}")
    s = self.size / W
    K = scale_intrinsics(np.asarray(d["K"], np.float64).reshape(3, 3), s, s)
    try:
      motion = check_se3(se3(np.asarray(d["R"]).reshape(3, 3), np.asarray(d["T"]).reshape(3)), f"{what}: [R | T]")
    except (PoseError, ValueError) as e:
      raise BenchmarkError(str(e)) from e
    seg_full = np.asarray(d["GT_segment"])
    if seg_full.shape[:2] != (H, W):
      raise BenchmarkError(f"{what}: GT_segment {seg_full.shape} does not match image {H}x{W}")
    seg = np.where(resize_nearest(seg_full.reshape(H, W) > 0, self.size, self.size), EDITED_LABEL, 0).astype(np.int32)

    depth = None
    depth_path = os.path.join(self.root, f"{name}.depth.npy")
    if os.path.exists(depth_path):
      try:
        depth = np.load(depth_path, allow_pickle=False).astype(np.float32)
      except Exception as e:
        raise BenchmarkError(f"{what}: cannot read depth {depth_path}: {e}") from e
      if depth.ndim != 2 or depth.shape[0] * W != depth.shape[1] * H:
        raise BenchmarkError(f"{what}: depth {depth.shape} must be 2-D with the image's aspect")
      depth = resize_nearest(depth, self.size, self.size)[None]

    to01 = lambda im: benchmark_resize(im, self.size).astype(np.float32) / 255.0  # noqa: E731
    prompt = _points(np.asarray(d["point_prompt"]).reshape(1, 2), f"{what}: point_prompt")
    inputs = PredictorInput(
      name=name,
      source_rgb=to01(img1)[None],
      source_poses=np.eye(4)[None],
      K=K,
      target_pose=np.eye(4),
      source_depth=depth,
      source_seg=seg,
      motions={0: np.eye(4), EDITED_LABEL: motion},
      points=_scale_points(prompt, s),
    )
    item = EvalItem(
      inputs=inputs,
      target_rgb=to01(img2),
      prediction_file=self.prediction_file(name),
      edit_labels=(EDITED_LABEL,),
      target_points=_scale_points(_points(d["object_points_image2"], f"{what}: object_points_image2"), s),
      source_points=_scale_points(_points(d["object_points_image1"], f"{what}: object_points_image1"), s),
      meta={"file": os.path.basename(path), "original_size": [H, W]},
    )
    return validate_item(item)
