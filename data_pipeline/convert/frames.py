"""What every converter hands over: frames at their source resolution, and the fit to training size.

A converter parses its dataset's layout into `SourceSequence`s. Each sequence yields
`LazyFrame`s in time order; a frame's pixels are decoded only when `load()` is called (the
windowing in `writer.py` calls it for the frames it keeps, right away, so a sequential
video decoder can back it). A `RawFrame` is already in the project's conventions
(docs/design.md §3): OpenCV axes, world-from-camera pose, K with pixel centres at integer
coordinates, z-depth in the pose's unit (0 = no measurement).

`fit_frame` resizes (short side -> size) and centre-crops to size x size with K updated
(the same function the SEVA evaluation applies), and, when a frame's intrinsics differ from
the clip's (zoom, per-frame calibration), re-samples it onto the clip's K: the camera centre
and rotation are unchanged, so the homography K_clip K_frame^-1 maps it exactly.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from geometry.validation import se3_problem
from p3sim_jax.eval.image_io import ImageFileError, read_rgb, resize_nearest, resize_short_side_and_center_crop


class ConvertError(ValueError):
  """A source file or row that cannot be converted. The message names the file (and line)."""


@dataclasses.dataclass
class RawFrame:
  rgb: np.ndarray  # (H, W, 3) float32 in [0, 1], source resolution
  K: np.ndarray  # (3, 3) float64, pixel centres at integers, for this rgb
  pose: np.ndarray | None  # (4, 4) float64 world-from-camera, OpenCV axes; None = unknown
  depth: np.ndarray | None = None  # (H, W) float32 z-depth in the pose unit, 0 = none
  mask: np.ndarray | None = None  # (H, W) bool foreground (becomes seg label 1)
  source: str = ""  # the file it came from (errors, clip meta)


@dataclasses.dataclass
class LazyFrame:
  index: int  # position in the sequence (before any stride)
  load: Callable[[], RawFrame]
  info: dict[str, Any] = dataclasses.field(default_factory=dict)  # timestamp, file name, ...


@dataclasses.dataclass
class SourceSequence:
  """One sequence of a dataset. `frames()` parses its annotations (errors name file + line)."""

  name: str
  frames: Callable[[], Iterator[LazyFrame]]
  meta: dict[str, Any] = dataclasses.field(default_factory=dict)


def where(path: str, line: int | None = None) -> str:
  return f"{path}:{line}" if line is not None else path


def check_pose(pose: np.ndarray, what: str, atol: float = 1e-4) -> np.ndarray:
  """(4, 4) float64 world-from-camera or ConvertError naming `what` (NaN, not rigid, ...)."""
  pose = np.asarray(pose, np.float64)
  if pose.shape != (4, 4):
    raise ConvertError(f"{what}: pose must be 4x4, got shape {pose.shape}")
  problem = se3_problem(pose, atol)
  if problem:
    raise ConvertError(f"{what}: {problem}")
  return pose


def read_image(path: str) -> np.ndarray:
  """(H, W, 3) float32 in [0, 1]; ConvertError naming the file when missing or truncated."""
  try:
    return read_rgb(path)
  except ImageFileError as e:
    raise ConvertError(str(e)) from e


def numbers(text: str, what: str) -> list[float]:
  try:
    return [float(x) for x in text.replace(",", " ").split()]
  except ValueError as e:
    raise ConvertError(f"{what}: not a row of numbers ({e})") from e


def fit_frame(frame: RawFrame, size: int, K_clip: np.ndarray | None = None) -> RawFrame:
  """Resize (short side -> size), centre-crop to size x size, K updated; then onto K_clip if given."""
  h, w = frame.rgb.shape[:2]
  for name in ("depth", "mask"):
    a = getattr(frame, name)
    if a is not None and a.shape != (h, w):
      raise ConvertError(f"{frame.source}: {name} map is {a.shape[1]}x{a.shape[0]}, the image is {w}x{h}")
  rgb, K, depth = resize_short_side_and_center_crop(frame.rgb, frame.K, size, frame.depth)
  mask = None
  if frame.mask is not None:
    from p3sim_jax.eval.image_io import short_side_crop_geometry

    rh, rw, top, left = short_side_crop_geometry(h, w, size)
    mask = resize_nearest(frame.mask, rh, rw)[top : top + size, left : left + size]
  if K_clip is not None and not np.allclose(K, K_clip, rtol=1e-4, atol=1e-3):
    rgb, depth, mask = _onto_intrinsics(rgb, depth, mask, K, K_clip)
    K = K_clip
  return RawFrame(rgb=rgb, K=K, pose=frame.pose, depth=depth, mask=mask, source=frame.source)


def _onto_intrinsics(rgb, depth, mask, K_from: np.ndarray, K_to: np.ndarray):
  """Re-sample images taken with K_from as if taken with K_to (same centre and rotation)."""
  import cv2

  size = rgb.shape[1], rgb.shape[0]
  H = K_to @ np.linalg.inv(K_from)  # source pixel -> target pixel (centres at integers)
  flags = cv2.WARP_INVERSE_MAP
  M = np.linalg.inv(H)
  rgb = cv2.warpPerspective(rgb, M, size, flags=cv2.INTER_LINEAR | flags, borderMode=cv2.BORDER_REPLICATE)
  if depth is not None:
    depth = cv2.warpPerspective(depth, M, size, flags=cv2.INTER_NEAREST | flags, borderValue=0)
  if mask is not None:
    mask = cv2.warpPerspective(mask.astype(np.uint8), M, size, flags=cv2.INTER_NEAREST | flags).astype(bool)
  return np.clip(rgb, 0, 1).astype(np.float32), depth, mask


def sequence_name(*parts: str) -> str:
  """A clip-directory-safe name from path-like parts (separators become '__')."""
  name = "__".join(p.strip("/").replace(os.sep, "__") for p in parts if p and p != ".")
  safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in name)
  if not safe or safe.startswith("."):
    raise ConvertError(f"cannot make a clip name from {parts!r}")
  return safe
