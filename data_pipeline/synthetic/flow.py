"""Forward optical flow t -> t+1, computed analytically from depth, cameras and object motions.

Not from a renderer's motion pass: each pixel's 3D point (back-projected z-depth) is
moved by its own object's world-frame SE(3) and projected into the next camera. The
flow is valid where that point lands inside frame t+1, in front of the camera, is
not occluded there (depth test against frame t+1's depth) and lands on the same label.
"""
from __future__ import annotations

import numpy as np

DEPTH_TEST_RTOL = 0.02  # relative: nearest-pixel lookup on slanted surfaces needs slack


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
    h, w = depth0.shape
    points = backproject(depth0, K, pose0)
    moved = np.empty_like(points)
    for label in np.unique(seg0):
        m = seg0 == label
        M = motions[int(label)]
        moved[m] = points[m] @ M[:3, :3].T + M[:3, 3]
    xy, z = project(moved, K, pose1)
    flow = (xy - pixel_grid(h, w)[..., :2]).astype(np.float32)

    has_depth = np.isfinite(depth0) & (depth0 > 0)
    ok = has_depth & (z > 1e-6) & np.all(np.isfinite(xy), axis=-1)
    cols = np.round(np.where(ok, xy[..., 0], -1)).astype(np.int64)
    rows = np.round(np.where(ok, xy[..., 1], -1)).astype(np.int64)
    ok &= (cols >= 0) & (cols < w) & (rows >= 0) & (rows < h)
    r, c = np.where(ok, rows, 0), np.where(ok, cols, 0)
    d1 = depth1[r, c]
    ok &= np.abs(d1 - z) <= DEPTH_TEST_RTOL * z  # not occluded in frame 1
    ok &= seg1[r, c] == seg0  # lands on the same object
    flow[~ok] = 0.0
    return flow, ok
