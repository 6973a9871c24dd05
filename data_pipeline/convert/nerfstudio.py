"""nerfstudio `transforms.json` (DL3DV, ScanNet++, most recent captures): one scene per file.

    SCENE/transforms.json   camera_model, fl_x, fl_y, cx, cy, w, h, k1..k4, p1, p2 (top level,
                            or per frame, which overrides), frames: [{file_path,
                            transform_matrix (camera-to-world, OpenGL axes), depth_file_path?,
                            mask_path?}], depth_unit_scale_factor (default 1e-3: mm PNGs)
    SCENE/<file_path>, SCENE/<depth_file_path> (16-bit PNG * depth_unit_scale_factor, or .npy z-depth)

SRC may be one scene or a folder of scenes (every transforms.json below it). Frames are
taken in file_path order (captures list them unsorted). cx, cy are measured from the
image corner; the project puts pixel centres at integers (-0.5). Poses: OpenGL
camera-to-world -> OpenCV world-from-camera (`p3sim_jax.eval.poses`). Distortion
(OPENCV: k1, k2, p1, p2, k3; OPENCV_FISHEYE: k1..k4) is removed with OpenCV onto the same
pinhole K; depth and masks are re-sampled by nearest neighbour.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator

import numpy as np
from PIL import Image

from data_pipeline.convert.frames import (
  ConvertError,
  LazyFrame,
  RawFrame,
  SourceSequence,
  check_pose,
  read_image,
  sequence_name,
)
from p3sim_jax.eval.poses import opengl_to_opencv

TRANSFORMS = "transforms.json"
_INTR = ("fl_x", "fl_y", "cx", "cy", "w", "h")
_DIST = ("k1", "k2", "p1", "p2", "k3", "k4")


def _intrinsics(meta: dict, frame: dict, what: str) -> tuple[np.ndarray, tuple[int, int], str, dict]:
  get = lambda k: frame.get(k, meta.get(k))  # noqa: E731  per-frame values override
  missing = [k for k in _INTR if get(k) is None]
  if missing:
    raise ConvertError(f"{what}: lacks intrinsics {missing}")
  try:
    fx, fy, cx, cy = (float(get(k)) for k in _INTR[:4])
    w, h = int(get("w")), int(get("h"))
    dist = {k: float(get(k) or 0.0) for k in _DIST}
  except (TypeError, ValueError) as e:
    raise ConvertError(f"{what}: intrinsics are not numbers: {e}") from e
  if not np.all(np.isfinite([fx, fy, cx, cy, *dist.values()])) or fx <= 0 or fy <= 0:
    raise ConvertError(f"{what}: intrinsics must be finite with positive focal lengths")
  K = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
  model = str(get("camera_model") or "OPENCV").upper()
  if model not in ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "OPENCV_FISHEYE"):
    raise ConvertError(f"{what}: camera_model {model!r} is not supported (OPENCV, PINHOLE, OPENCV_FISHEYE)")
  return K, (h, w), model, dist


def undistort(rgb, depth, mask, K: np.ndarray, model: str, dist: dict):
  """Images of a distorted camera re-sampled as seen by the pinhole camera K."""
  if not any(dist.values()):
    return rgb, depth, mask
  import cv2

  h, w = rgb.shape[:2]
  if model == "OPENCV_FISHEYE":
    d = np.array([dist["k1"], dist["k2"], dist["k3"], dist["k4"]])
    mx, my = cv2.fisheye.initUndistortRectifyMap(K, d, np.eye(3), K, (w, h), cv2.CV_32FC1)
  else:
    d = np.array([dist["k1"], dist["k2"], dist["p1"], dist["p2"], dist["k3"]])
    mx, my = cv2.initUndistortRectifyMap(K, d, np.eye(3), K, (w, h), cv2.CV_32FC1)
  rgb = np.clip(cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE), 0, 1)
  if depth is not None:
    depth = cv2.remap(depth, mx, my, cv2.INTER_NEAREST, borderValue=0)
  if mask is not None:
    mask = cv2.remap(mask.astype(np.uint8), mx, my, cv2.INTER_NEAREST, borderValue=0).astype(bool)
  return rgb, depth, mask


def read_depth(path: str, unit: float, hw: tuple[int, int]) -> np.ndarray:
  try:
    if path.endswith(".npy"):
      depth = np.load(path, allow_pickle=False).astype(np.float32)
      depth = depth[..., 0] if depth.ndim == 3 and depth.shape[-1] == 1 else depth
    else:
      with Image.open(path) as im:
        depth = np.array(im).astype(np.float32) * np.float32(unit)
  except Exception as e:
    raise ConvertError(f"{path}: cannot read depth: {e}") from e
  if depth.shape != tuple(hw):
    raise ConvertError(f"{path}: depth map has shape {depth.shape}, the image is {hw[0]}x{hw[1]} (H x W)")
  return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)


def _load(scene: str, meta: dict, fr: dict, what: str) -> RawFrame:
  K, (h, w), model, dist = _intrinsics(meta, fr, what)
  path = os.path.join(scene, fr["file_path"])
  path = path if os.path.splitext(path)[1] else path + ".png"
  rgb = read_image(path)
  if rgb.shape[:2] != (h, w):
    from p3sim_jax.eval.image_io import scale_intrinsics

    # A downscaled image folder (images_2, ...): K written for (w, h) scales with the file.
    if any(dist.values()):
      raise ConvertError(f"{path}: image is {rgb.shape[1]}x{rgb.shape[0]}, intrinsics are for {w}x{h}")
    K = scale_intrinsics(K, rgb.shape[1] / w, rgb.shape[0] / h)
  try:
    pose = opengl_to_opencv(np.asarray(fr["transform_matrix"], np.float64), what)
  except ValueError as e:
    raise ConvertError(f"{what}: {e}") from e
  check_pose(pose, what)
  hw = rgb.shape[:2]
  depth = mask = None
  if fr.get("depth_file_path"):
    depth = read_depth(os.path.join(scene, fr["depth_file_path"]), float(meta.get("depth_unit_scale_factor", 1e-3)), hw)
  if fr.get("mask_path"):
    try:
      with Image.open(os.path.join(scene, fr["mask_path"])) as im:
        mask = np.asarray(im.convert("L")) > 127
    except Exception as e:
      raise ConvertError(f"{os.path.join(scene, fr['mask_path'])}: cannot read mask: {e}") from e
  rgb, depth, mask = undistort(rgb, depth, mask, K, model, dist)
  return RawFrame(rgb=rgb.astype(np.float32), K=K, pose=pose, depth=depth, mask=mask, source=path)


def _frames(scene: str) -> Iterator[LazyFrame]:
  tf = os.path.join(scene, TRANSFORMS)
  try:
    with open(tf) as f:
      meta = json.load(f)
  except (OSError, json.JSONDecodeError) as e:
    raise ConvertError(f"{tf}: cannot read: {e}") from e
  frames = meta.get("frames") if isinstance(meta, dict) else None
  if not isinstance(frames, list) or not frames:
    raise ConvertError(f"{tf}: no 'frames' list")
  for i, fr in enumerate(frames):
    if not isinstance(fr, dict) or "file_path" not in fr or "transform_matrix" not in fr:
      raise ConvertError(f"{tf}: frames[{i}] lacks 'file_path' or 'transform_matrix'")
  for i, fr in enumerate(sorted(frames, key=lambda fr: fr["file_path"])):
    what = f"{tf}: frame {fr['file_path']!r}"
    yield LazyFrame(index=i, load=lambda fr=fr, what=what: _load(scene, meta, fr, what), info={"file": fr["file_path"]})


def sequences(src: str) -> Iterator[SourceSequence]:
  if not os.path.isdir(src):
    raise ConvertError(f"{src}: not a directory")
  scenes = sorted(d for d, _, files in os.walk(src) if TRANSFORMS in files)
  if not scenes:
    raise ConvertError(f"{src}: no {TRANSFORMS} found")
  for scene in scenes:
    rel = os.path.relpath(scene, src)
    name = sequence_name(os.path.basename(os.path.abspath(src)) if rel == "." else rel)
    yield SourceSequence(name=name, frames=lambda scene=scene: _frames(scene), meta={"transforms": scene})
