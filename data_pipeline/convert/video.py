"""A plain video file or image folder, with a poses file or none.

    SRC = clip.mp4 (any container OpenCV decodes) or a folder of images (sorted by name),
          or a folder of such videos / image folders (each one sequence)
    poses (optional): `<video stem>.poses.txt` beside the video, or `poses.txt` in the
          image folder: one row per frame, 16 (4x4) or 12 (3x4) numbers, row-major,
          world-from-camera, OpenCV axes; '#' starts a comment
    intrinsics: `<stem>.intrinsics.txt` / `intrinsics.txt` (one row "fx fy cx cy" in pixels of
          the source frames, pixel centres at integers), else ConvertConfig-independent
          default `fov_deg` horizontal field of view (recorded in meta as assumed)

Without a poses file the clip's poses come from the pose estimator (pycolmap), and the
intrinsics it refines. Frames are decoded one at a time; a pose file with more or fewer
rows than decoded frames, NaN rows, and a video that will not open or decodes no frame
are named errors.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from data_pipeline.convert.frames import (
  ConvertError,
  LazyFrame,
  RawFrame,
  SourceSequence,
  check_pose,
  numbers,
  read_image,
  sequence_name,
  where,
)

VIDEO_EXTS = (".mp4", ".mov", ".avi", ".mkv", ".webm", ".m4v")
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
DEFAULT_FOV_DEG = 60.0


def read_poses(path: str) -> list[np.ndarray]:
  out = []
  try:
    with open(path) as f:
      lines = f.read().splitlines()
  except OSError as e:
    raise ConvertError(f"{path}: cannot read poses file: {e}") from e
  for ln, text in enumerate(lines, start=1):
    text = text.split("#", 1)[0].strip()
    if not text:
      continue
    vals = numbers(text, where(path, ln))
    if len(vals) not in (12, 16):
      raise ConvertError(f"{where(path, ln)}: expected 12 (3x4) or 16 (4x4) numbers, got {len(vals)}")
    if not np.all(np.isfinite(vals)):
      raise ConvertError(f"{where(path, ln)}: non-finite values (NaN or inf) in the pose")
    m = np.eye(4)
    m[: len(vals) // 4] = np.asarray(vals, np.float64).reshape(-1, 4)
    out.append((check_pose(m, where(path, ln)), ln))
  if not out:
    raise ConvertError(f"{path}: no pose rows")
  return out


def read_intrinsics(path: str) -> tuple[float, float, float, float]:
  try:
    with open(path) as f:
      rows = [r.split("#", 1)[0].strip() for r in f.read().splitlines()]
  except OSError as e:
    raise ConvertError(f"{path}: cannot read intrinsics: {e}") from e
  rows = [(ln, r) for ln, r in enumerate(rows, start=1) if r]
  if len(rows) != 1:
    raise ConvertError(f"{path}: expected one row 'fx fy cx cy', got {len(rows)} rows")
  ln, r = rows[0]
  vals = numbers(r, where(path, ln))
  if len(vals) != 4 or not np.all(np.isfinite(vals)) or vals[0] <= 0 or vals[1] <= 0:
    raise ConvertError(f"{where(path, ln)}: expected 'fx fy cx cy' (finite, focal lengths > 0)")
  return tuple(vals)


def _K(intr, h: int, w: int) -> np.ndarray:
  if intr is None:
    f = 0.5 * w / np.tan(np.radians(DEFAULT_FOV_DEG) / 2)
    intr = (f, f, (w - 1) / 2, (h - 1) / 2)
  fx, fy, cx, cy = intr
  return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _decode_video(path: str) -> Iterator[tuple[int, callable]]:
  import cv2

  cap = cv2.VideoCapture(path)
  if not cap.isOpened():
    raise ConvertError(f"{path}: video will not open (missing, not a video, or no decoder)")
  try:
    i = 0
    while cap.grab():

      def retrieve(i=i):
        ok, bgr = cap.retrieve()
        if not ok or bgr is None:
          raise ConvertError(f"{path}: frame {i} will not decode")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0

      yield i, retrieve
      i += 1
    if i == 0:
      raise ConvertError(f"{path}: video decodes no frame (truncated or corrupt)")
  finally:
    cap.release()


def _image_list(folder: str) -> list[str]:
  files = sorted(f for f in os.listdir(folder) if f.lower().endswith(IMAGE_EXTS))
  if not files:
    raise ConvertError(f"{folder}: no images")
  return [os.path.join(folder, f) for f in files]


def _frames(src: str, poses_file: str | None, intr_file: str | None) -> Iterator[LazyFrame]:
  poses = read_poses(poses_file) if poses_file else None
  intr = read_intrinsics(intr_file) if intr_file else None
  if os.path.isdir(src):
    files = _image_list(src)
    if poses is not None and len(poses) != len(files):
      raise ConvertError(f"{poses_file}: {len(poses)} pose rows but {len(files)} images in {src} (row count differs)")
    items = [(i, (lambda p=p: read_image(p)), p) for i, p in enumerate(files)]
  else:
    items = ((i, r, f"{src}#frame{i}") for i, r in _decode_video(src))
  n = 0
  for i, read, source in items:
    if poses is not None and i >= len(poses):
      raise ConvertError(f"{poses_file}: {len(poses)} pose rows but {src} has more frames (row count differs)")
    pose = poses[i][0] if poses is not None else None

    def load(read=read, pose=pose, source=source) -> RawFrame:
      rgb = read()
      return RawFrame(rgb=rgb, K=_K(intr, *rgb.shape[:2]), pose=pose, source=source)

    yield LazyFrame(index=i, load=load, info={"pose_row": poses[i][1] if poses is not None else None})
    n += 1
  if poses is not None and n != len(poses):
    raise ConvertError(f"{poses_file}: {len(poses)} pose rows but {src} decoded {n} frames (row count differs)")


def _beside(src: str, suffix: str, in_folder: str) -> str | None:
  p = os.path.join(src, in_folder) if os.path.isdir(src) else os.path.splitext(src)[0] + suffix
  return p if os.path.isfile(p) else None


def sequences(src: str) -> Iterator[SourceSequence]:
  if os.path.isfile(src):
    items = [src]
  elif os.path.isdir(src):
    has_images = any(f.lower().endswith(IMAGE_EXTS) for f in os.listdir(src))
    inner = sorted(
      os.path.join(src, f)
      for f in os.listdir(src)
      if f.lower().endswith(VIDEO_EXTS) or (os.path.isdir(os.path.join(src, f)) and not f.startswith("."))
    )
    items = [src] if has_images else inner
  else:
    raise ConvertError(f"{src}: no such video file or folder")
  if not items:
    raise ConvertError(f"{src}: no video or image folder")
  for item in items:
    poses_file = _beside(item, ".poses.txt", "poses.txt")
    intr_file = _beside(item, ".intrinsics.txt", "intrinsics.txt")
    base = os.path.basename(os.path.normpath(item))
    yield SourceSequence(
      name=sequence_name(os.path.splitext(base)[0] if os.path.isfile(item) else base),
      frames=lambda item=item, pf=poses_file, inf=intr_file: _frames(item, pf, inf),
      meta={
        "video": item,
        "poses_file": poses_file,
        "intrinsics": "file" if intr_file else f"assumed_fov_{DEFAULT_FOV_DEG:g}",
      },
    )
