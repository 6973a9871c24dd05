"""Forward optical flow t -> t+1, computed analytically from depth, cameras and object motions.

Not from a renderer's motion pass: each pixel's 3D point (back-projected z-depth) is
moved by its own object's world-frame SE(3) and projected into the next camera. The
flow is valid where that point lands inside frame t+1, in front of the camera, the
four pixel centres around it carry the same label, and frame t+1's depth interpolated
there equals the point's depth (not occluded). The four-neighbour rule keeps sub-pixel
landings next to a silhouette (hidden, though the nearest pixel is not) out.
"""

from __future__ import annotations

import numpy as np

DEPTH_TEST_RTOL = 0.01  # relative, against bilinearly interpolated depth of frame t+1


def pixel_grid(h: int, w: int) -> np.ndarray:
  """(H, W, 3) homogeneous pixel centres (x=j, y=i, 1)."""
  i, j = np.mgrid[0:h, 0:w].astype(np.float64)
  return np.stack([j, i, np.ones_like(i)], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """World points (H, W, 3) of every pixel of a z-depth map seen from world-from-camera `pose`."""
  rays = pixel_grid(*depth.shape) @ np.linalg.inv(K).T
  cam = rays * depth[..., None].astype(np.float64)
  return cam @ pose[:3, :3].T + pose[:3, 3]


def project(points: np.ndarray, K: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """(pixel coords (..., 2) as (x, y), z-depth (...)) of world points in camera `pose`."""
  world_from_cam = pose
  cam = (points - world_from_cam[:3, 3]) @ world_from_cam[:3, :3]
  z = cam[..., 2]
  uv = cam @ K.T
  with np.errstate(divide="ignore", invalid="ignore"):
    xy = uv[..., :2] / uv[..., 2:3]
  return xy, z


def forward_flow(depth0, seg0, depth1, seg1, K, pose0, pose1, motions: dict[int, np.ndarray]):
  """(flow (H, W, 2) float32, valid (H, W) bool) from frame 0 to frame 1.

  motions: label -> world-frame SE(3) from frame 0 to frame 1 (every label in seg0).
  """
  points = backproject(depth0, K, pose0)
  moved = np.empty_like(points)
  for label in np.unique(seg0):
    m = seg0 == label
    M = motions[int(label)]
    moved[m] = points[m] @ M[:3, :3].T + M[:3, 3]
  return flow_from_moved_points(moved, depth0, seg0, depth1, seg1, K, pose1)


def flow_from_moved_points(moved, depth0, seg0, depth1, seg1, K, pose1):
  """(flow, valid) of pixels whose surface points are at `moved` (H, W, 3) world in frame 1.

  The validity test of `forward_flow`; a NaN moved point (motion unknown) is invalid.
  """
  h, w = depth0.shape
  xy, z = project(moved, K, pose1)
  flow = (xy - pixel_grid(h, w)[..., :2]).astype(np.float32)

  has_depth = np.isfinite(depth0) & (depth0 > 0)
  with np.errstate(invalid="ignore"):
    ok = has_depth & (z > 1e-6) & np.all(np.isfinite(xy), axis=-1)
  x = np.where(ok, xy[..., 0], -1.0)
  y = np.where(ok, xy[..., 1], -1.0)
  # The landing point must have all four neighbouring pixel centres inside frame 1 ...
  eps = 1e-6  # round-off of a landing exactly on the border pixel centre
  ok &= (x >= -eps) & (x <= w - 1 + eps) & (y >= -eps) & (y <= h - 1 + eps)
  x0 = np.clip(np.floor(x).astype(np.int64), 0, w - 2)
  y0 = np.clip(np.floor(y).astype(np.int64), 0, h - 2)
  fx, fy = np.clip(x - x0, 0, 1), np.clip(y - y0, 0, 1)
  # ... all on the same object (so no silhouette passes between them and the point) ...
  corners = [(y0, x0), (y0, x0 + 1), (y0 + 1, x0), (y0 + 1, x0 + 1)]
  weights = [(1 - fy) * (1 - fx), (1 - fy) * fx, fy * (1 - fx), fy * fx]
  d1 = np.zeros_like(z)
  seg1_flat, depth1_flat = seg1.ravel(), depth1.ravel()
  for (r, c), wt in zip(corners, weights):
    needed = wt > 1e-6  # a landing exactly on a pixel centre needs only that pixel
    flat = r * w + c
    d = depth1_flat[flat]
    ok &= ~needed | ((seg1_flat[flat] == seg0) & np.isfinite(d) & (d > 0))
    d1 += np.where(ok & needed, wt * d, 0.0)
  # ... and frame 1's depth there, interpolated, equal to the point's depth (not occluded).
  with np.errstate(invalid="ignore"):
    ok &= np.abs(d1 - z) <= DEPTH_TEST_RTOL * z
  flow[~ok] = 0.0
  return flow, ok
