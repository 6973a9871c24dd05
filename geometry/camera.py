"""Pinhole camera maths in OpenCV axes (x right, y down, z forward); poses are world-from-camera."""
from __future__ import annotations

import numpy as np

# World-from-camera in OpenGL axes = world-from-camera in OpenCV axes @ this.
OPENCV_TO_OPENGL = np.diag([1.0, -1.0, -1.0, 1.0])


def pixel_rays(shape: tuple[int, int], K: np.ndarray) -> np.ndarray:
    """(H, W, 3) camera-frame rays with z = 1 through pixel centres (x=col, y=row)."""
    h, w = shape
    cols, rows = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (cols - K[0, 2]) / K[0, 0]
    y = (rows - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=-1)


def backproject(depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(H, W, 3) float64 world points of a z-depth map (garbage where depth is invalid)."""
    cam = pixel_rays(depth.shape, K) * depth[..., None].astype(np.float64)
    return cam @ pose[:3, :3].T + pose[:3, 3]


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (..., 3) points."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def world_to_camera(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame coordinates of world points for a world-from-camera pose."""
    r, t = pose[:3, :3], pose[:3, 3]
    return (points - t) @ r


def project(cam_points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """((..., 2) pixel coordinates (x=col, y=row), (...,) z) of camera-frame points."""
    z = cam_points[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x = K[0, 0] * cam_points[..., 0] / z + K[0, 2]
        y = K[1, 1] * cam_points[..., 1] / z + K[1, 2]
    return np.stack([x, y], axis=-1), z
