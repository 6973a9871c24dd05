"""Depth normalisation as in the paper: z-depth -> disparity whose maximum is 0.6.

Which unit lives where:

| place | holds | why |
|---|---|---|
| clip `depth.npy`, `poses.npy` | z-depth and camera translations in *one* unit (metres, a dataset's unit, or the normalised unit below) | Gamma back-projects depth with the poses: the two must agree |
| after `normalize_clip` | z / s and t / s with s = the clip's nearest depth | the nearest surface sits at z = 1 |
| depth codec (HLQ, reference) | input z-depth, model space d = clip(0.6 / z, 0, 1) (`HLQConfig.disparity_scale`) | on a normalised clip d is the paper's conditioning disparity, max 0.6 |
| Gamma, scene memory, simulator | z-depth consistent with the poses | exact geometry (flow, sparse target depth) |
| monocular estimators | metric z (Depth Anything metric) or relative disparity (DA relative: z = 1 / disparity up to scale) | fixed to the poses' unit by `scale_alignment` |

Scaling depth and translations by the same 1/s changes no image: projections (flow,
visibility) are invariant, only the unit changes. `meta["depth_unit_scale"]` records s, so
metric values are s * stored values.
"""

from __future__ import annotations

import numpy as np

MAX_CONDITIONING_DISPARITY = 0.6  # the paper's maximum conditioning scale


class DepthNormalizationError(ValueError):
  pass


def near_depth(depth: np.ndarray, percentile: float = 0.0) -> float:
  """The clip's nearest valid depth (percentile > 0: a robust near plane, ignoring outliers)."""
  d = np.asarray(depth, np.float64)
  valid = d[np.isfinite(d) & (d > 0)]
  if valid.size == 0:
    raise DepthNormalizationError("depth has no valid (finite, > 0) value to normalise by")
  if not 0.0 <= percentile < 50.0:
    raise DepthNormalizationError(f"percentile must be in [0, 50), got {percentile}")
  return float(valid.min() if percentile == 0 else np.percentile(valid, percentile))


def conditioning_disparity(depth: np.ndarray, near: float | None = None) -> np.ndarray:
  """0.6 * near / z in (0, 0.6] where depth is valid, 0 elsewhere (near: default the nearest depth)."""
  near = near_depth(depth) if near is None else float(near)
  d = np.asarray(depth, np.float64)
  valid = np.isfinite(d) & (d > 0)
  out = np.zeros(d.shape, np.float32)
  out[valid] = np.minimum(MAX_CONDITIONING_DISPARITY * near / d[valid], 1.0)
  return out


def depth_from_disparity(disparity: np.ndarray, eps: float = 1e-6) -> np.ndarray:
  """z = 1 / disparity (relative unit) where disparity > eps, else 0 (no measurement)."""
  d = np.asarray(disparity, np.float64)
  valid = np.isfinite(d) & (d > eps)
  return np.where(valid, 1.0 / np.where(valid, d, 1.0), 0.0).astype(np.float32)


def scale_translations(poses: np.ndarray, factor: float) -> np.ndarray:
  """World-from-camera poses with every camera centre (and so the world) scaled by `factor`."""
  out = np.array(poses, np.float64, copy=True)
  out[..., :3, 3] *= factor
  return out


def normalize_clip(depth: np.ndarray, poses: np.ndarray, percentile: float = 0.0):
  """(depth / s, poses with t / s, s), s = near depth: the nearest surface lands at z = 1."""
  s = near_depth(depth, percentile)
  d = np.asarray(depth, np.float32)
  valid = np.isfinite(d) & (d > 0)
  return np.where(valid, d / np.float32(s), 0.0).astype(np.float32), scale_translations(poses, 1.0 / s), s
