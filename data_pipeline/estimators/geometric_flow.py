"""Flow of a static scene from depth and poses: exact geometry (geometry/), not an estimate.

Each pixel of frame t with valid depth is back-projected, stays where it is (static world)
and is re-projected into frame t+1 (`geometry.conditioning.reproject_flow`, the same code
Gamma uses). It is valid where Gamma's flow is (valid depth, in front of camera t+1), where
it lands inside frame t+1 and, when frame t+1 has depth at the landing pixel, where that
depth agrees with the point's (within `depth_rtol`): an occluded point has a flow but no
pixel to show it, and noisy dataset depth needs some slack. A landing pixel without depth
gives no evidence of visibility and is invalid.
"""

from __future__ import annotations

import numpy as np

from geometry.camera import backproject, camera_z
from geometry.conditioning import reproject_flow
from geometry.validation import check_depth, check_intrinsics, check_se3


def static_flow(
  depth0: np.ndarray,
  depth1: np.ndarray,
  K: np.ndarray,
  pose0: np.ndarray,
  pose1: np.ndarray,
  depth_rtol: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
  """(flow (H, W, 2) float32 from frame 0 to frame 1, valid (H, W) bool)."""
  d0, v0 = check_depth(depth0, "depth0")
  d1, v1 = check_depth(depth1, "depth1")
  if d0.shape != d1.shape:
    raise ValueError(f"depth0 {d0.shape} and depth1 {d1.shape} differ in shape")
  K = check_intrinsics(K)
  pose0, pose1 = check_se3("pose0", pose0), check_se3("pose1", pose1)
  points = backproject(d0, K, pose0)
  flow, valid = reproject_flow(d0, v0, np.zeros(d0.shape, np.int64), K, pose0, pose1, None, points)
  h, w = d0.shape
  cols, rows = np.meshgrid(np.arange(w), np.arange(h))
  x, y = cols + flow[..., 0], rows + flow[..., 1]
  valid &= (x > -0.5) & (x < w - 0.5) & (y > -0.5) & (y < h - 0.5)
  j = np.clip(np.rint(x).astype(np.int64), 0, w - 1)
  i = np.clip(np.rint(y).astype(np.int64), 0, h - 1)
  z = camera_z(points, pose1)
  seen = d1[i, j]
  valid &= v1[i, j] & (np.abs(seen - z) <= depth_rtol * np.maximum(z, 1e-9))
  return np.where(valid[..., None], flow, 0.0).astype(np.float32), valid


def clip_static_flow(depth: np.ndarray, K: np.ndarray, poses: np.ndarray, depth_rtol: float = 0.05):
  """(T-1, H, W, 2) flow and (T-1, H, W) validity for every consecutive pair of a static clip."""
  pairs = [static_flow(depth[t], depth[t + 1], K, poses[t], poses[t + 1], depth_rtol) for t in range(len(depth) - 1)]
  return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])
