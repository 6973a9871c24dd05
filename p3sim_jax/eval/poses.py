"""Camera-pose conventions of the public benchmarks, converted in one place.

The project's convention (docs/design.md §3) is OpenCV axes (x right, y down, z forward) and
world-from-camera 4x4 poses. NeRF-style `transforms.json` files (SEVA / ReconFusion,
nerfstudio, instant-ngp) store camera-to-world matrices in the OpenGL convention (x right,
y up, z backward); flipping the camera's y and z axes maps one onto the other.
"""

from __future__ import annotations

import numpy as np

from geometry.validation import se3_problem

# Right-multiplying a camera-to-world matrix by this flips the camera's y and z axes.
# It is its own inverse, so the same matrix converts in both directions.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])


class PoseError(ValueError):
  """A pose that is not a rigid transform (names the pose)."""


def check_se3(m: np.ndarray, what: str, atol: float = 1e-4) -> np.ndarray:
  """Return `m` as float64 (..., 4, 4) or raise PoseError naming `what`."""
  problem = se3_problem(m, atol)
  if problem:
    raise PoseError(f"{what}: {problem}")
  return np.asarray(m, dtype=np.float64)


def opengl_to_opencv(c2w_gl: np.ndarray, what: str = "pose") -> np.ndarray:
  """OpenGL camera-to-world (..., 4, 4) -> project convention (OpenCV world-from-camera)."""
  return check_se3(c2w_gl, what) @ _FLIP_YZ


def opencv_to_opengl(T_wc: np.ndarray, what: str = "pose") -> np.ndarray:
  """Inverse of `opengl_to_opencv` (for writing transforms.json files)."""
  return check_se3(T_wc, what) @ _FLIP_YZ


def se3(R: np.ndarray, t: np.ndarray) -> np.ndarray:
  """4x4 from a 3x3 rotation and a 3-vector translation."""
  m = np.eye(4)
  m[:3, :3] = np.asarray(R, dtype=np.float64)
  m[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
  return m
