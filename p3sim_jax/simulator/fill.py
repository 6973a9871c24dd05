"""Decoded target fields (depth, flow) of sampled code grids: nothing where a patch has no
codes, the given values exactly where they were given."""

from __future__ import annotations

import numpy as np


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
  hole = np.repeat(np.repeat(~np.all(grid >= 0, axis=-1), patch, axis=1), patch, axis=2)
  out = np.where(hole[..., None], 0.0, decoded).astype(np.float32)
  if given is not None:
    out = np.where(given_valid[None, ..., None], given[None], out).astype(np.float32)
  return out
