"""CO3D v2: per-category frame annotations, images, depth maps with their scale, masks.

Layout (the public release):

    SRC/<category>/frame_annotations.jgz     gzipped JSON list, one record per frame:
        {sequence_name, frame_number, frame_timestamp,
         image: {path, size: [H, W]},
         depth: {path, scale_adjustment, mask_path},
         mask: {path, mass},
         viewpoint: {R, T, focal_length, principal_point, intrinsics_format}}
    SRC/<category>/<sequence>/images/frameNNNNNN.jpg
    SRC/<category>/<sequence>/depths/frameNNNNNN.jpg.geometric.png   16-bit PNG holding float16 bits
    SRC/<category>/<sequence>/depth_masks/frameNNNNNN.png, masks/frameNNNNNN.png
(paths in the annotations are relative to SRC).

Cameras are PyTorch3D's: a world point X maps to camera coordinates X @ R + T (row vectors),
axes +X left, +Y up, +Z forward; focal length and principal point in NDC, scaled by
min(H, W) / 2 ("ndc_isotropic") or by (W / 2, H / 2) ("ndc_norm_image_bounds"). As in
PyTorch3D's `opencv_from_cameras_projection`: R_cv = diag(-1, -1, 1) R^T, t_cv = diag(-1, -1, 1) T
(camera-from-world, OpenCV), principal point px = W / 2 - p_ndc * scale (no half-pixel shift).
Depth = float16 value * scale_adjustment, zeroed outside the depth mask; the object mask
(> 0.5) becomes segmentation label 1 (the object is static: no object poses).

The annotations of one category are read whole (the release's format is one JSON array);
images and depth are read frame by frame as the windows need them.
"""

from __future__ import annotations

import gzip
import json
import os
from collections import defaultdict
from collections.abc import Iterator

import numpy as np
from PIL import Image

from data_pipeline.convert.frames import ConvertError, LazyFrame, RawFrame, SourceSequence, check_pose, read_image

ANNOTATIONS = "frame_annotations.jgz"
_FLIP_XY = np.diag([-1.0, -1.0, 1.0])


def read_annotations(path: str) -> list[dict]:
  try:
    with gzip.open(path, "rt") as f:
      data = json.load(f)
  except (OSError, EOFError, json.JSONDecodeError, UnicodeDecodeError) as e:
    raise ConvertError(f"{path}: cannot read frame annotations: {e}") from e
  if not isinstance(data, list):
    raise ConvertError(f"{path}: expected a JSON list of frame annotations")
  return data


def camera(viewpoint: dict, hw: tuple[int, int], what: str) -> tuple[np.ndarray, np.ndarray]:
  """(K (3, 3) pixels, world-from-camera (4, 4) OpenCV) of a CO3D viewpoint for an H x W image."""
  try:
    R = np.asarray(viewpoint["R"], np.float64).reshape(3, 3)
    T = np.asarray(viewpoint["T"], np.float64).reshape(3)
    f = np.asarray(viewpoint["focal_length"], np.float64).reshape(2)
    p = np.asarray(viewpoint["principal_point"], np.float64).reshape(2)
    fmt = viewpoint.get("intrinsics_format", "ndc_norm_image_bounds").lower()
  except (KeyError, TypeError, ValueError) as e:
    raise ConvertError(f"{what}: viewpoint needs R (3x3), T (3), focal_length (2), principal_point (2): {e}") from e
  if not all(np.all(np.isfinite(a)) for a in (R, T, f, p)):
    raise ConvertError(f"{what}: viewpoint has non-finite values (NaN or inf)")
  half = np.array([hw[1], hw[0]], np.float64) / 2.0  # (W/2, H/2)
  if fmt == "ndc_isotropic":
    scale = np.full(2, half.min())
  elif fmt == "ndc_norm_image_bounds":
    scale = half
  else:
    raise ConvertError(f"{what}: unknown intrinsics_format {fmt!r}")
  fx, fy = f * scale
  cx, cy = half - p * scale
  cam_from_world = np.eye(4)
  cam_from_world[:3, :3] = _FLIP_XY @ R.T
  cam_from_world[:3, 3] = _FLIP_XY @ T
  check_pose(cam_from_world, f"{what}: camera-from-world")
  K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
  return K, np.linalg.inv(cam_from_world)


def read_depth(path: str, scale: float, hw: tuple[int, int]) -> np.ndarray:
  try:
    with Image.open(path) as im:
      raw = np.array(im, dtype=np.uint16)
  except Exception as e:
    raise ConvertError(f"{path}: cannot read depth map: {e}") from e
  depth = raw.view(np.float16).astype(np.float32) * np.float32(scale)
  if depth.shape != tuple(hw):
    raise ConvertError(f"{path}: depth map is {depth.shape[1]}x{depth.shape[0]}, the image is {hw[1]}x{hw[0]}")
  return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def read_mask(path: str, hw: tuple[int, int]) -> np.ndarray:
  try:
    with Image.open(path) as im:
      m = np.asarray(im.convert("L"), np.float32) / 255.0
  except Exception as e:
    raise ConvertError(f"{path}: cannot read mask: {e}") from e
  if m.shape != tuple(hw):
    raise ConvertError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, the image is {hw[1]}x{hw[0]}")
  return m > 0.5


def _load(root: str, rec: dict, what: str) -> RawFrame:
  img_path = os.path.join(root, rec["image"]["path"])
  rgb = read_image(img_path)
  hw = rgb.shape[:2]
  want = tuple(rec["image"].get("size", hw))
  if tuple(want) != hw:
    raise ConvertError(f"{img_path}: image is {hw[1]}x{hw[0]}, its annotation says {want[1]}x{want[0]}")
  K, pose = camera(rec.get("viewpoint") or {}, hw, what)
  depth = mask = None
  d = rec.get("depth")
  if d and d.get("path"):
    depth = read_depth(os.path.join(root, d["path"]), float(d.get("scale_adjustment", 1.0)), hw)
    if d.get("mask_path"):
      depth = np.where(read_mask(os.path.join(root, d["mask_path"]), hw), depth, 0.0).astype(np.float32)
  m = rec.get("mask")
  if m and m.get("path"):
    mask = read_mask(os.path.join(root, m["path"]), hw)
  return RawFrame(rgb=rgb, K=K, pose=pose, depth=depth, mask=mask, source=img_path)


def _frames(root: str, ann_path: str, records: list[tuple[int, dict]]) -> Iterator[LazyFrame]:
  for i, (k, rec) in enumerate(records):
    what = f"{ann_path}: record {k} (frame {rec.get('frame_number')})"
    if "image" not in rec or "path" not in rec.get("image", {}):
      raise ConvertError(f"{what}: no image path")
    yield LazyFrame(
      index=i,
      load=lambda rec=rec, what=what: _load(root, rec, what),
      info={"frame_number": rec.get("frame_number"), "timestamp_s": rec.get("frame_timestamp")},
    )


def sequences(src: str) -> Iterator[SourceSequence]:
  """Every sequence of every category under SRC (or SRC itself, a category), sorted."""
  if os.path.isfile(os.path.join(src, ANNOTATIONS)):
    root, cats = os.path.dirname(os.path.abspath(src)), [os.path.basename(os.path.abspath(src))]
  else:
    root = src
    cats = (
      sorted(c for c in os.listdir(src) if os.path.isfile(os.path.join(src, c, ANNOTATIONS)))
      if os.path.isdir(src)
      else []
    )
  if not cats:
    raise ConvertError(f"{src}: no CO3D category (<category>/{ANNOTATIONS})")
  for cat in cats:
    ann_path = os.path.join(root, cat, ANNOTATIONS)
    by_seq: dict[str, list[tuple[int, dict]]] = defaultdict(list)
    for k, rec in enumerate(read_annotations(ann_path)):
      if not isinstance(rec, dict) or "sequence_name" not in rec or "frame_number" not in rec:
        raise ConvertError(f"{ann_path}: record {k} lacks sequence_name / frame_number")
      by_seq[str(rec["sequence_name"])].append((k, rec))
    for seq in sorted(by_seq):
      records = sorted(by_seq[seq], key=lambda kr: int(kr[1]["frame_number"]))
      yield SourceSequence(
        name=f"{cat}__{seq}",
        frames=lambda records=records, ann_path=ann_path: _frames(root, ann_path, records),
        meta={"category": cat, "annotations": ann_path},
      )
