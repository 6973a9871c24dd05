"""Pinhole camera maths in OpenCV axes (x right, y down, z forward); poses are world-from-camera."""

from __future__ import annotations

import functools

import numpy as np

# World-from-camera in OpenGL axes = world-from-camera in OpenCV axes @ this.
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


@functools.lru_cache(maxsize=16)
def _pixel_rays(h: int, w: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
  cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
  rays = np.stack([(cols - cx) / fx, (rows - cy) / fy, np.ones_like(cols)], axis=-1)
  rays.flags.writeable = False
  return rays


def pixel_rays(shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
  """(H, W, 3) camera-frame rays with z = 1 through pixel centres (x=col, y=row); read-only."""
  return _pixel_rays(int(shape[0]), int(shape[1]), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))


def backproject(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """(H, W, 3) float64 world points of a z-depth map (garbage where depth is invalid)."""
  cam = pixel_rays(depth.shape, K) * depth[..., None].astype(np.float64)
  return transform_points(pose, cam)


def rotate(points: np.ndarray, rotation: np.ndarray) -> np.ndarray:
  """(..., 3) points times rotation^T. einsum, not `@`: a (N, 3) @ (3, 3) BLAS call costs
  2-5x more here (thread start-up per call on busy cores)."""
  dtype = points.dtype if points.dtype in (np.float32, np.float64) else np.float64
  return np.einsum("...j,kj->...k", points, np.asarray(rotation, dtype))


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
  """Apply a 4x4 transform to (..., 3) points."""
  return rotate(points, transform[:3, :3]) + transform[:3, 3].astype(points.dtype)


def world_to_camera(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """(..., 3) camera-frame coordinates of world points for a world-from-camera pose."""
  return rotate(points - pose[:3, 3].astype(points.dtype), pose[:3, :3].T)


def camera_z(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
  """(...,) z-depth of world points in a camera."""
  d = points - pose[:3, 3]
  return d[..., 0] * pose[0, 2] + d[..., 1] * pose[1, 2] + d[..., 2] * pose[2, 2]


def project(cam_points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
  """((..., 2) pixel coordinates (x=col, y=row), (...,) z) of camera-frame points."""
  z = cam_points[..., 2]
  with np.errstate(divide="ignore", invalid="ignore"):
    x = K[0, 0] * cam_points[..., 0] / z + K[0, 2]
    y = K[1, 1] * cam_points[..., 1] / z + K[1, 2]
  return np.stack([x, y], axis=-1), z
