"""Decoded target fields (depth, flow) of sampled code grids: nothing where a patch has no
codes, the given values exactly where they were given."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def patch_pixels(per_patch: np.ndarray, patch: int) -> np.ndarray:
  """(S, G, G) per-patch values -> (S, G * patch, G * patch): each patch's value on its pixels."""
  return np.repeat(np.repeat(per_patch, patch, axis=1), patch, axis=2)


def fill_decoded(
  decoded: np.ndarray,
  grid: np.ndarray,
  patch: int,
  given: np.ndarray | None = None,
  given_valid: np.ndarray | None = None,
) -> np.ndarray:
  """(S, H, W, C) float32: `decoded` (S, H, W, C, the codec's output for `grid` with absent
  codes as 0) zeroed on the patches of `grid` (S, G, G, n, -1 = absent) that were neither
  given nor sampled (the codec's decode of code 0 there is not a value), then `given` (H, W, C)
  pasted exactly where `given_valid` (H, W) is (the codec would blur Gamma's exact evidence)."""
  hole = patch_pixels(~np.all(grid >= 0, axis=-1), patch)
  out = np.where(hole[..., None], 0.0, decoded).astype(np.float32)
  if given is not None:
    out = np.where(given_valid[None, ..., None], given[None], out).astype(np.float32)
  return out


def snap_static(flow: np.ndarray, grid: np.ndarray, zero_codes: np.ndarray, patch: int) -> np.ndarray:
  """(S, H, W, 2) decoded flow set to exactly 0 on the patches whose drawn codes in `grid`
  (S, G, G, n) are those of a zero flow field (`zero_codes` (G, G, n): the codec's encoding of
  np.zeros). The flow codec does not decode the zero field to zero (a fraction of a pixel,
  varying over the frame), and colour carried along that flow moves static objects by a
  pixel; a patch drawn as the zero field's code is Psi's prediction "static"."""
  static = patch_pixels(np.all(np.asarray(grid) == np.asarray(zero_codes)[None], axis=-1), patch)
  return np.where(static[..., None], 0.0, flow).astype(np.float32)


def median_smoothed(depth: np.ndarray, given_valid: np.ndarray | None, size: int) -> np.ndarray:
  """(S, H, W) depth with a size x size median over the pixels Gamma did not give (given_valid
  False: Psi's decoded depth, whose pixel noise is two orders above the exact depth's and tears
  the surfaces the scene memory builds from it); exact pixels are kept, size <= 1 is a no-op.
  The median keeps depth edges (a mean would bridge them)."""
  if size <= 1:
    return depth
  out = np.array(depth, np.float32, copy=True)
  for s in range(len(out)):
    none = ~(out[s] > 0)  # no depth (a patch neither given nor drawn): stays none, feeds no median
    if none.all():
      continue
    src = out[s]
    if none.any():
      _, (r, c) = ndimage.distance_transform_edt(none, return_indices=True)
      src = src[r, c]
    med = ndimage.median_filter(src, size=int(size), mode="nearest")
    keep = none if given_valid is None else none | given_valid
    out[s] = np.where(keep, out[s], med)
  return out
