"""Image files and the resize / centre-crop that benchmarks apply (with K kept consistent)."""

from __future__ import annotations

import numpy as np
from PIL import Image


class ImageFileError(ValueError):
  """An image that is missing, unreadable or of an unexpected kind (names the file)."""


def read_rgb(path: str) -> np.ndarray:
  """(H, W, 3) float32 in [0, 1] from an 8-bit image file (alpha dropped, grey expanded)."""
  try:
    with Image.open(path) as im:
      im.load()
      arr = np.asarray(im.convert("RGB"), dtype=np.uint8)
  except FileNotFoundError as e:
    raise ImageFileError(f"image not found: {path}") from e
  except Exception as e:  # PIL raises several kinds for truncated / garbage files
    raise ImageFileError(f"cannot read image {path}: {e}") from e
  return arr.astype(np.float32) / 255.0


def to_uint8(rgb: np.ndarray) -> np.ndarray:
  """[0, 1] float -> uint8 with rounding (the quantisation every PNG goes through)."""
  return np.round(np.clip(np.asarray(rgb, dtype=np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def quantize(rgb: np.ndarray) -> np.ndarray:
  """Round-trip through 8 bits, so in-memory predictions score like their PNG files."""
  return to_uint8(rgb).astype(np.float32) / 255.0


def write_rgb(path: str, rgb: np.ndarray) -> None:
  Image.fromarray(to_uint8(rgb)).save(path)


def resize_rgb(rgb: np.ndarray, height: int, width: int) -> np.ndarray:
  """Anti-aliased resize of a [0, 1] image (PIL bicubic on float channels)."""
  if rgb.shape[:2] == (height, width):
    return rgb.astype(np.float32)
  chans = [
    np.asarray(Image.fromarray(rgb[..., c].astype(np.float32), mode="F").resize((width, height), Image.BICUBIC))
    for c in range(rgb.shape[-1])
  ]
  return np.clip(np.stack(chans, axis=-1), 0.0, 1.0).astype(np.float32)


def resize_nearest(x: np.ndarray, height: int, width: int) -> np.ndarray:
  """Nearest-neighbour resize (depth, labels, masks: values are never blended).

  Sample (i, j) of the output reads the input pixel whose centre is nearest to the output
  pixel's centre, consistent with `scale_intrinsics`.
  """
  h, w = x.shape[:2]
  rows = np.clip(np.floor((np.arange(height) + 0.5) * h / height).astype(int), 0, h - 1)
  cols = np.clip(np.floor((np.arange(width) + 0.5) * w / width).astype(int), 0, w - 1)
  return x[rows][:, cols]


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
  """K after scaling the image by (sx, sy), with pixel centres at integer coordinates.

  A pixel centre x maps to (x + 0.5) * s - 0.5, so cx' = (cx + 0.5) * s - 0.5.
  """
  K = np.asarray(K, dtype=np.float64).copy()
  K[0, 0] *= sx
  K[0, 1] *= sx
  K[1, 1] *= sy
  K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
  K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
  return K


def short_side_crop_geometry(h: int, w: int, size: int) -> tuple[int, int, int, int]:
  """(resized_h, resized_w, top, left): resize so the short side is `size`, centre-crop size^2."""
  s = size / min(h, w)
  rh, rw = max(size, int(round(h * s))), max(size, int(round(w * s)))
  return rh, rw, (rh - size) // 2, (rw - size) // 2


def resize_short_side_and_center_crop(rgb: np.ndarray, K: np.ndarray, size: int, depth: np.ndarray | None = None):
  """SEVA's preprocessing: short side -> `size`, centre crop to size x size, K adjusted.

  Returns (rgb, K, depth) with depth (if given) resized by nearest neighbour so that no
  depth value is ever a blend of two surfaces.
  """
  h, w = rgb.shape[:2]
  rh, rw, top, left = short_side_crop_geometry(h, w, size)
  K2 = scale_intrinsics(K, rw / w, rh / h)
  K2[0, 2] -= left
  K2[1, 2] -= top
  rgb2 = resize_rgb(rgb, rh, rw)[top : top + size, left : left + size]
  d2 = None
  if depth is not None:
    d2 = resize_nearest(depth, rh, rw)[top : top + size, left : left + size]
  return rgb2, K2, d2
