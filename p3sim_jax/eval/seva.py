"""SEVA / ReconFusion-style scenes (RE10K, LLFF, DTU in the paper's Table 1).

A scene folder holds `transforms.json` -- intrinsics `fl_x, fl_y, cx, cy, w, h` (top level,
or per frame as nerfstudio allows) and `frames`, each with `file_path` and
`transform_matrix` (camera-to-world, OpenGL axes), optionally `depth_file_path` (float32
z-depth `.npy`) -- and split files `train_test_split_N.json` with `train_ids` / `test_ids`,
indices into the frames sorted by `file_path`. N is the number of input views (1 = the
single-view setting).

Each test frame of each scene is one item; its sources are the scene's train frames. Images
are resized so the short side is `size` (576 in SEVA) and centre-cropped to size x size, K
adjusted alike. Predictions live at `<scene folder name>/<test image file name>`.

Source depth comes from the `depth_file_path`s, or, with `source_depth` (a callable
`(scene, source_ids, sources, size) -> ((V, H, W) depth, meta)`, e.g.
`data_pipeline.estimators.nvs_depth.EstimatedSourceDepth`), from an estimator scaled to the
scene's poses; its meta lands in the item's meta under "source_depth".
"""

from __future__ import annotations

import json
import os

import numpy as np

from p3sim_jax.eval.benchmark import BenchmarkError
from p3sim_jax.eval.image_io import read_rgb, resize_short_side_and_center_crop
from p3sim_jax.eval.items import EvalItem, PredictorInput, validate_item
from p3sim_jax.eval.poses import PoseError, opengl_to_opencv

TRANSFORMS = "transforms.json"


def split_file(views: int) -> str:
  return f"train_test_split_{views}.json"


def _intrinsics(meta: dict, frame: dict, scene: str) -> tuple[np.ndarray, int, int]:
  get = lambda k: frame.get(k, meta.get(k))  # noqa: E731  per-frame values override
  missing = [k for k in ("fl_x", "fl_y", "cx", "cy", "w", "h") if get(k) is None]
  if missing:
    raise BenchmarkError(f"scene {scene!r}: {TRANSFORMS} lacks intrinsics {missing} (frame {frame.get('file_path')!r})")
  K = np.array([[get("fl_x"), 0.0, get("cx")], [0.0, get("fl_y"), get("cy")], [0.0, 0.0, 1.0]], np.float64)
  # transforms.json (nerfstudio / instant-ngp) measures cx, cy from the image's top-left
  # *corner*; the project puts pixel centres at integers, so shift by half a pixel.
  K[0, 2] -= 0.5
  K[1, 2] -= 0.5
  return K, int(get("w")), int(get("h"))


class SevaScene:
  """One scene folder, parsed (frames sorted by file_path, poses in project convention)."""

  def __init__(self, path: str, name: str):
    self.path, self.name = path, name
    try:
      with open(os.path.join(path, TRANSFORMS)) as f:
        self.meta = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
      raise BenchmarkError(f"scene {name!r}: cannot read {TRANSFORMS}: {e}") from e
    frames = self.meta.get("frames")
    if not isinstance(frames, list) or not frames:
      raise BenchmarkError(f"scene {name!r}: {TRANSFORMS} has no 'frames' list")
    for i, fr in enumerate(frames):
      if "file_path" not in fr or "transform_matrix" not in fr:
        raise BenchmarkError(f"scene {name!r}: frame {i} lacks 'file_path' or 'transform_matrix'")
    self.frames = sorted(frames, key=lambda fr: fr["file_path"])

  def split(self, views: int) -> tuple[list[int], list[int]]:
    p = os.path.join(self.path, split_file(views))
    try:
      with open(p) as f:
        s = json.load(f)
      train, test = [int(i) for i in s["train_ids"]], [int(i) for i in s["test_ids"]]
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
      raise BenchmarkError(f"scene {self.name!r}: cannot read split {split_file(views)}: {e}") from e
    bad = [i for i in train + test if not 0 <= i < len(self.frames)]
    if bad:
      raise BenchmarkError(f"scene {self.name!r}: split ids {bad} out of range (0..{len(self.frames) - 1})")
    if len(train) != views:
      raise BenchmarkError(f"scene {self.name!r}: {split_file(views)} has {len(train)} train ids, expected {views}")
    return train, test

  def image_file(self, i: int) -> str:
    p = os.path.join(self.path, self.frames[i]["file_path"])
    return p if os.path.splitext(p)[1] else p + ".png"  # NeRF-synthetic style omits it

  def load_frame(self, i: int, size: int):
    """(rgb, K, T_wc, depth | None) of sorted frame i after resize + centre crop."""
    fr = self.frames[i]
    what = f"scene {self.name!r}, frame {fr['file_path']!r}"
    rgb = read_rgb(self.image_file(i))
    K, w, h = _intrinsics(self.meta, fr, self.name)
    if rgb.shape[:2] != (h, w):
      # Images stored at another resolution than the intrinsics (e.g. a downsampled
      # folder): rescale K to the file, as if the intrinsics had been written for it.
      from p3sim_jax.eval.image_io import scale_intrinsics

      K = scale_intrinsics(K, rgb.shape[1] / w, rgb.shape[0] / h)
    try:
      T = opengl_to_opencv(np.asarray(fr["transform_matrix"], np.float64), what)
    except (PoseError, ValueError) as e:
      raise BenchmarkError(str(e)) from e
    depth = None
    if fr.get("depth_file_path"):
      dp = os.path.join(self.path, fr["depth_file_path"])
      try:
        depth = np.load(dp, allow_pickle=False).astype(np.float32)
      except Exception as e:
        raise BenchmarkError(f"{what}: cannot read depth {dp}: {e}") from e
      if depth.ndim == 3 and depth.shape[-1] == 1:
        depth = depth[..., 0]
      if depth.shape != rgb.shape[:2]:
        raise BenchmarkError(f"{what}: depth {depth.shape} does not match image {rgb.shape[:2]}")
    rgb, K, depth = resize_short_side_and_center_crop(rgb, K, size, depth)
    return rgb, K, T, depth


class SevaBenchmark:
  """All scenes under `root` (any folder holding transforms.json, at any depth)."""

  name = "seva"

  def __init__(self, root: str, views: int = 1, size: int = 576, source_depth=None):
    if not os.path.isdir(root):
      raise BenchmarkError(f"SEVA benchmark root {root!r} is not a directory")
    self.root, self.views, self.size, self.source_depth = root, views, size, source_depth
    self._scenes: dict[str, str] = {}
    for d, _, files in sorted(os.walk(root)):
      if TRANSFORMS in files:
        rel = os.path.relpath(d, root)
        self._scenes[os.path.basename(os.path.abspath(d)) if rel == "." else rel] = d
    if not self._scenes:
      raise BenchmarkError(f"no {TRANSFORMS} found under {root!r}")
    self._names: list[str] = []
    self._index: dict[str, tuple[str, int]] = {}
    self.listing_errors: dict[str, str] = {}
    for scene in sorted(self._scenes):
      try:
        s = SevaScene(self._scenes[scene], scene)
        _, test = s.split(views)
      except BenchmarkError as e:  # the whole scene is unusable: report it by name
        self.listing_errors[scene] = str(e)
        continue
      for t in test:
        name = f"{scene}/{os.path.basename(s.image_file(t))}"
        self._names.append(name)
        self._index[name] = (scene, t)

  def item_names(self) -> list[str]:
    return list(self._names)

  def prediction_file(self, name: str) -> str:
    return name  # <scene folder name>/<test image file name>

  def load(self, name: str) -> EvalItem:
    scene_name, t = self._index[name]
    scene = SevaScene(self._scenes[scene_name], scene_name)
    train, _ = scene.split(self.views)
    srcs = [scene.load_frame(i, self.size) for i in train]
    tgt_rgb, K_t, T_t, _ = scene.load_frame(t, self.size)
    depths = [s[3] for s in srcs]
    depth_meta = None
    if self.source_depth is not None:
      try:
        est, depth_meta = self.source_depth(scene, train, srcs, self.size)
      except ValueError as e:  # e.g. no covisible pixel to fix the scale: report the item
        raise BenchmarkError(f"item {name!r}: estimated source depth: {e}") from e
      depths = list(est)
    inputs = PredictorInput(
      name=name,
      source_rgb=np.stack([s[0] for s in srcs]),
      source_poses=np.stack([s[2] for s in srcs]),
      K=srcs[0][1],
      target_pose=T_t,
      source_depth=np.stack(depths) if all(d is not None for d in depths) else None,
    )
    if not all(np.allclose(s[1], K_t, rtol=1e-6, atol=1e-6) for s in srcs):
      # The predictor interface shares one K; scenes with per-frame intrinsics that
      # differ are reported instead of silently mis-projected.
      raise BenchmarkError(f"item {name!r}: source and target intrinsics differ after cropping")
    return validate_item(
      EvalItem(
        inputs=inputs,
        target_rgb=tgt_rgb,
        prediction_file=name,
        meta={
          "scene": scene_name,
          "test_index": t,
          "train_ids": train,
          # scenes under DATASET/SCENE folders group by DATASET
          "group": scene_name.split(os.sep)[0] if os.sep in scene_name else None,
          **({"source_depth": depth_meta} if depth_meta is not None else {}),
        },
      )
    )
