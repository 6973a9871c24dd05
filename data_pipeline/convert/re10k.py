"""RealEstate10K: one camera file per sequence, plus the frames extracted from its video.

Layout (the public release's camera files; frames extracted by timestamp):

    SRC/<split>/<sequence>.txt        line 1: the video URL; then one line per frame:
        timestamp_us fx fy cx cy k1 k2 r00 r01 r02 t0 r10 r11 r12 t1 r20 r21 r22 t2
    SRC/frames/<sequence>/<timestamp_us>.{png,jpg}   (or --frames_dir/<sequence>/...)

The frames folder may hold more images than the camera file has rows (commonly every frame of
the video is extracted): the rows' timestamps pick the frames. A row without its image, or a
timestamp with two images (a .png and a .jpg), is an error.

Intrinsics are normalised by the image width / height (cx = 0.5 is the centre, measured from
the image corner); the 3x4 matrix is camera-from-world with OpenCV axes (as in ORB-SLAM,
which produced them). Here: K in pixels of each frame with centres at integers
(cx_px = cx * W - 0.5), pose = inverse (world-from-camera). Lens distortion is zero in the
release; a row with non-zero k1, k2 is refused (no undistortion model is given for it).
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

ROW_LEN = 19
IMAGE_EXTS = (".png", ".jpg", ".jpeg")


def parse_camera_file(path: str) -> list[dict]:
  """[{timestamp, intrinsics (fx, fy, cx, cy) normalised, pose (4, 4) world-from-camera, line}]."""
  try:
    with open(path) as f:
      lines = f.read().splitlines()
  except OSError as e:
    raise ConvertError(f"{path}: cannot read camera file: {e}") from e
  if not lines:
    raise ConvertError(f"{path}: empty camera file")
  rows = []
  for ln, text in enumerate(lines[1:], start=2):  # line 1 is the URL
    if not text.strip():
      continue
    vals = numbers(text, where(path, ln))
    if len(vals) != ROW_LEN:
      raise ConvertError(f"{where(path, ln)}: expected {ROW_LEN} numbers, got {len(vals)}")
    if not np.all(np.isfinite(vals)):
      raise ConvertError(f"{where(path, ln)}: non-finite values (NaN or inf) in the row")
    fx, fy, cx, cy, k1, k2 = vals[1:7]
    if k1 or k2:
      raise ConvertError(f"{where(path, ln)}: non-zero distortion ({k1}, {k2}) is not supported")
    if fx <= 0 or fy <= 0:
      raise ConvertError(f"{where(path, ln)}: focal lengths must be > 0, got {fx}, {fy}")
    cam_from_world = np.eye(4)
    cam_from_world[:3] = np.asarray(vals[7:], np.float64).reshape(3, 4)
    check_pose(cam_from_world, f"{where(path, ln)}: camera-from-world")
    rows.append(
      {
        "timestamp": int(vals[0]),
        "intrinsics": (fx, fy, cx, cy),
        "pose": np.linalg.inv(cam_from_world),
        "line": ln,
      }
    )
  if not rows:
    raise ConvertError(f"{path}: no camera rows after the URL line")
  stamps = [r["timestamp"] for r in rows]
  if len(set(stamps)) != len(stamps):
    raise ConvertError(f"{path}: repeated timestamps")
  return rows


def _frame_files(frames_dir: str) -> dict[int, str]:
  if not os.path.isdir(frames_dir):
    raise ConvertError(f"{frames_dir}: frames folder not found")
  out = {}
  for f in sorted(os.listdir(frames_dir)):
    stem, ext = os.path.splitext(f)
    if ext.lower() in IMAGE_EXTS and stem.isdigit():
      if int(stem) in out:
        raise ConvertError(
          f"{frames_dir}: two images of timestamp {int(stem)}: {os.path.basename(out[int(stem)])} and {f}"
        )
      out[int(stem)] = os.path.join(frames_dir, f)
  return out


def _frames(camera_file: str, frames_dir: str) -> Iterator[LazyFrame]:
  rows = parse_camera_file(camera_file)
  files = _frame_files(frames_dir)
  # Checked before the first frame is yielded: a missing image never costs written clips.
  missing = [row for row in rows if row["timestamp"] not in files]
  if missing:
    row = missing[0]
    raise ConvertError(
      f"{where(camera_file, row['line'])}: no frame {row['timestamp']}.* in {frames_dir} "
      f"({len(missing)} of {len(rows)} camera rows have no image)"
    )
  for i, row in enumerate(rows):
    path = files[row["timestamp"]]

    def load(row=row, path=path) -> RawFrame:
      rgb = read_image(path)
      h, w = rgb.shape[:2]
      fx, fy, cx, cy = row["intrinsics"]
      K = np.array([[fx * w, 0, cx * w - 0.5], [0, fy * h, cy * h - 0.5], [0, 0, 1.0]])
      return RawFrame(rgb=rgb, K=K, pose=row["pose"], source=path)

    yield LazyFrame(index=i, load=load, info={"timestamp_us": row["timestamp"]})


def sequences(src: str, frames_dir: str = "") -> Iterator[SourceSequence]:
  """Every camera file under SRC (frames folder excluded), sorted."""
  frames_root = frames_dir or os.path.join(src, "frames")
  if not os.path.isdir(src):
    raise ConvertError(f"{src}: not a directory")
  found = []
  for d, dirs, files in os.walk(src):
    dirs[:] = sorted(x for x in dirs if os.path.join(d, x) != frames_root)
    found += [os.path.join(d, f) for f in files if f.endswith(".txt")]
  if not found:
    raise ConvertError(f"{src}: no RealEstate10K camera files (*.txt)")
  for cam in sorted(found):
    seq = os.path.splitext(os.path.basename(cam))[0]
    split = os.path.relpath(os.path.dirname(cam), src)
    yield SourceSequence(
      name=sequence_name(split, seq),
      frames=lambda cam=cam, seq=seq: _frames(cam, os.path.join(frames_root, seq)),
      meta={"camera_file": cam},
    )
